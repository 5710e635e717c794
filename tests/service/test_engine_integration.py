"""The service driving the real ``calibbev.engine`` with a tiny untrained checkpoint (the fixture of
tests/conftest.py): the wiring, not the accuracy. Options reach the engine, progress and stages are recorded,
cancellation stops it between batches, its overlays are served and its result is stored as it returned it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from calibbev.rig import Rig
from tests.service import helpers as h

pytestmark = [pytest.mark.slow, pytest.mark.skipif(importlib.util.find_spec("calibbev.engine") is None,
                                                   reason="calibbev.engine is not importable yet (the engine issue)")]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory, tiny_rig_path: Path, tiny_checkpoint: Path):
    rig = Rig.load(tiny_rig_path)
    log = h.write_sim_log(tmp_path_factory.mktemp("tiny") / "drive.mcap", rig, 4, seed=3,
                          config=h.sim_config(beams=32, azimuth_res_deg=0.5))
    s = h.settings(tmp_path_factory.mktemp("tiny-data"), engine_module="calibbev.engine",
                   checkpoint=str(tiny_checkpoint), lease_seconds=30.0, batch_size=1,
                   precision="fp32")  # "auto" would pick bf16 on a CPU with AMX: the setting must reach the engine
    with h.app_client(s) as c:
        h.wait_ready(c, timeout=120)
        yield c, rig, h.upload(c, log)


def test_a_job_runs_through_the_real_engine(tiny):
    client, rig, upload_id = tiny
    models = client.get("/v1/models").json()
    assert models["loaded"] and models["models"][0]["preset"]
    prior = h.perturbed(rig, "lidar_top", 1.0, 0.05)
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(), "max_frames": 2,
                                                     "refine": False})
    assert job.status_code == 202, job.text
    done = h.wait_job(client, job.json()["id"], timeout=300)
    assert done["state"] == "succeeded", done
    res = client.get(f"/v1/calibration-jobs/{job.json()['id']}/result").json()
    assert res["model"]["checkpoint_sha256"] == models["models"][0]["checkpoint_sha256"]
    assert res["model"]["precision"] == "fp32"
    (lid,) = res["lidars"]
    assert lid["frames_used"] <= 2 and [c["camera_id"] for c in lid["cameras"]] == [c.id for c in rig.cameras]
    assert sorted(done["artifacts"]) == sorted(res["artifacts"]) and done["artifacts"]
    for url in done["links"]["artifacts"]:
        r = client.get(url)
        assert r.status_code == 200 and r.content.startswith(b"\x89PNG")


def test_cancelling_a_real_engine_job(tiny):
    client, rig, upload_id = tiny
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict(),
                                                     "max_frames": 4}).json()
    h.wait_job(client, job["id"], until=("running", "succeeded", "failed"), timeout=120)
    client.post(f"/v1/calibration-jobs/{job['id']}:cancel")
    done = h.wait_job(client, job["id"], timeout=300)
    assert done["state"] in ("cancelled", "succeeded"), done  # it may have finished before the next batch
