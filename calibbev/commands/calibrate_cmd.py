"""``calibbev calibrate``: a log or a folder of frames -> result.json, overlays and the review log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--log", help="MCAP log")
    src.add_argument("--frames", help="folder of <sensor_id>__<frame_index>.<ext> images and clouds")
    p.add_argument("--rig", help="rig JSON (the prior); default for --log: the rig embedded in or drafted from it")
    p.add_argument("--out", required=True, help="output folder: result.json and overlays/")
    p.add_argument("--lidar", help="calibrate only this LiDAR (default: all)")
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped one)")
    p.add_argument("--max-frames", type=int, default=50)
    p.add_argument("--start-ns", type=int, help="time window start, inclusive (ns; MCAP log time, or the frames' "
                                                "stamps for --frames)")
    p.add_argument("--end-ns", type=int, help="time window end, exclusive (ns)")
    p.add_argument("--no-refine", action="store_true", help="coarse (implicit) estimate only")
    p.add_argument("--refine-iterations", type=int, default=None, help="explicit refinement steps")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="network arithmetic: auto = bf16 where the device has native bf16 units (docs/RESULTS.md)")
    p.add_argument("--tolerance-ms", type=float, default=None,
                   help="fixed image-to-sweep sync tolerance (--log); default: pair by the sweep timing of the log")
    p.add_argument("--odometry-frame", default=None,
                   help="fixed frame of the log's odometry (--log; default: odom, map, earth or world above the "
                        "rig's base frame, else the tf tree's root)")
    p.add_argument("--point-fields", type=int, choices=(4, 5), default=4,
                   help="float32 values per point in .bin clouds (--frames; 4 KITTI, 5 nuScenes)")
    p.add_argument("--camera-stamps", choices=("auto", "checked", "trusted"), default="auto",
                   help="checked: on a moving rig, test the camera stamps against the log (a translation along the "
                        "drive that a camera delay explains as well keeps the prior's value); trusted: the cameras "
                        "are hardware-triggered or stamped at exposure by a synchronised clock; auto (default): "
                        "trusted when every camera of the rig declares stamp_source \"exposure\". Either way "
                        "each camera's delay is checked against the others'")
    p.add_argument("--no-progress", action="store_true")


@command("calibrate", "estimate every LiDAR's extrinsic from a log or frames, with per-camera diagnostics",
         _configure)
def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from calibbev.data.mcap_sync import SyncOptions
    from calibbev.engine import (
        CalibrationOptions,
        FolderSource,
        InferenceSettings,
        McapSource,
        TimeWindow,
        calibrate,
        load_model,
        open_source,
    )
    from calibbev.errors import BadInputError
    from calibbev.rig import Rig

    out = Path(args.out)
    rig = Rig.load(args.rig) if args.rig else None
    window = TimeWindow(start_ns=args.start_ns, end_ns=args.end_ns)
    if args.log:
        spec: McapSource | FolderSource = McapSource(
            path=args.log, window=window, sync=SyncOptions(
                tolerance_ns=None if args.tolerance_ms is None else int(args.tolerance_ms * 1e6),
                odometry_frame=args.odometry_frame))
    else:
        if rig is None:
            raise BadInputError("--frames needs --rig")
        spec = FolderSource(path=args.frames, window=window, point_fields=args.point_fields)
    source = open_source(spec, rig)  # errors in the source (a missing file, bad names) before the model loads
    extra = {"refine_iterations": args.refine_iterations} if args.refine_iterations is not None else {}
    opts = CalibrationOptions(max_frames=args.max_frames, refine=not args.no_refine,
                              lidar_ids=[args.lidar] if args.lidar else None, camera_stamps=args.camera_stamps,
                              **extra)
    model = load_model(args.checkpoint, InferenceSettings(device=args.device, precision=args.precision,
                                                          batch_size=args.batch_size))
    console = Console(stderr=True)
    if args.no_progress:
        result = calibrate(source.rig, source, opts, model=model, artifacts_dir=out / "overlays")
    else:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console) as prog:
            task = prog.add_task("reading", total=1.0)

            def update(stage: str, fraction: float) -> None:
                prog.update(task, description=stage, completed=fraction)

            result = calibrate(source.rig, source, opts, model=model, progress=update,
                               artifacts_dir=out / "overlays")
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(result.model_dump_json(indent=2) + "\n")
    con = Console(width=140)
    for lr in result.lidars:
        d_prior, u = lr.delta_from_prior, lr.uncertainty
        bound = (f"; within {u.bound_rot_deg:.2f}° / {u.bound_trans_m:.3f} m" if u.bound_rot_deg is not None
                 else "; no bound (nothing scored the estimate)")
        t = Table(title=f"{lr.lidar_id}: {(lr.verdict or '').upper()}  Δ prior {d_prior.rot_deg:.3f}° / "
                        f"{d_prior.trans_m:.3f} m{'  DRIFT' if lr.drift else ''}{bound}; frames {lr.frames_used} "
                        f"used, {lr.frames_rejected} rejected", caption=lr.verdict_reason)
        for col in ("camera", "status", "pts in view", "coverage", "edge", "feature", "focal", "disagreement",
                    "delay"):
            t.add_column(col)
        for c in lr.cameras:
            d = f"{c.disagreement.rot_deg:.2f}° / {c.disagreement.trans_m:.3f} m" if c.disagreement else ""
            delay = "" if c.timing is None else f"{round(1e3 * c.timing.delay_s):+d} ms" + (" !" if c.timing.off
                                                                                          else "")
            t.add_row(c.camera_id, c.status, str(c.points_in_view), f"{c.coverage:.2f}",
                      "" if c.edge_score is None else f"{c.edge_score:.2f}",
                      "" if c.feature_score is None else f"{c.feature_score:.2f}",
                      "" if c.focal_scale is None else f"{c.focal_scale:.3f}", d, delay)
        con.print(t)
        for c in lr.cameras:
            if c.status in ("suspect", "inconclusive"):
                print(f"{c.status} {c.camera_id}: {c.message}", file=sys.stderr)
    for w in result.warnings + [f"{lr.lidar_id}: {w}" for lr in result.lidars for w in lr.warnings]:
        print(f"warning: {w}", file=sys.stderr)
    pngs = [a for a in result.artifacts if a.endswith(".png")]
    review = next((a for a in result.artifacts if a.endswith(".mcap")), None)
    print(f"result: {out / 'result.json'} ({len(pngs)} overlays in {out / 'overlays'}"
          + (f"; open {out / 'overlays' / review} in Foxglove, docs/FOXGLOVE.md)" if review else ")"))
    return 0
