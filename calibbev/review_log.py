"""The review log: one calibration as an MCAP file that Foxglove opens (docs/FOXGLOVE.md).

It holds the frames the engine used, at most :attr:`ReviewOptions.max_frames` of them spread evenly over the
result's list, and for each calibrated LiDAR both of its poses, so that an engineer sees the points on every image
before and after:

===================================  ============================  ==================================================
topic                                schema                        what
===================================  ============================  ==================================================
``/tf_static``                       ``foxglove.FrameTransforms``  ``base -> <camera frame>`` for every camera (the
                                                                   rig's ``base_T_cam``); ``base -> <lidar frame>``
                                                                   (the estimate) and ``base -> <lidar frame>_prior``
                                                                   (the prior) for every LiDAR of the result; once,
                                                                   at the first stamp
``/<camera>/image/compressed``       ``foxglove.CompressedImage``  the camera's image, JPEG
``/<camera>/camera_info``            ``foxglove.CameraCalibration``  K, P, D and the distortion model, same stamp
``/<lidar>/points``                  ``foxglove.PointCloud``       the sweep (x, y, z, intensity float32) in the
                                                                   LiDAR's frame, at most ``max_points`` points
``/<camera>/projected/<lidar>/prior``  ``foxglove.ImageAnnotations``  the sweep projected through the prior and
``/<camera>/projected/<lidar>/estimate``                             through the estimate: one message per camera
                                                                   per frame each, stamped as the image
===================================  ============================  ==================================================

An annotation message has one ``PointsAnnotation`` per depth bin (``depth_bins`` bins over 0..``max_depth_m``,
the farthest first so that nearer points are drawn over them), coloured by depth: the estimate on the turbo map the
overlay PNGs use, the prior on the "cool" map (cyan to magenta), so the two stay apart when both are shown. A
``TextAnnotation`` says which pose it is, how many points are in view and, on the estimate, the change from the
prior; ``metadata`` holds ``lidar``, ``pose``, ``points_in_view``, ``points_drawn`` and ``ego_motion``. Points are
the same ones, by the same rule, that the overlays count as in view (:func:`calibbev.viz.in_image`), projected
through the camera's distortion into the raw image (:func:`calibbev.data.preprocess.distort_points`) and, when the
frame carries the rig's motion between the sweep and the camera's capture (odometry), from where the rig was when
the camera fired; at most ``max_annotation_points`` per message, evenly strided. Foxglove's image coordinates put
the origin at the top-left corner of the top-left pixel, so a point at pixel ``(u, v)`` (pixel centres at integers,
as ``K`` maps) is written at ``(u + 0.5, v + 0.5)``, rounded to 1/16 px.

The size is bounded by the options (frames, points per sweep and per annotation, image width; JPEG quality): see
docs/FOXGLOVE.md for what it comes to. The file is written to a temporary name in the same folder and renamed when
complete, so a failure leaves no partial file behind. The ``calibbev.review`` metadata record holds the result JSON.

:func:`write_review_log` writes frames in memory (the engine writes ``review.mcap`` next to its overlays this
way); :func:`export_review_log` finds the result's frames in the log again (``calibbev export --format mcap``).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import ConfigDict, Field, ValidationError

from calibbev import __version__
from calibbev.config_model import ConfigModel
from calibbev.data.ego_motion import motion_of
from calibbev.data.frame import Frame
from calibbev.data.mcap_write import TF_STATIC_TOPIC, _ProtobufBackend
from calibbev.data.preprocess import distort_points
from calibbev.engine.selection import spread_indices
from calibbev.engine.sources import McapSource, TimeWindow, at_working_resolution, open_source
from calibbev.errors import BadInputError, InsufficientDataError, NotFoundError
from calibbev.geometry import matrix_to_quat, rotation_geodesic_deg, se3_inverse
from calibbev.results import CalibrationResult
from calibbev.rig import Intrinsics, Rig
from calibbev.viz import camera_layout, depth_colours, in_image, point_radius, project

#: The file name of the review log among a job's artifacts.
REVIEW_LOG_NAME = "review.mcap"
#: MCAP metadata record with the result JSON.
REVIEW_METADATA_NAME = "calibbev.review"
POSES = ("prior", "estimate")
#: OpenCV colour map of each pose's points (the estimate's is the overlays' turbo).
COLOUR_MAPS = {"prior": cv2.COLORMAP_COOL, "estimate": cv2.COLORMAP_TURBO}
#: How far the prior and the rig may differ (matrix entries) and still be the rig the result was computed with.
POSE_TOLERANCE = 1e-6


class ReviewOptions(ConfigModel):
    """What goes into a review log, and the bounds on its size."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    max_frames: int = Field(8, ge=1, le=200, description="frames at most, spread evenly over the result's frames")
    max_points: int = Field(60_000, ge=1, le=4_000_000, description="points per sweep in the point cloud topic "
                                                                    "(evenly strided)")
    max_annotation_points: int = Field(4_000, ge=1, le=1_000_000, description="projected points per annotation "
                                                                              "message (evenly strided)")
    max_image_width: int | None = Field(1280, ge=64, description="wider cameras are reduced by a power of two, as "
                                                                 "the engine works (None: as they are)")
    jpeg_quality: int = Field(85, ge=10, le=100)
    max_depth_m: float = Field(40.0, gt=0, description="depth at the far end of the colour maps (m)")
    depth_bins: int = Field(16, ge=1, le=256, description="colours (PointsAnnotations) per annotation message")


