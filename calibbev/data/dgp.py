"""DGP scenes (TRI-ML/dgp, the format DDAD ships in): samples of surround cameras and LiDARs, from the JSON files.

Why not TRI's ``dgp`` package: it is not on PyPI (the ``dgp`` there is an unrelated project) and installs from its
repository with generated protobuf classes; the three kinds of JSON file a scene needs are short to read with
:mod:`json`, and reading them ourselves lets us raise our own errors.

Layout (``scene_dir``; every ``filename`` is relative to it)::

    scene_<sha1>.json               "samples": [{"calibration_key", "datum_keys": [...], "id": {...}}, ...]
                                    "data": [{"key", "id": {"name", "timestamp"}, "datum": {"image": {...}} or
                                             {"point_cloud": {...}}}, ...]
    calibration/<calibration_key>.json   "names", "extrinsics", "intrinsics": parallel lists, one entry per sensor
    rgb/<CAMERA_xx>/<stamp>.jpg      image datums (``filename``, ``width``, ``height``, ``pose``)
    point_cloud/<LIDAR>/<stamp>.npz  point-cloud datums: array ``data`` (N, len(point_format)), ``point_format``
                                     e.g. ["X", "Y", "Z", "INTENSITY"], in the sensor's own frame

A dataset file (``scene_dataset_v1.0.json``: ``scene_splits`` -> ``{"filenames": [scene JSONs]}``) lists scenes;
:func:`dgp_scene_files` reads it and :class:`DgpDatasetSource` chains its scenes.

Frames: one per sample that has a point cloud, in the scene's order. The clouds are the sample's point-cloud datums
(sensor ids = datum names, e.g. ``LIDAR``), the images its image datums (``CAMERA_01``...), each stamped with its
own datum's timestamp (DDAD's cameras and LiDAR differ by up to ~0.1 s); ``frame.timestamp_ns`` is the first
LiDAR's. Each datum's world pose (``world_T_sensor`` at its own stamp) is kept in ``frame.meta["world_T_sensor"]``
for ego-motion compensation; the reader does not compensate.

The rig (one per calibration record): the **vehicle frame is the base** (``base_link``, DGP's "vehicle body
frame"), and each sensor's ``extrinsics`` entry is its pose in it (``vehicle_T_sensor``: maps sensor points into the
vehicle frame; named-key quaternion ``qw qx qy qz`` + translation), used as the extrinsic as given. DDAD's LiDAR
extrinsic is the identity: its cloud (the four Luminar-H2 scanners merged; not a ring scan) is in the vehicle
frame, whose origin is on the ground below the rear axle. DGP camera frames are **optical** (x right, y down,
z forward), like ours. Checked on the bundled scenes (tests/calibbev/data/test_dgp.py): the front camera's z axis
points along the vehicle's +x, ``world_T_camera`` equals ``world_T_lidar @ vehicle_T_camera`` to 0.04°, and the
LiDAR projects onto the road, trees and cars of all six cameras. Intrinsics are pinhole ``fx fy cx cy``; a non-zero
``skew``, or a distortion model other than Brown-Conrady ``k1 k2 p1 p2 k3`` (newer DGP files), is refused.

Timestamps: DGP stores ``google.protobuf.Timestamp`` values (RFC 3339 text in JSON, microsecond resolution), and
file names are the same number in microseconds. In the DGP test scenes those read as years 2463-2464, beyond what
int64 nanoseconds can hold (year 2262), with samples 1.0 s apart; read as 100 ns ticks, the same numbers are
2019-05-03 and 2019-06-27 daytime and 10 Hz, the rate DDAD's README gives for all its sensors. ``timestamps="auto"``
(the default) uses the Timestamp as written when it fits int64 nanoseconds, and reads the number as 100 ns ticks
when it does not (stamp_ns = µs-number x 100); ``frame.meta["timestamp_source"]`` says which (``"dgp_timestamp"``
or ``"dgp_100ns_ticks"``). The raw text of every stamp is in ``frame.meta["dgp_timestamps"]``.
"""

from __future__ import annotations

