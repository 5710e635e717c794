"""Overlay images of a calibration: the LiDAR points projected through the prior extrinsic and through the result.

Per camera, ``overlay_<lidar>_<camera>.png`` puts the two side by side at the camera's resolution (or
``panel_width``): prior on the left, result on the right, a white border between them, a caption strip above (the
LiDAR and camera ids, the points in view and, over the result, the change from the prior) and a colour bar below.
``overlays_<lidar>.png`` is a contact sheet of every camera, arranged by azimuth (:func:`calibbev.viz.camera_layout`),
each tile the prior above the result at ``tile_width`` px, under a title line. Points are redrawn at every size
shown, with a dot radius for that size (:func:`calibbev.viz.point_radius`), so they stay visible in the sheet of
1920x1080 cameras. ``outline=None`` (the default) gives the dots a dark outline on sparse clouds only
(:data:`calibbev.viz.AUTO_OUTLINE_COVER`); text is scaled with the image.

Colours: depth (turbo, 0..``max_depth_m``) or intensity (turbo, equalised by rank over the sweep, so any vendor's
scale works). Cameras of the rig without an image in the frame are skipped (no file, no key in the returned names);
a frame with none of the rig's cameras gives ``{}``. A LiDAR id not in the frame is a :class:`NotFoundError`, an
empty sweep an :class:`InsufficientDataError`, a pose that is not a finite 4x4 matrix a :class:`ShapeError` or
:class:`BadInputError`, as are unknown ``colour_by`` values and tile or panel widths out of range.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibbev.data.ego_motion import motion_of
from calibbev.data.frame import Frame
from calibbev.data.preprocess import undistort
from calibbev.errors import BadInputError, InsufficientDataError, NotFoundError, ShapeError
from calibbev.geometry import rotation_geodesic_deg, se3_inverse
from calibbev.rig import Rig
from calibbev.viz import (
    COLOUR_BY,
    camera_layout,
    colour_bar,
    fit_width,
    label,
    overlay_points,
    scale_intrinsics,
    text_height,
    text_scale,
    text_width,
    wrap,
)

#: Width (px) of one camera's panels in the contact sheet: three cameras side by side fill a 1920 px screen.
TILE_W = 640
SHEET_BG = (32, 32, 32)
TITLES = ("prior", "result")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _write(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise BadInputError(f"could not write {path}")


def _pose(name: str, T: np.ndarray) -> np.ndarray:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4):
        raise ShapeError(f"{name} must be a 4x4 matrix, got {a.shape}")
    if not np.isfinite(a).all():
        raise BadInputError(f"{name} contains NaN or infinite values")
    return a


def pose_change(prior_rig_T_lidar: np.ndarray, result_rig_T_lidar: np.ndarray) -> tuple[float, float]:
    """``(degrees, metres)``: geodesic angle and translation distance from the prior to the result."""
    a, b = _pose("prior_rig_T_lidar", prior_rig_T_lidar), _pose("result_rig_T_lidar", result_rig_T_lidar)
    return float(rotation_geodesic_deg(a, b)), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


@dataclass
class CameraView:
    """One camera's image as drawn (undistorted to its pinhole ``K``) and ``cam_T_rig``."""

    camera_id: str
    image: np.ndarray
    K: np.ndarray
    cam_T_rig: np.ndarray


@dataclass
class OverlaySet:
    """What :func:`render_overlays` draws: the side-by-side image per camera id and the contact sheet (``None``
    when the frame has none of the rig's cameras)."""

    pairs: dict[str, np.ndarray] = field(default_factory=dict)
    sheet: np.ndarray | None = None
    #: Where each camera's tile lies on the sheet: ``(x, y, width, height)`` px, the prior in its upper half.
    tiles: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)


