"""The job table as a queue: creation with idempotency, leases, heartbeats, fenced state changes, recovery.

State machine (``state``; ``cancel_requested`` is a flag on a running job)::

    queued ──claim──► running ──succeed──► succeeded
      │                │  ├──fail (bad input / insufficient data / timeout, or retries used up)──► failed
      │                │  ├──cancelled between batches (after POST :cancel)──► cancelled
      │                │  └──lease expired / worker died / transient error──► queued (attempts < max) | failed
      └──POST :cancel──► cancelled

Every transition is one conditional ``UPDATE ... WHERE id = :id AND state = :expected [AND lease_owner = :owner]``
whose row count says whether it happened: a compare-and-set that is atomic on SQLite and PostgreSQL alike, so two
workers can never both claim a job and a worker whose lease was taken over cannot overwrite the new owner's work
(fencing). ``attempts`` counts claims.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, bindparam, case, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import undefer

from calibbev.errors import ConflictError, NotFoundError
from service.db.database import Database
from service.db.models import FINAL_STATES, JobRow
from service.db.pagination import keyset_page
from service.db.types import utcnow
from service.errors import IdempotencyKeyReusedError, problem_body
from service.ids import new_id, owner_is_dead_here

log = logging.getLogger("calibbev.service.jobs")


_STATUS_COLUMNS = [c for c in JobRow.__table__.columns if c.name not in ("rig_json", "result")]
# Built once: a statement object memoises its cache key, so the status poll (the hot path) skips rebuilding the
# select and regenerating its key on every request (a third of a poll's CPU when built per call).
_STATUS_QUERY = select(*_STATUS_COLUMNS).where(JobRow.id == bindparam("job_id"))


@dataclass(frozen=True)
class ClaimedJob:
    """What a worker needs to run a job it holds the lease of."""

    id: str
    owner: str
    attempts: int
    max_attempts: int
    source: str
    rig_json: dict[str, Any]
    upload_id: str | None
    options: dict[str, Any]


@dataclass(frozen=True)
class Idempotency:
    scope: str
    key: str
    request_hash: str


@dataclass(frozen=True)
class Heartbeat:
    lease_ok: bool
    cancel_requested: bool


class JobStore:
    def __init__(self, db: Database, lease_seconds: float, max_attempts: int) -> None:
        self.db = db
        self.lease = timedelta(seconds=lease_seconds)
        self.max_attempts = max_attempts

    # ------------------------------------------------------------------------------------------------------------------
    # API side
    # ------------------------------------------------------------------------------------------------------------------

    def create(self, *, source: str, rig_json: dict[str, Any], rig_id: str | None, rig_version: int | None,
               upload_id: str | None, options: dict[str, Any], created_by: str | None,
               idempotency: Idempotency | None = None, job_id: str | None = None) -> tuple[JobRow, bool]:
        """Insert a queued job; ``(row, created)``. With ``idempotency``, a replay of the same key and request gives
        the existing job (``created`` False) and the same key with another request a 422."""
        if idempotency is not None:
            existing = self.by_idempotency(idempotency)
            if existing is not None:
                return existing, False
        now = utcnow()
        row = JobRow(id=job_id or new_id("job"), state="queued", stage="queued", progress=0.0, cancel_requested=False,
                     attempts=0, max_attempts=self.max_attempts, created_at=now, updated_at=now, notes=[],
                     source=source, rig_id=rig_id, rig_version=rig_version,
                     rig_name=str(rig_json.get("name", ""))[:256], rig_json=rig_json, upload_id=upload_id,
                     options=options, artifacts=[], created_by=created_by,
                     idempotency_scope=idempotency.scope if idempotency else None,
                     idempotency_key=idempotency.key if idempotency else None,
                     request_hash=idempotency.request_hash if idempotency else None)
        try:
            with self.db.write() as s:
                s.add(row)
        except IntegrityError:
            if idempotency is not None:  # a concurrent request with the same key won the insert
                existing = self.by_idempotency(idempotency)
                if existing is not None:
                    return existing, False
            raise
        return row, True

    def by_idempotency(self, idem: Idempotency) -> JobRow | None:
        with self.db.read() as s:
            row = s.scalars(select(JobRow).where(JobRow.idempotency_scope == idem.scope,
                                                 JobRow.idempotency_key == idem.key)).first()
        if row is not None and row.request_hash != idem.request_hash:
            raise IdempotencyKeyReusedError(
                f"Idempotency-Key {idem.key!r} was used for job {row.id} with a different request; use a new key "
                "for a new request")
        return row

    def get(self, job_id: str, *, full: bool = False) -> JobRow:
        """The job's row; ``full`` also loads the rig and result documents (deferred otherwise)."""
        opts = [undefer(JobRow.rig_json), undefer(JobRow.result)] if full else []
        with self.db.read() as s:
            row = s.get(JobRow, job_id, options=opts)
        if row is None:
            raise NotFoundError(f"no calibration job {job_id!r}")
        return row

    def status(self, job_id: str) -> Any:
        """The job's columns without the rig and result documents, as a Core row (the status poll: no ORM)."""
        with self.db.connect() as c:
            row = c.execute(_STATUS_QUERY, {"job_id": job_id}).first()
        if row is None:
            raise NotFoundError(f"no calibration job {job_id!r}")
        return row

    def list(self, *, state: str | None, rig_id: str | None, limit: int, cursor: str | None
             ) -> tuple[list[JobRow], str | None]:
        """Newest first (ids are time-ordered), ``limit`` per page; the cursor is the last id seen."""
        q = select(JobRow)
        if state is not None:
            q = q.where(JobRow.state == state)
        if rig_id is not None:
            q = q.where(JobRow.rig_id == rig_id)
        with self.db.read() as s:
            return keyset_page(s, q, JobRow.id, direction="desc", limit=limit, cursor=cursor, id_prefix="job")

    def cancel(self, job_id: str) -> JobRow:
        """Queued: cancelled now. Running: ``cancel_requested`` (the worker stops between batches). Cancelled: no-op.
        Succeeded / failed: 409."""
        now = utcnow()
        with self.db.write() as s:
            done = s.execute(update(JobRow).where(JobRow.id == job_id, JobRow.state == "queued").values(
                state="cancelled", stage="cancelled", finished_at=now, updated_at=now)).rowcount
            if not done:
                s.execute(update(JobRow).where(JobRow.id == job_id, JobRow.state == "running").values(
                    cancel_requested=True, updated_at=now))
        row = self.get(job_id)
        if row.state in ("succeeded", "failed"):
            raise ConflictError(f"job {job_id} has already {row.state}; there is nothing to cancel")
        return row

    def stats(self, buckets: tuple[float, ...]) -> dict[str, Any]:
        """Counts by state and cumulative duration-bucket counts of finished jobs (for /metrics)."""
        with self.db.read() as s:
            by_state = dict(s.execute(select(JobRow.state, func.count()).group_by(JobRow.state)).all())
            cols = [func.sum(case((JobRow.duration_s <= b, 1), else_=0)) for b in buckets]
            q = select(JobRow.state, *cols, func.count(), func.coalesce(func.sum(JobRow.duration_s), 0.0)).where(
                JobRow.duration_s.is_not(None)).group_by(JobRow.state)
            durations = {}
            for r in s.execute(q).all():
                counts = [int(c or 0) for c in r[1:-1]]
                durations[r[0]] = (counts, float(r[-1]))
        return {"by_state": {k: int(v) for k, v in by_state.items()}, "durations": durations}

    # ------------------------------------------------------------------------------------------------------------------
    # Worker side (every write is fenced by the lease owner)
    # ------------------------------------------------------------------------------------------------------------------

    def _claim_values(self, owner: str, now: datetime) -> dict[str, Any]:
        return {"state": "running", "stage": "starting", "progress": 0.0, "lease_owner": owner,
                "lease_expires_at": now + self.lease, "heartbeat_at": now, "started_at": now, "updated_at": now,
                "attempts": JobRow.attempts + 1}

    def claim_next(self, owner: str, now: datetime | None = None) -> ClaimedJob | None:
        """Claim the oldest queued job, or None. A few candidates are tried in turn, since another worker may take the
        first between the SELECT and the conditional UPDATE."""
        now = now or utcnow()
        with self.db.read() as s:
            ids = list(s.scalars(select(JobRow.id).where(JobRow.state == "queued").order_by(JobRow.id).limit(5)))
        for job_id in ids:
            job = self.claim(job_id, owner, now)
            if job is not None:
                return job
        return None

    def claim(self, job_id: str, owner: str, now: datetime | None = None) -> ClaimedJob | None:
        """Claim this job if it is queued (the Celery path: the message names the job)."""
        now = now or utcnow()
        with self.db.write() as s:
            n = s.execute(update(JobRow).where(JobRow.id == job_id, JobRow.state == "queued")
                          .values(**self._claim_values(owner, now))).rowcount
            if n != 1:
                return None
            row = s.get(JobRow, job_id)
            assert row is not None
            return ClaimedJob(row.id, owner, row.attempts, row.max_attempts, row.source, row.rig_json, row.upload_id,
                              row.options)

    def _owned(self, job_id: str, owner: str) -> Any:
        return and_(JobRow.id == job_id, JobRow.lease_owner == owner, JobRow.state == "running")

    def heartbeat(self, job_id: str, owner: str, now: datetime | None = None) -> Heartbeat:
        """Renew the lease; says whether it is still ours and whether a cancel was requested."""
        now = now or utcnow()
        with self.db.write() as s:
            n = s.execute(update(JobRow).where(self._owned(job_id, owner)).values(
                heartbeat_at=now, lease_expires_at=now + self.lease)).rowcount
            if n != 1:
                return Heartbeat(False, False)
            flag = s.scalar(select(JobRow.cancel_requested).where(JobRow.id == job_id))
        return Heartbeat(True, bool(flag))

    def should_stop(self, job_id: str, owner: str) -> bool:
        """True when a cancel was requested or the lease is no longer ours (read-only; cheap)."""
        with self.db.read() as s:
            row = s.execute(select(JobRow.state, JobRow.lease_owner, JobRow.cancel_requested)
                            .where(JobRow.id == job_id)).first()
        return row is None or row[0] != "running" or row[1] != owner or bool(row[2])

    def set_progress(self, job_id: str, owner: str, stage: str, progress: float) -> bool:
        now = utcnow()
        with self.db.write() as s:
            return s.execute(update(JobRow).where(self._owned(job_id, owner)).values(
                stage=stage[:32], progress=min(1.0, max(0.0, float(progress))), updated_at=now)).rowcount == 1

    def succeed(self, job_id: str, owner: str, result: dict[str, Any], artifacts: list[str],
                summary: list[dict[str, Any]] | None = None) -> bool:
        return self._finish(job_id, owner, state="succeeded", stage="done", progress=1.0, result=result,
                            artifacts=artifacts, error=None, summary=summary)

    def mark_cancelled(self, job_id: str, owner: str) -> bool:
        return self._finish(job_id, owner, state="cancelled", stage="cancelled", error=None)

    def fail(self, job_id: str, owner: str, error: dict[str, Any], *, retry: bool) -> str | None:
        """Fail the attempt: requeue when ``retry`` and attempts remain, else fail the job. Returns the new state
        (None when the lease was no longer ours)."""
        with self.db.read() as s:
            row = s.get(JobRow, job_id)
        if row is None or row.lease_owner != owner or row.state != "running":
            return None
        if retry and row.attempts < row.max_attempts:
            note = f"attempt {row.attempts}: {error.get('detail', 'failed')}; retrying"
            return "queued" if self._requeue(job_id, owner, note, row.notes) else None
        return "failed" if self._finish(job_id, owner, state="failed", stage="failed", error=error) else None

    def release(self, job_id: str, owner: str, reason: str) -> bool:
        """Give a job back to the queue without using up an attempt (graceful worker shutdown)."""
        with self.db.read() as s:
            row = s.get(JobRow, job_id)
        if row is None:
            return False
        return self._requeue(job_id, owner, f"attempt {row.attempts}: {reason}; requeued", row.notes, refund=True)

    def _requeue(self, job_id: str, owner: str, note: str, notes: list[Any], refund: bool = False) -> bool:
        now = utcnow()
        values: dict[str, Any] = {"state": "queued", "stage": "queued", "progress": 0.0, "lease_owner": None,
                                  "lease_expires_at": None, "heartbeat_at": None, "dispatched_at": None,
                                  "updated_at": now, "notes": [*notes, note][-20:]}
        if refund:
            values["attempts"] = JobRow.attempts - 1
        with self.db.write() as s:
            return s.execute(update(JobRow).where(self._owned(job_id, owner)).values(**values)).rowcount == 1

    def _finish(self, job_id: str, owner: str, *, state: str, stage: str, error: dict[str, Any] | None,
                progress: float | None = None, result: dict[str, Any] | None = None,
                artifacts: list[str] | None = None, summary: list[dict[str, Any]] | None = None) -> bool:
        now = utcnow()
        with self.db.write() as s:
            started = s.scalar(select(JobRow.started_at).where(JobRow.id == job_id))
            values: dict[str, Any] = {"state": state, "stage": stage, "error": error, "finished_at": now,
                                      "updated_at": now, "lease_expires_at": None,
                                      "duration_s": (now - started).total_seconds() if started else None}
            if progress is not None:
                values["progress"] = progress
            if result is not None:
                values["result"] = result
            if artifacts is not None:
                values["artifacts"] = artifacts
            if summary is not None:
                values["summary"] = summary
            return s.execute(update(JobRow).where(self._owned(job_id, owner)).values(**values)).rowcount == 1

    # ------------------------------------------------------------------------------------------------------------------
    # Recovery
    # ------------------------------------------------------------------------------------------------------------------

    def requeue_expired(self, now: datetime | None = None) -> list[tuple[str, str]]:
        """Running jobs whose lease expired: requeued (attempts left) or failed. ``[(job id, new state)]``."""
        now = now or utcnow()
        with self.db.read() as s:
            rows = list(s.scalars(select(JobRow).where(JobRow.state == "running", JobRow.lease_expires_at < now)))
        return [r for r in (self._recover(row, "its worker stopped renewing the lease (lease expired)", now)
                            for row in rows) if r]

    def reclaim_dead_owners(self) -> list[tuple[str, str]]:
        """Recover the running jobs of workers that ran on this host and whose process is gone (their ids carry host
        and pid: :func:`service.ids.new_instance_id`), without waiting for their leases: at start-up, a restarted
        API takes back what its previous embedded worker held."""
        with self.db.read() as s:
            owners = set(s.scalars(select(JobRow.lease_owner).where(JobRow.state == "running",
                                                                    JobRow.lease_owner.is_not(None)).distinct()))
        out: list[tuple[str, str]] = []
        for owner in sorted(o for o in owners if owner_is_dead_here(o)):
            out += self.release_owner(owner, "its worker's process is gone (found at start-up or by the sweep)")
        return out

    def release_owner(self, owner: str, reason: str) -> list[tuple[str, str]]:
        """Recover every running job of a worker known to be dead (no need to wait for the lease)."""
        with self.db.read() as s:
            rows = list(s.scalars(select(JobRow).where(JobRow.state == "running", JobRow.lease_owner == owner)))
        return [r for r in (self._recover(row, reason, None) for row in rows) if r]

    def _recover(self, row: JobRow, reason: str, expired_before: datetime | None) -> tuple[str, str] | None:
        now = utcnow()
        cond = [JobRow.id == row.id, JobRow.state == "running", JobRow.lease_owner == row.lease_owner]
        if expired_before is not None:
            cond.append(JobRow.lease_expires_at < expired_before)
        if row.attempts < row.max_attempts:
            new_state = "queued"
            values: dict[str, Any] = {"state": "queued", "stage": "queued", "progress": 0.0, "lease_owner": None,
                                      "lease_expires_at": None, "heartbeat_at": None, "dispatched_at": None,
                                      "notes": [*row.notes, f"attempt {row.attempts}: {reason}; retrying"][-20:]}
        else:
            new_state = "failed"
            detail = f"{reason}; gave up after {row.attempts} attempts"
            values = {"state": "failed", "stage": "failed", "lease_expires_at": None, "finished_at": now,
                      "error": problem_body(500, "worker-lost", detail),
                      "notes": [*row.notes, f"attempt {row.attempts}: {reason}"][-20:]}
        values["updated_at"] = now
        with self.db.write() as s:
            if s.execute(update(JobRow).where(*cond).values(**values)).rowcount != 1:
                return None
        log.warning("job %s: %s -> %s", row.id, reason, new_state)
        return row.id, new_state

    def due_for_dispatch(self, older_than: timedelta, now: datetime | None = None, limit: int = 100) -> list[str]:
        """Queued jobs never sent to the broker, or sent longer ago than ``older_than`` (a lost message)."""
        now = now or utcnow()
        with self.db.read() as s:
            return list(s.scalars(select(JobRow.id).where(JobRow.state == "queued", or_(
                JobRow.dispatched_at.is_(None), JobRow.dispatched_at < now - older_than)).order_by(JobRow.id)
                .limit(limit)))

    def mark_dispatched(self, job_id: str) -> None:
        with self.db.write() as s:
            s.execute(update(JobRow).where(JobRow.id == job_id, JobRow.state == "queued").values(
                dispatched_at=utcnow()))

    def is_final(self, job_id: str) -> bool:
        return self.get(job_id).state in FINAL_STATES
