"""Pack a real training set small enough to travel with the GPU burst (issue 17: sim + real training on the device).

    python bench/gpu_pack_real.py [--real-data ../shared/data/real] [--out .real] [--frames 20] [--point-stride 3]

The device sees only the checkout and the paths a call carries (64 MiB in all, docs/MODEL_CARD.md "GPU burst"), not
``../shared``. This writes ``<out>/kitti_raw_2011_09_26_seq`` in the KITTI raw layout the project reads
(``calibbev.data.kitti_raw``): every k-th frame up to ``--frames``, each sweep with every ``--point-stride``-th
point (the network samples 4096 points of a sweep, so a third of KITTI's 120k is plenty), the PNG images and the
calibration files as they are, and the set's SOURCE.md (its licence travels with it). Train on it with
``REAL_DATA=kitti_raw:.real/kitti_raw_2011_09_26_seq bash bench/gpu_train.sh`` and ``carry=[".whl", ".real"]``;
``.real/`` is git-ignored. The held-out sets are measured back here, on the returned checkpoint.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DRIVE = "kitti_raw_2011_09_26_seq"
LIMIT_BYTES = 40 * 1024 * 1024  # what may travel besides the checkout (21 MB) and the wheels (3 MB) under 64 MiB


def pack(src: Path, out: Path, frames: int, point_stride: int) -> Path:
    """Write the subset (module docstring); returns its folder. Refuses a missing set and bad counts."""
    if frames < 1 or point_stride < 1:
        raise SystemExit(f"--frames and --point-stride must be >= 1, got {frames}, {point_stride}")
    velo = src / "velodyne_points" / "data"
    ids = sorted(p.stem for p in velo.glob("*.bin") if p.stem.isdigit())
    if not ids:
        raise SystemExit(f"no KITTI raw sweeps in {velo}")
    step = max(1, len(ids) // frames)
    chosen = ids[::step][:frames]
    need = sum((velo / f"{fid}.bin").stat().st_size // point_stride
               + (src / "image_02" / "data" / f"{fid}.png").stat().st_size for fid in chosen)
    if need > LIMIT_BYTES:
        raise SystemExit(f"{len(chosen)} frames at 1 in {point_stride} points are {need / 2**20:.1f} MiB, over the "
                         f"{LIMIT_BYTES / 2**20:.0f} MiB that may travel: fewer --frames or a larger --point-stride")
    dst = out / src.name
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "velodyne_points" / "data").mkdir(parents=True)
    (dst / "image_02" / "data").mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "SOURCE.md"):
        if (src / name).is_file():
            shutil.copy2(src / name, dst / name)
    for sub in ("velodyne_points", "image_02"):
        if (src / sub / "timestamps.txt").is_file():
            shutil.copy2(src / sub / "timestamps.txt", dst / sub / "timestamps.txt")
    for fid in chosen:
        pts = np.fromfile(velo / f"{fid}.bin", np.float32).reshape(-1, 4)
        pts[::point_stride].tofile(dst / "velodyne_points" / "data" / f"{fid}.bin")
        shutil.copy2(src / "image_02" / "data" / f"{fid}.png", dst / "image_02" / "data" / f"{fid}.png")
    size = sum(p.stat().st_size for p in dst.rglob("*") if p.is_file())
    print(f"{len(chosen)} frames (1 in {step}, 1 in {point_stride} points) -> {dst} ({size / 2**20:.1f} MiB)",
          file=sys.stderr)
    return dst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA",
                                                          str(REPO.parent / "shared" / "data" / "real")))
    ap.add_argument("--out", default=str(REPO / ".real"))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--point-stride", type=int, default=3)
    args = ap.parse_args()
    src = Path(args.real_data) / DRIVE
    if not src.is_dir():
        raise SystemExit(f"no KITTI raw drive at {src} (set --real-data or CALIBBEV_REAL_DATA)")
    pack(src, Path(args.out), args.frames, args.point_stride)


if __name__ == "__main__":
    main()
