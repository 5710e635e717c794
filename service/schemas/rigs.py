"""Rig registry schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, Field

from calibbev.rig import Rig
from service.schemas.common import StrictModel, Version

RIG_ID_PATTERN = r"^[a-z0-9][a-z0-9_\-]{0,63}$"
RigId = Annotated[str, Field(pattern=RIG_ID_PATTERN, description="lower-case letters, digits, '-' and '_'")]


class RigCreate(StrictModel):
    """A new rig. Without ``id`` one is generated (``rig_<ULID>`` style, lower-case)."""

    id: RigId | None = None
    rig: Rig


class RigUpdate(StrictModel):
    """A new version of an existing rig. ``expected_version`` (optional) guards against lost updates: the request is
    a 409 unless the rig's latest version is that one."""

    rig: Rig
    expected_version: Version | None = None


class RigSummary(BaseModel):
    id: str
    name: str
    latest_version: int
    created_at: datetime
    updated_at: datetime


class RigVersionSummary(BaseModel):
    rig_id: str
    version: int
    name: str
    sha256: str = Field(description="SHA-256 of the canonical rig JSON")
    created_at: datetime
    source: str = Field(description="'api', 'import:<format>' or 'job'")
    source_job_id: str | None = Field(None, description="the calibration job whose result this version applies")
    base_version: int | None = Field(None, description="the version this one was derived from")
    created_by: str | None = None


class RigPublic(RigVersionSummary):
    """One version of a rig (the latest unless a version was asked for), with the rig JSON."""

    latest_version: int
    rig: Rig


class RigList(BaseModel):
    items: list[RigSummary]
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next page; null on the last")


class RigVersionList(BaseModel):
    items: list[RigVersionSummary]
