"""ResNet-18/34/50 with torchvision's parameter names, and the CalibBEV image encoder (C3 + upsampled C4 neck).

The ResNets are written here (no torchvision dependency) with the exact module names of
``torchvision.models.resnet`` (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``, ``fc`` ...), so an
ImageNet state dict saved with ``torch.save(model.state_dict())`` loads into them (:func:`load_torchvision_resnet`).
``width`` scales every stage (64 is torchvision's); only ``width=64`` matches ImageNet weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from calibbev.errors import BadInputError, NotFoundError, ShapeError

_LAYERS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}
NORMS = ("batch", "group")


def make_norm(kind: str, channels: int) -> nn.Module:
    """BatchNorm (torchvision's, needed for ImageNet weights) or GroupNorm (batch-size independent: identical in
    training and inference, which matters for the small CPU batches and the frozen stage-1 statistics)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        groups = next(g for g in (32, 16, 8, 4, 2, 1) if (channels % g == 0 and channels // g >= 2) or g == 1)
        return nn.GroupNorm(groups, channels)
    raise BadInputError(f"unknown norm {kind!r}; expected one of {', '.join(NORMS)}")


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 norm: str = "batch") -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = make_norm(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = make_norm(norm, planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 norm: str = "batch") -> None:
        super().__init__()
        self.conv1 = _conv1x1(cin, planes)
        self.bn1 = make_norm(norm, planes)
        self.conv2 = _conv3x3(planes, planes, stride)  # stride on the 3x3, as torchvision (ResNet v1.5)
        self.bn2 = make_norm(norm, planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = make_norm(norm, planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision-compatible ResNet trunk.

    Args:
        depth: 18, 34 or 50.
        width: channels of the stem and of ``layer1`` (torchvision: 64); later stages double it.
        in_channels: input channels (3 for images; the BEV decoder takes the fused BEV channels).
        num_stages: how many of ``layer1..layer4`` to build (the image encoder needs 3, for C3 and C4).
        num_classes: if set, add ``fc`` (only for loading/saving whole torchvision checkpoints).
        norm: ``"batch"`` (torchvision) or ``"group"`` (see :func:`make_norm`); the parameter names are the same.
    """

    def __init__(self, depth: int = 18, width: int = 64, in_channels: int = 3, num_stages: int = 4,
                 num_classes: int | None = None, norm: str = "batch") -> None:
        super().__init__()
        if depth not in _LAYERS:
            raise BadInputError(f"ResNet depth must be one of {sorted(_LAYERS)}, got {depth}")
        if not 1 <= num_stages <= 4:
            raise BadInputError(f"num_stages must be 1..4, got {num_stages}")
        block = Bottleneck if depth >= 50 else BasicBlock
        self.depth, self.width, self.num_stages, self.norm = depth, width, num_stages, norm
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = make_norm(norm, width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self._cin = width
        self.stage_channels: list[int] = []
        for i, n in enumerate(_LAYERS[depth][:num_stages]):
            planes = width * 2**i
            setattr(self, f"layer{i + 1}", self._make_layer(block, planes, n, stride=1 if i == 0 else 2))
            self.stage_channels.append(planes * block.expansion)
        self.fc = nn.Linear(self.stage_channels[-1], num_classes) if num_classes else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # Zero-init the last BN of each residual branch, so every block starts as the identity (as torchvision's
        # zero_init_residual); it stabilises training from scratch, which is what the lite preset does.
        for m in self.modules():
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def _make_layer(self, block: type[BasicBlock] | type[Bottleneck], planes: int, blocks: int, stride: int
                    ) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._cin != planes * block.expansion:
            downsample = nn.Sequential(_conv1x1(self._cin, planes * block.expansion, stride),
                                       make_norm(self.norm, planes * block.expansion))
        layers = [block(self._cin, planes, stride, downsample, self.norm)]
        self._cin = planes * block.expansion
        layers += [block(self._cin, planes, norm=self.norm) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward_stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """``x (N, Cin, H, W)`` -> the outputs of every built stage: C2 (H/4), C3 (H/8), C4 (H/16), C5 (H/32)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
            outs.append(x)
        return outs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Global-average-pooled last stage ``(N, C_last)`` (then ``fc`` if built)."""
        pooled = self.forward_stages(x)[-1].mean(dim=(-2, -1))
        return self.fc(pooled) if self.fc is not None else pooled


def load_torchvision_resnet(model: ResNet, path: str | Path) -> list[str]:
    """Load a torchvision ResNet ``state_dict`` file (e.g. ImageNet weights saved offline) into ``model``.

    Keys of stages the model does not build (``layer4``, ``fc``) are skipped; every key the model has must be in the
    file with the same shape. Returns the skipped keys. Nothing is downloaded.
    """
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"ResNet weights not found: {p}")
    state = torch.load(p, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise BadInputError(f"{p}: expected a state dict, got {type(state).__name__}")
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    if missing:
        raise BadInputError(f"{p}: missing {len(missing)} keys the model needs, e.g. {missing[:3]}")
    wrong = [(k, tuple(state[k].shape), tuple(v.shape)) for k, v in own.items() if state[k].shape != v.shape]
    if wrong:
        k, got, want = wrong[0]
        raise BadInputError(f"{p}: {len(wrong)} tensors have the wrong shape, e.g. {k}: file {got}, model {want} "
                            "(ImageNet weights need width=64)")
    model.load_state_dict({k: state[k] for k in own})
    return sorted(k for k in state if k not in own)


def upsample_centres(x: torch.Tensor, size: Sequence[int], factor: int) -> torch.Tensor:
    """Bilinearly resample a stride-``s·factor`` map onto a stride-``s`` grid so that feature centres line up.

    In these ResNets an output cell ``j`` at stride ``s`` is centred on input pixel ``s·j`` (symmetric padding), so
    the fine cell ``j`` must read the coarse map at ``j / factor`` exactly; ``F.interpolate`` with either
    ``align_corners`` setting is off by a fraction of a cell. Cells past the coarse map's last centre clamp to it.
    ``x (N, C, h, w)`` -> ``(N, C, *size)``.
    """
    n, _, h, w = x.shape
    H, W = int(size[0]), int(size[1])
    ys = torch.arange(H, dtype=x.dtype, device=x.device) / factor
    xs = torch.arange(W, dtype=x.dtype, device=x.device) / factor
    gy = ys / max(h - 1, 1) * 2 - 1
    gx = xs / max(w - 1, 1) * 2 - 1
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)  # H, W, 2 as (x, y)
    return F.grid_sample(x, grid.expand(n, H, W, 2), mode="bilinear", padding_mode="border", align_corners=True)


class ImageEncoder(nn.Module):
    """ResNet trunk up to C4, the paper's neck, and a 1x1 projection.

    ``images (N, 3, H, W)`` float in [0, 1] -> ``(F_rgb (N, C_rgb, H/8, W/8), F (N, C, H/8, W/8))``: C4 is resampled
    onto C3's grid (:func:`upsample_centres`), concatenated with C3, passed through two 3x3 conv + InstanceNorm + ReLU
    layers (``F_rgb``, used by the CLIP loss), then projected to ``C`` by a 1x1 conv (lifted into the volume).
    """

    # ImageNet statistics, applied inside the model so every caller feeds plain [0, 1] RGB.
    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, depth: int, width: int, c_rgb: int, c_out: int, norm: str = "batch") -> None:
        super().__init__()
        self.backbone = ResNet(depth=depth, width=width, num_stages=3, norm=norm)
        c3, c4 = self.backbone.stage_channels[1], self.backbone.stage_channels[2]
        self.neck = nn.Sequential(
            nn.Conv2d(c3 + c4, c_rgb, 3, padding=1, bias=False), nn.InstanceNorm2d(c_rgb, affine=True), nn.ReLU(True),
            nn.Conv2d(c_rgb, c_rgb, 3, padding=1, bias=False), nn.InstanceNorm2d(c_rgb, affine=True), nn.ReLU(True),
        )
        self.proj = nn.Conv2d(c_rgb, c_out, 1)
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)
        self.stride = 8

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ShapeError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
        if images.shape[-2] % 16 or images.shape[-1] % 16:
            raise ShapeError(f"image height and width must be multiples of 16, got {tuple(images.shape[-2:])}")
        x = (images - self.mean) / self.std
        _, c3, c4 = self.backbone.forward_stages(x)
        c4_up = upsample_centres(c4, c3.shape[-2:], factor=2)
        f_rgb = self.neck(torch.cat([c3, c4_up], dim=1))  # N, C_rgb, H/8, W/8
        return f_rgb, self.proj(f_rgb)  # N, C, H/8, W/8
