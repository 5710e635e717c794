"""The data layer: frames, dataset readers, MCAP logs, preprocessing and the benchmark perturbations (numpy/OpenCV)."""
