"""A contact sheet of one frame: every camera image with the LiDAR points projected through a rig, coloured by depth,
plus a bird's-eye view of the clouds. Used to eyeball simulated data (and any Frame with a rig)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from calibbev.data.frame import Frame
from calibbev.errors import BadInputError, InsufficientDataError
from calibbev.geometry import project_points, transform_points
from calibbev.rig import Rig, Sensor

TILE_H = 320


def _camera_azimuth(rig: Rig, cam: Sensor) -> float:
    """Azimuth (deg, in (-180, 180]) of the camera's optical axis in the rig frame."""
    z = rig.base_T(cam.id)[:3, 2]
    return math.degrees(math.atan2(z[1], z[0]))


def camera_layout(rig: Rig, cam_ids: list[str]) -> list[list[str]]:
    """Rows of camera ids: front-facing cameras left to right on top, rear-facing ones below (back-left first), the way
    surround-view sheets are usually drawn. Three or fewer cameras make one row."""
    cams = [rig.sensor(c) for c in cam_ids]
    az = {c.id: _camera_azimuth(rig, c) for c in cams}
    if len(cams) <= 3:
        return [sorted(az, key=lambda c: -az[c])]
    front = sorted((c for c in az if abs(az[c]) <= 90), key=lambda c: -az[c])
    back = sorted((c for c in az if abs(az[c]) > 90), key=lambda c: az[c] % 360)
    return [r for r in (front, back) if r]


def depth_colours(depth: np.ndarray, max_depth_m: float) -> np.ndarray:
    """``(n, 3)`` uint8 RGB colours of depths ``(n,)`` on the turbo map (near = blue ... far = red)."""
    v = np.clip(depth / max_depth_m * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(v, cv2.COLORMAP_TURBO).reshape(-1, 3)[:, ::-1]


def overlay_points(image: np.ndarray, K: np.ndarray, cam_T_lidar: np.ndarray, xyz_lidar: np.ndarray,
                   max_depth_m: float = 40.0, radius: int = 1) -> tuple[np.ndarray, int]:
    """Draw points ``(P, 3)`` (LiDAR frame) into a copy of ``image (H, W, 3)``; return it and the number drawn."""
    out = image.copy()
    H, W = image.shape[:2]
    uv, depth, front = project_points(K, cam_T_lidar, xyz_lidar.astype(np.float64))
    c = np.round(uv[:, 0]).astype(np.int64)
    r = np.round(uv[:, 1]).astype(np.int64)
    ok = np.flatnonzero(front & (c >= 0) & (c < W) & (r >= 0) & (r < H))
    ok = ok[np.argsort(-depth[ok], kind="stable")]  # far first, so near points end up on top
    col = depth_colours(depth[ok], max_depth_m)
    for dr in range(-radius + 1, radius):
        for dc in range(-radius + 1, radius):
            rr, cc = np.clip(r[ok] + dr, 0, H - 1), np.clip(c[ok] + dc, 0, W - 1)
            out[rr, cc] = col
    return out, len(ok)


def _label(img: np.ndarray, text: str) -> None:
    cv2.rectangle(img, (0, 0), (min(img.shape[1], 9 * len(text) + 12), 22), (0, 0, 0), -1)
    cv2.putText(img, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    w = max(1, round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < img.shape[0] else cv2.INTER_LINEAR)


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
    _label(img, f"BEV +-{range_m:.0f} m, colour = height")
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
            tile = _fit(img, TILE_H)
            _label(tile, f"{cid}  ({n_total} pts)")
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
