"""The scaled-out path: PostgreSQL + Redis + a real Celery worker (solo pool) running the same life cycle.

The servers come from .ci/services.sh (which .ci/run sources, and which this module runs itself when the
CALIBBEV_TEST_* variables are not set); the tests skip, saying why, only where they cannot be started.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from tests.service import helpers as h

pytestmark = pytest.mark.slow


def _services_env() -> dict[str, str]:
    env = {k: os.environ[k] for k in ("CALIBBEV_TEST_POSTGRES_URL", "CALIBBEV_TEST_REDIS_URL") if k in os.environ}
    if len(env) == 2:
        return env
    try:
        out = subprocess.run(["bash", str(h.REPO / ".ci" / "services.sh")], capture_output=True, text=True,
                             timeout=600).stdout
    except (OSError, subprocess.TimeoutExpired):
        return env
    for line in out.splitlines():
        if line.startswith("export ") and "=" in line:
            k, v = line[len("export "):].split("=", 1)
            env.setdefault(k, v)
    return env


@pytest.fixture(scope="module")
def servers() -> dict[str, str]:
    env = _services_env()
    if "CALIBBEV_TEST_POSTGRES_URL" not in env:
        pytest.skip("PostgreSQL is not available and .ci/services.sh could not start it (see "
                    "/tmp/calibbev-services.log)")
    if "CALIBBEV_TEST_REDIS_URL" not in env:
        pytest.skip("Redis is not available and .ci/services.sh could not start it (see /tmp/calibbev-services.log)")
    return env


@pytest.fixture(scope="module")
def pg_url(servers):
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    admin_url = servers["CALIBBEV_TEST_POSTGRES_URL"]
    name = f"calibbev_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:
        pytest.skip(f"cannot create a PostgreSQL database at {make_url(admin_url).render_as_string()}: {exc}")
    url = make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    yield url
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="module")
def redis_url(servers):
    import redis

    url = servers["CALIBBEV_TEST_REDIS_URL"]
    try:
        redis.Redis.from_url(url, socket_timeout=3).ping()
    except Exception as exc:
        pytest.skip(f"Redis at {url} does not answer: {exc}")
    return url


def test_migrations_on_postgres_equal_the_models(pg_url):
    from service.db.database import Database
    from tests.service.test_migrations import schema_diff

    db = Database(pg_url)
    db.migrate()
    db.migrate()
    assert schema_diff(db) == []
    db.dispose()


def test_claims_are_exclusive_on_postgres(pg_url):
    from service.db.database import Database
    from service.jobs.store import JobStore

    db = Database(pg_url)
    db.migrate()
    store = JobStore(db, 30, 3)
    ids = {store.create(source="frames", rig_json={"name": "r"}, rig_id=None, rig_version=None, upload_id=None,
                        options={}, created_by=None)[0].id for _ in range(20)}
    claimed: list[str] = []
    lock = threading.Lock()

    def worker(i: int) -> None:
        while (job := store.claim_next(f"w{i}")) is not None:
            with lock:
                claimed.append(job.id)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(claimed) == sorted(ids)
    db.dispose()


class CeleryWorker:
    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.log = open(log, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "tests.service.celery_double", "worker", "--pool", "solo",
             "--concurrency", "1", "-Q", env["CALIBBEV_CELERY_QUEUE"], "--loglevel", "WARNING", "--without-mingle",
             "--without-gossip", "--without-heartbeat", "-n", f"test-{uuid.uuid4().hex[:6]}@%h"],
            cwd=h.REPO, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


@pytest.fixture(scope="module")
def celery_env(tmp_path_factory: pytest.TempPathFactory, pg_url, redis_url):
    data = tmp_path_factory.mktemp("celery") / "data"
    queue = f"calibbev-test-{uuid.uuid4().hex[:8]}"
    kw = {"database_url": pg_url, "queue": "celery", "redis_url": redis_url, "celery_queue": queue,
          "lease_seconds": 4.0, "redispatch_seconds": 2.0, "batch_size": 1}
    env = {**os.environ, "PYTHONPATH": str(h.REPO), "CALIBBEV_DATA_DIR": str(data),
           "CALIBBEV_LOG_LEVEL": "warning",
           **{f"CALIBBEV_{k.upper()}": str(v) for k, v in kw.items()}}
    return data, kw, env


def test_life_cycle_with_postgres_redis_and_celery(celery_env, sim_log: Path, sim_frames, rig, prior):
    data, kw, env = celery_env
    with h.app_client(h.settings(data, **kw)) as c:
        worker = CeleryWorker(env, data.parent / "celery.log")
        try:
            h.wait_ready(c, timeout=90)
            ready = c.get("/readyz").json()
            assert ready["checks"] == {"database": True, "disk": True, "broker": True, "worker": True,
                                     "model": True}
            upload_id = h.upload(c, sim_log)
            c.post("/v1/rigs", json={"id": "pg-rig", "rig": prior.to_dict()})
            job = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig_id": "pg-rig", "max_frames": 3},
                         headers={"Idempotency-Key": "pg-1"})
            assert job.status_code == 202
            replay = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig_id": "pg-rig",
                                                          "max_frames": 3}, headers={"Idempotency-Key": "pg-1"})
            assert replay.status_code == 200 and replay.json()["id"] == job.json()["id"]
            files = [("files", (n, x, "application/octet-stream")) for n, x in h.frame_files(sim_frames)]
            fjob = c.post("/v1/calibration-jobs:frames", data={"rig": prior.to_json()}, files=files)
            assert fjob.status_code == 202, fjob.text
            for j in (job.json(), fjob.json()):
                done = h.wait_job(c, j["id"], timeout=90)
                assert done["state"] == "succeeded" and done["attempts"] == 1, done
            res = c.get(f"/v1/calibration-jobs/{job.json()['id']}/result").json()
            h.assert_ground_truth_reached(res["lidars"][0]["rig_T_lidar"], rig)
            for url in c.get(f"/v1/calibration-jobs/{job.json()['id']}").json()["links"]["artifacts"]:
                assert c.get(url).status_code == 200
            models = c.get("/v1/models").json()
            assert models["loaded"] and models["models"][0]["workers"] == 1

            if h.real_engine_requested():  # the rest steers the engine double (a slow job)
                return

            # cancellation reaches a job running on a Celery worker
            slow = h.with_knobs(rig, delay_s=0.5).to_dict()
            s = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": slow, "max_frames": 3}).json()
            h.wait_job(c, s["id"], until=("running",), timeout=60)
            assert c.post(f"/v1/calibration-jobs/{s['id']}:cancel").json()["cancel_requested"] is True
            assert h.wait_job(c, s["id"], timeout=60)["state"] == "cancelled"

            # a worker killed mid-job: the job is requeued (its process is gone, or its lease expired) and sent again,
            # a new worker runs it
            k = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": slow, "max_frames": 3}).json()
            deadline = time.monotonic() + 60
            while c.get(f"/v1/calibration-jobs/{k['id']}").json()["progress"] <= 0:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            worker.kill()
            worker.stop()
            worker = CeleryWorker(env, data.parent / "celery.log")
            done = h.wait_job(c, k["id"], timeout=90)
            assert done["state"] == "succeeded" and done["attempts"] == 2, done
            # on this host the sweep sees the worker's process gone before its lease expires (issue 16)
            assert any("lease expired" in n or "process is gone" in n for n in done["notes"]), done["notes"]
        finally:
            worker.stop()
