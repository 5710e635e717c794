"""The voxel volume shared by both modalities: the grid object, image lifting, point scattering, and warping.

Volume tensors are laid out ``(B, C, Z, Y, X)`` — Z (forward) is grid_sample's depth axis, Y (down) its height and
X (right) its width — so a grid_sample coordinate triple ``(x, y, z)`` is simply a volume-frame point normalised by
the bounds. Voxel ``(iz, iy, ix)`` covers ``[min + i·size, min + (i+1)·size)`` on each axis and its centre is
``min + (i + ½)·size``; grid_sample is therefore always called with ``align_corners=False``.

Lifting samples image features at the projection of every voxel centre. Pixel coordinates follow
:func:`calibbev.geometry.project_points` (pixel centres at integer coordinates, image row = v, column = u). In the
project's ResNets a stride-s feature cell ``j`` is centred on input pixel ``s·j``, so the feature coordinate of pixel
``u`` is ``u / s``, sampled with ``align_corners=True``. A voxel is valid for a camera when its centre is in front of
it and projects inside the image ``[-½, W - ½] x [-½, H - ½]``; cameras are fused by the masked mean
``Σ m_c f_c / max(Σ m_c, ε)``. (Simple-BEV differs on both counts: it mixes align_corners conventions and uses
"feature is non-zero" as its mask; both are deliberate here.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from calibbev.errors import ShapeError
from calibbev.geometry import project_points, se3_inverse, transform_points
from calibbev.model.config import VolumeConfig


@dataclass(frozen=True)
class VoxelGrid:
    """A box of ``X x Y x Z`` voxels in the volume frame (x right, y down, z forward), centred on its origin."""

    size: tuple[int, int, int]  # X, Y, Z voxels
    half_extent_m: tuple[float, float, float]  # the box spans [-h, h] on each axis

    @classmethod
    def from_config(cls, cfg: VolumeConfig) -> VoxelGrid:
        return cls(tuple(cfg.size), tuple(cfg.half_extent_m))  # type: ignore[arg-type]

    @property
    def voxel_size_m(self) -> tuple[float, float, float]:
        return tuple(2 * h / n for h, n in zip(self.half_extent_m, self.size, strict=True))  # type: ignore[return-value]

    @property
    def num_voxels(self) -> int:
        X, Y, Z = self.size
        return X * Y * Z

    def _lo_step(self, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.tensor([-h for h in self.half_extent_m], dtype=ref.dtype, device=ref.device)
        step = torch.tensor(self.voxel_size_m, dtype=ref.dtype, device=ref.device)
        return lo, step

    def centres(self, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
        """Voxel centres ``(Z, Y, X, 3)`` as (x, y, z) metres in the volume frame."""
        X, Y, Z = self.size
        axes = []
        for n, h in zip((X, Y, Z), self.half_extent_m, strict=True):
            step = 2 * h / n
            axes.append(-h + step * (torch.arange(n, dtype=dtype, device=device) + 0.5))
        zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return torch.stack([xx, yy, zz], dim=-1)

    def metres_to_voxel(self, xyz: torch.Tensor) -> torch.Tensor:
        """Continuous voxel coordinates ``(..., 3)`` (ix, iy, iz) of points ``(..., 3)``; voxel i spans [i, i+1)."""
        lo, step = self._lo_step(xyz)
        return (xyz - lo) / step

    def voxel_to_metres(self, ijk: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`metres_to_voxel`; integer ``ijk + 0.5`` gives the centre."""
        lo, step = self._lo_step(ijk)
        return lo + ijk * step

    def normalise(self, xyz: torch.Tensor) -> torch.Tensor:
        """Points ``(..., 3)`` -> grid_sample coordinates in [-1, 1] (``align_corners=False``)."""
        h = torch.tensor(self.half_extent_m, dtype=xyz.dtype, device=xyz.device)
        return xyz / h

    def flat_index(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat voxel index ``iz·Y·X + iy·X + ix`` of points ``(..., 3)`` and a mask of points inside the grid."""
        ijk = torch.floor(self.metres_to_voxel(xyz)).long()
        X, Y, Z = self.size
        n = torch.tensor([X, Y, Z], device=xyz.device)
        inside = ((ijk >= 0) & (ijk < n)).all(-1)
        ijk = torch.where(inside.unsqueeze(-1), ijk, torch.zeros_like(ijk))
        return ijk[..., 2] * (Y * X) + ijk[..., 1] * X + ijk[..., 0], inside


def lift_images(
    features: torch.Tensor,
    K: torch.Tensor,
    cam_T_vol: torch.Tensor,
    image_size: tuple[int, int],
    grid: VoxelGrid,
    cam_mask: torch.Tensor | None = None,
    stride: int = 8,
    eps: float = 1e-6,
    sparse: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift per-camera feature maps into the volume by projecting every voxel centre and sampling bilinearly.

    Args:
        features: ``(B, NC, C, h, w)`` feature maps at ``stride`` (``h = H / stride``).
        K: ``(B, NC, 3, 3)`` intrinsics of the **input image** (``H x W``), not of the feature map.
        cam_T_vol: ``(B, NC, 4, 4)``.
        image_size: ``(H, W)`` of the input image.
        cam_mask: ``(B, NC)`` bool/float, 0 for padding cameras of rigs with fewer cameras.
        sparse: sample only the voxels each camera sees (default on the CPU, where it saves most of the bilinear
            lookups; on a GPU the dense call is cheap and the per-frame index lists would each cost a sync).

    Returns:
        ``volume (B, C, Z, Y, X)``, the masked mean over cameras (zero where no camera sees the voxel), and
        ``valid (B, NC, Z, Y, X)`` float, the per-camera validity mask.
    """
    if features.dim() != 5:
        raise ShapeError(f"features must be (B, NC, C, h, w), got {tuple(features.shape)}")
    B, NC, C, h, w = features.shape
    if K.shape != (B, NC, 3, 3) or cam_T_vol.shape != (B, NC, 4, 4):
        raise ShapeError(f"K must be {(B, NC, 3, 3)} and cam_T_vol {(B, NC, 4, 4)}, got {tuple(K.shape)}, "
                         f"{tuple(cam_T_vol.shape)}")
    H, W = image_size
    X, Y, Z = grid.size
    xyz = grid.centres(features.dtype, features.device).reshape(1, -1, 3)  # 1, V, 3
    mask = torch.ones(B, NC, dtype=features.dtype, device=features.device) if cam_mask is None else cam_mask.to(
        features.dtype)
    V = xyz.shape[1]
    sparse = features.device.type == "cpu" if sparse is None else sparse
    acc = [features.new_zeros(C, V) for _ in range(B)] if sparse else []
    dense_acc = features.new_zeros(0) if sparse else features.new_zeros(B, C, V)
    count = features.new_zeros(B, 1, V)
    valid_all = []
    # One camera at a time keeps the peak memory at one camera's samples. Sparse: each camera samples only the voxels
    # it sees (about 1/NC of the volume on a surround rig); the others would be multiplied by 0 anyway, so the result
    # is the same as sampling every voxel.
    for c in range(NC):
        uv, _, front = project_points(K[:, c], cam_T_vol[:, c], xyz.expand(B, -1, -1))  # B, V, 2 / B, V
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
        valid = (front & inside).to(features.dtype) * mask[:, c:c + 1]  # B, V
        gx = (uv[..., 0] / stride) / max(w - 1, 1) * 2 - 1
        gy = (uv[..., 1] / stride) / max(h - 1, 1) * 2 - 1
        g = torch.stack([gx, gy], dim=-1)  # B, V, 2
        if sparse:
            for b in range(B):
                sel = valid[b].nonzero().squeeze(1)  # voxels camera c sees in frame b
                if sel.numel() == 0:
                    continue
                sample = F.grid_sample(features[b:b + 1, c], g[b, sel].view(1, 1, -1, 2), mode="bilinear",
                                       padding_mode="border", align_corners=True)  # 1, C, 1, n
                acc[b] = acc[b].index_add(1, sel, sample[0, :, 0] * valid[b, sel])
        else:
            g = torch.where(valid.bool()[..., None], g, torch.zeros_like(g)).unsqueeze(1)  # B, 1, V, 2
            sample = F.grid_sample(features[:, c], g, mode="bilinear", padding_mode="border", align_corners=True)
            dense_acc = dense_acc + sample[:, :, 0] * valid.unsqueeze(1)  # B, C, V
        count = count + valid.unsqueeze(1)
        valid_all.append(valid)
    acc_t = torch.stack(acc) if sparse else dense_acc  # B, C, V
    volume = acc_t / count.clamp_min(eps)
    valid = torch.stack(valid_all, dim=1)  # B, NC, V
    return volume.reshape(B, C, Z, Y, X), valid.reshape(B, NC, Z, Y, X)


def scatter_points(
    features: torch.Tensor, xyz_vol: torch.Tensor, grid: VoxelGrid, point_mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scatter-mean point features into voxels.

    Args:
        features: ``(B, P, C)``.
        xyz_vol: ``(B, P, 3)`` point positions in the volume frame (metres).
        point_mask: ``(B, P)`` bool, False for padding points.

    Returns:
        ``volume (B, C, Z, Y, X)`` — the exact mean of the features of the points inside each voxel, zero for empty
        voxels — and ``count (B, Z, Y, X)``, the number of points per voxel.
    """
    if features.dim() != 3 or xyz_vol.shape != (*features.shape[:2], 3):
        raise ShapeError(f"features (B, P, C) and xyz_vol (B, P, 3) expected, got {tuple(features.shape)} and "
                         f"{tuple(xyz_vol.shape)}")
    B, _, C = features.shape
    X, Y, Z = grid.size
    V = grid.num_voxels
    idx, inside = grid.flat_index(xyz_vol)  # B, P
    if point_mask is not None:
        inside = inside & point_mask.bool()
    flat = (idx + torch.arange(B, device=idx.device).unsqueeze(1) * V)[inside]  # K
    acc = features.new_zeros(B * V, C).index_add_(0, flat, features[inside])
    count = features.new_zeros(B * V).index_add_(0, flat, features.new_ones(flat.shape[0]))
    mean = acc / count.clamp_min(1).unsqueeze(1)
    volume = mean.reshape(B, Z, Y, X, C).permute(0, 4, 1, 2, 3)  # B, C, Z, Y, X
    return volume.contiguous(), count.reshape(B, Z, Y, X)


def warp_volume(volume: torch.Tensor, delta_vol: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """Backward-warp a volume by the rigid transform ``delta_vol (B, 4, 4)`` (volume frame), trilinearly.

    The output at voxel centre ``g`` is the input sampled at ``inv(Δ) @ g``: if ``volume`` holds points ``p``
    scattered at their positions, the result approximates the volume of the moved points ``Δ @ p``. (So Δ is the same
    correction the network predicts: ``rig_T_lidar = Δ @ rig_T_lidar_init``.) Outside the input reads as zero.
    ``volume (B, C, Z, Y, X)`` -> same shape.
    """
    if volume.dim() != 5 or delta_vol.shape != (volume.shape[0], 4, 4):
        raise ShapeError(f"volume (B, C, Z, Y, X) and delta (B, 4, 4) expected, got {tuple(volume.shape)} and "
                         f"{tuple(delta_vol.shape)}")
    B = volume.shape[0]
    X, Y, Z = grid.size
    g = grid.centres(volume.dtype, volume.device).reshape(1, -1, 3).expand(B, -1, -1)
    src = transform_points(se3_inverse(delta_vol.to(volume.dtype)), g)  # B, V, 3
    coords = grid.normalise(src).reshape(B, Z, Y, X, 3)
    return F.grid_sample(volume, coords, mode="bilinear", padding_mode="zeros", align_corners=False)


def volume_origin_for_rig(base_T_cams: np.ndarray) -> np.ndarray:
    """The volume origin in rig coordinates for a rig: the centroid of its camera centres ``(NC, 4, 4) -> (3,)``.

    The paper centres the volume on its single camera; for a surround rig the centroid of the cameras keeps every
    camera's frustum inside the box and keeps the vertical ±extent centred at camera height.
    """
    T = np.asarray(base_T_cams, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] == 0:
        raise ShapeError(f"base_T_cams must be (NC, 4, 4) with NC >= 1, got {T.shape}")
    return T[:, :3, 3].mean(axis=0)
