"""Data specs: one string names a data source for ``calibbev train`` and ``calibbev evaluate``.

=================================  ==========================================================================
spec                               frames
=================================  ==========================================================================
``synthetic[:RIG_JSON]``           the simulator on ``RIG_JSON`` (default ``rigs/synthetic_surround6.json``);
                                   rendered once into shards under a cache folder and reused. ``train`` uses
                                   scene seeds from ``seed`` with rig jitter; ``val`` and ``test`` use
                                   disjoint seed ranges (``seed + 1_000_003``, ``seed + 2_000_006``) on the
                                   rig as given.
``kitti:ROOT``                     KITTI odometry (``ROOT/sequences``; train = 00-08, val/test = 09-10) or the
                                   object layout (train = ``training``, val/test = ``testing``)
``nuscenes:ROOT[:VERSION]``        nuScenes keyframes (default ``v1.0-trainval``; train/val/test splits)
``mcap:LOG[:GT_RIG_JSON]``         a log; the ground truth is ``GT_RIG_JSON``, else the rig embedded in the log
``kitti_raw:DRIVE``                one KITTI raw drive (``DRIVE/velodyne_points``; the colour cameras
                                   ``image_02`` and, when present, ``image_03``; calib files in ``DRIVE`` or its
                                   parent), :class:`~calibbev.data.kitti_raw.KittiRawSource`
``dgp:PATH``                       a DGP scene folder or scene JSON (:class:`~calibbev.data.dgp.DgpSceneSource`),
                                   or a dataset (a ``scene_dataset*.json`` or the folder holding one): all the
                                   scenes it lists, in order (:class:`~calibbev.data.dgp.DgpDatasetSource`)
``opencalib:ROOT``                 every OpenCalib ``lidar2camera`` sample under ``ROOT``
                                   (:class:`~calibbev.data.opencalib.OpenCalibSource`)
=================================  ==========================================================================

``kitti_raw``, ``dgp`` and ``opencalib`` are small real-data sets for benchmarks: each is **one split**, so
``train``, ``val`` and ``test`` all open the same frames (do not train and evaluate on one of them and call it
held out).

Every opened spec is a :class:`FrameDataset`: ``len(ds)``, ``ds[i] -> Frame`` (random access, for shuffling) with
``frame.gt_rig`` set, and ``ds.rig`` (a representative rig).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

from calibbev.config_model import ConfigModel
from calibbev.data.frame import Frame
from calibbev.errors import BadInputError, NotFoundError
from calibbev.rig import Rig

DEFAULT_SYNTHETIC_RIG = Path(__file__).resolve().parents[2] / "rigs" / "synthetic_surround6.json"
VAL_SEED_OFFSET = 1_000_003
Split = Literal["train", "val", "test"]
KINDS = ("synthetic", "kitti", "nuscenes", "mcap", "kitti_raw", "dgp", "opencalib")
#: Kinds whose data is one split: every split name opens the same frames.
ONE_SPLIT_KINDS = ("kitti_raw", "dgp", "opencalib")


class FrameDataset(Protocol):
    rig: Rig

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...


@dataclass(frozen=True)
class DataSpec:
    kind: str
    path: str | None = None  # rig JSON (synthetic), dataset root (kitti, nuscenes, kitti_raw, dgp, opencalib), log
    extra: str | None = None  # nuScenes version, or the mcap ground-truth rig

    def __str__(self) -> str:
        return ":".join(p for p in (self.kind, self.path, self.extra) if p)


def parse_data_spec(text: str) -> DataSpec:
    """Parse ``kind[:path[:extra]]`` (see the module docstring); errors name the accepted forms."""
    if not isinstance(text, str) or not text.strip():
        raise BadInputError("empty data spec; expected synthetic[:RIG_JSON], kitti:ROOT, nuscenes:ROOT[:VERSION], "
                            "mcap:LOG[:GT_RIG_JSON], kitti_raw:DRIVE, dgp:PATH or opencalib:ROOT")
    kind, _, rest = text.strip().partition(":")
    if kind not in KINDS:
        raise BadInputError(f"unknown data source {kind!r} in {text!r}; expected one of {', '.join(KINDS)}")
    if kind == "synthetic":
        return DataSpec("synthetic", rest or None)
    if not rest:
        raise BadInputError(f"data spec {text!r} needs a path: {kind}:PATH")
    if kind in ("kitti", *ONE_SPLIT_KINDS):
        return DataSpec(kind, rest)
    head, sep, tail = rest.rpartition(":")
    if kind == "nuscenes":
        if sep and tail.startswith("v1.0"):
            return DataSpec("nuscenes", head, tail)
        return DataSpec("nuscenes", rest, "v1.0-trainval")
    if sep and tail.endswith(".json"):  # mcap:LOG:GT.json
        return DataSpec("mcap", head, tail)
    return DataSpec("mcap", rest)


class SyntheticOptions(ConfigModel):
    """How the synthetic source is rendered and cached."""

    train_frames: int = 2000  # frames rendered for training (each reused with fresh perturbations)
    val_frames: int = 200  # held-out frames (disjoint scene seeds)
    frames_per_scene: int = 20  # consecutive frames of one drive (one scene, one rig jitter)
    frames_per_shard: int = 32  # frames per shard file
    seed: int = 0  # scene seed of the train split (val and test are offset from it)
    jitter_placement_m: float = 0.05  # rig variations in training: camera placement (m) ...
    jitter_angle_deg: float = 1.0  # ... camera angle (degrees) ...
    jitter_focal_frac: float = 0.03  # ... and focal length (fraction)
    workers: int = 1  # render processes (shard sets rendered in parallel)
    # domain randomisation of the training split: each drive renders with its own camera / LiDAR model
    # (calibbev.sim.randomise.randomised; beam preset, vignetting, blur, hood, noise, dropouts, intensity scale); the
    # val and test splits stay on the default model, as they stay unjittered
    domain_randomisation: bool = False
    cache_dir: str | None = None  # default: <run dir>/cache


class ConcatFrames:
    """Several random-access frame datasets as one."""

    def __init__(self, parts: Sequence[FrameDataset]) -> None:
        if not parts:
            raise BadInputError("ConcatFrames needs at least one part")
        self.parts = list(parts)
        first = self.parts[0]
        self.rig = first.rig if hasattr(first, "rig") else first.rig_of(0)
        self._starts = []
        n = 0
        for p in self.parts:
            self._starts.append(n)
            n += len(p)
        self._n = n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self._n:
            raise IndexError(f"frame {i} out of range ({self._n})")
        for start, part in zip(reversed(self._starts), reversed(self.parts), strict=True):
            if i >= start:
                return part[i - start]
        raise AssertionError("unreachable")


class _WithGroundTruth:
    """Sets ``frame.gt_rig`` from ``rig_of(i)`` (or the dataset rig) when a reader did not."""

    def __init__(self, base: FrameDataset, rig_of: Callable[[int], Rig] | None = None) -> None:
        self.base = base
        self.rig = base.rig
        self._rig_of = rig_of

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> Frame:
        f = self.base[i]
        if self._rig_of is not None:
            f.gt_rig = self._rig_of(i)
        elif f.gt_rig is None:
            f.gt_rig = self.rig
        return f


class InMemoryFrames:
    """A streaming source read once into memory (MCAP logs used for training/evaluation; keep them small)."""

    def __init__(self, frames: list[Frame], rig: Rig) -> None:
        if not frames:
            raise BadInputError("the source yielded no frames")
        self.frames = frames
        self.rig = rig

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]


def _cache_key(rig: Rig, n: int, seed: int, jitter: dict | None, sim: dict) -> str:
    blob = json.dumps({"rig": rig.to_dict(), "n": n, "seed": seed, "jitter": jitter, "sim": sim}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _render_part(args: tuple) -> str:
    out_dir, rig_json, n, seed, fps, fpsh, jitter, randomise = args
    from calibbev.sim.shards import JitterSpec, write_shards

    rig = Rig.parse(rig_json)
    write_shards(out_dir, rig, n, seed, frames_per_shard=fpsh, frames_per_scene=fps,
                 jitter=JitterSpec(**jitter) if jitter else None, randomise=randomise)
    return out_dir


def synthetic_frames(rig: Rig, split: Split, opts: SyntheticOptions, cache_root: Path,
                     progress: Callable[[str], None] | None = None) -> FrameDataset:
    """Render (once) and open the synthetic frames of ``split``. Parts already in the cache are reused."""
    from calibbev.sim.shards import ShardDataset

    train = split == "train"
    n = opts.train_frames if train else opts.val_frames
    seed = {"train": opts.seed, "val": opts.seed + VAL_SEED_OFFSET, "test": opts.seed + 2 * VAL_SEED_OFFSET}[split]
    jitter = asdict_jitter(opts) if train else None
    randomise = bool(opts.domain_randomisation and train)
    # in the cache key only when on, so the renders cached before the option existed keep their keys
    sim_key = {"domain_randomisation": True} if randomise else {}
    workers = max(1, min(opts.workers, n // max(opts.frames_per_scene, 1) or 1))
    per = [n // workers + (1 if k < n % workers else 0) for k in range(workers)]
    jobs, dirs = [], []
    for k, nk in enumerate(per):
        if nk == 0:
            continue
        part_seed = seed * 1009 + k if workers > 1 else seed
        d = cache_root / f"{split}-{_cache_key(rig, nk, part_seed, jitter, sim_key)}"
        dirs.append(d)
        if not (d / "manifest.json").is_file():
            jobs.append((str(d), rig.to_json(), nk, part_seed, opts.frames_per_scene, opts.frames_per_shard, jitter,
                         randomise))
    if jobs:
        if progress:
            progress(f"rendering {sum(j[2] for j in jobs)} {split} frames into {cache_root} ({len(jobs)} process(es))")
        if len(jobs) == 1:
            _render_part(jobs[0])
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(len(jobs)) as pool:
                pool.map(_render_part, jobs)
    ds = ConcatFrames([ShardDataset(d) for d in dirs])  # shard frames carry their (jittered) rig as gt_rig
    ds.rig = rig
    return ds


def asdict_jitter(opts: SyntheticOptions) -> dict:
    return {"placement_m": opts.jitter_placement_m, "angle_deg": opts.jitter_angle_deg,
            "focal_frac": opts.jitter_focal_frac}


def open_frames(spec: DataSpec | str, split: Split, *, synthetic: SyntheticOptions | None = None,
                cache_dir: str | Path | None = None, progress: Callable[[str], None] | None = None,
                max_frames: int | None = None) -> FrameDataset:
    """Open the frames of ``split`` of a data spec (see the module docstring)."""
    spec = parse_data_spec(spec) if isinstance(spec, str) else spec
    if split not in ("train", "val", "test"):
        raise BadInputError(f"split must be train, val or test, got {split!r}")
    if spec.kind == "synthetic":
        rig = Rig.load(spec.path or DEFAULT_SYNTHETIC_RIG)
        opts = synthetic or SyntheticOptions()
        root = Path(opts.cache_dir or cache_dir or Path("var") / "cache" / "synthetic")
        return synthetic_frames(rig, split, opts, root, progress)
    path = Path(spec.path or "")
    if not path.exists():
        raise NotFoundError(f"{spec.kind} data not found: {path}")
    if spec.kind == "kitti":
        from calibbev.data.kitti import KittiObjectSource, KittiOdometrySource

        if (path / "sequences").is_dir():
            return _WithGroundTruth(KittiOdometrySource(path, split="train" if split == "train" else "test"))
        return _WithGroundTruth(KittiObjectSource(path, split="training" if split == "train" else "testing"))
    if spec.kind == "nuscenes":
        from calibbev.data.nuscenes import NuScenesSource

        version = spec.extra or "v1.0-trainval"
        ns_split = {"train": "train", "val": "val", "test": "test"}[split]
        if version.endswith("mini"):
            ns_split = {"train": "mini_train", "val": "mini_val", "test": "mini_val"}[split]
        return _WithGroundTruth(NuScenesSource(path, version=version, split=ns_split))
    if spec.kind in ONE_SPLIT_KINDS:
        return _one_split_frames(spec.kind, path)
    # mcap
    from calibbev.data.mcap_frames import McapFrameSource
    from calibbev.data.mcap_log import read_rig_metadata

    gt = Rig.load(spec.extra) if spec.extra else read_rig_metadata(path)
    if gt is None:
        raise BadInputError(f"{path}: the log carries no ground-truth rig; give one as mcap:LOG:GT_RIG_JSON")
    frames = []
    for f in McapFrameSource(path, gt):
        f.gt_rig = gt
        frames.append(f)
        if max_frames and len(frames) >= max_frames:
            break
    return InMemoryFrames(frames, gt)


def _one_split_frames(kind: str, path: Path) -> FrameDataset:
    """The frames of a one-split real-data set (``kitti_raw``, ``dgp``, ``opencalib``), whatever the split."""
    if kind == "kitti_raw":
        from calibbev.data.kitti_raw import KittiRawSource

        cams = [c for c in ("image_02", "image_03") if (path / c / "data").is_dir()] or ["image_02"]
        return _WithGroundTruth(KittiRawSource(path, cameras=cams))
    if kind == "dgp":
        from calibbev.data.dgp import open_dgp

        return _WithGroundTruth(open_dgp(path))
    from calibbev.data.opencalib import OpenCalibSource

    return _WithGroundTruth(OpenCalibSource(path))


__all__ = ["DataSpec", "FrameDataset", "SyntheticOptions", "open_frames", "parse_data_spec"]
