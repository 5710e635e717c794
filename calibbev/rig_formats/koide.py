"""``calib.json`` of koide3/direct_visual_lidar_calibration: one camera and one LiDAR.

* ``camera``: ``camera_model`` (``plumb_bob`` = OpenCV k1, k2, p1, p2, k3; ``fisheye`` = equidistant k1..k4),
  ``intrinsics: [fx, fy, cx, cy]``, ``distortion_coeffs``.
* ``results.T_lidar_camera``: ``lidar_T_camera`` (the camera's optical frame in the LiDAR frame) as
  ``[x, y, z, qx, qy, qz, qw]``: quaternion in **x, y, z, w** order, after the translation.

The tool calibrates the LiDAR-camera extrinsic only (intrinsics are its input), so import
(:func:`rig_from_koide_calib`) updates a ``base_rig``: the camera stays where ``base_rig`` puts it and the LiDAR moves,
``base_T_lidar = base_T_camera @ inv(lidar_T_camera)``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import se3_inverse
from calibbev.rig import Rig, Sensor
from calibbev.rig_formats._common import (
    as_mapping,
    as_vector,
    check_rig,
    find_sensor,
    load_json,
    pose_from_t_q,
    quat_wxyz,
    radtan_coeffs,
    require,
    unit_quat_wxyz,
    with_base_poses,
)

FMT = "koide"
#: koide camera_model -> (rig distortion_model, number of coefficients).
_FROM_KOIDE = {"plumb_bob": ("plumb_bob", 5), "fisheye": ("equidistant", 4)}
#: Intrinsics in the file and in ``base_rig`` must agree to this (relative and absolute, pixels).
INTRINSICS_TOLERANCE = 1e-6

__all__ = ["export_koide", "import_koide", "koide_calib", "rig_from_koide_calib"]


# ----------------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------------


def koide_calib(rig: Rig, camera_id: str | None = None, lidar_id: str | None = None) -> dict[str, Any]:
    """``{"camera": {...}, "results": {"T_lidar_camera": [x, y, z, qx, qy, qz, qw]}}`` for one camera-LiDAR pair of
    ``rig`` (default: its first camera and first LiDAR). ``none`` distortion is written as plumb_bob zeros."""
    cam = find_sensor(rig, camera_id, "camera", f"{FMT} export")
    lidar = find_sensor(rig, lidar_id, "lidar", f"{FMT} export")
    lidar_T_camera = rig.T(lidar.frame_id, cam.frame_id)
    w, x, y, z = (float(v) for v in quat_wxyz(lidar_T_camera))
    return {
        "camera": _camera_entry(cam),
        "results": {"T_lidar_camera": [*(float(v) for v in lidar_T_camera[:3, 3]), x, y, z, w]},
    }


def export_koide(rig: Rig, camera_id: str | None = None, lidar_id: str | None = None) -> str:
    """The JSON text of :func:`koide_calib`."""
    return json.dumps(koide_calib(rig, camera_id, lidar_id), indent=2) + "\n"


def _camera_entry(cam: Sensor) -> dict[str, Any]:
    intr = cam.intrinsics
    assert intr is not None  # cameras always have intrinsics (Sensor validation)
    if intr.distortion_model == "equidistant":
        model, coeffs = "fisheye", [float(d) for d in intr.D]
    else:
        model, coeffs = "plumb_bob", radtan_coeffs(intr, 5, f"{FMT}: camera {cam.id!r}")
    return {"camera_model": model, "intrinsics": [intr.fx, intr.fy, intr.cx, intr.cy], "distortion_coeffs": coeffs}


# ----------------------------------------------------------------------------------------------------------------------
# Import
# ----------------------------------------------------------------------------------------------------------------------


def import_koide(
    text: str | bytes,
    base_rig: Rig,
    camera_id: str | None = None,
    lidar_id: str | None = None,
    check_intrinsics: bool = True,
) -> Rig:
    """``base_rig`` with the LiDAR moved by a ``calib.json``; see :func:`rig_from_koide_calib`."""
    return rig_from_koide_calib(load_json(text, FMT), base_rig, camera_id, lidar_id, check_intrinsics)


def rig_from_koide_calib(
    data: Any,
    base_rig: Rig,
    camera_id: str | None = None,
    lidar_id: str | None = None,
    check_intrinsics: bool = True,
) -> Rig:
    """A copy of ``base_rig`` whose LiDAR ``lidar_id`` is placed by ``results.T_lidar_camera`` relative to camera
    ``camera_id`` (defaults: the first camera and first LiDAR), with ``extrinsic.source = "calibrated"``.

    The camera keeps its ``base_rig`` pose: ``base_T_lidar = base_T_camera @ inv(lidar_T_camera)``. With
    ``check_intrinsics`` the file's camera model and intrinsics must match the camera's in ``base_rig`` (the file
    came from another camera otherwise); a mismatch raises :class:`BadInputError`.
    """
    rig = check_rig(base_rig, f"{FMT} import: base_rig")
    top = as_mapping(data, FMT)
    cam = find_sensor(rig, camera_id, "camera", f"{FMT} import")
    lidar = find_sensor(rig, lidar_id, "lidar", f"{FMT} import")
    file_intr = _parse_camera(as_mapping(require(top, "camera", FMT), f"{FMT} camera"), f"{FMT} camera")
    if check_intrinsics:
        _check_same_camera(cam, file_intr)
    results = as_mapping(require(top, "results", FMT), f"{FMT} results")
    where = f"{FMT} results.T_lidar_camera"
    lidar_T_camera = _pose7(require(results, "T_lidar_camera", f"{FMT} results"), where)
    base_T_camera = rig.base_T(cam.id)
    base_T_lidar = base_T_camera @ se3_inverse(lidar_T_camera)
    return with_base_poses(rig, {lidar.id: (base_T_lidar, "calibrated"), cam.id: (base_T_camera, None)})


def _pose7(value: Any, where: str) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` -> 4x4."""
    v = as_vector(value, 7, where)
    q_wxyz = unit_quat_wxyz(np.array([v[6], v[3], v[4], v[5]]), where, "x, y, z, qx, qy, qz, qw")
    return pose_from_t_q(v[:3], q_wxyz)


