"""From preprocessed frames to network batches: initial guesses, volume placement, targets, collation.

A :class:`ModelSample` is one (frame, LiDAR) pair in numpy, ready to stack. The points are moved by the initial guess
``rig_T_lidar_init`` into the rig frame; when the ground truth is known, ``delta_gt_vol`` is the correction the
network must predict (``vol_T_lidar_gt = Δ @ vol_T_lidar_init``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from calibbev.data.perturb import perturb_extrinsic
from calibbev.data.preprocess import PreprocessedFrame
from calibbev.errors import BadInputError, NotFoundError, ShapeError
from calibbev.geometry import se3_inverse, transform_points, vol_T_rig
from calibbev.model.calibbev import CalibBatch
from calibbev.model.volume import volume_origin_for_rig


@dataclass
class ModelSample:
    images: np.ndarray  # NC, h, w, 3 uint8
    K: np.ndarray  # NC, 3, 3
    rig_T_cam: np.ndarray  # NC, 4, 4
    points: np.ndarray  # P, 4 float32: xyz in the rig frame (moved by the initial guess), intensity
    vol_T_rig: np.ndarray  # 4, 4
    rig_T_lidar_init: np.ndarray  # 4, 4
    delta_gt_vol: np.ndarray | None = None  # 4, 4
    camera_ids: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


def volume_placement(rig_T_cam: np.ndarray) -> np.ndarray:
    """``vol_T_rig`` for a set of cameras ``(NC, 4, 4)``: volume axes with the origin at the camera centroid."""
    return vol_T_rig(tuple(volume_origin_for_rig(rig_T_cam)))


def delta_to_rig(delta_vol: torch.Tensor, vol_T_rig: torch.Tensor) -> np.ndarray:
    """Volume-frame corrections ``Δ_vol (B, ..., 4, 4)`` as rig-frame ones ``inv(vol_T_rig) @ Δ @ vol_T_rig``
    (float64 numpy), ``vol_T_rig (B, 4, 4)``; ``rig_T_lidar = Δ_rig @ rig_T_lidar_init``."""
    v_T_r = vol_T_rig.double().reshape(vol_T_rig.shape[0], *([1] * (delta_vol.dim() - 3)), 4, 4)
    return (se3_inverse(v_T_r) @ delta_vol.double() @ v_T_r).cpu().numpy()


def make_sample(
    pf: PreprocessedFrame,
    lidar_id: str,
    rig_T_lidar_init: np.ndarray | None = None,
    rig_T_lidar_gt: np.ndarray | None = None,
) -> ModelSample:
    """One sample from a preprocessed frame. ``rig_T_lidar_init`` defaults to the rig's value (the prior)."""
    if lidar_id not in pf.points:
        raise NotFoundError(f"frame {pf.index}: no sampled points for LiDAR {lidar_id!r}")
    init = pf.rig_T_lidar[lidar_id] if rig_T_lidar_init is None else np.asarray(rig_T_lidar_init, dtype=np.float64)
    pts = pf.points[lidar_id]
    xyz_rig = transform_points(init, pts[:, :3].astype(np.float64))
    v_T_r = volume_placement(pf.rig_T_cam)
    delta = None
    if rig_T_lidar_gt is not None:
        delta = v_T_r @ np.asarray(rig_T_lidar_gt, dtype=np.float64) @ se3_inverse(init) @ se3_inverse(v_T_r)
    return ModelSample(
        images=pf.images, K=pf.K, rig_T_cam=pf.rig_T_cam,
        points=np.concatenate([xyz_rig, pts[:, 3:4]], axis=1).astype(np.float32),
        vol_T_rig=v_T_r, rig_T_lidar_init=init, delta_gt_vol=delta, camera_ids=list(pf.camera_ids),
        meta={"index": pf.index, "timestamp_ns": pf.timestamp_ns, "lidar_id": lidar_id},
    )


def make_training_sample(pf: PreprocessedFrame, lidar_id: str, P_vol: np.ndarray) -> ModelSample:
    """A sample whose initial guess is the ground truth (the rig's value) perturbed by ``P_vol`` (volume frame,
    :mod:`calibbev.data.perturb`); its target is ``inv(P_vol)``."""
    gt = pf.rig_T_lidar[lidar_id]
    v_T_r = volume_placement(pf.rig_T_cam)
    init = perturb_extrinsic(gt, P_vol, v_T_r)
    s = make_sample(pf, lidar_id, init, gt)
    return s


def collate(samples: Sequence[ModelSample], device: torch.device | str = "cpu", max_cameras: int | None = None
            ) -> tuple[CalibBatch, torch.Tensor | None]:
    """Stack samples into a :class:`CalibBatch` (cameras padded to the largest count, masked) and ``Δ_gt (B, 4, 4)``
    (None unless every sample has one). Images become float in [0, 1]."""
    if not samples:
        raise BadInputError("collate needs at least one sample")
    nc = max(s.images.shape[0] for s in samples) if max_cameras is None else max_cameras
    h, w = samples[0].images.shape[1:3]
    P = samples[0].points.shape[0]
    B = len(samples)
    images = np.zeros((B, nc, h, w, 3), dtype=np.uint8)
    K = np.tile(np.eye(3), (B, nc, 1, 1))
    rig_T_cam = np.tile(np.eye(4), (B, nc, 1, 1))
    mask = np.zeros((B, nc), dtype=bool)
    for i, s in enumerate(samples):
        n = s.images.shape[0]
        if s.images.shape[1:3] != (h, w) or s.points.shape != (P, 4):
            raise ShapeError(f"sample {i}: images {s.images.shape[1:3]} / points {s.points.shape} differ from the "
                             f"first sample's {(h, w)} / {(P, 4)}")
        if n > nc:
            raise ShapeError(f"sample {i} has {n} cameras, more than max_cameras={nc}")
        images[i, :n], K[i, :n], rig_T_cam[i, :n], mask[i, :n] = s.images, s.K, s.rig_T_cam, True
    f32 = torch.float32
    batch = CalibBatch(
        images=torch.from_numpy(images).to(device).permute(0, 1, 4, 2, 3).to(f32).div_(255.0),
        K=torch.tensor(K, dtype=f32, device=device),
        rig_T_cam=torch.tensor(rig_T_cam, dtype=f32, device=device),
        cam_mask=torch.from_numpy(mask).to(device),
        points=torch.from_numpy(np.stack([s.points for s in samples])).to(device),
        vol_T_rig=torch.tensor(np.stack([s.vol_T_rig for s in samples]), dtype=f32, device=device),
    )
    deltas = None
    if all(s.delta_gt_vol is not None for s in samples):
        deltas = torch.tensor(np.stack([s.delta_gt_vol for s in samples]), dtype=f32, device=device)
    return batch, deltas


def select_cameras(sample: ModelSample, keep: Sequence[int]) -> ModelSample:
    """A copy of ``sample`` with only the cameras at positions ``keep`` (same points, volume placement and target),
    for per-camera estimates."""
    idx = list(keep)
    return ModelSample(images=sample.images[idx], K=sample.K[idx], rig_T_cam=sample.rig_T_cam[idx],
                       points=sample.points, vol_T_rig=sample.vol_T_rig, rig_T_lidar_init=sample.rig_T_lidar_init,
                       delta_gt_vol=sample.delta_gt_vol, camera_ids=[sample.camera_ids[i] for i in idx],
                       meta=dict(sample.meta))
