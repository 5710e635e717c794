"""Autoware ``sensor_kit_calibration.yaml`` / ``sensors_calibration.yaml``: ``{parent: {child: {x, y, z, roll, pitch,
yaw}}}``, each child's pose in the parent frame with fixed-axis angles ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

Cameras are written as Autoware's ``<name>/camera_link``, a body frame (x forward, y left, z up), not the optical
frame (x right, y down, z forward) that the rig and the image use; the fixed rotation between the two is
:data:`CAMERA_LINK_T_OPTICAL`. LiDARs are written as ``<name>_base_link`` and taken to coincide with the LiDAR's
measurement frame (Autoware's LiDAR description may add a mounting offset between the two: it is not in this file).

The file has no intrinsics and no sensor types, so import (:func:`rig_from_sensor_kit_calibration`) updates the poses
of an existing ``base_rig``, matching entries by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from calibbev.errors import BadInputError
from calibbev.geometry import VOL_R_RIG, make_se3, se3_inverse
from calibbev.rig import ExtrinsicSource, Rig, Sensor
from calibbev.rig_formats._common import (
    as_float,
    as_mapping,
    as_str,
    check_rig,
    dump_yaml,
    load_yaml,
    pose_from_xyz_rpy,
    require,
    with_base_poses,
    xyz_rpy,
)

FMT = "autoware"
#: ``camera_link_T_optical`` (4x4): the optical frame in Autoware's camera_link. Its columns are the optical axes in
#: camera_link coordinates: optical x (right) = -y, optical y (down) = -z, optical z (forward) = +x.
CAMERA_LINK_T_OPTICAL = make_se3(VOL_R_RIG.T.copy(), np.zeros(3))
_POSE_KEYS = ("x", "y", "z", "roll", "pitch", "yaw")

__all__ = ["CAMERA_LINK_T_OPTICAL", "autoware_name", "export_autoware", "import_autoware",
           "rig_from_sensor_kit_calibration", "sensor_kit_calibration"]


def autoware_name(sensor: Sensor, names: Mapping[str, str] | None = None) -> str:
    """The Autoware frame name of ``sensor``: ``names[sensor.id]`` if given, else ``<id>/camera_link`` for a camera and
    ``<id>_base_link`` for a LiDAR."""
    if names and sensor.id in names:
        return names[sensor.id]
    return f"{sensor.id}/camera_link" if sensor.type == "camera" else f"{sensor.id}_base_link"


def _name_table(rig: Rig, names: Mapping[str, str] | None) -> dict[str, Sensor]:
    """Autoware name -> sensor, checking that ``names`` refers to sensors of ``rig`` and that names are unique."""
    for sensor_id, name in as_mapping(names or {}, f"{FMT} names").items():
        rig.sensor(sensor_id)
        as_str(name, f"{FMT} names[{sensor_id!r}]")
    table: dict[str, Sensor] = {}
    for s in rig.sensors:
        name = autoware_name(s, names)
        if name in table:
            raise BadInputError(f"{FMT}: sensors {table[name].id!r} and {s.id!r} both map to the name {name!r}")
        table[name] = s
    return table


# ----------------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------------


def sensor_kit_calibration(
    rig: Rig, names: Mapping[str, str] | None = None, frame: str | None = None
) -> dict[str, dict[str, dict[str, float]]]:
    """``{frame: {name: {x, y, z, roll, pitch, yaw}}}`` for every sensor of ``rig``.

    ``frame`` is the rig frame the poses are expressed in, and the file's top-level key (default: the base frame;
    pass ``"sensor_kit_base_link"`` for a sensor-kit file when the rig has that frame). Cameras are written as
    ``frame_T_camera_link = frame_T_optical @ inv(camera_link_T_optical)``, LiDARs as ``frame_T_lidar``.
    """
    frame = frame or rig.base_frame
    entries: dict[str, dict[str, float]] = {}
    for name, s in _name_table(rig, names).items():
        frame_T_sensor = rig.T(frame, s.frame_id)
        if s.type == "camera":
            frame_T_sensor = frame_T_sensor @ se3_inverse(CAMERA_LINK_T_OPTICAL)
        xyz, rpy = xyz_rpy(frame_T_sensor)
        entries[name] = dict(zip(_POSE_KEYS, [*xyz, *rpy], strict=True))
    return {frame: entries}


def export_autoware(rig: Rig, names: Mapping[str, str] | None = None, frame: str | None = None) -> str:
    """The YAML text of :func:`sensor_kit_calibration`."""
    return dump_yaml(sensor_kit_calibration(rig, names, frame))


# ----------------------------------------------------------------------------------------------------------------------
# Import
# ----------------------------------------------------------------------------------------------------------------------


def import_autoware(
    text: str | bytes,
    base_rig: Rig,
    names: Mapping[str, str] | None = None,
    frame: str | None = None,
    strict: bool = True,
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """``base_rig`` updated from ``sensor_kit_calibration.yaml`` text; see :func:`rig_from_sensor_kit_calibration`."""
    return rig_from_sensor_kit_calibration(load_yaml(text, FMT), base_rig, names, frame, strict, source)


def rig_from_sensor_kit_calibration(
    data: Any,
    base_rig: Rig,
    names: Mapping[str, str] | None = None,
    frame: str | None = None,
    strict: bool = True,
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """A copy of ``base_rig`` with the sensor poses of an Autoware calibration file (parsed YAML).

    Args:
        data: ``{parent: {name: {x, y, z, roll, pitch, yaw}}}`` with exactly one parent.
        base_rig: supplies the sensors (types, intrinsics, parents); each listed sensor gets the file's pose, still
            expressed in its own parent frame.
        names: sensor id -> Autoware name, for sensors whose name is not the default of :func:`autoware_name`.
        frame: the ``base_rig`` frame the poses are in; default: the file's parent key, which must then be a frame of
            ``base_rig``.
        strict: an entry that names no sensor of ``base_rig`` is an error (True) or skipped (False: real sensor
            kits also list IMUs, GNSS antennas, radars).
        source: ``extrinsic.source`` of the updated sensors.

    Cameras: ``base_T_optical = base_T_frame @ frame_T_camera_link @ camera_link_T_optical``.
    """
    rig = check_rig(base_rig, f"{FMT} import: base_rig")
    top = as_mapping(data, FMT)
    if len(top) != 1:
        raise BadInputError(f"{FMT}: expected one top-level parent frame, got {len(top)}: {', '.join(map(str, top))}")
    ((parent, children),) = top.items()
    frame = frame or _parent_frame(rig, str(parent))
    base_T_frame = rig.base_T(frame)
    table = _name_table(rig, names)
    targets: dict[str, tuple[np.ndarray, ExtrinsicSource | None]] = {}
    for name, pose in as_mapping(children, f"{FMT} {parent}").items():
        where = f"{FMT} {parent}.{name}"
        sensor = table.get(str(name))
        if sensor is None:
            if strict:
                raise BadInputError(f"{where}: names no sensor of rig {rig.name!r} (known names: "
                                    f"{', '.join(table)}); pass names={{sensor_id: name}} or strict=False")
            continue
        frame_T_sensor = _pose(pose, where)
        if sensor.type == "camera":
            frame_T_sensor = frame_T_sensor @ CAMERA_LINK_T_OPTICAL
        targets[sensor.id] = (base_T_frame @ frame_T_sensor, source)
    return with_base_poses(rig, targets)


def _parent_frame(rig: Rig, parent: str) -> str:
    if parent not in rig.frame_ids:
        raise BadInputError(
            f"{FMT}: the file's parent frame {parent!r} is not a frame of rig {rig.name!r} "
            f"(frames: {', '.join(rig.frame_ids)}); pass frame= to say which rig frame the poses are in"
        )
    return parent


def _pose(value: Any, where: str) -> np.ndarray:
    """``parent_T_child`` (4x4) from ``{x, y, z, roll, pitch, yaw}``."""
    m = as_mapping(value, where)
    x, y, z, roll, pitch, yaw = (as_float(require(m, k, where), f"{where}.{k}") for k in _POSE_KEYS)
    return pose_from_xyz_rpy(np.array([x, y, z]), np.array([roll, pitch, yaw]))