@dataclass
class ReviewSummary:
    """What :func:`write_review_log` wrote."""

    path: Path
    frames: list[int]  # the frames' stamps (ns)
    messages: dict[str, int]  # topic -> messages
    bytes: int
    seconds: float
    warnings: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------------------------------
# Topics
# ----------------------------------------------------------------------------------------------------------------------


def image_topic(camera_id: str) -> str:
    return f"/{camera_id}/image/compressed"


def calibration_topic(camera_id: str) -> str:
    return f"/{camera_id}/camera_info"


def cloud_topic(lidar_id: str) -> str:
    return f"/{lidar_id}/points"


def annotation_topic(camera_id: str, lidar_id: str, pose: str) -> str:
    if pose not in POSES:
        raise BadInputError(f"pose must be one of {', '.join(POSES)}, got {pose!r}")
    return f"/{camera_id}/projected/{lidar_id}/{pose}"


def prior_frame(lidar_frame: str) -> str:
    """The frame id of a LiDAR's prior pose in ``/tf_static``."""
    return f"{lidar_frame}_prior"


# ----------------------------------------------------------------------------------------------------------------------
# The result against the rig
# ----------------------------------------------------------------------------------------------------------------------


def load_result(path: str | Path) -> CalibrationResult:
    """A result JSON file (``calibbev calibrate``'s ``result.json`` or a job's ``/result``); :class:`NotFoundError`
    when it is missing, :class:`BadInputError` when it is no calibration result."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"result file not found: {p}")
    try:
        return CalibrationResult.model_validate_json(p.read_bytes())
    except ValidationError as exc:
        raise BadInputError(f"{p}: not a calibration result: {exc.error_count()} problem(s), first: "
                            f"{'.'.join(str(x) for x in exc.errors()[0]['loc'])}: {exc.errors()[0]['msg']}") from None


def _matrix(name: str, m: Any) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise BadInputError(f"{name} must be a finite 4x4 matrix, got shape {a.shape}")
    return a


def lidar_poses(rig: Rig, result: CalibrationResult) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{lidar id: (prior rig_T_lidar, estimate rig_T_lidar)}`` of every LiDAR of ``result``, after checking that
    ``result`` was computed with ``rig``: the same name, LiDARs and cameras of the rig, the result's prior equal to
    the rig's pose of the LiDAR and every camera's ``cam_T_lidar`` equal to ``inverse(rig_T_cam) @ rig_T_lidar``.
    :class:`NotFoundError` for a LiDAR or camera the rig lacks, :class:`BadInputError` for the rest."""
    if result.rig_name != rig.name:
        raise BadInputError(f"the result is for rig {result.rig_name!r}, the log's rig is {rig.name!r}: give the rig "
                            "the calibration started from")
    if not result.lidars:
        raise InsufficientDataError("the result has no LiDAR: nothing to review")
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    lidars = {s.id for s in rig.lidars}
    cameras = {s.id for s in rig.cameras}
    for lr in result.lidars:
        if lr.lidar_id not in lidars:
            raise NotFoundError(f"the result calibrated LiDAR {lr.lidar_id!r}, which rig {rig.name!r} does not have "
                                f"(LiDARs: {', '.join(sorted(lidars)) or 'none'})")
        prior = _matrix(f"{lr.lidar_id}: prior_rig_T_lidar", lr.prior_rig_T_lidar)
        est = _matrix(f"{lr.lidar_id}: rig_T_lidar", lr.rig_T_lidar)
        rig_prior = rig.base_T(lr.lidar_id)
        if np.abs(prior - rig_prior).max() > POSE_TOLERANCE:
            deg = float(rotation_geodesic_deg(prior, rig_prior))
            raise BadInputError(f"the result's prior of {lr.lidar_id!r} is {deg:.3f} deg / "
                                f"{np.linalg.norm(prior[:3, 3] - rig_prior[:3, 3]):.4f} m from the rig's: the result "
                                "was computed with another rig (or version of it); give that one")
        for c in lr.cameras:
            if c.camera_id not in cameras:
                raise NotFoundError(f"the result has camera {c.camera_id!r}, which rig {rig.name!r} does not have")
            want = se3_inverse(rig.base_T(c.camera_id)) @ est
            if np.abs(_matrix(f"{c.camera_id}: cam_T_lidar", c.cam_T_lidar) - want).max() > POSE_TOLERANCE:
                raise BadInputError(f"camera {c.camera_id!r} of the result is not where rig {rig.name!r} puts it: the "
                                    "result was computed with another rig (or version of it); give that one")
        out[lr.lidar_id] = (prior, est)
    return out