import calendar
import datetime as _dt
import json
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from calibbev.data.ego_motion import CAMERA_POSE_KEY, LIDAR_POSE_KEY, POSE_KEY
from calibbev.data.files import DecodeLimits, read_image, read_image_size, read_npz_array
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import (
    BadInputError,
    CorruptFileError,
    InsufficientDataError,
    LimitExceededError,
    NotFoundError,
    UnsupportedFormatError,
)
from calibbev.geometry import make_se3, quat_to_matrix, se3_inverse
from calibbev.rig import Extrinsic, Intrinsics, Rig, Rotation, Sensor, Translation

DATASET_LIMITS = DecodeLimits(max_bytes=1 << 30, max_points=20_000_000)
INT64_MAX = 2**63 - 1
Timestamps = Literal["auto", "proto", "ticks_100ns"]
_RFC3339 = re.compile(r"^(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?Z$")
_BROWN_CONRADY = ("k1", "k2", "p1", "p2", "k3")
_OTHER_DISTORTION = ("fisheye", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "taux", "tauy", "alpha", "beta", "w", "xi",
                     "equirectangular")
_DATUM_KINDS = ("image", "point_cloud")


# ----------------------------------------------------------------------------------------------------------------------
# JSON helpers
# ----------------------------------------------------------------------------------------------------------------------


def _load_json(path: Path, what: str, limits: DecodeLimits) -> Any:
    if not path.is_file():
        raise NotFoundError(f"DGP {what} not found: {path}")
    size = path.stat().st_size
    if size > limits.max_bytes:
        raise LimitExceededError(f"{path}: {size} bytes, the limit is {limits.max_bytes}")
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: not valid JSON ({exc})") from None


