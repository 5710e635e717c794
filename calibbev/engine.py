"""The calibration engine: per-LiDAR extrinsics from a log, with per-camera diagnostics, uncertainty and overlays.

``calibrate(rig, frames, lidar_id=None, options)`` (DESIGN §7):

1. **Frame selection** — frames outside the time window, frames that do not match the rig, and frames whose sweep
   puts fewer than ``min_points_in_view`` points into the cameras (through the prior) are skipped and counted; the
   rest are decimated to at most ``max_frames`` spread evenly over the log (a stride-doubling buffer, so a stream of
   any length is read once in bounded memory).
2. **Inference** — every frame against all cameras of the rig fused (the multi-camera model), batched; optionally
   iterated explicit refinement from the current estimate.
3. **Aggregation** — geodesic median rotation, geometric median translation, MAD outlier rejection, spread and a
   bootstrap interval (:mod:`calibbev.aggregate`).
4. **Edge alignment** (:mod:`calibbev.edge_align`, docs/RESULTS.md) — the aggregate is polished so LiDAR edges land
   on image edges, all cameras and ``edge_frames`` frames at once, from two starts; applied only when both starts
   agree. Each camera alone then gives its own estimate (rotation and focal-length scale) and suspects are left out
   of a final solve. When it is off, skipped or declined, the network's per-camera passes give the own estimates.
5. **Per camera** — that camera's own estimate and its disagreement with the fused one; points in view, coverage, a
   learned feature-alignment score and an image-edge alignment score (:mod:`calibbev.diagnostics`); a status
   ``ok`` / ``suspect`` / ``insufficient_data`` with a message.
6. **Drift** — the change against the rig's prior extrinsic, flagged above thresholds.
7. **Overlays** — per camera, LiDAR points coloured by depth before (prior) and after (estimate), and a contact sheet.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from calibbev import __version__
from calibbev.aggregate import bootstrap_interval, median_pose, residuals, robust_aggregate
from calibbev.data.frame import Frame
from calibbev.data.preprocess import CROP_PRESETS, PreprocessedFrame, preprocess_frame, spec_for_size, undistort
from calibbev.diagnostics import edge_score, feature_score, projection_stats
from calibbev.edge_align import (
    AlignConfig,
    AlignResult,
    EdgeMap,
    EdgeProblem,
    LidarEdges,
    View,
    edge_map,
    lidar_edges,
)
from calibbev.errors import BadInputError, CalibBEVError, CancelledError, InsufficientDataError, NotFoundError
from calibbev.geometry import (
    euler_zyx_to_matrix,
    make_se3,
    matrix_to_axis_angle,
    project_points,
    se3_inverse,
    transform_points,
)
from calibbev.model.calibbev import CalibBEV
from calibbev.model.inputs import ModelSample, collate, delta_to_rig, make_sample
from calibbev.model.optimize import fast_bf16, optimize_for_inference
from calibbev.results import (
    CalibrationResult,
    CameraDiagnostics,
    EdgeAlignment,
    Interval,
    LidarResult,
    ModelInfo,
    RotTrans,
    Uncertainty,
    pose_fields,
)
from calibbev.rig import Rig
from calibbev.util import sha256_file

Progress = Callable[[str, float], None]


@dataclass
class CalibrationOptions:
    lidar_ids: list[str] | None = None  # default: every LiDAR of the rig
    max_frames: int = 50  # frame budget (spread evenly over the log)
    start_ns: int | None = None  # time window (frame timestamps)
    end_ns: int | None = None
    refine: bool = True  # run the explicit stage (and its iterations) after the coarse estimate
    refine_iterations: int = 1  # explicit steps; 1 = the two-stage network (see docs/RESULTS.md for the measurement)
    batch_size: int = 4
    device: str = "cpu"
    # "auto": bf16 autocast where the device has native bf16 units (calibbev.model.optimize.fast_bf16), else fp32
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    min_points_in_view: int = 300  # a frame needs this many sweep points inside the cameras (through the prior)
    per_camera: bool = True  # estimate each camera alone (diagnostics)
    per_camera_frames: int = 8  # frames used for the per-camera estimates and image scores
    # Edge alignment (calibbev.edge_align): polish the network's aggregate so LiDAR edges land on image edges, and
    # estimate each camera's own pose the same way (instead of the network's per-camera passes)
    edge_align: bool = True
    edge_frames: int = 10  # frames spread over the selection that the edge alignment uses
    edge_min_samples: int = 500  # fewer LiDAR edge samples in view than this: the network's estimate stands
    edge_max_change_deg: float = 8.0  # a solution farther than this from the network's is not a polish: not applied
    edge_max_change_m: float = 0.75
    edge_agree_deg: float = 0.25  # the solutions from two starts must agree to this, or the stage is not applied
    edge_agree_m: float = 0.03
    suspect_rot_deg: float = 1.5  # a camera whose own estimate differs more than this from the fused one is suspect
    suspect_trans_m: float = 0.25
    suspect_focal_frac: float = 0.02  # ... or whose own edge alignment needs its focal length scaled by more than this
    min_camera_points: int = 50  # fewer points in view than this: insufficient_data
    drift_rot_deg: float = 0.5  # change against the prior that counts as drift
    drift_trans_m: float = 0.05
    bootstrap: int = 200  # bootstrap resamples for the uncertainty interval (0 = none)
    overlays: bool = True
    seed: int = 0  # point sampling and bootstrap


@dataclass
class LoadedModel:
    """A network loaded once (the service's worker holds one) with what results report about it."""

    model: CalibBEV
    info: ModelInfo
    card: dict[str, Any] = field(default_factory=dict)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    crop: str | None = None  # crop preset the checkpoint was trained with (None: derived from the image size)
    explicit_trained: bool = True  # False for a stage-1 checkpoint: its explicit branch is not used

    @property
    def image_size(self) -> tuple[int, int]:
        H, W = self.model.cfg.image_size
        return int(H), int(W)

    @property
    def num_points(self) -> int:
        return int(self.model.cfg.points.num_points)

    def crop_spec(self, width: int, height: int) -> Any:
        H, W = self.image_size
        preset = CROP_PRESETS.get(self.crop or "")
        if preset is not None and (preset.out_h, preset.out_w) == (H, W):
            if round(width * preset.scale) >= W and round((height - preset.top) * preset.scale) >= H:
                return preset
        return spec_for_size(width, height, out=(H, W))



def load_model(checkpoint: str | Path | None = None, device: str = "cpu") -> LoadedModel:
    """Load a checkpoint (default: the shipped ``calibbev/weights`` one) for inference."""
    import json

    from calibbev.data.specs import parse_data_spec
    from calibbev.model.checkpoint import config_from_checkpoint, load_checkpoint, model_from_checkpoint
    from calibbev.weights import default_checkpoint

    path = Path(checkpoint) if checkpoint else default_checkpoint()
    blob = load_checkpoint(path)
    dev = torch.device(device)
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
    info = ModelInfo(id=sha[:12], preset=cfg.preset, version=__version__, checkpoint_sha256=sha)
    return LoadedModel(model=model, info=info, card=card, device=dev, crop=crop,
                       explicit_trained=blob["stage"] == "explicit")


# ----------------------------------------------------------------------------------------------------------------------
# Frame selection
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class Selection:
    frames: list[Frame]
    seen: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def points_in_view(frame: Frame, rig: Rig, lidar_id: str, max_points: int = 8192,
                   views: dict[str, tuple[np.ndarray, np.ndarray, int, int]] | None = None) -> int:
    """Points of ``lidar_id``'s sweep that project into any camera of the frame through the rig (prior).

    The count is estimated from at most ``max_points`` evenly strided points (it only gates frame selection).
    ``views``: per camera id ``(K, cam_T_lidar, width, height)``, precomputed (:func:`camera_views`) when many frames
    are checked against one rig.
    """
    sweep = frame.clouds.get(lidar_id)
    if sweep is None or len(sweep) == 0:
        return 0
    xyz = sweep.xyz
    if len(xyz) > max_points:
        xyz = xyz[:: math.ceil(len(xyz) / max_points)]
    views = views if views is not None else camera_views(rig, lidar_id)
    seen = np.zeros(len(xyz), dtype=bool)
    for cid in frame.images:
        K, cam_T_lidar, width, height = views[cid]
        uv, _, front = project_points(K, cam_T_lidar, xyz.astype(np.float64))
        seen |= front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    scale = len(sweep) / len(xyz)
    return int(seen.sum() * scale)


def camera_views(rig: Rig, lidar_id: str) -> dict[str, tuple[np.ndarray, np.ndarray, int, int]]:
    """``camera id -> (K, cam_T_lidar, width, height)`` of every camera of ``rig`` for :func:`points_in_view`."""
    out = {}
    for cam in rig.cameras:
        assert cam.intrinsics is not None
        out[cam.id] = (cam.intrinsics.K, rig.T(cam.id, lidar_id), cam.intrinsics.width, cam.intrinsics.height)
    return out


def select_frames(frames: Iterable[Frame], rig: Rig, lidar_ids: list[str], opts: CalibrationOptions,
                  progress: Progress | None = None, should_cancel: Callable[[], bool] | None = None) -> Selection:
    """Read ``frames`` once, skip unusable ones, keep at most ``max_frames`` spread evenly (see the module doc)."""
    if opts.max_frames < 1:
        raise BadInputError(f"max_frames must be >= 1, got {opts.max_frames}")
    sel = Selection(frames=[])
    views = {lid: camera_views(rig, lid) for lid in lidar_ids}
    kept: list[tuple[int, Frame]] = []
    stride = 1
    usable = 0
    for frame in frames:
        sel.seen += 1
        if should_cancel is not None and sel.seen % 8 == 0 and should_cancel():
            raise CancelledError("calibration cancelled while reading frames")
        if opts.start_ns is not None and frame.timestamp_ns < opts.start_ns:
            sel.skip("before_start")
            continue
        if opts.end_ns is not None and frame.timestamp_ns >= opts.end_ns:
            sel.skip("after_end")
            continue
        try:
            frame.check_against(rig)
        except CalibBEVError as exc:
            sel.skip("does_not_match_rig")
            if len(sel.warnings) < 5:
                sel.warnings.append(str(exc))
            continue
        if not frame.images:
            sel.skip("no_images")
            continue
        if not any(lid in frame.clouds for lid in lidar_ids):
            sel.skip("no_sweep")
            continue
        if max(points_in_view(frame, rig, lid, views=views[lid]) for lid in lidar_ids
               if lid in frame.clouds) < opts.min_points_in_view:
            sel.skip("too_few_points_in_view")
            continue
        if usable % stride == 0:
            kept.append((usable, frame))
            if len(kept) > opts.max_frames:  # thin to every other kept frame and double the stride
                kept = kept[::2]
                stride *= 2
        usable += 1
        if progress is not None:
            progress("reading", min(0.99, 1 - 1 / (1 + sel.seen / max(opts.max_frames, 1))))
    if usable > len(kept):
        sel.skipped["decimated"] = usable - len(kept)
    sel.frames = [f for _, f in kept]
    return sel


# ----------------------------------------------------------------------------------------------------------------------
# Inference
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class _FrameInput:
    frame: Frame
    pf: PreprocessedFrame
    sample: ModelSample


def _prepare(lm: LoadedModel, rig: Rig, frames: list[Frame], lidar_id: str, seed: int) -> list[_FrameInput]:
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
        out.append(_FrameInput(f, pf, make_sample(pf, lidar_id)))
    return out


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
class _Estimates:
    fused: np.ndarray  # N, 4, 4 rig_T_lidar per sample (all cameras fused)
    features: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)  # sample -> (f_rgb, f_pts)
    per_camera: dict[int, np.ndarray] = field(default_factory=dict)  # sample -> NC, 4, 4 rig_T_lidar per camera
    per_camera_s: float = 0.0


