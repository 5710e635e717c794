"""Helpers shared by the MCAP tests: a small rig, hand-made frames, and ways to rewrite logs (no summary,
unchunked, damaged)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.rig import Rig

T0 = 1_700_000_000_000_000_000  # ns
W, H = 64, 48


def small_rig(rigs_dir: Path, width: int = W, height: int = H, n_cameras: int | None = None) -> Rig:
    """rigs/synthetic_surround6.json with every camera shrunk to ``width x height`` (and optionally fewer cameras)."""
    d = json.loads((rigs_dir / "synthetic_surround6.json").read_text())
    cams = [s for s in d["sensors"] if s["type"] == "camera"]
    if n_cameras is not None:
        keep = {s["id"] for s in cams[:n_cameras]}
        d["sensors"] = [s for s in d["sensors"] if s["type"] != "camera" or s["id"] in keep]
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["intrinsics"].update(width=width, height=height, fx=width * 0.8, fy=width * 0.8, cx=width / 2 - 0.5,
                                   cy=height / 2 + 0.25)
    return Rig.parse(d)


def make_frames(rig: Rig, n: int, seed: int = 0, period_ns: int = 100_000_000, n_points: int = 200,
                cam_offsets_ns: dict[str, int] | None = None) -> list[Frame]:
    """``n`` frames of random images and clouds; camera k is stamped ``k`` ms after the sweep unless
    ``cam_offsets_ns`` says otherwise."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        t = T0 + i * period_ns
        images = {}
        for k, c in enumerate(rig.cameras):
            intr = c.intrinsics
            assert intr is not None
            off = (cam_offsets_ns or {}).get(c.id, k * 1_000_000)
            images[c.id] = CameraImage(rng.integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8), t + off)
        clouds = {}
        for lid in rig.lidars:
            pts = rng.normal(0, 10, (n_points, 4)).astype(np.float32)
            pts[:, 3] = rng.uniform(0, 255, n_points)
            clouds[lid.id] = LidarSweep(pts, t)
        frames.append(Frame(t, images, clouds, index=i))
    return frames


def strip_summary(src: Path, dst: Path) -> Path:
    """Copy ``src`` up to the end of its data section and close it with a footer that says "no summary"."""
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        data = f.read()
        f.seek(0)
        footer_start = len(data) - 8 - (1 + 8 + 20)
        opcode, length, summary_start, _, _ = struct.unpack("<BQQQI", data[footer_start:footer_start + 29])
        assert opcode == 0x02 and length == 20 and summary_start > 0
        assert make_reader(f).get_summary() is not None
    footer = struct.pack("<BQQQI", 0x02, 20, 0, 0, 0)
    dst.write_bytes(data[:summary_start] + footer + b"\x89MCAP0\r\n")
    return dst


def rewrite(src: Path, dst: Path, *, summary: bool = True, chunked: bool = True, chunk_size: int = 1024 * 1024,
            compression: str = "zstd") -> Path:
    """Re-write every record of ``src`` with mcap's own Writer (summary and chunking switchable)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        hdr = r.get_header()
        kw = {} if summary else dict(index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                                     use_statistics=False, use_summary_offsets=False)
        w = Writer(out, chunk_size=chunk_size, compression=comp, use_chunking=chunked, **kw)
        w.start(profile=hdr.profile, library="calibbev-tests")
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in channel_ids:
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                        schema_ids.get(ch.schema_id, 0), ch.metadata)
            w.add_message(channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    return dst


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """``(chunk_start_offset, chunk_length)`` of every chunk, from the summary."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
        assert s is not None
        return sorted((c.chunk_start_offset, c.chunk_length) for c in s.chunk_indexes)
