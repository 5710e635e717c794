"""ROS 2 ``/tf_static``: a ``tf2_msgs/TFMessage`` as JSON, ``{"transforms": [TransformStamped, ...]}``.

Each ``geometry_msgs/TransformStamped`` is ``header.frame_id`` = parent, ``child_frame_id`` = child and ``transform`` =
``parent_T_child`` (the child's pose in the parent, as the rig's ``extrinsic``), with the rotation as a quaternion with
named keys in ROS order ``{"x", "y", "z", "w"}``.

A tf tree does not say which frames are sensors, nor carries intrinsics, so :func:`rig_from_transforms` takes them as
hints: ``sensor_types`` (frame id -> ``"camera"``/``"lidar"``) and ``intrinsics`` (frame id -> ``CameraInfo``-like
mapping or :class:`Intrinsics`; a frame with intrinsics is a camera). Every other frame of the tree becomes a
:class:`StaticFrame`, so the tree keeps its shape.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.rig import ExtrinsicSource, Intrinsics, Rig
from calibbev.rig_formats._common import (
    as_float,
    as_int,
    as_list,
    as_mapping,
    as_str,
    as_vector,
    extrinsic_dict,
    frames_parents_first,
    intrinsics_dict,
    load_json,
    pose_from_t_q,
    quat_wxyz,
    require,
    unit_quat_wxyz,
)

FMT = "tf_static"
SensorType = Literal["camera", "lidar"]
#: A ``sensor_msgs/CameraInfo`` as a dict (ROS 2 lower-case ``k``/``d`` or ROS 1 ``K``/``D``), a rig ``Intrinsics`` JSON
#: object, or an :class:`Intrinsics`.
CameraInfoLike = Intrinsics | Mapping[str, Any]

#: ``CameraInfo.distortion_model`` -> the rig's ``distortion_model``.
_ROS_DISTORTION = {"plumb_bob": "plumb_bob", "rational_polynomial": "plumb_bob", "equidistant": "equidistant"}

__all__ = ["export_tf_static", "import_tf_static", "intrinsics_from_camera_info", "rig_from_transforms",
           "transforms_from_rig"]


# ----------------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------------


def transforms_from_rig(rig: Rig, stamp_ns: int = 0) -> list[dict[str, Any]]:
    """One ``TransformStamped`` dict per sensor and static frame of ``rig`` (``parent_T_frame``), parents first.

    ``stamp_ns`` (integer nanoseconds) goes into every ``header.stamp`` as ``{"sec", "nanosec"}``; static transforms
    are conventionally stamped 0.
    """
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int) or stamp_ns < 0:
        raise BadInputError(f"{FMT}: stamp_ns must be a non-negative integer (nanoseconds), got {stamp_ns!r}")
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    out = []
    for frame_id, ext in frames_parents_first(rig):
        parent_T_frame = ext.parent_T_sensor
        t = parent_T_frame[:3, 3]
        w, x, y, z = (float(v) for v in quat_wxyz(parent_T_frame))
        out.append({
            "header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": ext.parent},
            "child_frame_id": frame_id,
            "transform": {
                "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
                "rotation": {"x": x, "y": y, "z": z, "w": w},
            },
        })
    return out


def export_tf_static(rig: Rig, stamp_ns: int = 0) -> str:
    """``rig`` as the JSON of a ``tf2_msgs/TFMessage`` (see :func:`transforms_from_rig`)."""
    return json.dumps({"transforms": transforms_from_rig(rig, stamp_ns)}, indent=2) + "\n"


# ----------------------------------------------------------------------------------------------------------------------
# Import
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Edge:
    parent: str
    child: str
    parent_T_child: np.ndarray  # 4, 4


def import_tf_static(
    text: str | bytes,
    base_frame: str | None = None,
    sensor_types: Mapping[str, SensorType] | None = None,
    intrinsics: Mapping[str, CameraInfoLike] | None = None,
    *,
    name: str = "tf_static",
    source: ExtrinsicSource = "prior",
) -> Rig:
    """A rig from the JSON of a ``TFMessage`` (``{"transforms": [...]}``, or the bare list); see
    :func:`rig_from_transforms` for the arguments."""
    data = load_json(text, FMT)
    if isinstance(data, Mapping):
        data = require(data, "transforms", FMT)
    return rig_from_transforms(as_list(data, f"{FMT} transforms"), base_frame, sensor_types, intrinsics,
                               name=name, source=source)


def rig_from_transforms(
    transforms: Sequence[Mapping[str, Any]],
    base_frame: str | None = None,
    sensor_types: Mapping[str, SensorType] | None = None,
    intrinsics: Mapping[str, CameraInfoLike] | None = None,
    *,
    name: str = "tf_static",
    source: ExtrinsicSource = "prior",
) -> Rig:
    """Build a rig from ``TransformStamped`` dicts.

    Args:
        transforms: each ``parent_T_child``; a child listed twice keeps its last transform (as tf does) but must not
            change parent.
        base_frame: the rig's base. None: the tree's single root (an error when the transforms form several trees).
            Given: only the frames below it are kept, so a larger tf forest (``map``/``odom``, other robots, a
            ``base_footprint`` above ``base_link``) can be cut down to the vehicle.
        sensor_types: frame id -> ``"camera"``/``"lidar"``; sensor ids are the frame ids.
        intrinsics: frame id -> ``CameraInfo``-like mapping or :class:`Intrinsics`; every camera needs one, and a frame
            given intrinsics is a camera even if ``sensor_types`` does not list it.
        name: the rig's name (a tf tree has none).
        source: the ``extrinsic.source`` of every frame.

    Frames that are not sensors become static frames. Raises :class:`BadInputError` for malformed transforms,
    cycles, a frame with two parents, several roots without ``base_frame``, hints naming unknown frames, or no
    sensors at all.
    """
    edges = _parse_edges(as_list(transforms, f"{FMT} transforms"))
    base = _choose_base(edges, base_frame)
    kept = [e for e in edges.values() if _is_below(e.child, base, edges)]
    types = _sensor_types(sensor_types or {}, intrinsics or {}, base, edges, kept)
    sensors, frames = [], []
    for e in kept:
        ext = extrinsic_dict(e.parent, e.parent_T_child, source)
        kind = types.get(e.child)
        if kind is None:
            frames.append({"frame_id": e.child, "extrinsic": ext})
            continue
        sensor: dict[str, Any] = {"id": e.child, "type": kind, "frame_id": e.child, "extrinsic": ext}
        if kind == "camera":
            info = (intrinsics or {}).get(e.child)
            if info is None:
                raise BadInputError(f"{FMT}: camera frame {e.child!r} needs intrinsics (intrinsics={{frame: ...}})")
            sensor["intrinsics"] = intrinsics_from_camera_info(info, f"{FMT} intrinsics[{e.child!r}]")
        sensors.append(sensor)
    if not sensors:
        raise BadInputError(
            f"{FMT}: no sensor frames below {base!r}; pass sensor_types={{frame_id: 'camera'|'lidar'}} "
            "(and intrinsics for cameras) to say which frames are sensors"
        )
    return Rig.parse({"name": name, "base_frame": base, "sensors": sensors, "frames": frames})


def _parse_edges(items: list[Any]) -> dict[str, _Edge]:
    """child frame -> its edge, checking that no frame has two parents."""
    edges: dict[str, _Edge] = {}
    for i, item in enumerate(items):
        edge = _parse_transform(item, f"{FMT} transforms[{i}]")
        old = edges.get(edge.child)
        if old is not None and old.parent != edge.parent:
            raise BadInputError(
                f"{FMT} transforms[{i}]: frame {edge.child!r} has two parents, {old.parent!r} and {edge.parent!r}"
            )
        edges[edge.child] = edge
    if not edges:
        raise BadInputError(f"{FMT}: no transforms")
    return edges


def _parse_transform(item: Any, where: str) -> _Edge:
    m = as_mapping(item, where)
    header = as_mapping(require(m, "header", where), f"{where}.header")
    parent = as_str(require(header, "frame_id", f"{where}.header"), f"{where}.header.frame_id")
    child = as_str(require(m, "child_frame_id", where), f"{where}.child_frame_id")
    if parent == child:
        raise BadInputError(f"{where}: frame {child!r} is its own parent (a cycle)")
    tf = as_mapping(require(m, "transform", where), f"{where}.transform")
    tr_where, rot_where = f"{where}.transform.translation", f"{where}.transform.rotation"
    tr = as_mapping(require(tf, "translation", f"{where}.transform"), tr_where)
    rot = as_mapping(require(tf, "rotation", f"{where}.transform"), rot_where)
    t = np.array([as_float(require(tr, k, tr_where), f"{tr_where}.{k}") for k in ("x", "y", "z")])
    q = np.array([as_float(require(rot, k, rot_where), f"{rot_where}.{k}") for k in ("w", "x", "y", "z")])
    q = unit_quat_wxyz(q, rot_where, "named keys x, y, z, w")
    return _Edge(parent=parent, child=child, parent_T_child=pose_from_t_q(t, q))


def _root(frame: str, edges: Mapping[str, _Edge]) -> str:
    """The root above ``frame``; raises on a cycle, naming it."""
    chain = [frame]
    while frame in edges:
        frame = edges[frame].parent
        if frame in chain:
            cycle = " -> ".join([*chain[chain.index(frame):], frame])
            raise BadInputError(f"{FMT}: the transforms have a cycle (child -> parent): {cycle}")
        chain.append(frame)
    return frame


def _choose_base(edges: Mapping[str, _Edge], base_frame: str | None) -> str:
    roots = sorted({_root(child, edges) for child in edges})
    if base_frame is None:
        if len(roots) > 1:
            raise BadInputError(f"{FMT}: the transforms form {len(roots)} trees (roots: {', '.join(roots)}); "
                                "pass base_frame to choose one")
        return roots[0]
    known = set(edges) | {e.parent for e in edges.values()}
    if base_frame not in known:
        raise BadInputError(f"{FMT}: base_frame {base_frame!r} is not in the transforms (frames: {_names(known)})")
    return base_frame


def _is_below(frame: str, base: str, edges: Mapping[str, _Edge]) -> bool:
    while frame in edges:
        frame = edges[frame].parent
        if frame == base:
            return True
    return False


def _sensor_types(
    sensor_types: Mapping[str, Any],
    intrinsics: Mapping[str, Any],
    base: str,
    edges: Mapping[str, _Edge],
    kept: Sequence[_Edge],
) -> dict[str, SensorType]:
    """frame id -> sensor type from the two hints, after checking that each names a frame below ``base``."""
    below = {e.child for e in kept}
    types: dict[str, SensorType] = {}
    for frame, kind in as_mapping(sensor_types, f"{FMT} sensor_types").items():
        if kind not in ("camera", "lidar"):
            raise BadInputError(f"{FMT} sensor_types[{frame!r}]: expected 'camera' or 'lidar', got {kind!r}")
        types[frame] = kind
    for frame in as_mapping(intrinsics, f"{FMT} intrinsics"):
        if types.setdefault(frame, "camera") != "camera":
            raise BadInputError(f"{FMT}: frame {frame!r} is hinted as a {types[frame]} but has intrinsics")
    for frame in types:
        if frame == base:
            raise BadInputError(f"{FMT}: the base frame {base!r} cannot be a sensor; sensors need their own frame")
        if frame not in below:
            where = "is not below the base frame" if frame in edges else "is not in the transforms"
            raise BadInputError(f"{FMT}: sensor frame {frame!r} {where} {base!r} (frames: {_names(below)})")
    return types


def _names(frames: Any) -> str:
    names = sorted(frames)
    return ", ".join(names[:20]) + (f", ... ({len(names)} in all)" if len(names) > 20 else "")


# ----------------------------------------------------------------------------------------------------------------------
# CameraInfo
# ----------------------------------------------------------------------------------------------------------------------


def intrinsics_from_camera_info(info: CameraInfoLike, where: str = "camera_info") -> dict[str, Any]:
    """The rig JSON of the ``Intrinsics`` in ``info``.

    ``info`` is an :class:`Intrinsics`, a rig ``Intrinsics`` JSON object (has ``fx``), or a ``sensor_msgs/CameraInfo``
    as a dict: ``width``, ``height``, ``k`` (3x3 row-major, 9 numbers; ROS 1 ``K``), ``d`` (``D``) and
    ``distortion_model`` (``plumb_bob``, ``rational_polynomial`` -> plumb_bob with 8 coefficients, ``equidistant``; an
    empty model with no or all-zero coefficients means no distortion). ``R`` and ``P`` are not read.
    """
    if isinstance(info, Intrinsics):
        return info.model_dump(mode="json")
    m = as_mapping(info, where)
    if "fx" in m:
        return dict(m)
    k = as_vector(_either(m, "k", "K", where), 9, f"{where}.k")
    if k[1] != 0.0:
        raise BadInputError(f"{where}.k: skewed camera matrices (k[1] = {k[1]}) are not supported")
    if k[3] != 0.0 or k[6] != 0.0 or k[7] != 0.0 or k[8] != 1.0:
        raise BadInputError(f"{where}.k: expected [fx, 0, cx, 0, fy, cy, 0, 0, 1], got {k.tolist()}")
    D = as_vector(m.get("d", m.get("D", [])), range(0, 15), f"{where}.d")
    model = _ros_distortion(m.get("distortion_model", ""), D, f"{where}.distortion_model")
    width = as_int(require(m, "width", where), f"{where}.width")
    height = as_int(require(m, "height", where), f"{where}.height")
    return intrinsics_dict(width, height, k[0], k[4], k[2], k[5], model, D.tolist() if model != "none" else [])


def _either(m: Mapping[str, Any], key: str, alt: str, where: str) -> Any:
    return m[key] if key in m else require(m, alt, where)


def _ros_distortion(model: Any, D: np.ndarray, where: str) -> str:
    if model in ("", None, "none"):
        if np.any(D != 0.0):
            raise BadInputError(f"{where}: empty distortion model but non-zero coefficients {D.tolist()}")
        return "none"
    if not isinstance(model, str) or model not in _ROS_DISTORTION:
        raise UnsupportedFormatError(
            f"{where}: distortion model {model!r} is not supported (supported: {', '.join(_ROS_DISTORTION)})"
        )
    return _ROS_DISTORTION[model]
