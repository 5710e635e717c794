"""The asynchronous client (same methods as :class:`calibbev_client.Client`, awaitable)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx

from calibbev_client import _core as c
from calibbev_client import models as m
from calibbev_client.errors import CalibBEVClientError, JobTimeoutError


async def _achunks(path: Path, progress: c.Progress) -> AsyncIterator[bytes]:
    # Small blocking reads (1 MiB) between awaits; the socket write is what takes the time.
    with open(path, "rb") as f:
        while chunk := f.read(c.CHUNK):
            progress.update(len(chunk))
            yield chunk
            await asyncio.sleep(0)
    progress.close()


class AsyncClient:
    """``AsyncClient(url, api_key=None, timeout=30)``; use ``async with``."""

    def __init__(self, url: str | None = None, api_key: str | None = None, *, timeout: float = 30.0,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self.url = c.env_url(url)
        key = c.env_key(api_key)
        headers = {"User-Agent": "calibbev-client/0.1", **({"X-API-Key": key} if key else {})}
        self._http = httpx.AsyncClient(base_url=self.url, headers=headers, timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _run(self, call: c.Call, timeout: float | None = None) -> Any:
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
            response = await self._http.request(call.method, call.path, **kw)
        except httpx.TransportError as exc:
            raise c.transport_error(self.url, exc) from exc
        return c.decode(call, response)

    # -- health and models ---------------------------------------------------------------------------------------------

    async def health(self) -> m.Health:
        return await self._run(c.health())

    async def ready(self) -> m.Readiness:
        r = await self._run(c.ready())
        return m.Readiness.model_validate(r.json())

    async def wait_ready(self, timeout: float = 60.0, interval: float = 0.5) -> m.Readiness:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return await self.ready()
            except CalibBEVClientError:
                if time.monotonic() > deadline:
                    raise
            await asyncio.sleep(interval)

    async def metrics(self) -> str:
        return (await self._run(c.metrics())).text

    async def models(self) -> m.Models:
        return await self._run(c.list_models())

    # -- rigs ----------------------------------------------------------------------------------------------------------

    async def list_rigs(self, limit: int | None = None, cursor: str | None = None) -> m.RigList:
        return await self._run(c.list_rigs(limit, cursor))

    async def iter_rigs(self, page_size: int = 100) -> AsyncIterator[m.RigSummary]:
        cursor = None
        while True:
            page = await self.list_rigs(page_size, cursor)
            for item in page.items:
                yield item
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    async def create_rig(self, rig: dict[str, Any], rig_id: str | None = None) -> m.Rig:
        return await self._run(c.create_rig(rig, rig_id))

    async def get_rig(self, rig_id: str, version: int | None = None) -> m.Rig:
        return await self._run(c.get_rig(rig_id, version))

    async def list_rig_versions(self, rig_id: str) -> m.RigVersionList:
        return await self._run(c.list_rig_versions(rig_id))

    async def update_rig(self, rig_id: str, rig: dict[str, Any], expected_version: int | None = None) -> m.Rig:
        return await self._run(c.update_rig(rig_id, rig, expected_version))

    async def delete_rig(self, rig_id: str) -> None:
        await self._run(c.delete_rig(rig_id))

    async def import_rig(self, text: str | bytes, format: str, rig_id: str | None = None,
                         base_rig_id: str | None = None, name: str | None = None) -> m.Rig:
        return await self._run(c.import_rig(text, format, rig_id, base_rig_id, name))

    async def export_rig(self, rig_id: str, format: str = "calibbev", version: int | None = None) -> str:
        return (await self._run(c.export_rig(rig_id, format, version))).text

    async def apply_job(self, rig_id: str, job_id: str) -> m.Rig:
        return await self._run(c.apply_job(rig_id, job_id))

    # -- uploads -------------------------------------------------------------------------------------------------------

    async def upload(self, path: str | Path, *, progress: bool | Any = False, verify: bool = True,
                     timeout: float | None = None) -> m.Upload:
        p = Path(path)
        size = p.stat().st_size
        sha = c.file_sha256(p) if verify else None
        bar = c.Progress(size, p.name, progress)
        return await self._run(c.upload(_achunks(p, bar), size, p.name, sha), timeout=timeout)

    async def get_upload(self, upload_id: str) -> m.Upload:
        return await self._run(c.get_upload(upload_id))

    async def list_uploads(self, limit: int | None = None, cursor: str | None = None) -> m.UploadList:
        return await self._run(c.list_uploads(limit, cursor))

    async def inspect_upload(self, upload_id: str, rig_id: str | None = None, rig_version: int | None = None
                             ) -> m.UploadInspection:
        return await self._run(c.inspect_upload(upload_id, rig_id, rig_version))

    async def delete_upload(self, upload_id: str) -> None:
        await self._run(c.delete_upload(upload_id))

    # -- jobs ----------------------------------------------------------------------------------------------------------

    async def create_job(self, *, upload_id: str, rig_id: str | None = None, rig_version: int | None = None,
                         rig: dict[str, Any] | None = None, lidar_ids: list[str] | None = None,
                         max_frames: int | None = None, start_ns: int | None = None, end_ns: int | None = None,
                         refine: bool | None = None, tolerance_ns: int | None = None,
                         odometry_frame: str | None = None, camera_stamps: str | None = None,
                         idempotency_key: str | None = None) -> m.Job:
        body = c.job_body(upload_id=upload_id, rig_id=rig_id, rig_version=rig_version, rig=rig, lidar_ids=lidar_ids,
                          max_frames=max_frames, start_ns=start_ns, end_ns=end_ns, refine=refine,
                          tolerance_ns=tolerance_ns, odometry_frame=odometry_frame, camera_stamps=camera_stamps)
        return await self._run(c.create_job(body, idempotency_key))

    async def create_job_from_frames(self, rig: dict[str, Any], files: list[tuple[str, bytes]] | str | Path, *,
                                     options: dict[str, Any] | None = None,
                                     idempotency_key: str | None = None) -> m.Job:
        items = c.frame_files(files) if isinstance(files, (str, Path)) else files
        return await self._run(c.create_job_from_frames(rig, items, options, idempotency_key))

    async def list_jobs(self, state: str | None = None, rig_id: str | None = None, limit: int | None = None,
                        cursor: str | None = None) -> m.JobList:
        return await self._run(c.list_jobs(state, rig_id, limit, cursor))

    async def get_job(self, job_id: str) -> m.Job:
        return await self._run(c.get_job(job_id))

    async def get_result(self, job_id: str) -> m.CalibrationResult:
        return await self._run(c.get_result(job_id))

    async def get_result_json(self, job_id: str) -> dict[str, Any]:
        return (await self._run(c.get_result_json(job_id))).json()

    async def download_artifact(self, job_id: str, name: str, dest: str | Path) -> Path:
        out = Path(dest)
        if out.is_dir():
            out = out / Path(name).name
        out.write_bytes((await self._run(c.get_artifact(job_id, name))).content)
        return out

    async def cancel_job(self, job_id: str) -> m.Job:
        return await self._run(c.cancel_job(job_id))

    async def wait(self, job_id: str, timeout: float = 600.0, *, initial: float = 0.25, factor: float = 1.5,
                   max_interval: float = 5.0, on_update: Any = None) -> m.Job:
        deadline = time.monotonic() + timeout
        for delay in c.backoff(initial, factor, max_interval):
            job = await self.get_job(job_id)
            if on_update is not None:
                on_update(job)
            if job.done:
                return job
            left = deadline - time.monotonic()
            if left <= 0:
                raise JobTimeoutError(job_id, timeout, job.state)
            await asyncio.sleep(min(delay, left))
        raise AssertionError("unreachable")
