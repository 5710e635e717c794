"""The job table as a queue: compare-and-set claims, fenced writes, leases, recovery, cancellation, idempotency."""

from __future__ import annotations

import threading
from datetime import timedelta
from pathlib import Path

import pytest

from calibbev.errors import ConflictError
from service.db.database import Database
from service.db.types import utcnow
from service.errors import IdempotencyKeyReusedError
from service.jobs.store import Idempotency, JobStore


@pytest.fixture
def store(tmp_path: Path) -> JobStore:
    db = Database(f"sqlite:///{tmp_path / 'jobs.db'}")
    db.migrate()
    return JobStore(db, lease_seconds=5.0, max_attempts=2)


def new_job(store: JobStore, **kw) -> str:
    row, created = store.create(source="frames", rig_json={"name": "r"}, rig_id=kw.pop("rig_id", None),
                                rig_version=None, upload_id=None, options={}, created_by="t", **kw)
    assert created
    return row.id


def test_claim_is_exclusive_under_concurrency(store: JobStore):
    ids = [new_job(store) for _ in range(12)]
    claimed: list[tuple[str, str]] = []
    lock = threading.Lock()

    def worker(name: str) -> None:
        while (job := store.claim_next(name)) is not None:
            with lock:
                claimed.append((job.id, name))

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(j for j, _ in claimed) == sorted(ids)  # every job claimed exactly once
    for job_id, owner in claimed:
        row = store.get(job_id)
        assert (row.state, row.lease_owner, row.attempts) == ("running", owner, 1)


def test_writes_are_fenced_by_the_lease_owner(store: JobStore):
    job_id = new_job(store)
    assert store.claim(job_id, "a") is not None
    assert store.claim(job_id, "b") is None  # not queued any more
    assert not store.set_progress(job_id, "b", "inference", 0.5)
    assert not store.succeed(job_id, "b", {"x": 1}, [])
    assert store.heartbeat(job_id, "b").lease_ok is False
    assert store.set_progress(job_id, "a", "inference", 0.5)
    assert store.get(job_id).progress == 0.5
    assert store.succeed(job_id, "a", {"x": 1}, ["a.png"])
    row = store.get(job_id, full=True)
    assert (row.state, row.progress, row.result, row.artifacts) == ("succeeded", 1.0, {"x": 1}, ["a.png"])
    assert row.duration_s is not None and row.duration_s >= 0
    assert not store.succeed(job_id, "a", {"x": 2}, [])  # a finished job is not overwritten


def test_expired_lease_requeues_then_fails_after_max_attempts(store: JobStore):
    job_id = new_job(store)
    t0 = utcnow()
    assert store.claim(job_id, "a", now=t0).attempts == 1
    assert store.requeue_expired(now=t0 + timedelta(seconds=4)) == []  # lease (5 s) still valid
    assert store.requeue_expired(now=t0 + timedelta(seconds=6)) == [(job_id, "queued")]
    row = store.get(job_id)
    assert (row.state, row.lease_owner, row.attempts) == ("queued", None, 1)
    assert "lease expired" in row.notes[-1]
    assert not store.set_progress(job_id, "a", "late", 0.9)  # the old owner is fenced out
    t1 = utcnow()
    assert store.claim(job_id, "b", now=t1).attempts == 2
    assert store.requeue_expired(now=t1 + timedelta(seconds=6)) == [(job_id, "failed")]
    row = store.get(job_id)
    assert row.state == "failed" and row.error["code"] == "worker-lost"
    assert "after 2 attempts" in row.error["detail"]


def test_heartbeat_extends_the_lease(store: JobStore):
    job_id = new_job(store)
    t0 = utcnow()
    store.claim(job_id, "a", now=t0)
    assert store.heartbeat(job_id, "a", now=t0 + timedelta(seconds=4)).lease_ok
    assert store.requeue_expired(now=t0 + timedelta(seconds=8)) == []  # renewed until t0 + 9 s
    assert store.requeue_expired(now=t0 + timedelta(seconds=10)) == [(job_id, "queued")]


