"""The synchronous client."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx

from calibbev_client import _core as c
from calibbev_client import models as m
from calibbev_client.errors import CalibBEVClientError, JobTimeoutError


class Client:
    """``Client(url, api_key=None, timeout=30)``: one method per endpoint; errors raise CalibBEVClientError.

    ``url`` defaults to ``$CALIBBEV_URL`` (else http://127.0.0.1:8000), ``api_key`` to ``$CALIBBEV_API_KEY``.
    ``transport`` is handed to httpx (tests pass an ASGI or mock transport).
    """

    def __init__(self, url: str | None = None, api_key: str | None = None, *, timeout: float = 30.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        self.url = c.env_url(url)
        key = c.env_key(api_key)
        headers = {"User-Agent": "calibbev-client/0.1", **({"X-API-Key": key} if key else {})}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _run(self, call: c.Call, timeout: float | None = None) -> Any:
        kw: dict[str, Any] = {"params": call.params, "headers": call.headers or None}
        if call.json is not None:
            kw["json"] = call.json
        if call.content is not None:
            kw["content"] = call.content
        if call.files is not None:
            kw["files"] = call.files
            kw["data"] = call.data
        if timeout is not None:
            kw["timeout"] = timeout
        try:
            response = self._http.request(call.method, call.path, **kw)
        except httpx.TransportError as exc:
            raise c.transport_error(self.url, exc) from exc
        return c.decode(call, response)

    # -- health and models ---------------------------------------------------------------------------------------------

    def health(self) -> m.Health:
        return self._run(c.health())

    def ready(self) -> m.Readiness:
        """Readiness; raises CalibBEVClientError (503) when not ready."""
        r = self._run(c.ready())
        return m.Readiness.model_validate(r.json())

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.5) -> m.Readiness:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.ready()
            except CalibBEVClientError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(interval)

    def metrics(self) -> str:
        return self._run(c.metrics()).text

    def models(self) -> m.Models:
        return self._run(c.list_models())

    # -- rigs ----------------------------------------------------------------------------------------------------------

    def list_rigs(self, limit: int | None = None, cursor: str | None = None) -> m.RigList:
        return self._run(c.list_rigs(limit, cursor))

    def iter_rigs(self, page_size: int = 100) -> Any:
        cursor = None
        while True:
            page = self.list_rigs(page_size, cursor)
            yield from page.items
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    def create_rig(self, rig: dict[str, Any], rig_id: str | None = None) -> m.Rig:
        return self._run(c.create_rig(rig, rig_id))

    def get_rig(self, rig_id: str, version: int | None = None) -> m.Rig:
        return self._run(c.get_rig(rig_id, version))

    def list_rig_versions(self, rig_id: str) -> m.RigVersionList:
        return self._run(c.list_rig_versions(rig_id))

    def update_rig(self, rig_id: str, rig: dict[str, Any], expected_version: int | None = None) -> m.Rig:
        return self._run(c.update_rig(rig_id, rig, expected_version))

    def delete_rig(self, rig_id: str) -> None:
        self._run(c.delete_rig(rig_id))

    def import_rig(self, text: str | bytes, format: str, rig_id: str | None = None, base_rig_id: str | None = None,
                   name: str | None = None) -> m.Rig:
        return self._run(c.import_rig(text, format, rig_id, base_rig_id, name))

    def export_rig(self, rig_id: str, format: str = "calibbev", version: int | None = None) -> str:
        return self._run(c.export_rig(rig_id, format, version)).text

    def apply_job(self, rig_id: str, job_id: str) -> m.Rig:
        """Store a succeeded job's LiDAR estimates as a new version of the rig."""
        return self._run(c.apply_job(rig_id, job_id))

    # -- uploads -------------------------------------------------------------------------------------------------------

    def upload(self, path: str | Path, *, progress: bool | Any = False, verify: bool = True,
               timeout: float | None = None) -> m.Upload:
        """Stream a file to ``POST /v1/uploads`` (never read whole into memory). ``verify`` sends its SHA-256 so the
        server checks what it received; ``progress`` shows a tqdm bar (True) or calls ``progress(n_bytes)``."""
        p = Path(path)
        size = p.stat().st_size
        sha = c.file_sha256(p) if verify else None
        bar = c.Progress(size, p.name, progress)
        return self._run(c.upload(c.file_chunks(p, bar), size, p.name, sha), timeout=timeout)

    def get_upload(self, upload_id: str) -> m.Upload:
        return self._run(c.get_upload(upload_id))

    def list_uploads(self, limit: int | None = None, cursor: str | None = None) -> m.UploadList:
        return self._run(c.list_uploads(limit, cursor))

    def inspect_upload(self, upload_id: str, rig_id: str | None = None, rig_version: int | None = None
                       ) -> m.UploadInspection:
        return self._run(c.inspect_upload(upload_id, rig_id, rig_version))

    def delete_upload(self, upload_id: str) -> None:
        self._run(c.delete_upload(upload_id))

    # -- jobs ----------------------------------------------------------------------------------------------------------

    def create_job(self, *, upload_id: str, rig_id: str | None = None, rig_version: int | None = None,
                   rig: dict[str, Any] | None = None, lidar_ids: list[str] | None = None,
                   max_frames: int | None = None, start_ns: int | None = None, end_ns: int | None = None,
                   refine: bool | None = None, tolerance_ns: int | None = None,
                   odometry_frame: str | None = None, camera_stamps: str | None = None,
                   idempotency_key: str | None = None) -> m.Job:
        """``camera_stamps``: "checked" (tested against a moving log), "trusted", or "auto" (the server's default:
        trusted when every camera of the rig declares ``stamp_source`` "exposure")."""
        body = c.job_body(upload_id=upload_id, rig_id=rig_id, rig_version=rig_version, rig=rig, lidar_ids=lidar_ids,
                          max_frames=max_frames, start_ns=start_ns, end_ns=end_ns, refine=refine,
                          tolerance_ns=tolerance_ns, odometry_frame=odometry_frame, camera_stamps=camera_stamps)
        return self._run(c.create_job(body, idempotency_key))

    def create_job_from_frames(self, rig: dict[str, Any], files: list[tuple[str, bytes]] | str | Path, *,
                               options: dict[str, Any] | None = None, idempotency_key: str | None = None) -> m.Job:
        """``files``: ``[(name, bytes)]`` named ``<sensor_id>__<frame_index>.<ext>``, or a folder of such files."""
        items = c.frame_files(files) if isinstance(files, (str, Path)) else files
        return self._run(c.create_job_from_frames(rig, items, options, idempotency_key))

    def list_jobs(self, state: str | None = None, rig_id: str | None = None, limit: int | None = None,
                  cursor: str | None = None) -> m.JobList:
        return self._run(c.list_jobs(state, rig_id, limit, cursor))

    def iter_jobs(self, state: str | None = None, rig_id: str | None = None, page_size: int = 100) -> Any:
        cursor = None
        while True:
            page = self.list_jobs(state, rig_id, page_size, cursor)
            yield from page.items
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    def get_job(self, job_id: str) -> m.Job:
        return self._run(c.get_job(job_id))

    def get_result(self, job_id: str) -> m.CalibrationResult:
        return self._run(c.get_result(job_id))

    def get_result_json(self, job_id: str) -> dict[str, Any]:
        return self._run(c.get_result_json(job_id)).json()

    def download_artifact(self, job_id: str, name: str, dest: str | Path) -> Path:
        """Write an artifact (e.g. an overlay PNG) to ``dest`` (a file, or a folder to put it in)."""
        out = Path(dest)
        if out.is_dir():
            out = out / Path(name).name
        out.write_bytes(self._run(c.get_artifact(job_id, name)).content)
        return out

    def cancel_job(self, job_id: str) -> m.Job:
        return self._run(c.cancel_job(job_id))

    def wait(self, job_id: str, timeout: float = 600.0, *, initial: float = 0.25, factor: float = 1.5,
             max_interval: float = 5.0, on_update: Any = None) -> m.Job:
        """Poll until the job is succeeded, failed or cancelled (exponential back-off); JobTimeoutError after
        ``timeout`` s. ``on_update(job)`` is called at every poll."""
        deadline = time.monotonic() + timeout
        for delay in c.backoff(initial, factor, max_interval):
            job = self.get_job(job_id)
            if on_update is not None:
                on_update(job)
            if job.done:
                return job
            left = deadline - time.monotonic()
            if left <= 0:
                raise JobTimeoutError(job_id, timeout, job.state)
            time.sleep(min(delay, left))
        raise AssertionError("unreachable")
