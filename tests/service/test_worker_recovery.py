"""The embedded worker process: killed mid-job it is restarted and the job retried (nothing lost); queued jobs
survive a restart of the service; an engine that cannot load keeps /readyz false and jobs queued."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.service import helpers as h


def _supervisor(client):
    return client.app.state.services.supervisor


@h.needs_double
def test_the_embedded_worker_runs_niced(tmp_path: Path):
    for nice in (7, 0):
        with h.app_client(h.settings(tmp_path / f"data{nice}", worker_nice=nice)) as c:
            h.wait_ready(c)
            pid = _supervisor(c).pid
            assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice)


@h.needs_double
def test_killing_the_worker_mid_job_retries_it(tmp_path: Path, sim_log: Path, rig):
    s = h.settings(tmp_path / "data", batch_size=1)
    with h.app_client(s) as c:
        h.wait_ready(c)
        upload_id = h.upload(c, sim_log)
        slow = h.with_knobs(rig, delay_s=0.5).to_dict()
        job = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": slow, "max_frames": 3}).json()
        queued = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict(),
                                                      "max_frames": 1}).json()
        deadline = time.monotonic() + 30
        while (j := c.get(f"/v1/calibration-jobs/{job['id']}").json())["progress"] <= 0 or j["stage"] != "inference":
            assert time.monotonic() < deadline, j
            time.sleep(0.05)
        sup = _supervisor(c)
        old_pid = sup.pid
        os.kill(old_pid, signal.SIGKILL)  # the worker dies mid-job, without any chance to clean up
        done = h.wait_job(c, job["id"], timeout=60)
        assert done["state"] == "succeeded", done
        assert done["attempts"] == 2 and any("died" in n for n in done["notes"]), done["notes"]
        assert h.wait_job(c, queued["id"], timeout=30)["state"] == "succeeded"  # the queue was not lost either
        assert sup.pid != old_pid and sup.restarts == 1
        h.wait_ready(c)
        assert "calibbev_worker_restarts_total 1.0" in c.get("/metrics").text
        res = c.get(f"/v1/calibration-jobs/{job['id']}/result").json()
        assert res["lidars"][0]["frames_used"] + res["lidars"][0]["frames_rejected"] == 3


def test_queued_jobs_survive_a_service_restart(tmp_path: Path, sim_log: Path, rig):
    data = tmp_path / "data"
    with h.app_client(h.settings(data, embedded_worker=False)) as c:  # an API with no worker
        upload_id = h.upload(c, sim_log)
        ids = [c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict(),
                                                    "max_frames": 1}).json()["id"] for _ in range(2)]
        assert all(c.get(f"/v1/calibration-jobs/{i}").json()["state"] == "queued" for i in ids)
        h.assert_problem(c.get("/readyz"), 503, "service-unavailable")
    with h.app_client(h.settings(data)) as c:  # restarted with its worker
        for i in ids:
            assert h.wait_job(c, i, timeout=60)["state"] == "succeeded"


def test_an_engine_that_cannot_load_keeps_readyz_false(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sim_log,
                                                       rig):
    if h.real_engine_requested():
        pytest.skip("uses the engine double's load failure switch")
    monkeypatch.setenv("CALIBBEV_DOUBLE_LOAD_FAIL", "1")  # inherited by the spawned worker
    with h.app_client(h.settings(tmp_path / "data")) as c:
        deadline = time.monotonic() + 30
        while not (m := c.get("/v1/models").json())["errors"]:
            assert time.monotonic() < deadline, m
            time.sleep(0.1)
        assert m["loaded"] is False and "LOAD_FAIL" in m["errors"][0]
        b = h.assert_problem(c.get("/readyz"), 503)
        assert b["checks"] == {"database": True, "disk": True, "worker": True, "model": False}
        upload_id = h.upload(c, sim_log)
        job = c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict()}).json()
        time.sleep(0.5)
        assert c.get(f"/v1/calibration-jobs/{job['id']}").json()["state"] == "queued"  # not claimed, not failed