def _estimate(lm: LoadedModel, samples: list[ModelSample], opts: CalibrationOptions,
              should_cancel: Callable[[], bool] | None, progress: Progress | None, stage: str,
              diagnose: set[int] | None = None) -> _Estimates:
    """``rig_T_lidar`` estimates for samples (initial guess = their prior), in batches.

    For sample indices in ``diagnose``, also each camera's own estimate (:meth:`CalibBEV.per_camera`, reusing the
    fused pass's encodings) and the (f_rgb, f_pts) features for the feature score.
    """
    model = lm.model
    res = _Estimates(fused=np.zeros((0, 4, 4)))
    bs = max(1, opts.batch_size)
    explicit = opts.refine and lm.explicit_trained
    iterations = max(1, opts.refine_iterations) if explicit else 0
    diag = diagnose or set()
    bf16 = resolve_precision(opts.precision, lm.device) == "bf16"
    autocast = torch.autocast(device_type=lm.device.type, dtype=torch.bfloat16, enabled=bf16)
    # The diagnostic frames go first, in batches of their own: their per-camera passes then run at the full batch
    # size (a batch of 1 costs almost twice as much per frame on a CPU as a batch of 4).
    order = sorted(diag & set(range(len(samples)))) + [i for i in range(len(samples)) if i not in diag]
    est: dict[int, np.ndarray] = {}
    done = 0
    with torch.inference_mode(), autocast:
        for k in range(0, len(order), bs):
            if should_cancel is not None and should_cancel():
                raise CancelledError(f"calibration cancelled during {stage}")
            idx = order[k:k + bs]
            chunk = [samples[i] for i in idx]
            batch, _ = collate(chunk, lm.device)
            out = model(batch, run_explicit=False)
            delta = model.refine(batch, iterations, out=out)[0] if explicit else out.delta_coarse
            d_rig = delta_to_rig(delta, batch.vol_T_rig)
            for j, i in enumerate(idx):
                est[i] = d_rig[j] @ chunk[j].rig_T_lidar_init
            rows = [j for j, i in enumerate(idx) if i in diag]
            for j in rows:
                res.features[idx[j]] = (out.f_rgb[j].cpu(), out.f_pts[j].cpu())
            if rows and opts.per_camera:
                t = time.perf_counter()
                d_cam = delta_to_rig(model.per_camera(batch, out, iterations, rows=rows), batch.vol_T_rig[rows])
                for r, j in enumerate(rows):
                    res.per_camera[idx[j]] = d_cam[r] @ chunk[j].rig_T_lidar_init
                res.per_camera_s += time.perf_counter() - t
                if progress is not None:
                    progress("per_camera", len(res.per_camera) / max(len(diag), 1))
            done += len(idx)
            if progress is not None:
                progress(stage, min(1.0, done / len(samples)))
    res.fused = np.stack([est[i] for i in range(len(samples))])
    return res


