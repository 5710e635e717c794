"""Rig specification: the sensors of a vehicle, their intrinsics and their extrinsics (docs/ARCHITECTURE.md,
"Rig specification").

A rig is a tree of frames rooted at ``base_frame``. Every sensor (and every optional intermediate static frame) has an
``extrinsic`` = ``parent_T_sensor``: the sensor's pose in its parent frame, as ROS tf publishes it. Quaternions are
stored with named keys (``qw, qx, qy, qz``) so that no reader can silently transpose them.

Validation errors are raised as :class:`calibbev.errors.RigValidationError` by :meth:`Rig.parse` / :meth:`Rig.load`
with one line per problem, each naming the field (``sensors[2].intrinsics.fx: ...``).
"""

from __future__ import annotations

import functools
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from calibbev.errors import BadInputError, NotFoundError, RigValidationError
from calibbev.geometry import make_se3, matrix_to_quat, quat_to_matrix, se3_inverse

SCHEMA_VERSION = 1
#: A quaternion whose norm is within this of 1 is normalised silently; further off is rejected.
QUAT_NORM_TOLERANCE = 0.01

Finite = Annotated[float, Field(allow_inf_nan=False)]
FrameId = Annotated[str, Field(min_length=1, max_length=256, pattern=r"^[A-Za-z0-9_./\-]+$")]
ExtrinsicSource = Literal["cad", "prior", "calibrated", "measured"]
DISTORTION_LENGTHS = {"none": (0,), "plumb_bob": (4, 5, 8), "equidistant": (4,)}
MAX_MASK_POLYGONS = 64  # polygons of one camera's image_mask ...
MAX_MASK_VERTICES = 4096  # ... and vertices of each


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Translation(_Model):
    x: Finite
    y: Finite
    z: Finite

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)


class Rotation(_Model):
    """A unit quaternion with named keys. Slightly off-unit input (within 1 %) is normalised; anything further off
    is rejected, since it usually means a wrong key order or a typo rather than rounding."""

    qw: Finite
    qx: Finite
    qy: Finite
    qz: Finite

    @model_validator(mode="before")
    @classmethod
    def _normalise(cls, data: Any) -> Any:
        keys = ("qw", "qx", "qy", "qz")
        if not isinstance(data, dict):
            return data
        for k in keys:
            if isinstance(data.get(k), bool):
                raise ValueError(f"{k} must be a number, got {data[k]!r}")
        if not all(isinstance(data.get(k), (int, float)) for k in keys):
            return data  # let field validation report missing/non-numeric keys
        values = [float(data[k]) for k in keys]
        n = math.hypot(*values)  # no overflow for huge components, unlike a sum of squares
        if not math.isfinite(n) or abs(n - 1.0) > QUAT_NORM_TOLERANCE:
            raise ValueError(
                f"quaternion norm is {n:.6g}, expected 1 (±{QUAT_NORM_TOLERANCE}); check the key order and values"
            )
        if abs(n - 1.0) <= 4 * sys.float_info.epsilon:
            return data  # already unit: leave it bit-identical so that save/load round trips are exact
        return {**data, **dict(zip(keys, (v / n for v in values), strict=True))}

    def as_wxyz(self) -> np.ndarray:
        return np.array([self.qw, self.qx, self.qy, self.qz], dtype=np.float64)

    @classmethod
    def from_matrix(cls, R: np.ndarray) -> Rotation:
        w, x, y, z = (float(v) for v in matrix_to_quat(np.asarray(R, dtype=np.float64)))
        return cls(qw=w, qx=x, qy=y, qz=z)


@functools.lru_cache(maxsize=4096)
def _se3_of(wxyz: tuple[float, float, float, float], xyz: tuple[float, float, float]) -> np.ndarray:
    """The 4x4 of a quaternion and a translation, memoised by value: the engine asks a rig for its sensors' poses
    thousands of times per log (each view of each delay of the timing profiles), and the conversion goes through
    torch (about 0.3 ms). Read-only; :attr:`Extrinsic.parent_T_sensor` hands out copies."""
    T = make_se3(quat_to_matrix(np.asarray(wxyz, np.float64)), np.asarray(xyz, np.float64))
    T.setflags(write=False)
    return T