# ----------------------------------------------------------------------------------------------------------------------
# Projection and annotations
# ----------------------------------------------------------------------------------------------------------------------


def project_to_image(intrinsics: Intrinsics, cam_T_lidar: np.ndarray, xyz_lidar: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``xyz_lidar (N, 3)`` in the raw (distorted) image of a camera: ``uv (M, 2)`` (pixel centres at
    integers), ``depth (M,)`` (m, along the optical axis) and their indices ``(M,)`` into ``xyz_lidar``, for the
    ``M`` points in view (:func:`calibbev.viz.in_image`)."""
    K = intrinsics.K
    uv, depth, front = project(K, np.asarray(cam_T_lidar, np.float64), np.asarray(xyz_lidar))
    if intrinsics.is_distorted:
        fr = np.flatnonzero(front)
        xy = (uv[fr] - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        raw, valid = distort_points(xy, intrinsics)
        uv = uv.copy()
        uv[fr] = raw
        front = front.copy()
        front[fr[~valid]] = False
    idx = in_image(uv, front, intrinsics.width, intrinsics.height)
    return uv[idx], depth[idx], idx


def _pb() -> dict[str, Any]:
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.Point2_pb2 import Point2
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
    from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation

    return {"Color": Color, "ImageAnnotations": ImageAnnotations, "KeyValuePair": KeyValuePair, "Point2": Point2,
            "PointsAnnotation": PointsAnnotation, "TextAnnotation": TextAnnotation}


def _points_field(xy: np.ndarray) -> bytes:
    """``PointsAnnotation.points`` on the protobuf wire for ``xy (N, 2)``: each ``Point2`` a length-delimited
    record of two doubles. Equal to what ``points.extend(Point2(x=..., y=...))`` serialises (zeros included, which
    proto3 would leave out and reads back as 0.0), ~100x faster than building N messages in Python; the field
    numbers come from the schema's descriptor."""
    pb = _pb()
    num = pb["PointsAnnotation"].DESCRIPTOR.fields_by_name["points"].number
    fx, fy = (pb["Point2"].DESCRIPTOR.fields_by_name[k] for k in ("x", "y"))
    if max(num, fx.number, fy.number) >= 16 or fx.type != fx.TYPE_DOUBLE or fy.type != fy.TYPE_DOUBLE:
        raise RuntimeError("foxglove.Point2 / PointsAnnotation changed: the wire layout below no longer holds")
    rec = np.zeros(len(xy), np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"),
                                      ("y", "<f8")]))
    rec["tag"], rec["len"] = (num << 3) | 2, 18
    rec["tx"], rec["ty"] = (fx.number << 3) | 1, (fy.number << 3) | 1
    rec["x"], rec["y"] = xy[:, 0], xy[:, 1]
    return rec.tobytes()


