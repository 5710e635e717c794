"""HTTP routes, one module per resource; each route is a thin call into the service layer. The review page's routes
(``service.ui``, outside the OpenAPI document) are mounted last."""

from __future__ import annotations

from fastapi import FastAPI

from service.api import health, jobs, models, rigs, uploads
from service.schemas.common import PROBLEM_RESPONSES
from service.ui import router as ui_router


def include_routes(app: FastAPI) -> None:
    """Mount every resource's router on ``app``, each directly (FastAPI matches nested routers level by level, so a
    flat tree is faster), the status poll first since it is the hottest path."""
    app.include_router(jobs.router, prefix="/v1", responses=PROBLEM_RESPONSES)
    app.include_router(health.router)
    for module in (uploads, rigs, models):
        app.include_router(module.router, prefix="/v1", responses=PROBLEM_RESPONSES)
    app.include_router(ui_router)
