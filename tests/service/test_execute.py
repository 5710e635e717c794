"""run_job in-process, with the engine injected into JobRunner: the job timeout, a lease taken over while running
(fencing), the engine's own errors, results the engine gets wrong, and what reaches the engine."""

from __future__ import annotations

import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest

from calibbev.errors import InsufficientDataError
from service.db.database import Database
from service.db.types import utcnow
from service.jobs.execute import JobRunner
from service.jobs.frames import MANIFEST, FrameFilesValidator
from tests.service import helpers as h
from tests.service.engine_double import DoubleEngine


class _Engine(DoubleEngine):
    """The double, with its calibrate replaced by ``fn`` (an engine that fails or returns garbage)."""

    def __init__(self, fn=None) -> None:
        super().__init__()
        self.fn = fn
        self.calls: list[tuple] = []

    def calibrate(self, rig, source, options, **kw):
        self.calls.append((rig, source, options))
        return self.fn(rig, source, options, **kw) if self.fn else super().calibrate(rig, source, options, **kw)


@pytest.fixture
def setup(tmp_path: Path, rig, sim_frames):
    """A database with one frames job (its files stored as the API would) and a runner factory."""

    from calibbev.data.files import DecodeLimits

    s = h.settings(tmp_path, lease_seconds=1.0, heartbeat_seconds=0.1)
    db = Database(s.db_url)
    db.migrate()

    def make_job(knobs: dict | None = None) -> str:
        r = h.with_knobs(rig, **knobs) if knobs else rig
        from service.ids import new_id

        job_id = new_id("job")
        folder = tmp_path / "jobs" / job_id / "frames"
        folder.mkdir(parents=True)
        v = FrameFilesValidator(r, DecodeLimits(), 4, 10, 100)
        for name, data in h.frame_files(sim_frames):
            entry, data = v.add(name, data)
            (folder / entry.file).write_bytes(data)
        (folder / MANIFEST).write_text(v.manifest().model_dump_json())
        runner = JobRunner(s, db, engine=_Engine())
        runner.store.create(source="frames", rig_json=r.to_dict(), rig_id=None, rig_version=None, upload_id=None,
                            options={"max_frames": 3}, created_by="t", job_id=job_id)
        return job_id

    def runner(**kw) -> JobRunner:
        engine = _Engine(kw.pop("calibrate_fn", None))
        return JobRunner(s.model_copy(update=kw), db, engine=engine, worker_id=f"w-{time.monotonic_ns()}")

    return make_job, runner


def test_injected_engine_runs_and_stores_the_result(setup):
    from calibbev.engine import CalibrationOptions, FolderSource

    make_job, runner = setup
    job_id = make_job()
    r = runner(batch_size=2, device="cpu", precision="fp32")
    assert r.run_next() == "succeeded"
    row = r.store.get(job_id, full=True)
    assert row.result["lidars"][0]["frames_used"] == 3 and row.artifacts
    # what crossed the seam: typed options (the stored ones, parsed back; the rest the engine's defaults), a folder
    # source spec with the server's limits, and the worker's runtime given to load_model
    (job_rig, opened, options), = r.engine.calls
    assert job_rig.name == r.store.get(job_id, full=True).rig_name
    assert isinstance(options, CalibrationOptions) and options == CalibrationOptions(max_frames=3)
    # the source arrives opened by the engine's own open_source (so that the job can read its sync report after)
    from calibbev.engine.sources import OpenedSource

    assert isinstance(opened, OpenedSource)
    source = opened.spec
    assert isinstance(source, FolderSource) and source.path.name == "frames" and source.path.parent.name == job_id
    assert source.limits.max_points == r.settings.max_points and source.window.is_open
    assert r.model.batch_size == 2 and isinstance(r.engine, DoubleEngine)


def test_job_timeout_fails_the_job(setup):
    make_job, runner = setup
    job_id = make_job({"delay_s": 0.3})
    r = runner(job_timeout_seconds=0.2)
    assert r.run_next() == "failed"
    row = r.store.get(job_id)
    assert row.error["code"] == "timeout" and row.attempts == 1


def test_a_lease_taken_over_stops_the_old_runner_without_overwriting(setup):
    make_job, runner = setup
    job_id = make_job({"delay_s": 0.3})
    r = runner()
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(r.run_next()))
    t.start()
    deadline = time.monotonic() + 10
    while r.store.get(job_id).state != "running":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    # as if the worker had stalled past its lease: the reaper requeues it, another worker claims it
    assert r.store.requeue_expired(now=utcnow() + timedelta(seconds=5)) == [(job_id, "queued")]
    assert r.store.claim(job_id, "other") is not None
    t.join(20)
    assert out == ["lost"]
    row = r.store.get(job_id)
    assert (row.state, row.lease_owner, row.attempts) == ("running", "other", 2)  # untouched by the old runner


def test_engine_errors_are_final_and_bugs_are_retried(setup):
    make_job, runner = setup

    def insufficient(*a, **k):
        raise InsufficientDataError("no usable frames (test)")

    job_id = make_job()
    r = runner(calibrate_fn=insufficient)
    assert r.run_next() == "failed"
    err = r.store.get(job_id).error
    assert (err["status"], err["code"], err["detail"]) == (422, "insufficient-data", "no usable frames (test)")

    def bug(*a, **k):
        raise ZeroDivisionError("oops")

    other = make_job()
    r = runner(calibrate_fn=bug)
    assert r.run_next() == "queued"  # attempt 1 of 3: retried
    assert "ZeroDivisionError" in r.store.get(other).notes[-1]


def test_a_malformed_result_fails_the_attempt(setup):
    make_job, runner = setup

    def wrong(*a, **k):
        return {"lidars": "not a list"}

    make_job()
    r = runner(calibrate_fn=wrong)
    assert r.run_next() == "queued"  # a validation error of the result is an engine bug: retried, then failed
