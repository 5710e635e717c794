"""A contact sheet of one frame: every camera image with the LiDAR points projected through a rig, coloured by depth,
plus a bird's-eye view of the clouds. Used to eyeball simulated data (and any Frame with a rig)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibbev.data.frame import Frame
from calibbev.errors import BadInputError, InsufficientDataError
from calibbev.geometry import transform_points
from calibbev.rig import Rig
from calibbev.viz import camera_layout, depth_colours, fit_height, label, overlay_points

TILE_H = 320


def bev_panel(frame: Frame, rig: Rig, size: int, range_m: float = 40.0) -> np.ndarray:
    """Top-down view (rig frame, x up the page) of every cloud within ±range_m, coloured by height, with the
    cameras' positions and viewing directions."""
    img = np.full((size, size, 3), 20, np.uint8)
    s = size / (2 * range_m)

    def px(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (size / 2 - y * s).astype(np.int64), (size / 2 - x * s).astype(np.int64)

    for d in range(10, int(range_m) + 1, 10):  # range rings every 10 m
        cv2.circle(img, (size // 2, size // 2), int(d * s), (60, 60, 60), 1, cv2.LINE_AA)
    for lid, sweep in frame.clouds.items():
        if lid not in rig.sensor_ids:
            continue
        xyz = transform_points(rig.base_T(lid), sweep.xyz.astype(np.float64))
        keep = (np.abs(xyz[:, 0]) < range_m) & (np.abs(xyz[:, 1]) < range_m)
        xyz = xyz[keep]
        cc, rr = px(xyz[:, 0], xyz[:, 1])
        ok = (cc >= 0) & (cc < size) & (rr >= 0) & (rr < size)
        order = np.argsort(xyz[ok, 2])
        v = np.clip((xyz[ok, 2][order] + 0.5) / 6.0 * 255, 0, 255).astype(np.uint8).reshape(-1, 1)
        img[rr[ok][order], cc[ok][order]] = cv2.applyColorMap(v, cv2.COLORMAP_VIRIDIS).reshape(-1, 3)[:, ::-1]
    for cam in rig.cameras:
        T = rig.base_T(cam.id)
        c0, r0 = px(np.array([T[0, 3]]), np.array([T[1, 3]]))
        z = T[:3, 2]
        c1, r1 = px(np.array([T[0, 3] + 3 * z[0]]), np.array([T[1, 3] + 3 * z[1]]))
        cv2.arrowedLine(img, (int(c0[0]), int(r0[0])), (int(c1[0]), int(r1[0])), (255, 80, 80), 1, cv2.LINE_AA)
    label(img, f"BEV +-{range_m:.0f} m, colour = height")
    return img


def make_preview(frame: Frame, rig: Rig | None = None, *, max_depth_m: float = 40.0, point_radius: int = 1,
                 bev: bool = True) -> np.ndarray:
    """The contact sheet as an ``(H, W, 3)`` uint8 RGB array. ``rig`` defaults to ``frame.gt_rig``."""
    rig = rig or frame.gt_rig
    if rig is None:
        raise BadInputError("make_preview needs a rig (the frame has no gt_rig)")
    cams = [c for c in frame.images if c in rig.sensor_ids]
    if not cams and not frame.clouds:
        raise InsufficientDataError("the frame has no images and no clouds to preview")
    rows = []
    for row in camera_layout(rig, cams) if cams else []:
        tiles = []
        for cid in row:
            cam = rig.sensor(cid)
            assert cam.intrinsics is not None
            img = frame.images[cid].image
            n_total = 0
            for lid, sweep in frame.clouds.items():
                if lid in rig.sensor_ids:
                    img, n = overlay_points(img, cam.intrinsics.K, rig.T(cid, lid), sweep.xyz, max_depth_m,
                                            point_radius)
                    n_total += n
            tile = fit_height(img, TILE_H)
            label(tile, f"{cid}  ({n_total} pts)")
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    width = max((r.shape[1] for r in rows), default=0)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.concatenate(rows, axis=0) if rows else np.zeros((0, 0, 3), np.uint8)
    # Colour bar for the depth map.
    bar_w = max(width, 400)
    bar = np.full((28, bar_w, 3), 0, np.uint8)
    ramp = depth_colours(np.linspace(0, max_depth_m, bar_w - 120), max_depth_m)
    bar[6:22, 60:bar_w - 60] = ramp[None, :, :]
    cv2.putText(bar, "0 m", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, f"{max_depth_m:.0f} m", (bar_w - 55, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    if sheet.size:
        sheet = np.pad(sheet, ((0, 0), (0, bar_w - sheet.shape[1]), (0, 0)))
        sheet = np.concatenate([sheet, bar], axis=0)
    else:
        sheet = bar
    if bev and frame.clouds:
        panel = bev_panel(frame, rig, sheet.shape[0])
        sheet = np.concatenate([sheet, panel], axis=1)
    return sheet


def write_preview(frame: Frame, rig: Rig | None, path: str | Path, **kw: float) -> Path:
    """Write :func:`make_preview` as a PNG (or any format cv2 knows from the suffix); return the path."""
    p = Path(path)
    img = make_preview(frame, rig, **kw)  # type: ignore[arg-type]
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), img[:, :, ::-1]):
        raise BadInputError(f"could not write the preview to {p} (unknown image suffix?)")
    return p
