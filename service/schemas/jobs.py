"""Calibration job schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator

from calibbev.rig import Rig
from service.schemas.common import Nanoseconds, Problem, StrictModel, Version
from service.schemas.rigs import RigId

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
SensorId = str


class JobOptions(StrictModel):
    """What the engine is asked to do."""

    lidar_ids: list[SensorId] | None = Field(None, min_length=1, max_length=16,
                                             description="LiDARs to calibrate (default: every LiDAR of the rig)")
    max_frames: int | None = Field(None, ge=1, le=100_000, description=(
        "frames to use at most (default: 50, or the server's CALIBBEV_MAX_FRAMES_PER_JOB if lower)"))
    start_ns: Nanoseconds | None = Field(None, description="MCAP log-time window start (inclusive, ns)")
    end_ns: Nanoseconds | None = Field(None, description="MCAP log-time window end (exclusive, ns)")
    refine: bool = Field(True, description="run the fine (explicit) stage after the coarse one")
    tolerance_ns: int | None = Field(None, ge=0, le=10_000_000_000,
                                     description="image/sweep sync tolerance for MCAP logs (default 50 ms)")

    @model_validator(mode="after")
    def _window(self) -> JobOptions:
        if self.start_ns is not None and self.end_ns is not None and self.end_ns <= self.start_ns:
            raise ValueError("end_ns must be after start_ns")
        return self


class JobCreate(JobOptions):
    """A job over an uploaded MCAP log, with a registry rig (``rig_id`` [+ ``rig_version``]) or an inline ``rig``."""

    upload_id: str = Field(min_length=1, max_length=40)
    rig_id: RigId | None = None
    rig_version: Version | None = None
    rig: Rig | None = None

    @model_validator(mode="after")
    def _one_rig(self) -> JobCreate:
        if (self.rig_id is None) == (self.rig is None):
            raise ValueError("give exactly one of rig_id or rig")
        if self.rig_version is not None and self.rig_id is None:
            raise ValueError("rig_version needs rig_id")
        return self


class FramesJobOptions(StrictModel):
    """The ``options`` part of a multipart frames job (JSON)."""

    lidar_ids: list[SensorId] | None = Field(None, min_length=1, max_length=16)
    max_frames: int | None = Field(None, ge=1, le=100_000, description="as in JobOptions")
    refine: bool = True
    point_fields: Literal[4, 5] = Field(4, description="float32 values per point in .bin clouds (4 KITTI, "
                                                       "5 nuScenes)")


class JobLinks(BaseModel):
    self: str
    result: str | None = None
    cancel: str | None = None
    artifacts: list[str] = Field(default_factory=list)


class JobPublic(BaseModel):
    id: str
    state: JobState
    stage: str = Field(description="what the job is doing: queued, starting, reading, inference, ..., done")
    progress: float = Field(ge=0, le=1)
    cancel_requested: bool
    attempts: int
    max_attempts: int
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    heartbeat_at: datetime | None = None
    duration_s: float | None = Field(None, description="run time of the attempt that finished")
    source: Literal["upload", "frames"]
    rig_id: str | None = None
    rig_version: int | None = None
    rig_name: str
    upload_id: str | None = None
    options: dict[str, Any]
    error: Problem | None = None
    notes: list[str] = Field(default_factory=list, description="what happened to earlier attempts")
    artifacts: list[str] = Field(default_factory=list)
    links: JobLinks


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = None
