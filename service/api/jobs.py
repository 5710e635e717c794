"""``/v1/calibration-jobs``: asynchronous calibration jobs over an upload or uploaded frames."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Header, Path, Query, Response, UploadFile, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from calibbev.results import CalibrationResult
from service.deps import Cursor, JobsDep, Limit, ServicesDep, SettingsDep
from service.ids import ID_PATTERN
from service.jobs.submit import job_location
from service.schemas.jobs import JobCreate, JobList, JobPublic, JobState
from service.schemas.rigs import RIG_ID_PATTERN
from service.security import ReadAccess, SubmitAccess

router = APIRouter(prefix="/calibration-jobs", tags=["calibration-jobs"])

JobIdPath = Annotated[str, Path(pattern=ID_PATTERN, max_length=40)]
IdempotencyKey = Annotated[str | None, Header(alias="Idempotency-Key", max_length=255, description=(
    "replaying a request with the same key returns the same job; the same key with another body is a 422"))]
_REPLAY = {200: {"model": JobPublic, "description": "an Idempotency-Key replay: the job created earlier"}}


def _fast_json(model: JobPublic | JobList) -> Response:
    """Serialise once: the status poll is the hot path, and FastAPI would validate the model a second time against
    ``response_model`` (which still documents the schema)."""
    return Response(model.model_dump_json(), media_type="application/json")


def _created(response: Response, job: JobPublic, created: bool) -> JobPublic:
    response.headers["Location"] = job_location(job.id)
    if not created:
        response.status_code = status.HTTP_200_OK
        response.headers["Idempotent-Replayed"] = "true"
    return job


@router.post("", operation_id="createCalibrationJob", status_code=status.HTTP_202_ACCEPTED, response_model=JobPublic,
             responses=_REPLAY)
def create_job(body: JobCreate, jobs: JobsDep, services: ServicesDep, principal: SubmitAccess, response: Response,
               idempotency_key: IdempotencyKey = None) -> JobPublic:
    job, created = jobs.create_from_upload(body, idempotency_key=idempotency_key, principal=principal.name)
    if created:
        services.metrics.jobs_submitted.labels("upload").inc()
    return _created(response, job, created)


@router.post(":frames", operation_id="createCalibrationJobFromFrames", status_code=status.HTTP_202_ACCEPTED,
             response_model=JobPublic, responses=_REPLAY)
def create_job_from_frames(
    jobs: JobsDep, services: ServicesDep, principal: SubmitAccess, response: Response,
    rig: Annotated[str, Form(description="the rig JSON")],
    files: Annotated[list[UploadFile], File(description=(
        "image (.png/.jpg) and cloud (.bin/.npy/.pcd) files named <sensor_id>__<frame_index>[__<stamp_ns>].<ext>"))],
    options: Annotated[str | None, Form(description="FramesJobOptions as JSON")] = None,
    idempotency_key: IdempotencyKey = None,
) -> JobPublic:
    job, created = jobs.create_from_frames(rig, options, [(f.filename, f.file) for f in files],
                                           idempotency_key=idempotency_key, principal=principal.name)
    if created:
        services.metrics.jobs_submitted.labels("frames").inc()
    return _created(response, job, created)


@router.get("", operation_id="listCalibrationJobs", response_model=JobList)
def list_jobs(jobs: JobsDep, settings: SettingsDep, _: ReadAccess,
              state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
              rig_id: Annotated[str | None, Query(pattern=RIG_ID_PATTERN, description="only jobs of this rig")] = None,
              limit: Limit = 50, cursor: Cursor = None) -> Response:
    return _fast_json(jobs.list(state, rig_id, min(limit, settings.page_max), cursor))


@router.post("/{job_id}:cancel", operation_id="cancelCalibrationJob", status_code=status.HTTP_202_ACCEPTED,
             response_model=JobPublic)
def cancel_job(job_id: JobIdPath, jobs: JobsDep, _: SubmitAccess, response: Response) -> JobPublic:
    job = jobs.cancel(job_id)
    if job.state == "cancelled":
        response.status_code = status.HTTP_200_OK
    return job


@router.get("/{job_id}", operation_id="getCalibrationJob", response_model=JobPublic)
async def get_job(job_id: JobIdPath, jobs: JobsDep, services: ServicesDep, _: ReadAccess) -> Response:
    # The status poll is the hot path. On SQLite the read is a local file read of ~0.1 ms, cheaper than the thread
    # pool hop FastAPI makes for a plain ``def`` route: under 50 pollers, the GIL hand-offs between the event loop and
    # the pool threads cost 2-3x the request's own work and queued requests behind them (docs/BENCHMARKS.md). A
    # network database keeps the thread pool, so a slow server cannot stall the event loop.
    if services.db.is_sqlite:
        return _fast_json(jobs.get(job_id))
    return _fast_json(await run_in_threadpool(jobs.get, job_id))


@router.get("/{job_id}/result", operation_id="getCalibrationResult", response_model=CalibrationResult)
def get_result(job_id: JobIdPath, jobs: JobsDep, _: ReadAccess) -> CalibrationResult:
    return CalibrationResult.model_validate(jobs.result(job_id))


@router.get("/{job_id}/artifacts/{name}", operation_id="getCalibrationArtifact", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}, "application/octet-stream": {}},
                             "description": "the artifact file: an overlay PNG, or the review log review.mcap "
                                            "(application/octet-stream; open it in Foxglove, docs/FOXGLOVE.md)"}})
def get_artifact(job_id: JobIdPath, name: Annotated[str, Path(max_length=255)], jobs: JobsDep, _: ReadAccess
                 ) -> FileResponse:
    path = jobs.artifact_path(job_id, name)
    media = "image/png" if name.lower().endswith(".png") else "application/octet-stream"
    return FileResponse(path, media_type=media, filename=name)
