"""Infrastructure faults (issue 16): a read-only, deleted or full database and a full disk answer 503 / 507
problem+json (503 with Retry-After), /readyz turns false, nothing partial is left, and the service recovers when the
fault clears, without a restart."""

from __future__ import annotations

import errno
import sqlite3
from pathlib import Path

import pytest
from sqlalchemy import event

from service.errors import infra_fault
from tests.service import helpers as h


def _rig_body(rig, rig_id: str) -> dict:
    return {"id": rig_id, "rig": rig.to_dict()}


def _services(c):
    return c.app.state.services


def _count(db: Path, table: str, where: str = "1=1") -> int:
    with sqlite3.connect(db) as con:
        return con.execute(f"SELECT count(*) FROM {table} WHERE {where}").fetchone()[0]


@pytest.fixture()
def client(tmp_path: Path):
    # no embedded worker: these faults are the API's, and a worker would keep the database busy
    with h.app_client(h.settings(tmp_path / "data", embedded_worker=False)) as c:
        yield c


def _readiness(c) -> dict:
    r = c.get("/readyz")
    assert r.status_code == 503, r.text
    h.assert_problem(r, 503, "service-unavailable")
    assert r.headers["retry-after"].isdigit()
    return r.json()


def test_a_read_only_database_is_503_with_retry_after_and_recovers(client, rig):
    c = client
    db = _services(c).db
    assert c.post("/v1/rigs", json=_rig_body(rig, "before")).status_code == 201

    def query_only(dbapi_conn, _record):  # what a read-only database does to every write
        dbapi_conn.execute("PRAGMA query_only=ON")

    event.listen(db.engine, "connect", query_only)
    db.engine.dispose()
    try:
        r = c.post("/v1/rigs", json=_rig_body(rig, "during"))
        b = h.assert_problem(r, 503, "database-unavailable")
        assert "read-only" in b["detail"] and r.headers["retry-after"].isdigit()
        assert b["request_id"] == r.headers["x-request-id"]
        ready = _readiness(c)
        assert ready["checks"]["database"] is False and "read-only" in ready["reasons"]["database"]
        assert c.get("/v1/rigs/before").status_code == 200  # reads still work
    finally:
        event.remove(db.engine, "connect", query_only)
    # the fault clears: no restart, the next requests see it (a faulted request dropped the pooled connections)
    assert c.get("/readyz").json()["checks"]["database"] is True
    assert c.post("/v1/rigs", json=_rig_body(rig, "after")).status_code == 201
    assert [x["id"] for x in c.get("/v1/rigs").json()["items"]] == ["after", "before"]


def test_a_deleted_database_refuses_writes_instead_of_losing_them_and_a_restored_one_is_adopted(client, rig,
                                                                                                tmp_path):
    c = client
    path = _services(c).db.sqlite_path
    assert path is not None and path.exists()
    assert c.post("/v1/rigs", json=_rig_body(rig, "kept")).status_code == 201
    backup = tmp_path / "backup.db"
    with sqlite3.connect(path) as src, sqlite3.connect(backup) as dst:
        src.backup(dst)
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        p.unlink(missing_ok=True)
    r = c.post("/v1/rigs", json=_rig_body(rig, "lost"))
    b = h.assert_problem(r, 503, "database-unavailable")
    assert "missing" in b["detail"] and str(path) not in r.text
    h.assert_problem(c.get("/v1/rigs/kept"), 503, "database-unavailable")
    assert not path.exists()  # nothing recreated an empty database in its place
    ready = _readiness(c)
    assert ready["checks"]["database"] is False
    # restore the backup: adopted without a restart; the rig refused during the outage is not there, the old one is
    backup.replace(path)
    assert c.get("/readyz").json()["checks"]["database"] is True
    assert c.get("/v1/rigs/kept").status_code == 200
    h.assert_problem(c.get("/v1/rigs/lost"), 404)
    assert c.post("/v1/rigs", json=_rig_body(rig, "later")).status_code == 201
    assert _count(path, "rigs") == 2


def test_a_file_without_our_tables_in_place_of_the_database_is_503(client, rig):
    c = client
    path = _services(c).db.sqlite_path
    path.unlink()
    sqlite3.connect(path).close()  # an empty database file where ours was
    h.assert_problem(c.post("/v1/rigs", json=_rig_body(rig, "x")), 503, "database-unavailable")
    assert _readiness(c)["checks"]["database"] is False


