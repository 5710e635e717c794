"""Per-camera diagnostics: how many LiDAR points a camera sees and how well they line up with its image.

- :func:`projection_stats`: points in view and the share of image grid cells they cover.
- :func:`edge_score`: image edges against LiDAR depth discontinuities (Levinson & Thrun, RSS 2013, in spirit). The
  image edge map is turned into a smooth "closeness to an edge" map ``E = exp(-d/σ)`` (d = distance in pixels to the
  nearest Canny edge); the score is the mean of E at the projections of the sweep's occluding-contour samples (the
  range jumps of :func:`calibbev.edge_align.lidar_edges`, the same samples the edge alignment uses), divided by the
  mean of E over all projected points. 1 means "discontinuities are no closer to image
  edges than any point"; aligned calibrations score clearly above 1, a misaligned camera falls towards 1.
- :func:`feature_score`: the mean cosine similarity between the learned pixel features (F_rgb) at the projected
  points and the points' own features (F_pts) — what the CLIP loss trains to be high for true correspondences.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from calibbev.edge_align import LidarEdges, canny_edges
from calibbev.geometry import project_points


def _visible(uv: np.ndarray, depth: np.ndarray, front: np.ndarray, W: int, H: int) -> np.ndarray:
    return front & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)


def projection_stats(xyz_lidar: np.ndarray, K: np.ndarray, cam_T_lidar: np.ndarray, width: int, height: int,
                     cells: tuple[int, int] = (8, 16)) -> tuple[int, float]:
    """``(points_in_view, coverage)``: points ``(P, 3)`` projecting inside the image, and the share of a
    ``rows x cols`` grid of image cells holding at least one of them."""
    uv, depth, front = project_points(K, cam_T_lidar, xyz_lidar.astype(np.float64))
    ok = _visible(uv, depth, front, width, height)
    if not ok.any():
        return 0, 0.0
    rows, cols = cells
    r = np.clip((uv[ok, 1] / height * rows).astype(int), 0, rows - 1)
    c = np.clip((uv[ok, 0] / width * cols).astype(int), 0, cols - 1)
    return int(ok.sum()), float(len(np.unique(r * cols + c)) / (rows * cols))


def edge_closeness(image: np.ndarray, sigma_px: float = 3.0) -> np.ndarray:
    """``E (H, W)`` float32 in (0, 1]: exp(-distance to the nearest Canny edge / σ)."""
    dist = cv2.distanceTransform((canny_edges(image) == 0).astype(np.uint8), cv2.DIST_L2, 3)
    return np.exp(-dist / sigma_px).astype(np.float32)


def edge_score(image: np.ndarray, xyz_lidar: np.ndarray, K: np.ndarray, cam_T_lidar: np.ndarray,
               edges: LidarEdges, closeness: np.ndarray | None = None) -> float | None:
    """See the module docstring. ``xyz_lidar (P, 3)``: the sweep (or a strided sample of it); ``edges``: its edge
    samples (:func:`calibbev.edge_align.lidar_edges`; the range jumps are used). None when fewer than 50 points or
    20 range-edge samples are in view."""
    H, W = image.shape[:2]
    uv, depth, front = project_points(K, cam_T_lidar, xyz_lidar.astype(np.float64))
    ok = _visible(uv, depth, front, W, H)
    if ok.sum() < 50:
        return None
    uv_e, depth_e, front_e = project_points(K, cam_T_lidar, edges.xyz[edges.kind == 0])
    ok_e = _visible(uv_e, depth_e, front_e, W, H)
    if ok_e.sum() < 20:
        return None
    E = edge_closeness(image) if closeness is None else closeness

    def mean_at(p: np.ndarray) -> float:
        return float(E[np.round(p[:, 1]).astype(int), np.round(p[:, 0]).astype(int)].mean())

    return mean_at(uv_e[ok_e]) / max(mean_at(uv[ok]), 1e-6)


def feature_score(f_rgb: torch.Tensor, f_pts: torch.Tensor, xyz_lidar: np.ndarray, K: np.ndarray,
                  cam_T_lidar: np.ndarray, image_size: tuple[int, int], stride: int = 8) -> float | None:
    """Mean cosine similarity of pixel features ``f_rgb (C, h, w)`` at the projections of points ``(P, 3)`` with the
    points' features ``f_pts (P, C)`` (the model's preprocessed-image intrinsics ``K``)."""
    H, W = image_size
    uv, depth, front = project_points(K, cam_T_lidar, xyz_lidar.astype(np.float64))
    ok = _visible(uv, depth, front, W, H)
    if ok.sum() < 10:
        return None
    h, w = f_rgb.shape[-2:]
    col = np.clip(np.round(uv[ok, 0] / stride).astype(int), 0, w - 1)
    row = np.clip(np.round(uv[ok, 1] / stride).astype(int), 0, h - 1)
    pix = f_rgb[:, torch.from_numpy(row), torch.from_numpy(col)].t()  # n, C
    pts = f_pts[torch.from_numpy(np.flatnonzero(ok))]
    return float(F.cosine_similarity(pix.float(), pts.float(), dim=-1).mean())
