"""The FastAPI application: ``create_app(settings)``.

Run it with ``calibbev serve`` (or ``uvicorn --factory service.app:create_app``). At start the lifespan migrates the
database (``alembic upgrade head``), clears uploads a crash left half-written, and, with ``CALIBBEV_QUEUE=local``,
spawns the embedded worker process and the maintenance thread that watches it and recovers expired leases; at stop
it shuts them down in order. Start-up does not wait for the worker to load its model: ``/readyz`` says when it has.
"""

from __future__ import annotations

import gc
import ipaddress
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool

from calibbev import __version__
from service.api import include_routes
from service.core.rigs import RigRegistry
from service.core.uploads import UploadStore
from service.core.workers import WorkerRegistry
from service.db.database import Database
from service.errors import install_error_handlers, set_private_roots
from service.ids import new_instance_id
from service.jobs.dispatch import make_dispatcher
from service.jobs.execute import EngineFactory
from service.jobs.local_worker import LocalWorkerSupervisor, Maintenance
from service.jobs.store import JobStore
from service.jobs.submit import JobService
from service.metrics import Metrics, MetricsMiddleware
from service.middleware import BodyLimitMiddleware, RequestGuardMiddleware
from service.security import ApiKeyAuth, BindGuard
from service.settings import Settings, get_settings, is_loopback
from service.state import Services

log = logging.getLogger("calibbev.service")

DESCRIPTION = """LiDAR-camera extrinsic calibration for multi-camera rigs (CalibBEV).

Upload an MCAP log (or send a rig and frames), create a calibration job, poll it, fetch the result and overlays.
Errors are RFC 9457 `application/problem+json`. Authenticate with `X-API-Key` when the server has keys configured.
"""


def _configure_logging(level: str) -> None:
    logger = logging.getLogger("calibbev")
    logger.setLevel(level.upper())
    if not logger.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logger.addHandler(handler)


def build_services(settings: Settings, engine_factory: EngineFactory | None = None) -> Services:
    """Everything the routes need (no thread or process is started here). ``engine_factory`` builds the engine in
    the embedded worker (None: the real CalibBEV engine)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    set_private_roots(settings.data_dir)
    db = Database(settings.db_url)
    metrics = Metrics()
    store = JobStore(db, settings.lease_seconds, settings.max_attempts)
    rigs = RigRegistry(db, settings)
    uploads = UploadStore(db, settings, owner=new_instance_id("api"))
    dispatcher = make_dispatcher(settings, store)
    workers = WorkerRegistry(db, stale_after_s=max(3 * settings.heartbeat_interval, 6.0))
    jobs = JobService(settings, store, rigs, uploads, dispatcher)
    metrics.add_job_collector(store.stats)
    auth = ApiKeyAuth(settings)
    return Services(settings=settings, db=db, auth=auth, metrics=metrics, rigs=rigs, uploads=uploads,
                    store=store, jobs=jobs, workers=workers, dispatcher=dispatcher, engine_factory=engine_factory,
                    bind_guard=BindGuard(auth))


def startup(services: Services) -> None:
    s = services.settings
    if not services.auth.enabled and not is_loopback(s.host):
        raise RuntimeError(f"refusing to serve on {s.host} without API keys: set CALIBBEV_API_KEYS, or bind to "
                           "127.0.0.1")
    if s.migrate_on_start:
        services.db.migrate()
    reclaimed = services.store.reclaim_dead_owners()
    if reclaimed:
        log.warning("reclaimed %d jobs of embedded workers that died with their API process: %s", len(reclaimed),
                    ", ".join(f"{j} -> {st}" for j, st in reclaimed))
    services.uploads.sweep_stale()
    if s.uses_embedded_worker:
        services.supervisor = LocalWorkerSupervisor(s, services.store, services.workers, services.engine_factory,
                                                    on_restart=services.metrics.worker_restarts.inc)
        services.supervisor.start()
    services.maintenance = Maintenance(s, services.store, services.dispatcher, services.workers, services.supervisor,
                                       uploads=services.uploads, bind_guard=services.bind_guard)
    services.maintenance.start()
    log.info("CalibBEV service %s ready to serve (database %s, queue %s)", __version__,
             services.db.url.render_as_string(hide_password=True), s.queue)


def shutdown(services: Services) -> None:
    if services.maintenance is not None:
        services.maintenance.stop()
    if services.supervisor is not None:
        services.supervisor.stop()
    services.dispatcher.close()
    services.db.dispose()


def create_app(settings: Settings | None = None, *, engine_factory: EngineFactory | None = None) -> FastAPI:
    """The app for ``settings`` (default: from the environment). ``engine_factory`` (a picklable callable returning
    a :class:`calibbev.engine.Engine`) is what the embedded worker runs jobs with; None is the real CalibBEV engine.
    Tests inject their stand-in here."""
    settings = settings or get_settings()
    _configure_logging(settings.log_level)
    services = build_services(settings, engine_factory)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(startup, services)
        # Objects that live as long as the app (routes, models, settings) move out of the collector's sight, so the
        # full collections that interrupt requests have less to walk (a documented CPython server practice).
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            await run_in_threadpool(shutdown, services)

    app = FastAPI(title="CalibBEV calibration service", version=__version__, description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.services = services
    app.state.auth = services.auth
    app.state.trusted_proxies = [ipaddress.ip_network(p, strict=False) for p in settings.trusted_proxies]
    install_error_handlers(app)
    include_routes(app)

    def limit_for(method: str, path: str) -> tuple[int, str, bool]:
        """(limit, what it is, whether a JSON body is scanned for depth and non-finite numbers)."""
        if path == "/v1/uploads" and method == "POST":
            return settings.max_upload_bytes, "the upload", False
        if path == "/v1/calibration-jobs:frames":
            return settings.max_frames_body_bytes, "the multipart body", False
        return settings.max_body_bytes, "the request body", True

    app.add_middleware(BodyLimitMiddleware, limit_for=limit_for, idle_timeout=settings.upload_idle_timeout_seconds,
                       max_json_depth=settings.max_json_depth)
    app.add_middleware(MetricsMiddleware, metrics=services.metrics)
    app.add_middleware(RequestGuardMiddleware, max_url_bytes=settings.max_url_bytes,
                       max_header_bytes=settings.max_header_bytes,
                       bind_guard=None if services.auth.enabled else services.bind_guard)
    return app
