"""The embedded worker's life with its API process (issue 16): it exits within moments when the API dies, mid-job,
giving the job back; and a restarted API reclaims the jobs of a previous worker that died with it at start-up, not
after the lease. Real processes: uvicorn with the engine double, SIGKILL."""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from pathlib import Path

import httpx
import pytest

from tests.service import helpers as h

pytestmark = [pytest.mark.slow, h.needs_double]


def _db(data: Path, sql: str) -> list[tuple]:
    with sqlite3.connect(data / "calibbev.db", timeout=10) as con:
        return con.execute(sql).fetchall()


def _wait(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); it is gone for our purpose once it is not running
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _running_job(server: h.LiveServer, log: Path, rig) -> tuple[str, int]:
    """Submit a job that runs for a while; returns (job id, the embedded worker's pid) once it is running."""
    server.wait_ready()
    with open(log, "rb") as f:
        up = httpx.post(f"{server.url}/v1/uploads", content=f.read(),
                        headers={"Content-Type": "application/octet-stream"}, timeout=30).json()["id"]
    slow = h.with_knobs(rig, delay_s=60)
    job = httpx.post(f"{server.url}/v1/calibration-jobs", json={"upload_id": up, "rig": slow.to_dict()},
                     timeout=30).json()["id"]
    _wait(lambda: _db(server.data_dir, f"SELECT 1 FROM jobs WHERE id='{job}' AND state='running'"), 30,
          "the job to run")
    (pid,), = _db(server.data_dir, "SELECT pid FROM workers WHERE kind='local'")
    return job, pid


def test_the_worker_exits_with_its_api_and_a_restart_reclaims_jobs_at_once(tmp_path: Path, sim_log, rig):
    data = tmp_path / "data"
    env = {"CALIBBEV_LEASE_SECONDS": "120"}  # waiting for a lease would take 2 minutes: everything below is faster
    a = h.LiveServer(data, env=env)
    try:
        job, worker = _running_job(a, sim_log, rig)
        os.kill(a.proc.pid, signal.SIGKILL)  # the API dies; nobody tells the worker
        t0 = time.monotonic()
        _wait(lambda: not _alive(worker), 5, "the embedded worker to exit after its API died")
        exit_s = time.monotonic() - t0
        state, attempts, notes = _db(data, f"SELECT state, attempts, notes FROM jobs WHERE id='{job}'")[0]
        assert state == "queued" and attempts == 0, (state, attempts, notes)  # given back, attempt refunded
        assert "API process died" in notes
        print(f"worker exited {exit_s:.2f} s after its API was killed")
    finally:
        a.stop()

    # now both die at once (kill -9 of the API and of its worker): the job is left 'running' under a dead owner
    b = h.LiveServer(data, env=env)
    try:
        _wait(lambda: _db(data, f"SELECT 1 FROM jobs WHERE id='{job}' AND state='running'"), 60, "the job to rerun")
        (owner,), = _db(data, f"SELECT lease_owner FROM jobs WHERE id='{job}'")[0:1]
        (worker,), = _db(data, "SELECT pid FROM workers WHERE kind='local'")
        os.kill(worker, signal.SIGKILL)
        os.kill(b.proc.pid, signal.SIGKILL)
        _wait(lambda: not _alive(worker) and b.proc.poll() is not None, 10, "both processes to die")
    finally:
        b.stop()
    assert _db(data, f"SELECT state, lease_owner FROM jobs WHERE id='{job}'")[0] == ("running", owner)
    c = h.LiveServer(data, env=env)
    try:
        t0 = time.monotonic()
        _wait(lambda: _db(data, f"SELECT 1 FROM jobs WHERE id='{job}' AND state='running' AND lease_owner != "
                                f"'{owner}'"), 60, "the new worker to take the job over")
        took = time.monotonic() - t0
        assert took < 60, took  # far inside the 120 s lease: reclaimed at start-up
        notes = _db(data, f"SELECT notes FROM jobs WHERE id='{job}'")[0][0]
        assert "process is gone" in notes, notes
        print(f"job reclaimed {took:.1f} s after the restart (lease: 120 s)")
    finally:
        c.stop()
