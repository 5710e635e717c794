"""Training losses (docs/METHOD.md, "6. Losses"): CLIP loss between pixel and point features, L1 on sin/cos, L2
norm on translation.

Targets are built from the ground-truth correction ``Δ_gt`` in the volume frame (``vol_T_lidar_gt = Δ_gt @
vol_T_lidar_init``). The rotation target is the sin/cos of ``Δ_gt``'s upright Euler angles (see
:func:`calibbev.geometry.matrix_to_euler_zyx_upright`), so a planar 360° perturbation is a single angle about the
vertical axis rather than a flipped triple. In the explicit stage the heads predict ``Δ_fine`` and are supervised with
``Δ_gt @ inv(Δ_coarse)``, which is the same as supervising the final ``Δ = Δ_fine @ Δ_coarse`` against ``Δ_gt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from calibbev.errors import ShapeError
from calibbev.geometry import (
    angles_to_sincos,
    matrix_to_euler_zyx_upright,
    project_points,
    se3_inverse,
    transform_points,
)
from calibbev.model.calibbev import CalibBatch, CalibOutput


@dataclass
class LossWeights:
    clip: float = 0.5  # α, the paper's CLIP loss weight
    rot: float = 1.0
    trans: float = 1.0


def pose_targets(delta_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``Δ (B, 4, 4)`` -> ``(t (B, 3), sincos (B, 6))`` regression targets."""
    return delta_target[:, :3, 3], angles_to_sincos(matrix_to_euler_zyx_upright(delta_target[:, :3, :3]))


def rotation_loss(sc_pred: torch.Tensor, sc_target: torch.Tensor) -> torch.Tensor:
    """L1 on the six sin/cos values, mean over the batch (sum over the six, as one loss per sample)."""
    return (sc_pred - sc_target).abs().sum(-1).mean()


def translation_loss(t_pred: torch.Tensor, t_target: torch.Tensor) -> torch.Tensor:
    """L2 norm of the translation error, mean over the batch."""
    return torch.linalg.vector_norm(t_pred - t_target, dim=-1).mean()


def correspondences(
    xyz_vol_init: torch.Tensor,
    delta_gt_vol: torch.Tensor,
    vol_T_rig: torch.Tensor,
    rig_T_cam: torch.Tensor,
    K: torch.Tensor,
    cam_mask: torch.Tensor,
    image_size: tuple[int, int],
    feat_size: tuple[int, int],
    stride: int,
    max_pairs: int,
    generator: torch.Generator | None = None,
) -> list[tuple[int, int, torch.Tensor, torch.Tensor]]:
    """Ground-truth pixel-point pairs for the CLIP loss, per (frame, camera).

    Points (``xyz_vol_init (B, P, 3)``, as the network saw them) are moved by the ground truth into their true
    position, projected into each camera and assigned to the feature cell whose centre is nearest
    (``round(u / stride)``). Only points inside the image are kept, one point per cell (chosen at random), at most
    ``max_pairs`` per camera. Returns ``[(b, c, cell_index (M,), point_index (M,)), ...]`` with ``M >= 2``.
    """
    B, NC = K.shape[:2]
    H, W = image_size
    h, w = feat_size
    xyz_true_vol = transform_points(delta_gt_vol, xyz_vol_init)  # B, P, 3
    xyz_true_rig = transform_points(se3_inverse(vol_T_rig), xyz_true_vol)
    out = []
    for b in range(B):
        for c in range(NC):
            if not bool(cam_mask[b, c]):
                continue
            uv, _, front = project_points(K[b, c], se3_inverse(rig_T_cam[b, c]), xyz_true_rig[b])
            col = torch.round(uv[:, 0] / stride).long()
            row = torch.round(uv[:, 1] / stride).long()
            ok = front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
            ok &= (col >= 0) & (col < w) & (row >= 0) & (row < h)
            pts = torch.nonzero(ok).squeeze(1)
            if pts.numel() < 2:
                continue
            pts = pts[torch.randperm(pts.numel(), generator=generator, device="cpu").to(pts.device)]
            cells = row[pts] * w + col[pts]
            # One point per cell: keep the first (random) occurrence of each cell.
            uniq, inverse = torch.unique(cells, return_inverse=True)
            first = torch.full((uniq.numel(),), pts.numel(), dtype=torch.long, device=pts.device)
            first.scatter_reduce_(0, inverse, torch.arange(pts.numel(), device=pts.device), reduce="amin")
            keep = first[torch.randperm(first.numel(), generator=generator, device="cpu").to(first.device)]
            keep = keep[:max_pairs]
            if keep.numel() >= 2:
                out.append((b, c, cells[keep], pts[keep]))
    return out


