"""Kalibr camera chain (``camchain.yaml``): the intrinsics of cameras cam0..camN and their chained extrinsics.

Per camera: ``camera_model: pinhole``, ``intrinsics: [fu, fv, pu, pv]``, ``distortion_model`` (``radtan`` = OpenCV
plumb_bob k1, k2, p1, p2; ``equidistant`` = Kannala-Brandt k1..k4), ``distortion_coeffs``, ``resolution: [w, h]``,
``rostopic`` and, for n >= 1, ``T_cn_cnm1``: the 4x4 ``cam_n_T_cam_{n-1}`` (maps points of the previous camera into this
one). Kalibr frames are optical (x right, y down, z forward), as the rig's camera frames.

A camera chain has no base frame and no LiDAR, so import (:func:`rig_from_camchain`) needs a ``base_rig``: cam0 keeps
its pose from ``base_rig``, each later camera is placed by the chain, and every camera's intrinsics are replaced by the
file's. Cameras are matched to the rig by ``camera_ids`` or else by ``rostopic``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import se3_inverse
from calibbev.rig import ExtrinsicSource, Rig, Sensor
from calibbev.rig_formats._common import (
    as_int,
    as_list,
    as_mapping,
    as_matrix,
    as_str,
    as_str_list,
    as_vector,
    check_rig,
    dump_yaml,
    intrinsics_dict,
    load_yaml,
    radtan_coeffs,
    require,
    rigid,
    with_base_poses,
)

FMT = "kalibr"
_CAM_KEY = re.compile(r"^cam(\d+)$")
#: kalibr distortion_model -> (rig distortion_model, number of coefficients in the file).
_FROM_KALIBR = {"radtan": ("plumb_bob", 4), "equidistant": ("equidistant", 4), "none": ("none", 0)}

__all__ = ["camchain", "export_kalibr", "import_kalibr", "kalibr_topic", "rig_from_camchain"]


def kalibr_topic(sensor: Sensor) -> str:
    """The ``rostopic`` written for ``sensor``: its topic, or ``/<id>/image_raw`` when it has none."""
    return sensor.topic or f"/{sensor.id}/image_raw"


# ----------------------------------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------------------------------


def camchain(rig: Rig, camera_ids: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """The camchain of ``rig``'s cameras (``camera_ids``, in that order; default: all cameras in rig order).

    ``none`` and ``plumb_bob`` become ``radtan`` with 4 coefficients; a plumb_bob k3 (or k4..k6) that is not zero
    raises :class:`BadInputError`, since Kalibr's radtan has no such term.
    """
    cams = _cameras(rig, camera_ids)
    out: dict[str, dict[str, Any]] = {}
    for n, cam in enumerate(cams):
        entry: dict[str, Any] = {}
        if n > 0:
            cam_n_T_cam_nm1 = rig.T(cam.frame_id, cams[n - 1].frame_id)
            entry["T_cn_cnm1"] = [[float(v) for v in row] for row in cam_n_T_cam_nm1]
        entry.update(_camera_entry(cam))
        out[f"cam{n}"] = entry
    return out


def export_kalibr(rig: Rig, camera_ids: Sequence[str] | None = None) -> str:
    """The YAML text of :func:`camchain`."""
    return dump_yaml(camchain(rig, camera_ids))


def _cameras(rig: Rig, camera_ids: Sequence[str] | None) -> list[Sensor]:
    if camera_ids is None:
        cams = rig.cameras
    else:
        cams = [rig.sensor(cid) for cid in as_str_list(camera_ids, f"{FMT} camera_ids")]
        for cam in cams:
            if cam.type != "camera":
                raise BadInputError(f"{FMT}: sensor {cam.id!r} is a {cam.type}; a camera chain holds cameras only")
        if len({c.id for c in cams}) != len(cams):
            raise BadInputError(f"{FMT}: camera_ids lists a camera twice: {list(camera_ids)}")
    if not cams:
        raise BadInputError(f"{FMT}: rig {rig.name!r} has no cameras")
    return cams


def _camera_entry(cam: Sensor) -> dict[str, Any]:
    intr = cam.intrinsics
    assert intr is not None  # cameras always have intrinsics (Sensor validation)
    if intr.distortion_model == "equidistant":
        model, coeffs = "equidistant", [float(d) for d in intr.D]
    else:
        model, coeffs = "radtan", radtan_coeffs(intr, 4, f"{FMT}: camera {cam.id!r}")
    return {
        "camera_model": "pinhole",
        "distortion_coeffs": coeffs,
        "distortion_model": model,
        "intrinsics": [intr.fx, intr.fy, intr.cx, intr.cy],
        "resolution": [intr.width, intr.height],
        "rostopic": kalibr_topic(cam),
    }


# ----------------------------------------------------------------------------------------------------------------------
# Import
# ----------------------------------------------------------------------------------------------------------------------


def import_kalibr(
    text: str | bytes,
    base_rig: Rig,
    camera_ids: Sequence[str] | None = None,
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """``base_rig`` updated from camchain YAML text; see :func:`rig_from_camchain`."""
    return rig_from_camchain(load_yaml(text, FMT), base_rig, camera_ids, source)


def rig_from_camchain(
    data: Any,
    base_rig: Rig,
    camera_ids: Sequence[str] | None = None,
    source: ExtrinsicSource = "calibrated",
) -> Rig:
    """A copy of ``base_rig`` with the cameras of a camchain (parsed YAML, a mapping ``camN -> entry``).

    Args:
        data: the camchain; keys must be exactly cam0..camN.
        base_rig: the rig to update; cam0 stays where it is in ``base_rig`` and anchors the chain:
            ``base_T_cam_n = base_T_cam_{n-1} @ inv(T_cn_cnm1)``.
        camera_ids: the ``base_rig`` camera id of cam0, cam1, ...; default: match each ``rostopic`` against the
            cameras' :func:`kalibr_topic`.
        source: ``extrinsic.source`` of the cameras the chain moves (cam1..camN).

    Each matched camera also gets the file's intrinsics (radtan -> plumb_bob with k3 = 0). Sensors not in the chain
    keep their extrinsics (frames below a moved camera move with it).
    """
    rig = check_rig(base_rig, f"{FMT} import: base_rig")
    entries = _cam_entries(as_mapping(data, FMT))
    ids = _match(rig, entries, camera_ids)
    base_T_cam = rig.base_T(ids[0])
    targets = {ids[0]: (base_T_cam, None)}
    for n in range(1, len(entries)):
        where = f"{FMT} cam{n}.T_cn_cnm1"
        T = as_matrix(require(entries[n], "T_cn_cnm1", f"{FMT} cam{n}"), 4, 4, where)
        cam_n_T_cam_nm1 = rigid(T, where)
        base_T_cam = base_T_cam @ se3_inverse(cam_n_T_cam_nm1)
        targets[ids[n]] = (base_T_cam, source)
    intrinsics = {ids[n]: _intrinsics(e, f"{FMT} cam{n}") for n, e in enumerate(entries)}
    return with_base_poses(rig, targets, intrinsics)


def _cam_entries(data: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The entries cam0..camN in order; any other key, or a gap, is an error."""
    index: dict[int, Mapping[str, Any]] = {}
    for key, value in data.items():
        match = _CAM_KEY.match(str(key))
        if match is None:
            raise BadInputError(f"{FMT}: unexpected top-level key {key!r}; a camchain has only cam0, cam1, ...")
        index[int(match.group(1))] = as_mapping(value, f"{FMT} {key}")
    if not index:
        raise BadInputError(f"{FMT}: no cameras (expected keys cam0, cam1, ...)")
    missing = sorted(set(range(max(index) + 1)) - set(index))
    if missing:
        raise BadInputError(f"{FMT}: cameras must be numbered from cam0 without gaps; missing cam{missing[0]}")
    return [index[n] for n in range(len(index))]


