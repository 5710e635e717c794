"""End to end with the REAL calibration engine (``calibbev.engine`` and its shipped checkpoint): a simulated drive
with a wrong prior goes in through the API. What comes out must be what the engine computes in-process on the same
log with the same options (the service adds nothing and loses nothing), and within a tolerance of the simulated
ground truth. Skips, saying why, when the engine or its checkpoint is missing. (The rest of the service suite runs
against the real engine too with CALIBBEV_TEST_REAL_ENGINE=1.)

Tolerances: CALIBBEV_TEST_MAX_ROT_DEG / CALIBBEV_TEST_MAX_TRANS_M (defaults in helpers.real_tolerance(), set from
what the engine reaches: docs/RESULTS.md, "Edge alignment").
"""

from __future__ import annotations

import os

import pytest

from tests.service import helpers as h

REASON = h.real_engine_unavailable_reason()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(REASON is not None, reason=f"real engine: {REASON}")]

FRAMES = int(os.environ.get("CALIBBEV_TEST_E2E_FRAMES", "8"))
PRIOR_ROT_DEG, PRIOR_TRANS_M = 3.0, 0.15


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory):
    """The full-size synthetic surround rig (its poses are the truth), a drive of it, and a wrong prior."""
    from calibbev.rig import Rig

    gt = Rig.load(h.RIGS / "synthetic_surround6.json")
    frames = h.simulate_frames(gt, FRAMES, seed=11, config=h.sim_config(beams=32, azimuth_res_deg=0.2))
    from calibbev.data.mcap_write import write_log

    log = write_log(tmp_path_factory.mktemp("e2e") / "drive.mcap", gt, frames, image_format="jpeg")
    return gt, frames, log, h.perturbed(gt, "lidar_top", PRIOR_ROT_DEG, PRIOR_TRANS_M)


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    s = h.settings(tmp_path_factory.mktemp("e2e-data"), lease_seconds=60.0, max_frames_per_job=FRAMES,
                   checkpoint=os.environ.get("CALIBBEV_CHECKPOINT"))
    with h.app_client(s, engine_factory=h.REAL_ENGINE) as c:
        h.wait_ready(c, timeout=300)
        yield c


def _check(client, job_id: str, gt, prior) -> dict:
    done = h.wait_job(client, job_id, timeout=1800)
    assert done["state"] == "succeeded", done
    res = client.get(f"/v1/calibration-jobs/{job_id}/result").json()
    lid = res["lidars"][0]
    rot, trans = h.pose_error(lid["rig_T_lidar"], gt.base_T("lidar_top"))
    prior_rot, prior_trans = h.pose_error(prior.base_T("lidar_top"), gt.base_T("lidar_top"))
    max_rot, max_trans = h.real_tolerance()
    print(f"service result: {rot:.3f} deg / {trans:.4f} m from the truth (prior {prior_rot:.3f} / {prior_trans:.4f})")
    assert rot <= max_rot and trans <= max_trans, f"error {rot:.3f} deg / {trans:.3f} m vs the ground truth"
    assert lid["frames_used"] >= 1 and len(lid["cameras"]) == len(gt.cameras)
    for url in done["links"]["artifacts"]:
        media = "image/png" if url.endswith(".png") else "application/octet-stream"  # and review.mcap
        assert client.get(url).headers["content-type"] == media
    assert any(url.endswith("/review.mcap") for url in done["links"]["artifacts"])
    models = client.get("/v1/models").json()
    assert models["loaded"] and models["models"][0]["checkpoint_sha256"] == res["model"]["checkpoint_sha256"]
    return lid


def test_real_engine_from_an_upload_matches_the_engine_in_process(client, drive):
    """The service's answer for an uploaded log is the engine's own answer for that file."""
    gt, _, log, prior = drive
    upload_id = h.upload(client, log)
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(),
                                                     "max_frames": FRAMES})
    assert job.status_code == 202, job.text
    lid = _check(client, job.json()["id"], gt, prior)

    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model

    direct = calibrate(prior, McapSource(path=log), CalibrationOptions(max_frames=FRAMES, overlays=False),
                       model=load_model(os.environ.get("CALIBBEV_CHECKPOINT"))).lidars[0]
    rot, trans = h.pose_error(lid["rig_T_lidar"], direct.rig_T_lidar)
    assert rot < 1e-3 and trans < 1e-5, (rot, trans)
    assert lid["frames_used"] == direct.frames_used and lid["frames_rejected"] == direct.frames_rejected
    assert [c["status"] for c in lid["cameras"]] == [c.status for c in direct.cameras]


def test_real_engine_from_a_log_with_video_cameras(client, drive, tmp_path):
    """The same drive with every camera recorded as an H.264 stream (foxglove.CompressedVideo), as fleet recorders
    store them: the upload is accepted and calibrated to the same tolerance."""
    from calibbev.data.mcap_write import write_log

    gt, frames, _, prior = drive
    log = write_log(tmp_path / "video.mcap", gt, frames, encoding="foxglove-protobuf", image_format="h264")
    upload_id = h.upload(client, log)
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(),
                                                     "max_frames": FRAMES})
    assert job.status_code == 202, job.text
    _check(client, job.json()["id"], gt, prior)


def test_real_engine_from_frames(client, drive):
    gt, frames, _, prior = drive
    parts = [("files", (n, x, "application/octet-stream")) for n, x in h.frame_files(frames)]
    job = client.post("/v1/calibration-jobs:frames", data={"rig": prior.to_json()}, files=parts)
    assert job.status_code == 202, job.text
    _check(client, job.json()["id"], gt, prior)


def test_real_engine_cancellation(client, drive):
    _, _, log, prior = drive
    upload_id = h.upload(client, log)
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(),
                                                     "max_frames": FRAMES}).json()
    h.wait_job(client, job["id"], until=("running", "succeeded"), timeout=300)
    client.post(f"/v1/calibration-jobs/{job['id']}:cancel")
    done = h.wait_job(client, job["id"], timeout=900)
    assert done["state"] in ("cancelled", "succeeded")  # a fast engine may finish before the next batch
    if done["state"] == "cancelled":
        assert done["progress"] < 1.0
