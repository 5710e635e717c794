"""The service as deployed: a real uvicorn process on a loopback port, spoken to over HTTP."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import httpx
import pytest

from tests.service import helpers as h

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    srv = h.LiveServer(tmp_path_factory.mktemp("live") / "data", env={"CALIBBEV_MAX_UPLOAD_BYTES": str(8 * 2**20),
                                                                      "CALIBBEV_BATCH_SIZE": "1"})
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


def _stream(path: Path, chunk: int = 256 * 1024):
    with open(path, "rb") as f:
        while block := f.read(chunk):
            yield block


def test_life_cycle_over_http(http, sim_log: Path, sim_frames, rig, prior):
    r = http.post("/v1/uploads", content=_stream(sim_log), headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 201, r.text  # a chunked, streamed body
    upload_id = r.json()["id"]
    job = http.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(), "max_frames": 3})
    assert job.status_code == 202 and job.headers["location"].endswith(job.json()["id"])
    files = [("files", (n, x, "application/octet-stream")) for n, x in h.frame_files(sim_frames)]
    fjob = http.post("/v1/calibration-jobs:frames", data={"rig": prior.to_json()}, files=files)
    assert fjob.status_code == 202, fjob.text
    for j in (job.json(), fjob.json()):
        done = h.wait_job(http, j["id"], timeout=60)
        assert done["state"] == "succeeded", done
        res = http.get(f"/v1/calibration-jobs/{j['id']}/result").json()
        assert res["lidars"][0]["frames_used"] + res["lidars"][0]["frames_rejected"] == 3
        for url in done["links"]["artifacts"]:  # overlay PNGs (and review.mcap from the real engine)
            media = "image/png" if url.endswith(".png") else "application/octet-stream"
            assert http.get(url).headers["content-type"] == media
    lid = http.get(f"/v1/calibration-jobs/{job.json()['id']}/result").json()["lidars"][0]
    h.assert_ground_truth_reached(lid["rig_T_lidar"], rig)
    assert http.get("/v1/models").json()["loaded"] is True
    metrics = http.get("/metrics").text
    assert "calibbev_upload_bytes_total" in metrics and 'route="/v1/uploads"' in metrics


def test_bad_inputs_leave_the_server_healthy(http, server, sim_log: Path):
    raw = sim_log.read_bytes()
    h.assert_problem(http.post("/v1/uploads", content=raw[: len(raw) // 2],
                               headers={"Content-Type": "application/octet-stream"}), 422, "corrupt-file")
    h.assert_problem(http.post("/v1/uploads", content=raw, headers={"Content-Type": "text/plain"}), 415)
    h.assert_problem(http.post("/v1/uploads", content=b"\0" * (8 * 2**20 + 1),
                               headers={"Content-Type": "application/octet-stream"}), 413, "payload-too-large")

    def big():
        for _ in range(10):
            yield b"\0" * 2**20

    h.assert_problem(http.post("/v1/uploads", content=big(), headers={"Content-Type": "application/octet-stream"}),
                     413, "payload-too-large")
    h.assert_problem(http.post("/v1/rigs", content=b"[", headers={"Content-Type": "application/json"}), 422)
    h.assert_problem(http.get("/v1/calibration-jobs/job_01ARZ3NDEKTSV4RRFFQ69G5FAV"), 404)
    # a client that sends half a body and hangs up
    with socket.create_connection(("127.0.0.1", server.port)) as s:
        s.sendall(b"POST /v1/uploads HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                  b"Content-Length: 100000\r\n\r\n" + raw[:5000])
    deadline = time.monotonic() + 10
    while list((server.data_dir / "tmp").glob("*.part")):  # the partial file goes once the server sees the hang-up
        assert time.monotonic() < deadline, "a partial upload was left behind"
        time.sleep(0.05)
    assert http.get("/healthz").status_code == 200
    assert http.get("/readyz").status_code == 200
    assert server.proc.poll() is None


def test_openapi_has_stable_operation_ids(http):
    spec = http.get("/openapi.json").json()
    ops = {o["operationId"] for p in spec["paths"].values() for o in p.values() if isinstance(o, dict)}
    assert {"createRig", "listRigs", "getRig", "updateRig", "deleteRig", "importRig", "exportRig", "applyJobResult",
            "getRigVersion", "createUpload", "getUpload", "inspectUpload", "deleteUpload", "createCalibrationJob",
            "createCalibrationJobFromFrames", "listCalibrationJobs", "getCalibrationJob", "getCalibrationResult",
            "getCalibrationArtifact", "cancelCalibrationJob", "listModels", "getHealth", "getReadiness",
            "getMetrics"} <= ops
    assert "/v1/rigs/{rig_id}:export" in spec["paths"] and "/v1/calibration-jobs:frames" in spec["paths"]
