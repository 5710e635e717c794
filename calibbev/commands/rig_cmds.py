"""``calibbev rig``: validate, summarise and print the schema of rig specifications."""

from __future__ import annotations

import argparse
import json
import sys

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="rig_action", metavar="ACTION", required=True)
    v = sub.add_parser("validate", help="validate a rig JSON file and print a summary of its sensors")
    v.add_argument("path", help="rig JSON file")
    v.add_argument("--json", action="store_true", help="print the normalised rig JSON instead of a table")
    sub.add_parser("schema", help="print the rig JSON Schema")
    c = sub.add_parser("convert", help="convert a rig between formats (see docs/RIG_FORMATS.md)")
    c.add_argument("path", help="input file")
    c.add_argument("--from", dest="src", default="calibbev", help="input format (default: calibbev)")
    c.add_argument("--to", dest="dst", required=True, help="output format")
    c.add_argument("--base-rig", help="calibbev rig JSON that formats without a base frame or types need "
                   "(kalibr, autoware, koide imports)")
    c.add_argument("--out", help="output file (default: stdout)")


@command("rig", "validate rig specifications and print their JSON Schema", _configure)
def run(args: argparse.Namespace) -> int:
    from calibbev.rig import Rig, rig_json_schema

    if args.rig_action == "schema":
        print(json.dumps(rig_json_schema(), indent=2))
        return 0
    if args.rig_action == "convert":
        return _convert(args)
    rig = Rig.load(args.path)
    if args.json:
        print(rig.to_json())
        return 0
    from rich.console import Console
    from rich.table import Table

    from calibbev.geometry import matrix_to_euler_zyx

    table = Table(title=f"rig {rig.name!r} (base frame {rig.base_frame})")
    for col in ("id", "type", "frame", "parent", "x", "y", "z", "roll°", "pitch°", "yaw°", "source", "image"):
        table.add_column(col)
    import numpy as np

    for s in rig.sensors:
        T = rig.base_T(s.id)
        rpy = np.degrees(matrix_to_euler_zyx(T[:3, :3]))
        img = f"{s.intrinsics.width}x{s.intrinsics.height}" if s.intrinsics else ""
        table.add_row(s.id, s.type, s.frame_id, s.extrinsic.parent, *(f"{v:.3f}" for v in T[:3, 3]),
                      *(f"{v:.2f}" for v in rpy), s.extrinsic.source, img)
    Console(file=sys.stdout, width=200).print(table)
    print("valid")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from pathlib import Path

    from calibbev.errors import NotFoundError
    from calibbev.rig import Rig
    from calibbev.rig_formats import export_rig, import_rig

    src = Path(args.path)
    if not src.is_file():
        raise NotFoundError(f"input file not found: {src}")
    opts = {"base_rig": Rig.load(args.base_rig)} if args.base_rig else {}
    rig = import_rig(src.read_bytes(), args.src, **opts)
    text = export_rig(rig, args.dst)
    if args.out:
        Path(args.out).write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
    else:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    return 0
