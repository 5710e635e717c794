"""Inference: the network loaded once, and the one batched pass that the engine, ``calibbev evaluate``, the model card
and the benchmarks all use.

:func:`load_model` reads a checkpoint (:mod:`calibbev.model.checkpoint`), folds BatchNorm into the convolutions and
puts the weights in channels-last layout (:mod:`calibbev.model.optimize`), compiles the CPU point loops, and resolves
the arithmetic (``auto`` -> bf16 autocast where the device has native bf16 units). :func:`run_network` runs samples
through it in batches: the coarse estimate, the explicit refinement (``iterations`` steps), optionally each step's
estimate, each camera's own estimate for chosen samples (:meth:`CalibBEV.per_camera`, reusing the fused pass's
encodings) and their feature maps. Numbers published from :mod:`calibbev.evaluate` therefore come from the code
production runs.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from calibbev import __version__
from calibbev.data.frame import Frame
from calibbev.data.perturb import Protocol, trained_range
from calibbev.data.preprocess import PreprocessedFrame, crop_for_image, preprocess_frame
from calibbev.engine.options import InferenceSettings
from calibbev.errors import BadInputError, CancelledError
from calibbev.model.calibbev import CalibBEV
from calibbev.model.inputs import ModelSample, collate, delta_to_rig, make_sample
from calibbev.model.optimize import fast_bf16, optimize_for_inference
from calibbev.results import ModelInfo
from calibbev.rig import Rig
from calibbev.util import sha256_file

Progress = Callable[[str, float], None]
ShouldCancel = Callable[[], bool]
MovePoints = Callable[[Frame, np.ndarray], "np.ndarray | None"]  # (frame, sweep row indices) -> moved points or None


def resolve_precision(precision: str, device: torch.device) -> Literal["fp32", "bf16"]:
    """``auto`` -> ``bf16`` on devices with native bf16 units, ``fp32`` elsewhere; ``bf16`` is refused where the
    device has no bf16 support at all."""
    if precision == "auto":
        return "bf16" if fast_bf16(device) else "fp32"
    if precision == "fp32":
        return "fp32"
    if precision == "bf16":
        if device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise BadInputError(f"precision bf16: {device} has no bfloat16 support; use fp32")
        return "bf16"
    raise BadInputError(f"precision must be auto, fp32 or bf16, got {precision!r}")


@dataclass
class LoadedModel:
    """A network loaded once (a service worker holds one) with what results report about it and how it runs."""

    model: CalibBEV
    info: ModelInfo
    card: dict[str, Any] = field(default_factory=dict)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    precision: Literal["fp32", "bf16"] = "fp32"  # resolved from InferenceSettings.precision
    batch_size: int = 4
    crop: str | None = None  # crop preset the checkpoint was trained with (None: derived from the image size)
    explicit_trained: bool = True  # False for a stage-1 checkpoint: its explicit branch is not used
    # the perturbation half-ranges the checkpoint was trained on (its protocol); a correction beyond them is not used
    # by the engine (None: unknown, e.g. a model being trained; nothing is rejected)
    trained: Protocol | None = None

    @classmethod
    def wrap(cls, model: CalibBEV, *, device: str | torch.device = "cpu", precision: str = "fp32",
             batch_size: int = 4, explicit_trained: bool = True) -> LoadedModel:
        """A network held elsewhere (a model being trained, validated between steps) in the same batched path,
        without the inference rewrites: it must stay trainable."""
        dev = torch.device(device)
        info = ModelInfo(id="in-memory", preset=model.cfg.preset, version=__version__, checkpoint_sha256="")
        return cls(model=model, info=info, device=dev, precision=resolve_precision(precision, dev),
                   batch_size=batch_size, explicit_trained=explicit_trained)

    def with_runtime(self, *, precision: str | None = None, batch_size: int | None = None) -> LoadedModel:
        """The same network (shared, not copied) run with another arithmetic or batch size."""
        p = resolve_precision(precision, self.device) if precision is not None else self.precision
        return dataclasses.replace(self, precision=p, batch_size=batch_size or self.batch_size,
                                   info=self.info.model_copy(update={"precision": p}))

    @property
    def image_size(self) -> tuple[int, int]:
        H, W = self.model.cfg.image_size
        return int(H), int(W)

    @property
    def num_points(self) -> int:
        return int(self.model.cfg.points.num_points)

    def crop_spec(self, width: int, height: int) -> Any:
        """The crop of the checkpoint's data kind when it fits an image of this size, else one derived from it."""
        return crop_for_image(self.crop, self.image_size, width, height)