# ----------------------------------------------------------------------------------------------------------------------
# The engine
# ----------------------------------------------------------------------------------------------------------------------


def _spread_indices(n: int, k: int) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)}) if k > 1 else [n // 2]


def calibrate(
    rig: Rig,
    frames: Iterable[Frame],
    lidar_id: str | None = None,
    options: CalibrationOptions | None = None,
    *,
    model: LoadedModel | None = None,
    progress: Progress | None = None,
    should_cancel: Callable[[], bool] | None = None,
    artifacts_dir: str | Path | None = None,
) -> CalibrationResult:
    """Estimate ``rig_T_lidar`` of every LiDAR (or ``lidar_id``) from ``frames`` (see the module docstring).

    Raises :class:`NotFoundError` for a LiDAR id that is not a LiDAR of the rig, :class:`InsufficientDataError` when
    no frame is usable, :class:`CancelledError` when ``should_cancel()`` turns true (checked between batches).
    """
    opts = options or CalibrationOptions()
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    if not isinstance(rig, Rig):
        raise BadInputError(f"calibrate needs a Rig, got {type(rig).__name__}")
    if not rig.cameras:
        raise InsufficientDataError(f"rig {rig.name!r} has no cameras")
    lidar_ids = [lidar_id] if lidar_id else (opts.lidar_ids or [s.id for s in rig.lidars])
    for lid in lidar_ids:
        if lid not in rig.sensor_ids or rig.sensor(lid).type != "lidar":
            raise NotFoundError(f"{lid!r} is not a LiDAR of rig {rig.name!r} (LiDARs: "
                                f"{', '.join(s.id for s in rig.lidars) or 'none'})")
    lm = model or load_model(device=opts.device)
    precision = resolve_precision(opts.precision, lm.device)
    art_dir = Path(artifacts_dir) if artifacts_dir is not None else None

    t = time.perf_counter()
    sel = select_frames(frames, rig, lidar_ids, opts, progress, should_cancel)
    timings["read_s"] = time.perf_counter() - t
    if not sel.frames:
        why = ", ".join(f"{k}: {v}" for k, v in sel.skipped.items()) or "the source yielded no frames"
        raise InsufficientDataError(f"no usable frames ({sel.seen} read; skipped {why})")
    warnings = list(sel.warnings)
    if sel.skipped:
        warnings.append("skipped frames: " + ", ".join(f"{k} {v}" for k, v in sorted(sel.skipped.items())))

    results, artifacts = [], []
    for lid in lidar_ids:
        res, arts = _calibrate_lidar(lm, rig, sel.frames, lid, opts, progress, should_cancel, art_dir, timings)
        results.append(res)
        artifacts += arts
    timings["total_s"] = time.perf_counter() - t_start
    if progress is not None:
        progress("done", 1.0)
    info = lm.info.model_copy(update={"precision": precision})
    return CalibrationResult(rig_name=rig.name, lidars=results, model=info,
                             timings_s={k: round(v, 3) for k, v in timings.items()}, frames_total=sel.seen,
                             warnings=warnings, artifacts=artifacts)


# ----------------------------------------------------------------------------------------------------------------------
# Edge alignment (calibbev.edge_align)
# ----------------------------------------------------------------------------------------------------------------------

# The fused solve: coarse to fine, rotation first at the coarse scales (its basin reaches ~6° / 0.3 m on the simulator,
# docs/RESULTS.md). A camera alone: rotation only (one camera pins the translation down weakly) and a common scale of
# its focal lengths (wrong intrinsics), a shorter schedule, and, when its local solution moved, six more starts ±5°
# (a wrong camera is usually farther off than the basin).
_FUSED = AlignConfig(taus_px=(48.0, 24.0, 12.0, 6.0, 3.0, 1.5), rotation_first_px=24.0)
_REFIT = AlignConfig(taus_px=(6.0, 3.0, 1.5))
_JACKKNIFE = AlignConfig(taus_px=(1.5,), iterations=6)
_CAMERA = AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, focal=True)
_CAMERA_SEARCH = dataclasses.replace(_CAMERA, starts_deg=5.0)
_SEARCH_GATE_DEG = 0.3  # a camera whose local solution moved more than this gets the multi-start search


