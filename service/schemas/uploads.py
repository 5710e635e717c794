"""Upload schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field


class TopicPublic(BaseModel):
    name: str
    schema_name: str = Field(alias="schema", serialization_alias="schema")
    encoding: str
    schema_encoding: str
    count: int
    kind: str | None = None

    model_config = {"populate_by_name": True}


class InventoryPublic(BaseModel):
    """What an MCAP log holds (calibbev.data.mcap_log.Inventory, without the server-side path)."""

    size_bytes: int
    profile: str
    library: str
    summary_present: bool
    topics: list[TopicPublic]
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    message_count: int
    chunk_count: int
    compression: list[str]
    metadata: list[str]
    warnings: list[str]
    complete: bool


class UploadPublic(BaseModel):
    id: str
    filename: str | None = Field(None, description="the name the client gave (X-Filename), metadata only")
    content_type: str
    size_bytes: int
    sha256: str | None
    status: Literal["receiving", "ready"]
    created_at: datetime
    inventory: InventoryPublic | None = None


class UploadList(BaseModel):
    items: list[UploadPublic]
    next_cursor: str | None = None


class UploadInspection(BaseModel):
    """The inventory and a synchronisation dry run of an upload against a rig."""

    upload_id: str
    inventory: InventoryPublic
    rig_source: Literal["registry", "embedded", "drafted"] = Field(
        description="where the rig came from: the registry (rig_id), the log's calibbev.rig metadata, or drafted "
                    "from its camera infos and /tf_static")
    rig_id: str | None = None
    rig_version: int | None = None
    rig_name: str
    sync: dict[str, Any] = Field(description="calibbev.data.mcap_sync.SyncReport: frames synced, skipped and why")
