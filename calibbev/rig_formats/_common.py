"""Shared parsing and geometry helpers of the rig format modules (private).

Every reader here turns malformed content into a :mod:`calibbev.errors` exception whose message names the place in the
file (``kalibr cam1.T_cn_cnm1[2][3]: ...``), so that a caller never sees a bare KeyError, ValueError or TypeError.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import yaml

from calibbev.errors import BadInputError, CorruptFileError, LimitExceededError
from calibbev.geometry import (
    euler_zyx_to_matrix,
    make_se3,
    matrix_to_euler_zyx,
    matrix_to_quat,
    quat_to_matrix,
    se3_inverse,
)
from calibbev.rig import QUAT_NORM_TOLERANCE, Extrinsic, ExtrinsicSource, Intrinsics, Rig, Sensor

#: Calibration files are small; anything larger than this is refused before parsing.
MAX_TEXT_BYTES = 64 * 1024 * 1024
#: Tolerance on ``R @ R.T == I`` for rotation matrices read from files (they are printed with limited precision); a
#: matrix within it is replaced by the nearest rotation.
ROTATION_TOLERANCE = 1e-4

# ----------------------------------------------------------------------------------------------------------------------
# Text -> Python objects
# ----------------------------------------------------------------------------------------------------------------------


def as_text(text: str | bytes, fmt: str) -> str:
    """The file content as ``str``; bytes are decoded as UTF-8. Refuses content over :data:`MAX_TEXT_BYTES`."""
    if isinstance(text, bytes):
        if len(text) > MAX_TEXT_BYTES:
            raise LimitExceededError(f"{fmt}: file is {len(text)} bytes, more than the {MAX_TEXT_BYTES} allowed")
        try:
            return text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CorruptFileError(f"{fmt}: file is not UTF-8 text: {exc}") from None
    if not isinstance(text, str):
        raise BadInputError(f"{fmt}: expected the file text as str or bytes, got {type(text).__name__}")
    if len(text) > MAX_TEXT_BYTES:
        raise LimitExceededError(f"{fmt}: file is {len(text)} characters, more than the {MAX_TEXT_BYTES} allowed")
    return text


def load_json(text: str | bytes, fmt: str) -> Any:
    """Parse JSON text; malformed JSON raises :class:`CorruptFileError` with the line and column."""
    try:
        return json.loads(as_text(text, fmt))
    except json.JSONDecodeError as exc:
        raise CorruptFileError(f"{fmt}: not valid JSON: {exc}") from None


def load_yaml(text: str | bytes, fmt: str) -> Any:
    """Parse YAML text with the safe loader; malformed YAML raises :class:`CorruptFileError`."""
    try:
        return yaml.safe_load(as_text(text, fmt))
    except yaml.YAMLError as exc:
        raise CorruptFileError(f"{fmt}: not valid YAML: {' '.join(str(exc).split())}") from None


def dump_yaml(data: Any) -> str:
    """YAML text with keys in insertion order and short numeric lists inline (``[fu, fv, pu, pv]``)."""
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=200)


# ----------------------------------------------------------------------------------------------------------------------
# Typed field access; ``where`` is the place in the file, used in every message
# ----------------------------------------------------------------------------------------------------------------------


def as_mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise BadInputError(f"{where}: expected an object/mapping, got {_kind(value)}")
    return value


def as_list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise BadInputError(f"{where}: expected a list, got {_kind(value)}")
    return list(value)


def require(mapping: Mapping[str, Any], key: str, where: str) -> Any:
    """``mapping[key]``, or a :class:`BadInputError` naming the missing key and the keys that are there."""
    if key not in mapping:
        have = ", ".join(sorted(map(str, mapping))) or "none"
        raise BadInputError(f"{where}: missing key {key!r} (keys present: {have})")
    return mapping[key]


def as_str_list(value: Any, where: str) -> list[str]:
    return [as_str(v, f"{where}[{i}]") for i, v in enumerate(as_list(value, where))]


def as_str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise BadInputError(f"{where}: expected a non-empty string, got {_kind(value)}")
    return value


def as_float(value: Any, where: str) -> float:
    """A finite number (int or float, not bool, not a numeric string)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BadInputError(f"{where}: expected a number, got {_kind(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise BadInputError(f"{where}: expected a finite number, got {value!r}")
    return out


def as_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise BadInputError(f"{where}: expected an integer, got {_kind(value)}")
    return value


def as_vector(value: Any, n: int | Sequence[int], where: str) -> np.ndarray:
    """A list of ``n`` numbers (or one of several allowed lengths) -> float64 array ``(n,)``."""
    items = as_list(value, where)
    allowed = (n,) if isinstance(n, int) else tuple(n)
    if len(items) not in allowed:
        want = " or ".join(map(str, allowed))
        raise BadInputError(f"{where}: expected {want} numbers, got {len(items)}")
    return np.array([as_float(v, f"{where}[{i}]") for i, v in enumerate(items)], dtype=np.float64)


def as_matrix(value: Any, rows: int, cols: int, where: str) -> np.ndarray:
    """A list of ``rows`` lists of ``cols`` numbers -> float64 array ``(rows, cols)``."""
    items = as_list(value, where)
    if len(items) != rows:
        raise BadInputError(f"{where}: expected {rows} rows, got {len(items)}")
    return np.stack([as_vector(row, cols, f"{where}[{i}]") for i, row in enumerate(items)])


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


# ----------------------------------------------------------------------------------------------------------------------
# Rotations and poses
# ----------------------------------------------------------------------------------------------------------------------


def unit_quat_wxyz(q_wxyz: np.ndarray, where: str, order: str) -> np.ndarray:
    """Normalise a quaternion ``(4,)`` = (w, x, y, z); reject one whose norm is off by more than the rig tolerance.

    ``order`` is the order the file stores it in (``"x, y, z, w"``), quoted in the message since a wrong order is the
    usual cause.
    """
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(q_wxyz))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise BadInputError(
            f"{where}: quaternion norm is {norm:.6g}, expected 1 (±{QUAT_NORM_TOLERANCE}); "
            f"this format stores quaternions as ({order})"
        )
    return q_wxyz / norm


