"""Job submission and read-out for the API: validation, idempotency, storage of uploaded frames, public views."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any, BinaryIO

from pydantic import ValidationError

from calibbev.errors import BadInputError, ConflictError, NotFoundError
from calibbev.rig import Rig
from service.core.rigs import RigRegistry
from service.core.uploads import UploadStore
from service.errors import validation_errors
from service.ids import is_id, new_id
from service.jobs.dispatch import Dispatcher
from service.jobs.execute import artifacts_dir, job_dir
from service.jobs.frames import MANIFEST, FrameFilesValidator
from service.jobs.store import Idempotency, JobStore
from service.middleware import json_body_problem
from service.schemas.jobs import FramesJobOptions, JobCreate, JobLinks, JobList, JobOptions, JobPublic
from service.settings import Settings

log = logging.getLogger("calibbev.service.jobs")

MAX_IDEMPOTENCY_KEY = 255
MAX_TOLERANCE_NS = 10_000_000_000  # image/sweep sync tolerance a request may ask for (10 s)


def request_hash(kind: str, payload: Any) -> str:
    return hashlib.sha256(json.dumps([kind, payload], sort_keys=True, separators=(",", ":"), default=str)
                          .encode()).hexdigest()


def job_location(job_id: str) -> str:
    return f"/v1/calibration-jobs/{job_id}"


def to_public(row: Any) -> JobPublic:
    """A job row (ORM or Core row with the same column names) as the public model."""
    base = job_location(row.id)
    done = row.state == "succeeded"
    arts = list(row.artifacts or []) if done else []
    return JobPublic(
        id=row.id, state=row.state, stage=row.stage, progress=row.progress,  # type: ignore[arg-type]
        cancel_requested=row.cancel_requested, attempts=row.attempts, max_attempts=row.max_attempts,
        created_at=row.created_at, updated_at=row.updated_at, started_at=row.started_at, finished_at=row.finished_at,
        heartbeat_at=row.heartbeat_at, duration_s=row.duration_s, source=row.source,  # type: ignore[arg-type]
        rig_id=row.rig_id, rig_version=row.rig_version, rig_name=row.rig_name,
        upload_id=row.upload_id, options=row.options, error=row.error, notes=[str(n) for n in row.notes or []],
        artifacts=arts, summary=row.summary if done else None,
        links=JobLinks(self=base, result=f"{base}/result" if done else None,
                       cancel=f"{base}:cancel" if row.state in ("queued", "running") else None,
                       artifacts=[f"{base}/artifacts/{a}" for a in arts]))


class JobService:
    def __init__(self, settings: Settings, store: JobStore, rigs: RigRegistry, uploads: UploadStore,
                 dispatcher: Dispatcher) -> None:
        self.settings = settings
        self.store = store
        self.rigs = rigs
        self.uploads = uploads
        self.dispatcher = dispatcher

    # -- checks --------------------------------------------------------------------------------------------------------

    def _idempotency(self, key: str | None, scope: str, payload_hash: str) -> Idempotency | None:
        if key is None:
            return None
        if not key or len(key) > MAX_IDEMPOTENCY_KEY or not key.isprintable():
            raise BadInputError(f"Idempotency-Key must be 1 to {MAX_IDEMPOTENCY_KEY} printable characters")
        return Idempotency(scope, key, payload_hash)

    def _check_options(self, rig: Rig, opts: JobOptions | FramesJobOptions) -> dict[str, Any]:
        """Check the options against the rig and this server's limits; returns them as the job row stores them
        (``max_frames`` made explicit: the engine's default, or the server's limit when that is lower)."""
        if not rig.lidars:
            raise BadInputError(f"rig {rig.name!r} has no LiDAR to calibrate")
        if not rig.cameras:
            raise BadInputError(f"rig {rig.name!r} has no camera")
        known = {s.id for s in rig.lidars}
        for lid in opts.lidar_ids or []:
            if lid not in known:
                raise BadInputError(f"lidar_ids: {lid!r} is not a LiDAR of rig {rig.name!r} (LiDARs: "
                                    f"{', '.join(sorted(known))})")
        limit = self.settings.max_frames_per_job
        max_frames = opts.max_frames
        if "max_frames" not in opts.model_fields_set:
            max_frames = min(max_frames, limit)
        elif max_frames > limit:
            raise BadInputError(f"max_frames: {max_frames} is over this server's limit of {limit} "
                                "(CALIBBEV_MAX_FRAMES_PER_JOB)")
        if isinstance(opts, JobOptions) and opts.tolerance_ns is not None and opts.tolerance_ns > MAX_TOLERANCE_NS:
            raise BadInputError(f"tolerance_ns: {opts.tolerance_ns} is over this server's limit of "
                                f"{MAX_TOLERANCE_NS} ns")
        return {**opts.model_dump(mode="json"), "max_frames": max_frames}

    # -- creation ------------------------------------------------------------------------------------------------------

    def create_from_upload(self, body: JobCreate, *, idempotency_key: str | None, principal: str
                           ) -> tuple[JobPublic, bool]:
        payload = body.model_dump(mode="json", exclude_none=True)
        idem = self._idempotency(idempotency_key, principal, request_hash("upload", payload))
        if idem is not None:
            existing = self.store.by_idempotency(idem)
            if existing is not None:
                return to_public(existing), False
        if body.rig is not None:
            rig, rig_version = body.rig, None
            self.rigs.check(rig)
        else:
            assert body.rig_id is not None
            rig, rig_version = self.rigs.load(body.rig_id, body.rig_version)
        if not is_id(body.upload_id, "upl"):
            raise NotFoundError(f"no upload {body.upload_id!r}")
        self.uploads.require_ready(body.upload_id)
        if not self.uploads.path(body.upload_id).exists():
            raise ConflictError(f"upload {body.upload_id}'s file was deleted")
        options = self._check_options(rig, JobOptions.model_validate(
            body.model_dump(include=set(JobOptions.model_fields) & body.model_fields_set)))
        row, created = self.store.create(source="upload", rig_json=rig.to_dict(), rig_id=body.rig_id,
                                         rig_version=rig_version, upload_id=body.upload_id, options=options,
                                         created_by=principal, idempotency=idem)
        if created:
            self.dispatcher.dispatch(row.id)
        return to_public(row if not created else self.store.get(row.id)), created

    def create_from_frames(self, rig_text: str, options_text: str | None, files: list[tuple[str | None, BinaryIO]],
                           *, idempotency_key: str | None, principal: str) -> tuple[JobPublic, bool]:
        """Validate every file, store them under the job's folder by generated names, then queue the job."""
        from calibbev.data.files import DecodeLimits

        for name, text in (("rig", rig_text), ("options", options_text)):
            why = json_body_problem(text.encode("utf-8", "surrogateescape"), self.settings.max_json_depth) \
                if text else None
            if why is not None:
                raise BadInputError(f"the {name} part: {why}")
        try:
            rig = Rig.parse(rig_text)
        except RecursionError:
            raise BadInputError("the rig part nests too deeply to be read") from None
        self.rigs.check(rig)
        try:
            opts = FramesJobOptions.model_validate_json(options_text) if options_text else FramesJobOptions()
        except ValidationError as exc:
            errs = validation_errors(exc.errors())
            raise BadInputError("options: " + "; ".join(f"{e['field']}: {e['message']}" for e in errs),
                                detail={"errors": errs}) from None
        options = self._check_options(rig, opts)
        s = self.settings
        limits = DecodeLimits(max_bytes=s.max_file_bytes, max_image_side=s.max_image_side, max_points=s.max_points)
        validator = FrameFilesValidator(rig, limits, opts.point_fields, max_frames=s.max_frames_per_job,
                                        max_files=s.max_files_per_job)
        job_id = new_id("job")
        folder = job_dir(s, job_id) / "frames"
        folder.mkdir(parents=True, exist_ok=True)
        try:
            for name, fh in files:
                data = fh.read(s.max_file_bytes + 1)
                if len(data) > s.max_file_bytes:
                    raise BadInputError(f"{name}: over the per-file limit of {s.max_file_bytes} bytes "
                                        "(CALIBBEV_MAX_FILE_BYTES)")
                entry, data = validator.add(name, data)
                (folder / entry.file).write_bytes(data)
            validator.finish(opts.lidar_ids)
            (folder / MANIFEST).write_text(validator.manifest().model_dump_json(indent=1))
            payload = {"rig": rig.to_dict(), "options": opts.model_dump(mode="json"),
                       "files": validator.request_digest()}
            idem = self._idempotency(idempotency_key, principal, request_hash("frames", payload))
            row, created = self.store.create(source="frames", rig_json=rig.to_dict(), rig_id=None, rig_version=None,
                                             upload_id=None, options=options, created_by=principal,
                                             idempotency=idem, job_id=job_id)
        except BaseException:
            shutil.rmtree(job_dir(s, job_id), ignore_errors=True)
            raise
        if not created:
            shutil.rmtree(job_dir(s, job_id), ignore_errors=True)
        else:
            self.dispatcher.dispatch(row.id)
        return to_public(row if not created else self.store.get(row.id)), created

    # -- reads ---------------------------------------------------------------------------------------------------------

    def get(self, job_id: str) -> JobPublic:
        return to_public(self.store.status(job_id))

    def list(self, state: str | None, rig_id: str | None, limit: int, cursor: str | None) -> JobList:
        rows, nxt = self.store.list(state=state, rig_id=rig_id, limit=limit, cursor=cursor)
        return JobList(items=[to_public(r) for r in rows], next_cursor=nxt)

    def result(self, job_id: str) -> dict[str, Any]:
        row = self.store.get(job_id, full=True)
        if row.state != "succeeded" or row.result is None:
            raise ConflictError(f"job {job_id} is {row.state}: a result exists once it has succeeded",
                                detail={"state": row.state})
        return row.result

    def artifact_path(self, job_id: str, name: str) -> Path:
        """The file of an artifact the job's result lists (any other name is a 404, whatever it looks like)."""
        row = self.store.get(job_id)
        if row.state != "succeeded" or name not in (row.artifacts or []):
            raise NotFoundError(f"job {job_id} has no artifact {name!r}")
        base = artifacts_dir(self.settings, job_id)
        path = base / name
        if Path(name).name != name or path.resolve().parent != base.resolve() or not path.is_file():
            raise NotFoundError(f"job {job_id} has no artifact {name!r}")
        return path

    def cancel(self, job_id: str) -> JobPublic:
        return to_public(self.store.cancel(job_id))
