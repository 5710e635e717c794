"""Benchmark: decode + synchronise an MCAP log (ROS 2, zstd) and print MB/s of file per core and frames/s.

    .venv/bin/python bench/mcap_decode.py [--frames 50] [--points 30000] [--repeat 3] [--images smooth|noise]
        [--image-format raw|jpeg|png|h264] [--video-hd 60]

Writes a log of N frames (6 cameras 640x320 raw rgb8 + one 30k-point cloud, the synthetic surround rig) into a
temporary directory, then times, on one process (single-threaded: mcap, zstd and numpy here use one core):

* ``inventory``: the summary-section read;
* ``sync only``: the streaming pass with stamps/frame ids (``mcap_frames.sync``, what ``calibbev inspect`` does);
* ``decode+sync``: the full ``iter_frames`` pass that materialises every Frame (RGB arrays + (P, 4) clouds).

MB/s is file bytes divided by CPU time of the pass (``time.process_time``), i.e. per core. ``smooth`` images are
gradients with mild noise (zstd shrinks them, like camera images); ``noise`` images are uniform random (incompressible,
so the file is as big as the raw data). ``--image-format h264`` writes the cameras as ``CompressedVideo`` streams
(a keyframe every 10 images); ``--video-hd N`` also times the video decoder alone on N 1920x1080 pictures (decode
of every packet, which a video topic needs, and RGB conversion, which only kept pictures pay).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def make_frames(rig, n_frames: int, n_points: int, images: str, seed: int = 0):
    from calibbev.data.frame import CameraImage, Frame, LidarSweep

    rng = np.random.default_rng(seed)
    cams = rig.cameras
    h, w = cams[0].intrinsics.height, cams[0].intrinsics.width
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 127 // (w + h)], -1).astype(np.int16)
    t0 = 1_700_000_000_000_000_000
    for i in range(n_frames):
        t = t0 + i * 100_000_000
        imgs = {}
        for k, c in enumerate(cams):
            if images == "noise":
                im = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            else:
                im = np.clip(np.roll(base, 7 * i + 31 * k, axis=1) + rng.integers(-6, 7, (h, w, 3)), 0, 255)
                im = im.astype(np.uint8)
            imgs[c.id] = CameraImage(im, t + int(rng.integers(-15, 16)) * 1_000_000)
        az = rng.uniform(-np.pi, np.pi, n_points)
        el = rng.uniform(-0.52, 0.17, n_points)
        r = rng.uniform(2, 60, n_points)
        pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                        rng.uniform(0, 255, n_points)], 1).astype(np.float32)
        yield Frame(t, imgs, {rig.lidars[0].id: LidarSweep(pts, t)}, index=i)


def timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def video_hd(n: int) -> None:
    """Per-picture cost of the video path at 1920x1080: encode (the writer), decode of every packet, RGB."""
    from calibbev.data.mcap_decode import DEFAULT_LIMITS, ImageMessage
    from calibbev.data.video import VideoDecoder, VideoEncoder

    h, w = 1080, 1920
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 127 // (w + h)], -1).astype(np.int16)
    rng = np.random.default_rng(0)
    enc = VideoEncoder("/hd", keyframe_interval=30)
    pics = [np.clip(np.roll(base, 9 * i, axis=1) + rng.integers(-6, 7, (h, w, 3)), 0, 255).astype(np.uint8)
            for i in range(n)]
    packets, c_enc, _ = timed(lambda: [enc.encode(p) for p in pics])
    dec = VideoDecoder("/hd", "h264", DEFAULT_LIMITS)
    msgs = [ImageMessage("/hd", "cam", i, True, "h264", p) for i, p in enumerate(packets)]
    _, c_dec, w_dec = timed(lambda: [dec.push(m) for m in msgs])
    rgb, c_rgb, _ = timed(lambda: [dec.rgb(m) for m in msgs])
    err = float(np.mean([np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(rgb, pics, strict=True)]))
    print(f"h264 1920x1080, {n} pictures, {sum(map(len, packets)) / n / 1e3:.0f} kB a packet: encode "
          f"{c_enc / n * 1e3:.1f} ms, decode {c_dec / n * 1e3:.1f} ms cpu ({w_dec / n * 1e3:.1f} ms wall), "
          f"to RGB {c_rgb / n * 1e3:.1f} ms a picture; mean abs error {err:.2f} / 255")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--points", type=int, default=30_000)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes; the best is reported")
    ap.add_argument("--images", choices=["smooth", "noise", "both"], default="both")
    ap.add_argument("--no-crc", action="store_true", help="skip chunk CRC validation")
    ap.add_argument("--image-format", choices=["raw", "jpeg", "png", "h264"], default="raw")
    ap.add_argument("--video-hd", type=int, default=0, metavar="N", help="time the video decoder on N 1080p pictures")
    args = ap.parse_args()
    if args.video_hd:
        video_hd(args.video_hd)

    from calibbev.data.mcap_frames import iter_frames, sync
    from calibbev.data.mcap_log import open_log
    from calibbev.data.mcap_write import write_log
    from calibbev.rig import Rig

    rig = Rig.load(REPO / "rigs" / "synthetic_surround6.json")
    kinds = ["smooth", "noise"] if args.images == "both" else [args.images]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in kinds:
            path = Path(tmp) / f"bench_{kind}.mcap"
            frames = make_frames(rig, args.frames, args.points, kind)
            _, _, w_write = timed(lambda p=path, f=frames: write_log(p, rig, f, encoding="ros2", compression="zstd",
                                                                     image_format=args.image_format))
            size = path.stat().st_size
            raw_bytes = args.frames * (len(rig.cameras) * 640 * 320 * 3 + args.points * 16)
            best: dict[str, tuple[float, float, int]] = {}
            for _ in range(args.repeat):
                log = open_log(path, validate_crcs=not args.no_crc)
                _, c, w = timed(log.inventory)
                best["inventory"] = min(best.get("inventory", (1e9, 1e9, 0)), (c, w, 0))
                rep, c, w = timed(lambda log=log: sync(log, rig))
                best["sync only"] = min(best.get("sync only", (1e9, 1e9, 0)), (c, w, rep.frames_synced))
                n, c, w = timed(lambda log=log: sum(1 for _ in iter_frames(log, rig)))
                best["decode+sync"] = min(best.get("decode+sync", (1e9, 1e9, 0)), (c, w, n))
            for phase, (c, w, n) in best.items():
                rows.append((kind, phase, size, raw_bytes, c, w, n))
            print(f"wrote {path.name}: {args.frames} frames, {size / 1e6:.1f} MB in {w_write:.2f} s")

    print()
    print(f"{'images':<7} {'pass':<12} {'file MB':>8} {'raw MB':>7} {'cpu s':>7} {'wall s':>7} {'MB/s/core':>10} "
          f"{'raw MB/s':>9} {'frames':>6} {'frames/s':>9}")
    for kind, phase, size, raw, c, w, n in rows:
        fps = f"{n / c:9.1f}" if n else f"{'':>9}"
        print(f"{kind:<7} {phase:<12} {size / 1e6:8.1f} {raw / 1e6:7.1f} {c:7.3f} {w:7.3f} {size / 1e6 / c:10.0f} "
              f"{raw / 1e6 / c:9.0f} {n if n else '':>6} {fps}")


if __name__ == "__main__":
    main()