def rigid(T: np.ndarray, where: str) -> np.ndarray:
    """Check that ``T (4, 4)`` is a rigid transform (orthonormal rotation with det +1, last row 0 0 0 1) up to
    :data:`ROTATION_TOLERANCE`, and return it with the rotation block replaced by the nearest rotation (SVD)."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise BadInputError(f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    with np.errstate(over="ignore", invalid="ignore"):
        orthonormal = np.allclose(R @ R.T, np.eye(3), atol=ROTATION_TOLERANCE) and np.linalg.det(R) > 0
    if not orthonormal:
        raise BadInputError(f"{where}: the 3x3 block is not a rotation (not orthonormal, or a reflection)")
    U, _, Vt = np.linalg.svd(R)
    return make_se3(U @ Vt, T[:3, 3].copy())


def pose_from_t_q(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Translation ``(3,)`` and unit quaternion ``(4,)`` = (w, x, y, z) -> 4x4 ``a_T_b``."""
    return make_se3(quat_to_matrix(q_wxyz), t)


def quat_wxyz(a_T_b: np.ndarray) -> np.ndarray:
    """The rotation of ``a_T_b (4, 4)`` as a unit quaternion ``(4,)`` = (w, x, y, z), w >= 0."""
    return matrix_to_quat(np.ascontiguousarray(a_T_b[:3, :3]))


