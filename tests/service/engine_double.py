"""A stand-in for the CalibBEV engine with the same contract (:class:`calibbev.engine.Engine`), for the service's
tests and benchmark. The tests inject it: ``create_app(settings, engine_factory=DoubleEngine)`` (an in-process
app; the factory crosses the spawn into the embedded worker), ``tests/service/live_app.py`` for a server in its own
process, ``tests/service/celery_double.py`` for a Celery worker. Nothing in ``calibbev/`` or ``service/`` knows it.

It exercises everything the service relies on, without a network: ``load_model`` returns a model with ``info`` and
``card``; ``calibrate`` opens the frame source exactly as the engine does (:func:`calibbev.engine.sources.frames_of`,
so the time window applies), walks the frames in batches of the loaded model's batch size, calls
``progress(stage, fraction)``, checks ``should_cancel()`` between batches (raising :class:`CancelledError`), raises
:class:`NotFoundError` for an unknown LiDAR and :class:`InsufficientDataError` without usable frames, writes one
before/after overlay PNG per camera in the engine's own layout (prior left, estimate right) and returns a valid
:class:`CalibrationResult` built from the rig.

Its "estimate" is the frames' ground-truth rig when they carry one (a simulated log's ``calibbev.rig`` metadata),
else the prior: it checks plumbing, not accuracy.

Knobs, per job in the rig's ``metadata["engine_double"]`` (so a test controls one job without touching the worker
process), or for every job through the constructor (or, for servers the tests start in another process, the
environment):

* ``delay_s`` / ``batch_delay_s`` / ``CALIBBEV_DOUBLE_BATCH_DELAY_S``: sleep per batch (time to cancel or kill a
  running job);
* ``crash_once``: a token; a ``calibrate`` that finds no marker for it in ``state_dir`` (``CALIBBEV_DOUBLE_STATE_DIR``)
  writes one and raises ``RuntimeError`` (a transient failure that the retry gets past). The marker's name is a hash
  of the token: the rig names no path;
* ``load_fail`` / ``CALIBBEV_DOUBLE_LOAD_FAIL``: ``load_model`` raises (an engine that cannot load its checkpoint);
* ``weak_directions`` / ``kept_from_prior``: lists of direction names put in every LiDAR's uncertainty as given (what
  the review page shows for a log that does not pin every direction down).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibbev import __version__
from calibbev.data.frame import Frame
from calibbev.engine.options import CalibrationOptions, InferenceSettings
from calibbev.engine.sources import frames_of
from calibbev.errors import CancelledError, InsufficientDataError, NotFoundError
from calibbev.results import (
    CalibrationResult,
    CameraDiagnostics,
    LidarResult,
    ModelInfo,
    RotTrans,
    Uncertainty,
    pose_fields,
)
from calibbev.rig import Rig

BATCH_DELAY_ENV = "CALIBBEV_DOUBLE_BATCH_DELAY_S"
LOAD_FAIL_ENV = "CALIBBEV_DOUBLE_LOAD_FAIL"
STATE_DIR_ENV = "CALIBBEV_DOUBLE_STATE_DIR"


@dataclass
class DoubleModel:
    info: ModelInfo
    card: dict[str, Any] = field(default_factory=dict)
    batch_size: int = 4


def crash_marker(state_dir: str | Path, token: str) -> Path:
    """Where the double records that the ``crash_once`` knob ``token`` has crashed once."""
    return Path(state_dir) / f"crashed-{hashlib.sha256(token.encode()).hexdigest()[:16]}"


class DoubleEngine:
    """The stand-in engine (see the module docstring). Picklable: it crosses the embedded worker's spawn."""

    def __init__(self, state_dir: str | Path | None = None, batch_delay_s: float | None = None,
                 load_fail: bool | None = None) -> None:
        self.state_dir = str(state_dir) if state_dir is not None else os.environ.get(STATE_DIR_ENV)
        self.batch_delay_s = float(batch_delay_s if batch_delay_s is not None
                                   else os.environ.get(BATCH_DELAY_ENV, "0") or 0)
        self.load_fail = bool(load_fail if load_fail is not None else os.environ.get(LOAD_FAIL_ENV))

    def load_model(self, checkpoint: str | Path | None = None, runtime: InferenceSettings | None = None
                   ) -> DoubleModel:
        if self.load_fail:
            raise RuntimeError(f"engine double: {LOAD_FAIL_ENV} is set")
        sha = hashlib.sha256(str(checkpoint or "engine-double").encode()).hexdigest()
        info = ModelInfo(id=sha[:12], preset="double", version=__version__, checkpoint_sha256=sha)
        return DoubleModel(info, {"engine": "double", "note": "test stand-in, not a trained model"},
                           (runtime or InferenceSettings()).batch_size)

    def calibrate(self, rig: Rig | None, source: Any, options: CalibrationOptions | None = None, *,
                  model: DoubleModel | None = None, progress: Callable[[str, float], None] | None = None,
                  should_cancel: Callable[[], bool] | None = None, artifacts_dir: Path | None = None
                  ) -> CalibrationResult:
        return _calibrate(self, rig, source, options, model=model, progress=progress, should_cancel=should_cancel,
                          artifacts_dir=artifacts_dir)


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