def camera_views(rig: Rig, frame: Frame, lidar_id: str | None = None) -> list[CameraView]:
    """The rig's cameras that have an image in ``frame``, in rig order (the others are skipped). With ``lidar_id``,
    each view's ``cam_T_rig`` includes the rig's motion from that LiDAR's sweep to the camera's capture where the
    frame carries it (``cam_T_base · base(t_c)_T_base(t_l)``, :func:`calibbev.data.ego_motion.motion_of`: the log's
    odometry, or the motion the engine registered), so a moving rig's points are drawn where that camera saw them."""
    views = []
    for cam in rig.cameras:
        if cam.id not in frame.images:
            continue
        intr = cam.intrinsics
        assert intr is not None
        img = frame.images[cam.id].image
        if intr.is_distorted:
            img = undistort(img, intr)
        motion = motion_of(frame.meta, cam.id, lidar_id) if lidar_id is not None else None
        cam_T_base = se3_inverse(rig.base_T(cam.id))
        views.append(CameraView(cam.id, img, intr.K, cam_T_base if motion is None else cam_T_base @ motion))
    return views


def _cloud(frame: Frame, lidar_id: str) -> np.ndarray:
    if lidar_id not in frame.clouds:
        have = ", ".join(sorted(frame.clouds)) or "none"
        raise NotFoundError(f"frame {frame.index} has no sweep of LiDAR {lidar_id!r} (it has: {have})")
    pts = frame.clouds[lidar_id].points
    if len(pts) == 0:
        raise InsufficientDataError(f"frame {frame.index}: the sweep of LiDAR {lidar_id!r} is empty, nothing to "
                                    "overlay")
    return pts


def draw_panel(view: CameraView, points: np.ndarray, cam_T_lidar: np.ndarray, width: int | None = None, *,
               colour_by: str = "depth", max_depth_m: float = 40.0, outline: bool | None = None,
               radius: int | None = None) -> tuple[np.ndarray, int]:
    """The camera image resized to ``width`` (``None``: as it is) with ``points (P, 4)`` (x, y, z, intensity)
    drawn through ``cam_T_lidar`` at that size (dot radius :func:`~calibbev.viz.point_radius` of the panel unless
    ``radius``); returns the panel and the number of points in view."""
    img, K = view.image, view.K
    if width is not None and width != img.shape[1]:
        small = fit_width(img, int(width))
        K = scale_intrinsics(K, small.shape[1] / img.shape[1], small.shape[0] / img.shape[0])
        img = small
    return overlay_points(img, K, cam_T_lidar, points[:, :3], max_depth_m, radius, colour_by=colour_by,
                          intensity=points[:, 3] if colour_by == "intensity" else None, outline=outline)


def _change_text(change: tuple[float, float]) -> str:
    return f"change from prior: {change[0]:.2f} deg, {change[1]:.3f} m"


def side_by_side(view: CameraView, points: np.ndarray, lidar_id: str, prior_rig_T_lidar: np.ndarray,
                 result_rig_T_lidar: np.ndarray, *, panel_width: int | None = None, colour_by: str = "depth",
                 max_depth_m: float = 40.0, outline: bool | None = None, titles: tuple[str, str] = TITLES
                 ) -> np.ndarray:
    """Prior (left) and result (right) of one camera, ``2 * w + gap`` wide (``w`` = ``panel_width`` or the image's
    width; the gap is white), under a caption strip (what each half is, the points in view, the change from the
    prior) and over a colour bar. Text is scaled with the image."""
    change = pose_change(prior_rig_T_lidar, result_rig_T_lidar)
    halves, captions = [], []
    for k, (title, pose) in enumerate(zip(titles, (prior_rig_T_lidar, result_rig_T_lidar), strict=True)):
        panel, n = draw_panel(view, points, view.cam_T_rig @ pose, panel_width, colour_by=colour_by,
                              max_depth_m=max_depth_m, outline=outline)
        second = f"{n:,} points in view" + (f";  {_change_text(change)}" if k == 1 else "")
        captions.append(f"{title}: {lidar_id} -> {view.camera_id}\n{second}")
        halves.append(panel)
    h, w = halves[0].shape[:2]
    gap = max(2, round(w / 320))
    s = text_scale(h, w)
    widest = max(text_width(line, s) for c in captions for line in c.split("\n")) + 16
    s = max(0.3, min(s, s * w / widest))
    cap = np.full((text_height(s, 2), 2 * w + gap, 3), SHEET_BG, np.uint8)
    label(cap, captions[0], scale=s, bg=None)
    label(cap, captions[1], scale=s, origin=(w + gap, 0), bg=None)
    out = np.full((h, 2 * w + gap, 3), 255, np.uint8)
    out[:, :w] = halves[0]
    out[:, w + gap:] = halves[1]
    return np.concatenate([cap, out, colour_bar(out.shape[1], colour_by, max_depth_m, scale=s)], axis=0)


