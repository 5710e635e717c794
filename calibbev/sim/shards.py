"""Dataset mode: render simulated frames once into compressed shards, read them back lazily for training.

Layout of a shard directory::

    manifest.json          what is where (written last, atomically: a directory without it is incomplete)
    shard-00000.npz        frames 0 .. F-1
    shard-00001.npz        ...

Each shard is an ``np.savez`` archive (zip, stored) of, per frame slot ``i`` of the shard:

* ``"{i}/image/{camera_id}"``: the encoded image, a 1-D uint8 array (JPEG or PNG bytes, RGB content);
* ``"{i}/points/{lidar_id}"``: the sweep, ``(P, 4)`` float32 (x, y, z, intensity) in the LiDAR frame.

Images are already compressed and float32 point clouds barely compress, so the archive is not deflated again
(savez_compressed costs time for ~5 % on clouds). The manifest holds the format tag and version, the simulator
configuration, the rigs (deduplicated; with jitter each sequence has its own) and one entry per frame: its shard and
slot, rig index, scene seed, sequence and position in it, stamps and ``world_T_rig``; and one entry per shard: its
file name, frame count, size in bytes and SHA-256 (checked when the shard is first read).

Frames come in sequences of ``frames_per_scene`` consecutive frames of one drive; sequence ``q`` uses scene seed
``derive_seed(seed, q)``, starts ``q * SEQUENCE_SPACING_NS`` (one hour) after ``config.start_time_ns`` so that stamps
never repeat, and, with jitter, uses a rig drawn by :func:`calibbev.sim.jitter.jitter_rig` from a generator seeded
by ``(seed, q)``. With domain randomisation (``randomise=True``) sequence ``q`` also renders with its own
configuration, :func:`calibbev.sim.randomise.randomised` of the given one from a generator seeded by ``(seed, q)``;
the manifest then lists each sequence's configuration under ``sequence_configs``.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import ConfigDict, Field

from calibbev import __version__
from calibbev.config_model import ConfigModel
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import BadInputError, CalibBEVError, CorruptFileError, NotFoundError, UnsupportedFormatError
from calibbev.rig import Rig
from calibbev.sim.config import SimConfig
from calibbev.sim.jitter import jitter_rig
from calibbev.sim.randomise import randomised
from calibbev.sim.simulate import simulate
from calibbev.util import sha256_file

SEQUENCE_SPACING_NS = 3600 * 10**9  # drive q starts q hours after config.start_time_ns, so stamps never repeat
FORMAT = "calibbev-sim-shards"
VERSION = 1
MANIFEST = "manifest.json"
ImageCodec = Literal["jpeg", "png"]


class JitterSpec(ConfigModel):
    """Bounds of the per-sequence rig jitter (see :func:`calibbev.sim.jitter.jitter_rig`, which checks the same)."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True, allow_inf_nan=False)

    placement_m: float = Field(0.05, ge=0.0)  # each translation axis moves by U(-this, this) metres
    angle_deg: float = Field(1.0, ge=0.0)  # each sensor turns by up to this many degrees (about a random axis)
    focal_frac: float = Field(0.03, ge=0.0, lt=0.5)  # fx and fy scale by 1 + U(-this, this)
    principal_frac: float = Field(0.02, ge=0.0, lt=0.25)  # cx, cy move by up to this fraction of the width, height
    jitter_lidars: bool = True  # move the LiDARs too (else only the cameras)


def derive_seed(seed: int, sequence: int) -> int:
    """The scene seed of sequence ``sequence`` of a shard set made with ``seed`` (a 32-bit value)."""
    return int(np.random.SeedSequence([int(seed), int(sequence)]).generate_state(1)[0])


def shard_name(i: int) -> str:
    return f"shard-{i:05d}.npz"


def encode_image(rgb: np.ndarray, codec: ImageCodec, jpeg_quality: int = 95) -> np.ndarray:
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise BadInputError(f"could not encode a {rgb.shape} image as {codec}")
    return buf.reshape(-1)



