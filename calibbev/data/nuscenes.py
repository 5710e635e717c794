"""nuScenes v1.0 reader: keyframe samples with LIDAR_TOP and the six cameras, straight from the JSON tables.

Why not nuscenes-devkit: ``pip install nuscenes-devkit`` (1.2.0) would downgrade numpy to 1.26 and
opencv-python-headless to 4.11 in our environment (it pins them), so it does not install cleanly beside our stack
(the project's dependency ranges must install together). Reading the seven tables we need with :mod:`json` is
short, and lets us raise our own errors.

Layout (``root`` = the dataset folder)::

    <version>/scene.json sample.json sample_data.json calibrated_sensor.json sensor.json ego_pose.json log.json
    samples/<CHANNEL>/<file>     keyframe files (JPEG images, LIDAR_TOP .pcd.bin = float32 x5: x, y, z, intensity, ring)
    sweeps/<CHANNEL>/<file>      non-keyframe files (not read: frames are keyframes only)

Per sample (a keyframe), one :class:`~calibbev.data.frame.Frame`: the LIDAR_TOP sweep (x, y, z, intensity; the ring
index is dropped) stamped with its own time, and each camera's keyframe image with its own time (they differ by up to
~40 ms: the cameras fire as the LiDAR sweeps past them). Sensor ids are the channels (``CAM_FRONT``..., ``LIDAR_TOP``).

The rig: ``calibrated_sensor`` records are sensor-in-ego poses (``ego_T_sensor``, quaternion w, x, y, z), so the ego
(vehicle) frame is the rig's base frame and each sensor's extrinsic is its record's pose; the LiDAR->camera
extrinsic is ``inv(ego_T_cam) @ ego_T_lidar`` (= ``rig.T(cam, "LIDAR_TOP")``). Ego motion between the sweep and image
stamps is *not* folded in (docs/DATA_READERS.md, "nuScenes v1.0"): tools that do (mmdetection3d's ``lidar2cam``)
differ by up to ~0.4 m. The ego poses of each sample_data are in ``frame.meta["global_T_ego"]`` for those who want
to compensate it themselves.
Calibrations differ between logs (vehicles, recording days), so each frame carries its own ``gt_rig``; the source's
``rig`` is the first frame's.

Splits: nuScenes splits by scene name. :func:`nuscenes_splits` returns the official lists (train 700, val 150,
test 150, mini_train 8, mini_val 2), copied from the devkit's ``splits.py`` into ``nuscenes_splits.json``; the mini
lists are also embedded here. A user split file (JSON ``{"name": ["scene-0001", ...]}``) works too.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from calibbev.data.ego_motion import CAMERA_POSE_KEY, POSE_KEY
from calibbev.data.files import DecodeLimits, read_cloud, read_image, read_image_size
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import BadInputError, CorruptFileError, InsufficientDataError, NotFoundError
from calibbev.geometry import make_se3, quat_to_matrix
from calibbev.rig import Extrinsic, Intrinsics, Rig, Rotation, Sensor, Translation

NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NUSCENES_LIDAR = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")
#: The official mini splits (v1.0-mini), verbatim from the devkit.
MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
                   "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}
SPLITS_FILE = Path(__file__).with_name("nuscenes_splits.json")
_EXPECTED_SPLIT_SIZES = {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
DATASET_LIMITS = DecodeLimits(max_bytes=1 << 30, max_points=20_000_000)


# ----------------------------------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------------------------------


def load_split_file(path: str | Path) -> dict[str, tuple[str, ...]]:
    """A split file: a JSON object whose list-valued keys are split names -> scene names (other keys are ignored)."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"split file not found: {p}")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CorruptFileError(f"{p}: expected a JSON object {{split name: [scene names]}}")
    out: dict[str, tuple[str, ...]] = {}
    for k, v in data.items():
        if isinstance(v, list):
            if not all(isinstance(s, str) for s in v):
                raise CorruptFileError(f"{p}: split {k!r} must be a list of scene names (strings)")
            out[k] = tuple(v)
    if not out:
        raise CorruptFileError(f"{p}: no split lists")
    return out


@lru_cache(maxsize=1)
def nuscenes_splits() -> dict[str, tuple[str, ...]]:
    """The official scene splits: ``train``, ``val``, ``test``, ``mini_train``, ``mini_val``."""
    splits = load_split_file(SPLITS_FILE)
    for name, n in _EXPECTED_SPLIT_SIZES.items():
        if len(splits.get(name, ())) != n:
            raise CorruptFileError(f"{SPLITS_FILE}: split {name!r} should have {n} scenes")
    for name, scenes in MINI_SPLITS.items():
        if splits[name] != scenes:
            raise CorruptFileError(f"{SPLITS_FILE}: split {name!r} differs from the embedded official list")
    return splits


