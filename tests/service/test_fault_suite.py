"""The fault suite (issue 16): 100 short jobs on a real server while its embedded worker and the API itself are
SIGKILLed at random moments (seeded). Nothing is lost, nothing is duplicated, every job ends terminal and
succeeded. Bounded in time; the engine double (one frame per job)."""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import time
from pathlib import Path

import httpx
import pytest

from tests.service import helpers as h

pytestmark = [pytest.mark.slow, h.needs_double]

N_JOBS = 100


def _db(data: Path, sql: str) -> list[tuple]:
    with sqlite3.connect(data / "calibbev.db", timeout=30) as con:
        return con.execute(sql).fetchall()


def test_random_kills_of_worker_and_api_lose_nothing(tmp_path: Path, sim_log, rig):
    data = tmp_path / "data"
    env = {"CALIBBEV_LEASE_SECONDS": "6", "CALIBBEV_MAX_ATTEMPTS": "6", "CALIBBEV_REAPER_SECONDS": "0.5"}
    rng = random.Random(16)
    server = h.LiveServer(data, env=env)
    server.wait_ready()
    try:
        up = httpx.post(f"{server.url}/v1/uploads", content=sim_log.read_bytes(),
                        headers={"Content-Type": "application/octet-stream"}, timeout=60).json()["id"]
        ids = []
        for i in range(N_JOBS):
            r = httpx.post(f"{server.url}/v1/calibration-jobs", json={"upload_id": up, "rig": rig.to_dict(),
                                                                       "max_frames": 1},
                           headers={"Idempotency-Key": f"fault-suite-{i}"}, timeout=30)
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        kills = ["worker", "api", "worker", "api", "worker", "api"]
        log = []
        deadline = time.monotonic() + 240
        for what in kills:
            time.sleep(rng.uniform(1.5, 5.0))  # spread over the run: jobs finish between the kills
            wait_until = time.monotonic() + 10  # kill while a job runs (the interesting moment), if one does soon
            while not (running := _db(data, "SELECT id FROM jobs WHERE state='running'")) and \
                    time.monotonic() < wait_until:
                time.sleep(0.02)
            if what == "worker":
                pids = _db(data, "SELECT pid FROM workers WHERE kind='local'")
                if pids:
                    os.kill(pids[0][0], signal.SIGKILL)
            else:
                os.kill(server.proc.pid, signal.SIGKILL)
                server.proc.wait(10)
                server.stop()
                server = h.LiveServer(data, env=env)
                server.wait_ready(timeout=90)
            log.append((what, len(running), _db(data, "SELECT count(*) FROM jobs WHERE state='succeeded'")[0][0]))
            assert time.monotonic() < deadline
        while _db(data, "SELECT count(*) FROM jobs WHERE state IN ('queued', 'running')")[0][0]:
            assert time.monotonic() < deadline, _db(data, "SELECT state, count(*) FROM jobs GROUP BY state")
            time.sleep(0.2)
        states = dict(_db(data, "SELECT state, count(*) FROM jobs GROUP BY state"))
        assert states == {"succeeded": N_JOBS}, (states, log)
        rows = _db(data, "SELECT id, result IS NOT NULL, attempts FROM jobs")
        assert sorted(r[0] for r in rows) == sorted(ids)  # none lost, none added (idempotent submissions)
        assert all(r[1] for r in rows)  # one result each (writes are fenced by the lease owner)
        retried = sum(1 for r in rows if r[2] > 1)
        print(f"kills (what, running at the kill, succeeded so far): {log}; jobs retried: {retried}")
        # the jobs' results are each the double's estimate from the one frame: no result written twice or mixed
        for job_id in rng.sample(ids, 10):
            res = httpx.get(f"{server.url}/v1/calibration-jobs/{job_id}/result", timeout=30).json()
            assert res["lidars"][0]["frames_used"] == 1
    finally:
        server.stop()