def contact_sheet(rig: Rig, views: list[CameraView], points: np.ndarray, lidar_id: str,
                  prior_rig_T_lidar: np.ndarray, result_rig_T_lidar: np.ndarray, *, tile_width: int = TILE_W,
                  colour_by: str = "depth", max_depth_m: float = 40.0, outline: bool | None = None,
                  titles: tuple[str, str] = TITLES, title: str | None = None
                  ) -> tuple[np.ndarray, dict[str, tuple[int, int, int, int]]]:
    """Every camera as a ``tile_width`` px tile (prior above result, points drawn at the tile's size), rows by
    :func:`~calibbev.viz.camera_layout`, a title line above and a colour bar below. Returns the sheet and each
    camera's tile box ``(x, y, width, height)``."""
    if not views:
        raise InsufficientDataError("no camera images to put on a contact sheet")
    change = pose_change(prior_rig_T_lidar, result_rig_T_lidar)
    gap = 6
    by_id = {v.camera_id: v for v in views}
    tiles: dict[str, np.ndarray] = {}
    for cid, v in by_id.items():
        panels = []
        for t, pose in zip(titles, (prior_rig_T_lidar, result_rig_T_lidar), strict=True):
            panel, n = draw_panel(v, points, v.cam_T_rig @ pose, tile_width, colour_by=colour_by,
                                  max_depth_m=max_depth_m, outline=outline)
            label(panel, f"{cid}  {t}  ({n:,} pts)")
            panels.append(panel)
        w = panels[0].shape[1]
        tiles[cid] = np.concatenate([panels[0], np.full((2, w, 3), 255, np.uint8), panels[1]], axis=0)
    rows = camera_layout(rig, list(by_id))
    tile_h = max(t.shape[0] for t in tiles.values())
    ncol = max(len(r) for r in rows)
    width = ncol * tile_width + (ncol + 1) * gap
    body = []
    boxes: dict[str, tuple[int, int, int, int]] = {}
    for k, row in enumerate(rows):
        strip = np.full((tile_h + gap, width, 3), SHEET_BG, np.uint8)
        x = gap + (ncol - len(row)) * (tile_width + gap) // 2  # a short row is centred
        for cid in row:
            t = tiles[cid]
            strip[gap:gap + t.shape[0], x:x + t.shape[1]] = t
            boxes[cid] = (x, k * (tile_h + gap) + gap, t.shape[1], t.shape[0])
            x += tile_width + gap
        body.append(strip)
    s = max(0.6, text_scale(tile_h, tile_width) * 1.1)
    parts = [*([title] if title else []), f"LiDAR {lidar_id}", f"top: {titles[0]}", f"bottom: {titles[1]}",
             _change_text(change)]
    s = min(s, s * (width - 8) / max(text_width(p, s) for p in parts))  # the longest part fits on a line
    head_text = wrap(parts, width, s)
    head = np.full((text_height(s, head_text.count("\n") + 1), width, 3), SHEET_BG, np.uint8)
    label(head, head_text, scale=s, bg=None)
    foot = colour_bar(width, colour_by, max_depth_m, scale=s)
    sheet = np.concatenate([head, *body, np.full((gap, width, 3), SHEET_BG, np.uint8), foot], axis=0)
    return sheet, {c: (x, y + head.shape[0], w, h) for c, (x, y, w, h) in boxes.items()}


