"""``/healthz`` (the process answers), ``/readyz`` (database, worker, model[, broker]), ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool

from calibbev import __version__
from service.deps import ServicesDep
from service.errors import ForbiddenError, problem_response
from service.schemas.common import Problem
from service.schemas.health import Health, Readiness
from service.security import API_KEY_HEADER
from service.state import Services

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="getHealth", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok", version=__version__)


def readiness(services: Services) -> Readiness:
    checks: dict[str, bool] = {}
    detail: dict[str, str] = {}
    checks["database"] = services.db.ping()
    if not checks["database"]:
        detail["database"] = "the database does not answer"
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
        detail["model"] = "; ".join(models.errors) if models and models.errors else "no worker has loaded a model yet"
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
                            checks=r.checks, reasons=r.detail)


@router.get("/metrics", operation_id="getMetrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
def metrics(request: Request, services: ServicesDep) -> Response:
    if not services.settings.metrics_public:
        principal = services.auth.authenticate(request.headers.get(API_KEY_HEADER),
                                               request.client.host if request.client else None)
        if not principal.has("read"):
            raise ForbiddenError("reading /metrics needs the 'read' scope")
    body, content_type = services.metrics.render()
    return Response(body, media_type=content_type)
