"""A hand-made toy world for model tests: coloured vertical boxes around a rig, seen by 1-2 pinhole cameras (points
splatted with a z-buffer) and by a "LiDAR" that samples the same surfaces. Not the simulator: small and fast."""

from __future__ import annotations

import numpy as np
import torch

from calibbev import geometry as g
from calibbev.model.calibbev import CalibBatch
from calibbev.model.config import ModelConfig, get_config


def tiny_config(**over) -> ModelConfig:
    overrides = {
        "channels": 8, "image_size": [64, 128],
        "image.depth": 18, "image.width": 8, "image.c_rgb": 16,
        "points.num_points": 512, "points.centroids": [64, 16], "points.widths": [8, 16, 32],
        "points.global_width": 32, "points.c_pts": 16, "points.k": 8,
        "volume.size": [32, 2, 32], "volume.half_extent_m": [16.0, 3.0, 16.0],
        "bev.fusion_channels": 16, "bev.decoder_width": 8, "bev.head_hidden": 32,
        # 2x2 C5 maps at batch 4 make BatchNorm's running statistics differ from its batch statistics; the overfit
        # test measures in eval mode, so the tiny config uses batch-independent GroupNorm
        "bev.decoder_norm": "group",
    }
    overrides.update(over)
    return get_config("lite", overrides)


def world_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of boxes around the origin in the volume frame (x right, y down, z forward) and colours."""
    boxes = []
    for k in range(10):
        ang = 2 * np.pi * k / 10 + rng.uniform(-0.2, 0.2)
        r = rng.uniform(5, 12)
        boxes.append((r * np.sin(ang), r * np.cos(ang), rng.uniform(1, 3), rng.uniform(1.5, 3.5)))
    pts, cols = [], []
    for i in range(n):
        bx, bz, half, height = boxes[i % len(boxes)]
        face = rng.integers(0, 4)
        s = rng.uniform(-half, half)
        x, z = [(bx + s, bz - half), (bx + s, bz + half), (bx - half, bz + s), (bx + half, bz + s)][face]
        y = 1.5 - rng.uniform(0, height)  # ground at y = +1.5 (below the rig origin)
        pts.append((x, y, z))
        c = np.array([np.sin(3 * x), np.sin(2 * y + 1), np.cos(3 * z)]) * 0.4 + 0.5
        cols.append(c * (0.6 + 0.4 * ((i % len(boxes)) / len(boxes))))
    return np.array(pts), np.array(cols)


def render(xyz_vol: np.ndarray, colours: np.ndarray, K: np.ndarray, cam_T_vol: np.ndarray, H: int, W: int
           ) -> np.ndarray:
    uv, depth, front = g.project_points(K, cam_T_vol, xyz_vol)
    img = np.zeros((H, W, 3))
    zbuf = np.full((H, W), np.inf)
    for (u, v), d, ok, c in zip(uv, depth, front, colours, strict=True):
        col, row = round(float(u)), round(float(v))
        if ok and 0 <= col < W and 0 <= row < H and d < zbuf[row, col]:
            zbuf[row, col] = d
            img[max(row - 1, 0):row + 2, max(col - 1, 0):col + 2] = c
    return img


def make_batch(cfg: ModelConfig, n: int, seed: int, n_cams: int = 2, max_deg: float = 3.0, max_m: float = 0.3
               ) -> tuple[CalibBatch, torch.Tensor]:
    """``n`` frames (B = n), cameras looking forward and right, perturbed LiDAR points; returns (batch, Δ_gt_vol)."""
    rng = np.random.default_rng(seed)
    H, W = cfg.image_size
    K = np.array([[W / 2, 0, W / 2 - 0.5], [0, W / 2, H / 2 - 0.5], [0, 0, 1.0]])
    vol_T_rig = g.vol_T_rig()
    rig_T_vol = g.se3_inverse(vol_T_rig)
    imgs, Ks, rTc, pts_all, deltas = [], [], [], [], []
    for _ in range(n):
        xyz, col = world_points(rng, 6000)
        cams = []
        for yaw in (0.0, np.pi / 2)[:n_cams]:
            vol_T_cam = g.make_se3(g.euler_zyx_to_matrix(np.array([0.0, yaw, 0.0])), np.zeros(3))
            cams.append(vol_T_cam)
        imgs.append(np.stack([render(xyz, col, K, g.se3_inverse(c), H, W) for c in cams]).transpose(0, 3, 1, 2))
        Ks.append(np.stack([K] * n_cams))
        rTc.append(np.stack([rig_T_vol @ c for c in cams]))
        angles = np.radians(rng.uniform(-max_deg, max_deg, size=3))
        P = g.make_se3(g.euler_zyx_to_matrix(angles), rng.uniform(-max_m, max_m, size=3))
        sel = rng.choice(len(xyz), cfg.points.num_points, replace=False)
        xyz_init_vol = g.transform_points(P, xyz[sel])  # the perturbed LiDAR
        xyz_rig = g.transform_points(rig_T_vol, xyz_init_vol)
        pts_all.append(np.concatenate([xyz_rig, col[sel, :1]], axis=1))
        deltas.append(g.se3_inverse(P))
    f = torch.float32
    batch = CalibBatch(
        images=torch.tensor(np.stack(imgs), dtype=f), K=torch.tensor(np.stack(Ks), dtype=f),
        rig_T_cam=torch.tensor(np.stack(rTc), dtype=f), cam_mask=torch.ones(n, n_cams, dtype=torch.bool),
        points=torch.tensor(np.stack(pts_all), dtype=f), vol_T_rig=torch.tensor(vol_T_rig, dtype=f).expand(n, 4, 4),
    )
    return batch, torch.tensor(np.stack(deltas), dtype=f)