def _get(obj: Any, key: str, where: str, kind: type | tuple[type, ...] | None = None) -> Any:
    if not isinstance(obj, Mapping):
        raise CorruptFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if key not in obj:
        raise CorruptFileError(f"{where}: missing {key!r}")
    value = obj[key]
    if kind is not None and (not isinstance(value, kind) or isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise CorruptFileError(f"{where}: {key!r} must be a {names}, got {type(value).__name__}")
    return value


def parse_dgp_timestamp(text: Any, where: str) -> int:
    """A protobuf JSON Timestamp (``"2019-06-27T14:30:25.0027900Z"``) -> integer nanoseconds since the epoch, exact
    (the year may exceed 2262: the result is a Python int, see the module docstring)."""
    m = _RFC3339.match(text) if isinstance(text, str) else None
    if not m:
        raise CorruptFileError(f"{where}: timestamp must be RFC 3339 text 'YYYY-MM-DDTHH:MM:SS[.f]Z', got {text!r}")
    y, mo, d, hh, mm, ss = (int(g) for g in m.groups()[:6])
    try:
        _dt.datetime(y, mo, d, hh, mm, ss)
    except ValueError as exc:
        raise CorruptFileError(f"{where}: invalid timestamp {text!r} ({exc})") from None
    frac = (m.group(7) or "").ljust(9, "0")
    return calendar.timegm((y, mo, d, hh, mm, ss, 0, 0, 0)) * 1_000_000_000 + int(frac)


def _pose(obj: Any, where: str) -> tuple[Translation, Rotation]:
    t = _get(obj, "translation", where, dict)
    q = _get(obj, "rotation", where, dict)
    try:
        tr = Translation(**{k: _get(t, k, f"{where}.translation", (int, float)) for k in ("x", "y", "z")})
        rot = Rotation(**{k: _get(q, k, f"{where}.rotation", (int, float)) for k in ("qw", "qx", "qy", "qz")})
    except ValidationError as exc:
        msgs = "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise CorruptFileError(f"{where}: bad pose ({msgs})") from None
    return tr, rot


def _pose_matrix(obj: Any, where: str) -> np.ndarray:
    t, q = _pose(obj, where)
    return make_se3(quat_to_matrix(q.as_wxyz()), t.as_array())


def _relative_file(base: Path, name: Any, where: str) -> Path:
    if not isinstance(name, str) or not name:
        raise CorruptFileError(f"{where}: filename must be a non-empty string, got {name!r}")
    rel = PurePosixPath(name)
    if rel.is_absolute() or ".." in rel.parts:
        raise CorruptFileError(f"{where}: filename {name!r} must be a relative path inside {base}")
    return base.joinpath(*rel.parts)


# ----------------------------------------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------------------------------------


def read_dgp_calibration(path: str | Path, limits: DecodeLimits = DATASET_LIMITS) -> dict[str, dict[str, Any]]:
    """``{sensor name: {"extrinsic": Extrinsic (vehicle_T_sensor, parent base_link), "intrinsics": dict}}`` from a
    calibration JSON (parallel lists ``names``, ``extrinsics``, ``intrinsics``)."""
    p = Path(path)
    data = _load_json(p, "calibration file", limits)
    where = str(p)
    names = _get(data, "names", where, list)
    exts = _get(data, "extrinsics", where, list)
    intrs = _get(data, "intrinsics", where, list)
    if not (len(names) == len(exts) == len(intrs)):
        raise CorruptFileError(f"{p}: names, extrinsics and intrinsics have different lengths "
                               f"({len(names)}/{len(exts)}/{len(intrs)})")
    out: dict[str, dict[str, Any]] = {}
    for k, (name, ext, intr) in enumerate(zip(names, exts, intrs, strict=True)):
        if not isinstance(name, str) or not name:
            raise CorruptFileError(f"{p}: names[{k}] must be a non-empty string")
        if name in out:
            raise CorruptFileError(f"{p}: sensor {name!r} is listed twice")
        t, q = _pose(ext, f"{p}: extrinsics[{k}] ({name})")
        if not isinstance(intr, dict):
            raise CorruptFileError(f"{p}: intrinsics[{k}] ({name}) must be a JSON object")
        out[name] = {"extrinsic": Extrinsic(parent="base_link", translation=t, rotation=q, source="calibrated"),
                     "intrinsics": intr}
    return out


def dgp_intrinsics(intr: Mapping[str, Any], width: int, height: int, where: str) -> Intrinsics:
    """Pinhole intrinsics from a DGP ``CameraIntrinsics`` record (Brown-Conrady distortion when it has any)."""

    def num(key: str, default: float | None = None) -> float:
        if key not in intr and default is not None:
            return default
        v = _get(intr, key, where, (int, float))
        if not np.isfinite(v):
            raise CorruptFileError(f"{where}: {key} is not finite")
        return float(v)

    fx, fy, cx, cy = num("fx"), num("fy"), num("cx"), num("cy")
    skew = num("skew", 0.0)
    if abs(skew) > 1e-9 * max(abs(fx), 1.0):
        raise UnsupportedFormatError(f"{where}: skew {skew} is not supported (the rig's intrinsics have no skew)")
    other = [k for k in _OTHER_DISTORTION if num(k, 0.0) != 0.0]
    if other:
        raise UnsupportedFormatError(f"{where}: distortion parameters {', '.join(other)} are not supported "
                                     "(only Brown-Conrady k1 k2 p1 p2 k3)")
    D = [num(k, 0.0) for k in _BROWN_CONRADY]
    model = "plumb_bob" if any(D) else "none"
    try:
        return Intrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy, distortion_model=model,
                          D=D if any(D) else [])
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise CorruptFileError(f"{where}: bad intrinsics ({msgs})") from None


# ----------------------------------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Datum:
    key: str
    name: str  # sensor name (CAMERA_01, LIDAR)
    kind: str  # "image" or "point_cloud"
    path: Path
    filename: str
    stamp_text: str
    stamp_proto_ns: int  # the Timestamp as written, in ns since the epoch
    width: int  # images (0 when the datum does not say)
    height: int
    point_format: tuple[str, ...]  # point clouds
    pose: Any  # the datum's world pose record, or None


@dataclass(frozen=True)
class _Sample:
    index: int  # position in the scene's "samples"
    calibration_key: str
    lidars: tuple[_Datum, ...]
    cameras: tuple[_Datum, ...]


def _scene_jsons(folder: Path) -> list[Path]:
    return sorted(f for f in folder.glob("scene_*.json") if not f.name.startswith("scene_dataset"))


def find_scene_file(scene: str | Path) -> Path:
    """The scene JSON of a scene folder (its one ``scene_*.json``), or ``scene`` itself when it is a file."""
    p = Path(scene)
    if p.is_file():
        return p
    if not p.is_dir():
        raise NotFoundError(f"DGP scene not found: {p}")
    found = _scene_jsons(p)
    if not found:
        raise NotFoundError(f"no scene_*.json in {p}")
    if len(found) > 1:
        raise BadInputError(f"{p} holds {len(found)} scene JSONs ({', '.join(f.name for f in found)}); pass one")
    return found[0]


