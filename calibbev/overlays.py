"""Overlay PNGs of a calibration: per camera the LiDAR points (coloured by depth) through the prior extrinsic and
through the estimate, one above the other, and a contact sheet of every camera with the estimate."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from calibbev.data.frame import Frame
from calibbev.data.preprocess import undistort
from calibbev.errors import BadInputError
from calibbev.geometry import se3_inverse
from calibbev.rig import Rig
from calibbev.viz import camera_layout, fit_height, label, overlay_points

TILE_H = 320


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _write(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb[:, :, ::-1]):
        raise BadInputError(f"could not write {path}")


def write_overlays(out_dir: str | Path, rig: Rig, frame: Frame, lidar_id: str, prior_rig_T_lidar: np.ndarray,
                   est_rig_T_lidar: np.ndarray, max_depth_m: float = 40.0) -> dict[str, str]:
    """Write ``overlay_<lidar>_<camera>.png`` per camera and ``overlays_<lidar>.png``; returns
    ``{camera_id: file name, "_sheet": file name}`` (names relative to ``out_dir``)."""
    out = Path(out_dir)
    xyz = frame.clouds[lidar_id].xyz
    names: dict[str, str] = {}
    tiles: dict[str, np.ndarray] = {}
    for cam in rig.cameras:
        if cam.id not in frame.images:
            continue
        intr = cam.intrinsics
        assert intr is not None
        img = frame.images[cam.id].image
        if intr.is_distorted:
            img = undistort(img, intr)
        base_T_cam = rig.base_T(cam.id)
        panels = []
        for what, pose in (("prior", prior_rig_T_lidar), ("estimate", est_rig_T_lidar)):
            drawn, n = overlay_points(img, intr.K, se3_inverse(base_T_cam) @ pose, xyz, max_depth_m)
            tile = fit_height(drawn, TILE_H)
            label(tile, f"{cam.id} {what} ({n} pts)")
            panels.append(tile)
        name = f"overlay_{_safe(lidar_id)}_{_safe(cam.id)}.png"
        _write(out / name, np.concatenate(panels, axis=0))
        names[cam.id] = name
        tiles[cam.id] = panels[1]
    if tiles:
        rows = []
        for row in camera_layout(rig, list(tiles)):
            rows.append(np.concatenate([tiles[c] for c in row], axis=1))
        width = max(r.shape[1] for r in rows)
        sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
        name = f"overlays_{_safe(lidar_id)}.png"
        _write(out / name, sheet)
        names["_sheet"] = name
    return names