def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_shards(
    out_dir: str | Path, rig: Rig, n_frames: int, seed: int, *, frames_per_shard: int = 32,
    frames_per_scene: int = 20, jitter: JitterSpec | None = None, config: SimConfig | None = None,
    image_codec: ImageCodec = "jpeg", jpeg_quality: int = 95, progress: Callable[[int], None] | None = None,
    randomise: bool = False,
) -> Path:
    """Render ``n_frames`` frames into shards under ``out_dir``; return the manifest's path.

    Args:
        rig: the rig to simulate (the base of the jitter, if any).
        frames_per_shard: frames per ``.npz`` file.
        frames_per_scene: consecutive frames per drive; every drive has its own scene seed (and jittered rig).
        jitter: per-sequence rig jitter bounds, or None for the rig as given.
        image_codec, jpeg_quality: how images are stored ("png" is lossless).
        progress: called with the number of frames finished so far, after each frame.
        randomise: domain randomisation: every drive draws its own configuration from ``config``
            (:func:`calibbev.sim.randomise.randomised`, seeded by ``(seed, drive)``); off: every drive uses ``config``.
    """
    cfg = config or SimConfig()
    for name, v in (("n_frames", n_frames), ("frames_per_shard", frames_per_shard),
                    ("frames_per_scene", frames_per_scene)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (0 if name == "n_frames" else 1):
            raise BadInputError(f"write_shards: {name} must be an int >= {0 if name == 'n_frames' else 1}, got {v!r}")
    if image_codec not in ("jpeg", "png"):
        raise UnsupportedFormatError(f"write_shards: image_codec must be 'jpeg' or 'png', got {image_codec!r}")
    if not 1 <= jpeg_quality <= 100:
        raise BadInputError(f"write_shards: jpeg_quality must be in 1..100, got {jpeg_quality}")
    if not isinstance(randomise, bool):
        raise BadInputError(f"write_shards: randomise must be a bool, got {randomise!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST).exists():
        (out / MANIFEST).unlink()  # the directory is incomplete until the new manifest is written

    rigs: list[dict[str, Any]] = []
    rig_index: dict[str, int] = {}
    frames_meta: list[dict[str, Any]] = []
    shards: list[dict[str, Any]] = []
    seq_configs: list[dict[str, Any]] = []
    buf: dict[str, np.ndarray] = {}
    slot = 0

    def flush() -> None:
        nonlocal buf, slot
        if not slot:
            return
        name = shard_name(len(shards))
        bio = io.BytesIO()
        np.savez(bio, **buf)
        _atomic_write_bytes(out / name, bio.getvalue())
        shards.append({"file": name, "frames": slot, "bytes": (out / name).stat().st_size,
                       "sha256": sha256_file(out / name)})
        buf, slot = {}, 0

    done = 0
    n_seq = -(-n_frames // frames_per_scene)
    for q in range(n_seq):
        scene_seed = derive_seed(seed, q)
        seq_rig = rig if jitter is None else jitter_rig(rig, np.random.default_rng([int(seed), int(q), 17]),
                                                         **jitter.to_dict())
        key = seq_rig.to_json(indent=None)
        if key not in rig_index:
            rig_index[key] = len(rigs)
            rigs.append(seq_rig.to_dict())
        n_here = min(frames_per_scene, n_frames - done)
        drive_cfg = randomised(cfg, np.random.default_rng([int(seed), int(q), 23])) if randomise else cfg
        seq_cfg = drive_cfg.replace(start_time_ns=cfg.start_time_ns + q * SEQUENCE_SPACING_NS)
        if randomise:
            seq_configs.append(drive_cfg.to_dict())
        for f in simulate(seq_rig, n_here, scene_seed, seq_cfg):
            for cid, im in f.images.items():
                buf[f"{slot}/image/{cid}"] = encode_image(im.image, image_codec, jpeg_quality)
            for lid, sw in f.clouds.items():
                buf[f"{slot}/points/{lid}"] = sw.points
            frames_meta.append({
                "shard": len(shards), "slot": slot, "rig": rig_index[key], "scene_seed": scene_seed, "sequence": q,
                "frame_in_sequence": f.index, "timestamp_ns": f.timestamp_ns, "time_s": f.meta["time_s"],
                "image_stamps": {c: im.stamp_ns for c, im in f.images.items()},
                "cloud_stamps": {c: sw.stamp_ns for c, sw in f.clouds.items()},
                "world_T_rig": f.meta["world_T_rig"],
            })
            slot += 1
            done += 1
            if slot == frames_per_shard:
                flush()
            if progress is not None:
                progress(done)
    flush()
    manifest = {
        "format": FORMAT, "version": VERSION, "created_by": f"calibbev {__version__}", "seed": int(seed),
        "n_frames": int(n_frames), "frames_per_shard": int(frames_per_shard), "frames_per_scene": int(frames_per_scene),
        "image_codec": image_codec, "jpeg_quality": int(jpeg_quality),
        "jitter": None if jitter is None else jitter.to_dict(), "config": cfg.to_dict(),
        "cameras": [s.id for s in rig.cameras], "lidars": [s.id for s in rig.lidars],
        "rigs": rigs, "shards": shards, "frames": frames_meta,
    }
    if randomise:  # only then, so a manifest without randomisation is byte for byte what it was
        manifest["domain_randomisation"] = True
        manifest["sequence_configs"] = seq_configs
    _atomic_write_bytes(out / MANIFEST, json.dumps(manifest, indent=1).encode("utf-8"))
    return out / MANIFEST


def _need(d: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise CorruptFileError(f"{where}: missing key {key!r}")
    v = d[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise CorruptFileError(f"{where}: {key!r} must be {getattr(kind, '__name__', kind)}, got {type(v).__name__}")
    return v


class ShardDataset:
    """Random access to frames written by :func:`write_shards`.

    ``len(ds)`` frames; ``ds[i]`` decodes frame ``i`` (its shard is read whole, checked against its SHA-256 and kept
    in an LRU of ``cache_shards`` shards, so sequential or shard-grouped access reads each file once). Broken or
    inconsistent files raise :class:`CorruptFileError` naming the file and the problem.
    """

    def __init__(self, out_dir: str | Path, *, cache_shards: int = 2, verify: bool = True) -> None:
        self.dir = Path(out_dir)
        self.verify = verify
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = max(1, int(cache_shards))
        path = self.dir / MANIFEST
        if not self.dir.is_dir():
            raise NotFoundError(f"shard directory not found: {self.dir}")
        if not path.is_file():
            raise NotFoundError(f"{path} not found: not a shard directory, or its writer did not finish")
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CorruptFileError(f"{path}: not valid JSON: {exc}") from None
        where = str(path)
        if _need(m, "format", str, where) != FORMAT:
            raise UnsupportedFormatError(f"{path}: format is {m['format']!r}, expected {FORMAT!r}")
        if _need(m, "version", int, where) != VERSION:
            raise UnsupportedFormatError(f"{path}: version {m['version']} is not supported (this reader: {VERSION})")
        self.manifest = m
        self.image_codec = _need(m, "image_codec", str, where)
        shards = _need(m, "shards", list, where)
        frames = _need(m, "frames", list, where)
        rigs = _need(m, "rigs", list, where)
        try:
            self.rigs = [Rig.parse(r) for r in rigs]
        except CalibBEVError as exc:
            raise CorruptFileError(f"{path}: rigs: {exc}") from None
        self.shards = []
        for i, s in enumerate(shards):
            w = f"{where}: shards[{i}]"
            self.shards.append({"file": _need(s, "file", str, w), "frames": _need(s, "frames", int, w),
                                "bytes": _need(s, "bytes", int, w), "sha256": _need(s, "sha256", str, w)})
            if "/" in s["file"] or "\\" in s["file"] or s["file"].startswith("."):
                raise CorruptFileError(f"{w}: file name {s['file']!r} is not a plain file name")
        self.frames = []
        for i, f in enumerate(frames):
            w = f"{where}: frames[{i}]"
            sh, sl, ri = _need(f, "shard", int, w), _need(f, "slot", int, w), _need(f, "rig", int, w)
            _need(f, "timestamp_ns", int, w)
            if not 0 <= sh < len(self.shards):
                raise CorruptFileError(f"{w}: shard {sh} is not among the {len(self.shards)} shards")
            if not 0 <= sl < self.shards[sh]["frames"]:
                raise CorruptFileError(f"{w}: slot {sl} is outside shard {sh} ({self.shards[sh]['frames']} frames)")
            if not 0 <= ri < len(self.rigs):
                raise CorruptFileError(f"{w}: rig {ri} is not among the {len(self.rigs)} rigs")
            self.frames.append(f)
        if _need(m, "n_frames", int, where) != len(self.frames):
            raise CorruptFileError(f"{path}: n_frames is {m['n_frames']} but {len(self.frames)} frames are listed")

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def rig_of(self, i: int) -> Rig:
        """The ground-truth rig of frame ``i``."""
        return self.rigs[self.frames[self._index(i)]["rig"]]

    def _index(self, i: int) -> int:
        n = len(self.frames)
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(i).__name__}")
        j = int(i) + n if i < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"frame {i} is out of range for a shard set of {n} frames ({self.dir})")
        return j

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        info = self.shards[k]
        path = self.dir / info["file"]
        if not path.is_file():
            raise CorruptFileError(f"{path}: listed in the manifest but missing")
        size = path.stat().st_size
        if size != info["bytes"]:
            raise CorruptFileError(f"{path}: {size} bytes, the manifest says {info['bytes']} (truncated or replaced)")
        if self.verify and sha256_file(path) != info["sha256"]:
            raise CorruptFileError(f"{path}: SHA-256 does not match the manifest (the file is corrupted)")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {name: z[name] for name in z.files}
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
            raise CorruptFileError(f"{path}: cannot read the archive: {exc}") from None
        self._cache[k] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> Frame:
        j = self._index(i)
        f = self.frames[j]
        rig = self.rigs[f["rig"]]
        arrays = self._shard(f["shard"])
        path = self.dir / self.shards[f["shard"]]["file"]
        slot = f["slot"]
        stamps_i = f.get("image_stamps", {})
        stamps_c = f.get("cloud_stamps", {})
        images: dict[str, CameraImage] = {}
        for cam in rig.cameras:
            key = f"{slot}/image/{cam.id}"
            if key not in arrays:
                raise CorruptFileError(f"{path}: missing array {key!r} (frame {j})")
            buf = arrays[key]
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.dtype == np.uint8 and buf.ndim == 1 else None
            assert cam.intrinsics is not None
            want = (cam.intrinsics.height, cam.intrinsics.width, 3)
            if img is None:
                raise CorruptFileError(f"{path}: {key!r} is not a decodable {self.image_codec} image (frame {j})")
            if img.shape != want:
                raise CorruptFileError(f"{path}: {key!r} decodes to {img.shape}, the rig says {want} (frame {j})")
            images[cam.id] = CameraImage(np.ascontiguousarray(img[:, :, ::-1]),
                                         int(stamps_i.get(cam.id, f["timestamp_ns"])))
        clouds: dict[str, LidarSweep] = {}
        for lid in rig.lidars:
            key = f"{slot}/points/{lid.id}"
            if key not in arrays:
                raise CorruptFileError(f"{path}: missing array {key!r} (frame {j})")
            pts = arrays[key]
            if pts.ndim != 2 or pts.shape[1] != 4 or pts.dtype != np.float32:
                raise CorruptFileError(f"{path}: {key!r} is {pts.shape} {pts.dtype}, expected (P, 4) float32")
            try:
                clouds[lid.id] = LidarSweep(pts, int(stamps_c.get(lid.id, f["timestamp_ns"])))
            except BadInputError as exc:
                raise CorruptFileError(f"{path}: {key!r}: {exc}") from None
        meta = {k: f[k] for k in ("scene_seed", "sequence", "frame_in_sequence", "time_s", "world_T_rig") if k in f}
        meta["source"] = "calibbev.sim.shards"
        meta["shard"] = str(path)
        return Frame(timestamp_ns=int(f["timestamp_ns"]), images=images, clouds=clouds, gt_rig=rig, index=j,
                     meta=meta)
