"""A stand-in for ``calibbev.engine`` with the same contract, for the service's tests and benchmark.

It exercises everything the service relies on, without a network: ``load_model`` returns a model with ``info`` and
``card``; ``calibrate`` walks the frames in batches of ``options.batch_size``, calls ``progress(stage, fraction)``,
checks ``should_cancel()`` between batches (raising :class:`CancelledError`), raises :class:`NotFoundError` for an
unknown LiDAR and :class:`InsufficientDataError` without usable frames, writes one overlay PNG per camera and returns
a valid :class:`CalibrationResult` built from the rig.

Its "estimate" is the frames' ground-truth rig when they carry one (a simulated log's ``calibbev.rig`` metadata),
else the prior: it checks plumbing, not accuracy. Select it with
``CALIBBEV_ENGINE_MODULE=service.testing.engine_double``.

Knobs, per job in the rig's ``metadata["engine_double"]`` (so a test controls one job without touching the
worker process), or for every job in the environment of the worker:

* ``delay_s`` / ``CALIBBEV_DOUBLE_BATCH_DELAY_S``: sleep per batch (time to cancel or kill a running job);
* ``crash_once`` / ``CALIBBEV_DOUBLE_CRASH_ONCE``: a file path; a ``calibrate`` that finds it missing creates it and
  raises ``RuntimeError`` (a transient failure that the retry gets past);
* ``CALIBBEV_DOUBLE_LOAD_FAIL``: ``load_model`` raises (an engine that cannot load its checkpoint).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibbev import __version__
from calibbev.data.frame import Frame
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
CRASH_ONCE_ENV = "CALIBBEV_DOUBLE_CRASH_ONCE"


@dataclass
class CalibrationOptions:
    lidar_ids: list[str] | None = None
    max_frames: int = 50
    start_ns: int | None = None
    end_ns: int | None = None
    refine: bool = True
    batch_size: int = 4
    device: str = "cpu"


@dataclass
class LoadedModel:
    info: ModelInfo
    card: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"


def load_model(checkpoint: str | None = None, device: str = "cpu") -> LoadedModel:
    if os.environ.get(LOAD_FAIL_ENV):
        raise RuntimeError(f"engine double: {LOAD_FAIL_ENV} is set")
    sha = hashlib.sha256((checkpoint or "engine-double").encode()).hexdigest()
    info = ModelInfo(id=sha[:12], preset="double", version=__version__, checkpoint_sha256=sha)
    return LoadedModel(info, {"engine": "double", "note": "test stand-in, not a trained model"}, device)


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


def calibrate(rig: Rig, frames: Iterable[Frame], lidar_id: str | None = None,
              options: CalibrationOptions | None = None, *, model: LoadedModel | None = None,
              progress: Callable[[str, float], None] | None = None, should_cancel: Callable[[], bool] | None = None,
              artifacts_dir: Path | None = None) -> CalibrationResult:
    opts = options or CalibrationOptions()
    say = progress or (lambda stage, fraction: None)
    lidar_ids = list(opts.lidar_ids or ([lidar_id] if lidar_id else [s.id for s in rig.lidars]))
    for lid in lidar_ids:
        if rig.sensor(lid).type != "lidar":
            raise NotFoundError(f"{lid!r} is not a LiDAR of rig {rig.name!r}")
    knobs = rig.metadata.get("engine_double", {}) if isinstance(rig.metadata.get("engine_double"), dict) else {}
    crash = knobs.get("crash_once") or os.environ.get(CRASH_ONCE_ENV)
    if crash and not Path(crash).exists():
        Path(crash).write_text("crashed once\n")
        raise RuntimeError("engine double: simulated transient failure")
    delay = float(knobs.get("delay_s", os.environ.get(BATCH_DELAY_ENV, "0")) or 0)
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
        if len(batch) >= opts.batch_size:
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
                overlay = _overlay(out_dir, name, rig, cam.id, cam_T_lidar,
                                   next((f for f in used if cam.id in f.images), None), lid)
                if overlay:
                    artifacts.append(overlay)
            status = "ok" if n > 0 else "insufficient_data"
            cams.append(CameraDiagnostics(camera_id=cam.id, cam_T_lidar=cam_T_lidar.tolist(), status=status,
                                          message="engine double: no alignment was estimated",
                                          points_in_view=int(n), coverage=len(cells) / 64.0, overlay=overlay))
        d = _delta(est, prior)
        lidars.append(LidarResult(lidar_id=lid, rig_T_lidar=T, translation=t, rotation=q,
                                  uncertainty=Uncertainty(rot_deg=0.0, trans_m=0.0), prior_rig_T_lidar=prior.tolist(),
                                  delta_from_prior=d, drift=d.rot_deg > 0.5 or d.trans_m > 0.05,
                                  frames_used=len(used), frames_rejected=total - len(used), cameras=cams))
    say("done", 1.0)
    info = model.info if model is not None else load_model().info
    return CalibrationResult(rig_name=rig.name, lidars=lidars, model=info, frames_total=total,
                             timings_s={"total": time.perf_counter() - t0}, artifacts=artifacts,
                             warnings=["computed by the engine double (service tests), not by the CalibBEV model"])


def _overlay(out_dir: Path, name: str, rig: Rig, cam_id: str, cam_T_lidar: np.ndarray, frame: Frame | None,
             lidar_id: str) -> str | None:
    import cv2

    if frame is None:
        return None
    img = frame.images[cam_id].image.copy()
    uv = _project(rig, cam_id, cam_T_lidar, frame.clouds[lidar_id].xyz).astype(int)
    img[uv[:, 1], uv[:, 0]] = (255, 0, 0)
    out_dir.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        return None
    (out_dir / name).write_bytes(png.tobytes())
    return name
