"""Static facts about a configured model: parameters per component, tensor sizes, and measured MACs."""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from calibbev.geometry import vol_T_rig
from calibbev.model.calibbev import CalibBatch, CalibBEV, parameter_counts
from calibbev.model.config import ModelConfig


def dummy_batch(cfg: ModelConfig, cameras: int, batch: int = 1, seed: int = 0) -> CalibBatch:
    """A batch of the preset's input sizes: a ring of cameras around the volume origin and random points."""
    import numpy as np

    from calibbev.geometry import euler_zyx_to_matrix, make_se3

    g = torch.Generator().manual_seed(seed)
    H, W = cfg.image_size
    K = torch.tensor([[W / 2, 0, W / 2 - 0.5], [0, W / 2, H / 2 - 0.5], [0, 0, 1]], dtype=torch.float32)
    optical = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # base_R_optical
    cams = [make_se3(euler_zyx_to_matrix(np.array([0, 0, 2 * np.pi * i / cameras])) @ optical, np.zeros(3))
            for i in range(cameras)]
    rig_T_cam = torch.tensor(np.stack(cams), dtype=torch.float32)
    P = cfg.points.num_points
    pts = torch.cat([torch.randn(batch, P, 3, generator=g) * 10, torch.rand(batch, P, 1, generator=g)], -1)
    return CalibBatch(
        images=torch.rand(batch, cameras, 3, H, W, generator=g), K=K.expand(batch, cameras, 3, 3).clone(),
        rig_T_cam=rig_T_cam.expand(batch, cameras, 4, 4).clone(),
        cam_mask=torch.ones(batch, cameras, dtype=torch.bool), points=pts,
        vol_T_rig=torch.tensor(vol_T_rig(), dtype=torch.float32).expand(batch, 4, 4).clone(),
    )


def model_info(cfg: ModelConfig, cameras: int | None = None, measure_macs: bool = True) -> dict[str, Any]:
    """Parameter counts per component, volume/BEV/feature sizes, and MACs of one frame (both stages) measured with
    ``torch.utils.flop_counter`` on a real forward pass (MACs = FLOPs / 2; grid_sample and indexing are not counted)."""
    cameras = cameras or cfg.default_cameras
    model = CalibBEV(cfg).eval()
    H, W = cfg.image_size
    X, Y, Z = cfg.volume.size
    counts = parameter_counts(model)
    info: dict[str, Any] = {
        "preset": cfg.preset,
        "cameras": cameras,
        "parameters": {**counts, "total": sum(counts.values())},
        "input": {"image": [H, W], "points": cfg.points.num_points},
        "feature_map": {"F_rgb": [cfg.image.c_rgb, H // 8, W // 8], "F_pts": [cfg.points.num_points, cfg.points.c_pts],
                        "channels": cfg.channels},
        "volume": {"shape_xyz": [X, Y, Z], "voxel_m": list(model.grid.voxel_size_m),
                   "half_extent_m": list(cfg.volume.half_extent_m)},
        "bev": {"per_modality": [cfg.channels * Y, Z, X], "fused": [cfg.bev.fusion_channels, Z, X]},
        "config": cfg.to_dict(),
    }
    if measure_macs:
        batch = dummy_batch(cfg, cameras)
        per_module: dict[str, float] = {}
        with torch.no_grad():
            counter = FlopCounterMode(display=False, depth=1)
            with counter:
                model(batch, run_explicit=True)
        total = counter.get_total_flops()
        for name, flops in counter.get_flop_counts().items():
            if name != "Global":
                per_module[name.split(".")[-1]] = sum(flops.values()) / 2
        info["macs"] = {"total": total / 2, **per_module}
    return info
