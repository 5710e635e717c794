"""CalibBEV: LiDAR-camera calibration by BEV alignment, as a library (no web code here).

Stages of the data path live in their own sub-packages: :mod:`calibbev.geometry` (SE(3), projection, metrics),
:mod:`calibbev.rig` (rig specification), :mod:`calibbev.data` (frames, readers, perturbations),
:mod:`calibbev.model` (the network), :mod:`calibbev.engine` (calibration of a log).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
