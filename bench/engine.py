"""End-to-end calibration throughput: simulate a log, then time ``calibbev.engine.calibrate`` reading it from the
MCAP file (decode, sync, selection, preprocessing, fused inference, per-camera estimates, diagnostics, overlays).

    python bench/engine.py [--frames 50] [--checkpoint CKPT] [--no-per-camera] [--threads N] [--batch-size B]
        [--precision auto|fp32|bf16] [--per-camera-frames K] [--no-edge-align] [--edge-frames K]

Prints frames/s and the per-stage timings as a markdown table (docs/BENCHMARKS.md records the results).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def hd_rig(rig, width: int = 1920, height: int = 1080):
    """The rig with every camera at ``width x height``: focal lengths and principal point scaled by the width ratio,
    the principal point's row moved by half the extra height (the horizontal field of view is kept)."""
    d = rig.to_dict()
    for s in d["sensors"]:
        intr = s.get("intrinsics")
        if s["type"] == "camera" and intr:
            k = width / intr["width"]
            intr.update(fx=intr["fx"] * k, fy=intr["fy"] * k, cx=intr["cx"] * k,
                        cy=intr["cy"] * k + (height - intr["height"] * k) / 2, width=width, height=height)
    return type(rig).parse(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--rig", default=str(REPO / "rigs" / "synthetic_surround6.json"))
    ap.add_argument("--hd", action="store_true", help="the rig's cameras at 1920x1080 (intrinsics scaled; JPEG)")
    ap.add_argument("--checkpoint")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--no-per-camera", action="store_true")
    ap.add_argument("--no-overlays", action="store_true")
    ap.add_argument("--no-edge-align", action="store_true", help="the network alone (per-camera network passes)")
    ap.add_argument("--edge-frames", type=int)
    ap.add_argument("--refine-iterations", type=int)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--precision", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--per-camera-frames", type=int)
    ap.add_argument("--repeat", type=int, default=1, help="time the calibration this many times on the same log "
                                                          "and report each run (a shared host is noisy)")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from calibbev.data.mcap_write import write_log
    from calibbev.engine import CalibrationOptions, InferenceSettings, McapSource, calibrate, load_model
    from calibbev.rig import Rig
    from calibbev.sim.simulate import simulate

    rig = Rig.load(args.rig)
    if args.hd:
        rig = hd_rig(rig)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "drive.mcap"
        t = time.perf_counter()
        write_log(log, rig, simulate(rig, args.frames, args.seed), image_format="jpeg" if args.hd else "raw")
        mb = log.stat().st_size / 1e6
        print(f"simulated {args.frames} frames into {mb:.0f} MB in {time.perf_counter() - t:.0f} s")
        runtime = InferenceSettings(**{k: getattr(args, k) for k in ("precision", "batch_size")
                                       if getattr(args, k) is not None})
        model = load_model(args.checkpoint, runtime)
        extra = {k: getattr(args, k) for k in ("refine_iterations", "per_camera_frames", "edge_frames")
                 if getattr(args, k) is not None}
        opts = CalibrationOptions(max_frames=args.frames, per_camera=not args.no_per_camera,
                                  overlays=not args.no_overlays, edge_align=not args.no_edge_align, **extra)
        runs = []
        for _ in range(max(1, args.repeat)):
            t = time.perf_counter()
            res = calibrate(rig, McapSource(path=log), opts, model=model, artifacts_dir=Path(tmp) / "overlays")
            runs.append((time.perf_counter() - t, res))
    res = runs[0][1]
    used = res.frames_total  # frames read and synced end to end (the stages work on a spread subset: work_frames)
    print(f"precision {res.model.precision}, batch size {model.batch_size}, per-camera frames "
          f"{opts.per_camera_frames}, edge alignment {opts.edge_align} ({opts.edge_frames} frames)")
    print("\n| frames | wall s | frames/s | threads | per-camera | " + " | ".join(res.timings_s) + " |")
    print("|---|---|---|---|---|" + "---|" * len(res.timings_s))
    for wall, r in runs:
        print(f"| {used} | {wall:.1f} | {used / wall:.2f} | {torch.get_num_threads()} | {not args.no_per_camera} | "
              + " | ".join(f"{v:.2f}" for v in r.timings_s.values()) + " |")
    walls = sorted(w for w, _ in runs)
    if len(walls) > 1:
        print(f"\nbest {used / walls[0]:.2f} frames/s, median {used / walls[len(walls) // 2]:.2f} frames/s "
              f"over {len(walls)} runs")

if __name__ == "__main__":
    main()
