"""Training: both stages (docs/METHOD.md, "8. Stages and parameter groups") with one trainer and named parameter groups.

``calibbev train --preset lite --data synthetic --protocol mix --out runs/lite`` trains the implicit stage, then the
explicit stage initialised from it (``--stage both``, the default). A stage is data (:class:`StageConfig`: which
parameter groups train, learning rate, schedule, steps). Single process on CPU or one GPU, or several through
``torchrun`` (DistributedDataParallel; gloo on CPU, nccl on CUDA). Checkpoints every ``ckpt_every`` steps carry the
config, model, optimiser, schedule, RNG states and data position; ``--resume`` continues bit-identically on CPU and
refuses a run directory made with a different config.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calibbev.data.mixture import MixedFrames
from calibbev.data.perturb import PROTOCOLS
from calibbev.data.specs import FrameDataset, open_frames
from calibbev.errors import BadInputError, ConfigMismatchError
from calibbev.model.calibbev import STAGES, CalibBEV
from calibbev.model.checkpoint import config_from_checkpoint, load_checkpoint, save_checkpoint
from calibbev.model.inputs import ModelSample, collate
from calibbev.model.losses import LossWeights, calibbev_losses
from calibbev.samples import build_sample, sample_rng
from calibbev.train_config import StageConfig, TrainConfig, config_differences, flat_config

# ----------------------------------------------------------------------------------------------------------------------
# Samples
# ----------------------------------------------------------------------------------------------------------------------


class TrainingSamples(torch.utils.data.Dataset):
    """Map-style dataset over ``(epoch, index)`` keys: a random crop and a fresh perturbation every draw."""

    def __init__(self, frames: FrameDataset, cfg: TrainConfig, stage: str = "implicit", world: int = 1) -> None:
        self.frames = frames
        self.cfg = cfg
        self.stage = stage
        self.world = world

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, key: tuple[int, int, int]) -> ModelSample:
        epoch, i, position = key
        rng = sample_rng(self.cfg.seed, epoch, i)
        cfg = self.cfg
        weights = None
        step = position // max(1, cfg.batch_size * self.world)  # the optimiser step this sample belongs to
        if cfg.protocol == "mix" and self.stage == "implicit" and step < cfg.curriculum_steps:
            weights = {"sixdof": 1.0, "drift": 1.0}
        return build_sample(self.frames[i], cfg, cfg.protocol, rng, mode="random", mix_weights=weights)


class EpochSampler(torch.utils.data.Sampler):
    """A seeded permutation per epoch, sharded over ranks, that can start at any global position.

    Yields ``(epoch, index, global position)``. The global position counts samples consumed by all ranks together;
    rank r takes every ``world``-th element of the global order starting at ``r``.
    """

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1, start: int = 0) -> None:
        if n <= 0:
            raise BadInputError("the training set is empty")
        self.n, self.seed, self.rank, self.world, self.start = n, seed, rank, world, start

    def order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, 7, epoch]).permutation(self.n)

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        pos = self.start
        while True:
            epoch, offset = divmod(pos, self.n)
            order = self.order(epoch)
            for j in range(offset, self.n):
                if (j - self.rank) % self.world == 0:
                    yield epoch, int(order[j]), epoch * self.n + j
            pos = (epoch + 1) * self.n

    def __len__(self) -> int:  # infinite stream; len is one epoch per rank, for progress estimates only
        return math.ceil(self.n / self.world)


def _collate_list(items: list[ModelSample]) -> list[ModelSample]:
    return items


# ----------------------------------------------------------------------------------------------------------------------
# Distributed
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str | None = None) -> Dist:
    """From torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK); single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    want = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if world == 1:
        return Dist(device=torch.device(want))
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if want.startswith("cuda"):
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
        backend = "nccl"
    else:
        dev = torch.device("cpu")
        backend = "gloo"
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend=backend)
    return Dist(rank=rank, world=world, local_rank=local, device=dev)


# ----------------------------------------------------------------------------------------------------------------------
# The trainer
# ----------------------------------------------------------------------------------------------------------------------


