"""Getting a queued job to a worker.

``local``: nothing to send; the embedded worker polls the table. ``celery``: the API sends the job id with
``send_task`` (the API never imports the worker's code). The database stays the source of truth: a message that is
lost (broker down at submit time, a purged queue, a worker killed after it acked) leaves the job ``queued``, and the
periodic sweep sends it again after ``redispatch_seconds``; a duplicate message is harmless, because claiming is a
compare-and-set on ``state = 'queued'``.
"""

from __future__ import annotations

import logging
from datetime import timedelta
from typing import Any, Protocol

from service.jobs.store import JobStore
from service.settings import Settings

log = logging.getLogger("calibbev.service.dispatch")

TASK_NAME = "calibbev.run_job"


def celery_config(settings: Settings) -> dict[str, Any]:
    """Celery settings shared by the API (sender) and the workers (docs/SERVICE.md, "Execution": acks_late,
    prefetch 1, visibility timeout above the longest job)."""
    return {
        "broker_url": settings.redis_url,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "broker_transport_options": {"visibility_timeout": settings.celery_visibility_timeout_seconds},
        "task_default_queue": settings.celery_queue,
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_backend": None,
        "task_ignore_result": True,
        "worker_hijack_root_logger": False,
        "broker_connection_retry_on_startup": True,
        "task_time_limit": int(settings.job_timeout_seconds + 300),
    }


def make_celery(settings: Settings) -> Any:
    from celery import Celery

    app = Celery("calibbev")
    app.conf.update(celery_config(settings))
    return app


class Dispatcher(Protocol):
    def dispatch(self, job_id: str) -> bool: ...

    def sweep(self) -> int: ...

    def ping(self) -> bool: ...

    def close(self) -> None: ...


class LocalDispatcher:
    """The embedded worker polls the database; there is nothing to send."""

    def dispatch(self, job_id: str) -> bool:
        return True

    def sweep(self) -> int:
        return 0

    def ping(self) -> bool:
        return True

    def close(self) -> None:
        return None


class CeleryDispatcher:
    def __init__(self, settings: Settings, store: JobStore) -> None:
        self.settings = settings
        self.store = store
        self.app = make_celery(settings)

    def dispatch(self, job_id: str) -> bool:
        try:
            self.app.send_task(TASK_NAME, args=[job_id], queue=self.settings.celery_queue, retry=False)
        except Exception as exc:  # broker down: the job stays queued and the sweep sends it later
            log.warning("could not send job %s to Celery (%s); it will be sent again", job_id, exc)
            return False
        self.store.mark_dispatched(job_id)
        return True

    def sweep(self) -> int:
        due = self.store.due_for_dispatch(timedelta(seconds=self.settings.redispatch_seconds))
        return sum(self.dispatch(j) for j in due)

    def ping(self) -> bool:
        try:
            with self.app.connection_for_write() as conn:
                conn.ensure_connection(max_retries=1, timeout=2)
            return True
        except Exception as exc:  # readiness: any failure is "not ready"
            log.warning("broker unreachable: %s", exc)
            return False

    def close(self) -> None:
        try:
            self.app.close()
        except Exception:  # best effort at shutdown
            pass


def make_dispatcher(settings: Settings, store: JobStore) -> Dispatcher:
    return CeleryDispatcher(settings, store) if settings.queue == "celery" else LocalDispatcher()
