"""``/healthz`` (the process answers), ``/readyz`` (database writable, disk room, listening socket, worker, model
[, broker]), ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool

from calibbev import __version__
from service.core.uploads import free_bytes
from service.deps import ServicesDep
from service.errors import RETRY_AFTER_SECONDS, ForbiddenError, infra_fault, problem_response, public_text
from service.schemas.common import Problem
from service.schemas.health import Health, Readiness
from service.security import API_KEY_HEADER, client_of
from service.state import Services

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="getHealth", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok", version=__version__)


def _check_database(services: Services) -> str | None:
    """Why the database cannot take a write now (None: it can). The write is this process's upload heartbeat; a
    failure is tried once more on fresh connections (a pooled connection may still hold a fault that has cleared)."""
    for attempt in (1, 2):
        try:
            services.uploads.heartbeat()
            return None
        except Exception as exc:  # readiness: every failure is "not ready"; the words say which
            fault = infra_fault(exc)
            services.db.on_fault(fault)
            if attempt == 2:
                return fault.message if fault is not None else "the database does not answer a write"
    return None


def _check_disk(services: Services) -> str | None:
    """Why the data dir cannot take files now (None: it can): below the free-space floor, or not writable."""
    s = services.settings
    try:
        free = free_bytes(s.data_dir)
        if free < s.min_free_bytes:
            return (f"{free} bytes free on the data disk, below the floor of {s.min_free_bytes} "
                    "(CALIBBEV_MIN_FREE_BYTES)")
        probe = services.uploads.tmp / f".readyz-{services.uploads.owner}"
        probe.write_bytes(b"ok")
        probe.unlink()
        return None
    except OSError as exc:
        fault = infra_fault(exc)
        return fault.message if fault is not None else f"the data directory cannot be written ({exc.strerror})"


def readiness(services: Services) -> Readiness:
    checks: dict[str, bool] = {}
    detail: dict[str, str] = {}
    refused = services.bind_guard.refusal if services.bind_guard is not None else None
    if refused is not None:
        checks["listen"] = False
        detail["listen"] = refused
    why_db = _check_database(services)
    checks["database"] = why_db is None
    why_disk = _check_disk(services)
    checks["disk"] = why_disk is None
    if why_disk is not None:
        detail["disk"] = why_disk
    if why_db is not None:
        detail["database"] = why_db
        checks["worker"] = checks["model"] = False
        return Readiness(ready=False, checks=checks, detail=detail)
    sup = services.supervisor
    if sup is not None:
        checks["worker"] = sup.alive
        models = services.workers.models(only=sup.worker_id) if sup.alive else None
    else:
        if services.settings.queue == "celery":
            checks["broker"] = services.dispatcher.ping()
            if not checks["broker"]:
                detail["broker"] = f"the Celery broker ({services.settings.redis_url.split('@')[-1]}) does not answer"
        live = services.workers.live()
        checks["worker"] = bool(live)
        models = services.workers.models() if live else None
    if not checks["worker"]:
        detail["worker"] = "no live worker" + (" (the embedded worker is not running)" if sup is not None else "")
    checks["model"] = bool(models and models.loaded)
    if not checks["model"]:
        detail["model"] = public_text("; ".join(models.errors)) if models and models.errors else \
            "no worker has loaded a model yet"
    return Readiness(ready=all(checks.values()), checks=checks, detail=detail)


@router.get("/readyz", operation_id="getReadiness", response_model=Readiness,
            responses={503: {"model": Problem, "description": "not ready",
                             "content": {"application/problem+json": {}}}})
async def readyz(request: Request, services: ServicesDep) -> Response | Readiness:
    r = await run_in_threadpool(readiness, services)
    if r.ready:
        return r
    failing = ", ".join(k for k, v in r.checks.items() if not v)
    return problem_response(503, "service-unavailable", f"not ready: {failing}", request.url.path,
                            headers={"Retry-After": str(RETRY_AFTER_SECONDS)}, checks=r.checks, reasons=r.detail)


@router.get("/metrics", operation_id="getMetrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
def metrics(request: Request, services: ServicesDep) -> Response:
    if not services.settings.metrics_public:
        client, untrusted_proxy = client_of(request, request.app.state.trusted_proxies)
        principal = services.auth.authenticate(request.headers.get(API_KEY_HEADER), client, untrusted_proxy)
        if not principal.has("read"):
            raise ForbiddenError("reading /metrics needs the 'read' scope")
    body, content_type = services.metrics.render()
    return Response(body, media_type=content_type)
