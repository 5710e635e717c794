"""The Celery worker for ``CALIBBEV_QUEUE=celery``: ``celery -A service.worker worker --pool solo`` (one per GPU).

The solo pool runs tasks in the main process: no fork after CUDA is initialised (docs/SERVICE.md), and the model is
loaded once, when the worker is ready. ``acks_late`` with prefetch 1 leaves a killed worker's message in Redis, and the
visibility timeout (``CALIBBEV_CELERY_VISIBILITY_TIMEOUT_SECONDS``) is above the job timeout so that a long job is not
delivered twice. Either way the database decides: the task claims the job with a compare-and-set and skips it when
someone else has (a duplicate delivery), and a job whose worker died is requeued by its expired lease and sent again.

The task calls the same :func:`service.jobs.execute.run_job` as the embedded worker, with the engine that
:func:`use_engine` set (the real CalibBEV engine unless a test injects another before the worker starts).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from typing import Any

from celery.signals import worker_ready, worker_shutdown

from service.jobs.dispatch import TASK_NAME, make_celery
from service.jobs.execute import EngineFactory
from service.settings import get_settings

log = logging.getLogger("calibbev.service.worker")

settings = get_settings()
app = make_celery(settings)

_lock = threading.Lock()
_state: dict[str, Any] = {}
_engine_factory: EngineFactory | None = None


def use_engine(factory: EngineFactory | None) -> None:
    """The engine this worker process builds (None: the real one); call it before the worker runs a task."""
    global _engine_factory
    with _lock:
        if "runner" in _state:
            raise RuntimeError("use_engine must be called before the worker runs its first task")
        _engine_factory = factory


def _runtime() -> tuple[Any, Any]:
    """The process's JobRunner and WorkerRegistry (created, registered and model-loaded once)."""
    with _lock:
        if "runner" not in _state:
            from service.core.workers import WorkerRegistry, start_heartbeat
            from service.db.database import Database
            from service.jobs.execute import JobRunner
            from service.jobs.local_worker import load_and_report

            db = Database(settings.db_url)
            worker_id = f"celery-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            registry = WorkerRegistry(db, stale_after_s=3 * settings.heartbeat_interval)
            runner = JobRunner(settings, db, engine_factory=_engine_factory, worker_id=worker_id)
            registry.register(worker_id, "celery", settings.device)
            _state["beat"] = start_heartbeat(registry, worker_id, lambda: runner.current_job,
                                             min(settings.heartbeat_interval, 2.0))
            load_and_report(runner, registry)
            _state.update(runner=runner, registry=registry, db=db)
        return _state["runner"], _state["registry"]


@worker_ready.connect
def _on_ready(**_: Any) -> None:
    _runtime()


@worker_shutdown.connect
def _on_shutdown(**_: Any) -> None:
    if "runner" in _state:
        _state["beat"].set()
        try:
            _state["registry"].remove(_state["runner"].worker_id)
        except Exception:  # exiting anyway
            pass


@app.task(name=TASK_NAME, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def run_calibration_job(job_id: str) -> dict[str, Any]:
    """Claim the job (if it is still queued) and run it."""
    runner, registry = _runtime()
    if not runner.ready:
        from service.jobs.local_worker import load_and_report

        if not load_and_report(runner, registry):
            log.error("job %s left queued: %s", job_id, runner.load_error)
            return {"job_id": job_id, "state": "queued", "skipped": "model not loaded"}
    state = runner.claim_and_run(job_id)
    if state is None:
        log.info("job %s was not claimable (already claimed, cancelled or finished); skipped", job_id)
        return {"job_id": job_id, "skipped": "not queued"}
    return {"job_id": job_id, "state": state}
