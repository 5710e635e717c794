"""``calibbev train`` and ``calibbev evaluate``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from calibbev.cli import command


def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="lite", help="model + schedule preset: lite or paper")
    p.add_argument("--data", default="synthetic", help="data spec: synthetic[:RIG_JSON], kitti:ROOT, "
                   "nuscenes:ROOT[:VERSION], mcap:LOG[:GT_RIG_JSON]")
    p.add_argument("--real-data", action="append", metavar="SPEC",
                   help="a real set with a calibration mixed into the training draws (repeatable), e.g. "
                        "kitti_raw:DRIVE or dgp:SCENE; hold real sets out by set (docs/MODEL_CARD.md, Sim-to-real)")
    p.add_argument("--real-share", type=float, help="share of the training draws from --real-data (default 0.25)")
    p.add_argument("--protocol", default=None, help="perturbations: planar360, sixdof, drift or mix (default: mix)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl, config.json)")
    p.add_argument("--stage", default="both", choices=["implicit", "explicit", "both"])
    p.add_argument("--resume", action="store_true", help="continue the run in --out (refuses a different config)")
    p.add_argument("--init", help="checkpoint to initialise from (for --stage explicit on a fresh run)")
    p.add_argument("--config", help="JSON or YAML file of config overrides (nested or dotted keys)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override any config field, e.g. --set batch_size=8 --set model.points.num_points=8192")
    p.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")
    p.add_argument("--time-budget", type=float, metavar="SECONDS",
                   help="wall-clock bound of the run, rendering included: a stage out of its share of the time "
                        "ends at the step it reached (saved as done; metrics.jsonl says so)")


@command("train", "train the CalibBEV model (both stages; torchrun for several processes)", _configure_train)
def run_train(args: argparse.Namespace) -> int:
    from calibbev.config_model import load_config_file, parse_set_args
    from calibbev.train import train
    from calibbev.train_config import get_train_config

    overrides: dict = {}
    if args.config:
        overrides.update(load_config_file(args.config))
    overrides.update({"data": args.data})
    if args.protocol:
        overrides["protocol"] = args.protocol
    if args.real_data:
        overrides["real_data"] = args.real_data
    if args.real_share is not None:
        overrides["real_share"] = args.real_share
    overrides.update(parse_set_args(args.set))
    cfg = get_train_config(args.preset, overrides)
    path = train(cfg, args.out, stage=args.stage, resume=args.resume, device=args.device,
                 progress=not args.no_progress, init=args.init, time_budget_s=args.time_budget)
    print(f"model: {path}")
    return 0


def _configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default: the shipped calibbev/weights)")
    p.add_argument("--data", default="synthetic", help="data spec (the held-out split is used)")
    p.add_argument("--protocol", default="drift", help="planar360, sixdof or drift")
    p.add_argument("--frames", type=int, default=200, help="number of frames")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (and of synthetic test scenes)")
    p.add_argument("--cameras", type=int, help="use only the first N cameras of each frame")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="network arithmetic, as the engine runs it (auto = bf16 where the device has native bf16)")
    p.add_argument("--cache-dir", help="where synthetic test frames are rendered and cached (default var/cache)")
    p.add_argument("--out", help="also write the JSON summary to this file")
    p.add_argument("--histogram", nargs="?", const="", default=None, metavar="PNG",
                   help="write the error histogram (default name: beside --out, else in the working directory)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")


@command("evaluate", "evaluate a checkpoint: RTE/RRE mean ± std, accuracy, coarse and final", _configure_eval)
def run_eval(args: argparse.Namespace) -> int:
    from calibbev.engine import InferenceSettings
    from calibbev.evaluate import evaluate_checkpoint, format_table, json_summary, write_histogram
    from calibbev.weights import default_checkpoint

    ckpt = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    runtime = InferenceSettings(device=args.device, precision=args.precision, batch_size=args.batch_size)
    res = evaluate_checkpoint(ckpt, args.data, args.protocol, frames=args.frames, seed=args.seed, runtime=runtime,
                              cache_dir=args.cache_dir, progress=lambda m: print(m, file=sys.stderr),
                              max_cameras=args.cameras)
    summary = {**json_summary(res), "meta": res["meta"]}
    hist = None
    if args.histogram is not None:
        name = f"{ckpt.stem}-{args.protocol}-errors.png"
        hist = Path(args.histogram) if args.histogram else (Path(args.out).parent if args.out else Path()) / name
        try:
            write_histogram(res, hist, title=f"{ckpt.name} on {args.data} ({args.protocol}, n={res['final']['n']})")
            summary["histogram"] = str(hist)
        except OSError as exc:  # an unwritable folder must not lose the numbers
            print(f"could not write the histogram {hist}: {exc}", file=sys.stderr)
            hist = None
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(res, f"{ckpt} — {args.data}, {args.protocol}, seed {args.seed}"))
        if hist is not None:
            print(f"histogram: {hist}")
    return 0