def clip_loss(
    f_rgb: torch.Tensor,
    f_pts: torch.Tensor,
    pairs: list[tuple[int, int, torch.Tensor, torch.Tensor]],
    logit_scale: torch.Tensor,
) -> torch.Tensor:
    """Symmetric cross-entropy between L2-normalised pixel and point features of corresponding pairs.

    For each (frame, camera) with ``M`` pairs: ``S = exp(γ) F̃_rgb F̃_ptsᵀ (M, M)``, target = the diagonal,
    ``(CE(S) + CE(Sᵀ)) / 2``; averaged over all (frame, camera) entries. ``f_rgb (B, NC, C, h, w)``,
    ``f_pts (B, P, C)``. Returns 0 (with a graph) when there are no pairs.
    """
    if f_rgb.dim() != 5 or f_pts.dim() != 3 or f_rgb.shape[2] != f_pts.shape[2]:
        raise ShapeError(f"f_rgb (B, NC, C, h, w) and f_pts (B, P, C) with equal C expected, got "
                         f"{tuple(f_rgb.shape)} and {tuple(f_pts.shape)}")
    if not pairs:
        return (f_rgb.sum() + f_pts.sum()) * 0.0
    scale = logit_scale.exp()
    losses = []
    for b, c, cells, pts in pairs:
        pix = f_rgb[b, c].flatten(1).t()[cells]  # M, C
        pnt = f_pts[b, pts]  # M, C
        S = scale * F.normalize(pix, dim=-1) @ F.normalize(pnt, dim=-1).t()
        target = torch.arange(S.shape[0], device=S.device)
        losses.append((F.cross_entropy(S, target) + F.cross_entropy(S.t(), target)) / 2)
    return torch.stack(losses).mean()


def calibbev_losses(
    out: CalibOutput,
    batch: CalibBatch,
    delta_gt_vol: torch.Tensor,
    stage: str,
    logit_scale: torch.Tensor,
    image_size: tuple[int, int],
    stride: int = 8,
    max_pairs: int = 256,
    weights: LossWeights | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """The named losses of a training step: ``{"rot", "trans", "clip", "total"}``.

    Implicit stage: ``α L_clip + L_r + L_t`` on the coarse heads. Explicit stage: ``L_r + L_t`` on the fine heads
    against ``Δ_gt @ inv(Δ_coarse)`` (the encoders are frozen, so the CLIP term would not train anything).
    """
    w = weights or LossWeights()
    if stage == "implicit":
        t_pred, sc_pred, target = out.t_coarse, out.sc_coarse, delta_gt_vol
    else:
        if out.t_fine is None or out.sc_fine is None:
            raise ShapeError("explicit-stage losses need the fine head outputs (run the explicit branch)")
        t_pred, sc_pred = out.t_fine, out.sc_fine
        target = delta_gt_vol @ se3_inverse(out.delta_coarse.detach())
    t_target, sc_target = pose_targets(target)
    losses = {"rot": rotation_loss(sc_pred, sc_target), "trans": translation_loss(t_pred, t_target)}
    if stage == "implicit" and w.clip > 0:
        pairs = correspondences(out.extras["xyz_vol"].detach(), delta_gt_vol, batch.vol_T_rig, batch.rig_T_cam,
                                batch.K, batch.cam_mask, image_size, tuple(out.f_rgb.shape[-2:]), stride, max_pairs,
                                generator)
        losses["clip"] = clip_loss(out.f_rgb, out.f_pts, pairs, logit_scale)
    else:
        losses["clip"] = torch.zeros((), device=t_pred.device)
    losses["total"] = w.clip * losses["clip"] + w.rot * losses["rot"] + w.trans * losses["trans"]
    return losses
