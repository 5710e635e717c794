"""The engine on the real KITTI frames from drifted priors: does edge alignment help, or does it decline?

    python bench/edge_kitti.py [--draws 4] [--real-data ../shared/data/real]

Copies the 5 KITTI object frames that share the 2011_09_26 calibration into a frame folder, moves the rig's
velodyne by a random ±3° per axis / ±0.2 m per axis, and prints, per draw, the prior's, the network's and the
engine's error against the true rig, with what the edge-alignment stage did (docs/RESULTS.md, "Edge alignment").
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA", str(REPO.parent / "shared" / "data"
                                                                                   / "real")))
    args = ap.parse_args()
    from calibbev import geometry as g
    from calibbev.data.files import FolderFrameSource
    from calibbev.engine import CalibrationOptions, calibrate, load_model
    from calibbev.rig import Rig

    src = Path(args.real_data) / "kitti_object_openpcdet_pr653" / "training"
    if not src.is_dir():
        raise SystemExit(f"no KITTI frames at {src}")
    truth = Rig.load(REPO / "rigs" / "kitti_2011_09_26.json")
    gt = truth.base_T("velodyne")
    model = load_model()
    print("| draw | prior RRE / RTE | network | engine | edge stage |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for fid in ("000001", "000002", "000003", "000004", "000005"):
            shutil.copy(src / "image_2" / f"{fid}.png", Path(tmp) / f"image_2__{int(fid)}.png")
            shutil.copy(src / "velodyne" / f"{fid}.bin", Path(tmp) / f"velodyne__{int(fid)}.bin")
        frames = list(FolderFrameSource(tmp, truth))
        for k in range(args.draws):
            rng = np.random.default_rng(k)
            R = g.euler_zyx_to_matrix(np.radians(rng.uniform(-3, 3, 3)))
            prior_T = gt @ g.make_se3(R, rng.uniform(-0.2, 0.2, 3))
            prior = truth.with_sensor_pose("velodyne", prior_T, "prior")
            lr = calibrate(prior, frames, options=CalibrationOptions(overlays=False), model=model).lidars[0]
            est, ea = np.array(lr.rig_T_lidar), lr.edge_alignment
            net = np.array(ea.network_rig_T_lidar) if ea else est

            def err(T: np.ndarray) -> str:
                return f"{float(g.rre_i2p(T, gt)):.2f}° / {float(g.rte_i2p(T, gt)):.3f} m"

            what = "skipped" if ea is None else ("applied" if ea.applied else "declined: " + ea.reason[14:70] + "…")
            print(f"| {k} | {err(prior_T)} | {err(net)} | {err(est)} | {what} |")


if __name__ == "__main__":
    main()