def test_release_owner_recovers_only_that_workers_jobs(store: JobStore):
    a, b = new_job(store), new_job(store)
    store.claim(a, "dead")
    store.claim(b, "alive")
    assert store.release_owner("dead", "the worker process died") == [(a, "queued")]
    assert store.get(b).state == "running"


def test_fail_retries_transient_errors_but_not_permanent_ones(store: JobStore):
    job_id = new_job(store)
    store.claim(job_id, "a")
    assert store.fail(job_id, "a", {"detail": "boom"}, retry=True) == "queued"
    store.claim(job_id, "a")
    assert store.fail(job_id, "a", {"detail": "boom again"}, retry=True) == "failed"  # max_attempts = 2
    other = new_job(store)
    store.claim(other, "a")
    assert store.fail(other, "a", {"detail": "bad input"}, retry=False) == "failed"
    assert store.get(other).attempts == 1


def test_release_gives_back_the_attempt(store: JobStore):
    job_id = new_job(store)
    store.claim(job_id, "a")
    assert store.release(job_id, "a", "shutdown")
    row = store.get(job_id)
    assert (row.state, row.attempts) == ("queued", 0)


def test_cancel_transitions(store: JobStore):
    queued = new_job(store)
    assert store.cancel(queued).state == "cancelled"
    assert store.cancel(queued).state == "cancelled"  # idempotent
    running = new_job(store)
    store.claim(running, "a")
    row = store.cancel(running)
    assert (row.state, row.cancel_requested) == ("running", True)
    assert store.should_stop(running, "a")
    assert store.heartbeat(running, "a").cancel_requested
    assert store.mark_cancelled(running, "a")
    done = new_job(store)
    store.claim(done, "a")
    store.succeed(done, "a", {}, [])
    with pytest.raises(ConflictError):
        store.cancel(done)


def test_idempotency_replay_and_mismatch(store: JobStore):
    idem = Idempotency("alice", "key-1", "h1")
    first = new_job(store, idempotency=idem)
    row, created = store.create(source="frames", rig_json={}, rig_id=None, rig_version=None, upload_id=None,
                                options={}, created_by="alice", idempotency=idem)
    assert (row.id, created) == (first, False)
    with pytest.raises(IdempotencyKeyReusedError):
        store.create(source="frames", rig_json={}, rig_id=None, rig_version=None, upload_id=None, options={},
                     created_by="alice", idempotency=Idempotency("alice", "key-1", "h2"))
    # the same key under another principal is another job
    assert new_job(store, idempotency=Idempotency("bob", "key-1", "h2")) != first


def test_list_is_newest_first_with_a_stable_cursor(store: JobStore):
    ids = [new_job(store, rig_id="r1" if i % 2 else "r2") for i in range(7)]
    seen, cursor = [], None
    while True:
        rows, cursor = store.list(state=None, rig_id=None, limit=3, cursor=cursor)
        seen += [r.id for r in rows]
        if cursor is None:
            break
    assert seen == sorted(ids, reverse=True)
    r1, _ = store.list(state=None, rig_id="r1", limit=10, cursor=None)
    assert [r.id for r in r1] == [j for j in sorted(ids, reverse=True) if ids.index(j) % 2]


def test_stats_count_states_and_bucket_durations(store: JobStore):
    a, b = new_job(store), new_job(store)
    new_job(store)
    store.claim(a, "w")
    store.succeed(a, "w", {}, [])
    store.claim(b, "w")
    s = store.stats((0.5, 1000.0))
    assert s["by_state"] == {"queued": 1, "running": 1, "succeeded": 1}
    counts, total = s["durations"]["succeeded"]
    assert counts[-1] == 1 and counts[1] == 1 and total >= 0
