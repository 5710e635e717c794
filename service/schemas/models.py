"""Model (checkpoint) schemas."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class ModelPublic(BaseModel):
    id: str = Field(description="checkpoint id (first 12 hex digits of its SHA-256)")
    preset: str
    version: str
    checkpoint_sha256: str
    card: dict[str, Any] = Field(default_factory=dict, description="model-card metrics")
    device: str
    workers: int = Field(description="live workers that have this model loaded")


class ModelsPublic(BaseModel):
    loaded: bool = Field(description="at least one live worker has a model loaded")
    models: list[ModelPublic]
    errors: list[str] = Field(default_factory=list, description="why workers could not load a model")