class Extrinsic(_Model):
    """``parent_T_sensor``: maps points in the sensor frame into ``parent``."""

    parent: FrameId
    translation: Translation
    rotation: Rotation
    source: ExtrinsicSource = "cad"

    @property
    def parent_T_sensor(self) -> np.ndarray:
        """4x4 float64 (a fresh array the caller may change)."""
        r, t = self.rotation, self.translation
        return _se3_of((r.qw, r.qx, r.qy, r.qz), (t.x, t.y, t.z)).copy()

    @classmethod
    def from_matrix(cls, parent: str, parent_T_sensor: np.ndarray, source: ExtrinsicSource = "cad") -> Extrinsic:
        T = _check_se3("parent_T_sensor", parent_T_sensor)
        t = T[:3, 3]
        return cls(
            parent=parent,
            translation=Translation(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=Rotation.from_matrix(T[:3, :3]),
            source=source,
        )


class Intrinsics(_Model):
    """Pinhole intrinsics in pixels with an optional distortion model (OpenCV conventions)."""

    model: Literal["pinhole"] = "pinhole"
    width: int = Field(gt=0, le=65535)
    height: int = Field(gt=0, le=65535)
    fx: Finite = Field(gt=0)
    fy: Finite = Field(gt=0)
    cx: Finite
    cy: Finite
    distortion_model: Literal["none", "plumb_bob", "equidistant"] = "none"
    D: list[Finite] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check_distortion(self) -> Intrinsics:
        allowed = DISTORTION_LENGTHS[self.distortion_model]
        if self.distortion_model == "none" and self.D and any(d != 0 for d in self.D):
            raise ValueError("D has non-zero coefficients but distortion_model is 'none'")
        if self.distortion_model != "none" and len(self.D) not in allowed:
            raise ValueError(
                f"D must have {' or '.join(map(str, allowed))} coefficients for {self.distortion_model}, "
                f"got {len(self.D)}"
            )
        return self

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        return self.distortion_model != "none" and any(d != 0 for d in self.D)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, **kw: Any) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise BadInputError(f"K must be 3x3, got {K.shape}")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[1, 0], 0) or not np.allclose(K[2], [0, 0, 1]):
            raise BadInputError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        return cls(width=width, height=height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], **kw)


ShutterDirection = Literal["top_to_bottom", "bottom_to_top", "left_to_right", "right_to_left"]


class RollingShutter(_Model):
    """A rolling-shutter camera reads its image out line by line: the first line at ``stamp - stamp_at · readout_s``,
    the last at ``stamp + (1 - stamp_at) · readout_s``. On a moving vehicle each line sees the scene from where the rig
    was at its own instant (10 m/s over a 30 ms readout: 0.3 m between the first line and the last), and the engine
    moves each LiDAR sample to the instant of the line it falls on (docs/ARCHITECTURE.md, "Rolling-shutter cameras").
    A camera without this entry is a global shutter: every pixel at the image's stamp."""

    readout_s: float = Field(gt=0, le=0.2)  # first line to last line, seconds (the sensor's frame readout time)
    # the order lines are read in the image as recorded: a sensor mounted upside down and flipped in software reads
    # bottom to top, one rotated a quarter turn reads along the columns
    direction: ShutterDirection = "top_to_bottom"
    # where in the readout the image's stamp falls: 0 the first line, 0.5 the middle (the default: an unknown
    # convention is then off by at most half the readout), 1 the last line
    stamp_at: float = Field(0.5, ge=0.0, le=1.0)

    def line_offset_s(self, u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
        """Per pixel ``(u, v)`` (pixel centres at integers, image ``width`` x ``height``): the instant its line was
        read, in seconds from the image's stamp (shape of ``u``); pixels outside the image take the nearest line's."""
        if self.direction in ("top_to_bottom", "bottom_to_top"):
            f = (np.asarray(v, np.float64) + 0.5) / height
        else:
            f = (np.asarray(u, np.float64) + 0.5) / width
        f = np.clip(f, 0.0, 1.0)
        if self.direction in ("bottom_to_top", "right_to_left"):
            f = 1.0 - f
        return (f - self.stamp_at) * self.readout_s


class StaticFrame(_Model):
    """An intermediate frame that is not a sensor (e.g. a sensor-kit mount), so imported tf trees keep their shape."""

    frame_id: FrameId
    extrinsic: Extrinsic


class Sensor(_Model):
    id: FrameId
    type: Literal["camera", "lidar"]
    frame_id: FrameId
    topic: str | None = None
    camera_info_topic: str | None = None
    intrinsics: Intrinsics | None = None
    extrinsic: Extrinsic
    # a camera's pixels that are not the scene (the ego vehicle's hood or boot, a housing, a bracket): polygons of
    # (u, v) vertices in the image of ``intrinsics`` (pixel centres at integers); their image edges and the LiDAR
    # samples that project into them take no part in the calibration (calibbev.engine.visibility.image_mask)
    image_mask: list[Annotated[list[tuple[Finite, Finite]], Field(min_length=3, max_length=MAX_MASK_VERTICES)]] | None \
        = Field(None, max_length=MAX_MASK_POLYGONS)
    # a camera whose lines are read out one after another (None: a global shutter)
    rolling_shutter: RollingShutter | None = None
    # what a camera's image stamps are: "exposure", the exposure instant on the rig's clock (hardware-triggered, or
    # stamped by a synchronised clock at exposure); "unknown" (the default), possibly later (a driver that stamps on
    # arrival), which the engine then checks against a moving log (CalibrationOptions.camera_stamps,
    # docs/RESULTS.md "Camera stamps that are late")
    stamp_source: Literal["unknown", "exposure"] = "unknown"

    @model_validator(mode="after")
    def _check_kind(self) -> Sensor:
        if self.type == "camera" and self.intrinsics is None:
            raise ValueError(f"camera {self.id!r} needs intrinsics")
        if self.type == "lidar" and self.rolling_shutter is not None:
            raise ValueError(f"lidar {self.id!r}: only a camera has a rolling_shutter")
        if self.type == "lidar" and self.stamp_source != "unknown":
            raise ValueError(f"lidar {self.id!r}: stamp_source is a camera's (a LiDAR's timing is its sweep's)")
        if self.type == "lidar" and (self.intrinsics is not None or self.camera_info_topic is not None):
            raise ValueError(f"lidar {self.id!r} must not have intrinsics or camera_info_topic")
        if self.image_mask is not None:
            if self.intrinsics is None:
                raise ValueError(f"{self.type} {self.id!r}: only a camera has an image_mask")
            w, h = self.intrinsics.width, self.intrinsics.height
            for k, poly in enumerate(self.image_mask):
                out = [(u, v) for u, v in poly if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)]
                if out:
                    raise ValueError(f"image_mask[{k}] of camera {self.id!r} has vertices outside its {w}x{h} image "
                                     f"(u in [-0.5, {w - 0.5}], v in [-0.5, {h - 0.5}]): {out[:3]}")
        return self