def load_model(checkpoint: str | Path | None = None, runtime: InferenceSettings | None = None) -> LoadedModel:
    """Load a checkpoint (default: the shipped ``calibbev/weights`` one) for inference on ``runtime.device``."""
    from calibbev.data.specs import parse_data_spec
    from calibbev.model.checkpoint import config_from_checkpoint, load_checkpoint, model_from_checkpoint
    from calibbev.weights import default_checkpoint

    rt = runtime or InferenceSettings()
    path = Path(checkpoint) if checkpoint else default_checkpoint()
    blob = load_checkpoint(path)
    dev = torch.device(rt.device)
    precision = resolve_precision(rt.precision, dev)
    # BatchNorm folded into the convolutions and channels-last weights: the same function, less work per frame
    model = optimize_for_inference(model_from_checkpoint(blob, dev))
    if dev.type == "cpu":  # compile the CPU point-sampling and neighbour-search loops now, not in the first job (~2 s)
        from calibbev.model.point_encoder import farthest_point_sample, knn

        farthest_point_sample(torch.zeros(1, 4, 3), 2)
        knn(torch.zeros(1, 2, 3), torch.zeros(1, 4, 3), 2)
    cfg = config_from_checkpoint(blob)
    sha = sha256_file(path)
    card_path = path.with_suffix(".json")
    card = json.loads(card_path.read_text()) if card_path.is_file() else dict(blob.get("metrics") or {})
    crop = cfg.crop or parse_data_spec(cfg.data).kind
    info = ModelInfo(id=sha[:12], preset=cfg.preset, version=__version__, checkpoint_sha256=sha, precision=precision)
    return LoadedModel(model=model, info=info, card=card, device=dev, precision=precision,
                       batch_size=rt.batch_size, crop=crop, explicit_trained=blob["stage"] == "explicit",
                       trained=trained_range(cfg.protocol))


# ----------------------------------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class FrameInput:
    """A selected frame, preprocessed for the network, and its model sample (initial guess = the rig's prior)."""

    frame: Frame
    pf: PreprocessedFrame
    sample: ModelSample


def prepare(lm: LoadedModel, rig: Rig, frames: Sequence[Frame], lidar_id: str, seed: int,
            move: MovePoints | None = None) -> list[FrameInput]:
    """Centre-crop every image to the network's input, sample ``lm.num_points`` points (seeded per frame index).

    ``move(frame, indices)`` gives the sampled points (rows ``indices (n,)`` of the sweep of ``lidar_id``) where the
    network should see them, ``(n, 4)``, or None to keep them as measured
    (:func:`calibbev.engine.motion.sweep_at_cameras`); only the sampled points are moved."""
    out = []
    for f in frames:
        if lidar_id not in f.clouds:
            continue
        specs = {}
        for cid in f.images:
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            specs[cid] = lm.crop_spec(intr.width, intr.height)
        pf = preprocess_frame(f, rig, specs, lm.num_points, mode="center", rng=seed + f.index, lidar_ids=[lidar_id])
        if move is not None and (moved := move(f, pf.point_indices[lidar_id])) is not None:
            pf.points[lidar_id] = np.asarray(moved, np.float32)
        out.append(FrameInput(f, pf, make_sample(pf, lidar_id)))
    return out


# ----------------------------------------------------------------------------------------------------------------------
# The batched pass
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class NetworkEstimates:
    """What :func:`run_network` computed, ``rig_T_lidar`` float64 per sample."""

    coarse: np.ndarray  # N, 4, 4 implicit (coarse) estimate, all cameras fused
    final: np.ndarray  # N, 4, 4 after the explicit refinement (= coarse for a stage-1 model or iterations=0)
    history: np.ndarray | None = None  # S+1, N, 4, 4 after 0 (coarse) .. S explicit steps, when asked
    features: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)  # sample -> (f_rgb, f_pts)
    per_camera: dict[int, np.ndarray] = field(default_factory=dict)  # sample -> NC, 4, 4 per camera alone
    per_camera_s: float = 0.0  # time spent in the per-camera passes (reported apart from the fused pass)


