"""``/v1/models``: the model the workers loaded, its preset, checkpoint hash and model-card metrics."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import ServicesDep
from service.schemas.models import ModelsPublic
from service.security import ReadAccess

router = APIRouter(prefix="/models", tags=["models"])


@router.get("", operation_id="listModels", response_model=ModelsPublic)
def list_models(services: ServicesDep, _: ReadAccess) -> ModelsPublic:
    only = services.supervisor.worker_id if services.supervisor is not None else None
    return services.workers.models(only=only)