def _delta(a: np.ndarray, b: np.ndarray) -> RotTrans:
    return RotTrans(rot_deg=_angle_deg(a[:3, :3].T @ b[:3, :3]), trans_m=float(np.linalg.norm(a[:3, 3] - b[:3, 3])))


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name)[:64]


def _project(rig: Rig, cam_id: str, cam_T_lidar: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixel coordinates (M, 2) of the points that land in the image."""
    from calibbev.geometry import project_points

    intr = rig.sensor(cam_id).intrinsics
    assert intr is not None
    uv, _, in_front = project_points(intr.K, cam_T_lidar, xyz.astype(np.float64))
    uv, in_front = np.asarray(uv), np.asarray(in_front)
    inside = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    return uv[inside]


def _calibrate(engine: DoubleEngine, rig: Rig | None, source: Any, options: CalibrationOptions | None, *,
               model: DoubleModel | None, progress: Callable[[str, float], None] | None,
               should_cancel: Callable[[], bool] | None, artifacts_dir: Path | None) -> CalibrationResult:
    opts = options or CalibrationOptions()
    rig, frames, _ = frames_of(source, rig)
    say = progress or (lambda stage, fraction: None)
    lidar_ids = list(opts.lidar_ids or [s.id for s in rig.lidars])
    for lid in lidar_ids:
        if lid not in rig.sensor_ids or rig.sensor(lid).type != "lidar":
            raise NotFoundError(f"{lid!r} is not a LiDAR of rig {rig.name!r}")
    knobs = rig.metadata.get("engine_double", {}) if isinstance(rig.metadata.get("engine_double"), dict) else {}
    token = knobs.get("crash_once")
    if token:
        if not engine.state_dir:
            raise RuntimeError(f"engine double: crash_once needs a state dir ({STATE_DIR_ENV})")
        marker = crash_marker(engine.state_dir, str(token))
        if not marker.exists():
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text("crashed once\n")
            raise RuntimeError("engine double: simulated transient failure")
    delay = float(knobs.get("delay_s", engine.batch_delay_s) or 0)
    batch_size = model.batch_size if model is not None else 4
    t0 = time.perf_counter()
    say("reading", 0.0)
    used: list[Frame] = []
    batch: list[Frame] = []
    total = 0

    def run_batch() -> None:  # where the real engine runs the network on a batch
        if should_cancel is not None and should_cancel():
            raise CancelledError("calibration cancelled between batches")
        time.sleep(delay)
        used.extend(batch)
        batch.clear()
        say("inference", min(0.9, len(used) / max(1, opts.max_frames)))

    for frame in frames:
        total += 1
        if all(lid in frame.clouds for lid in lidar_ids) and frame.images:
            batch.append(frame)
        if len(batch) >= batch_size:
            run_batch()
        if len(used) + len(batch) >= opts.max_frames:
            break
    if batch:
        run_batch()
    if should_cancel is not None and should_cancel():  # between the last batch and the aggregation
        raise CancelledError("calibration cancelled between batches")
    if not used:
        raise InsufficientDataError(f"no usable frames for LiDAR(s) {', '.join(lidar_ids)} among {total} read")
    say("aggregating", 0.95)
    gt = next((f.gt_rig for f in used if f.gt_rig is not None), None)
    out_dir = Path(artifacts_dir) if artifacts_dir is not None else None
    artifacts: list[str] = []
    lidars = []
    for lid in lidar_ids:
        prior = rig.base_T(lid)
        est = gt.base_T(lid) if gt is not None and lid in gt.sensor_ids else prior
        T, t, q = pose_fields(est)
        cams = []
        for k, cam in enumerate(rig.cameras):
            cam_T_lidar = np.linalg.inv(rig.base_T(cam.id)) @ est
            counts, cells = [], set()
            for f in used:
                if cam.id not in f.images:
                    continue
                uv = _project(rig, cam.id, cam_T_lidar, f.clouds[lid].xyz)
                counts.append(len(uv))
                assert cam.intrinsics is not None
                cells |= {(int(u * 8 / cam.intrinsics.width), int(v * 8 / cam.intrinsics.height)) for u, v in uv}
            n = float(np.mean(counts)) if counts else 0.0
            overlay = None
            if out_dir is not None:
                name = f"overlay_{_safe(lid)}_{k:02d}_{_safe(cam.id)}.png"
                overlay = _overlay(out_dir, name, rig, cam.id, prior, est,
                                   next((f for f in used if cam.id in f.images), None), lid)
                if overlay:
                    artifacts.append(overlay)
            status = "ok" if n > 0 else "insufficient_data"
            cams.append(CameraDiagnostics(camera_id=cam.id, cam_T_lidar=cam_T_lidar.tolist(), status=status,
                                          message="engine double: no alignment was estimated",
                                          points_in_view=int(n), coverage=len(cells) / 64.0, overlay=overlay))
        d = _delta(est, prior)
        moved = d.rot_deg > 1e-9 or d.trans_m > 1e-12
        verdict = "calibrated" if moved else "confirmed"
        lidars.append(LidarResult(lidar_id=lid, rig_T_lidar=T, translation=t, rotation=q,
                                  uncertainty=Uncertainty(rot_deg=0.0, trans_m=0.0, bound_rot_deg=0.0,
                                                          bound_trans_m=0.0,
                                                          weak_directions=list(knobs.get("weak_directions", [])),
                                                          kept_from_prior=list(knobs.get("kept_from_prior", []))),
                                  prior_rig_T_lidar=prior.tolist(),
                                  delta_from_prior=d, drift=moved and (d.rot_deg > 0.5 or d.trans_m > 0.05),
                                  frames_used=len(used), frames_rejected=total - len(used), cameras=cams,
                                  verdict=verdict, verdict_reason=f"{verdict}: the engine double reports the log's "
                                  "ground truth (or the prior), not an estimate"))
    say("done", 1.0)
    info = model.info if model is not None else engine.load_model().info
    return CalibrationResult(rig_name=rig.name, lidars=lidars, model=info, frames_total=total,
                             timings_s={"total": time.perf_counter() - t0}, artifacts=artifacts,
                             warnings=["computed by the engine double (service tests), not by the CalibBEV model"])


def _overlay(out_dir: Path, name: str, rig: Rig, cam_id: str, prior_rig_T_lidar: np.ndarray,
             est_rig_T_lidar: np.ndarray, frame: Frame | None, lidar_id: str) -> str | None:
    """The engine's overlay of one camera (:func:`calibbev.overlays.side_by_side`: the prior on the left, the
    "estimate" on the right, captions above, a colour bar below), so clients see the artifact as the engine draws it."""
    import cv2

    from calibbev.overlays import camera_views, side_by_side

    if frame is None:
        return None
    (view,) = [v for v in camera_views(rig, frame) if v.camera_id == cam_id]
    img = side_by_side(view, frame.clouds[lidar_id].points, lidar_id, prior_rig_T_lidar, est_rig_T_lidar)
    out_dir.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        return None
    (out_dir / name).write_bytes(png.tobytes())
    return name
