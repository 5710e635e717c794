"""FastAPI dependencies, declared once with ``Annotated`` and used by every route module.

They are ``async def`` although they do not await: FastAPI runs a plain ``def`` dependency in the thread pool, and
a thread hop per dependency would cost more than the whole status poll.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Query, Request

from service.core.rigs import RigRegistry
from service.core.uploads import UploadStore
from service.jobs.submit import JobService
from service.settings import Settings
from service.state import Services


async def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


async def _settings(services: ServicesDep) -> Settings:
    return services.settings


async def _rigs(services: ServicesDep) -> RigRegistry:
    return services.rigs


async def _uploads(services: ServicesDep) -> UploadStore:
    return services.uploads


async def _jobs(services: ServicesDep) -> JobService:
    return services.jobs


SettingsDep = Annotated[Settings, Depends(_settings)]
RigsDep = Annotated[RigRegistry, Depends(_rigs)]
UploadsDep = Annotated[UploadStore, Depends(_uploads)]
JobsDep = Annotated[JobService, Depends(_jobs)]

Limit = Annotated[int, Query(ge=1, le=1000, description="page size (capped by CALIBBEV_PAGE_MAX)")]
Cursor = Annotated[str | None, Query(max_length=512, description="next_cursor of the previous page")]
