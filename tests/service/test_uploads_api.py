"""MCAP uploads: streamed, size-limited, hashed, validated (broken files are 4xx and leave nothing behind)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tests.calibbev.data.mcap_testlib import strip_summary
from tests.service import helpers as h

LIMIT = 8 * 2**20


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("uploads")
    with h.app_client(h.settings(data, embedded_worker=False, max_upload_bytes=LIMIT, max_body_bytes=64 * 1024)) as c:
        yield c, data


def leftovers(data: Path) -> list[str]:
    return sorted(p.name for p in (data / "uploads").iterdir()) + sorted(p.name for p in (data / "tmp").iterdir())


def post(client, content, content_type="application/octet-stream", **headers):
    return client.post("/v1/uploads", content=content, headers={"Content-Type": content_type, **headers})


def test_upload_get_inspect_delete(env, sim_log: Path, rig):
    client, data = env
    raw = sim_log.read_bytes()
    r = post(client, raw, **{"X-Filename": "../../etc/drive.mcap", "X-Content-SHA256": hashlib.sha256(raw).hexdigest()})
    assert r.status_code == 201, r.text
    up = r.json()
    assert r.headers["location"] == f"/v1/uploads/{up['id']}"
    assert (up["status"], up["size_bytes"], up["sha256"]) == ("ready", len(raw), hashlib.sha256(raw).hexdigest())
    assert up["filename"] == "drive.mcap"  # metadata only; never a path
    inv = up["inventory"]
    assert "path" not in inv and inv["summary_present"] and inv["message_count"] > 0
    assert {t["kind"] for t in inv["topics"]} >= {"image", "cloud", "camera_info"}
    assert (data / "uploads" / f"{up['id']}.mcap").read_bytes() == raw
    assert client.get(f"/v1/uploads/{up['id']}").json() == up
    assert up["id"] in [u["id"] for u in client.get("/v1/uploads").json()["items"]]

    ins = client.get(f"/v1/uploads/{up['id']}/inspect").json()
    assert ins["rig_source"] == "embedded" and ins["sync"]["frames_synced"] == 3
    client.post("/v1/rigs", json={"id": "insp", "rig": rig.to_dict()})
    ins = client.get(f"/v1/uploads/{up['id']}/inspect", params={"rig_id": "insp"}).json()
    assert (ins["rig_source"], ins["rig_id"], ins["rig_version"], ins["sync"]["frames_synced"]) == \
        ("registry", "insp", 1, 3)
    h.assert_problem(client.get(f"/v1/uploads/{up['id']}/inspect", params={"rig_id": "nope"}), 404)

    assert client.delete(f"/v1/uploads/{up['id']}").status_code == 204
    h.assert_problem(client.get(f"/v1/uploads/{up['id']}"), 404, "not-found")
    assert not (data / "uploads" / f"{up['id']}.mcap").exists()


def test_upload_without_summary_is_accepted(env, sim_log: Path, tmp_path: Path):
    client, _ = env
    bare = strip_summary(sim_log, tmp_path / "bare.mcap")
    r = post(client, bare.read_bytes())
    assert r.status_code == 201, r.text
    assert r.json()["inventory"]["summary_present"] is False


@pytest.mark.parametrize(("cut", "why"), [(0.5, "truncated"), (0.97, "truncated"), (None, "garbage"),
                                          (None, "bag"), (None, "empty")])
def test_broken_uploads_are_rejected_and_deleted(env, sim_log: Path, cut, why):
    client, data = env
    raw = sim_log.read_bytes()
    before = leftovers(data)
    rows = len(client.get("/v1/uploads", params={"limit": 1000}).json()["items"])
    content = {"truncated": raw[: int(len(raw) * cut)] if cut else b"", "garbage": b"not an mcap file at all" * 100,
               "bag": b"#ROSBAG V2.0\n" + b"\0" * 100, "empty": b""}[why]
    b = h.assert_problem(post(client, content), 422)
    assert b["code"] == "corrupt-file"
    assert leftovers(data) == before  # nothing stays on disk
    assert len(client.get("/v1/uploads", params={"limit": 1000}).json()["items"]) == rows
    assert client.get("/healthz").status_code == 200


def test_wrong_content_type_is_415(env, sim_log: Path):
    client, _ = env
    for ct in ("application/json", "multipart/form-data; boundary=x", ""):
        h.assert_problem(post(client, sim_log.read_bytes(), ct), 415, "unsupported-media-type")


def test_oversized_uploads_are_413(env):
    client, data = env
    before = leftovers(data)
    # declared: refused before the body is read
    h.assert_problem(post(client, b"\0" * (LIMIT + 1)), 413, "payload-too-large")

    def chunks():  # chunked (no Content-Length): refused while streaming
        for _ in range(LIMIT // 2**20 + 2):
            yield b"\x89MCAP0\r\n" + b"\0" * (2**20 - 8)

    h.assert_problem(post(client, chunks()), 413, "payload-too-large")
    assert leftovers(data) == before
    assert client.get("/healthz").status_code == 200


def test_checksum_mismatch_is_422(env, sim_log: Path):
    client, data = env
    before = leftovers(data)
    b = h.assert_problem(post(client, sim_log.read_bytes(), **{"X-Content-SHA256": "0" * 64}), 422, "bad-input")
    assert "checksum" in b["detail"]
    h.assert_problem(post(client, sim_log.read_bytes(), **{"X-Content-SHA256": "xyz"}), 422)
    assert leftovers(data) == before


def test_json_bodies_have_their_own_limit(env, rig):
    client, _ = env
    big = {"id": "big", "rig": {**rig.to_dict(), "metadata": {"pad": "x" * 100_000}}}
    h.assert_problem(client.post("/v1/rigs", json=big), 413, "payload-too-large")


def test_unknown_ids_are_404(env):
    client, _ = env
    for path in ("/v1/uploads/upl_01ARZ3NDEKTSV4RRFFQ69G5FAV", "/v1/uploads/upl_01ARZ3NDEKTSV4RRFFQ69G5FAV/inspect"):
        h.assert_problem(client.get(path), 404, "not-found")
    h.assert_problem(client.get("/v1/uploads/..%2F..%2Fetc%2Fpasswd"), 404)  # no route has slashes in an id
    h.assert_problem(client.get("/v1/uploads/..passwd"), 422)  # not an id: refused before any lookup
    h.assert_problem(client.delete("/v1/uploads/upl_01ARZ3NDEKTSV4RRFFQ69G5FAV"), 404)