@dataclass
class _EdgeFrame:
    samples: LidarEdges
    maps: dict[str, EdgeMap]  # camera id -> its image's edge map (undistorted image, so the rig's K applies)


@dataclass
class _EdgeOutcome:
    pose: np.ndarray  # the rig_T_lidar the result reports
    report: EdgeAlignment
    own: dict[str, np.ndarray]  # camera id -> rig_T_lidar from that camera alone
    uncertainty: Uncertainty | None  # jackknife, when applied
    focal: dict[str, float] = field(default_factory=dict)  # camera id -> focal-length scale its own solution needs


def _edge_frames(rig: Rig, inputs: list[_FrameInput], idx: list[int], lid: str) -> list[_EdgeFrame]:
    out = []
    for i in idx:
        f = inputs[i].frame
        maps = {}
        for cid, im in f.images.items():
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            maps[cid] = edge_map(undistort(im.image, intr) if intr.is_distorted else im.image)
        out.append(_EdgeFrame(lidar_edges(f.clouds[lid].points), maps))
    return out


def _views(rig: Rig, frames: list[_EdgeFrame], cams: list[str], alone: bool = False) -> tuple[list[View], list[int]]:
    """Fused views (``c_T_a = cam_T_rig``; the rig pose of the LiDAR is solved for) or, with ``alone``, one camera's
    views with ``c_T_a = I`` (its cam_T_lidar is solved for); with each view's frame index."""
    out, frame_of = [], []
    for k, ef in enumerate(frames):
        for cid in cams:
            if cid in ef.maps and len(ef.samples):
                intr = rig.sensor(cid).intrinsics
                assert intr is not None
                c_T_a = np.eye(4) if alone else se3_inverse(rig.base_T(cid))
                out.append(View(c_T_a, intr.K, ef.maps[cid], ef.samples, cid))
                frame_of.append(k)
    return out, frame_of


