"""Typed model configuration with two presets, ``paper`` and ``lite``.

Presets are data (:data:`PRESETS`); a user overrides any field with dotted keys
(``get_config("lite", {"points.num_points": 8192})``), from the command line (``--set points.num_points=8192``) or a
JSON/YAML file. Every config here is a :class:`~calibbev.config_model.ConfigModel`: construction and assignment are
validated, :meth:`~calibbev.config_model.ConfigModel.with_overrides` applies dotted keys, and checkpoints store
:meth:`~calibbev.config_model.ConfigModel.to_dict` and are rebuilt with
:meth:`~calibbev.config_model.ConfigModel.from_dict`.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from calibbev.config_model import ConfigModel
from calibbev.errors import BadInputError


class ImageEncoderConfig(ConfigModel):
    depth: int = 18  # ResNet depth: 18, 34 or 50
    width: int = 32  # stem / layer1 channels (torchvision: 64; only 64 can load ImageNet weights)
    c_rgb: int = 64  # channels of F_rgb, the neck output used by the CLIP loss
    pretrained: str | None = None  # optional local torchvision state-dict file (never downloaded)
    norm: str = "batch"  # "batch" (torchvision, ImageNet-loadable) or "group"


class PointEncoderConfig(ConfigModel):
    num_points: int = 4096  # points sampled from each sweep
    centroids: tuple[int, ...] = (512, 128)  # set-abstraction levels (then one global level)
    k: int = 16  # neighbours for grouping and for vector self-attention
    widths: tuple[int, ...] = (32, 64, 128)  # per-point embedding, then one width per SA level
    global_width: int = 256  # the global feature
    c_pts: int = 64  # channels of F_pts (per point, after feature propagation)
    chunk: int = 2048  # query rows per distance-matrix block (bounds kNN memory)


class VolumeConfig(ConfigModel):
    size: tuple[int, int, int] = (100, 4, 100)  # voxels along volume x (right), y (down), z (forward)
    half_extent_m: tuple[float, float, float] = (25.0, 5.0, 25.0)  # volume spans ±this around its origin
    occupancy_channel: bool = True  # add log(1 + points per voxel) to the LiDAR volume (a geometric channel)


class BEVConfig(ConfigModel):
    fusion_channels: int = 64  # output of the 3x3 fusion conv over concatenated BEVs
    decoder_depth: int = 18  # ResNet depth of the alignment decoders
    decoder_width: int = 32  # stem width of the decoders (torchvision ResNet-18: 64)
    head_hidden: int = 128  # hidden width of the 2-layer translation / rotation MLPs
    translation_scale: float = 1.0  # metres per unit of translation-head output
    decoder_norm: str = "batch"  # "batch" (the paper's ResNet-18) or "group" (batch-size independent)


class ModelConfig(ConfigModel):
    preset: str = "lite"  # name of the preset this config started from
    channels: int = 32  # C: common feature width of both modalities in the volume
    image_size: tuple[int, int] = (160, 320)  # network input H, W (after preprocessing)
    default_cameras: int = 6  # cameras per frame the preset is sized for (model-info, benchmarks)
    image: ImageEncoderConfig = Field(default_factory=ImageEncoderConfig)  # the ResNet image encoder
    points: PointEncoderConfig = Field(default_factory=PointEncoderConfig)  # the point-cloud encoder
    volume: VolumeConfig = Field(default_factory=VolumeConfig)  # the shared voxel volume
    bev: BEVConfig = Field(default_factory=BEVConfig)  # BEV fusion, decoders and heads
    clip_temperature: float = 0.07  # initial CLIP temperature; γ = log(1 / T) is learned
    clip_max_pairs: int = 256  # pixel-point pairs per camera in the CLIP loss (random subset)


PRESETS: dict[str, ModelConfig] = {
    "lite": ModelConfig(),
    "paper": ModelConfig(
        preset="paper",
        channels=128,
        image_size=(160, 512),  # KITTI (the paper's main table); nuScenes uses (160, 320)
        default_cameras=1,
        image=ImageEncoderConfig(depth=50, width=64, c_rgb=256),
        points=PointEncoderConfig(num_points=40960, centroids=(1024, 256), k=16, widths=(64, 128, 256),
                                  global_width=512, c_pts=128, chunk=1024),
        volume=VolumeConfig(size=(200, 8, 200), half_extent_m=(25.0, 5.0, 25.0)),
        bev=BEVConfig(fusion_channels=128, decoder_depth=18, decoder_width=64, head_hidden=256),
    ),
}


def get_config(preset: str = "lite", overrides: dict[str, Any] | None = None) -> ModelConfig:
    """A new :class:`ModelConfig`: preset ``preset`` with dotted ``overrides`` (never the shared preset object)."""
    if preset not in PRESETS:
        raise BadInputError(f"unknown model preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset].with_overrides(overrides or {})