def _parse_camera(m: Mapping[str, Any], where: str) -> tuple[str, np.ndarray, np.ndarray]:
    """``(rig distortion_model, [fx, fy, cx, cy], D)`` of the file's camera."""
    model = require(m, "camera_model", where)
    if not isinstance(model, str) or model not in _FROM_KOIDE:
        raise UnsupportedFormatError(
            f"{where}.camera_model: {model!r} is not supported (supported: {', '.join(_FROM_KOIDE)})"
        )
    rig_model, n_coeffs = _FROM_KOIDE[model]
    K4 = as_vector(require(m, "intrinsics", where), 4, f"{where}.intrinsics")
    D = as_vector(require(m, "distortion_coeffs", where), n_coeffs, f"{where}.distortion_coeffs")
    return rig_model, K4, D


def _check_same_camera(cam: Sensor, file_intr: tuple[str, np.ndarray, np.ndarray]) -> None:
    model, K4, D = file_intr
    intr = cam.intrinsics
    assert intr is not None  # cameras always have intrinsics (Sensor validation)
    rig_family = "equidistant" if intr.distortion_model == "equidistant" else "plumb_bob"
    rig_K4 = np.array([intr.fx, intr.fy, intr.cx, intr.cy])
    rig_D = np.array(intr.D if rig_family == "equidistant" else radtan_coeffs(intr, 8, f"{FMT} camera {cam.id!r}"))
    file_D = np.pad(D, (0, len(rig_D) - len(D))) if len(D) < len(rig_D) else D
    same = (
        model == rig_family
        and np.allclose(K4, rig_K4, rtol=INTRINSICS_TOLERANCE, atol=INTRINSICS_TOLERANCE)
        and len(file_D) == len(rig_D)
        and np.allclose(file_D, rig_D, rtol=INTRINSICS_TOLERANCE, atol=INTRINSICS_TOLERANCE)
    )
    if not same:
        raise BadInputError(
            f"{FMT}: the file's camera ({model}, intrinsics {K4.tolist()}, D {D.tolist()}) does not match camera "
            f"{cam.id!r} of the rig ({intr.distortion_model}, intrinsics {rig_K4.tolist()}, D {list(intr.D)}); "
            "pass camera_id for another camera, or check_intrinsics=False"
        )
