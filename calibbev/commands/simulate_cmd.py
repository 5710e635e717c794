"""``calibbev simulate``: render a synthetic drive of a rig into an MCAP log, training shards and/or a preview PNG."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    from calibbev.data.mcap_write import IMAGE_FORMATS

    p.add_argument("--rig", required=True, help="rig JSON to simulate (its extrinsics are the ground truth)")
    p.add_argument("--frames", type=int, default=10, help="number of frames (default 10)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0); the same seed gives the same output")
    p.add_argument("--out", help="write the drive to this MCAP log (must end in .mcap)")
    p.add_argument("--encoding", default="ros2", choices=("ros2", "foxglove-protobuf", "foxglove-json"),
                   help="MCAP message encoding (default ros2)")
    p.add_argument("--image-format", default="jpeg", choices=IMAGE_FORMATS,
                   help="how images are stored in the MCAP log (default jpeg; raw is exact; h264 writes each camera "
                        "as a CompressedVideo stream, a keyframe every 10 images)")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality for logs and shards (default 95)")
    p.add_argument("--gt-rig-out", help="write the ground-truth rig JSON here")
    p.add_argument("--preview", help="write a PNG contact sheet of the first frame (images + LiDAR by depth)")
    p.add_argument("--shards", help="dataset mode: write training shards to this directory")
    p.add_argument("--frames-per-shard", type=int, default=32, help="frames per shard file (default 32)")
    p.add_argument("--frames-per-scene", type=int, default=20,
                   help="dataset mode: consecutive frames per drive before a new scene (default 20)")
    p.add_argument("--shard-images", default="jpeg", choices=("jpeg", "png"), help="image codec in shards")
    p.add_argument("--jitter", action="store_true",
                   help="dataset mode: jitter the rig per drive (5 cm, 1 deg, 3 %% focal, 2 %% principal point)")
    p.add_argument("--beams", type=int, help="LiDAR beams (uniform from -30 to +10 deg; default 32)")
    p.add_argument("--lidar-preset", metavar="NAME",
                   help="the beam layout of a real unit instead: hdl64, hdl32, vlp16, os1_64 or pandar64 "
                        "(calibbev.sim.config.PRESETS; docs/SIMULATOR.md)")
    p.add_argument("--domain-randomisation", action="store_true",
                   help="dataset mode: every drive draws its own camera and LiDAR model (calibbev.sim.randomise)")
    p.add_argument("--noiseless", action="store_true", help="no image noise, exposure jitter, range noise, dropout")


def _progress(total: int, label: str):  # -> rich Progress, task id
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    prog = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), transient=False, console=None)
    return prog, prog.add_task(label, total=total)


@command("simulate", "render a synthetic surround-rig drive: MCAP log, training shards, preview", _configure)
def run(args: argparse.Namespace) -> int:
    from calibbev.errors import BadInputError, UnsupportedFormatError
    from calibbev.rig import Rig
    from calibbev.sim.config import PRESETS, BeamPattern, SimConfig
    from calibbev.sim.simulate import check_rig, simulate

    if not (args.out or args.shards or args.preview or args.gt_rig_out):
        raise BadInputError("nothing to do: give --out LOG.mcap, --shards DIR, --preview PNG and/or --gt-rig-out JSON")
    if args.frames < 1:
        raise BadInputError(f"--frames must be >= 1, got {args.frames}")
    if args.out and not args.out.lower().endswith(".mcap"):
        raise UnsupportedFormatError(f"--out {args.out}: only MCAP logs are written (the name must end in .mcap)")
    rig = Rig.load(args.rig)
    check_rig(rig)
    cfg = SimConfig()
    if args.beams is not None:
        if not 1 <= args.beams <= 512:
            raise BadInputError(f"--beams must be in 1..512, got {args.beams}")
        cfg = SimConfig(lidar=BeamPattern.uniform(args.beams))
    if args.lidar_preset:
        if args.beams is not None:
            raise BadInputError("give --beams or --lidar-preset, not both")
        if args.lidar_preset not in PRESETS:
            raise BadInputError(f"unknown --lidar-preset {args.lidar_preset!r}; expected one of {', '.join(PRESETS)}")
        cfg = SimConfig(lidar=getattr(BeamPattern, args.lidar_preset)())
    if args.domain_randomisation and not args.shards:
        raise BadInputError("--domain-randomisation draws a model per drive of a dataset: it needs --shards DIR")
    if args.noiseless:
        cfg = cfg.noiseless()
    if args.gt_rig_out:
        rig.save(args.gt_rig_out)
        print(f"ground-truth rig -> {args.gt_rig_out}", file=sys.stderr)

    first = None
    if args.out:
        from calibbev.data.mcap_write import write_log

        prog, task = _progress(args.frames, "simulate -> mcap")

        def frames() -> Iterator:
            nonlocal first
            for f in simulate(rig, args.frames, args.seed, cfg):
                if first is None:
                    first = f
                yield f
                prog.advance(task)

        with prog:
            write_log(args.out, rig, frames(), encoding=args.encoding, image_format=args.image_format,
                      jpeg_quality=args.jpeg_quality, gt_rig=rig)
        print(f"{args.frames} frames -> {args.out} ({args.encoding}, images {args.image_format})", file=sys.stderr)
    if args.shards:
        from calibbev.sim.shards import JitterSpec, write_shards

        prog, task = _progress(args.frames, "simulate -> shards")
        with prog:
            manifest = write_shards(args.shards, rig, args.frames, args.seed, frames_per_shard=args.frames_per_shard,
                                    frames_per_scene=args.frames_per_scene,
                                    jitter=JitterSpec() if args.jitter else None, config=cfg,
                                    image_codec=args.shard_images, jpeg_quality=args.jpeg_quality,
                                    progress=lambda n: prog.update(task, completed=n),
                                    randomise=args.domain_randomisation)
        info = json.loads(manifest.read_text())
        print(f"{args.frames} frames in {len(info['shards'])} shards -> {args.shards}", file=sys.stderr)
    if args.preview:
        from calibbev.sim.preview import write_preview

        if first is None:
            first = next(simulate(rig, 1, args.seed, cfg))
        write_preview(first, rig, args.preview)
        print(f"preview of frame 0 -> {args.preview}", file=sys.stderr)
    return 0
