"""Simulator speed on one core: one frame of a rig (default: rigs/synthetic_surround6.json, 6 cameras at 640x320 and
a 32-beam x 1800-column LiDAR), broken down into cameras and LiDAR.

    .venv/bin/python bench/sim.py [--rig RIG] [--frames N] [--seed S] [--beams B]

Pins itself to one CPU and one thread (OMP/MKL/OpenBLAS/torch) before numpy is imported. Prints a markdown table;
the target (issue 3) is < 1 s per frame of the default rig.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from calibbev.rig import Rig  # noqa: E402
from calibbev.sim.camera import render_camera  # noqa: E402
from calibbev.sim.config import BeamPattern, SimConfig  # noqa: E402
from calibbev.sim.lidar import cast_lidar  # noqa: E402
from calibbev.sim.scene import StreetScene  # noqa: E402
from calibbev.sim.simulate import render_frame  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default=str(REPO / "rigs" / "synthetic_surround6.json"))
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--beams", type=int, default=32)
    ap.add_argument("--shards", action="store_true", help="also time write_shards (JPEG) per frame")
    args = ap.parse_args()

    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rig = Rig.load(args.rig)
    cfg = SimConfig(lidar=BeamPattern.uniform(args.beams, -30.0, 10.0, 0.2))
    scene = StreetScene(args.seed, cfg.scene, cfg.speed_mps)

    t0 = time.perf_counter()
    scene.primitives_near(scene.trajectory.position(0.0)[:2], 150.0, 0.0)
    t_scene = time.perf_counter() - t0

    render_frame(scene, rig, scene.trajectory.pose(0.0), config=cfg)  # warm-up (caches, first blocks)
    cams: list[float] = []
    lidar: list[float] = []
    frame: list[float] = []
    points: list[int] = []
    for i in range(1, args.frames + 1):
        t = i / cfg.frame_rate_hz
        pose = scene.trajectory.pose(t)
        c0 = time.perf_counter()
        for cam in rig.cameras:
            render_camera(scene, cam.intrinsics, pose @ rig.base_T(cam.id), time_s=t, far_m=cfg.camera_far_m,
                          rng=np.random.default_rng(i), noise_std=cfg.image_noise_std)
        c1 = time.perf_counter()
        for lid in rig.lidars:
            cast = cast_lidar(scene, pose @ rig.base_T(lid.id), cfg.lidar, time_s=t, rng=np.random.default_rng(i),
                              range_noise_m=cfg.range_noise_m, dropout=cfg.dropout)
            points.append(len(cast.points))
        c2 = time.perf_counter()
        render_frame(scene, rig, pose, time_s=t, config=cfg, index=i)
        c3 = time.perf_counter()
        cams.append(c1 - c0)
        lidar.append(c2 - c1)
        frame.append(c3 - c2)

    sizes = sorted({f"{c.intrinsics.width}x{c.intrinsics.height}" for c in rig.cameras})
    print(f"rig {rig.name}: {len(rig.cameras)} cameras ({', '.join(sizes)}), {len(rig.lidars)} LiDAR(s) "
          f"{args.beams} beams x {cfg.lidar.n_columns} columns; {args.frames} frames of scene {args.seed}")
    print(f"machine: {_cpu_name()}, python {sys.version.split()[0]}, "
          f"numpy {np.__version__}, 1 thread pinned to 1 CPU; load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} CPUs")
    print()
    print("| stage | mean (ms) | median (ms) | max (ms) |")
    print("|---|---:|---:|---:|")

    def row(name: str, xs: list[float]) -> None:
        print(f"| {name} | {1e3 * statistics.mean(xs):.0f} | {1e3 * statistics.median(xs):.0f} | {1e3 * max(xs):.0f} |")

    row("scene blocks around the start (once)", [t_scene])
    row(f"{len(rig.cameras)} cameras", cams)
    row("per camera", [c / max(1, len(rig.cameras)) for c in cams])
    row(f"LiDAR sweep ({statistics.mean(points):.0f} points)" if points else "LiDAR", lidar or [0.0])
    row("**render_frame (all sensors)**", frame)
    if args.shards:
        import tempfile

        from calibbev.sim.shards import write_shards

        with tempfile.TemporaryDirectory() as d:
            s0 = time.perf_counter()
            write_shards(d, rig, args.frames, args.seed, frames_per_shard=args.frames, config=cfg)
            per = (time.perf_counter() - s0) / args.frames
            size = sum(p.stat().st_size for p in Path(d).iterdir()) / args.frames
        print(f"| write_shards, JPEG q95 (per frame, {size / 1e6:.2f} MB/frame) | {1e3 * per:.0f} | | |")
    ok = statistics.median(frame) < 1.0
    print()
    print(f"target < 1 s per frame: {'met' if ok else 'NOT met'} (median {statistics.median(frame):.3f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