def _ts(msg: Any, stamp_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(stamp_ns), 1_000_000_000)


def annotation_message(uv: np.ndarray, depth: np.ndarray, stamp_ns: int, pose: str, caption: str,
                       image_size: tuple[int, int], opts: ReviewOptions, metadata: dict[str, str]) -> Any:
    """A ``foxglove.ImageAnnotations`` of points ``uv (M, 2)`` (pixel centres at integers) with depths ``(M,)``,
    one ``PointsAnnotation`` per depth bin (farthest first), a caption and ``metadata``; ``image_size`` (W, H)."""
    pb = _pb()
    msg = pb["ImageAnnotations"]()
    _ts(msg, stamp_ns)
    w, h = image_size
    nb = opts.depth_bins
    step = opts.max_depth_m / nb
    colours = depth_colours((np.arange(nb) + 0.5) * step, opts.max_depth_m, COLOUR_MAPS[pose]) / 255.0
    b = np.clip((depth / step).astype(np.int64), 0, nb - 1)
    xy = np.round((uv + 0.5) * 16.0) / 16.0  # Foxglove's origin is the top-left pixel's corner
    size = float(2 * point_radius(h, w) + 1)
    for k in range(nb - 1, -1, -1):
        sel = b == k
        if not sel.any():
            continue
        pa = pb["PointsAnnotation"](type=pb["PointsAnnotation"].POINTS, thickness=size)
        _ts(pa, stamp_ns)
        r, g, bl = (float(v) for v in colours[k])
        pa.outline_color.CopyFrom(pb["Color"](r=r, g=g, b=bl, a=1.0))
        pa.fill_color.CopyFrom(pa.outline_color)
        pa.MergeFromString(_points_field(xy[sel]))
        msg.points.append(pa)
    font = max(12.0, h / 36.0)
    text = pb["TextAnnotation"](text=caption, font_size=font)
    _ts(text, stamp_ns)
    text.position.x, text.position.y = 6.0, 6.0 + (font * 1.4 if pose == "estimate" else 0.0)
    tc = depth_colours(np.array([0.75 * opts.max_depth_m]), opts.max_depth_m, COLOUR_MAPS[pose])[0] / 255.0
    text.text_color.CopyFrom(pb["Color"](r=float(tc[0]), g=float(tc[1]), b=float(tc[2]), a=1.0))
    text.background_color.CopyFrom(pb["Color"](r=0.0, g=0.0, b=0.0, a=0.6))
    msg.texts.append(text)
    for key, value in metadata.items():
        msg.metadata.append(pb["KeyValuePair"](key=key, value=value))
    return msg


# ----------------------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------------------


def _quat_xyzw(T: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in matrix_to_quat(np.asarray(T, np.float64)[:3, :3]))
    return np.array([x, y, z, w])


def static_transforms(rig: Rig, poses: dict[str, tuple[np.ndarray, np.ndarray]]
                      ) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(parent, child, translation (3,), quaternion xyzw (4,))``, each ``parent_T_child``: every camera and LiDAR
    as a child of the rig's base frame; a LiDAR of ``poses`` at its estimate, plus ``<frame>_prior`` at its prior."""
    out = []
    for s in rig.sensors:
        T = poses[s.id][1] if s.id in poses else rig.base_T(s.id)
        out.append((rig.base_frame, s.frame_id, T[:3, 3].copy(), _quat_xyzw(T)))
        if s.id in poses:
            P = poses[s.id][0]
            out.append((rig.base_frame, prior_frame(s.frame_id), P[:3, 3].copy(), _quat_xyzw(P)))
    return out