def pose_from_xyz_rpy(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """``xyz (3,)`` and fixed-axis ``rpy (3,)`` (R = Rz(yaw) Ry(pitch) Rx(roll), as URDF and ROS) -> 4x4 ``a_T_b``."""
    return make_se3(euler_zyx_to_matrix(rpy), xyz)


def xyz_rpy(a_T_b: np.ndarray) -> tuple[list[float], list[float]]:
    """Inverse of :func:`pose_from_xyz_rpy`: ``([x, y, z], [roll, pitch, yaw])`` in metres and radians."""
    rpy = matrix_to_euler_zyx(np.ascontiguousarray(a_T_b[:3, :3]))
    return [float(v) + 0.0 for v in a_T_b[:3, 3]], [float(v) + 0.0 for v in rpy]  # + 0.0: no "-0.0" in files


def extrinsic_dict(parent: str, parent_T_child: np.ndarray, source: ExtrinsicSource) -> dict[str, Any]:
    """The rig JSON of an ``Extrinsic`` (``parent_T_child``, 4x4) with named quaternion keys."""
    t = parent_T_child[:3, 3]
    w, x, y, z = (float(v) for v in quat_wxyz(parent_T_child))
    return {
        "parent": parent,
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": {"qw": w, "qx": x, "qy": y, "qz": z},
        "source": source,
    }


# ----------------------------------------------------------------------------------------------------------------------
# Rigs
# ----------------------------------------------------------------------------------------------------------------------


def check_rig(rig: Any, what: str) -> Rig:
    """``rig`` if it is a :class:`Rig`, else a :class:`BadInputError` saying which argument was wrong."""
    if not isinstance(rig, Rig):
        raise BadInputError(f"{what} must be a calibbev Rig, got {type(rig).__name__}")
    return rig


def find_sensor(rig: Rig, sensor_id: str | None, kind: str, what: str) -> Sensor:
    """The sensor ``sensor_id`` of type ``kind`` (the first of that type when ``sensor_id`` is None)."""
    if sensor_id is None:
        of_kind = [s for s in rig.sensors if s.type == kind]
        if not of_kind:
            raise BadInputError(f"{what}: rig {rig.name!r} has no {kind}")
        return of_kind[0]
    sensor = rig.sensor(sensor_id)
    if sensor.type != kind:
        raise BadInputError(f"{what}: sensor {sensor_id!r} is a {sensor.type}, expected a {kind}")
    return sensor


def with_base_poses(
    rig: Rig,
    targets: Mapping[str, tuple[np.ndarray, ExtrinsicSource | None]],
    intrinsics: Mapping[str, dict[str, Any]] | None = None,
) -> Rig:
    """A copy of ``rig`` whose sensors ``targets`` (sensor id -> ``(base_T_sensor 4x4, source)``) end up at the given
    base poses, each still expressed in its existing parent frame; ``source`` None keeps the sensor's source.

    Frames are visited parents-first, so a target whose parent is itself moved (or is another target) still lands at
    its pose; frames that are not targets keep their ``parent_T_frame`` and so move with their parent. ``intrinsics``
    (sensor id -> rig JSON of ``Intrinsics``) replaces the intrinsics of those sensors.
    """
    data = rig.to_dict()
    by_frame = {e["frame_id"]: e for e in [*data["sensors"], *data["frames"]]}
    target_frames = {rig.sensor(sid).frame_id: (T, src) for sid, (T, src) in targets.items()}
    new_base_T: dict[str, np.ndarray] = {rig.base_frame: np.eye(4)}
    for frame_id, ext in frames_parents_first(rig):
        parent_T_frame = ext.parent_T_sensor
        if frame_id in target_frames:
            base_T_frame, source = target_frames[frame_id]
            new_parent_T_frame = se3_inverse(new_base_T[ext.parent]) @ base_T_frame
            # A target that would not move (an anchor whose parent stayed put) keeps its entry bit for bit.
            if source is not None or not np.allclose(new_parent_T_frame, parent_T_frame, rtol=0.0, atol=1e-12):
                parent_T_frame = new_parent_T_frame
                by_frame[frame_id]["extrinsic"] = extrinsic_dict(ext.parent, parent_T_frame, source or ext.source)
        new_base_T[frame_id] = new_base_T[ext.parent] @ parent_T_frame
    for sensor_id, intr in (intrinsics or {}).items():
        next(s for s in data["sensors"] if s["id"] == sensor_id)["intrinsics"] = intr
    return Rig.parse(data)


def frames_parents_first(rig: Rig) -> list[tuple[str, Extrinsic]]:
    """``(frame_id, extrinsic)`` of every non-base frame of ``rig`` (sensors and static frames), each after its
    parent; frames at the same depth keep the rig order (sensors first)."""
    ext_of = {s.frame_id: s.extrinsic for s in rig.sensors}
    ext_of.update({f.frame_id: f.extrinsic for f in rig.frames})

    def depth(frame_id: str) -> int:
        d = 0
        while frame_id != rig.base_frame:
            frame_id = ext_of[frame_id].parent
            d += 1
        return d

    return sorted(ext_of.items(), key=lambda item: depth(item[0]))


def intrinsics_dict(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, distortion_model: str, D: Sequence[float]
) -> dict[str, Any]:
    """The rig JSON of an ``Intrinsics`` (validated later, together with the rig, by :meth:`Rig.parse`)."""
    return {
        "model": "pinhole",
        "width": width,
        "height": height,
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "distortion_model": distortion_model,
        "D": [float(d) for d in D],
    }


def radtan_coeffs(intr: Intrinsics, n: int, what: str) -> list[float]:
    """The plumb-bob (OpenCV k1, k2, p1, p2[, k3, k4, k5, k6]) coefficients of ``intr`` as exactly ``n`` values.

    ``none`` gives zeros; shorter lists are padded with zeros; coefficients beyond ``n`` must be zero, since dropping
    them would change the lens model silently (a :class:`BadInputError` naming ``what`` says which were non-zero).
    """
    if intr.distortion_model == "equidistant":
        raise BadInputError(f"{what}: equidistant distortion cannot be written as plumb_bob/radtan")
    D = [float(d) for d in intr.D] if intr.distortion_model == "plumb_bob" else []
    dropped = D[n:]
    if any(d != 0.0 for d in dropped):
        raise BadInputError(
            f"{what}: plumb_bob coefficients {D} have non-zero terms beyond the {n} this format stores "
            f"({dropped}); refusing to drop them"
        )
    return (D + [0.0] * n)[:n]
