"""Running one calibration job: the only place the service calls the calibration engine.

:func:`run_job` is called by the embedded worker (:mod:`service.jobs.local_worker`) and the Celery task
(:mod:`service.worker`) alike, for a job that the caller has claimed (it holds the lease). It builds the frame
source (the uploaded MCAP log or the stored frame files), calls ``calibrate`` with a progress callback that writes
stage/progress to the database and a ``should_cancel`` that reads the cancel flag (and notices a lost lease or the
job timeout), stores the result and the overlay artifacts, and maps failures:

* :class:`CancelledError` -> ``cancelled`` (or ``failed`` with code ``timeout``);
* any other :class:`calibbev.errors.CalibBEVError` (bad input, insufficient data, unknown LiDAR) -> ``failed`` at once
  with that problem: retrying would fail the same way;
* any other exception -> the attempt fails and the job is retried while attempts remain (it may be transient:
  out of memory, a lost device), then ``failed``.

A heartbeat thread renews the lease every ``heartbeat_interval`` while the engine runs.

The engine is injected: :class:`JobRunner` receives an :class:`calibbev.engine.Engine` (the worker process builds it
with the ``engine_factory`` the app was created with; :func:`default_engine` is the real CalibBEV engine, imported
only in the worker so that the API process never loads torch). The job's stored options are parsed back into the
request model they were validated with (:mod:`service.schemas.jobs`), which turns them into the engine's
``CalibrationOptions`` and a frame-source spec. The spec is opened with the engine's own
:func:`calibbev.engine.sources.open_source` (which alone applies its time window) and the opened source is what the
engine gets (``calibrate`` takes specs and opened sources alike), so that the job can read the MCAP pass's sync
report afterwards: a log damaged after upload puts a warning with the frames lost first in the result
(:func:`damage_note`).
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibbev.errors import CalibBEVError, CancelledError, NotFoundError
from service.db.database import Database
from service.errors import error_to_dict, infra_fault, problem_body, public_text, status_of
from service.jobs.store import ClaimedJob, JobStore
from service.settings import Settings

if TYPE_CHECKING:
    from calibbev.engine import Engine, ModelHandle
    from calibbev.engine.sources import FolderSource, McapSource

log = logging.getLogger("calibbev.service.worker")

EngineFactory = Callable[[], "Engine"]


class EngineUnavailable(RuntimeError):
    """The engine cannot be built or its model cannot be loaded."""


def default_engine() -> Engine:
    """The CalibBEV engine (imported here, in the worker process, not at the service's import)."""
    from calibbev.engine import CalibBEVEngine

    return CalibBEVEngine()


def build_engine(factory: EngineFactory | None) -> Engine:
    """``factory()`` (default :func:`default_engine`), with failures as :class:`EngineUnavailable`."""
    try:
        return (factory or default_engine)()
    except Exception as exc:  # an import error (torch missing), a broken install...
        raise EngineUnavailable(f"the calibration engine cannot be built: {type(exc).__name__}: {exc}") from exc


def job_dir(settings: Settings, job_id: str) -> Path:
    return settings.data_dir / "jobs" / job_id


def artifacts_dir(settings: Settings, job_id: str) -> Path:
    return job_dir(settings, job_id) / "artifacts"


@dataclass
class _Lease:
    """Shared between the engine thread and the heartbeat thread."""

    lost: threading.Event = field(default_factory=threading.Event)
    stop: threading.Event = field(default_factory=threading.Event)
    cancel_seen: bool = False


class JobRunner:
    """Holds the engine and the loaded model of one worker process.

    The engine is injected (see the module docstring): an ``engine`` object, or an ``engine_factory`` that
    :meth:`load` calls the first time (default :func:`default_engine`; a failure is reported like a model that does
    not load, and retried). ``stop_requested`` (a callable) lets a shutting-down worker give its job back.
    """

    def __init__(self, settings: Settings, db: Database | None = None, *, engine: Engine | None = None,
                 engine_factory: EngineFactory | None = None, worker_id: str = "worker",
                 stop_requested: Callable[[], bool] | None = None) -> None:
        self.settings = settings
        self.db = db or Database(settings.db_url)
        self.store = JobStore(self.db, settings.lease_seconds, settings.max_attempts)
        self.worker_id = worker_id
        self._engine = engine
        self._engine_factory = engine_factory
        self.model: ModelHandle | None = None
        self.load_error: str | None = None
        self.stop_requested = stop_requested or (lambda: False)
        self.current_job: str | None = None

    # -- engine --------------------------------------------------------------------------------------------------------

    @property
    def engine(self) -> Engine:
        if self._engine is None:
            try:
                self._engine = build_engine(self._engine_factory)
            except EngineUnavailable as exc:
                self.load_error = str(exc)
                raise
        return self._engine

    def load(self) -> ModelHandle:
        """Load the model once (the shipped checkpoint unless ``settings.checkpoint``). Raises EngineUnavailable."""
        if self.model is not None:
            return self.model
        from calibbev.engine.options import InferenceSettings

        s = self.settings
        engine = self.engine
        try:
            t0 = time.perf_counter()
            runtime = InferenceSettings(device=s.device, precision=s.precision, batch_size=s.batch_size)
            self.model = engine.load_model(s.checkpoint, runtime)
            log.info("model %s loaded on %s in %.1f s", getattr(self.model.info, "id", "?"), s.device,
                     time.perf_counter() - t0)
        except Exception as exc:
            self.load_error = f"the model could not be loaded: {type(exc).__name__}: {exc}"
            raise EngineUnavailable(self.load_error) from exc
        self.load_error = None
        return self.model

    @property
    def ready(self) -> bool:
        return self.model is not None

    def model_report(self) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        if self.model is None:
            return None, None
        return self.model.info.model_dump(mode="json"), dict(self.model.card or {})

    # -- one job -------------------------------------------------------------------------------------------------------

    def claim_and_run(self, job_id: str) -> str | None:
        """Claim ``job_id`` (if still queued) and run it; the new state, or None when it was not claimable."""
        job = self.store.claim(job_id, self.worker_id)
        if job is None:
            return None
        return run_job(job.id, runner=self, job=job)

    def run_next(self) -> str | None:
        job = self.store.claim_next(self.worker_id)
        if job is None:
            return None
        return run_job(job.id, runner=self, job=job)


def names_for(settings: Settings, job: ClaimedJob) -> dict[str, str]:
    """The job's server paths and what the client calls them (for its error's words)."""
    names = {str(job_dir(settings, job.id) / "frames"): "the job's frames",
             str(artifacts_dir(settings, job.id)): "the job's artifacts"}
    if job.upload_id:
        names[str(settings.data_dir / "uploads" / f"{job.upload_id}.mcap")] = f"the log of upload {job.upload_id}"
    return names


def damage_note(report: Any, inventory: dict[str, Any] | None, windowed: bool = False) -> str | None:
    """What a damaged log cost the job, in words, or None when the frame pass read the whole log: the reader's own
    account (messages salvaged, chunks skipped) and the frames lost, counted as the reference LiDAR's sweeps that the
    upload's inventory holds and the pass did not see (unknown when the job has a time window)."""
    if report is None or report.complete:
        return None
    lidar = report.reference_lidar
    topic = (report.sensors_matched.get(lidar) or {}).get("topic") if lidar else None
    expected = next((int(t.get("count") or 0) for t in (inventory or {}).get("topics", [])
                     if topic is not None and t.get("name") == topic), None)
    seen = report.sweeps_seen
    if expected is not None and expected >= seen and not windowed:
        lost = f"{expected - seen} of {expected} frames lost (sweeps of {lidar} that could not be read)"
    else:
        lost = f"an unknown number of frames lost ({seen} sweeps of {lidar} read)"
    what = report.warnings[-1] if report.warnings else "the reader met damage"
    return f"the log is damaged: {lost}; the result comes from the frames that could be read ({public_text(what)})"


def source_for(runner: JobRunner, job: ClaimedJob) -> McapSource | FolderSource:
    """The job's frame source: its uploaded MCAP log, or the frame files stored with it (with the server's limits)."""
    from calibbev.data.files import DecodeLimits
    from calibbev.data.mcap_decode import McapLimits
    from service.core.uploads import UploadStore
    from service.schemas.jobs import stored_options

    s = runner.settings
    opts = stored_options(job.source, job.options)
    if job.source == "upload":
        if job.upload_id is None:
            raise NotFoundError("the job's upload was deleted before the job ran")
        path = UploadStore(runner.db, s).require_ready(job.upload_id)
        if not path.exists():
            raise NotFoundError(f"upload {job.upload_id}'s file was deleted before the job ran")
        limits = McapLimits(max_image_width=s.max_image_side, max_image_height=s.max_image_side,
                            max_points=s.max_points)
        return opts.source_spec(path, limits)
    limits = DecodeLimits(max_bytes=s.max_file_bytes, max_image_side=s.max_image_side, max_points=s.max_points)
    return opts.source_spec(job_dir(s, job.id) / "frames", limits)


class _Progress:
    """Writes stage/progress to the database, at most every 0.25 s unless the stage changes."""

    def __init__(self, store: JobStore, job_id: str, owner: str) -> None:
        self.store, self.job_id, self.owner = store, job_id, owner
        self.stage: str | None = None
        self.last = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if stage == self.stage and now - self.last < 0.25 and fraction < 1.0:
            return
        self.stage, self.last = stage, now
        try:
            self.store.set_progress(self.job_id, self.owner, str(stage), float(fraction))
        except Exception as exc:  # progress is advisory; the heartbeat will notice a real database problem
            log.warning("job %s: progress not recorded: %s", self.job_id, exc)


def _heartbeat_loop(store: JobStore, job_id: str, owner: str, interval: float, lease: _Lease) -> None:
    while not lease.stop.wait(interval):
        try:
            hb = store.heartbeat(job_id, owner)
        except Exception as exc:  # a transient database error: try again next period (the lease has slack)
            log.warning("job %s: heartbeat failed: %s", job_id, exc)
            continue
        if not hb.lease_ok:
            log.warning("job %s: lease lost (taken over or cancelled)", job_id)
            lease.lost.set()
            return
        lease.cancel_seen = lease.cancel_seen or hb.cancel_requested


def run_job(job_id: str, *, runner: JobRunner, job: ClaimedJob | None = None) -> str:
    """Run a job the runner's worker has claimed; returns its new state (``lost`` if the lease was lost).

    This is the one function that calls the calibration engine.
    """
    store, settings, owner = runner.store, runner.settings, runner.worker_id
    if job is None or job.id != job_id:
        raise ValueError(f"run_job needs the ClaimedJob of {job_id}")
    lease = _Lease()
    hb = threading.Thread(target=_heartbeat_loop, name=f"heartbeat-{job_id}",
                          args=(store, job_id, owner, settings.heartbeat_interval, lease), daemon=True)
    hb.start()
    runner.current_job = job_id
    deadline = time.monotonic() + settings.job_timeout_seconds
    why_stop: list[str] = []

    def should_cancel() -> bool:
        if lease.lost.is_set():
            why_stop.append("lost")
        elif runner.stop_requested():
            why_stop.append("shutdown")
        elif time.monotonic() > deadline:
            why_stop.append("timeout")
        elif lease.cancel_seen or store.should_stop(job_id, owner):
            why_stop.append("cancel")
        return bool(why_stop)

    t0 = time.perf_counter()
    try:
        model = runner.load()
        from calibbev.data.mcap_log import McapSalvageWarning
        from calibbev.rig import Rig
        from service.schemas.jobs import stored_options

        progress = _Progress(store, job_id, owner)
        progress("reading", 0.0)
        rig = Rig.parse(job.rig_json)
        from calibbev.engine.sources import open_source

        opened = open_source(source_for(runner, job), rig)  # opened here, so that its sync report can be read after
        options = stored_options(job.source, job.options).calibration_options()
        out = artifacts_dir(settings, job_id)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True, exist_ok=True)
        if should_cancel():
            raise CancelledError("cancelled before the engine started")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", McapSalvageWarning)  # the sync report says it; damage_note words it
            result = runner.engine.calibrate(rig, opened, options, model=model, progress=progress,
                                             should_cancel=should_cancel, artifacts_dir=out)
        result_d, artifacts = _check_result(result, out)
        windowed = bool(job.options.get("start_ns") is not None or job.options.get("end_ns") is not None)
        note = damage_note(opened.sync_report, _upload_inventory(runner, job), windowed)
        if note is not None:
            log.warning("job %s: %s", job_id, note)
            result_d["warnings"] = [note, *result_d.get("warnings", [])]
        from service.schemas.jobs import summarise

        ok = store.succeed(job_id, owner, result_d, artifacts, summarise(result_d))
        state = "succeeded" if ok else "lost"
        log.info("job %s %s in %.2f s (attempt %d)", job_id, state, time.perf_counter() - t0, job.attempts)
        return state
    except CancelledError as exc:
        reason = why_stop[0] if why_stop else "cancel"
        if reason == "lost":
            return "lost"
        if reason == "shutdown":
            store.release(job_id, owner, "the worker shut down")
            return "queued"
        if reason == "timeout":
            err = problem_body(500, "timeout", f"the job ran longer than {settings.job_timeout_seconds:g} s "
                                               "(CALIBBEV_JOB_TIMEOUT_SECONDS)")
            return store.fail(job_id, owner, err, retry=False) or "lost"
        log.info("job %s cancelled: %s", job_id, exc.message)
        return "cancelled" if store.mark_cancelled(job_id, owner) else "lost"
    except EngineUnavailable as exc:
        log.error("job %s: %s", job_id, exc)
        err = problem_body(503, "engine-unavailable", f"the calibration engine or its model could not be loaded on "
                                                      f"worker {owner} (its log says why)")
        return store.fail(job_id, owner, err, retry=True) or "lost"
    except CalibBEVError as exc:
        log.info("job %s failed: %s", job_id, exc.message)
        return store.fail(job_id, owner, error_to_dict(exc, names_for(settings, job)), retry=False) or "lost"
    except Exception as exc:
        fault = infra_fault(exc)
        if fault is not None:  # the database or the disk: not the job's fault; another attempt may succeed
            log.warning("job %s: attempt %d met an infrastructure fault: %s: %s", job_id, job.attempts,
                        type(exc).__name__, exc)
            err = problem_body(status_of(fault), fault.code, fault.message)
        else:
            log.exception("job %s: attempt %d failed unexpectedly", job_id, job.attempts)
            err = problem_body(500, "internal-error", f"an internal error ({type(exc).__name__}) stopped the "
                                                      f"attempt; the log of worker {owner} has the details (job "
                                                      f"{job_id})")
        return store.fail(job_id, owner, err, retry=True) or "lost"
    finally:
        lease.stop.set()
        hb.join(timeout=5)
        runner.current_job = None


def _upload_inventory(runner: JobRunner, job: ClaimedJob) -> dict[str, Any] | None:
    if job.source != "upload" or job.upload_id is None:
        return None
    from service.db.models import UploadRow

    try:
        with runner.db.read() as s:
            row = s.get(UploadRow, job.upload_id)
            return dict(row.inventory) if row is not None and row.inventory else None
    except Exception as exc:  # the note then says "an unknown number"
        log.warning("job %s: the upload's inventory could not be read: %s", job.id, exc)
        return None


def _check_result(result: Any, out: Path) -> tuple[dict[str, Any], list[str]]:
    """The result as JSON and the artifact names that really are plain files in ``out``."""
    from calibbev.results import CalibrationResult

    res = result if isinstance(result, CalibrationResult) else CalibrationResult.model_validate(result)
    artifacts = []
    for name in res.artifacts:
        p = out / name
        if Path(name).name == name and not name.startswith(".") and p.is_file():
            artifacts.append(name)
        else:
            log.warning("artifact %r listed by the engine is not a file in the artifacts folder; dropped", name)
    return res.model_dump(mode="json"), artifacts
