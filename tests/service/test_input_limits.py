"""Limits on every input (issue 16): JSON depth and non-finite numbers in any JSON body, rig metadata depth and size
on every way a rig comes in, request-target and header sizes, all answered as 4xx problem+json, never a 500."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.service import helpers as h


def _deep(depth: int) -> dict:
    v: dict = {}
    for _ in range(depth):
        v = {"a": v}
    return v


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with h.app_client(h.settings(tmp_path_factory.mktemp("limits") / "data", embedded_worker=False)) as c:
        yield c


def _with_metadata(rig, metadata) -> dict:
    return {**rig.to_dict(), "metadata": metadata}


def _deep_rig_text(rig, depth: int) -> str:
    """The rig's JSON with metadata nested ``depth`` levels (written as text: json.dumps itself stops near 1000)."""
    text = json.dumps({**rig.to_dict(), "metadata": {}})
    assert '"metadata": {}' in text
    return text.replace('"metadata": {}', '"metadata": ' + '{"a": ' * depth + "{}" + "}" * depth)


@pytest.mark.parametrize("depth", [40, 256, 5000])
def test_deep_metadata_is_a_4xx_on_create_update_import_and_inline_jobs(client, rig, sim_log, depth):
    c = client
    body = _deep_rig_text(rig, depth)
    js = {"Content-Type": "application/json"}
    h.assert_problem(c.post("/v1/rigs", content=f'{{"id": "deep{depth}", "rig": {body}}}', headers=js), 422,
                     "bad-input")
    assert c.post("/v1/rigs", json={"id": f"base{depth}", "rig": rig.to_dict()}).status_code == 201
    h.assert_problem(c.put(f"/v1/rigs/base{depth}", content=f'{{"rig": {body}}}', headers=js), 422, "bad-input")
    # import: the same rig as a calibbev file (a raw body, not JSON content) and as JSON content
    for ctype in ("application/octet-stream", "application/json"):
        r = c.post(f"/v1/rigs:import?format=calibbev&rig_id=imp{depth}", content=body,
                   headers={"Content-Type": ctype})
        b = h.assert_problem(r, 422)
        assert "deep" in b["detail"] or "nest" in b["detail"], b
    up = h.upload(c, sim_log)
    h.assert_problem(c.post("/v1/calibration-jobs", content=f'{{"upload_id": "{up}", "rig": {body}}}', headers=js),
                     422, "bad-input")
    # multipart rig part
    files = [("files", ("lidar_top__0.bin", b"\0" * 16, "application/octet-stream"))]
    r = c.post("/v1/calibration-jobs:frames", data={"rig": body}, files=files)
    b = h.assert_problem(r, 422)
    assert "nest" in b["detail"], b
    assert c.get("/healthz").status_code == 200
    assert c.get(f"/v1/rigs/base{depth}").json()["version"] == 1  # nothing was stored


def test_metadata_within_the_limits_is_kept_and_oversized_metadata_is_refused(client, rig):
    c = client
    ok = _with_metadata(rig, {"nested": _deep(20), "note": "x" * 1000})
    r = c.post("/v1/rigs", json={"id": "meta-ok", "rig": ok})
    assert r.status_code == 201, r.text
    assert r.json()["rig"]["metadata"]["note"] == "x" * 1000
    big = _with_metadata(rig, {"note": "x" * (70 * 1024)})
    b = h.assert_problem(c.post("/v1/rigs", json={"id": "meta-big", "rig": big}), 422, "bad-input")
    assert "CALIBBEV_MAX_METADATA_BYTES" in b["detail"] and b["errors"][0]["field"] == "rig.metadata"


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_json_numbers_are_refused_before_parsing(client, rig, token):
    text = json.dumps({"id": f"nan-{token.lower().replace('-', 'minus')}", "rig": {**rig.to_dict(), "metadata": {}}})
    text = text.replace('"metadata": {}', f'"metadata": {{"x": {token}}}')
    assert token in text
    r = client.post("/v1/rigs", content=text, headers={"Content-Type": "application/json"})
    b = h.assert_problem(r, 422, "bad-input")
    assert "finite" in b["detail"]
    # in a string it is just text
    ok = text.replace(f'"x": {token}', f'"x": "{token}"')
    assert client.post("/v1/rigs", content=ok, headers={"Content-Type": "application/json"}).status_code == 201


def test_a_long_request_target_is_414_and_big_headers_are_431(client):
    c = client
    r = c.get("/v1/rigs?cursor=" + "a" * 9000)
    b = h.assert_problem(r, 414, "uri-too-long")
    assert "CALIBBEV_MAX_URL_BYTES" in b["detail"]
    r = c.get("/v1/rigs", headers={f"x-pad-{i}": "v" * 1000 for i in range(14)})
    b = h.assert_problem(r, 431, "header-too-large")
    assert "CALIBBEV_MAX_HEADER_BYTES" in b["detail"]
    assert c.get("/v1/rigs").status_code == 200


def test_request_ids_are_echoed_and_generated(client):
    r = client.get("/v1/rigs/nope", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123" and r.json()["request_id"] == "abc-123"
    r = client.get("/v1/rigs/nope", headers={"X-Request-ID": "bad id with spaces"})
    assert r.headers["x-request-id"].startswith("req_") and r.headers["x-request-id"] == r.json()["request_id"]


@pytest.mark.slow
@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_what_uvicorn_answers_itself_is_documented(tmp_path: Path, http: str):
    """What never reaches the app (docs/RELIABILITY.md, "Limits"): with h11, a head over its 16 KiB limit, and with
    either parser a malformed request, get uvicorn's own plain-text 400 and a closed connection. With httptools
    (uvicorn's default when it is installed) a big head reaches the app, whose limit answers 431 problem+json. The
    server stays up either way."""
    import socket
    import time

    import httpx

    pytest.importorskip(http)
    server = h.LiveServer(tmp_path / "data", env={"CALIBBEV_EMBEDDED_WORKER": "false", "UVICORN_HTTP": http})
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{server.url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, server.log.read_text()[-2000:]
            time.sleep(0.1)

        def raw(data: bytes, end: bytes = b"") -> str:
            with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
                s.sendall(data)
                if end:  # the head arrives incomplete first (h11 checks its limit on an incomplete head)
                    time.sleep(0.3)
                    try:
                        s.sendall(end)
                    except OSError:  # the server answered and closed already
                        pass
                return s.recv(4096).decode("latin-1")

        # within uvicorn's limits, the app's own limit answers in problem+json
        r = httpx.get(f"{server.url}/v1/rigs", headers={f"x-pad-{i}": "v" * 1000 for i in range(13)})
        h.assert_problem(r, 431, "header-too-large")
        big = raw(b"GET /v1/rigs HTTP/1.1\r\nHost: x\r\nX-Big: " + b"v" * 70000, b"\r\n\r\n")
        if http == "h11":
            assert big.startswith("HTTP/1.1 400") and "text/plain" in big, big[:300]
        else:
            assert big.startswith("HTTP/1.1 431") and "application/problem+json" in big, big[:300]
        bad = raw(b"NOT A REQUEST\r\n\r\n")
        assert bad.startswith("HTTP/1.1 400") and "text/plain" in bad, bad[:300]
        assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200
    finally:
        server.stop()