class DgpSceneSource:
    """Frames of one DGP scene (see the module docstring).

    Args:
        scene: the scene folder (with one ``scene_*.json``) or the scene JSON file.
        cameras: camera names to read (default every image datum's sensor, in the first sample's order).
        timestamps: ``"auto"``, ``"proto"`` (the Timestamp as written) or ``"ticks_100ns"`` (see the module
            docstring).
        limits: decode limits for each file.

    The JSON is read and checked on construction (every datum a sample refers to must exist and parse); images and
    clouds are read when a frame is produced. A small scene is one split.
    """

    def __init__(
        self,
        scene: str | Path,
        cameras: Iterable[str] | None = None,
        timestamps: Timestamps = "auto",
        limits: DecodeLimits = DATASET_LIMITS,
    ) -> None:
        if timestamps not in ("auto", "proto", "ticks_100ns"):
            raise BadInputError(f"timestamps must be auto, proto or ticks_100ns, got {timestamps!r}")
        self.scene_file = find_scene_file(scene)
        self.scene_dir = self.scene_file.parent
        self.limits = limits
        doc = _load_json(self.scene_file, "scene file", limits)
        where = str(self.scene_file)
        self.name = str(doc.get("name") or "") if isinstance(doc, dict) else ""
        samples = _get(doc, "samples", where, list)
        data = _get(doc, "data", where, list)
        datums: dict[str, dict[str, Any]] = {}
        for k, d in enumerate(data):
            key = _get(d, "key", f"{where}: data[{k}]", str)
            if key in datums:
                raise CorruptFileError(f"{where}: datum key {key} appears twice in 'data'")
            datums[key] = d
        parsed: dict[str, _Datum | None] = {}
        self._samples: list[_Sample] = []
        self.skipped_samples: list[int] = []  # samples without a point cloud
        for i, s in enumerate(samples):
            sw = f"{where}: samples[{i}]"
            calib_key = _get(s, "calibration_key", sw, str)
            lidars, cams = [], []
            for key in _get(s, "datum_keys", sw, list):
                if key not in datums:
                    raise CorruptFileError(f"{sw} refers to datum {key!r}, which is not in 'data'")
                if key not in parsed:
                    parsed[key] = self._parse_datum(datums[key], f"{where}: datum {key}")
                dm = parsed[key]
                if dm is not None:
                    (lidars if dm.kind == "point_cloud" else cams).append(dm)
            if not lidars:
                self.skipped_samples.append(i)
                continue
            self._samples.append(_Sample(i, calib_key, tuple(lidars), tuple(cams)))
        if not self._samples:
            raise InsufficientDataError(f"{where}: no sample has a point cloud")
        seen = list(dict.fromkeys(c.name for s in self._samples for c in s.cameras))
        if cameras is None:
            self.cameras = tuple(seen)
        else:
            self.cameras = tuple(cameras)
            missing = [c for c in self.cameras if c not in seen]
            if missing:
                raise NotFoundError(f"{where}: no image datums of {', '.join(missing)} (cameras: {', '.join(seen)})")
        self.lidars = tuple(dict.fromkeys(d.name for s in self._samples for d in s.lidars))
        self._shift = self._stamp_mode(timestamps)
        self._rigs: dict[tuple, Rig] = {}
        self._calibs: dict[str, dict[str, dict[str, Any]]] = {}
        self.rig: Rig = self.rig_for(0)

    # -- parsing -------------------------------------------------------------------------------------------------------

    def _parse_datum(self, d: dict[str, Any], where: str) -> _Datum | None:
        ident = _get(d, "id", where, dict)
        name = _get(ident, "name", f"{where}.id", str)
        stamp_text = _get(ident, "timestamp", f"{where}.id")
        stamp = parse_dgp_timestamp(stamp_text, f"{where}.id.timestamp")
        body = _get(d, "datum", where, dict)
        kinds = [k for k in _DATUM_KINDS if k in body]
        if not kinds:
            return None  # another datum type (radar, file datum...): not read
        kind = kinds[0]
        rec = _get(body, kind, where, dict)
        dw = f"{where} ({name})"
        path = _relative_file(self.scene_dir, _get(rec, "filename", dw), dw)
        width = height = 0
        fmt: tuple[str, ...] = ()
        if kind == "image":
            width = _get(rec, "width", dw, int) if "width" in rec else 0
            height = _get(rec, "height", dw, int) if "height" in rec else 0
            if width < 0 or height < 0:
                raise CorruptFileError(f"{dw}: negative image size {width}x{height}")
        else:
            fmt_list = _get(rec, "point_format", dw, list)
            fmt = tuple(str(f).upper() for f in fmt_list)
            for axis in ("X", "Y", "Z"):
                if axis not in fmt:
                    raise CorruptFileError(f"{dw}: point_format {list(fmt)} has no {axis}")
        pose = rec.get("pose")
        if pose is not None:
            _pose(pose, f"{dw}.pose")  # validate now: a bad quaternion fails at construction
        return _Datum(key=str(d["key"]), name=name, kind=kind, path=path, filename=str(rec["filename"]),
                      stamp_text=str(stamp_text), stamp_proto_ns=stamp, width=width, height=height, point_format=fmt,
                      pose=pose)

    def _stamp_mode(self, mode: Timestamps) -> str:
        latest = max(d.stamp_proto_ns for s in self._samples for d in (*s.lidars, *s.cameras))
        if mode == "auto":
            mode = "proto" if latest <= INT64_MAX else "ticks_100ns"
        if mode == "proto" and latest > INT64_MAX:
            raise LimitExceededError(f"{self.scene_file}: timestamps reach year "
                                     f"{1970 + latest // 1_000_000_000 // 31_556_952}, beyond int64 nanoseconds; "
                                     "pass timestamps='ticks_100ns' (or 'auto')")
        return mode

    def stamp_ns(self, d: _Datum) -> int:
        return d.stamp_proto_ns if self._shift == "proto" else d.stamp_proto_ns // 10

    @property
    def timestamp_source(self) -> str:
        return "dgp_timestamp" if self._shift == "proto" else "dgp_100ns_ticks"

    # -- rig -----------------------------------------------------------------------------------------------------------

    def _calibration(self, key: str) -> dict[str, dict[str, Any]]:
        if key not in self._calibs:
            path = _relative_file(self.scene_dir, f"calibration/{key}.json", f"{self.scene_file}: calibration_key")
            self._calibs[key] = read_dgp_calibration(path, self.limits)
        return self._calibs[key]

    def rig_for(self, i: int) -> Rig:
        """The rig of frame ``i`` (its sample's calibration record; cached per record and image sizes)."""
        s = self._samples[i]
        sizes: dict[str, tuple[int, int]] = {}
        for cam in self.cameras:  # the size of each camera: from its datums of this calibration, else its image
            dm = next((c for t in self._samples if t.calibration_key == s.calibration_key for c in t.cameras
                       if c.name == cam), None)
            if dm is None:
                continue
            sizes[cam] = (dm.width, dm.height) if dm.width > 0 and dm.height > 0 else read_image_size(dm.path)
        key = (s.calibration_key, tuple(sorted(sizes.items())))
        rig = self._rigs.get(key)
        if rig is None:
            rig = self._build_rig(s.calibration_key, sizes)
            self._rigs[key] = rig
        return rig

    def _build_rig(self, calib_key: str, sizes: dict[str, tuple[int, int]]) -> Rig:
        calib = self._calibration(calib_key)
        path = self.scene_dir / "calibration" / f"{calib_key}.json"
        sensors = []
        for name in (*self.lidars, *sizes):
            if name not in calib:
                raise CorruptFileError(f"{path}: no calibration for sensor {name!r} (it has {', '.join(calib)})")
            ext = calib[name]["extrinsic"]
            if name in sizes:
                w, h = sizes[name]
                intr = dgp_intrinsics(calib[name]["intrinsics"], w, h, f"{path}: intrinsics of {name}")
                sensors.append(Sensor(id=name, type="camera", frame_id=name, topic=f"/{name}/image",
                                      camera_info_topic=f"/{name}/camera_info", intrinsics=intr, extrinsic=ext))
            else:
                sensors.append(Sensor(id=name, type="lidar", frame_id=name, topic=f"/{name}/points", extrinsic=ext))
        label = self.name or self.scene_dir.name
        return Rig(name=f"dgp-{label}", base_frame="base_link", sensors=sensors,
                   metadata={"source": "dgp", "calibration_key": calib_key})

    # -- frames --------------------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._samples)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self._samples)):
            yield self[k]

    def __getitem__(self, i: int) -> Frame:
        """Random access to frame ``i`` (the i-th sample with a point cloud)."""
        n = len(self._samples)
        k = i + n if i < 0 else i
        if not 0 <= k < n:
            raise IndexError(f"frame {i} is out of range ({n} frames)")
        return self._load(k)

    def _load(self, k: int) -> Frame:
        s = self._samples[k]
        rig = self.rig_for(k)
        clouds, dropped = {}, {}
        for d in s.lidars:
            pts, bad = read_dgp_cloud(d.path, d.point_format, self.limits)
            clouds[d.name] = LidarSweep(pts, self.stamp_ns(d))
            dropped[d.name] = bad
        cams = [c for c in s.cameras if c.name in self.cameras]
        images = {c.name: CameraImage(read_image(c.path, self.limits), self.stamp_ns(c)) for c in cams}
        used = (*s.lidars, *cams)
        frame = Frame(
            timestamp_ns=self.stamp_ns(s.lidars[0]), images=images, clouds=clouds, gt_rig=rig, index=k,
            meta={
                "dataset": "dgp", "scene": self.name, "scene_file": self.scene_file.name, "sample_index": s.index,
                "calibration_key": s.calibration_key, "files": {d.name: d.filename for d in used},
                "timestamp_source": self.timestamp_source, "dgp_timestamps": {d.name: d.stamp_text for d in used},
                "world_T_sensor": {d.name: _pose_matrix(d.pose, d.name).tolist() for d in used if d.pose is not None},
                "missing_cameras": [c for c in self.cameras if c not in images],
                "nonfinite_dropped": dropped,
                **_ego_poses(rig, s.lidars, cams),
            },
        )
        frame.check_against(rig)
        return frame