def _match(rig: Rig, entries: list[Mapping[str, Any]], camera_ids: Sequence[str] | None) -> list[str]:
    """The ``rig`` camera id of each camchain entry."""
    if camera_ids is not None:
        ids = [c.id for c in _cameras(rig, camera_ids)]
        if len(ids) != len(entries):
            raise BadInputError(f"{FMT}: camera_ids names {len(ids)} cameras but the file has {len(entries)}")
        return ids
    by_topic = {kalibr_topic(c): c.id for c in rig.cameras}
    ids = []
    for n, e in enumerate(entries):
        topic = as_str(require(e, "rostopic", f"{FMT} cam{n}"), f"{FMT} cam{n}.rostopic")
        if topic not in by_topic:
            raise BadInputError(
                f"{FMT} cam{n}: rostopic {topic!r} matches no camera of rig {rig.name!r} "
                f"(camera topics: {', '.join(by_topic) or 'none'}); pass camera_ids to match by position"
            )
        if by_topic[topic] in ids:
            raise BadInputError(f"{FMT} cam{n}: rostopic {topic!r} is used by an earlier camera too")
        ids.append(by_topic[topic])
    return ids


def _intrinsics(e: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The rig JSON of the intrinsics in one camchain entry."""
    model = require(e, "camera_model", where)
    if model != "pinhole":
        raise UnsupportedFormatError(f"{where}.camera_model: only 'pinhole' is supported, got {model!r}")
    dist = require(e, "distortion_model", where)
    if not isinstance(dist, str) or dist not in _FROM_KALIBR:
        raise UnsupportedFormatError(
            f"{where}.distortion_model: {dist!r} is not supported (supported: {', '.join(_FROM_KALIBR)})"
        )
    rig_model, n_coeffs = _FROM_KALIBR[dist]
    D = as_vector(e.get("distortion_coeffs", []), n_coeffs, f"{where}.distortion_coeffs").tolist()
    if rig_model == "plumb_bob":
        D = [*D, 0.0]  # k1, k2, p1, p2 -> the 5-term ROS plumb_bob with k3 = 0
    fu, fv, pu, pv = as_vector(require(e, "intrinsics", where), 4, f"{where}.intrinsics")
    res = as_list(require(e, "resolution", where), f"{where}.resolution")
    if len(res) != 2:
        raise BadInputError(f"{where}.resolution: expected [width, height], got {res!r}")
    width, height = (as_int(v, f"{where}.resolution[{i}]") for i, v in enumerate(res))
    return intrinsics_dict(width, height, fu, fv, pu, pv, rig_model, D)

