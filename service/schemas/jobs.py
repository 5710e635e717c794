"""Calibration job schemas."""

from __future__ import annotations

import copy
import typing
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, create_model, model_validator

from calibbev.data.files import DecodeLimits
from calibbev.data.mcap_decode import McapLimits
from calibbev.data.mcap_sync import SyncOptions
from calibbev.engine.options import CalibrationOptions
from calibbev.engine.sources import FolderSource, McapSource, TimeWindow
from calibbev.results import RotTrans, Verdict
from calibbev.rig import Rig
from service.schemas.common import Problem, StrictModel, Version
from service.schemas.rigs import RigId

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
SensorId = str


def _derived(model: type[BaseModel], *names: str) -> dict[str, Any]:
    """Fields of a library model, re-used as they are (type, default, constraints, description): the service
    restates none of them."""
    return {n: (model.model_fields[n].annotation, copy.deepcopy(model.model_fields[n])) for n in names}


#: The engine options a request may set; every other CalibrationOptions field keeps the engine's default.
ENGINE_FIELDS = ("lidar_ids", "max_frames", "refine", "camera_stamps")


class _NullMeansDefault(StrictModel):
    """``null`` for a field that has a default means that default (as clients that send every key expect)."""

    @model_validator(mode="before")
    @classmethod
    def _drop_nulls(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        return {k: v for k, v in data.items()
                if v is not None or k not in cls.model_fields or _admits_none(cls.model_fields[k].annotation)}


def _admits_none(annotation: Any) -> bool:
    return annotation is None or type(None) in typing.get_args(annotation)


_UploadJobFields = create_model(
    "_UploadJobFields", __base__=_NullMeansDefault, **_derived(CalibrationOptions, *ENGINE_FIELDS),
    **_derived(TimeWindow, "start_ns", "end_ns"), **_derived(SyncOptions, "tolerance_ns", "odometry_frame"))

_FramesJobFields = create_model(
    "_FramesJobFields", __base__=_NullMeansDefault, **_derived(CalibrationOptions, *ENGINE_FIELDS),
    **_derived(FolderSource, "point_fields"))


class _EngineOptions:
    """What both job kinds share: the engine's options from the request fields."""

    def calibration_options(self) -> CalibrationOptions:
        return CalibrationOptions(**{k: getattr(self, k) for k in ENGINE_FIELDS})


class JobOptions(_UploadJobFields, _EngineOptions):  # type: ignore[misc, valid-type]
    """What the engine is asked to do with an uploaded MCAP log. The fields are the engine's own
    (``calibbev.engine.CalibrationOptions``), the time window's (``TimeWindow``, MCAP log time) and the
    synchroniser's (``SyncOptions.tolerance_ns`` and ``odometry_frame``), with their defaults and limits.
    ``max_frames`` left out means the engine's default, or this server's ``CALIBBEV_MAX_FRAMES_PER_JOB`` when that
    is lower."""

    @model_validator(mode="after")
    def _window(self) -> JobOptions:
        if self.start_ns is not None and self.end_ns is not None and self.end_ns <= self.start_ns:
            raise ValueError("end_ns must be after start_ns")
        return self

    def source_spec(self, path: Path, limits: McapLimits) -> McapSource:
        """The job's log as the engine's frame source: the window applies to log time, once."""
        return McapSource(path=path, window=TimeWindow(start_ns=self.start_ns, end_ns=self.end_ns),
                          sync=SyncOptions(tolerance_ns=self.tolerance_ns, odometry_frame=self.odometry_frame),
                          limits=limits)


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


class FramesJobOptions(_FramesJobFields, _EngineOptions):  # type: ignore[misc, valid-type]
    """The ``options`` part of a multipart frames job (JSON): the engine's fields as in :class:`JobOptions`, and
    how many float32 values a point has in ``.bin`` clouds (4 KITTI, 5 nuScenes)."""

    def source_spec(self, folder: Path, limits: DecodeLimits) -> FolderSource:
        return FolderSource(path=folder, point_fields=self.point_fields, limits=limits)


def stored_options(source: str, options: dict[str, Any]) -> JobOptions | FramesJobOptions:
    """A job row's ``options`` parsed back into the model they were validated with (``None`` values, which rows
    written by earlier versions hold for unset fields, mean the field's default)."""
    cls = JobOptions if source == "upload" else FramesJobOptions
    data = {k: v for k, v in (options or {}).items() if v is not None or k == "lidar_ids"}
    return cls.model_validate({k: v for k, v in data.items() if k in cls.model_fields})


class LidarSummary(BaseModel):
    """One LiDAR of a finished job at a glance (the result has the rest)."""

    lidar_id: str
    verdict: Verdict | None = Field(None, description="calibrated | confirmed | inconclusive (docs/RESULTS.md)")
    drift: bool
    delta_from_prior: RotTrans
    bound: RotTrans | None = Field(None, description="how far from the truth the result may be, as far as the data "
                                                     "can tell")
    suspect_cameras: list[str] = Field(default_factory=list)


def summarise(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The job's summary from its result (JSON form), one entry per LiDAR."""
    out = []
    for lr in result.get("lidars", []):
        u = lr.get("uncertainty") or {}
        bound = None if u.get("bound_rot_deg") is None else {"rot_deg": u["bound_rot_deg"],
                                                               "trans_m": u["bound_trans_m"]}
        out.append(LidarSummary(lidar_id=lr["lidar_id"], verdict=lr.get("verdict"), drift=lr["drift"],
                                delta_from_prior=lr["delta_from_prior"], bound=bound,
                                suspect_cameras=[c["camera_id"] for c in lr.get("cameras", [])
                                                 if c.get("status") == "suspect"]).model_dump(mode="json"))
    return out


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
    summary: list[LidarSummary] | None = Field(None, description="per LiDAR, once the job has succeeded: verdict, "
                                                                 "drift, change from the prior, bound, suspects")
    links: JobLinks


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = None