def _ego_poses(rig: Rig, lidars: Sequence[_Datum], cams: Sequence[_Datum]) -> dict[str, Any]:
    """The vehicle's world pose at each datum's own stamp, ``world_T_sensor · inverse(vehicle_T_sensor)`` through the
    scene's calibration (how DGP composed the datum's pose from the ego pose: the log's odometry), as the frame
    meta's ``world_T_rig`` (at the first LiDAR's sweep), ``camera_world_T_rig`` and ``lidar_world_T_rig``
    (:data:`calibbev.data.ego_motion.POSE_KEY`): the engine then moves each camera's view to the sweep's instant.
    Empty when the first LiDAR's datum has no pose; a camera without one gets none."""
    def at(d: _Datum) -> list | None:
        return None if d.pose is None else (_pose_matrix(d.pose, d.name) @ se3_inverse(rig.base_T(d.name))).tolist()

    ref = at(lidars[0])
    if ref is None:
        return {}
    return {POSE_KEY: ref, CAMERA_POSE_KEY: {c.name: T for c in cams if (T := at(c)) is not None},
            LIDAR_POSE_KEY: {d.name: T for d in lidars[1:] if (T := at(d)) is not None}}


def read_dgp_cloud(path: Path, point_format: tuple[str, ...], limits: DecodeLimits = DATASET_LIMITS
                   ) -> tuple[np.ndarray, int]:
    """A DGP point-cloud ``.npz`` (array ``data``, one column per ``point_format`` entry) -> ``(points (P, 4)
    float32 x, y, z, intensity, number of non-finite points dropped)``; intensity is 0 without an INTENSITY
    column."""
    arr = read_npz_array(path, "data", limits)
    if arr.ndim != 2 or arr.shape[1] != len(point_format):
        raise CorruptFileError(f"{path}: 'data' has shape {arr.shape}, point_format {list(point_format)} needs "
                               f"(N, {len(point_format)})")
    if arr.dtype.kind not in "fiu":
        raise UnsupportedFormatError(f"{path}: 'data' has dtype {arr.dtype}, expected a float or integer array")
    if arr.shape[0] > limits.max_points:
        raise LimitExceededError(f"{path}: {arr.shape[0]} points, the limit is {limits.max_points}")
    cols = [point_format.index(a) for a in ("X", "Y", "Z")]
    xyz = arr[:, cols].astype(np.float64)
    inten = (arr[:, point_format.index("INTENSITY")].astype(np.float64) if "INTENSITY" in point_format
             else np.zeros(arr.shape[0]))
    pts = np.concatenate([xyz, inten[:, None]], axis=1).astype(np.float32)
    finite = np.isfinite(pts).all(axis=1)
    n_bad = int(pts.shape[0] - finite.sum())
    return (np.ascontiguousarray(pts[finite]) if n_bad else pts), n_bad