class Trainer:
    """Runs the stages of a :class:`TrainConfig` into ``out_dir``.

    Files: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step and per validation),
    ``checkpoints/last.pt`` (rolling, for resume), ``checkpoints/<stage>-step<N>.pt``, ``<stage>.pt`` (final weights
    of each stage), ``model.pt`` (the final model).

    ``time_budget_s`` bounds the wall time from the trainer's creation (rendering and validation included; the
    validation and checkpoint of the step that ends a stage come after it). Each stage gets, once its data is ready
    (the validation frames are then rendered up front), a share of the time left proportional to its steps left; a
    stage whose share runs out ends at the step it reached as if that were its last (validated, saved as done,
    ``<stage>.pt`` written), and ``metrics.jsonl`` gets an ``{"event": "time_budget"}`` record with the planned steps.
    Every stage runs at least one step. The learning-rate schedule and the curriculum stay those of the planned
    steps, so size the steps to the budget and use the budget as a guard.
    """

    clock: Callable[[], float] = staticmethod(time.monotonic)  # the time budget's clock (seconds)

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, *, stages: tuple[str, ...] = STAGES,
                 resume: bool = False, device: str | None = None, progress: bool = True,
                 init: str | Path | None = None, log: Callable[[str], None] = print,
                 time_budget_s: float | None = None) -> None:
        if time_budget_s is not None and not time_budget_s > 0:
            raise BadInputError(f"the time budget must be a positive number of seconds, got {time_budget_s}")
        self.deadline = self.clock() + time_budget_s if time_budget_s is not None else None
        self.cfg, self.out = cfg, Path(out_dir)
        self.stages = stages
        self.dist = init_distributed(device)
        self.progress = progress and self.dist.main
        self.log = log if self.dist.main else (lambda _m: None)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.out / "checkpoints"
        self._resume_blob = self._check_resume(resume)
        if self.dist.main:
            (self.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        torch.manual_seed(cfg.seed)
        self.model = CalibBEV(cfg.model).to(self.dist.device)
        if init is not None and self._resume_blob is None:
            blob = load_checkpoint(init)
            diff = config_differences(blob["config"]["model"], cfg.model.to_dict(), ignore=set())
            if diff:
                raise ConfigMismatchError(f"--init {init}: its model config differs ({', '.join(diff[:6])})")
            self.model.load_state_dict({k: v.float() if v.is_floating_point() else v
                                        for k, v in blob["model"].items()})
            self.log(f"initialised from {init} ({blob['stage']} step {blob['step']})")
        self._train_frames: FrameDataset | None = None
        self._val: list[ModelSample] | None = None

    # -- resume --------------------------------------------------------------------------------------------------------

    def _check_resume(self, resume: bool) -> dict[str, Any] | None:
        last = self.ckpt_dir / "last.pt"
        if not resume:
            if last.exists():
                raise ConfigMismatchError(f"{self.out} already holds a run (checkpoints/last.pt); pass --resume to "
                                          "continue it or choose another --out")
            return None
        if not last.exists():
            self.log(f"--resume: no checkpoint in {self.ckpt_dir}, starting fresh")
            return None
        blob = load_checkpoint(last)
        run_cfg = blob["config"]
        try:  # a run from before a config field existed has that field's default (e.g. no real_data)
            run_cfg = config_from_checkpoint(blob).to_dict()
        except ValueError:  # a field since removed or renamed: compare as stored, it differs
            pass
        diff = config_differences(run_cfg, self.cfg.to_dict())
        if diff:
            fa, fb = flat_config(run_cfg), flat_config(self.cfg.to_dict())
            shown = "; ".join(f"{k}: run {fa.get(k)!r} vs now {fb.get(k)!r}" for k in diff[:6])
            raise ConfigMismatchError(f"cannot resume {self.out}: the config differs ({shown})")
        return blob

    # -- data ----------------------------------------------------------------------------------------------------------

    def train_frames(self) -> FrameDataset:
        """The training frames: ``data``'s train split, with ``real_data`` mixed in at ``real_share`` of the draws."""
        if self._train_frames is None:
            frames = open_frames(self.cfg.data, "train", synthetic=self.cfg.synthetic,
                                 cache_dir=self.out / "cache", progress=self.log)
            if self.cfg.real_data:
                real = [open_frames(spec, "train") for spec in self.cfg.real_data]
                frames = MixedFrames(frames, real, self.cfg.real_share)
                sets = ", ".join(f"{s}: {len(r)} frames" for s, r in zip(self.cfg.real_data, real, strict=True))
                self.log(f"training draws: {frames.n_base} from {self.cfg.data} and {frames.n_real} from {sets}")
            self._train_frames = frames
        return self._train_frames

    def val_samples(self) -> list[ModelSample]:
        """A fixed validation set: held-out frames, centre crops, perturbations seeded once."""
        if self._val is None:
            spec = self.cfg.val_data or self.cfg.data
            frames = open_frames(spec, "val", synthetic=self.cfg.synthetic, cache_dir=self.out / "cache",
                                 progress=self.log)
            n = min(self.cfg.val_frames, len(frames))
            # a mixed protocol is validated on each of its protocols in turn (reported separately)
            protos = list(PROTOCOLS) if self.cfg.protocol == "mix" else [self.cfg.protocol]
            self._val = []
            for i in range(n):
                s = build_sample(frames[i], self.cfg, protos[i % len(protos)], sample_rng(self.cfg.seed, 0, i,
                                                                                          salt=99), mode="center")
                s.meta["protocol"] = protos[i % len(protos)]
                self._val.append(s)
        return self._val

    # -- loop ----------------------------------------------------------------------------------------------------------

    def _optimizer(self, stage: str, net: torch.nn.Module) -> tuple[torch.optim.Optimizer, Any]:
        sc: StageConfig = getattr(self.cfg, stage)
        groups = self.model.param_groups()
        param_groups = [{"params": groups[name], "name": name} for name in self.model.trainable_groups(stage)]
        opt = torch.optim.Adam(param_groups, lr=sc.lr, weight_decay=sc.weight_decay)
        warm, halve = max(1, sc.warmup_steps), max(1, sc.lr_halve_every)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 ** (s // halve))
        return opt, sched

    def run(self) -> Path:
        """Train every requested stage (skipping finished ones on resume); returns the final model path."""
        start_stage, start_step, position = None, 0, 0
        blob = self._resume_blob
        if blob is not None:
            self.model.load_state_dict(blob["model"])
            start_stage, start_step, position = blob["stage"], blob["step"], blob["position"]
            if blob["stage_done"]:
                nxt = STAGES.index(start_stage) + 1
                start_stage = STAGES[nxt] if nxt < len(STAGES) else None
                start_step, position = 0, 0
                if start_stage is None:
                    self.log("the run is complete")
                    return self._final_path()
        todo = [s for s in self.stages if start_stage is None or STAGES.index(s) >= STAGES.index(start_stage)]
        for k, stage in enumerate(todo):
            resuming = blob is not None and stage == blob["stage"] and not blob["stage_done"]
            if stage == "explicit" and not resuming:
                self.model.init_explicit_from_implicit()
            # steps this stage and the later ones have left: the stage's share of the time budget
            left = [getattr(self.cfg, s).steps - (start_step if resuming and i == 0 else 0)
                    for i, s in enumerate(todo[k:])]
            self._train_stage(stage, start_step if resuming else 0, position if resuming else 0,
                              blob if resuming else None, share=max(left[0], 0) / max(sum(left), 1))
        return self._final_path()

    def _final_path(self) -> Path:
        return self.out / "model.pt"

    def _stage_deadline(self, share: float) -> float | None:
        """The monotonic time at which a stage given ``share`` of the budget left ends (None: no budget)."""
        if self.deadline is None:
            return None
        now = self.clock()
        return now + max(self.deadline - now, 0.0) * share

    def _out_of_time(self, deadline: float | None) -> bool:
        """Whether the stage's share of the budget is spent; every process takes the main one's answer."""
        if deadline is None:
            return False
        late = self.clock() >= deadline
        if self.dist.world > 1:
            flag = torch.tensor([1.0 if late else 0.0], device=self.dist.device)
            torch.distributed.broadcast(flag, src=0)
            late = bool(flag.item())
        return late

    def _train_stage(self, stage: str, step: int, position: int, blob: dict[str, Any] | None,
                     share: float = 1.0) -> None:
        cfg, dist = self.cfg, self.dist
        sc: StageConfig = getattr(cfg, stage)
        model = self.model.set_stage(stage)
        net: torch.nn.Module = model
        if dist.world > 1:
            net = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None)
        if step >= sc.steps:
            raise ConfigMismatchError(f"cannot resume {stage} at step {step} with {stage}.steps={sc.steps}: "
                                      f"the stage can be lengthened or cut, but not below the steps already run")
        opt, sched = self._optimizer(stage, net)
        if blob is not None:
            opt.load_state_dict(blob["optimizer"])
            sched.load_state_dict(blob["scheduler"])
            torch.set_rng_state(blob["rng"]["torch"])
        frames = self.train_frames()
        if self.deadline is not None and dist.main:
            self.val_samples()  # rendered now, so that the stage's share of the budget is all training
        deadline = self._stage_deadline(share)
        data = TrainingSamples(frames, cfg, stage, dist.world)
        sampler = EpochSampler(len(data), cfg.seed, dist.rank, dist.world, start=position)
        loader = torch.utils.data.DataLoader(data, batch_size=cfg.batch_size, sampler=sampler,
                                             num_workers=cfg.num_workers, collate_fn=_collate_list,
                                             persistent_workers=cfg.num_workers > 0)
        weights = LossWeights(clip=cfg.clip_weight)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=dist.device.type == "cuda")
        metrics_file = (self.out / "metrics.jsonl").open("a") if dist.main else None
        # wall time of the stage so far, carried over a resume (checkpoints before this field count from 0)
        t0, seen_t = time.time(), float(blob.get("elapsed_s", 0.0)) if blob is not None else 0.0
        bar = _Progress(sc.steps, f"{stage}", start=step) if self.progress else None
        it = iter(loader)
        try:
            while step < sc.steps:
                samples = next(it)
                batch, delta_gt = collate(samples, dist.device)
                net.train()
                opt.zero_grad(set_to_none=True)
                with autocast:
                    out = net(batch)
                # CLIP pair subsets from a generator of (seed, stage, step): a resumed run draws the same pairs
                gen = torch.Generator().manual_seed(hash((cfg.seed, stage, step)) & 0x7FFFFFFF)
                losses = calibbev_losses(out, batch, delta_gt, stage, model.clip_logit_scale, cfg.model.image_size,
                                         max_pairs=cfg.model.clip_max_pairs, weights=weights, generator=gen)
                losses["total"].backward()
                grad_norm = torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad],
                                                           cfg.grad_clip)
                opt.step()
                sched.step()
                step += 1
                position += cfg.batch_size * dist.world
                cut = step < sc.steps and self._out_of_time(deadline)
                done = step == sc.steps or cut
                if bar:
                    bar.update(step, float(losses["total"].detach()))
                if metrics_file and (step % cfg.log_every == 0 or done):
                    rec = {"stage": stage, "step": step, "lr": sched.get_last_lr()[0],
                           "grad_norm": float(grad_norm), "time_s": round(time.time() - t0 + seen_t, 2),
                           **{f"loss/{k}": float(v.detach()) for k, v in losses.items()},
                           "temperature": float(1 / model.clip_logit_scale.detach().exp())}
                    metrics_file.write(json.dumps(rec) + "\n")
                    metrics_file.flush()
                if cut:
                    spent = round(time.time() - t0 + seen_t, 2)
                    self.log(f"time budget: {stage} stops at step {step} of {sc.steps} ({spent} s in the stage)")
                    if metrics_file:
                        metrics_file.write(json.dumps({"stage": stage, "step": step, "event": "time_budget",
                                                       "planned_steps": sc.steps, "time_s": spent}) + "\n")
                        metrics_file.flush()
                val = None
                if done or step % cfg.val_every == 0:
                    val = self.validate(stage, step, metrics_file)
                if dist.main and (done or step % cfg.ckpt_every == 0):
                    kw = dict(cfg=cfg, model=model, stage=stage, step=step, done=done, optimizer=opt,
                              scheduler=sched, position=position, metrics=val,
                              elapsed_s=round(time.time() - t0 + seen_t, 2))
                    save_checkpoint(self.ckpt_dir / "last.pt", **kw)
                    if done:
                        save_checkpoint(self.out / f"{stage}.pt", **{**kw, "optimizer": None, "scheduler": None})
                        save_checkpoint(self._final_path(), **{**kw, "optimizer": None, "scheduler": None})
                    else:
                        save_checkpoint(self.ckpt_dir / f"{stage}-step{step:07d}.pt", **kw)
                if dist.world > 1 and (done or step % cfg.ckpt_every == 0):
                    torch.distributed.barrier()
                if cut:
                    break
        finally:
            if bar:
                bar.close()
            if metrics_file:
                metrics_file.close()

    @torch.no_grad()
    def validate(self, stage: str, step: int, metrics_file: Any) -> dict[str, Any] | None:
        if not self.dist.main:
            return None
        from calibbev.engine.inference import LoadedModel
        from calibbev.evaluate import evaluate_samples

        model = self.model
        was = model.training
        model.eval()
        # the engine's batched pass, on the model being trained (no inference rewrites; fp32 as it trains)
        lm = LoadedModel.wrap(model, device=self.dist.device, precision="fp32", batch_size=self.cfg.batch_size,
                              explicit_trained=stage == "explicit")
        samples = self.val_samples()
        rec: dict[str, Any] = {"stage": stage, "step": step}
        for proto in sorted({s.meta["protocol"] for s in samples}):
            group = [s for s in samples if s.meta["protocol"] == proto]
            res = evaluate_samples(lm, group)
            rec[f"val/{proto}"] = res["final"]
            rec[f"val_coarse/{proto}"] = res["coarse"]
            f, c = res["final"], res["coarse"]
            self.log(f"[{stage} {step}] val {proto}: RRE {f['rre_mean']:.3f}° RTE {f['rte_mean']:.3f} m "
                     f"acc {f['accuracy']:.1f}% (coarse {c['rre_mean']:.3f}° {c['rte_mean']:.3f} m; n={f['n']})")
        model.train(was)
        if metrics_file:
            metrics_file.write(json.dumps(rec) + "\n")
            metrics_file.flush()
        return rec