def _jackknife(problem: EdgeProblem, frame_of: list[int], use: np.ndarray, pose: np.ndarray, groups: int = 5
               ) -> Uncertainty | None:
    """Standard error of the fused solution by the delete-a-group jackknife over frames (rotation deg, m)."""
    n_frames = len(set(frame_of))
    g = min(groups, n_frames)
    if g < 3:
        return None
    fr = np.asarray(frame_of)
    dev = []
    for k in range(g):
        r = problem.solve(pose, _JACKKNIFE, use=use & (fr % g != k))
        rel = se3_inverse(pose) @ r.a_T_lidar
        dev.append(np.r_[np.degrees(matrix_to_axis_angle(rel[:3, :3])), r.a_T_lidar[:3, 3] - pose[:3, 3]])
    d = np.array(dev)
    var = (g - 1) / g * ((d - d.mean(0)) ** 2).sum(0)
    return Uncertainty(rot_deg=float(np.sqrt(var[:3].sum())), trans_m=float(np.sqrt(var[3:].sum())),
                       bootstrap=None, method="jackknife")


def _edge_stage(rig: Rig, frames: list[_EdgeFrame], pose_net: np.ndarray, prior: np.ndarray,
                opts: CalibrationOptions) -> _EdgeOutcome | None:
    """Fused edge alignment from two starts (trusted only when they agree), each camera alone, suspects left out of
    a final solve, and the jackknife. None when there are too few edge samples in view."""
    cams = [c.id for c in rig.cameras]
    views, frame_of = _views(rig, frames, cams)
    if not views:
        return None
    problem = EdgeProblem(views)
    # Two starts: the network's estimate, and the prior (or, when the two are close, the network's estimate moved by
    # 3° / 0.15 m). The objective is trusted only when both land on the same solution: on the simulator they do from
    # anywhere inside the basin, while on an ambiguous scene (one camera, texture-rich images, motion) they do not.
    d_rot, d_trans = residuals(prior[None], pose_net)
    second: Literal["network", "prior"] = "prior"
    start_b = prior
    if d_rot[0] <= 0.5 and d_trans[0] <= 0.05:
        second, start_b = "network", pose_net @ make_se3(euler_zyx_to_matrix(np.radians([3.0, 0.0, 0.0])),
                                                         np.array([0.15, 0.0, 0.0]))
    sol_a = problem.solve(pose_net, _FUSED)
    sol_b = problem.solve(start_b, _FUSED)
    cost_at_network = sol_a.cost_start
    best, start = (sol_a, "network") if sol_a.cost <= sol_b.cost else (sol_b, second)
    gap_rot, gap_trans = residuals(sol_a.a_T_lidar[None], sol_b.a_T_lidar)
    agree = gap_rot[0] <= opts.edge_agree_deg and gap_trans[0] <= opts.edge_agree_m
    if best.samples < opts.edge_min_samples:
        return None

    def report(final_pose: np.ndarray, final: AlignResult, applied: bool, reason: str,
               excluded: list[str]) -> EdgeAlignment:
        rot_c, trans_c = residuals(final_pose[None], pose_net)
        return EdgeAlignment(
            applied=applied, reason=reason, start=start, network_rig_T_lidar=pose_net.tolist(),
            change_from_network=RotTrans(rot_deg=float(rot_c[0]), trans_m=float(trans_c[0])), frames=len(frames),
            samples=final.samples, inliers=final.inliers, cost_start=float(cost_at_network), cost=float(final.cost),
            excluded_cameras=excluded)

    if not agree:
        why = (f"not applied: the solutions from two starts are {gap_rot[0]:.2f}° / {gap_trans[0]:.3f} m apart "
               f"(limits {opts.edge_agree_deg}° / {opts.edge_agree_m} m): the edge objective has no single optimum "
               "here (too few cameras or frames, images whose edges are mostly texture, or motion)")
        return _EdgeOutcome(pose_net, report(best.a_T_lidar, best, False, why, []), {}, None)
    pose = best.a_T_lidar

    # each camera alone: its own rotation and focal-length scale, started from the fused solution
    own: dict[str, np.ndarray] = {}
    focal: dict[str, float] = {}
    for cid in cams:
        mine = _views(rig, frames, [cid], alone=True)[0]
        if not mine:
            continue
        rig_T_cam = rig.base_T(cid)
        s = se3_inverse(rig_T_cam) @ pose
        cam_problem = EdgeProblem(mine)
        r = cam_problem.solve(s, _CAMERA)
        if r.samples < 50:
            continue
        if residuals((rig_T_cam @ r.a_T_lidar)[None], pose)[0][0] > _SEARCH_GATE_DEG:
            r2 = cam_problem.solve(s, _CAMERA_SEARCH)
            r = r2 if r2.cost < r.cost else r
        own[cid] = rig_T_cam @ r.a_T_lidar
        focal[cid] = r.focal_scale

    suspects = []
    for cid, T in own.items():
        rr, tt = residuals(T[None], pose)
        if rr[0] > opts.suspect_rot_deg or tt[0] > opts.suspect_trans_m or \
                abs(focal[cid] - 1.0) > opts.suspect_focal_frac:
            suspects.append(cid)
    good = [c for c in cams if c not in suspects]
    excluded = suspects if len(good) >= 2 else []
    use = np.ones(len(views), bool)
    final = best
    if excluded:
        use = np.array([v.camera_id in good for v in views])
        final = problem.solve(pose, _REFIT, use=use)
        pose = final.a_T_lidar
    rot_c, trans_c = residuals(pose[None], pose_net)
    if rot_c[0] > opts.edge_max_change_deg or trans_c[0] > opts.edge_max_change_m:
        why = (f"not applied: the edge solution is {rot_c[0]:.2f}° / {trans_c[0]:.3f} m from the network's "
               f"estimate (limits {opts.edge_max_change_deg}° / {opts.edge_max_change_m} m): too far for a polish")
        return _EdgeOutcome(pose_net, report(pose, final, False, why, excluded), {}, None)
    why = (f"LiDAR edges on image edges: mean robust cost {cost_at_network:.3f} at the network's estimate, "
           f"{final.cost:.3f} after ({final.inliers} of {final.samples} samples within 1.5 px of an edge); "
           f"the two starts agree to {gap_rot[0]:.3f}° / {gap_trans[0]:.4f} m")
    return _EdgeOutcome(pose, report(pose, final, True, why, excluded), own,
                        _jackknife(problem, frame_of, use, pose), focal)


