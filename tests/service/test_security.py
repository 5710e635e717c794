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