def _check_options(colour_by: str, tile_width: int, panel_width: int | None) -> None:
    if colour_by not in COLOUR_BY:
        raise BadInputError(f"colour_by must be one of {', '.join(COLOUR_BY)}, got {colour_by!r}")
    if not 64 <= tile_width <= 4096:
        raise BadInputError(f"tile_width must be in 64..4096 px, got {tile_width}")
    if panel_width is not None and not 64 <= panel_width <= 16384:
        raise BadInputError(f"panel_width must be in 64..16384 px, got {panel_width}")


def render_overlays(rig: Rig, frame: Frame, lidar_id: str, prior_rig_T_lidar: np.ndarray,
                    est_rig_T_lidar: np.ndarray, max_depth_m: float = 40.0, *, colour_by: str = "depth",
                    outline: bool | None = None, panel_width: int | None = None, tile_width: int = TILE_W,
                    titles: tuple[str, str] = TITLES, title: str | None = None,
                    cameras: list[str] | None = None) -> OverlaySet:
    """The images :func:`write_overlays` writes, as RGB arrays (``cameras``: only these camera ids)."""
    _check_options(colour_by, tile_width, panel_width)
    prior = _pose("prior_rig_T_lidar", prior_rig_T_lidar)
    est = _pose("est_rig_T_lidar", est_rig_T_lidar)
    points = _cloud(frame, lidar_id)
    views = camera_views(rig, frame, lidar_id)
    if cameras is not None:
        unknown = set(cameras) - {c.id for c in rig.cameras}
        if unknown:
            raise NotFoundError(f"not cameras of rig {rig.name!r}: {', '.join(sorted(unknown))}")
        views = [v for v in views if v.camera_id in cameras]
    out = OverlaySet()
    if not views:
        return out
    kw = {"colour_by": colour_by, "max_depth_m": max_depth_m, "outline": outline, "titles": titles}
    for v in views:
        out.pairs[v.camera_id] = side_by_side(v, points, lidar_id, prior, est, panel_width=panel_width, **kw)
    out.sheet, out.tiles = contact_sheet(rig, views, points, lidar_id, prior, est, tile_width=tile_width,
                                         title=title, **kw)
    return out


def write_overlays(out_dir: str | Path, rig: Rig, frame: Frame, lidar_id: str, prior_rig_T_lidar: np.ndarray,
                   est_rig_T_lidar: np.ndarray, max_depth_m: float = 40.0, *, colour_by: str = "depth",
                   outline: bool | None = None, panel_width: int | None = None, tile_width: int = TILE_W,
                   titles: tuple[str, str] = TITLES, title: str | None = None) -> dict[str, str]:
    """Write ``overlay_<lidar>_<camera>.png`` per camera (prior | result) and the contact sheet
    ``overlays_<lidar>.png``; returns ``{camera_id: file name, "_sheet": file name}`` (names relative to
    ``out_dir``; ``{}`` when the frame has none of the rig's cameras). Options as :func:`render_overlays`."""
    drawn = render_overlays(rig, frame, lidar_id, prior_rig_T_lidar, est_rig_T_lidar, max_depth_m,
                            colour_by=colour_by, outline=outline, panel_width=panel_width, tile_width=tile_width,
                            titles=titles, title=title)
    out = Path(out_dir)
    names: dict[str, str] = {}
    for cid, img in drawn.pairs.items():
        name = f"overlay_{_safe(lidar_id)}_{_safe(cid)}.png"
        _write(out / name, img)
        names[cid] = name
    if drawn.sheet is not None:
        name = f"overlays_{_safe(lidar_id)}.png"
        _write(out / name, drawn.sheet)
        names["_sheet"] = name
    return names
