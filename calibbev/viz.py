"""Drawing shared by the simulator preview and the calibration overlays: LiDAR points coloured by depth on images,
labels, tiles, and the surround camera layout."""

from __future__ import annotations

import math

import cv2
import numpy as np

from calibbev.geometry import project_points
from calibbev.rig import Rig, Sensor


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


def label(img: np.ndarray, text: str) -> None:
    cv2.rectangle(img, (0, 0), (min(img.shape[1], 9 * len(text) + 12), 22), (0, 0, 0), -1)
    cv2.putText(img, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def fit_height(img: np.ndarray, h: int) -> np.ndarray:
    w = max(1, round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < img.shape[0] else cv2.INTER_LINEAR)
