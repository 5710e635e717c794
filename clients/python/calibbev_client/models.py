"""Response models of the service (a copy of the small schemas, so that the client does not import calibbev).

They ignore unknown fields, so a newer server does not break an older client.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
FINAL_STATES = ("succeeded", "failed", "cancelled")
#: calibrated: moved, and the held-out evidence says the new pose is better; confirmed: the prior is returned and the
#: data support it; inconclusive: the data cannot decide, the prior is returned unchanged
Verdict = Literal["calibrated", "confirmed", "inconclusive"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="ignore", populate_by_name=True)


class Health(_Model):
    status: str
    version: str


class Readiness(_Model):
    ready: bool
    checks: dict[str, bool]
    detail: dict[str, str] = Field(default_factory=dict)


class RigSummary(_Model):
    id: str
    name: str
    latest_version: int
    created_at: datetime
    updated_at: datetime


class RigVersionSummary(_Model):
    rig_id: str
    version: int
    name: str
    sha256: str
    created_at: datetime
    source: str
    source_job_id: str | None = None
    base_version: int | None = None
    created_by: str | None = None


class Rig(RigVersionSummary):
    latest_version: int
    rig: dict[str, Any]


class RigList(_Model):
    items: list[RigSummary]
    next_cursor: str | None = None


class RigVersionList(_Model):
    items: list[RigVersionSummary]


class Upload(_Model):
    id: str
    filename: str | None = None
    content_type: str
    size_bytes: int
    sha256: str | None = None
    status: str
    created_at: datetime
    inventory: dict[str, Any] | None = None


class UploadList(_Model):
    items: list[Upload]
    next_cursor: str | None = None


class UploadInspection(_Model):
    upload_id: str
    inventory: dict[str, Any]
    rig_source: str
    rig_id: str | None = None
    rig_version: int | None = None
    rig_name: str
    sync: dict[str, Any]


class JobLinks(_Model):
    self: str
    result: str | None = None
    cancel: str | None = None
    artifacts: list[str] = Field(default_factory=list)


class RotTrans(_Model):
    rot_deg: float
    trans_m: float


class LidarSummary(_Model):
    lidar_id: str
    verdict: Verdict | None = None
    drift: bool
    delta_from_prior: RotTrans
    bound: RotTrans | None = None
    suspect_cameras: list[str] = Field(default_factory=list)


class Job(_Model):
    id: str
    state: JobState
    stage: str
    progress: float
    cancel_requested: bool = False
    attempts: int
    max_attempts: int
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    heartbeat_at: datetime | None = None
    duration_s: float | None = None
    source: str
    rig_id: str | None = None
    rig_version: int | None = None
    rig_name: str = ""
    upload_id: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    error: dict[str, Any] | None = None
    notes: list[str] = Field(default_factory=list)
    artifacts: list[str] = Field(default_factory=list)
    summary: list[LidarSummary] | None = None
    links: JobLinks

    @property
    def done(self) -> bool:
        return self.state in FINAL_STATES


class JobList(_Model):
    items: list[Job]
    next_cursor: str | None = None


class Vec3(_Model):
    x: float
    y: float
    z: float


class Quat(_Model):
    qw: float
    qx: float
    qy: float
    qz: float


class CameraDiagnostics(_Model):
    camera_id: str
    cam_T_lidar: list[list[float]]
    status: str
    message: str
    points_in_view: int
    coverage: float
    feature_score: float | None = None
    edge_score: float | None = None
    disagreement: RotTrans | None = None
    overlay: str | None = None
    timing: dict[str, Any] | None = None  # its delay against its stamps (CameraDelay in the result schema)


class LidarResult(_Model):
    lidar_id: str
    rig_T_lidar: list[list[float]]
    translation: Vec3
    rotation: Quat
    uncertainty: dict[str, Any]
    prior_rig_T_lidar: list[list[float]]
    delta_from_prior: RotTrans
    drift: bool
    frames_used: int
    frames_rejected: int
    frames_out_of_range: int = 0  # network estimates beyond the checkpoint's trained range, not used
    cameras: list[CameraDiagnostics]
    verdict: Verdict | None = None  # None only from servers older than result schema 2
    verdict_reason: str = ""
    evidence: dict[str, Any] | None = None
    network_rig_T_lidar: list[list[float]] | None = None
    warnings: list[str] = Field(default_factory=list)

    @property
    def bound(self) -> RotTrans | None:
        """How far from the truth the result may be, as far as the data can tell (None when not stated)."""
        u = self.uncertainty
        if u.get("bound_rot_deg") is None:
            return None
        return RotTrans(rot_deg=u["bound_rot_deg"], trans_m=u["bound_trans_m"])


class ModelInfo(_Model):
    id: str
    preset: str
    version: str
    checkpoint_sha256: str


class CalibrationResult(_Model):
    schema_version: int = 1
    rig_name: str
    lidars: list[LidarResult]
    model: ModelInfo
    timings_s: dict[str, float] = Field(default_factory=dict)
    frames_total: int = 0
    warnings: list[str] = Field(default_factory=list)
    artifacts: list[str] = Field(default_factory=list)

    def lidar(self, lidar_id: str) -> LidarResult:
        for r in self.lidars:
            if r.lidar_id == lidar_id:
                return r
        raise KeyError(lidar_id)


class LoadedModel(ModelInfo):
    card: dict[str, Any] = Field(default_factory=dict)
    device: str
    workers: int


class Models(_Model):
    loaded: bool
    models: list[LoadedModel]
    errors: list[str] = Field(default_factory=list)
