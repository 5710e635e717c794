"""The service's one settings object (pydantic-settings, environment prefix ``CALIBBEV_``; docs/SERVICE.md).

Every knob is an environment variable: ``CALIBBEV_DATA_DIR``, ``CALIBBEV_DATABASE_URL``, ``CALIBBEV_QUEUE``,
``CALIBBEV_API_KEYS`` (JSON), the size limits, lease timings... Complex values (``API_KEYS``) are JSON.
"""

from __future__ import annotations

import hashlib
import ipaddress
import re
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Scope = Literal["read", "submit", "admin"]
SCOPES: tuple[Scope, ...] = ("read", "submit", "admin")
#: Each scope grants the ones before it: admin > submit > read.
IMPLIED_SCOPES: dict[str, frozenset[str]] = {
    "read": frozenset({"read"}),
    "submit": frozenset({"read", "submit"}),
    "admin": frozenset({"read", "submit", "admin"}),
}
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
MiB = 2**20


class ApiKeyConfig(BaseModel):
    """One API key: ``{"name": ..., "key": "plain text"}`` or ``{"name": ..., "sha256": "<hex digest>"}``.

    A plain key is hashed on load and never kept; only the SHA-256 digest is compared (in constant time).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.@\-]+$")
    key: str | None = Field(default=None, min_length=16, repr=False, exclude=True)
    sha256: str | None = None
    scopes: tuple[Scope, ...] = ("read",)

    @model_validator(mode="after")
    def _hash(self) -> ApiKeyConfig:
        if (self.key is None) == (self.sha256 is None):
            raise ValueError(f"API key {self.name!r}: give exactly one of 'key' or 'sha256'")
        if self.sha256 is not None and not _SHA256.match(self.sha256.lower()):
            raise ValueError(f"API key {self.name!r}: 'sha256' must be 64 hex digits")
        digest = self.sha256.lower() if self.sha256 else hashlib.sha256(self.key.encode()).hexdigest()  # type: ignore
        object.__setattr__(self, "sha256", digest)
        object.__setattr__(self, "key", None)  # keep only the hash in memory
        if not self.scopes:
            raise ValueError(f"API key {self.name!r}: needs at least one scope")
        return self

    @property
    def granted(self) -> frozenset[str]:
        out: set[str] = set()
        for s in self.scopes:
            out |= IMPLIED_SCOPES[s]
        return frozenset(out)


class Settings(BaseSettings):
    """Service settings. Sizes are bytes, times seconds."""

    model_config = SettingsConfigDict(env_prefix="CALIBBEV_", extra="ignore", frozen=True)

    # --- storage ------------------------------------------------------------------------------------------------------
    data_dir: Path = Field(Path("var"), description="uploads, job files and the default SQLite database live here")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite:///<data_dir>/calibbev.db "
                                                       "(WAL); postgresql+psycopg://... when deployed")
    migrate_on_start: bool = Field(True, description="run `alembic upgrade head` when the app starts")
    # --- execution ----------------------------------------------------------------------------------------------------
    queue: Literal["local", "celery"] = Field("local", description="local: an embedded worker process polls the "
                                                                   "database; celery: jobs go to Celery workers")
    embedded_worker: bool = Field(True, description="start the embedded worker process (queue=local only)")
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Celery broker (queue=celery)")
    celery_queue: str = Field("calibbev", description="Celery queue name the API sends to and workers consume")
    checkpoint: str | None = Field(None, description="model checkpoint; default: the one shipped in calibbev/weights")
    device: str = Field("cpu", description="torch device of the worker: cpu, cuda, cuda:1...")
    precision: Literal["auto", "fp32", "bf16"] = Field("auto", description="network arithmetic of the engine: auto "
                                                        "= bf16 where the device has native bf16 units, else fp32")
    batch_size: int = Field(4, ge=1, le=256, description="frames per engine batch (GPU memory vs speed); "
                                                         "cancellation is checked between batches")
    lease_seconds: float = Field(60.0, gt=0, description="a running job whose lease is not renewed for this long "
                                                         "is requeued (or failed after max_attempts)")
    heartbeat_seconds: float | None = Field(None, gt=0, description="lease renewal period (default lease/3)")
    max_attempts: int = Field(3, ge=1, le=20, description="attempts per job before it fails")
    poll_seconds: float = Field(0.25, gt=0, description="how often an idle embedded worker looks for jobs")
    worker_nice: int = Field(10, ge=0, le=19, description="niceness the embedded worker adds to its own: model "
                                                          "inference yields the CPU to the API, so status polls stay "
                                                          "fast while a job runs on the same machine (0 = none)")
    job_timeout_seconds: float = Field(3600.0, gt=0, description="a job running longer is stopped and failed")
    celery_visibility_timeout_seconds: int = Field(
        7200, gt=0, description="Redis visibility timeout; must exceed job_timeout_seconds (else double delivery)")
    redispatch_seconds: float = Field(600.0, gt=0, description="a job queued this long without being claimed "
                                                               "is sent to Celery again (lost-message recovery)")
    reaper_seconds: float = Field(2.0, gt=0, description="period of the lease-expiry / re-dispatch sweep")
    # --- HTTP ---------------------------------------------------------------------------------------------------------
    host: str = Field("127.0.0.1", description="bind address of `calibbev serve`")
    port: int = Field(8000, ge=0, le=65535, description="port of `calibbev serve`")
    api_keys: list[ApiKeyConfig] = Field(default_factory=list, description="JSON list of {name, key|sha256, "
                                                                           "scopes}; empty = no auth, loopback only")
    metrics_public: bool = Field(False, description="serve /metrics without an API key")
    log_level: str = Field("info", description="log level of the service loggers")
    # --- limits -------------------------------------------------------------------------------------------------------
    max_body_bytes: int = Field(4 * MiB, gt=0, description="JSON/text request bodies")
    max_upload_bytes: int = Field(8 * 1024 * MiB, gt=0, description="one MCAP upload")
    max_frames_body_bytes: int = Field(1024 * MiB, gt=0, description="one multipart frames request")
    max_file_bytes: int = Field(256 * MiB, gt=0, description="one image or cloud file in a multipart request")
    max_files_per_job: int = Field(1000, gt=0, le=1000, description="files in one multipart frames request")
    max_frames_per_job: int = Field(200, gt=0, description="frames one job may use")
    max_image_side: int = Field(8192, gt=0, description="image width and height, pixels")
    max_points: int = Field(5_000_000, gt=0, description="points in one cloud")
    page_max: int = Field(200, gt=0, description="largest page size of list endpoints")
    max_json_depth: int = Field(32, ge=4, le=256, description="nesting depth of any JSON request body (objects and "
                                                              "arrays), and of a rig's metadata")
    max_metadata_bytes: int = Field(64 * 1024, gt=0, description="a rig's metadata, as compact JSON")
    max_url_bytes: int = Field(8192, ge=256, description="request target (path and query); longer: 414")
    max_header_bytes: int = Field(12 * 1024, ge=1024, description="all request header fields together; more: 431 "
                                  "(uvicorn's h11 parser answers a head over 16 KiB itself, in plain text)")
    upload_idle_timeout_seconds: float = Field(60.0, gt=0, description="a request body that sends nothing for this "
                                               "long is aborted (408) and what it left is removed")
    # --- faults -------------------------------------------------------------------------------------------------------
    min_free_bytes: int = Field(512 * MiB, ge=0, description="free space kept on the data dir's disk: /readyz is "
                                "false below it, and an upload that would go below it is refused (507)")
    upload_heartbeat_seconds: float = Field(5.0, gt=0, description="how often an API process renews the uploads it "
                                            "is receiving")
    upload_stale_seconds: float = Field(60.0, gt=0, description="an upload in progress whose process has not renewed "
                                        "it this long is removed (its process died)")
    trusted_proxies: list[str] = Field(default_factory=list, description="JSON list of addresses or networks "
                                       "(CIDR) of reverse proxies whose X-Forwarded-For names the client")

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return v.expanduser().resolve()

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.celery_visibility_timeout_seconds <= self.job_timeout_seconds:
            raise ValueError("celery_visibility_timeout_seconds must exceed job_timeout_seconds, or Redis delivers a "
                             "long job twice")
        if self.heartbeat_seconds is not None and self.heartbeat_seconds >= self.lease_seconds:
            raise ValueError("heartbeat_seconds must be shorter than lease_seconds")
        if self.upload_stale_seconds <= 2 * self.upload_heartbeat_seconds:
            raise ValueError("upload_stale_seconds must exceed twice upload_heartbeat_seconds")
        for p in self.trusted_proxies:
            try:
                ipaddress.ip_network(p, strict=False)
            except ValueError:
                raise ValueError(f"trusted_proxies: {p!r} is not an IP address or network") from None
        names = [k.name for k in self.api_keys]
        if len(set(names)) != len(names):
            raise ValueError("API key names must be unique")
        return self

    @cached_property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'calibbev.db'}"

    @property
    def heartbeat_interval(self) -> float:
        return self.heartbeat_seconds or self.lease_seconds / 3.0

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    @property
    def uses_embedded_worker(self) -> bool:
        return self.queue == "local" and self.embedded_worker


def is_loopback(host: str) -> bool:
    """True for ``localhost``, ``127.0.0.0/8`` and ``::1`` (the addresses that need no API keys)."""
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def get_settings() -> Settings:
    """Settings from the environment (a fresh object each call; the app keeps the one it was built with)."""
    return Settings()
