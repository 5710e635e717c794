"""Which workers are alive and what model they loaded (the ``workers`` table; read by /readyz and /v1/models).

Workers run in other processes (the embedded one, or Celery workers on other hosts), so they report here: a row on
start, a heartbeat every few seconds, the model's info and card once loaded, or the reason it could not be.
"""

from __future__ import annotations

import os
import socket
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import delete, select, update

from service.db.database import Database
from service.db.models import WorkerRow
from service.db.types import utcnow
from service.schemas.models import ModelPublic, ModelsPublic


class WorkerRegistry:
    def __init__(self, db: Database, stale_after_s: float) -> None:
        self.db = db
        self.stale_after = timedelta(seconds=stale_after_s)

    def register(self, worker_id: str, kind: str, device: str) -> None:
        now = utcnow()
        with self.db.write() as s:
            s.execute(delete(WorkerRow).where(WorkerRow.id == worker_id))
            s.add(WorkerRow(id=worker_id, kind=kind, hostname=socket.gethostname()[:255], pid=os.getpid(),
                            device=device[:32], started_at=now, heartbeat_at=now, model_loaded=False))

    def set_model(self, worker_id: str, info: dict[str, Any] | None, card: dict[str, Any] | None,
                  error: str | None) -> None:
        if error is not None:  # shown by /v1/models and (unauthenticated) /readyz: words, not server paths
            from service.errors import public_text

            error = public_text(error)
        with self.db.write() as s:
            s.execute(update(WorkerRow).where(WorkerRow.id == worker_id).values(
                model_loaded=info is not None, model_info=info, model_card=card, error=error, heartbeat_at=utcnow()))

    def heartbeat(self, worker_id: str, current_job_id: str | None) -> None:
        with self.db.write() as s:
            s.execute(update(WorkerRow).where(WorkerRow.id == worker_id).values(
                heartbeat_at=utcnow(), current_job_id=current_job_id))

    def remove(self, worker_id: str) -> None:
        with self.db.write() as s:
            s.execute(delete(WorkerRow).where(WorkerRow.id == worker_id))

    def prune(self, older_than: timedelta = timedelta(hours=1)) -> None:
        with self.db.write() as s:
            s.execute(delete(WorkerRow).where(WorkerRow.heartbeat_at < utcnow() - older_than))

    def live(self, now: datetime | None = None) -> list[WorkerRow]:
        now = now or utcnow()
        with self.db.read() as s:
            return list(s.scalars(select(WorkerRow).where(WorkerRow.heartbeat_at >= now - self.stale_after)
                                  .order_by(WorkerRow.id)))

    def get(self, worker_id: str) -> WorkerRow | None:
        with self.db.read() as s:
            return s.get(WorkerRow, worker_id)

    def models(self, only: str | None = None) -> ModelsPublic:
        """The distinct models loaded by live workers (``only``: that worker id alone)."""
        rows = [w for w in self.live() if only is None or w.id == only]
        by_sha: dict[tuple[str, str], ModelPublic] = {}
        errors: list[str] = []
        for w in rows:
            if not w.model_loaded or not w.model_info:
                if w.error:
                    errors.append(f"{w.id}: {w.error}")
                continue
            key = (str(w.model_info.get("checkpoint_sha256")), w.device)
            if key in by_sha:
                by_sha[key].workers += 1
            else:
                by_sha[key] = ModelPublic(**w.model_info, card=w.model_card or {}, device=w.device, workers=1)
        return ModelsPublic(loaded=bool(by_sha), models=list(by_sha.values()), errors=errors)


def start_heartbeat(registry: WorkerRegistry, worker_id: str, current_job: Any, interval: float) -> Any:
    """A daemon thread that renews the worker's row every ``interval`` s; returns an Event that stops it.
    ``current_job()`` names the job being run (or None)."""
    import logging
    import threading

    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(interval):
            try:
                registry.heartbeat(worker_id, current_job())
            except Exception as exc:  # keep beating; the database may come back
                logging.getLogger("calibbev.service.worker").warning("worker heartbeat failed: %s", exc)

    threading.Thread(target=loop, name="worker-heartbeat", daemon=True).start()
    return stop
