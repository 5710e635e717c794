"""``calibrate``: the stages of the engine in order, for every LiDAR of the rig (docs/ARCHITECTURE.md, "Engine").

1. :mod:`~calibbev.engine.sources` opens the frame source (and alone applies its time window);
2. :mod:`~calibbev.engine.selection` skips unusable frames and keeps at most ``max_frames`` spread evenly;
3. :mod:`~calibbev.engine.inference` preprocesses them and runs the network in batches (coarse, then explicit);
4. :mod:`~calibbev.engine.aggregation` makes one pose of the per-frame estimates, with its spread;
5. :mod:`~calibbev.engine.edges` decides by evidence: the prior, that pose and the edge-alignment solutions are
   scored on held-out frames (:mod:`~calibbev.engine.evidence`), and the verdict (calibrated, confirmed,
   inconclusive) says which is returned; each camera is solved alone and judged on its own held-out frames;
6. :mod:`~calibbev.engine.cameras` gives every camera its diagnostics and status;
7. the drift against the prior (only when calibrated), and the before/after overlays (:mod:`calibbev.overlays`).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibbev.aggregate import residuals
from calibbev.data.frame import Frame
from calibbev.edge_align import LidarEdges
from calibbev.engine.aggregation import aggregate_frames, in_trained_range, own_estimates, range_words
from calibbev.engine.cameras import camera_diagnostics, flag_relative
from calibbev.engine.contract import ModelHandle
from calibbev.engine.edges import (
    MIN_TIMED_CAMERAS,
    EdgeFrame,
    EdgeOutcome,
    edge_frames,
    edge_stage,
    frame_edges,
    no_evidence,
    samples_in_view,
)
from calibbev.engine.inference import (
    FrameInput,
    LoadedModel,
    MovePoints,
    NetworkEstimates,
    Progress,
    ShouldCancel,
    load_model,
    prepare,
    run_network,
)
from calibbev.engine.motion import describe as describe_motion
from calibbev.engine.motion import fill_motion, link_sweeps, sweep_at_cameras
from calibbev.engine.options import CalibrationOptions, InferenceSettings
from calibbev.engine.selection import select_frames, spread_indices
from calibbev.engine.sources import FolderSource, McapSource, OpenedSource, at_working_resolution, frames_of
from calibbev.errors import (
    BadInputError,
    CalibBEVError,
    CancelledError,
    ConflictError,
    InsufficientDataError,
    NotFoundError,
)
from calibbev.results import (
    CalibrationResult,
    CameraDiagnostics,
    FrameRef,
    LidarResult,
    RotTrans,
    Uncertainty,
    pose_fields,
)
from calibbev.rig import Rig


class Timings:
    """Seconds per stage, summed over the LiDARs of a run: ``with timings("inference_s"): ...``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, key: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.add(key, time.perf_counter() - t)

    def add(self, key: str, seconds: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def rounded(self) -> dict[str, float]:
        return {k: round(v, 3) for k, v in self.seconds.items()}


@dataclass
class _Run:
    """What every stage of one calibration shares."""

    lm: LoadedModel
    rig: Rig
    opts: CalibrationOptions
    progress: Progress | None
    should_cancel: ShouldCancel | None
    artifacts_dir: Path | None
    timings: Timings

    def say(self, stage: str, fraction: float) -> None:
        if self.progress is not None:
            self.progress(stage, fraction)

    def check_cancel(self, where: str) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise CancelledError(f"calibration cancelled {where}")


def calibrate(
    rig: Rig | None,
    source: McapSource | FolderSource | OpenedSource | Iterable[Frame],
    options: CalibrationOptions | None = None,
    *,
    model: LoadedModel | None = None,
    progress: Progress | None = None,
    should_cancel: ShouldCancel | None = None,
    artifacts_dir: str | Path | None = None,
) -> CalibrationResult:
    """Estimate ``rig_T_lidar`` of every LiDAR (``options.lidar_ids``, default all) from ``source``.

    ``source`` is a frame-source spec (opened here; an MCAP log may then bring its own rig when ``rig`` is None) or
    frames already in memory. Raises :class:`NotFoundError` for a LiDAR id that is not a LiDAR of the rig,
    :class:`InsufficientDataError` when no frame is usable, :class:`CancelledError` when ``should_cancel()`` turns
    true (checked between batches).
    """
    opts = options or CalibrationOptions()
    timings = Timings()
    t_start = time.perf_counter()
    rig, frames, opened = frames_of(source, rig)
    if not isinstance(rig, Rig):
        raise BadInputError(f"calibrate needs a Rig, got {type(rig).__name__}")
    rig, frames = at_working_resolution(rig, frames, opened, opts.max_image_width)
    if not rig.cameras:
        raise InsufficientDataError(f"rig {rig.name!r} has no cameras")
    lidar_ids = opts.lidar_ids or [s.id for s in rig.lidars]
    for lid in lidar_ids:
        if lid not in rig.sensor_ids or rig.sensor(lid).type != "lidar":
            raise NotFoundError(f"{lid!r} is not a LiDAR of rig {rig.name!r} (LiDARs: "
                                f"{', '.join(s.id for s in rig.lidars) or 'none'})")
    run = _Run(model or load_model(), rig, opts, progress, should_cancel,
               Path(artifacts_dir) if artifacts_dir is not None else None, timings)

    # (a log's pictures decoded only for the frames the selection keeps: reading a long log costs its stamps and
    # sweeps, not every picture)
    with timings("read_s"), (opened.deferred_pictures() if opened is not None else contextlib.nullcontext()):
        sel = select_frames(frames, rig, lidar_ids, opts, progress, should_cancel)
    skipped = {**(opened.skipped if opened is not None else {}), **sel.skipped}
    if not sel.frames:
        why = ", ".join(f"{k}: {v}" for k, v in skipped.items()) or "the source yielded no frames"
        raise InsufficientDataError(f"no usable frames ({sel.seen} read; skipped {why})")
    warnings = list(sel.warnings)
    if skipped:
        warnings.append("skipped frames: " + ", ".join(f"{k} {v}" for k, v in sorted(skipped.items())))

    results, artifacts = [], []
    for lid in lidar_ids:
        res, arts = _calibrate_lidar(run, sel.frames, lid)
        results.append(res)
        artifacts += arts
    result = CalibrationResult(rig_name=rig.name, lidars=results, model=run.lm.info, frames_total=sel.seen,
                               frames=[FrameRef.of(f) for f in sel.frames], warnings=warnings, artifacts=artifacts)
    result.artifacts += _review_log(run, sel.frames, result)
    timings.add("total_s", time.perf_counter() - t_start)
    result.timings_s = timings.rounded()
    run.say("done", 1.0)
    return result


def _calibrate_lidar(run: _Run, frames: list[Frame], lid: str) -> tuple[LidarResult, list[str]]:
    """The stages for one LiDAR; returns its result and the overlay files written."""
    warnings: list[str] = []
    opts = run.opts
    link_sweeps(frames, lid)  # neighbours to register to where the reader gave none (the frames are in time order)
    selected = frames  # the edge stage may use more of them than the network (edge_samples)
    if opts.work_frames is not None:
        frames = [frames[i] for i in spread_indices(len(frames), max(opts.work_frames, opts.edge_frames,
                                                                      opts.per_camera_frames))]
    with run.timings("preprocess_s"):
        inputs = prepare(run.lm, run.rig, frames, lid, run.opts.seed, move=_network_motion(run, frames, lid))
    if not inputs:
        raise InsufficientDataError(f"no frame has a sweep of {lid!r}")
    prior = run.rig.base_T(lid)
    diag_idx = spread_indices(len(inputs), run.opts.per_camera_frames)
    edges, contours = _edge_inputs(run, selected, inputs, lid, warnings)
    # with edge alignment, each camera's own estimate comes from the edges, not from per-camera network passes
    net = _network(run, inputs, diag_idx, per_camera=run.opts.per_camera and not edges, stage="inference")
    with run.timings("aggregate_s"):
        inside = in_trained_range(run.lm, inputs, net.final, run.opts)
        if inside.any():
            agg = aggregate_frames(net.final[inside], run.opts)
        else:  # no estimate to trust: the prior is the network's candidate
            agg = aggregate_frames(np.stack([prior]), run.opts.replace(bootstrap=0))
            agg.used, agg.warnings = 0, []
    out_of_range = int((~inside).sum())
    if out_of_range:
        warnings.append(f"the network's estimate of {out_of_range} of {len(inside)} frames corrects the prior by more "
                        f"than {range_words(run.lm, run.opts)}: not used"
                        + ("; the prior stands in for it" if not inside.any() else ""))
    warnings += agg.warnings
    outcome = _decide(run, edges, agg.pose, prior)
    if outcome.verdict == "inconclusive":
        warnings.append(outcome.reason)
    pose = outcome.pose
    own = _own_estimates(run, inputs, diag_idx, net, bool(edges), outcome)
    with run.timings("diagnostics_s"):
        for i in diag_idx:
            if i not in contours:
                contours[i] = frame_edges(inputs[i].frame, lid)
        cams = [camera_diagnostics(run.lm, run.rig, inputs, diag_idx, net.features, c.id, lid, pose, own.get(c.id),
                                   run.opts, outcome.cameras.get(c.id), contours) for c in run.rig.cameras]
        # a camera whose every edge-frame view was left out for want of its motion has no evidence either way
        used = {c for ef in edges for c in ef.maps}
        for c in cams:
            if c.camera_id not in used and any(c.camera_id in ef.unmoved for ef in edges):
                c.status, c.message = "insufficient_data", (
                    "every image of this camera was captured away from the sweep's instant with the rig's motion "
                    "unknown (no odometry, no usable registration): it cannot be checked")
        flag_relative(cams, run.opts)
    artifacts = _overlays(run, inputs[diag_idx[len(diag_idx) // 2]].frame, lid, prior, pose, cams)
    uncertainty = outcome.uncertainty or agg.uncertainty
    res = _lidar_result(lid, pose, prior, uncertainty, agg.used, agg.rejected, cams, outcome, agg.pose, warnings,
                        run.opts)
    res.frames_out_of_range = out_of_range
    return res, artifacts


def _decide(run: _Run, edges: list[EdgeFrame], pose_net: np.ndarray, prior: np.ndarray) -> EdgeOutcome:
    """The verdict: the candidates scored on held-out frames by the edge objective (calibbev.engine.edges); without
    edge frames nothing can be scored, and the prior stands."""
    if not run.opts.edge_align:
        return no_evidence(prior, "inconclusive: edge alignment is off, so nothing scores the network's estimate "
                                  "against the images; the prior is kept")
    if not edges:
        return no_evidence(prior, "inconclusive: too few LiDAR edge samples to score any pose against the images; "
                                  "the prior is kept")
    run.check_cancel("before edge alignment")
    with run.timings("edge_align_s"):
        outcome = edge_stage(run.rig, edges, pose_net, prior, run.opts)
    run.say("edge_align", 1.0)
    return outcome


def _own_estimates(run: _Run, inputs: list[FrameInput], diag_idx: list[int], net: NetworkEstimates,
                   had_edges: bool, outcome: EdgeOutcome) -> dict[str, np.ndarray]:
    """Each camera's own estimate: from the edge stage when it solved the cameras, else from per-camera network
    passes (run now if the fused pass skipped them because edges were expected)."""
    if not run.opts.per_camera:
        return {}
    if outcome.cameras:
        return outcome.own
    if had_edges:  # the edge stage could not solve the cameras: the network's per-camera passes after all
        sub = _network(run, [inputs[i] for i in diag_idx], list(range(len(diag_idx))), per_camera=True,
                       stage="per_camera")
        net.per_camera = {diag_idx[k]: v for k, v in sub.per_camera.items()}
    return own_estimates(net.per_camera, inputs, [c.id for c in run.rig.cameras])


def _overlays(run: _Run, frame: Frame, lid: str, prior: np.ndarray, pose: np.ndarray,
              cams: list[CameraDiagnostics]) -> list[str]:
    """Before/after overlays of one frame (when asked and given a folder); sets each camera's ``overlay``."""
    if not run.opts.overlays or run.artifacts_dir is None:
        return []
    from calibbev.overlays import write_overlays

    with run.timings("overlays_s"):
        names = write_overlays(run.artifacts_dir, run.rig, frame, lid, prior, pose)
    for c in cams:
        c.overlay = names.get(c.camera_id)
    run.say("overlays", 1.0)
    return sorted(names.values())


def _review_log(run: _Run, frames: list[Frame], result: CalibrationResult) -> list[str]:
    """The Foxglove review log of the result (``review.mcap``, :mod:`calibbev.review_log`) next to the overlays, when
    they are written; a review log that cannot be written is a warning of the result, not a failed calibration."""
    if not run.opts.overlays or run.artifacts_dir is None:
        return []
    from calibbev.review_log import REVIEW_LOG_NAME, write_review_log

    with run.timings("review_log_s"):
        try:
            write_review_log(run.artifacts_dir / REVIEW_LOG_NAME, run.rig, frames, result)
        except CalibBEVError as exc:
            result.warnings.append(f"review log not written: {exc}")
            return []
    return [REVIEW_LOG_NAME]


def _network_motion(run: _Run, frames: list[Frame], lid: str) -> MovePoints | None:
    """How the network's input points of ``lid`` move (:func:`prepare`'s ``move``): each to the capture instant of
    the camera that sees it (:func:`calibbev.engine.motion.sweep_at_cameras`; a rolling sweep's points moved to its
    stamp first), with the motion the edge stage uses (the log's odometry, else one registration per frame, kept in
    its ``meta`` and not repeated). The network fuses every camera over one cloud and was trained on cameras that
    fire at the sweep's instant; at 10 m/s a camera 50 ms off sees the scene half a metre from where the sweep put
    it. None (the points as measured) unless ``network_points`` is ``at_cameras`` and ego-motion is on."""
    opts = run.opts
    if opts.network_points == "measured" or opts.ego_motion == "off":
        return None
    fill_motion(frames, lid, run.rig.base_T(lid), opts.ego_motion, deskew=opts.deskew, base_T=run.rig.base_T,
                shutters=run.rig.rolling_shutters)
    rig, deskew = run.rig, opts.deskew

    def move(frame: Frame, index: np.ndarray) -> np.ndarray | None:
        return sweep_at_cameras(frame, lid, rig, deskew, index)

    return move


def _edge_inputs(run: _Run, selected: list[Frame], inputs: list[FrameInput], lid: str, warnings: list[str]
                 ) -> tuple[list[EdgeFrame], dict[int, LidarEdges]]:
    """The edge frames (image edge maps and LiDAR contour samples), and the contours by input index, which the edge
    score reuses; no edge frames when the stage is off or the sweeps have too few contour samples.

    The frames are ``edge_frames`` spread over the ``selected`` ones, or more (up to ``edge_frames_max``) when those
    hold fewer than ``edge_samples`` depth-edge samples in view at the prior."""
    opts = run.opts
    if not opts.edge_align:
        return [], {}
    with run.timings("edge_align_s"):
        idx = spread_indices(len(selected), opts.edge_frames)
        known = {i: frame_edges(selected[i], lid) for i in idx}
        seen = sum(samples_in_view(run.rig, known[i], lid) for i in idx)
        if seen < opts.edge_samples and len(selected) > len(idx):
            per_frame = max(seen / max(len(idx), 1), 1.0)
            want = min(max(math.ceil(opts.edge_samples / per_frame), opts.edge_frames), opts.edge_frames_max)
            idx = spread_indices(len(selected), max(want, len(idx)))
        chosen = [selected[i] for i in idx]
        # frames captured at the sweep are registered for their velocity where a camera-delay check will use it:
        # the per-camera one (3 cameras or more; calibbev.engine.edges._camera_calls), and the common profile when
        # the stamps are explicitly "checked"
        used = fill_motion(chosen, lid, run.rig.base_T(lid), opts.ego_motion, deskew=opts.deskew,
                           base_T=run.rig.base_T, shutters=run.rig.rolling_shutters,
                           velocity=len(run.rig.cameras) >= MIN_TIMED_CAMERAS or opts.camera_stamps == "checked")
        if (line := describe_motion(used)) is not None:
            warnings.append(line)
        frames = edge_frames(run.rig, chosen, lid, use_motion=opts.ego_motion != "off",
                             samples=[known.get(i) for i in idx], deskew=opts.deskew)
        if unmoved := sum(len(ef.unmoved) for ef in frames):
            total = unmoved + sum(len(ef.maps) for ef in frames)
            warnings.append(f"ego-motion unknown for {unmoved} of {total} edge-frame views (cameras that fire away "
                            "from the sweep's instant, in frames without odometry or a usable registration): left "
                            "out of the edge alignment and the evidence; odometry in the log (/tf) would let them in")
    by_frame = {id(x.frame): k for k, x in enumerate(inputs)}
    contours = {by_frame[id(f)]: ef.samples for f, ef in zip(chosen, frames, strict=True) if id(f) in by_frame}
    n_samples = sum(len(ef.samples) for ef in frames)
    if n_samples < opts.edge_min_samples:
        warnings.append(f"edge alignment skipped: {n_samples} LiDAR edge samples in {len(frames)} frames "
                        f"(need {opts.edge_min_samples}: the sweeps show too few depth contours, or no scan structure "
                        "to find them in)")
        return [], contours
    return frames, contours


def _network(run: _Run, inputs: list[FrameInput], diag_idx: list[int], *, per_camera: bool, stage: str
             ) -> NetworkEstimates:
    """The network over ``inputs``; the fused pass's time goes to ``inference_s``, the per-camera passes' to
    ``per_camera_s``."""
    t = time.perf_counter()
    explicit = run.opts.refine and run.lm.explicit_trained
    net = run_network(run.lm, [x.sample for x in inputs], iterations=run.opts.refine_iterations if explicit else 0,
                      diagnose=set(diag_idx), per_camera=per_camera, should_cancel=run.should_cancel,
                      progress=run.progress, stage=stage)
    run.timings.add("inference_s" if stage == "inference" else "per_camera_s",
                    time.perf_counter() - t - (net.per_camera_s if stage == "inference" else 0.0))
    if stage == "inference":
        run.timings.add("per_camera_s", net.per_camera_s)
    return net


def _lidar_result(lid: str, pose: np.ndarray, prior: np.ndarray, uncertainty: Uncertainty, used: int, rejected: int,
                  cams: list[CameraDiagnostics], outcome: EdgeOutcome, pose_net: np.ndarray, warnings: list[str],
                  opts: CalibrationOptions) -> LidarResult:
    """The LiDAR's result: the estimate, its verdict and evidence, its change against the prior (drift only when
    calibrated, above the thresholds)."""
    rot_prior, trans_prior = residuals(pose[None], prior)
    m, tr, q = pose_fields(pose)
    moved = bool(rot_prior[0] > opts.drift_rot_deg or trans_prior[0] > opts.drift_trans_m)
    return LidarResult(
        lidar_id=lid, rig_T_lidar=m, translation=tr, rotation=q, uncertainty=uncertainty,
        prior_rig_T_lidar=prior.tolist(),
        delta_from_prior=RotTrans(rot_deg=float(rot_prior[0]), trans_m=float(trans_prior[0])),
        drift=outcome.verdict == "calibrated" and moved, frames_used=used, frames_rejected=rejected, cameras=cams,
        verdict=outcome.verdict, verdict_reason=outcome.reason, evidence=outcome.evidence,
        network_rig_T_lidar=pose_net.tolist(), edge_alignment=outcome.report, warnings=warnings)


def apply_result(rig: Rig, result: CalibrationResult) -> Rig:
    """The rig with every LiDAR whose verdict is ``calibrated`` moved to its estimate (``source = "calibrated"``);
    confirmed and inconclusive LiDARs keep their pose and source. (Results of schema 1 carry no verdict: their
    estimates are applied as before.) :class:`NotFoundError` for a LiDAR the rig does not have,
    :class:`ConflictError` when no LiDAR was calibrated: there is nothing to apply."""
    out = rig
    moved = []
    for r in result.lidars:
        if r.lidar_id not in rig.sensor_ids or rig.sensor(r.lidar_id).type != "lidar":
            raise NotFoundError(f"the result calibrated LiDAR {r.lidar_id!r}, which rig {rig.name!r} does not have")
        if r.verdict in ("calibrated", None):
            out = out.with_sensor_pose(r.lidar_id, np.array(r.rig_T_lidar), source="calibrated")
            moved.append(r.lidar_id)
    if not moved:
        verdicts = ", ".join(f"{r.lidar_id}: {r.verdict}" for r in result.lidars)
        raise ConflictError(f"no LiDAR of the result was calibrated ({verdicts}): there is nothing to apply; the "
                            "prior stands")
    return out


class CalibBEVEngine:
    """The real :class:`~calibbev.engine.contract.Engine`: the CalibBEV network plus the stages above."""

    def load_model(self, checkpoint: str | Path | None = None, runtime: InferenceSettings | None = None
                   ) -> LoadedModel:
        return load_model(checkpoint, runtime)

    def calibrate(self, rig: Rig | None, source: McapSource | FolderSource, options: CalibrationOptions, *,
                  model: ModelHandle, progress: Progress | None = None, should_cancel: ShouldCancel | None = None,
                  artifacts_dir: str | Path | None = None) -> CalibrationResult:
        if not isinstance(model, LoadedModel):
            raise BadInputError(f"CalibBEVEngine.calibrate needs a model from its load_model, got "
                                f"{type(model).__name__}")
        return calibrate(rig, source, options, model=model, progress=progress, should_cancel=should_cancel,
                         artifacts_dir=artifacts_dir)
