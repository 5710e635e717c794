"""Everything the routes use, built once per app by :func:`service.app.create_app` (``app.state.services``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from service.core.rigs import RigRegistry
from service.core.uploads import UploadStore
from service.core.workers import WorkerRegistry
from service.db.database import Database
from service.jobs.dispatch import Dispatcher
from service.jobs.local_worker import LocalWorkerSupervisor, Maintenance
from service.jobs.store import JobStore
from service.jobs.submit import JobService
from service.metrics import Metrics
from service.security import ApiKeyAuth, BindGuard
from service.settings import Settings


@dataclass
class Services:
    settings: Settings
    db: Database
    auth: ApiKeyAuth
    metrics: Metrics
    rigs: RigRegistry
    uploads: UploadStore
    store: JobStore
    jobs: JobService
    workers: WorkerRegistry
    dispatcher: Dispatcher
    engine_factory: Any = None  # service.jobs.execute.EngineFactory: what the embedded worker builds
    supervisor: LocalWorkerSupervisor | None = None
    maintenance: Maintenance | None = None
    bind_guard: BindGuard | None = None
