"""API keys (hashed, constant-time), scopes, and the no-keys-means-loopback-only rule."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import ApiKeyConfig, Settings, is_loopback
from tests.service import helpers as h

READ, SUBMIT, ADMIN = "read-key-0123456789", "submit-key-0123456789", "admin-key-0123456789"
KEYS = [{"name": "viewer", "key": READ, "scopes": ["read"]},
        {"name": "ci", "sha256": hashlib.sha256(SUBMIT.encode()).hexdigest(), "scopes": ["submit"]},
        {"name": "ops", "key": ADMIN, "scopes": ["admin"]}]


def test_api_key_config_keeps_only_the_hash():
    k = ApiKeyConfig(name="a", key=READ, scopes=("submit",))
    assert k.key is None and k.sha256 == hashlib.sha256(READ.encode()).hexdigest()
    assert READ not in repr(k) and READ not in k.model_dump_json()
    assert k.granted == {"read", "submit"}
    for bad in ({"name": "a"}, {"name": "a", "key": READ, "sha256": "0" * 64}, {"name": "a", "sha256": "xyz"},
                {"name": "a", "key": "short"}, {"name": "a b", "key": READ}):
        with pytest.raises(ValidationError):
            ApiKeyConfig(**bad)


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.setenv("CALIBBEV_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("CALIBBEV_API_KEYS", '[{"name": "x", "key": "0123456789abcdef", "scopes": ["admin"]}]')
    monkeypatch.setenv("CALIBBEV_MAX_UPLOAD_BYTES", "1234")
    s = Settings()
    assert s.data_dir == tmp_path and s.max_upload_bytes == 1234 and s.auth_enabled
    assert s.db_url == f"sqlite:///{tmp_path / 'calibbev.db'}"
    monkeypatch.setenv("CALIBBEV_CELERY_VISIBILITY_TIMEOUT_SECONDS", "10")
    with pytest.raises(ValidationError, match="visibility"):
        Settings()


@pytest.mark.parametrize(("host", "loop"), [("127.0.0.1", True), ("127.3.2.1", True), ("::1", True),
                                            ("localhost", True), ("0.0.0.0", False), ("10.0.0.2", False),
                                            ("example.org", False), ("::", False)])
def test_is_loopback(host: str, loop: bool):
    assert is_loopback(host) is loop


@pytest.fixture(scope="module")
def keyed(tmp_path_factory: pytest.TempPathFactory):
    s = h.settings(tmp_path_factory.mktemp("auth"), api_keys=KEYS, embedded_worker=False)
    with h.app_client(s, client=("10.1.2.3", 4000)) as c:
        yield c


def test_missing_and_unknown_keys_are_401(keyed):
    b = h.assert_problem(keyed.get("/v1/rigs"), 401, "unauthorized")
    assert "X-API-Key" in b["detail"]
    assert keyed.get("/v1/rigs").headers["www-authenticate"].startswith("ApiKey")
    h.assert_problem(keyed.get("/v1/rigs", headers={"X-API-Key": READ + "x"}), 401, "unauthorized")
    assert keyed.get("/healthz").status_code == 200  # probes need no key


def test_scopes(keyed):
    rig = h.small_rig().to_dict()
    assert keyed.get("/v1/rigs", headers={"X-API-Key": READ}).status_code == 200
    h.assert_problem(keyed.post("/v1/rigs", json={"rig": rig}, headers={"X-API-Key": READ}), 403, "forbidden")
    r = keyed.post("/v1/rigs", json={"id": "scoped", "rig": rig}, headers={"X-API-Key": SUBMIT})
    assert r.status_code == 201 and r.json()["created_by"] == "ci"
    h.assert_problem(keyed.delete("/v1/rigs/scoped", headers={"X-API-Key": SUBMIT}), 403, "forbidden")
    assert keyed.delete("/v1/rigs/scoped", headers={"X-API-Key": ADMIN}).status_code == 204
    h.assert_problem(keyed.get("/metrics"), 401)
    assert keyed.get("/metrics", headers={"X-API-Key": READ}).status_code == 200


def test_without_keys_only_loopback_clients_are_served(tmp_path: Path):
    s = h.settings(tmp_path, embedded_worker=False)
    with h.app_client(s, client=("192.168.1.9", 4000)) as c:
        b = h.assert_problem(c.get("/v1/rigs"), 401, "unauthorized")
        assert "loopback" in b["detail"]
    with h.app_client(s) as c:
        assert c.get("/v1/rigs").status_code == 200


def test_app_refuses_a_public_host_without_keys(tmp_path: Path):
    s = h.settings(tmp_path, embedded_worker=False, host="0.0.0.0")
    with pytest.raises(RuntimeError, match="without API keys"), h.app_client(s):
        pass


def test_serve_command_refuses_a_public_host_without_keys(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]):
    from calibbev.cli import main

    monkeypatch.delenv("CALIBBEV_API_KEYS", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)]) == 2
    assert "refusing to bind 0.0.0.0 without API keys" in capsys.readouterr().err


# -- issue 16: the bound socket, reverse proxies --------------------------------------------------------------------


def test_a_keyless_server_bound_beyond_loopback_serves_no_one(tmp_path: Path):
    """``uvicorn --host 0.0.0.0`` without keys: the app checks the socket it really listens on and refuses every
    request (503 problem+json, /readyz false), even from loopback."""
    import os
    import subprocess
    import sys
    import time

    import httpx

    # the tests' factory, bound to the wildcard address (CALIBBEV_HOST stays 127.0.0.1: only the bind differs)
    port = h.free_port()
    with open(tmp_path / "wild.log", "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "tests.service.live_app:create_app",
                                 "--host", "0.0.0.0", "--port", str(port), "--log-level", "warning"], cwd=h.REPO,
                                env={**os.environ, "CALIBBEV_DATA_DIR": str(tmp_path / "data"),
                                     "CALIBBEV_EMBEDDED_WORKER": "false", "PYTHONPATH": str(h.REPO)},
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, (tmp_path / "wild.log").read_text()[-2000:]
            try:
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline
            time.sleep(0.1)
        b = h.assert_problem(httpx.get(f"{url}/v1/rigs"), 503, "service-unavailable")
        assert "0.0.0.0" in b["detail"] and "CALIBBEV_API_KEYS" in b["detail"]
        r = h.assert_problem(httpx.get(f"{url}/readyz"), 503)
        assert r["checks"]["listen"] is False
        assert "listens on 0.0.0.0" in (tmp_path / "wild.log").read_text()
    finally:
        proc.terminate()
        proc.wait(20)


def test_a_loopback_bound_server_is_not_refused_by_the_guard(tmp_path: Path):
    from service.security import ApiKeyAuth, BindGuard

    guard = BindGuard(ApiKeyAuth(h.settings(tmp_path)))
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        assert guard.check() is None and guard.checked
    guard = BindGuard(ApiKeyAuth(h.settings(tmp_path)))
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        assert "0.0.0.0" in (guard.check() or "")


@pytest.mark.parametrize("peer, headers, trusted, ok", [
    ("127.0.0.1", {"X-Forwarded-For": "203.0.113.7"}, [], False),  # a proxy on the same host, not trusted
    ("127.0.0.1", {"Forwarded": "for=203.0.113.7"}, [], False),
    ("127.0.0.1", {"X-Real-IP": "203.0.113.7"}, [], False),
    ("127.0.0.1", {"X-Forwarded-For": "203.0.113.7"}, ["127.0.0.1"], False),  # trusted: the client is remote
    ("127.0.0.1", {"X-Forwarded-For": "127.0.0.1"}, ["127.0.0.0/8"], True),  # trusted: a local client behind it
    ("127.0.0.1", {"X-Forwarded-For": "203.0.113.7, 10.0.0.2"}, ["127.0.0.1", "10.0.0.0/8"], False),
    ("127.0.0.1", {}, [], True),
])
def test_forwarded_requests_to_a_keyless_server(tmp_path: Path, peer, headers, trusted, ok):
    with h.app_client(h.settings(tmp_path / "data", embedded_worker=False, trusted_proxies=trusted),
                      client=(peer, 50000)) as c:
        r = c.get("/v1/rigs", headers=headers)
        if ok:
            assert r.status_code == 200, r.text
        else:
            h.assert_problem(r, 401, "unauthorized")


def test_with_keys_a_proxied_request_needs_its_key(tmp_path: Path):
    s = h.settings(tmp_path / "data", embedded_worker=False, api_keys=KEYS, trusted_proxies=["127.0.0.1"])
    with h.app_client(s) as c:
        h.assert_problem(c.get("/v1/rigs", headers={"X-Forwarded-For": "203.0.113.7"}), 401)
        assert c.get("/v1/rigs", headers={"X-Forwarded-For": "203.0.113.7", "X-API-Key": READ}).status_code == 200


def test_client_details_carry_no_server_paths(tmp_path: Path, sim_log, rig):
    """404s, upload problems and failed jobs speak of uploads and jobs, never of files on the server."""
    data = tmp_path / "data"
    with h.app_client(h.settings(data)) as c:
        up = h.upload(c, sim_log)
        (data / "uploads" / f"{up}.mcap").unlink()  # the file vanished behind the service's back
        r = c.get(f"/v1/uploads/{up}/inspect")
        b = h.assert_problem(r, 404)
        assert str(data) not in r.text and "/" not in b["detail"], b
        r = c.post("/v1/calibration-jobs", json={"upload_id": up, "rig": rig.to_dict()})
        assert str(data) not in r.text
        up2 = h.upload(c, sim_log)
        job = c.post("/v1/calibration-jobs", json={"upload_id": up2, "rig": rig.to_dict()}).json()
        (data / "uploads" / f"{up2}.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 100)  # broken after upload
        done = h.wait_job(c, job["id"])
        assert done["state"] == "failed", done
        assert str(data) not in str(done) and ".mcap" not in done["error"]["detail"], done["error"]
        assert up2 in done["error"]["detail"], done["error"]  # named by what the client knows


def test_looking_for_listening_sockets_keeps_this_process_file_locks(tmp_path: Path):
    """listening_addresses() looks at descriptors through duplicates: closing a duplicate of a *file* descriptor
    would drop this process's POSIX locks on that file, SQLite's included (found by the fault suite: another process
    then took the database and this one read a 'malformed' image). Only sockets may be duplicated."""
    import sqlite3
    import subprocess
    import sys

    from service.security import listening_addresses

    db = tmp_path / "x.db"
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.execute("BEGIN IMMEDIATE")  # this process holds the write lock
    listening_addresses()
    other = subprocess.run([sys.executable, "-c", f"import sqlite3; c = sqlite3.connect({str(db)!r}, timeout=0.2); "
                            "c.execute('BEGIN IMMEDIATE')"], capture_output=True, text=True)
    assert other.returncode != 0 and "locked" in other.stderr, other.stderr  # still ours
    con.rollback()
    con.close()