# ----------------------------------------------------------------------------------------------------------------------
# Datasets (several scenes)
# ----------------------------------------------------------------------------------------------------------------------


def dgp_scene_files(dataset: str | Path, splits: Iterable[str] | None = None,
                    limits: DecodeLimits = DATASET_LIMITS) -> list[Path]:
    """The scene JSONs a DGP dataset file lists (``scene_splits``: split id -> ``{"filenames": [...]}``), each once,
    in order; ``splits`` selects split ids (DGP's enum: ``"0"`` train, ``"1"`` val, ``"2"`` test)."""
    p = Path(dataset)
    if p.is_dir():
        found = sorted(p.glob("scene_dataset*.json"))
        if not found:
            raise NotFoundError(f"no scene_dataset*.json in {p}")
        p = found[0]
    doc = _load_json(p, "dataset file", limits)
    split_map = _get(doc, "scene_splits", str(p), dict)
    wanted = list(splits) if splits is not None else list(split_map)
    out: list[Path] = []
    for sid in wanted:
        if sid not in split_map:
            raise NotFoundError(f"{p}: no split {sid!r} (splits: {', '.join(split_map)})")
        for k, name in enumerate(_get(split_map[sid], "filenames", f"{p}: scene_splits[{sid}]", list)):
            f = _relative_file(p.parent, name, f"{p}: scene_splits[{sid}].filenames[{k}]")
            if f not in out:
                out.append(f)
    if not out:
        raise InsufficientDataError(f"{p}: the selected splits list no scenes")
    return out