def run_network(lm: LoadedModel, samples: Sequence[ModelSample], *, iterations: int = 1,
                diagnose: set[int] | None = None, per_camera: bool = False, history: bool = False,
                tol_deg: float = 0.01, tol_m: float = 0.001, should_cancel: ShouldCancel | None = None,
                progress: Progress | None = None, stage: str = "inference") -> NetworkEstimates:
    """Estimates for ``samples`` (initial guess = each sample's ``rig_T_lidar_init``), ``lm.batch_size`` at a time,
    under ``lm.precision``.

    ``iterations`` explicit refinement steps follow the coarse estimate (0, or a stage-1 checkpoint: coarse only); a
    batch whose update falls below ``tol_deg`` / ``tol_m`` stops early (``history`` then repeats its last estimate).
    For sample indices in ``diagnose``, the (f_rgb, f_pts) features are kept and, with ``per_camera``, each camera's
    own estimate is computed too. ``should_cancel`` is checked between batches (:class:`CancelledError`).
    """
    model = lm.model
    n = len(samples)
    steps = iterations if lm.explicit_trained else 0
    diag = diagnose or set()
    autocast = torch.autocast(device_type=lm.device.type, dtype=torch.bfloat16, enabled=lm.precision == "bf16")
    # The diagnostic samples go first, in batches of their own: their per-camera passes then run at the full batch
    # size (a batch of 1 costs almost twice as much per frame on a CPU as a batch of 4).
    order = sorted(diag & set(range(n))) + [i for i in range(n) if i not in diag]
    coarse: dict[int, np.ndarray] = {}
    final: dict[int, np.ndarray] = {}
    hist: dict[int, list[np.ndarray]] = {}
    res = NetworkEstimates(coarse=np.zeros((0, 4, 4)), final=np.zeros((0, 4, 4)))
    was_training = model.training
    model.eval()
    done = 0
    try:
        with torch.inference_mode(), autocast:
            for k in range(0, len(order), max(1, lm.batch_size)):
                if should_cancel is not None and should_cancel():
                    raise CancelledError(f"calibration cancelled during {stage}")
                idx = order[k:k + lm.batch_size]
                chunk = [samples[i] for i in idx]
                init = np.stack([s.rig_T_lidar_init for s in chunk])
                batch, _ = collate(chunk, lm.device)
                out = model(batch, run_explicit=False)
                deltas = [out.delta_coarse]
                if steps:
                    deltas = model.refine(batch, steps, tol_deg=tol_deg, tol_m=tol_m, out=out)[1]
                rig_c = delta_to_rig(deltas[0], batch.vol_T_rig) @ init
                rig_f = delta_to_rig(deltas[-1], batch.vol_T_rig) @ init
                rig_h = [delta_to_rig(d, batch.vol_T_rig) @ init for d in deltas] if history else []
                for j, i in enumerate(idx):
                    coarse[i], final[i] = rig_c[j], rig_f[j]
                    if history:
                        hist[i] = [h[j] for h in rig_h]
                rows = [j for j, i in enumerate(idx) if i in diag]
                for j in rows:
                    res.features[idx[j]] = (out.f_rgb[j].cpu(), out.f_pts[j].cpu())
                if rows and per_camera:
                    t = time.perf_counter()
                    d_cam = delta_to_rig(model.per_camera(batch, out, steps, rows=rows),
                                         batch.vol_T_rig[rows])
                    for r, j in enumerate(rows):
                        res.per_camera[idx[j]] = d_cam[r] @ init[j]
                    res.per_camera_s += time.perf_counter() - t
                    if progress is not None:
                        progress("per_camera", len(res.per_camera) / max(len(diag), 1))
                done += len(idx)
                if progress is not None:
                    progress(stage, min(1.0, done / max(n, 1)))
    finally:
        model.train(was_training)
    if n:
        res.coarse = np.stack([coarse[i] for i in range(n)])
        res.final = np.stack([final[i] for i in range(n)])
        if history:
            m = steps + 1
            res.history = np.stack([[(hist[i] + [hist[i][-1]] * m)[s] for i in range(n)] for s in range(m)])
    return res
