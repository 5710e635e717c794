"""``calibbev export``: a calibration result as the calibrated rig in an external format, or as a review log.

``--format mcap`` writes the Foxglove review log of the result (:mod:`calibbev.review_log`, docs/FOXGLOVE.md) over
the MCAP log it was computed from; the other formats (:mod:`calibbev.rig_formats`) write the rig with the result
applied.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from calibbev.cli import command

RIG_FORMATS_HELP = "tf_static, urdf, autoware, nuscenes, kalibr, koide, calibbev"


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--result", required=True, help="result.json of calibbev calibrate (or a job's result)")
    p.add_argument("--format", required=True, help=f"mcap (the review log), or a rig format: {RIG_FORMATS_HELP}")
    p.add_argument("--rig", help="the rig the calibration started from (required for rig formats; for mcap the "
                                 "default is the rig the log carries or one drafted from it)")
    p.add_argument("--log", help="mcap: the MCAP log the calibration read")
    p.add_argument("--out", help="output file (default: stdout; required for mcap)")
    p.add_argument("--layout", help="mcap: also write a Foxglove layout for this rig (JSON) here")
    p.add_argument("--max-frames", type=int, default=None, help="mcap: frames at most (default 8)")


@command("export", "write the calibrated rig in an external format, or the Foxglove review log (--format mcap)",
         _configure)
def run(args: argparse.Namespace) -> int:
    from calibbev.errors import BadInputError
    from calibbev.rig import Rig

    if args.format == "mcap":
        return _review(args)
    if not args.rig:
        raise BadInputError(f"--format {args.format} needs --rig (the rig the calibration started from)")
    if args.log or args.layout:
        raise BadInputError("--log and --layout are for --format mcap")
    from calibbev.engine import apply_result
    from calibbev.review_log import load_result
    from calibbev.rig_formats import export_rig

    rig = apply_result(Rig.load(args.rig), load_result(args.result))
    text = export_rig(rig, args.format)
    text = text if text.endswith("\n") else text + "\n"
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def _review(args: argparse.Namespace) -> int:
    from calibbev.errors import BadInputError
    from calibbev.review_log import ReviewOptions, export_review_log, foxglove_layout, load_result
    from calibbev.rig import Rig

    if not args.log or not args.out:
        raise BadInputError("--format mcap needs --log (the MCAP log the calibration read) and --out (the review log)")
    result = load_result(args.result)
    opts = ReviewOptions() if args.max_frames is None else ReviewOptions(max_frames=args.max_frames)
    if args.rig:
        rig = Rig.load(args.rig)
    else:  # the rig calibbev calibrate takes from a log: embedded in it, else drafted from it
        from calibbev.engine import open_source
        from calibbev.engine.sources import McapSource

        rig = open_source(McapSource(path=Path(args.log))).rig
    summary = export_review_log(result, args.log, args.out, rig, opts)
    for w in summary.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.layout:
        layout = foxglove_layout(rig, [lr.lidar_id for lr in result.lidars])
        Path(args.layout).write_text(json.dumps(layout, indent=2) + "\n")
    print(f"review log: {summary.path} ({summary.bytes / 1e6:.1f} MB, {len(summary.frames)} frames, "
          f"{sum(summary.messages.values())} messages, {summary.seconds:.1f} s)"
          + (f"; layout: {args.layout}" if args.layout else ""))
    return 0
