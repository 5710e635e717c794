"""nuScenes ``sensor`` + ``calibrated_sensor`` records, as one JSON object
``{"sensor": [...], "calibrated_sensor": [...]}``.

* ``sensor``: ``{"token", "channel", "modality"}``; ``channel`` is the sensor id (``CAM_FRONT``), ``modality``
  ``"camera"``/``"lidar"`` (``"radar"`` records are skipped on import: the rig has no radar type).
* ``calibrated_sensor``: ``{"token", "sensor_token", "translation": [x, y, z], "rotation": [w, x, y, z],
  "camera_intrinsic": 3x3 or []}``; the pose is ``ego_T_sensor`` (the sensor in the ego frame = the rig's base
  frame), the quaternion in nuScenes' **w, x, y, z** order.

nuScenes images are undistorted and ``calibrated_sensor`` has no image size: export refuses distorted cameras (unless
``drop_distortion``), import takes sizes from ``image_sizes`` and otherwise assumes nuScenes' 1600x900. Tokens are
deterministic (UUID5 of the rig name and sensor id, as 32 hex digits), so re-exporting a rig gives the same file.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np

from calibbev.errors import BadInputError
from calibbev.rig import ExtrinsicSource, Rig
from calibbev.rig_formats._common import (
    as_int,
    as_list,
    as_mapping,
    as_matrix,
    as_str,
    as_vector,
    extrinsic_dict,
    intrinsics_dict,
    load_json,
    pose_from_t_q,
    quat_wxyz,
    require,
    unit_quat_wxyz,
)

FMT = "nuscenes"
#: (width, height) assumed for cameras that ``image_sizes`` does not list: nuScenes' camera resolution.
DEFAULT_IMAGE_SIZE = (1600, 900)
_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://calibbev.dev/rig_formats/nuscenes")
_MODALITIES = ("camera", "lidar", "radar")

__all__ = ["DEFAULT_IMAGE_SIZE", "export_nuscenes", "import_nuscenes", "nuscenes_records", "rig_from_nuscenes_records",
           "token"]


def token(kind: str, rig_name: str, sensor_id: str) -> str:
    """A deterministic nuScenes-style token (32 hex digits) for record ``kind`` of sensor ``sensor_id``."""
    return uuid.uuid5(_NAMESPACE, f"{kind}/{rig_name}/{sensor_id}").hex


# ----------------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------------


def nuscenes_records(rig: Rig, drop_distortion: bool = False) -> dict[str, list[dict[str, Any]]]:
    """``{"sensor": [...], "calibrated_sensor": [...]}``, one record each per sensor of ``rig`` (``ego_T_sensor`` =
    ``rig.base_T(sensor)``). A camera with distortion raises :class:`BadInputError` unless ``drop_distortion``."""
    sensors, calibrated = [], []
    for s in rig.sensors:
        sensor_tok = token("sensor", rig.name, s.id)
        ego_T_sensor = rig.base_T(s.id)
        K: list[list[float]] = []
        if s.intrinsics is not None:
            if s.intrinsics.is_distorted and not drop_distortion:
                raise BadInputError(
                    f"{FMT}: camera {s.id!r} has {s.intrinsics.distortion_model} distortion, which nuScenes cannot "
                    "store (its images are undistorted); pass drop_distortion=True to write the pinhole part only"
                )
            K = s.intrinsics.K.tolist()
        sensors.append({"token": sensor_tok, "channel": s.id, "modality": s.type})
        calibrated.append({
            "token": token("calibrated_sensor", rig.name, s.id),
            "sensor_token": sensor_tok,
            "translation": [float(v) for v in ego_T_sensor[:3, 3]],
            "rotation": [float(v) for v in quat_wxyz(ego_T_sensor)],
            "camera_intrinsic": K,
        })
    return {"sensor": sensors, "calibrated_sensor": calibrated}


def export_nuscenes(rig: Rig, drop_distortion: bool = False) -> str:
    """The JSON text of :func:`nuscenes_records`."""
    return json.dumps(nuscenes_records(rig, drop_distortion), indent=2) + "\n"


# ----------------------------------------------------------------------------------------------------------------------
# Import
# ----------------------------------------------------------------------------------------------------------------------


def import_nuscenes(
    text: str | bytes,
    *,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    name: str = "nuscenes",
    base_frame: str = "base_link",
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """A rig from ``{"sensor": [...], "calibrated_sensor": [...]}`` JSON; see :func:`rig_from_nuscenes_records`."""
    data = as_mapping(load_json(text, FMT), FMT)
    return rig_from_nuscenes_records(
        require(data, "sensor", FMT), require(data, "calibrated_sensor", FMT),
        image_sizes=image_sizes, name=name, base_frame=base_frame, source=source,
    )


def rig_from_nuscenes_records(
    sensors: Any,
    calibrated_sensors: Any,
    *,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    name: str = "nuscenes",
    base_frame: str = "base_link",
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """Build a rig from nuScenes' ``sensor`` and ``calibrated_sensor`` tables (lists of dicts, as in the dataset's
    ``sensor.json`` / ``calibrated_sensor.json``).

    Every calibrated sensor becomes a sensor with id and frame id = its channel and parent ``base_frame`` (the ego
    frame). ``image_sizes``: channel -> (width, height); cameras not listed get :data:`DEFAULT_IMAGE_SIZE`. Each
    channel must have exactly one ``calibrated_sensor`` record (a dataset-wide table holds one per log: select the
    records of one log first).
    """
    channels = _sensor_table(as_list(sensors, f"{FMT} sensor"))
    sizes = _image_sizes(image_sizes or {})
    out: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    for i, rec in enumerate(as_list(calibrated_sensors, f"{FMT} calibrated_sensor")):
        where = f"{FMT} calibrated_sensor[{i}]"
        m = as_mapping(rec, where)
        sensor_tok = as_str(require(m, "sensor_token", where), f"{where}.sensor_token")
        if sensor_tok not in channels:
            raise BadInputError(f"{where}: sensor_token {sensor_tok!r} is not in the sensor table")
        channel, modality = channels[sensor_tok]
        if modality == "radar":
            continue
        if channel in seen:
            raise BadInputError(f"{where}: channel {channel!r} already has calibrated_sensor[{seen[channel]}]; "
                                "pass the records of one log only")
        seen[channel] = i
        out.append(_sensor(m, where, channel, modality, sizes.get(channel, DEFAULT_IMAGE_SIZE), base_frame, source))
    if not out:
        raise BadInputError(f"{FMT}: no camera or lidar calibrated_sensor records")
    return Rig.parse({"name": name, "base_frame": base_frame, "sensors": out})


def _sensor_table(items: list[Any]) -> dict[str, tuple[str, str]]:
    """sensor token -> (channel, modality)."""
    table: dict[str, tuple[str, str]] = {}
    channels: set[str] = set()
    for i, rec in enumerate(items):
        where = f"{FMT} sensor[{i}]"
        m = as_mapping(rec, where)
        tok = as_str(require(m, "token", where), f"{where}.token")
        channel = as_str(require(m, "channel", where), f"{where}.channel")
        modality = require(m, "modality", where)
        if modality not in _MODALITIES:
            raise BadInputError(f"{where}.modality: expected one of {', '.join(_MODALITIES)}, got {modality!r}")
        if tok in table or channel in channels:
            raise BadInputError(f"{where}: duplicate token {tok!r} or channel {channel!r}")
        table[tok] = (channel, modality)
        channels.add(channel)
    return table


def _image_sizes(sizes: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
    out = {}
    for channel, wh in as_mapping(sizes, f"{FMT} image_sizes").items():
        where = f"{FMT} image_sizes[{channel!r}]"
        items = as_list(wh, where)
        if len(items) != 2:
            raise BadInputError(f"{where}: expected (width, height), got {items!r}")
        out[channel] = (as_int(items[0], f"{where}[0]"), as_int(items[1], f"{where}[1]"))
    return out


def _sensor(
    m: Mapping[str, Any],
    where: str,
    channel: str,
    modality: str,
    size: tuple[int, int],
    base_frame: str,
    source: ExtrinsicSource,
) -> dict[str, Any]:
    """The rig JSON of one sensor from its ``calibrated_sensor`` record."""
    t = as_vector(require(m, "translation", where), 3, f"{where}.translation")
    q = as_vector(require(m, "rotation", where), 4, f"{where}.rotation")
    q = unit_quat_wxyz(q, f"{where}.rotation", "w, x, y, z")
    sensor: dict[str, Any] = {
        "id": channel,
        "type": modality,
        "frame_id": channel,
        "extrinsic": extrinsic_dict(base_frame, pose_from_t_q(t, q), source),
    }
    K_raw = m.get("camera_intrinsic", [])
    if modality == "lidar":
        if K_raw not in ([], None):
            raise BadInputError(f"{where}.camera_intrinsic: a lidar has no intrinsics, expected []")
        return sensor
    K = as_matrix(K_raw, 3, 3, f"{where}.camera_intrinsic")
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise BadInputError(
            f"{where}.camera_intrinsic: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    sensor["intrinsics"] = intrinsics_dict(size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2], "none", [])
    return sensor