def _strided(n: int, k: int) -> np.ndarray:
    """At most ``k`` indices of ``range(n)``, evenly spread."""
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(np.int64)


class _Counter(dict):
    def add(self, topic: str) -> None:
        self[topic] = self.get(topic, 0) + 1


def _caption(pose: str, lidar_id: str, camera_id: str, n: int, change: tuple[float, float] | None) -> str:
    text = f"{pose}: {lidar_id} -> {camera_id}, {n:,} points in view"
    return text + (f"; change from prior {change[0]:.2f} deg, {change[1]:.3f} m" if change is not None else "")


def _write_frame(backend: Any, rig: Rig, frame: Frame, poses: dict[str, tuple[np.ndarray, np.ndarray]],
                 opts: ReviewOptions, counts: _Counter) -> None:
    """One frame's messages in stamp order: its sweeps, then per camera its image, calibration and annotations."""
    items: list[tuple[int, int, str]] = [(int(s.stamp_ns), 0, lid) for lid, s in frame.clouds.items()]
    items += [(int(im.stamp_ns), 1, cid) for cid, im in frame.images.items()]
    for stamp, kind, sid in sorted(items):
        sensor = rig.sensor(sid)
        if kind == 0:
            pts = frame.clouds[sid].points
            topic = cloud_topic(sid)
            backend.cloud(topic, sensor.frame_id, pts[_strided(len(pts), opts.max_points)], stamp)
            counts.add(topic)
            continue
        img = frame.images[sid].image
        intr = sensor.intrinsics
        assert intr is not None
        backend.image(image_topic(sid), sensor.frame_id, img, stamp, "jpeg", opts.jpeg_quality)
        backend.camera_info(calibration_topic(sid), sensor, stamp)
        counts.add(image_topic(sid))
        counts.add(calibration_topic(sid))
        cam_T_base = se3_inverse(rig.base_T(sid))
        for lid, (prior, est) in poses.items():
            if lid not in frame.clouds:
                continue
            motion = motion_of(frame.meta, sid, lid)  # from this LiDAR's sweep to the camera's capture
            xyz = frame.clouds[lid].xyz
            change = (float(rotation_geodesic_deg(prior, est)), float(np.linalg.norm(est[:3, 3] - prior[:3, 3])))
            for pose, rig_T_lidar in zip(POSES, (prior, est), strict=True):
                cam_T_lidar = cam_T_base @ (motion if motion is not None else np.eye(4)) @ rig_T_lidar
                uv, depth, _ = project_to_image(intr, cam_T_lidar, xyz)
                keep = _strided(len(uv), opts.max_annotation_points)
                meta = {"lidar": lid, "camera": sid, "pose": pose, "points_in_view": str(len(uv)),
                        "points_drawn": str(len(keep)), "ego_motion": "odometry" if motion is not None else "none"}
                msg = annotation_message(uv[keep], depth[keep], stamp, pose,
                                         _caption(pose, lid, sid, len(uv), change if pose == "estimate" else None),
                                         (intr.width, intr.height), opts, meta)
                topic = annotation_topic(sid, lid, pose)
                backend.w.write_message(topic, msg, log_time=stamp, publish_time=stamp)
                counts.add(topic)


