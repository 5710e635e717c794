"""The rig registry: versions, import/export for every format, ':verb' routes, validation errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibbev.rig import Rig
from calibbev.rig_formats import FORMATS, export_rig, get_format
from tests.service import helpers as h


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    with h.app_client(h.settings(tmp_path_factory.mktemp("rigs"), embedded_worker=False)) as c:
        yield c


def test_create_get_update_versions_delete(client, rig):
    d = rig.to_dict()
    r = client.post("/v1/rigs", json={"id": "van-1", "rig": d})
    assert r.status_code == 201 and r.headers["location"] == "/v1/rigs/van-1/versions/1"
    body = r.json()
    assert (body["version"], body["latest_version"], body["source"]) == (1, 1, "api")
    assert Rig.parse(body["rig"]) == rig
    h.assert_problem(client.post("/v1/rigs", json={"id": "van-1", "rig": d}), 409, "conflict")

    T = rig.base_T("lidar_top").copy()
    T[0, 3] += 0.01
    moved = rig.with_sensor_pose("lidar_top", T, "measured")
    d2 = {**moved.to_dict(), "name": "van-1-remounted"}
    r = client.put("/v1/rigs/van-1", json={"rig": d2, "expected_version": 1})
    assert r.status_code == 200 and r.json()["version"] == 2 and r.json()["base_version"] == 1
    h.assert_problem(client.put("/v1/rigs/van-1", json={"rig": d2, "expected_version": 1}), 409, "conflict")
    latest = client.get("/v1/rigs/van-1").json()
    assert (latest["version"], latest["name"]) == (2, "van-1-remounted")
    np.testing.assert_allclose(Rig.parse(latest["rig"]).base_T("lidar_top"), T, atol=1e-9)
    old = client.get("/v1/rigs/van-1/versions/1").json()
    assert old["name"] == rig.name and Rig.parse(old["rig"]) == rig  # old versions stay readable
    assert client.get("/v1/rigs/van-1", params={"version": 1}).json()["sha256"] == old["sha256"]
    assert [v["version"] for v in client.get("/v1/rigs/van-1/versions").json()["items"]] == [1, 2]
    h.assert_problem(client.get("/v1/rigs/van-1/versions/3"), 404, "not-found")
    assert client.delete("/v1/rigs/van-1").status_code == 204
    h.assert_problem(client.get("/v1/rigs/van-1"), 404, "not-found")
    h.assert_problem(client.get("/v1/rigs/van-1/versions/1"), 404, "not-found")
    h.assert_problem(client.delete("/v1/rigs/van-1"), 404, "not-found")


def test_generated_ids_and_pagination(client, rig):
    ids = {client.post("/v1/rigs", json={"rig": rig.to_dict()}).json()["rig_id"] for _ in range(5)}
    assert all(i.startswith("rig_") for i in ids) and len(ids) == 5
    seen, cursor = [], None
    while True:
        page = client.get("/v1/rigs", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        assert len(page["items"]) <= 2
        seen += [r["id"] for r in page["items"]]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert seen == sorted(seen) and ids <= set(seen) and len(seen) == len(set(seen))
    h.assert_problem(client.get("/v1/rigs", params={"cursor": "garbage!"}), 422, "bad-input")


@pytest.mark.parametrize("body", [
    {"rig": {"name": "x"}},
    {"rig": {"name": "x", "sensors": [{"id": "c", "type": "camera", "frame_id": "c", "extrinsic": {
        "parent": "base_link", "translation": {"x": 0, "y": 0, "z": 0},
        "rotation": {"qw": 2, "qx": 0, "qy": 0, "qz": 0}}}]}},
    {"id": "UPPER", "rig": None},
    {"rig": {}, "extra": 1},
])
def test_malformed_rigs_are_422_with_field_errors(client, body):
    b = h.assert_problem(client.post("/v1/rigs", json=body), 422, "validation-error")
    assert b["errors"] and all({"field", "message"} <= set(e) for e in b["errors"])


def test_not_json_is_422(client):
    r = client.post("/v1/rigs", content=b"{not json", headers={"Content-Type": "application/json"})
    h.assert_problem(r, 422)


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_every_format(client, rig, fmt):
    client.post("/v1/rigs", json={"id": "exp", "rig": rig.to_dict()})
    r = client.get("/v1/rigs/exp:export", params={"format": fmt})
    assert r.status_code == 200, r.text
    assert r.text == export_rig(rig, fmt)
    assert "attachment" in r.headers["content-disposition"]


def test_export_unknown_format_and_rig(client, rig):
    client.post("/v1/rigs", json={"id": "exp", "rig": rig.to_dict()})
    h.assert_problem(client.get("/v1/rigs/exp:export", params={"format": "nope"}), 422)
    h.assert_problem(client.get("/v1/rigs/missing:export"), 404, "not-found")


@pytest.mark.parametrize("fmt", [f for f in FORMATS if get_format(f).import_ is not None])
def test_import_round_trips(client, rig, fmt):
    text = export_rig(rig, fmt)
    needs_base = fmt in ("kalibr", "autoware", "koide", "tf_static")
    params = {"format": fmt, "rig_id": f"imp-{fmt}"}
    if needs_base:
        h.assert_problem(client.post("/v1/rigs:import", params=params, content=text), 422, "bad-input")
        client.post("/v1/rigs", json={"id": f"imp-{fmt}", "rig": rig.to_dict()})
    r = client.post("/v1/rigs:import", params=params, content=text, headers={"Content-Type": "text/plain"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["source"] == f"import:{fmt}" and body["version"] == (2 if needs_base else 1)
    got = Rig.parse(body["rig"])
    compared = 0
    for s in rig.lidars + rig.cameras:  # tf_static names sensors by frame id
        sid = s.id if s.id in got.sensor_ids else s.frame_id
        if sid in got.sensor_ids:
            np.testing.assert_allclose(got.base_T(sid), rig.base_T(s.id), atol=1e-6)
            compared += 1
    assert compared >= (1 if fmt == "koide" else 2)


def test_import_broken_files_are_4xx(client):
    h.assert_problem(client.post("/v1/rigs:import", params={"format": "calibbev"}, content=b"{broken"), 422,
                     "corrupt-file")
    h.assert_problem(client.post("/v1/rigs:import", params={"format": "calibbev"}, content=b"\xff\xfe\x00"), 422)
    h.assert_problem(client.post("/v1/rigs:import", params={"format": "urdf"}, content=b"<robot/>"), 422)
    h.assert_problem(client.post("/v1/rigs:import", params={"format": "calibbev"},
                                 content=json.dumps({"name": "x", "sensors": []})), 422, "invalid-rig")


def test_colon_routes_do_not_collide_with_ids(client, rig):
    """'/v1/rigs/{id}:export' must not be taken for GET '/v1/rigs/{id}' with id 'x:export', and ids cannot
    contain ':' (so no rig can shadow a verb)."""
    client.post("/v1/rigs", json={"id": "colon", "rig": rig.to_dict()})
    r = client.get("/v1/rigs/colon:export")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    assert json.loads(r.text)["name"] == rig.name and "latest_version" not in r.json()
    h.assert_problem(client.get("/v1/rigs/colon:nosuchverb"), 422)  # the id pattern rejects ':'
    h.assert_problem(client.post("/v1/rigs", json={"id": "a:b", "rig": rig.to_dict()}), 422)
    h.assert_problem(client.post("/v1/rigs/colon:apply", params={"job_id": "job_nope"}), 404, "not-found")
    h.assert_problem(client.get("/v1/rigs:import"), 405)


def test_out_of_range_numbers_are_422_not_500(client, rig):
    client.post("/v1/rigs", json={"id": "nums", "rig": rig.to_dict()})
    huge = 10**20
    h.assert_problem(client.get("/v1/rigs/nums", params={"version": huge}), 422, "validation-error")
    h.assert_problem(client.get(f"/v1/rigs/nums/versions/{huge}"), 422, "validation-error")
    h.assert_problem(client.put("/v1/rigs/nums", json={"rig": rig.to_dict(), "expected_version": huge}), 422)
    h.assert_problem(client.post("/v1/rigs", json={"rig": {**rig.to_dict(), "name": "a\u0000b"}}), 422)