class _Progress:
    """A rich progress bar with the loss and an ETA (text lines when stdout is not a terminal)."""

    def __init__(self, total: int, label: str, start: int = 0) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.p = Progress(TextColumn(f"[bold]{label}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                          TextColumn("loss {task.fields[loss]:.4f}"), TimeElapsedColumn(), TimeRemainingColumn())
        self.task = self.p.add_task(label, total=total, completed=start, loss=float("nan"))
        self.p.start()

    def update(self, step: int, loss: float) -> None:
        self.p.update(self.task, completed=step, loss=loss)

    def close(self) -> None:
        self.p.stop()


def train(cfg: TrainConfig, out_dir: str | Path, stage: str = "both", resume: bool = False,
          device: str | None = None, progress: bool = True, init: str | Path | None = None,
          time_budget_s: float | None = None) -> Path:
    """Train ``stage`` (implicit, explicit or both). ``--stage explicit`` on a fresh run needs ``init`` (a stage-1
    checkpoint); after ``--stage implicit`` the same run directory continues with ``--stage explicit --resume``.
    ``time_budget_s`` bounds the run's wall time (see :class:`Trainer`)."""
    stages = STAGES if stage == "both" else (stage,)
    if stage not in ("both", *STAGES):
        raise BadInputError(f"--stage must be implicit, explicit or both, got {stage!r}")
    if stages == ("explicit",) and not resume and init is None:
        raise BadInputError("--stage explicit needs a stage-1 model: --init CHECKPOINT, or --resume in its run dir")
    trainer = Trainer(cfg, out_dir, stages=stages, resume=resume, device=device, progress=progress, init=init,
                      time_budget_s=time_budget_s)
    try:
        return trainer.run()
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


__all__ = ["Trainer", "train"]