def write_review_log(path: str | Path, rig: Rig, frames: Iterable[Frame], result: CalibrationResult,
                     options: ReviewOptions | None = None) -> ReviewSummary:
    """Write the review log of ``result`` (computed with ``rig``, checked by :func:`lidar_poses`) over ``frames``
    (at most ``max_frames`` of them, spread evenly; wider images reduced as the engine does) to ``path``, through a
    temporary file in the same folder. :class:`InsufficientDataError` without a frame that has an image."""
    t0 = time.perf_counter()
    opts = options or ReviewOptions()
    poses = lidar_poses(rig, result)
    rig, reduced = at_working_resolution(rig, frames, None, opts.max_image_width)
    usable = [f for f in reduced if f.images]
    if not usable:
        raise InsufficientDataError("no frame with a camera image: nothing to review")
    chosen = [usable[i] for i in spread_indices(len(usable), opts.max_frames)]
    for f in chosen:
        f.check_against(rig)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    tmp = Path(tmp_name)
    counts = _Counter()
    try:
        with os.fdopen(fd, "wb") as stream:
            backend = _ProtobufBackend(stream, "zstd", 4 * 1024 * 1024)
            start = min(min([int(s.stamp_ns) for s in f.clouds.values()] + [int(i.stamp_ns) for i in
                                                                              f.images.values()]) for f in chosen)
            backend.metadata(REVIEW_METADATA_NAME, {
                "result": result.model_dump_json(), "calibbev_version": __version__,
                "frames": json.dumps([int(f.timestamp_ns) for f in chosen]),
                "options": json.dumps(opts.to_dict())})
            backend.tf(TF_STATIC_TOPIC, static_transforms(rig, poses), start)
            counts.add(TF_STATIC_TOPIC)
            for f in chosen:
                _write_frame(backend, rig, f, poses, opts, counts)
            backend.finish()
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return ReviewSummary(path=out, frames=[int(f.timestamp_ns) for f in chosen], messages=dict(counts),
                         bytes=out.stat().st_size, seconds=time.perf_counter() - t0)


def export_review_log(result: CalibrationResult | str | Path, log: str | Path, out: str | Path,
                      rig: Rig | None = None, options: ReviewOptions | None = None) -> ReviewSummary:
    """The review log of ``result`` (or a result file) over the MCAP ``log`` it was computed from, with ``rig`` (the
    prior it started from; default: the rig the log carries or one drafted from it, as ``calibbev calibrate``
    takes it). The result's frames are found again by their stamps (at most ``max_frames``, spread evenly; a result
    that lists none gets frames spread over the log, and a warning says so). Errors: a broken result file or log
    (:class:`BadInputError` and its :class:`~calibbev.errors.CorruptFileError`), a result that does not fit the rig
    (:func:`lidar_poses`), none of its frames in the log (:class:`InsufficientDataError`)."""
    opts = options or ReviewOptions()
    res = result if isinstance(result, CalibrationResult) else load_result(result)
    warnings: list[str] = []
    refs = [res.frames[i] for i in spread_indices(len(res.frames), opts.max_frames)] if res.frames else []
    window = TimeWindow()
    if refs and all(r.log_time_ns is not None for r in refs):
        window = TimeWindow(start_ns=min(r.log_time_ns for r in refs),  # type: ignore[type-var]
                            end_ns=max(r.log_time_ns for r in refs) + 1)  # type: ignore[type-var, operator]
    opened = open_source(McapSource(path=Path(log), window=window), rig)
    lidar_poses(opened.rig, res)  # before any frame is read: a result of another rig is refused at once
    wrig, frames = at_working_resolution(opened.rig, opened, opened, opts.max_image_width)
    found: list[Frame] = []
    if refs:
        wanted = {r.stamp_ns for r in refs}
        last = max(wanted)
        for f in frames:
            if f.timestamp_ns in wanted:
                found.append(f)
                if len(found) == len(wanted):
                    break
            if f.timestamp_ns > last:
                break
        if not found:
            raise InsufficientDataError(
                f"none of the {len(refs)} frames of the result (stamps {min(wanted)} .. {last} ns) is in {log}: is "
                "it the log the calibration read?")
        if len(found) < len(refs):
            warnings.append(f"{len(refs) - len(found)} of the result's {len(refs)} frames chosen for review are not "
                            f"in {log}; the review log has {len(found)}")
    else:
        warnings.append("the result lists no frames (it was written before results did): the review log shows "
                        f"{opts.max_frames} frames spread over the log")
        found = _spread(frames, opts.max_frames)
    summary = write_review_log(out, wrig, found, res, opts.replace(max_image_width=None))
    summary.warnings = warnings + summary.warnings
    return summary


