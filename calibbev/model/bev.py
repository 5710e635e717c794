"""BEV flattening, modality fusion, the ResNet-18 alignment decoder and its pose heads."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from calibbev.errors import ShapeError
from calibbev.geometry import make_se3, sincos_to_matrix
from calibbev.model.image_encoder import ResNet

#: sin/cos of zero angles in the interleaved layout (sin θ, cos θ, sin φ, cos φ, sin ψ, cos ψ).
IDENTITY_SINCOS = (0.0, 1.0, 0.0, 1.0, 0.0, 1.0)


def volume_to_bev(volume: torch.Tensor) -> torch.Tensor:
    """Fold the vertical axis into channels: ``(B, C, Z, Y, X)`` -> ``(B, C·Y, Z, X)`` (channel ``c·Y + y``)."""
    if volume.dim() != 5:
        raise ShapeError(f"volume must be (B, C, Z, Y, X), got {tuple(volume.shape)}")
    B, C, Z, Y, X = volume.shape
    return volume.permute(0, 1, 3, 2, 4).reshape(B, C * Y, Z, X)


class Fusion(nn.Module):
    """``φ(BEV_rgb ⊕ BEV_pts)``: one 3x3 conv over the concatenated BEVs, InstanceNorm and ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.norm = nn.InstanceNorm2d(c_out, affine=True)
        self.act = nn.ReLU(inplace=True)

    def forward(self, bev_rgb: torch.Tensor, bev_pts: torch.Tensor) -> torch.Tensor:
        return self.combine(self.rgb_term(bev_rgb), self.pts_term(bev_pts))  # B, c_out, Z, X

    # The convolution is linear, so over the concatenation it is the sum of one convolution per modality (the first
    # C_rgb input channels and the rest). The camera term then serves both stages (the explicit stage changes only
    # the LiDAR BEV) and the LiDAR term serves every camera of a per-camera pass.

    def rgb_term(self, bev_rgb: torch.Tensor) -> torch.Tensor:
        """The convolution's camera part ``(B, c_out, Z, X)``; ``bev_rgb`` holds its first input channels."""
        return F.conv2d(bev_rgb, self.conv.weight[:, :bev_rgb.shape[1]], padding=1)

    def pts_term(self, bev_pts: torch.Tensor) -> torch.Tensor:
        """The convolution's LiDAR part ``(B, c_out, Z, X)``; ``bev_pts`` holds its last input channels."""
        return F.conv2d(bev_pts, self.conv.weight[:, self.conv.in_channels - bev_pts.shape[1]:], padding=1)

    def combine(self, rgb_term: torch.Tensor, pts_term: torch.Tensor) -> torch.Tensor:
        if rgb_term.shape[1:] != pts_term.shape[1:]:
            raise ShapeError(f"fusion terms differ: {tuple(rgb_term.shape)} vs {tuple(pts_term.shape)}")
        return self.act(self.norm(rgb_term + pts_term))


class PoseHead(nn.Module):
    """Two 2-layer MLPs: translation ``(B, 3)`` and interleaved sin/cos of three angles ``(B, 6)``.

    Each starts with a LayerNorm of the pooled feature and uses a leaky ReLU (slope 0.1) where the paper has a ReLU:
    on CPU-sized training the heads' ReLUs all died within 500 steps (twice, with and without the LayerNorm), after
    which the decoder got no gradient from the pose losses at all and the network predicted one constant transform.
    A leaky unit cannot die. The output layers start at 1/50 of the default initialisation with biases at the
    identity transform, so an untrained decoder predicts almost no correction.
    """

    def __init__(self, c_in: int, hidden: int) -> None:
        super().__init__()
        self.trans = nn.Sequential(nn.LayerNorm(c_in), nn.Linear(c_in, hidden), nn.LeakyReLU(0.1, inplace=True),
                                   nn.Linear(hidden, 3))
        self.rot = nn.Sequential(nn.LayerNorm(c_in), nn.Linear(c_in, hidden), nn.LeakyReLU(0.1, inplace=True),
                                 nn.Linear(hidden, 6))
        for head, bias in ((self.trans, (0.0, 0.0, 0.0)), (self.rot, IDENTITY_SINCOS)):
            with torch.no_grad():
                head[-1].weight.mul_(0.02)
                head[-1].bias.copy_(torch.tensor(bias))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.trans(x), self.rot(x)


class AlignmentDecoder(nn.Module):
    """ResNet-18 over the fused BEV, global average pool of C5, and a :class:`PoseHead`.

    ``bev (B, C_in, Z, X)`` -> ``(t (B, 3) metres, sincos (B, 6))``.
    """

    def __init__(self, c_in: int, depth: int, width: int, hidden: int, translation_scale: float,
                 norm: str = "group") -> None:
        super().__init__()
        self.resnet = ResNet(depth=depth, width=width, in_channels=c_in, num_stages=4, norm=norm)
        self.head = PoseHead(self.resnet.stage_channels[-1], hidden)
        self.translation_scale = translation_scale

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t, sc = self.head(self.resnet(bev))
        return t * self.translation_scale, sc


def pose_from_head(t: torch.Tensor, sincos: torch.Tensor) -> torch.Tensor:
    """``t (B, 3)``, ``sincos (B, 6)`` -> ``[Rz(ψ) Ry(φ) Rx(θ) | t] (B, 4, 4)`` through :mod:`calibbev.geometry`."""
    return make_se3(sincos_to_matrix(sincos), t)
