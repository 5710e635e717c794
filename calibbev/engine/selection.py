"""Frame selection: read the source once, skip frames the engine cannot use, keep a bounded, evenly spread set.

A frame is skipped (and counted by reason) when it does not match the rig, has no image, has no sweep of a LiDAR to
calibrate, or puts fewer than ``min_points_in_view`` points into the cameras through the prior. The rest are
decimated to at most ``max_frames`` spread evenly over the log with a stride-doubling buffer, so a stream of any
length is read once in bounded memory. A source may defer decoding its pictures (an MCAP log or a frame folder, for
the engine): none of the tests above looks at pixels, so only the kept frames' pictures are decoded, at the end; a
picture that cannot be is left out of its frame, and a frame left without any is skipped (``image_unreadable``).
The time window is not applied here: the frame source applies it, in log time (:mod:`calibbev.engine.sources`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from calibbev.data.frame import Frame
from calibbev.engine.inference import Progress, ShouldCancel
from calibbev.engine.options import CalibrationOptions
from calibbev.errors import CalibBEVError, CancelledError
from calibbev.geometry import project_points
from calibbev.rig import Rig

#: camera id -> (K 3x3, cam_T_lidar 4x4, width, height)
CameraViews = dict[str, tuple[np.ndarray, np.ndarray, int, int]]


@dataclass
class Selection:
    frames: list[Frame]
    seen: int = 0  # frames the source yielded
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> count
    warnings: list[str] = field(default_factory=list)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def camera_views(rig: Rig, lidar_id: str) -> CameraViews:
    """``camera id -> (K, cam_T_lidar, width, height)`` of every camera of ``rig`` for :func:`points_in_view`."""
    out = {}
    for cam in rig.cameras:
        assert cam.intrinsics is not None
        out[cam.id] = (cam.intrinsics.K, rig.T(cam.id, lidar_id), cam.intrinsics.width, cam.intrinsics.height)
    return out


def points_in_view(frame: Frame, rig: Rig, lidar_id: str, max_points: int = 8192,
                   views: CameraViews | None = None) -> int:
    """Points of ``lidar_id``'s sweep that project into any camera of the frame through the rig (prior).

    The count is estimated from at most ``max_points`` evenly strided points (it only gates frame selection).
    ``views`` (:func:`camera_views`) are precomputed when many frames are checked against one rig.
    """
    sweep = frame.clouds.get(lidar_id)
    if sweep is None or len(sweep) == 0:
        return 0
    xyz = sweep.xyz
    if len(xyz) > max_points:
        xyz = xyz[:: math.ceil(len(xyz) / max_points)]
    views = views if views is not None else camera_views(rig, lidar_id)
    seen = np.zeros(len(xyz), dtype=bool)
    for cid in frame.images:
        K, cam_T_lidar, width, height = views[cid]
        uv, _, front = project_points(K, cam_T_lidar, xyz.astype(np.float64))
        seen |= front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    scale = len(sweep) / len(xyz)
    return int(seen.sum() * scale)


def select_frames(frames: Iterable[Frame], rig: Rig, lidar_ids: list[str], opts: CalibrationOptions,
                  progress: Progress | None = None, should_cancel: ShouldCancel | None = None) -> Selection:
    """Read ``frames`` once, skip unusable ones, keep at most ``max_frames`` spread evenly (see the module doc)."""
    sel = Selection(frames=[])
    views = {lid: camera_views(rig, lid) for lid in lidar_ids}
    kept: list[tuple[int, Frame]] = []
    stride = 1
    usable = 0
    for frame in frames:
        sel.seen += 1
        if should_cancel is not None and sel.seen % 8 == 0 and should_cancel():
            raise CancelledError("calibration cancelled while reading frames")
        try:
            frame.check_against(rig)
        except CalibBEVError as exc:
            sel.skip("does_not_match_rig")
            if len(sel.warnings) < 5:
                sel.warnings.append(str(exc))
            continue
        if not frame.images:
            sel.skip("no_images")
            continue
        if not any(lid in frame.clouds for lid in lidar_ids):
            sel.skip("no_sweep")
            continue
        if max(points_in_view(frame, rig, lid, views=views[lid]) for lid in lidar_ids
               if lid in frame.clouds) < opts.min_points_in_view:
            sel.skip("too_few_points_in_view")
            continue
        if usable % stride == 0:
            kept.append((usable, frame))
            if len(kept) > opts.max_frames:  # thin to every other kept frame and double the stride
                kept = kept[::2]
                stride *= 2
        usable += 1
        if progress is not None:
            progress("reading", min(0.99, 1 - 1 / (1 + sel.seen / max(opts.max_frames, 1))))
    if usable > len(kept):
        sel.skipped["decimated"] = usable - len(kept)
    sel.frames = _decoded([f for _, f in kept], sel)
    return sel


def _decoded(frames: list[Frame], sel: Selection) -> list[Frame]:
    """The kept frames with their deferred pictures decoded (:meth:`CameraImage.deferred`: a long log's frames
    are read without pixels, and only the kept ones pay for theirs). A picture that cannot be decoded is left out
    of its frame, with a warning, as the reader leaves out a camera it cannot read; a frame left without any is
    skipped as ``image_unreadable``."""
    out = []
    for frame in frames:
        for cid, im in list(frame.images.items()):
            if im.decoded:
                continue
            try:
                im.image  # noqa: B018 - decodes it
            except CalibBEVError as exc:
                del frame.images[cid]
                if len(sel.warnings) < 5:
                    sel.warnings.append(f"frame {frame.index}: the image of {cid} is left out: {exc}")
        if frame.images:
            out.append(frame)
        else:
            sel.skip("image_unreadable")
    return out


def spread_indices(n: int, k: int) -> list[int]:
    """At most ``k`` indices of ``range(n)`` spread evenly, first and last included."""
    if n <= k:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)}) if k > 1 else [n // 2]