def _spread(frames: Iterable[Frame], k: int) -> list[Frame]:
    """At most ``k`` frames with an image, spread over the stream by a stride-doubling buffer (one pass)."""
    kept: list[Frame] = []
    stride, n = 1, 0
    for f in frames:
        if not f.images:
            continue
        if n % stride == 0:
            kept.append(f)
            if len(kept) > k:
                kept = kept[::2]
                stride *= 2
        n += 1
    return kept


# ----------------------------------------------------------------------------------------------------------------------
# Foxglove layout
# ----------------------------------------------------------------------------------------------------------------------


def _mosaic(items: list[Any], direction: str) -> Any:
    """A Foxglove (react-mosaic) tree splitting ``items`` evenly along ``direction``."""
    if len(items) == 1:
        return items[0]
    return {"first": items[0], "second": _mosaic(items[1:], direction), "direction": direction,
            "splitPercentage": round(100.0 / len(items), 2)}


def foxglove_layout(rig: Rig, lidar_ids: list[str] | None = None) -> dict[str, Any]:
    """A Foxglove layout for the review log of ``rig`` (its LiDARs, or ``lidar_ids``): a 3D panel following the
    base frame with the clouds and the frames, and an Image panel per camera (arranged as the overlays' contact
    sheet: front row, back row) showing the estimate's projected points (the prior's are one toggle away)."""
    lids = lidar_ids or [s.id for s in rig.lidars]
    unknown = set(lids) - {s.id for s in rig.lidars}
    if unknown:
        raise NotFoundError(f"not LiDARs of rig {rig.name!r}: {', '.join(sorted(unknown))}")
    cams = [c.id for c in rig.cameras]
    configs: dict[str, Any] = {}
    three_d = "3D!review"
    configs[three_d] = {
        "cameraState": {"distance": 30, "perspective": True, "phi": 50, "thetaOffset": 180, "target": [0, 0, 0],
                        "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.5,
                        "far": 5000},
        "followMode": "follow-pose", "followTf": rig.base_frame, "scene": {}, "transforms": {}, "imageMode": {},
        "topics": {**{cloud_topic(lid): {"visible": True, "colorField": "intensity", "colorMode": "colormap",
                                         "colorMap": "turbo", "pointSize": 2} for lid in lids},
                   **{image_topic(c): {"visible": False} for c in cams}},
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "instanceId": "grid", "size": 40,
                            "divisions": 40, "frameLocked": True}},
        "foxglovePanelTitle": "rig: estimate and prior frames",
    }
    panels: dict[str, str] = {}
    for k, c in enumerate(cams):
        pid = f"Image!cam{k}"
        panels[c] = pid
        configs[pid] = {
            "imageMode": {"imageTopic": image_topic(c), "calibrationTopic": calibration_topic(c), "synchronize": True,
                          "annotations": {annotation_topic(c, lid, p): {"visible": p == "estimate"} for lid in lids
                                          for p in POSES}},
            "cameraState": {}, "scene": {}, "transforms": {}, "topics": {}, "layers": {},
            "foxglovePanelTitle": c,
        }
    rows = [_mosaic([panels[c] for c in row], "row") for row in camera_layout(rig, cams)] if cams else []
    images = _mosaic(rows, "column") if rows else None
    tree: Any = three_d if images is None else {"first": three_d, "second": images, "direction": "row",
                                                 "splitPercentage": 30}
    return {"configById": configs, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


__all__ = ["POSES", "REVIEW_LOG_NAME", "REVIEW_METADATA_NAME", "ReviewOptions", "ReviewSummary", "annotation_topic",
           "calibration_topic", "cloud_topic", "export_review_log", "foxglove_layout", "image_topic",
           "lidar_poses", "load_result", "prior_frame", "project_to_image", "static_transforms", "write_review_log"]
