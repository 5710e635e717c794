"""Calibration jobs end to end against the app (embedded worker process, engine double unless
CALIBBEV_TEST_REAL_ENGINE=1): life cycle from an upload and from multipart frames, idempotency, cancellation,
pagination, failures, and every bad input as a 4xx problem."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibbev.results import CalibrationResult
from calibbev.rig import Rig
from tests.service import helpers as h


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("jobs")
    s = h.settings(data, batch_size=1, max_frames_per_job=20)
    with h.app_client(s, engine_factory=h.engine_factory_for_tests(state_dir=str(data / "double"))) as c:
        h.wait_ready(c)
        yield c, data


@pytest.fixture(scope="module")
def upload_id(env, sim_log: Path) -> str:
    return h.upload(env[0], sim_log)


def submit(client, **body):
    return client.post("/v1/calibration-jobs", json=body)


def test_life_cycle_from_an_upload(env, upload_id, rig, prior):
    client, _ = env
    client.post("/v1/rigs", json={"id": "life", "rig": prior.to_dict()})
    r = submit(client, upload_id=upload_id, rig_id="life", max_frames=3)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/calibration-jobs/{job['id']}" == job["links"]["self"]
    assert (job["state"], job["rig_id"], job["rig_version"], job["source"]) == ("queued", "life", 1, "upload")
    done = h.wait_job(client, job["id"])
    assert done["state"] == "succeeded", done
    assert (done["progress"], done["stage"], done["attempts"], done["error"]) == (1.0, "done", 1, None)
    assert done["started_at"] and done["finished_at"] and done["duration_s"] > 0

    res = CalibrationResult.model_validate(client.get(f"/v1/calibration-jobs/{job['id']}/result").json())
    lid = res.lidar("lidar_top")
    h.assert_ground_truth_reached(lid.rig_T_lidar, rig)
    np.testing.assert_allclose(lid.prior_rig_T_lidar, prior.base_T("lidar_top"), atol=1e-9)
    d_rot, d_trans = h.pose_error(lid.rig_T_lidar, prior.base_T("lidar_top"))
    assert lid.delta_from_prior.rot_deg == pytest.approx(d_rot, abs=1e-3)
    assert lid.delta_from_prior.trans_m == pytest.approx(d_trans, abs=1e-4)
    assert lid.frames_used + lid.frames_rejected == 3 and len(lid.cameras) == 6
    # the job document summarises each LiDAR's verdict from the stored result (and the list carries it too)
    (summary,) = done["summary"]
    assert summary["lidar_id"] == "lidar_top" and summary["verdict"] == lid.verdict and lid.verdict is not None
    assert summary["drift"] == lid.drift and summary["delta_from_prior"]["rot_deg"] == lid.delta_from_prior.rot_deg
    assert summary["suspect_cameras"] == [c.camera_id for c in lid.cameras if c.status == "suspect"]
    listed = next(j for j in client.get("/v1/calibration-jobs").json()["items"] if j["id"] == job["id"])
    assert listed["summary"] == done["summary"]

    # artifacts: exactly the listed files, served as PNGs of the camera size
    assert sorted(done["artifacts"]) == sorted(res.artifacts)
    assert {c.overlay for c in lid.cameras} <= set(res.artifacts)
    for url, cam in zip(done["links"]["artifacts"], lid.cameras, strict=False):
        a = client.get(url)
        assert a.status_code == 200 and a.headers["content-type"] == "image/png"
        img = cv2.imdecode(np.frombuffer(a.content, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0
        # prior | white gap | result, each at the camera's 64 px width (the engine's layout, which the double uses)
        assert img.shape[1] == 2 * 64 + 2 and img.shape[0] > 48
        assert (img[img.shape[0] // 2, 64:66] == 255).all()
        assert cam.overlay in res.artifacts
    for bad in ("result.json", "..%2Fresult.json", ".hidden.png", "overlay_none.png"):
        h.assert_problem(client.get(f"/v1/calibration-jobs/{job['id']}/artifacts/{bad}"), 404)

    # the result becomes a new rig version with provenance
    r = client.post("/v1/rigs/life:apply", params={"job_id": job["id"]})
    assert r.status_code == 201, r.text
    v2 = r.json()
    assert (v2["version"], v2["source"], v2["source_job_id"], v2["base_version"]) == (2, "job", job["id"], 1)
    np.testing.assert_allclose(Rig.parse(v2["rig"]).base_T("lidar_top"), lid.rig_T_lidar, atol=1e-9)
    assert Rig.parse(v2["rig"]).sensor("lidar_top").extrinsic.source == "calibrated"

    text = client.get("/metrics").text
    assert 'calibbev_jobs{state="succeeded"}' in text
    assert 'calibbev_job_duration_seconds_count{state="succeeded"}' in text
    assert 'route="/v1/calibration-jobs/{job_id}"' in text


def test_life_cycle_from_frames(env, sim_frames, prior):
    client, data = env
    files = [("files", (name, content, "application/octet-stream")) for name, content in h.frame_files(sim_frames)]
    r = client.post("/v1/calibration-jobs:frames", data={"rig": prior.to_json(), "options": '{"max_frames": 3}'},
                    files=files)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["source"] == "frames" and job["upload_id"] is None
    stored = sorted(p.name for p in (data / "jobs" / job["id"] / "frames").iterdir())
    assert stored == sorted([f"{i:06d}{Path(n).suffix}" for i, (n, _) in enumerate(h.frame_files(sim_frames))]
                            + ["manifest.json"])  # generated names only
    done = h.wait_job(client, job["id"])
    assert done["state"] == "succeeded", done
    res = client.get(f"/v1/calibration-jobs/{job['id']}/result").json()
    lid = res["lidars"][0]
    assert lid["frames_used"] + lid["frames_rejected"] == 3 and res["frames_total"] == 3
    if not h.real_engine_requested():  # frames carry no ground truth: the double keeps the prior
        np.testing.assert_allclose(res["lidars"][0]["rig_T_lidar"], prior.base_T("lidar_top"), atol=1e-9)


def test_idempotency(env, upload_id, rig, sim_frames):
    client, _ = env
    body = {"upload_id": upload_id, "rig": rig.to_dict(), "max_frames": 2}
    a = client.post("/v1/calibration-jobs", json=body, headers={"Idempotency-Key": "same-1"})
    b = client.post("/v1/calibration-jobs", json=body, headers={"Idempotency-Key": "same-1"})
    assert (a.status_code, b.status_code) == (202, 200)
    assert a.json()["id"] == b.json()["id"] and b.headers["idempotent-replayed"] == "true"
    assert b.headers["location"] == a.headers["location"]
    h.assert_problem(client.post("/v1/calibration-jobs", json={**body, "max_frames": 3},
                                 headers={"Idempotency-Key": "same-1"}), 422, "idempotency-key-reused")
    c = client.post("/v1/calibration-jobs", json=body, headers={"Idempotency-Key": "other"})
    assert c.status_code == 202 and c.json()["id"] != a.json()["id"]

    files = h.frame_files(sim_frames[:1])
    parts = [("files", (n, x, "application/octet-stream")) for n, x in files]
    f1 = client.post("/v1/calibration-jobs:frames", data={"rig": rig.to_json()}, files=parts,
                     headers={"Idempotency-Key": "frames-1"})
    f2 = client.post("/v1/calibration-jobs:frames", data={"rig": rig.to_json()}, files=parts,
                     headers={"Idempotency-Key": "frames-1"})
    assert (f1.status_code, f2.status_code) == (202, 200) and f1.json()["id"] == f2.json()["id"]
    changed = [("files", (n, x if not n.endswith(".bin") else x[:-16], "application/octet-stream"))
               for n, x in files]
    h.assert_problem(client.post("/v1/calibration-jobs:frames", data={"rig": rig.to_json()}, files=changed,
                                 headers={"Idempotency-Key": "frames-1"}), 422, "idempotency-key-reused")
    for j in (a, c, f1):
        h.wait_job(client, j.json()["id"])


@h.needs_double
def test_cancel_queued_and_running(env, upload_id, rig):
    client, _ = env
    slow = h.with_knobs(rig, delay_s=0.4).to_dict()
    a = submit(client, upload_id=upload_id, rig=slow, max_frames=3).json()
    b = submit(client, upload_id=upload_id, rig=slow, max_frames=3).json()
    h.wait_job(client, a["id"], until=("running",))
    h.assert_problem(client.get(f"/v1/calibration-jobs/{a['id']}/result"), 409, "conflict")
    r = client.post(f"/v1/calibration-jobs/{b['id']}:cancel")  # queued behind a: cancelled at once
    assert r.status_code == 200 and r.json()["state"] == "cancelled" and r.json()["attempts"] == 0
    r = client.post(f"/v1/calibration-jobs/{a['id']}:cancel")  # running: stops between batches
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    done = h.wait_job(client, a["id"])
    assert (done["state"], done["stage"], done["attempts"]) == ("cancelled", "cancelled", 1)
    assert done["progress"] < 1.0
    h.assert_problem(client.get(f"/v1/calibration-jobs/{a['id']}/result"), 409)
    assert client.post(f"/v1/calibration-jobs/{a['id']}:cancel").status_code == 200  # idempotent
    ok = submit(client, upload_id=upload_id, rig=rig.to_dict(), max_frames=1).json()
    h.wait_job(client, ok["id"])
    h.assert_problem(client.post(f"/v1/calibration-jobs/{ok['id']}:cancel"), 409, "conflict")


def test_list_filters_and_pagination(env, upload_id, rig):
    client, _ = env
    client.post("/v1/rigs", json={"id": "paged", "rig": rig.to_dict()})
    ids = [submit(client, upload_id=upload_id, rig_id="paged", max_frames=1).json()["id"] for _ in range(5)]
    for j in ids:
        h.wait_job(client, j)
    seen, cursor = [], None
    while True:
        params = {"rig_id": "paged", "limit": 2, **({"cursor": cursor} if cursor else {})}
        page = client.get("/v1/calibration-jobs", params=params).json()
        assert len(page["items"]) <= 2
        seen += [j["id"] for j in page["items"]]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert seen == sorted(ids, reverse=True)  # newest first, each once
    ok = client.get("/v1/calibration-jobs", params={"state": "succeeded", "limit": 100}).json()["items"]
    assert set(ids) <= {j["id"] for j in ok} and all(j["state"] == "succeeded" for j in ok)
    assert client.get("/v1/calibration-jobs", params={"state": "cancelled", "rig_id": "paged"}).json()["items"] == []
    h.assert_problem(client.get("/v1/calibration-jobs", params={"state": "bogus"}), 422)
    h.assert_problem(client.get("/v1/calibration-jobs", params={"limit": 0}), 422)


def test_engine_errors_fail_the_job_with_a_problem(env, upload_id, rig):
    client, _ = env
    d = rig.to_dict()
    for s in d["sensors"]:
        if s["type"] == "lidar":
            s.update(topic="/no/such/points", frame_id="no_such_frame")
    job = submit(client, upload_id=upload_id, rig=d, max_frames=2).json()
    done = h.wait_job(client, job["id"])
    assert done["state"] == "failed" and done["attempts"] == 1  # deterministic: not retried
    assert 400 <= done["error"]["status"] < 500 and done["error"]["detail"]


@h.needs_double
def test_a_transient_crash_is_retried(env, upload_id, rig):
    from tests.service.engine_double import crash_marker

    client, data = env
    marker = crash_marker(data / "double", "transient-1")
    job = submit(client, upload_id=upload_id, rig=h.with_knobs(rig, crash_once="transient-1").to_dict(),
                 max_frames=1).json()
    done = h.wait_job(client, job["id"])
    assert marker.exists() and done["state"] == "succeeded" and done["attempts"] == 2
    assert "RuntimeError" in done["notes"][0] and "simulated transient failure" not in done["notes"][0]  # words only


@pytest.mark.parametrize(("body", "status", "code"), [
    ({"upload_id": "upl_01ARZ3NDEKTSV4RRFFQ69G5FAV", "rig_id": "life"}, 404, "not-found"),
    ({"upload_id": "nope", "rig_id": "life"}, 404, "not-found"),
    ({"upload_id": "@", "rig_id": "no-such-rig"}, 404, "not-found"),
    ({"upload_id": "@"}, 422, "validation-error"),
    ({"upload_id": "@", "rig_id": "life", "rig": "@rig"}, 422, "validation-error"),
    ({"upload_id": "@", "rig": "@rig", "lidar_ids": ["cam_front"]}, 422, "bad-input"),
    ({"upload_id": "@", "rig": "@rig", "max_frames": 21}, 422, "bad-input"),
    ({"upload_id": "@", "rig": "@rig", "max_frames": 0}, 422, "validation-error"),
    ({"upload_id": "@", "rig": "@rig", "start_ns": 5, "end_ns": 4}, 422, "validation-error"),
    ({"upload_id": "@", "rig": {"name": "broken"}}, 422, "validation-error"),
    ({"upload_id": "@", "rig": "@rig", "surprise": 1}, 422, "validation-error"),
])
def test_bad_job_requests(env, upload_id, rig, body, status, code):
    client, _ = env
    client.post("/v1/rigs", json={"id": "life", "rig": rig.to_dict()})
    body = {k: (upload_id if v == "@" else rig.to_dict() if v == "@rig" else v) for k, v in body.items()}
    before = client.get("/v1/calibration-jobs", params={"limit": 1000}).json()["items"]
    h.assert_problem(client.post("/v1/calibration-jobs", json=body), status, code)
    assert client.get("/v1/calibration-jobs", params={"limit": 1000}).json()["items"] == before


def test_unknown_and_malformed_job_ids(env):
    client, _ = env
    unknown = "job_01ARZ3NDEKTSV4RRFFQ69G5FAV"
    for path in ("", "/result", "/artifacts/x.png"):
        h.assert_problem(client.get(f"/v1/calibration-jobs/{unknown}{path}"), 404, "not-found")
    h.assert_problem(client.post(f"/v1/calibration-jobs/{unknown}:cancel"), 404, "not-found")
    h.assert_problem(client.get("/v1/calibration-jobs/not-an-id"), 422)


def _png(w: int = 64, h_: int = 48) -> bytes:
    ok, buf = cv2.imencode(".png", np.zeros((h_, w, 3), np.uint8))
    assert ok
    return buf.tobytes()


def _bin(points: np.ndarray) -> bytes:
    return points.astype("<f4").tobytes()


def _npy(obj: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, obj, allow_pickle=True)
    return b.getvalue()


GOOD_CLOUD = _bin(np.random.default_rng(0).normal(0, 10, (500, 4)))
NAN_CLOUD = _bin(np.array([[1, 2, 3, 4], [np.nan, 0, 0, 0]]))


@pytest.mark.parametrize(("files", "code"), [
    ([("cam_front__0.png", b"\x89PNG\r\n\x1a\n" + b"junk" * 50)], "corrupt-file"),
    ([("cam_front__0.png", _png()[:-30])], "corrupt-file"),
    ([("cam_front__0.jpg", _png())], "corrupt-file"),
    ([("cam_front__0.png", _png(32, 32))], "bad-input"),
    ([("cam_front__0.png", _png()), ("lidar_top__0.bin", NAN_CLOUD)], "bad-input"),
    ([("cam_front__0.png", _png()), ("lidar_top__0.bin", GOOD_CLOUD[:-3])], "corrupt-file"),
    ([("cam_front__0.png", _png()), ("lidar_top__0.npy", _npy(np.array([{"a": 1}], dtype=object)))], None),
    ([("cam_front__0.png", _png()), ("lidar_top__0.npy", _npy(np.zeros((5, 2), np.float32)))], None),
    ([("cam_front__0.png", _png()), ("lidar_top__0.pcd", b"VERSION .7\nFIELDS x y\n")], None),
    ([("cam_front__0.bin", GOOD_CLOUD)], "bad-input"),
    ([("lidar_top__0.png", _png())], "bad-input"),
    ([("cam_nope__0.png", _png())], "bad-input"),
    ([("front.png", _png())], "bad-input"),
    ([("cam_front__0.tiff", _png())], "unsupported-format"),
    ([("../cam_front__0.png", _png())], "bad-input"),
    ([("cam_front__0.png", _png()), ("cam_front__00.png", _png())], "bad-input"),
    ([("cam_front__0.png", _png())], "insufficient-data"),
    ([("lidar_top__0.bin", GOOD_CLOUD)], "insufficient-data"),
    ([(f"cam_front__{i}.png", _png()) for i in range(21)], "limit-exceeded"),
])
def test_bad_frame_files_are_refused_before_queueing(env, rig, files, code):
    client, data = env
    before_dirs = sorted((data / "jobs").iterdir()) if (data / "jobs").exists() else []
    before = len(client.get("/v1/calibration-jobs", params={"limit": 1000}).json()["items"])
    parts = [("files", (n, x, "application/octet-stream")) for n, x in files]
    r = client.post("/v1/calibration-jobs:frames", data={"rig": rig.to_json()}, files=parts)
    assert 400 <= r.status_code < 500, r.text
    b = h.assert_problem(r, r.status_code, code)
    assert b["detail"]
    assert len(client.get("/v1/calibration-jobs", params={"limit": 1000}).json()["items"]) == before
    after_dirs = sorted((data / "jobs").iterdir()) if (data / "jobs").exists() else []
    assert after_dirs == before_dirs  # nothing of the refused request stays on disk
    assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize(("fields", "code"), [
    ({"rig": "{not json"}, "invalid-rig"),
    ({"rig": json.dumps({"name": "x", "sensors": []})}, "invalid-rig"),
    ({"rig": "@rig", "options": '{"max_frames": "many"}'}, "bad-input"),
    ({"rig": "@rig", "options": '{"point_fields": 7}'}, "bad-input"),
    ({"rig": "@rig", "options": "[1, 2"}, "bad-input"),
    ({}, "validation-error"),
])
def test_bad_multipart_fields(env, rig, fields, code):
    client, _ = env
    data = {k: (rig.to_json() if v == "@rig" else v) for k, v in fields.items()}
    files = [("files", ("cam_front__0.png", _png(), "image/png")), ("files", ("lidar_top__0.bin", GOOD_CLOUD,
                                                                               "application/octet-stream"))]
    h.assert_problem(client.post("/v1/calibration-jobs:frames", data=data, files=files), 422, code)
    h.assert_problem(client.post("/v1/calibration-jobs:frames", data={"rig": rig.to_json()}), 422,
                     "validation-error")  # no files at all


@h.needs_double
def test_a_result_without_a_calibrated_lidar_cannot_be_applied(env, upload_id, rig):
    """From the true rig the double confirms the prior: applying that job's result has nothing to apply (409) and
    creates no version."""
    client, _ = env
    client.post("/v1/rigs", json={"id": "truth", "rig": rig.to_dict()})
    job = submit(client, upload_id=upload_id, rig_id="truth", max_frames=2).json()
    done = h.wait_job(client, job["id"])
    assert done["summary"][0]["verdict"] == "confirmed" and not done["summary"][0]["drift"]
    body = h.assert_problem(client.post("/v1/rigs/truth:apply", params={"job_id": job["id"]}), 409, "conflict")
    assert "nothing to apply" in body["detail"]
    assert client.get("/v1/rigs/truth").json()["version"] == 1
