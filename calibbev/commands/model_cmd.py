"""``calibbev model-info`` (parameters, sizes and MACs of a preset) and ``calibbev model-export`` (shipped weights)."""

from __future__ import annotations

import argparse
import json

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="lite", help="model preset (lite, paper)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field, e.g. points.k=8")
    p.add_argument("--cameras", type=int, help="cameras per frame (default: the preset's)")
    p.add_argument("--no-macs", action="store_true", help="skip the forward pass that measures MACs")
    p.add_argument("--json", action="store_true", help="print JSON")


@command("model-info", "parameter counts, volume and feature sizes, and MACs of a model preset", _configure)
def run(args: argparse.Namespace) -> int:
    from calibbev.config_model import parse_set_args
    from calibbev.model.config import get_config
    from calibbev.model.info import model_info

    cfg = get_config(args.preset, parse_set_args(args.set))
    info = model_info(cfg, cameras=args.cameras, measure_macs=not args.no_macs)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"CalibBEV {info['preset']} ({info['cameras']} cameras, {info['input']['image'][0]}x"
                    f"{info['input']['image'][1]}, {info['input']['points']} points)")
    t.add_column("component")
    t.add_column("parameters", justify="right")
    t.add_column("GMACs", justify="right")
    macs = info.get("macs", {})
    for name, n in info["parameters"].items():
        m = macs.get(name if name != "total" else "total")
        t.add_row(name, f"{n:,}", f"{m / 1e9:.2f}" if m is not None else "")
    Console(width=120).print(t)
    print(f"volume X x Y x Z = {info['volume']['shape_xyz']} voxels of {info['volume']['voxel_m']} m; "
          f"BEV per modality {info['bev']['per_modality']}; F_rgb {info['feature_map']['F_rgb']}")
    return 0


def _configure_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a training checkpoint (RUN/model.pt, RUN/implicit.pt, RUN/checkpoints/...)")
    p.add_argument("--out", required=True, help="where to write the inference weights")
    p.add_argument("--fp32", action="store_true", help="keep float32 (default: float16, half the size)")


@command("model-export", "write the inference-only weights of a training checkpoint (no optimiser state, fp16)",
         _configure_export)
def run_export(args: argparse.Namespace) -> int:
    from calibbev.model.checkpoint import export_weights

    info = export_weights(args.checkpoint, args.out, half=not args.fp32)
    print(f"wrote {info['path']}: {info['bytes'] / 2**20:.1f} MiB, {info['parameters']:,} parameters, "
          f"stage {info['stage']} step {info['step']}{' (stage done)' if info['stage_done'] else ''}")
    return 0