def _calibrate_lidar(lm: LoadedModel, rig: Rig, frames: list[Frame], lid: str, opts: CalibrationOptions,
                     progress: Progress | None, should_cancel: Callable[[], bool] | None, art_dir: Path | None,
                     timings: dict[str, float]) -> tuple[LidarResult, list[str]]:
    warnings: list[str] = []
    t = time.perf_counter()
    inputs = _prepare(lm, rig, frames, lid, opts.seed)
    timings["preprocess_s"] = timings.get("preprocess_s", 0.0) + time.perf_counter() - t
    if not inputs:
        raise InsufficientDataError(f"no frame has a sweep of {lid!r}")
    prior = rig.base_T(lid)

    edge_frames: list[_EdgeFrame] = []
    diag_edges: dict[int, LidarEdges] = {}  # LiDAR edges per frame index, for the edge score too
    if opts.edge_align:
        t = time.perf_counter()
        edge_idx = _spread_indices(len(inputs), max(1, opts.edge_frames))
        edge_frames = _edge_frames(rig, inputs, edge_idx, lid)
        diag_edges = {i: ef.samples for i, ef in zip(edge_idx, edge_frames, strict=True)}
        n_samples = sum(len(ef.samples) for ef in edge_frames)
        if n_samples < opts.edge_min_samples:
            warnings.append(f"edge alignment skipped: {n_samples} LiDAR edge samples in {len(edge_frames)} frames "
                            f"(need {opts.edge_min_samples}; a ring-scanning LiDAR is needed)")
            edge_frames = []
        timings["edge_align_s"] = timings.get("edge_align_s", 0.0) + time.perf_counter() - t

    t = time.perf_counter()
    diag_idx = _spread_indices(len(inputs), opts.per_camera_frames)
    # with edge alignment, each camera's own estimate comes from the edges, not from per-camera network passes
    net_opts = dataclasses.replace(opts, per_camera=opts.per_camera and not edge_frames)
    estimates = _estimate(lm, [x.sample for x in inputs], net_opts, should_cancel, progress, "inference",
                          diagnose=set(diag_idx))
    est, feats = estimates.fused, estimates.features
    timings["inference_s"] = timings.get("inference_s", 0.0) + time.perf_counter() - t - estimates.per_camera_s
    timings["per_camera_s"] = timings.get("per_camera_s", 0.0) + estimates.per_camera_s
    t = time.perf_counter()
    agg = robust_aggregate(est)
    pose = agg.pose
    n_used = int(agg.inliers.sum())
    boot = None
    if opts.bootstrap > 0 and n_used >= 3:
        r, tr = bootstrap_interval(est[agg.inliers], pose, opts.bootstrap, 0.95, seed=opts.seed)
        boot = Interval(level=0.95, rot_deg=r, trans_m=tr)
    timings["aggregate_s"] = timings.get("aggregate_s", 0.0) + time.perf_counter() - t
    if n_used < 5:
        warnings.append(f"only {n_used} frames agree: the uncertainty estimate is weak")

    uncertainty = Uncertainty(rot_deg=agg.spread_rot_deg, trans_m=agg.spread_trans_m, bootstrap=boot)
    edge_report = None
    cam_ids = [c.id for c in rig.cameras]
    own: dict[str, np.ndarray] = {}
    focal: dict[str, float] = {}
    if edge_frames:
        t = time.perf_counter()
        if should_cancel is not None and should_cancel():
            raise CancelledError("calibration cancelled before edge alignment")
        outcome = _edge_stage(rig, edge_frames, pose, prior, opts)
        if outcome is None:
            warnings.append("edge alignment skipped: too few LiDAR edge samples project into the images")
        else:
            edge_report = outcome.report
            if outcome.report.applied:
                pose = outcome.pose
                uncertainty = outcome.uncertainty or uncertainty
                own = outcome.own if opts.per_camera else {}
                focal = outcome.focal if opts.per_camera else {}
            else:
                warnings.append("edge alignment " + outcome.report.reason)
        timings["edge_align_s"] = timings.get("edge_align_s", 0.0) + time.perf_counter() - t
        if progress is not None:
            progress("edge_align", 1.0)
        if opts.per_camera and not (edge_report is not None and edge_report.applied):
            # the edges did not give a trusted solution: each camera's own estimate comes from the network after all
            t = time.perf_counter()
            sub = [inputs[i].sample for i in diag_idx]
            pc = _estimate(lm, sub, opts, should_cancel, progress, "per_camera", diagnose=set(range(len(sub))))
            estimates.per_camera = {diag_idx[k]: v for k, v in pc.per_camera.items()}
            timings["per_camera_s"] = timings.get("per_camera_s", 0.0) + time.perf_counter() - t

    # -- per camera: each camera's own estimate over the diagnostic frames, as a median pose --------------------------
    for cid in cam_ids if estimates.per_camera else []:
        mine = [estimates.per_camera[i][inputs[i].sample.camera_ids.index(cid)] for i in estimates.per_camera
                if cid in inputs[i].sample.camera_ids]
        if mine:
            own[cid] = median_pose(np.stack(mine))

    t = time.perf_counter()
    for i in diag_idx:
        if i not in diag_edges:
            diag_edges[i] = lidar_edges(inputs[i].frame.clouds[lid].points)
    cams = []
    for cid in cam_ids:
        cams.append(_camera_diagnostics(lm, rig, inputs, diag_idx, feats, cid, lid, pose, own.get(cid), opts,
                                        focal.get(cid), diag_edges))
    timings["diagnostics_s"] = timings.get("diagnostics_s", 0.0) + time.perf_counter() - t
    _flag_relative(cams, opts)

    artifacts: list[str] = []
    if opts.overlays and art_dir is not None:
        t = time.perf_counter()
        from calibbev.overlays import write_overlays

        names = write_overlays(art_dir, rig, inputs[diag_idx[len(diag_idx) // 2]].frame, lid, prior, pose)
        for c in cams:
            c.overlay = names.get(c.camera_id)
        artifacts = sorted(names.values())
        timings["overlays_s"] = timings.get("overlays_s", 0.0) + time.perf_counter() - t
        if progress is not None:
            progress("overlays", 1.0)

    rot_prior, trans_prior = residuals(pose[None], prior)
    m, tr, q = pose_fields(pose)
    drift = bool(rot_prior[0] > opts.drift_rot_deg or trans_prior[0] > opts.drift_trans_m)
    res = LidarResult(
        lidar_id=lid, rig_T_lidar=m, translation=tr, rotation=q,
        uncertainty=uncertainty, prior_rig_T_lidar=prior.tolist(),
        delta_from_prior=RotTrans(rot_deg=float(rot_prior[0]), trans_m=float(trans_prior[0])),
        drift=drift, frames_used=n_used, frames_rejected=int(len(est) - n_used), cameras=cams,
        edge_alignment=edge_report, warnings=warnings,
    )
    return res, artifacts


def _camera_diagnostics(lm: LoadedModel, rig: Rig, inputs: list[_FrameInput], diag_idx: list[int],
                        feats: dict[int, tuple[torch.Tensor, torch.Tensor]], cid: str, lid: str, pose: np.ndarray,
                        own: np.ndarray | None, opts: CalibrationOptions, focal: float | None,
                        lidar_edges_of: dict[int, LidarEdges]) -> CameraDiagnostics:
    cam = rig.sensor(cid)
    intr = cam.intrinsics
    assert intr is not None
    cam_T_lidar = se3_inverse(rig.base_T(cid)) @ pose
    n_pts, cov, edges, fscores, frames_with = [], [], [], [], 0
    for i in diag_idx:
        x = inputs[i]
        if cid not in x.frame.images:
            continue
        frames_with += 1
        xyz = x.frame.clouds[lid].xyz
        if len(xyz) > 30_000:
            xyz = xyz[:: math.ceil(len(xyz) / 30_000)]
        n, c = projection_stats(xyz, intr.K, cam_T_lidar, intr.width, intr.height)
        n_pts.append(n * len(x.frame.clouds[lid]) / max(len(xyz), 1))
        cov.append(c)
        img = x.frame.images[cid].image
        if intr.is_distorted:
            img = undistort(img, intr)
        e = edge_score(img, xyz, intr.K, cam_T_lidar, lidar_edges_of[i])
        if e is not None:
            edges.append(e)
        if i in feats and cid in x.pf.camera_ids:
            j = x.pf.camera_ids.index(cid)
            f_rgb, f_pts = feats[i]
            # points of the sample, in the LiDAR frame, and the preprocessed camera's K
            xyz_s = transform_points(se3_inverse(x.sample.rig_T_lidar_init), x.sample.points[:, :3].astype(np.float64))
            fs = feature_score(f_rgb[j], f_pts, xyz_s, x.pf.K[j], se3_inverse(x.pf.rig_T_cam[j]) @ pose,
                               lm.image_size, lm.model.image_encoder.stride)
            if fs is not None:
                fscores.append(fs)
    points = int(np.mean(n_pts)) if n_pts else 0
    coverage = float(np.mean(cov)) if cov else 0.0
    e_score = float(np.median(edges)) if edges else None
    f_score = float(np.mean(fscores)) if fscores else None
    disagreement = None
    if own is not None:
        r, tr = residuals(own[None], pose)
        disagreement = RotTrans(rot_deg=float(r[0]), trans_m=float(tr[0]))
    if frames_with == 0 or points < opts.min_camera_points:
        status, msg = "insufficient_data", (
            f"{points} LiDAR points in view per frame (need {opts.min_camera_points}); this camera cannot be checked"
            if frames_with else "no frame has an image from this camera")
    elif disagreement is None:
        status, msg = "ok", "no per-camera estimate was computed"
    elif focal is not None and abs(focal - 1.0) > opts.suspect_focal_frac:
        status, msg = "suspect", (
            f"this camera's image edges line up with the LiDAR only with its focal length scaled by {focal:.3f} "
            f"(limit ±{opts.suspect_focal_frac:.0%}; its own estimate is {disagreement.rot_deg:.2f}° from the fused "
            "one): check its intrinsics")
    elif disagreement.rot_deg > opts.suspect_rot_deg or disagreement.trans_m > opts.suspect_trans_m:
        status, msg = "suspect", (
            f"this camera alone puts the LiDAR {disagreement.rot_deg:.2f}° / {disagreement.trans_m:.3f} m away from "
            f"the fused estimate (limits {opts.suspect_rot_deg}° / {opts.suspect_trans_m} m): check its extrinsic "
            "and intrinsics")
    else:
        status, msg = "ok", (f"agrees with the fused estimate within {disagreement.rot_deg:.2f}° / "
                             f"{disagreement.trans_m:.3f} m")
    return CameraDiagnostics(
        camera_id=cid, cam_T_lidar=cam_T_lidar.tolist(), status=status, message=msg, points_in_view=points,
        coverage=coverage, feature_score=f_score, edge_score=e_score, disagreement=disagreement,
        estimate_rig_T_lidar=own.tolist() if own is not None else None, focal_scale=focal,
    )


def _flag_relative(cams: list[CameraDiagnostics], opts: CalibrationOptions) -> None:
    """A camera whose image edges line up far worse than the others' under the same estimate is suspect too."""
    scored = [c for c in cams if c.edge_score is not None and c.status == "ok"]
    if len(scored) < 3:
        return
    for c in scored:
        others = [o.edge_score for o in scored if o is not c]
        ref = float(np.median(others))  # type: ignore[arg-type]
        if ref > 1.2 and c.edge_score is not None and c.edge_score < 1.0 + 0.25 * (ref - 1.0):
            c.status = "suspect"
            c.message = (f"LiDAR depth edges do not line up with this camera's image edges (edge score "
                         f"{c.edge_score:.2f} vs {ref:.2f} for the other cameras): check its extrinsic and intrinsics")


def apply_result(rig: Rig, result: CalibrationResult) -> Rig:
    """The rig with every calibrated LiDAR moved to its estimate (``source = "calibrated"``)."""
    out = rig
    for r in result.lidars:
        out = out.with_sensor_pose(r.lidar_id, np.array(r.rig_T_lidar), source="calibrated")
    return out