def test_a_full_database_is_507_and_recovers(client, rig):
    c = client
    db = _services(c).db
    with db.engine.connect() as con:
        pages = con.exec_driver_sql("PRAGMA page_count").scalar()

    def cap(dbapi_conn, _record):  # SQLite's own "database or disk is full"
        dbapi_conn.execute(f"PRAGMA max_page_count={pages}")

    event.listen(db.engine, "connect", cap)
    db.engine.dispose()
    big = rig.to_dict() | {"metadata": {"note": "x" * 60_000}}
    try:
        r = c.post("/v1/rigs", json={"id": "big", "rig": big})
        b = h.assert_problem(r, 507, "insufficient-storage")
        assert "full" in b["detail"]
    finally:
        event.remove(db.engine, "connect", cap)
    db.engine.dispose()
    assert c.post("/v1/rigs", json={"id": "big", "rig": big}).status_code == 201


def test_a_full_disk_during_an_upload_is_507_and_leaves_nothing(client, sim_log, monkeypatch):
    c = client
    import service.core.uploads as up

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(up, "_write_block", full)
    r = c.post("/v1/uploads", content=sim_log.read_bytes(), headers={"Content-Type": "application/octet-stream"})
    b = h.assert_problem(r, 507, "insufficient-storage")
    assert "disk is full" in b["detail"]
    s = _services(c)
    assert list(s.uploads.tmp.iterdir()) == [] and list(s.uploads.dir.iterdir()) == []
    assert _count(s.db.sqlite_path, "uploads") == 0
    monkeypatch.undo()
    assert c.post("/v1/uploads", content=sim_log.read_bytes(),
                  headers={"Content-Type": "application/octet-stream"}).status_code == 201


def test_the_free_space_floor_turns_readyz_false_and_refuses_uploads_before_reading(client, sim_log, monkeypatch):
    c = client
    import service.api.health as health
    import service.core.uploads as up

    monkeypatch.setattr(up, "free_bytes", lambda _p: 1000)
    monkeypatch.setattr(health, "free_bytes", lambda _p: 1000)
    ready = _readiness(c)
    assert ready["checks"]["disk"] is False and "CALIBBEV_MIN_FREE_BYTES" in ready["reasons"]["disk"]
    r = c.post("/v1/uploads", content=sim_log.read_bytes(), headers={"Content-Type": "application/octet-stream"})
    h.assert_problem(r, 507, "insufficient-storage")
    assert _count(_services(c).db.sqlite_path, "uploads") == 0
    monkeypatch.undo()
    assert c.get("/readyz").json()["checks"]["disk"] is True


def test_a_read_only_data_directory_is_503_storage_unavailable(client, sim_log, monkeypatch):
    c = client
    import service.core.uploads as up

    def ro(*_a, **_k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(up, "_write_block", ro)
    r = c.post("/v1/uploads", content=sim_log.read_bytes(), headers={"Content-Type": "application/octet-stream"})
    h.assert_problem(r, 503, "storage-unavailable")
    assert r.headers["retry-after"].isdigit()


def test_a_fault_keeps_the_connection_alive(client, rig):
    """An infrastructure fault is answered by its handler (not the 500 path that drops keep-alive)."""
    c = client
    db = _services(c).db

    def query_only(dbapi_conn, _record):
        dbapi_conn.execute("PRAGMA query_only=ON")

    event.listen(db.engine, "connect", query_only)
    db.engine.dispose()
    try:
        r = c.post("/v1/rigs", json=_rig_body(rig, "x"))
        assert r.status_code == 503 and r.headers.get("connection") != "close"
    finally:
        event.remove(db.engine, "connect", query_only)


def test_infra_fault_classifies_driver_errors():
    from sqlalchemy.exc import IntegrityError, OperationalError

    def op(msg: str) -> OperationalError:
        return OperationalError("stmt", {}, sqlite3.OperationalError(msg))

    assert infra_fault(op("attempt to write a readonly database")).code == "database-unavailable"
    assert infra_fault(op("database or disk is full")).code == "insufficient-storage"
    assert infra_fault(op("unable to open database file")).code == "database-unavailable"
    assert infra_fault(op("no such table: jobs")).code == "database-unavailable"
    assert infra_fault(IntegrityError("stmt", {}, sqlite3.IntegrityError("UNIQUE"))) is None

    class PgError(Exception):
        def __init__(self, sqlstate: str) -> None:
            self.sqlstate = sqlstate

    assert infra_fault(OperationalError("s", {}, PgError("53100"))).code == "insufficient-storage"
    assert infra_fault(OperationalError("s", {}, PgError("08006"))).code == "database-unavailable"
    from sqlalchemy.exc import InternalError

    assert infra_fault(InternalError("s", {}, PgError("25006"))).code == "database-unavailable"
    assert infra_fault(OSError(errno.ENOSPC, "full")).code == "insufficient-storage"
    assert infra_fault(OSError(errno.EROFS, "ro")).code == "storage-unavailable"
    assert infra_fault(OSError(errno.ENOENT, "x")) is None
    assert infra_fault(ValueError("x")) is None
