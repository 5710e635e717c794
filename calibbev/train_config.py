"""The training configuration a checkpoint carries: :class:`TrainConfig` (model config, data, protocol, both stages'
schedules) and its named presets.

It lives below :mod:`calibbev.train` so that inference (:mod:`calibbev.model.checkpoint`, the engine, evaluation) can
read a checkpoint's config without importing the trainer.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, field_validator

from calibbev.config_model import ConfigModel
from calibbev.data.perturb import PROTOCOL_NAMES
from calibbev.data.specs import SyntheticOptions, parse_data_spec
from calibbev.errors import BadInputError
from calibbev.model.config import ModelConfig, get_config


class StageConfig(ConfigModel):
    steps: int = 2000  # optimiser steps of this stage
    lr: float = 5e-4  # Adam learning rate
    lr_halve_every: int = 1000  # the learning rate halves every this many steps
    warmup_steps: int = 200  # linear learning-rate warm-up from lr / warmup_steps
    weight_decay: float = 0.0  # Adam weight decay


class TrainConfig(ConfigModel):
    preset: str = "lite"  # name of the training preset (TRAIN_PRESETS) this config started from
    model: ModelConfig = Field(default_factory=ModelConfig)  # the network
    data: str = "synthetic"  # data spec (calibbev.data.specs): synthetic[:RIG], kitti:ROOT, nuscenes:ROOT, mcap:LOG
    val_data: str | None = None  # default: the same spec, held-out split
    # real sets with a calibration (data specs, e.g. kitti_raw:DRIVE) mixed into the training draws, each frame a
    # labelled sample for any perturbation of its calibration (calibbev.data.mixture); hold real sets out by set
    real_data: list[str] = Field(default_factory=list)
    real_share: float = Field(0.25, gt=0.0, lt=1.0)  # share of the training draws taken from real_data
    protocol: str = "mix"  # planar360 | sixdof | drift | mix
    batch_size: int = 4  # per process
    implicit: StageConfig = Field(default_factory=StageConfig)  # stage 1 (implicit alignment + CLIP) schedule
    explicit: StageConfig = Field(  # stage 2 (explicit alignment) schedule
        default_factory=lambda: StageConfig(steps=1000, lr=1e-4, lr_halve_every=500))
    clip_weight: float = 0.5  # α of the CLIP loss (0 disables it: the ablation's "implicit only")
    camera_dropout: float = 0.3  # share of training samples that keep only a random subset (1..NC-1) of cameras
    curriculum_steps: int = 0  # with protocol "mix": the first N steps of stage 1 draw only sixdof and drift
    grad_clip: float = 10.0  # max gradient norm
    seed: int = 0  # seed of initialisation, perturbations and sample order
    crop: str | None = None  # crop preset (kitti, nuscenes, synthetic); default from the data kind
    num_workers: int = 0  # DataLoader worker processes per training process
    ckpt_every: int = 250  # steps between checkpoints
    val_every: int = 250  # steps between validations
    val_frames: int = 48  # held-out frames per validation
    log_every: int = 10  # steps between metrics.jsonl lines
    synthetic: SyntheticOptions = Field(default_factory=SyntheticOptions)  # rendering of the synthetic source

    @field_validator("protocol")
    @classmethod
    def _known_protocol(cls, v: str) -> str:
        if v not in PROTOCOL_NAMES:
            raise ValueError(f"unknown protocol {v!r}; expected one of {', '.join(PROTOCOL_NAMES)}")
        return v

    @field_validator("data", "val_data")
    @classmethod
    def _parsable_data(cls, v: str | None) -> str | None:
        if v is not None:
            parse_data_spec(v)  # a BadInputError (a ValueError) names the accepted forms
        return v

    @field_validator("real_data")
    @classmethod
    def _parsable_real(cls, v: list[str]) -> list[str]:
        for spec in v:
            if parse_data_spec(spec).kind == "synthetic":
                raise ValueError(f"{spec!r} is the simulator; real_data takes real sets with a calibration")
        return v


# Fields that may change between a run and its resume: bookkeeping, plus the stage lengths (the learning-rate
# schedule is a function of the step alone, so lengthening or cutting a stage leaves the steps already run valid).
RESUME_SAFE = {"num_workers", "ckpt_every", "val_every", "log_every", "val_frames", "synthetic.workers",
               "synthetic.cache_dir", "implicit.steps", "explicit.steps"}

TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    # The paper's schedule: batch 8, Adam 1e-4 halved every 51k, 260k stage-1 and 120k stage-2 iterations.
    "paper": {"batch_size": 8, "implicit": {"steps": 260_000, "lr": 1e-4, "lr_halve_every": 51_000},
              "explicit": {"steps": 120_000, "lr": 1e-5, "lr_halve_every": 51_000}, "ckpt_every": 5000,
              "val_every": 5000, "val_frames": 500},
    # Sized for two CPU cores (a few hours); see docs/MODEL_CARD.md for the run that made the shipped weights.
    "lite": {"batch_size": 4, "curriculum_steps": 1500,
             "implicit": {"steps": 6000, "lr": 5e-4, "lr_halve_every": 2000},
             "explicit": {"steps": 2000, "lr": 1e-4, "lr_halve_every": 1000}},
}


#: Overrides (dotted keys) for a network small enough to train and evaluate a step in seconds: the tests' models and
#: the GPU burst's import trace (bench/gpu_burst.py). Far too small to learn anything.
TINY_MODEL_OVERRIDES: dict[str, Any] = {
    "model.channels": 8, "model.image_size": [64, 128], "model.image.width": 8, "model.image.c_rgb": 16,
    "model.points.num_points": 256, "model.points.centroids": [32, 8], "model.points.widths": [8, 16, 32],
    "model.points.global_width": 32, "model.points.c_pts": 16, "model.points.k": 8,
    "model.volume.size": [32, 2, 32], "model.bev.fusion_channels": 16, "model.bev.decoder_width": 8,
    "model.bev.head_hidden": 32,
}

def get_train_config(preset: str = "lite", overrides: dict[str, Any] | None = None) -> TrainConfig:
    """A new :class:`TrainConfig`: the model preset and schedule of ``preset``, then ``overrides`` (validated)."""
    if preset not in TRAIN_PRESETS:
        raise BadInputError(f"unknown training preset {preset!r}; expected one of {', '.join(TRAIN_PRESETS)}")
    cfg = TrainConfig(preset=preset, model=get_config(preset)).with_overrides(TRAIN_PRESETS[preset])
    # dotted ("model.points.k", "implicit.steps") or nested keys, as --set and --config give them
    return cfg.with_overrides(overrides or {})


def flat_config(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a nested :meth:`ConfigModel.to_dict` output: ``{"implicit": {"steps": 3}}`` ->
    ``{"implicit.steps": 3}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_config(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: dict[str, Any], b: dict[str, Any], ignore: set[str] = RESUME_SAFE) -> list[str]:
    """Sorted dotted keys whose values differ between two :meth:`ConfigModel.to_dict` outputs (less ``ignore``)."""
    fa, fb = flat_config(a), flat_config(b)
    return sorted(k for k in set(fa) | set(fb) if k not in ignore and fa.get(k) != fb.get(k))