class DgpDatasetSource:
    """The scenes of a DGP dataset file (or folder holding one) chained: ``len``, iteration and random access over
    all their frames; ``rig`` is the first scene's, every frame carries its own ``gt_rig``."""

    def __init__(self, dataset: str | Path, splits: Iterable[str] | None = None, **scene_kw: Any) -> None:
        self.scenes = [DgpSceneSource(f, **scene_kw) for f in dgp_scene_files(dataset, splits)]
        self.rig: Rig = self.scenes[0].rig

    def __len__(self) -> int:
        return sum(len(s) for s in self.scenes)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self)):
            yield self[k]

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        k = i + n if i < 0 else i
        if not 0 <= k < n:
            raise IndexError(f"frame {i} is out of range ({n} frames)")
        for s in self.scenes:
            if k < len(s):
                f = s[k]
                f.index = i % n
                return f
            k -= len(s)
        raise AssertionError("unreachable")


def open_dgp(path: str | Path, **scene_kw: Any) -> DgpSceneSource | DgpDatasetSource:
    """A scene (a folder with one ``scene_*.json``, or that file) or a dataset (a ``scene_dataset*.json``, or a
    folder holding one and no scene JSON): the source that reads it."""
    p = Path(path)
    if p.is_file():
        return DgpDatasetSource(p, **scene_kw) if p.name.startswith("scene_dataset") else DgpSceneSource(p, **scene_kw)
    if p.is_dir() and not _scene_jsons(p) and any(p.glob("scene_dataset*.json")):
        return DgpDatasetSource(p, **scene_kw)
    return DgpSceneSource(p, **scene_kw)


__all__ = ["DgpDatasetSource", "DgpSceneSource", "dgp_intrinsics", "dgp_scene_files", "find_scene_file",
           "open_dgp", "parse_dgp_timestamp", "read_dgp_calibration", "read_dgp_cloud"]
