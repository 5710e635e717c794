"""What the sync and async clients share: one description per endpoint (:class:`Call`), response decoding, upload
chunking with progress, and the back-off schedule of ``wait()``."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from calibbev_client import models as m
from calibbev_client.errors import CalibBEVClientError

T = TypeVar("T", bound=BaseModel)
DEFAULT_URL = "http://127.0.0.1:8000"
CHUNK = 1 << 20
FRAME_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bin", ".npy", ".pcd")


@dataclass
class Call:
    """One HTTP request and how to read its answer (``model`` None: the raw response)."""

    method: str
    path: str
    params: dict[str, Any] | None = None
    json: Any = None
    content: Any = None
    files: Any = None
    data: Any = None
    headers: dict[str, str] = field(default_factory=dict)
    model: type[BaseModel] | None = None


def _params(**kw: Any) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}


def decode(call: Call, response: httpx.Response) -> Any:
    if response.status_code >= 400:
        try:
            body = response.json()
        except ValueError:
            body = None
        raise CalibBEVClientError.from_response(response.status_code, body, response.text)
    if call.model is None:
        return response
    return call.model.model_validate(response.json())


def transport_error(url: str, exc: Exception) -> CalibBEVClientError:
    return CalibBEVClientError(None, "Connection failed", f"{url}: {type(exc).__name__}: {exc}", code="connection")


# ----------------------------------------------------------------------------------------------------------------------
# Endpoints
# ----------------------------------------------------------------------------------------------------------------------


def health() -> Call:
    return Call("GET", "/healthz", model=m.Health)


def ready() -> Call:
    return Call("GET", "/readyz")


def metrics() -> Call:
    return Call("GET", "/metrics")


def list_models() -> Call:
    return Call("GET", "/v1/models", model=m.Models)


def list_rigs(limit: int | None, cursor: str | None) -> Call:
    return Call("GET", "/v1/rigs", params=_params(limit=limit, cursor=cursor), model=m.RigList)


def create_rig(rig: dict[str, Any], rig_id: str | None) -> Call:
    return Call("POST", "/v1/rigs", json={"rig": rig, **({"id": rig_id} if rig_id else {})}, model=m.Rig)


def get_rig(rig_id: str, version: int | None) -> Call:
    path = f"/v1/rigs/{rig_id}" if version is None else f"/v1/rigs/{rig_id}/versions/{version}"
    return Call("GET", path, model=m.Rig)


def list_rig_versions(rig_id: str) -> Call:
    return Call("GET", f"/v1/rigs/{rig_id}/versions", model=m.RigVersionList)


def update_rig(rig_id: str, rig: dict[str, Any], expected_version: int | None) -> Call:
    body: dict[str, Any] = {"rig": rig}
    if expected_version is not None:
        body["expected_version"] = expected_version
    return Call("PUT", f"/v1/rigs/{rig_id}", json=body, model=m.Rig)


def delete_rig(rig_id: str) -> Call:
    return Call("DELETE", f"/v1/rigs/{rig_id}")


def import_rig(text: str | bytes, fmt: str, rig_id: str | None, base_rig_id: str | None, name: str | None) -> Call:
    return Call("POST", "/v1/rigs:import", params=_params(format=fmt, rig_id=rig_id, base_rig_id=base_rig_id,
                                                          name=name),
                content=text.encode() if isinstance(text, str) else text, headers={"Content-Type": "text/plain"},
                model=m.Rig)


def export_rig(rig_id: str, fmt: str, version: int | None) -> Call:
    return Call("GET", f"/v1/rigs/{rig_id}:export", params=_params(format=fmt, version=version))


def apply_job(rig_id: str, job_id: str) -> Call:
    return Call("POST", f"/v1/rigs/{rig_id}:apply", params={"job_id": job_id}, model=m.Rig)


def upload(content: Any, size: int, filename: str | None, sha256: str | None) -> Call:
    headers = {"Content-Type": "application/octet-stream", "Content-Length": str(size)}
    if filename:
        headers["X-Filename"] = filename
    if sha256:
        headers["X-Content-SHA256"] = sha256
    return Call("POST", "/v1/uploads", content=content, headers=headers, model=m.Upload)


def get_upload(upload_id: str) -> Call:
    return Call("GET", f"/v1/uploads/{upload_id}", model=m.Upload)


def list_uploads(limit: int | None, cursor: str | None) -> Call:
    return Call("GET", "/v1/uploads", params=_params(limit=limit, cursor=cursor), model=m.UploadList)


def inspect_upload(upload_id: str, rig_id: str | None, rig_version: int | None) -> Call:
    return Call("GET", f"/v1/uploads/{upload_id}/inspect", params=_params(rig_id=rig_id, rig_version=rig_version),
                model=m.UploadInspection)


def delete_upload(upload_id: str) -> Call:
    return Call("DELETE", f"/v1/uploads/{upload_id}")


def create_job(body: dict[str, Any], idempotency_key: str | None) -> Call:
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    return Call("POST", "/v1/calibration-jobs", json=body, headers=headers, model=m.Job)


def create_job_from_frames(rig: dict[str, Any], files: list[tuple[str, bytes]], options: dict[str, Any] | None,
                           idempotency_key: str | None) -> Call:
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    data = {"rig": json.dumps(rig)}
    if options:
        data["options"] = json.dumps(options)
    parts = [("files", (name, content, "application/octet-stream")) for name, content in files]
    return Call("POST", "/v1/calibration-jobs:frames", data=data, files=parts, headers=headers, model=m.Job)


def list_jobs(state: str | None, rig_id: str | None, limit: int | None, cursor: str | None) -> Call:
    return Call("GET", "/v1/calibration-jobs", params=_params(state=state, rig_id=rig_id, limit=limit, cursor=cursor),
                model=m.JobList)


def get_job(job_id: str) -> Call:
    return Call("GET", f"/v1/calibration-jobs/{job_id}", model=m.Job)


def get_result(job_id: str) -> Call:
    return Call("GET", f"/v1/calibration-jobs/{job_id}/result", model=m.CalibrationResult)


def get_result_json(job_id: str) -> Call:
    return Call("GET", f"/v1/calibration-jobs/{job_id}/result")


def get_artifact(job_id: str, name: str) -> Call:
    return Call("GET", f"/v1/calibration-jobs/{job_id}/artifacts/{name}")


def cancel_job(job_id: str) -> Call:
    return Call("POST", f"/v1/calibration-jobs/{job_id}:cancel", model=m.Job)


def job_body(*, upload_id: str, rig_id: str | None = None, rig_version: int | None = None,
             rig: dict[str, Any] | None = None, lidar_ids: list[str] | None = None, max_frames: int | None = None,
             start_ns: int | None = None, end_ns: int | None = None, refine: bool | None = None,
             tolerance_ns: int | None = None, odometry_frame: str | None = None,
             camera_stamps: str | None = None) -> dict[str, Any]:
    return _params(upload_id=upload_id, rig_id=rig_id, rig_version=rig_version, rig=rig, lidar_ids=lidar_ids,
                   max_frames=max_frames, start_ns=start_ns, end_ns=end_ns, refine=refine, tolerance_ns=tolerance_ns,
                   odometry_frame=odometry_frame, camera_stamps=camera_stamps)


# ----------------------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------------------


def frame_files(folder: str | Path) -> list[tuple[str, bytes]]:
    """The image and cloud files of a frame folder (``<sensor_id>__<frame_index>.<ext>``), sorted by name."""
    out = []
    for p in sorted(Path(folder).iterdir()):
        if p.is_file() and not p.name.startswith(".") and p.name.lower().endswith(FRAME_EXTENSIONS):
            out.append((p.name, p.read_bytes()))
    return out


class Progress:
    """A byte-progress bar: tqdm when it is installed and ``enabled``, else nothing."""

    def __init__(self, total: int, description: str, enabled: bool | Callable[[int], None]) -> None:
        self._bar: Any = None
        self._callback = enabled if callable(enabled) else None
        if enabled is True:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=description,
                                 leave=False)
            except ImportError:
                self._bar = None

    def update(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)
        if self._callback is not None:
            self._callback(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def file_chunks(path: Path, progress: Progress) -> Iterator[bytes]:
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            progress.update(len(chunk))
            yield chunk
    progress.close()


def file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def backoff(initial: float, factor: float, maximum: float) -> Iterator[float]:
    """``initial, initial*factor, ...`` capped at ``maximum`` (the poll intervals of ``wait()``)."""
    delay = initial
    while True:
        yield delay
        delay = min(maximum, delay * factor)


def env_url(url: str | None) -> str:
    return (url or os.environ.get("CALIBBEV_URL") or DEFAULT_URL).rstrip("/")


def env_key(api_key: str | None) -> str | None:
    return api_key or os.environ.get("CALIBBEV_API_KEY") or None
