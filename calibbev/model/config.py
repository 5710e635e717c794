"""Typed model configuration with two presets, ``paper`` and ``lite``.

Presets are data (:data:`PRESETS`); a user overrides any field with dotted keys
(``get_config("lite", {"points.num_points": 8192})``), from the command line (``--set points.num_points=8192``) or a
JSON/YAML file. Checkpoints store :func:`config_to_dict` and are rebuilt with :func:`config_from_dict`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibbev.errors import BadInputError


@dataclass
class ImageEncoderConfig:
    depth: int = 18  # ResNet depth: 18, 34 or 50
    width: int = 32  # stem / layer1 channels (torchvision: 64; only 64 can load ImageNet weights)
    c_rgb: int = 64  # channels of F_rgb, the neck output used by the CLIP loss
    pretrained: str | None = None  # optional local torchvision state-dict file (never downloaded)
    norm: str = "batch"  # "batch" (torchvision, ImageNet-loadable) or "group"


@dataclass
class PointEncoderConfig:
    num_points: int = 4096  # points sampled from each sweep
    centroids: tuple[int, ...] = (512, 128)  # set-abstraction levels (then one global level)
    k: int = 16  # neighbours for grouping and for vector self-attention
    widths: tuple[int, ...] = (32, 64, 128)  # per-point embedding, then one width per SA level
    global_width: int = 256  # the global feature
    c_pts: int = 64  # channels of F_pts (per point, after feature propagation)
    chunk: int = 2048  # query rows per distance-matrix block (bounds kNN memory)


@dataclass
class VolumeConfig:
    size: tuple[int, int, int] = (100, 4, 100)  # voxels along volume x (right), y (down), z (forward)
    half_extent_m: tuple[float, float, float] = (25.0, 5.0, 25.0)  # volume spans ±this around its origin
    occupancy_channel: bool = True  # add log(1 + points per voxel) to the LiDAR volume (a geometric channel)


@dataclass
class BEVConfig:
    fusion_channels: int = 64  # output of the 3x3 fusion conv over concatenated BEVs
    decoder_depth: int = 18  # ResNet depth of the alignment decoders
    decoder_width: int = 32  # stem width of the decoders (torchvision ResNet-18: 64)
    head_hidden: int = 128  # hidden width of the 2-layer translation / rotation MLPs
    translation_scale: float = 1.0  # metres per unit of translation-head output
    decoder_norm: str = "batch"  # "batch" (the paper's ResNet-18) or "group" (batch-size independent)


@dataclass
class ModelConfig:
    preset: str = "lite"
    channels: int = 32  # C: common feature width of both modalities in the volume
    image_size: tuple[int, int] = (160, 320)  # network input H, W (after preprocessing)
    default_cameras: int = 6  # cameras per frame the preset is sized for (model-info, benchmarks)
    image: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    points: PointEncoderConfig = field(default_factory=PointEncoderConfig)
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)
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
    if preset not in PRESETS:
        raise BadInputError(f"unknown model preset {preset!r}; expected one of {', '.join(PRESETS)}")
    cfg = copy.deepcopy(PRESETS[preset])
    return apply_overrides(cfg, overrides or {})


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if isinstance(value, str) and tp is not str:
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            if tp in (int, float, bool):
                raise BadInputError(f"{key}: cannot parse {value!r} as {tp.__name__}") from None
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise BadInputError(f"{key}: expected a list, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_coerce(v, elem, key) for v in value)
    if tp is bool:
        if not isinstance(value, bool):
            raise BadInputError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadInputError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInputError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str and not isinstance(value, str):
        raise BadInputError(f"{key}: expected a string, got {value!r}")
    return value


def apply_overrides(cfg: Any, overrides: dict[str, Any]) -> Any:
    """Set dotted fields (``"points.k": 8``) on a (nested) config dataclass in place, with type checks; returns it."""
    for key, value in overrides.items():
        obj = cfg
        parts = key.split(".")
        for part in parts[:-1]:
            if not dataclasses.is_dataclass(obj) or not hasattr(obj, part):
                raise BadInputError(f"unknown config field {key!r}")
            obj = getattr(obj, part)
        name = parts[-1]
        fields = {f.name: f for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
        if name not in fields:
            raise BadInputError(f"unknown config field {key!r}")
        hints = typing.get_type_hints(type(obj))
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise BadInputError(f"{key}: expected a mapping of fields")
            apply_overrides(getattr(obj, name), {k: v for k, v in value.items()})
        else:
            setattr(obj, name, _coerce(value, tp, key))
    return cfg


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a config dataclass of type ``cls`` from :func:`config_to_dict` output (unknown keys are errors)."""
    return apply_overrides(cls(), dict(data))


def parse_set_args(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=3", "c=[1,2]"]`` -> ``{"a.b": "3", "c": "[1,2]"}`` (values are coerced by :func:`apply_overrides`)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise BadInputError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def load_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON or YAML file of (nested or dotted) overrides."""
    p = Path(path)
    if not p.is_file():
        raise BadInputError(f"config file not found: {p}")
    text = p.read_text()
    if p.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise BadInputError(f"{p}: expected a mapping at the top level")
    return data
