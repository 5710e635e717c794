"""``/v1/uploads``: MCAP logs streamed to disk (raw ``application/octet-stream`` body), inspected, deleted."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from service.deps import Cursor, Limit, RigsDep, ServicesDep, SettingsDep, UploadsDep
from service.errors import UnsupportedMediaTypeError
from service.ids import ID_PATTERN
from service.schemas.rigs import RIG_ID_PATTERN
from service.schemas.uploads import UploadInspection, UploadList, UploadPublic
from service.security import ReadAccess, SubmitAccess

router = APIRouter(prefix="/uploads", tags=["uploads"])

UploadIdPath = Annotated[str, Path(pattern=ID_PATTERN, max_length=40)]
_BINARY_BODY = {"requestBody": {"required": True, "description": "the MCAP file, as the raw request body",
                                "content": {"application/octet-stream": {"schema": {"type": "string",
                                                                                    "format": "binary"}}}}}


@router.post("", operation_id="createUpload", status_code=status.HTTP_201_CREATED, response_model=UploadPublic,
             openapi_extra=_BINARY_BODY)
async def create_upload(
    request: Request, uploads: UploadsDep, services: ServicesDep, principal: SubmitAccess, response: Response,
    x_filename: Annotated[str | None, Header(max_length=1024, description="original file name (metadata)")] = None,
    x_content_sha256: Annotated[str | None, Header(description="expected SHA-256 of the body (hex)")] = None,
) -> UploadPublic:
    content_type = request.headers.get("content-type", "")
    if content_type.split(";")[0].strip().lower() != "application/octet-stream":
        raise UnsupportedMediaTypeError(f"uploads take the raw file as application/octet-stream, got "
                                        f"{content_type or 'no Content-Type'!r}")
    metrics = services.metrics
    declared = request.headers.get("content-length")
    try:
        up = await uploads.receive(request.stream(), content_type="application/octet-stream", filename=x_filename,
                                   expected_sha256=x_content_sha256, created_by=principal.name,
                                   on_bytes=metrics.upload_bytes.inc,
                                   declared_bytes=int(declared) if declared and declared.isdigit() else None)
    except Exception:
        metrics.uploads.labels("rejected").inc()
        raise
    metrics.uploads.labels("ready").inc()
    response.headers["Location"] = f"/v1/uploads/{up.id}"
    return up


@router.get("", operation_id="listUploads", response_model=UploadList)
def list_uploads(uploads: UploadsDep, settings: SettingsDep, _: ReadAccess, limit: Limit = 50,
                 cursor: Cursor = None) -> UploadList:
    return uploads.list(min(limit, settings.page_max), cursor)


@router.get("/{upload_id}", operation_id="getUpload", response_model=UploadPublic)
def get_upload(upload_id: UploadIdPath, uploads: UploadsDep, _: ReadAccess) -> UploadPublic:
    return uploads.get(upload_id)


@router.get("/{upload_id}/inspect", operation_id="inspectUpload", response_model=UploadInspection)
async def inspect_upload(
    upload_id: UploadIdPath, uploads: UploadsDep, rigs: RigsDep, _: ReadAccess,
    rig_id: Annotated[str | None, Query(pattern=RIG_ID_PATTERN, description="sync against this registry rig")] = None,
    rig_version: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
) -> UploadInspection:
    def work() -> UploadInspection:
        rig, version = rigs.load(rig_id, rig_version) if rig_id is not None else (None, None)
        return uploads.inspect(upload_id, rig, rig_id, version)

    return await run_in_threadpool(work)


@router.delete("/{upload_id}", operation_id="deleteUpload", status_code=status.HTTP_204_NO_CONTENT,
               response_class=Response)
def delete_upload(upload_id: UploadIdPath, uploads: UploadsDep, _: SubmitAccess) -> Response:
    uploads.delete(upload_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