# ----------------------------------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------------------------------


def _load_table(folder: Path, name: str) -> list[dict[str, Any]]:
    p = folder / f"{name}.json"
    if not p.is_file():
        raise NotFoundError(f"nuScenes table not found: {p}")
    try:
        data = json.loads(p.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise CorruptFileError(f"{p}: expected a JSON list of records")
    return data


def _index(records: list[dict[str, Any]], table: str) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for i, r in enumerate(records):
        tok = r.get("token")
        if not isinstance(tok, str):
            raise CorruptFileError(f"{table}.json record {i}: no string 'token'")
        if tok in out:
            raise CorruptFileError(f"{table}.json: duplicate token {tok}")
        out[tok] = r
    return out


def _field(rec: Mapping[str, Any], key: str, table: str) -> Any:
    if key not in rec:
        raise CorruptFileError(f"{table}.json record {rec.get('token', '?')}: missing {key!r}")
    return rec[key]


def _lookup(index: Mapping[str, dict[str, Any]], token: Any, table: str, referrer: str) -> dict[str, Any]:
    rec = index.get(token) if isinstance(token, str) else None
    if rec is None:
        raise CorruptFileError(f"{referrer} refers to {table} token {token!r}, which is not in {table}.json")
    return rec


def _pose(rec: Mapping[str, Any], table: str) -> tuple[Translation, Rotation]:
    t = _field(rec, "translation", table)
    q = _field(rec, "rotation", table)
    if not (isinstance(t, list) and len(t) == 3 and isinstance(q, list) and len(q) == 4):
        raise CorruptFileError(f"{table}.json record {rec.get('token')}: translation must have 3 values and "
                               "rotation 4 (w, x, y, z)")
    try:
        return (Translation(x=t[0], y=t[1], z=t[2]), Rotation(qw=q[0], qx=q[1], qy=q[2], qz=q[3]))
    except ValueError as exc:
        raise CorruptFileError(f"{table}.json record {rec.get('token')}: bad pose ({exc})") from None


def _pose_matrix(rec: Mapping[str, Any], table: str) -> np.ndarray:
    t, q = _pose(rec, table)
    return make_se3(quat_to_matrix(q.as_wxyz()), t.as_array())


# ----------------------------------------------------------------------------------------------------------------------
# Source
# ----------------------------------------------------------------------------------------------------------------------


class NuScenesSource:
    """Keyframe samples of a nuScenes v1.0 dataset folder.

    Args:
        root: dataset folder (holds ``<version>/``, ``samples/``, ``sweeps/``).
        version: table folder name (``v1.0-mini``, ``v1.0-trainval``, ``v1.0-test``).
        split: a split name: one of :func:`nuscenes_splits` or, with ``split_file``, of that file.
        scenes: scene names to read (in this order); combined with ``split``, the intersection.
        split_file: a user split file (see :func:`load_split_file`).
        cameras: camera channels to read (default the six).

    Scenes are read in ``scene.json`` order (or ``scenes`` order), samples in their ``next`` chain order. The
    tables are loaded on construction (for v1.0-trainval that is several GB of JSON, as with the devkit).
    """

    def __init__(
        self,
        root: str | Path,
        version: str = "v1.0-mini",
        split: str | None = None,
        scenes: Iterable[str] | None = None,
        split_file: str | Path | None = None,
        cameras: Iterable[str] = NUSCENES_CAMERAS,
    ) -> None:
        self.root = Path(root)
        self.version = version
        folder = self.root / version
        if not folder.is_dir():
            raise NotFoundError(f"nuScenes table folder not found: {folder}")
        self.cameras = tuple(cameras)
        tables = {t: _load_table(folder, t) for t in TABLES}
        self._sensor = _index(tables["sensor"], "sensor")
        self._calib = _index(tables["calibrated_sensor"], "calibrated_sensor")
        self._ego = _index(tables["ego_pose"], "ego_pose")
        self._log = _index(tables["log"], "log")
        self._sample = _index(tables["sample"], "sample")
        scene_recs = tables["scene"]
        _index(scene_recs, "scene")
        channels = {tok: _field(r, "channel", "sensor") for tok, r in self._sensor.items()}
        wanted = {*self.cameras, NUSCENES_LIDAR}
        # Keyframe sample_data by (sample token, channel); the other records (sweeps, radars) are not kept.
        self._sd: dict[tuple[str, str], dict[str, Any]] = {}
        for i, sd in enumerate(tables["sample_data"]):
            if not sd.get("is_key_frame", False):
                continue
            where = f"sample_data.json record {i} ({sd.get('token', '?')})"
            cs = _lookup(self._calib, _field(sd, "calibrated_sensor_token", "sample_data"), "calibrated_sensor",
                         where)
            sensor_tok = _field(cs, "sensor_token", "calibrated_sensor")
            if sensor_tok not in channels:
                raise CorruptFileError(f"calibrated_sensor {cs['token']} refers to sensor token {sensor_tok!r}, "
                                       "which is not in sensor.json")
            ch = channels[sensor_tok]
            if ch in wanted:
                key = (_field(sd, "sample_token", "sample_data"), ch)
                if key in self._sd:
                    raise CorruptFileError(f"{where}: sample {key[0]} has two keyframes of {ch}")
                self._sd[key] = sd
        del tables

        names = self._select_scenes(scene_recs, split, scenes, split_file)
        by_name = {_field(s, "name", "scene"): s for s in scene_recs}
        self._samples: list[tuple[dict[str, Any], str]] = []  # (scene record, sample token)
        for name in names:
            scene = by_name[name]
            tok = _field(scene, "first_sample_token", "scene")
            seen: set[str] = set()
            while tok:
                if tok in seen:
                    raise CorruptFileError(f"scene {name}: the sample 'next' chain has a cycle at {tok}")
                seen.add(tok)
                sample = _lookup(self._sample, tok, "sample", f"scene {name}")
                if sample.get("scene_token") != scene["token"]:
                    raise CorruptFileError(f"sample {tok} is in scene {name}'s chain but names scene "
                                           f"{sample.get('scene_token')}")
                self._samples.append((scene, tok))
                tok = sample.get("next", "")
        if not self._samples:
            raise InsufficientDataError(f"{folder}: the selected scenes ({', '.join(names)}) have no samples")
        self._rigs: dict[tuple[str, ...], Rig] = {}
        self.rig: Rig = self.rig_for_sample(self._samples[0][1])

    def _select_scenes(
        self, scene_recs: list[dict[str, Any]], split: str | None, scenes: Iterable[str] | None,
        split_file: str | Path | None,
    ) -> list[str]:
        available = [_field(s, "name", "scene") for s in scene_recs]
        names = list(available)
        if split is not None:
            splits = load_split_file(split_file) if split_file is not None else nuscenes_splits()
            if split not in splits:
                raise BadInputError(f"unknown split {split!r}; expected one of {', '.join(splits)}")
            members = set(splits[split])
            names = [n for n in names if n in members]
            if not names:
                raise InsufficientDataError(f"none of the {len(members)} scenes of split {split!r} is in "
                                            f"{self.version} (it has {len(available)} scenes); check the version")
        elif split_file is not None:
            raise BadInputError("split_file needs split (the name of a list in the file)")
        if scenes is not None:
            requested = list(scenes)
            unknown = [s for s in requested if s not in available]
            if unknown:
                raise NotFoundError(f"scenes not in {self.version}: {', '.join(unknown)}")
            keep = set(names)
            names = [s for s in requested if s in keep]
            if not names:
                raise InsufficientDataError(f"none of the requested scenes is in split {split!r}")
        return names

    # -- rig -----------------------------------------------------------------------------------------------------------

    def _sample_data(self, sample_token: str) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        lidar = self._sd.get((sample_token, NUSCENES_LIDAR))
        if lidar is None:
            raise CorruptFileError(f"sample {sample_token} has no {NUSCENES_LIDAR} keyframe in sample_data.json")
        cams = {c: self._sd[(sample_token, c)] for c in self.cameras if (sample_token, c) in self._sd}
        return lidar, cams

    def rig_for_sample(self, sample_token: str) -> Rig:
        """The rig of one sample, from its sample_data's calibrated_sensor records (cached per record set)."""
        lidar, cams = self._sample_data(sample_token)
        key = (lidar["calibrated_sensor_token"], *(cams[c]["calibrated_sensor_token"] for c in cams))
        rig = self._rigs.get(key)
        if rig is None:
            rig = self._build_rig(lidar, cams)
            self._rigs[key] = rig
        return rig

    def _build_rig(self, lidar: dict[str, Any], cams: dict[str, dict[str, Any]]) -> Rig:
        def extrinsic(cs: dict[str, Any]) -> Extrinsic:
            t, q = _pose(cs, "calibrated_sensor")
            return Extrinsic(parent="base_link", translation=t, rotation=q, source="calibrated")

        sensors = [Sensor(id=NUSCENES_LIDAR, type="lidar", frame_id=NUSCENES_LIDAR, topic=f"/{NUSCENES_LIDAR}",
                          extrinsic=extrinsic(self._calib[lidar["calibrated_sensor_token"]]))]
        for ch, sd in cams.items():
            cs = self._calib[sd["calibrated_sensor_token"]]
            K = np.asarray(_field(cs, "camera_intrinsic", "calibrated_sensor"), dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                raise CorruptFileError(f"calibrated_sensor.json record {cs['token']}: camera_intrinsic must be a "
                                       f"finite 3x3 matrix, got shape {K.shape}")
            w, h = int(sd.get("width") or 0), int(sd.get("height") or 0)
            if w <= 0 or h <= 0:  # older exports leave them 0: read the image header
                w, h = read_image_size(self._file(sd))
            sensors.append(Sensor(
                id=ch, type="camera", frame_id=ch, topic=f"/{ch}/image_rect_compressed",
                camera_info_topic=f"/{ch}/camera_info", intrinsics=Intrinsics.from_K(K, width=w, height=h),
                extrinsic=extrinsic(cs),
            ))
        return Rig(name=f"nuscenes-{self.version}", base_frame="base_link", sensors=sensors)

    # -- frames --------------------------------------------------------------------------------------------------------

    def _file(self, sd: dict[str, Any]) -> Path:
        name = _field(sd, "filename", "sample_data")
        rel = PurePosixPath(str(name))
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            raise CorruptFileError(f"sample_data {sd.get('token')}: filename {name!r} must be a relative path inside "
                                   "the dataset")
        return self.root.joinpath(*rel.parts)

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def sample_tokens(self) -> list[str]:
        return [tok for _, tok in self._samples]

    def __iter__(self) -> Iterator[Frame]:
        for k, (scene, tok) in enumerate(self._samples):
            yield self._load(scene, tok, k)

    def __getitem__(self, i: int) -> Frame:
        """Random access to keyframe ``i`` (training shuffles)."""
        scene, tok = self._samples[i]
        return self._load(scene, tok, i % len(self._samples))

    def _load(self, scene: dict[str, Any], sample_token: str, index: int) -> Frame:
        lidar, cams = self._sample_data(sample_token)
        rig = self.rig_for_sample(sample_token)
        dc = read_cloud(self._file(lidar), point_fields=5, on_nonfinite="drop", limits=DATASET_LIMITS)
        stamp = int(_field(lidar, "timestamp", "sample_data")) * 1000
        images = {ch: CameraImage(read_image(self._file(sd), DATASET_LIMITS),
                                  int(_field(sd, "timestamp", "sample_data")) * 1000)
                  for ch, sd in cams.items()}
        global_T_ego = {}
        for ch, sd in [(NUSCENES_LIDAR, lidar), *cams.items()]:
            ego = _lookup(self._ego, _field(sd, "ego_pose_token", "sample_data"), "ego_pose",
                          f"sample_data {sd.get('token')}")
            global_T_ego[ch] = _pose_matrix(ego, "ego_pose").tolist()
        log = _lookup(self._log, _field(scene, "log_token", "scene"), "log", f"scene {scene.get('name')}")
        frame = Frame(
            timestamp_ns=stamp,
            images=images,
            clouds={NUSCENES_LIDAR: LidarSweep(dc.points, stamp)},
            gt_rig=rig,
            index=index,
            meta={
                "dataset": "nuscenes", "version": self.version, "scene": scene.get("name"),
                "log": log.get("logfile"), "sample_token": sample_token,
                "files": {NUSCENES_LIDAR: lidar["filename"], **{ch: sd["filename"] for ch, sd in cams.items()}},
                "missing_cameras": [c for c in self.cameras if c not in cams],
                "nonfinite_dropped": {NUSCENES_LIDAR: dc.n_nonfinite},
                "global_T_ego": global_T_ego,
                # the ego poses at the LiDAR's and each camera's own stamp: the engine moves each camera's view to
                # the sweep's instant with them (calibbev.data.ego_motion.POSE_KEY)
                POSE_KEY: global_T_ego[NUSCENES_LIDAR],
                CAMERA_POSE_KEY: {ch: global_T_ego[ch] for ch in cams},
            },
        )
        frame.check_against(rig)
        return frame