class Rig(_Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    name: str = Field(min_length=1, max_length=256)
    base_frame: FrameId = "base_link"
    sensors: list[Sensor] = Field(min_length=1)
    frames: list[StaticFrame] = Field(default_factory=list)
    metadata: dict[str, Any] = Field(default_factory=dict)

    @field_validator("sensors")
    @classmethod
    def _unique_ids(cls, sensors: list[Sensor]) -> list[Sensor]:
        seen: set[str] = set()
        for s in sensors:
            if s.id in seen:
                raise ValueError(f"duplicate sensor id {s.id!r}")
            seen.add(s.id)
        return sensors

    @model_validator(mode="after")
    def _check_tree(self) -> Rig:
        parents: dict[str, str] = {}
        owners: dict[str, str] = {}
        for where, frame_id, ext in self._frame_entries():
            if frame_id == self.base_frame:
                raise ValueError(f"{where}.frame_id {frame_id!r} is the base frame; sensors need their own frame")
            if frame_id in parents:
                raise ValueError(f"{where}.frame_id {frame_id!r} is already used by {owners[frame_id]}")
            parents[frame_id] = ext.parent
            owners[frame_id] = where
        for frame_id, parent in parents.items():
            if parent != self.base_frame and parent not in parents:
                raise ValueError(
                    f"{owners[frame_id]}.extrinsic.parent {parent!r} is neither the base frame {self.base_frame!r} "
                    "nor another frame of the rig"
                )
        for frame_id in parents:
            chain = [frame_id]
            cur = frame_id
            while cur != self.base_frame:
                cur = parents[cur]
                if cur in chain:
                    raise ValueError(f"{owners[frame_id]}: parent chain has a cycle: {' -> '.join([*chain, cur])}")
                chain.append(cur)
        return self

    # -- construction / IO ---------------------------------------------------------------------------------------------

    def _frame_entries(self) -> Iterable[tuple[str, str, Extrinsic]]:
        for i, s in enumerate(self.sensors):
            yield f"sensors[{i}] ({s.id})", s.frame_id, s.extrinsic
        for i, f in enumerate(self.frames):
            yield f"frames[{i}]", f.frame_id, f.extrinsic

    @classmethod
    def parse(cls, data: dict[str, Any] | str | bytes) -> Rig:
        """Validate a dict or JSON text; raise :class:`RigValidationError` naming every bad field."""
        try:
            if isinstance(data, (str, bytes)):
                return cls.model_validate_json(data)
            return cls.model_validate(data)
        except ValidationError as exc:
            raise RigValidationError(format_validation_error(exc), detail={"errors": _error_list(exc)}) from None

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise NotFoundError(f"rig file not found: {p}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise BadInputError(f"cannot read rig file {p}: {exc}") from None
        try:
            json.loads(text)
        except json.JSONDecodeError as exc:
            raise RigValidationError(f"{p}: not valid JSON: {exc}") from None
        return cls.parse(text)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")

    def to_json(self, indent: int | None = 2) -> str:
        return self.model_dump_json(indent=indent, exclude_none=True)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)

    # -- queries -------------------------------------------------------------------------------------------------------

    def sensor(self, sensor_id: str) -> Sensor:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise NotFoundError(f"sensor {sensor_id!r} is not in rig {self.name!r} (sensors: {', '.join(self.sensor_ids)})")

    @property
    def sensor_ids(self) -> list[str]:
        return [s.id for s in self.sensors]

    @property
    def cameras(self) -> list[Sensor]:
        return [s for s in self.sensors if s.type == "camera"]

    @property
    def lidars(self) -> list[Sensor]:
        return [s for s in self.sensors if s.type == "lidar"]

    @property
    def camera_stamps_at_exposure(self) -> bool:
        """Every camera declares its stamps as exposure instants on the rig's clock (``stamp_source``)."""
        cams = self.cameras
        return bool(cams) and all(c.stamp_source == "exposure" for c in cams)

    @property
    def rolling_shutters(self) -> dict[str, RollingShutter]:
        """Camera id -> its readout, for the rolling-shutter cameras (empty for a rig of global shutters)."""
        return {s.id: s.rolling_shutter for s in self.sensors if s.rolling_shutter is not None}

    @property
    def frame_ids(self) -> list[str]:
        return [self.base_frame, *(f for _, f, _ in self._frame_entries())]

    def _resolve(self, name: str) -> str:
        """A frame id, or a sensor id standing for its frame."""
        if name == self.base_frame:
            return name
        for _, frame_id, _ in self._frame_entries():
            if frame_id == name:
                return name
        for s in self.sensors:
            if s.id == name:
                return s.frame_id
        raise NotFoundError(f"{name!r} is neither a frame nor a sensor of rig {self.name!r}")

    def base_T(self, name: str) -> np.ndarray:
        """``base_T_frame`` (4x4 float64) for a frame id or sensor id, by walking the parent chain."""
        frame = self._resolve(name)
        ext = {f: e for _, f, e in self._frame_entries()}
        T = np.eye(4)
        while frame != self.base_frame:
            T = ext[frame].parent_T_sensor @ T
            frame = ext[frame].parent
        return T

    def T(self, a: str, b: str) -> np.ndarray:
        """``a_T_b`` (4x4 float64) between any two frames (or sensors) of the rig."""
        return se3_inverse(self.base_T(a)) @ self.base_T(b)

    # -- edits (rigs are immutable; these return new rigs) -------------------------------------------------------------

    def with_sensor_pose(self, sensor_id: str, base_T_sensor: np.ndarray, source: ExtrinsicSource) -> Rig:
        """A copy whose sensor has pose ``base_T_sensor`` (expressed in its existing parent frame)."""
        s = self.sensor(sensor_id)
        parent_T_sensor = se3_inverse(self.base_T(s.extrinsic.parent)) @ _check_se3("base_T_sensor", base_T_sensor)
        new = s.model_copy(update={"extrinsic": Extrinsic.from_matrix(s.extrinsic.parent, parent_T_sensor, source)})
        return self.replace_sensor(new)

    def replace_sensor(self, sensor: Sensor) -> Rig:
        self.sensor(sensor.id)
        sensors = [sensor if s.id == sensor.id else s for s in self.sensors]
        return Rig.parse({**self.to_dict(), "sensors": [s.model_dump(mode="json") for s in sensors]})


def _check_se3(name: str, T: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise BadInputError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise BadInputError(f"{name} has non-finite values")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol * 100) or np.linalg.det(R) < 0 or not np.allclose(
        T[3], [0, 0, 0, 1], atol=tol
    ):
        raise BadInputError(f"{name} is not a rigid transform (rotation not orthonormal or last row not [0 0 0 1])")
    return T


def _loc(err: dict[str, Any]) -> str:
    out = ""
    for part in err.get("loc", ()):
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "rig"


def _error_list(exc: ValidationError) -> list[dict[str, str]]:
    return [{"field": _loc(e), "message": e["msg"].removeprefix("Value error, ")} for e in exc.errors()]


def format_validation_error(exc: ValidationError) -> str:
    """One line per error: ``field.path: message``."""
    lines = [f"{e['field']}: {e['message']}" for e in _error_list(exc)]
    return "invalid rig: " + "; ".join(lines)


def rig_json_schema() -> dict[str, Any]:
    """The JSON Schema of the rig format (committed as ``rigs/rig.schema.json``)."""
    schema = Rig.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "https://calibbev.dev/schemas/rig.schema.json"
    return schema
