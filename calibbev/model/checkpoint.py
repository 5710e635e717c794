"""Checkpoint I/O: the one place that reads and writes CalibBEV checkpoints.

A checkpoint is a ``torch.save`` dict with ``format``/``version``, the :class:`~calibbev.train_config.TrainConfig` it
was trained with (``config``), the stage and step, the model state and, for a resumable training checkpoint, the
optimiser, scheduler, RNG and data position. :func:`export_weights` writes the inference-only form the package ships.
Inference (the engine, evaluation) and training both read checkpoints through this module.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path
from typing import Any

import torch

from calibbev import __version__
from calibbev.errors import BadInputError, NotFoundError
from calibbev.model.calibbev import CalibBEV
from calibbev.train_config import TrainConfig

CHECKPOINT_FORMAT = "calibbev-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: Path, *, cfg: TrainConfig, model: CalibBEV, stage: str, step: int, done: bool,
                    optimizer: torch.optim.Optimizer | None, scheduler: Any, position: int,
                    metrics: dict[str, Any] | None = None, elapsed_s: float = 0.0) -> None:
    """Write atomically (a resumable checkpoint; :func:`export_weights` makes the shipped inference form)."""
    state = model.state_dict()
    blob = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "calibbev_version": __version__,
        "config": cfg.to_dict(), "stage": stage, "step": step, "stage_done": done, "model": state,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "position": position, "metrics": metrics or {}, "elapsed_s": elapsed_s,
        "rng": {"torch": torch.get_rng_state()},
    }
    _atomic_save(blob, Path(path))


def _atomic_save(blob: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def export_weights(src: str | Path, dst: str | Path, half: bool = True) -> dict[str, Any]:
    """Write the inference-only form of a training checkpoint: no optimiser, scheduler or RNG state, float tensors
    as float16 when ``half`` (about a quarter of a resumable checkpoint). The model config, stage, step and the
    last validation metrics stay, so the engine knows what it loads. Returns a summary of what was written."""
    blob = load_checkpoint(src)
    state = blob["model"]
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    out = {**blob, "model": state, "optimizer": None, "scheduler": None, "rng": None, "position": 0}
    dst = Path(dst)
    _atomic_save(out, dst)
    return {"path": str(dst), "bytes": dst.stat().st_size, "stage": blob["stage"], "step": blob["step"],
            "stage_done": blob["stage_done"], "half": half,
            "parameters": sum(v.numel() for v in state.values() if v.is_floating_point())}


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"checkpoint not found: {p}")
    try:
        # weights_only: a checkpoint is plain data (tensors, numbers, strings); nothing in it may run code on load
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # weights-only refusal: name the object, not torch's advice to disable it
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f" ({found.group(1)})" if found else ""
        raise BadInputError(f"{p}: not a readable checkpoint: it holds Python objects{what} that a weights-only load "
                            "refuses; CalibBEV checkpoints hold only tensors, numbers and strings, so this one was "
                            "written by other code (or tampered with) and is not loaded") from None
    except Exception as exc:  # a truncated or foreign file: torch raises many kinds
        raise BadInputError(f"{p}: not a readable checkpoint: {exc}") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise BadInputError(f"{p}: not a calibbev checkpoint")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise BadInputError(f"{p}: checkpoint version {blob.get('version')} is not supported")
    return blob


def config_from_checkpoint(blob: dict[str, Any]) -> TrainConfig:
    """The checkpoint's :class:`TrainConfig`: its stored fields over the defaults, field by field (a checkpoint from
    before a field existed keeps that field's default, nested configs included). Unknown fields are errors."""
    config = blob.get("config")
    if not isinstance(config, dict):
        raise BadInputError("the checkpoint carries no training config")
    return TrainConfig().with_overrides(config)


def model_from_checkpoint(blob: dict[str, Any], device: str | torch.device = "cpu") -> CalibBEV:
    cfg = config_from_checkpoint(blob)
    model = CalibBEV(cfg.model)
    state = {k: v.float() if v.is_floating_point() else v for k, v in blob["model"].items()}
    model.load_state_dict(state)
    return model.to(device).eval()
