"""``/v1/rigs``: the versioned rig registry, import/export in the formats of calibbev.rig_formats, and applying a
job's result as a new version.

Routes with a ``:verb`` suffix (``/v1/rigs/{rig_id}:export``) are registered before ``/v1/rigs/{rig_id}``: Starlette
matches in order and ``{rig_id}`` would otherwise swallow ``abc:export``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from calibbev.rig_formats import FORMATS, get_format
from service.deps import Cursor, JobsDep, Limit, RigsDep, SettingsDep
from service.schemas.rigs import RIG_ID_PATTERN, RigCreate, RigList, RigPublic, RigUpdate, RigVersionList
from service.security import AdminAccess, ReadAccess, SubmitAccess

router = APIRouter(prefix="/rigs", tags=["rigs"])

ExportFormat = Literal[FORMATS]  # type: ignore[valid-type]
ImportFormat = Literal[tuple(f for f in FORMATS if get_format(f).import_ is not None)]  # type: ignore[valid-type]
RigIdPath = Annotated[str, Path(pattern=RIG_ID_PATTERN)]
VersionQuery = Annotated[int | None, Query(ge=1, le=2**31 - 1, description="a version number (default: the latest)")]
_TEXT_BODY = {"requestBody": {"required": True, "description": "the rig file in the chosen format",
                              "content": {m: {"schema": {"type": "string"}} for m in
                                          ("text/plain", "application/json", "application/yaml",
                                           "application/octet-stream")}}}


def _location(rig: RigPublic) -> dict[str, str]:
    return {"Location": f"/v1/rigs/{rig.rig_id}/versions/{rig.version}"}


@router.post("", operation_id="createRig", status_code=status.HTTP_201_CREATED, response_model=RigPublic)
def create_rig(body: RigCreate, rigs: RigsDep, principal: SubmitAccess, response: Response) -> RigPublic:
    rig = rigs.create(body.rig, body.id, created_by=principal.name)
    response.headers.update(_location(rig))
    return rig


@router.get("", operation_id="listRigs", response_model=RigList)
def list_rigs(rigs: RigsDep, settings: SettingsDep, _: ReadAccess, limit: Limit = 50, cursor: Cursor = None
              ) -> RigList:
    return rigs.list(min(limit, settings.page_max), cursor)


@router.post(":import", operation_id="importRig", status_code=status.HTTP_201_CREATED, response_model=RigPublic,
             openapi_extra=_TEXT_BODY)
async def import_rig(request: Request, rigs: RigsDep, principal: SubmitAccess, response: Response,
                     format: Annotated[ImportFormat, Query(description="the file's format")],
                     rig_id: Annotated[str | None, Query(pattern=RIG_ID_PATTERN, description=(
                         "store as a new version of this rig (created if absent)"))] = None,
                     base_rig_id: Annotated[str | None, Query(pattern=RIG_ID_PATTERN, description=(
                         "the rig that kalibr/autoware/koide files update (default: rig_id)"))] = None,
                     name: Annotated[str | None, Query(min_length=1, max_length=256)] = None) -> RigPublic:
    text = await request.body()

    def work() -> RigPublic:
        existing = rig_id is not None and rigs.exists(rig_id)
        base_id = base_rig_id or (rig_id if existing else None)
        base = rigs.load(base_id)[0] if base_id is not None else None
        rig = rigs.parse_import(text, format, base_rig=base, name=name)
        source = f"import:{format}"
        if existing:
            assert rig_id is not None
            return rigs.add_version(rig_id, rig, source=source, created_by=principal.name)
        return rigs.create(rig, rig_id, source=source, created_by=principal.name)

    rig = await run_in_threadpool(work)
    response.headers.update(_location(rig))
    return rig


@router.get("/{rig_id}:export", operation_id="exportRig", response_class=Response,
            responses={200: {"description": "the rig file", "content": {"application/json": {},
                                                                        "application/yaml": {},
                                                                        "application/xml": {}}}})
def export_rig(rig_id: RigIdPath, rigs: RigsDep, _: ReadAccess,
               format: Annotated[ExportFormat, Query(description="output format")] = "calibbev",
               version: VersionQuery = None) -> Response:
    text, media, filename = rigs.export(rig_id, format, version)
    return Response(text, media_type=media, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


@router.post("/{rig_id}:apply", operation_id="applyJobResult", status_code=status.HTTP_201_CREATED,
             response_model=RigPublic)
def apply_job_result(rig_id: RigIdPath, rigs: RigsDep, jobs: JobsDep, principal: AdminAccess, response: Response,
                     job_id: Annotated[str, Query(min_length=1, max_length=40, description="a succeeded job")]
                     ) -> RigPublic:
    rig = rigs.apply_result(rig_id, job_id, jobs.result(job_id), created_by=principal.name)
    response.headers.update(_location(rig))
    return rig


@router.get("/{rig_id}", operation_id="getRig", response_model=RigPublic)
def get_rig(rig_id: RigIdPath, rigs: RigsDep, _: ReadAccess, version: VersionQuery = None) -> RigPublic:
    return rigs.get(rig_id, version)


@router.put("/{rig_id}", operation_id="updateRig", response_model=RigPublic)
def update_rig(rig_id: RigIdPath, body: RigUpdate, rigs: RigsDep, principal: SubmitAccess, response: Response
               ) -> RigPublic:
    rig = rigs.add_version(rig_id, body.rig, expected_version=body.expected_version, created_by=principal.name)
    response.headers.update(_location(rig))
    return rig


@router.delete("/{rig_id}", operation_id="deleteRig", status_code=status.HTTP_204_NO_CONTENT, response_class=Response)
def delete_rig(rig_id: RigIdPath, rigs: RigsDep, _: AdminAccess) -> Response:
    rigs.delete(rig_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{rig_id}/versions", operation_id="listRigVersions", response_model=RigVersionList)
def list_rig_versions(rig_id: RigIdPath, rigs: RigsDep, _: ReadAccess) -> RigVersionList:
    return rigs.versions(rig_id)


@router.get("/{rig_id}/versions/{version}", operation_id="getRigVersion", response_model=RigPublic)
def get_rig_version(rig_id: RigIdPath, version: Annotated[int, Path(ge=1, le=2**31 - 1)], rigs: RigsDep, _: ReadAccess
                    ) -> RigPublic:
    return rigs.get(rig_id, version)
