"""Uploads under damage and concurrency (issue 16): the whole file is verified before it is ready; an upload in
progress belongs to its API process, and only dead owners' uploads are swept; a job over a log damaged after upload
says how many frames it lost."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest

from calibbev.errors import CorruptFileError
from service.core.mcap_verify import verify_mcap
from service.db.models import UploadRow
from service.db.types import utcnow
from tests.service import helpers as h

OCTET = {"Content-Type": "application/octet-stream"}


def _post(c, data: bytes):
    return c.post("/v1/uploads", content=data, headers=OCTET)


def _zeroed(data: bytes, at: int, n: int = 4096) -> bytes:
    return data[:at] + b"\0" * n + data[at + n:]


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory, rig) -> bytes:
    # 6 frames over several chunks, so that damage can hit one chunk and leave others readable
    from calibbev.data.mcap_write import write_log

    path = write_log(tmp_path_factory.mktemp("integrity") / "drive.mcap", rig, h.simulate_frames(rig, 6),
                     image_format="png", chunk_size=64 * 1024)
    return path.read_bytes()


@pytest.fixture()
def client(tmp_path: Path):
    with h.app_client(h.settings(tmp_path / "data", embedded_worker=False)) as c:
        yield c


def _nothing_left(c) -> None:
    s = c.app.state.services
    assert list(s.uploads.tmp.iterdir()) == [], list(s.uploads.tmp.iterdir())
    assert list(s.uploads.dir.iterdir()) == []
    with sqlite3.connect(s.db.sqlite_path) as con:
        assert con.execute("SELECT count(*) FROM uploads").fetchone()[0] == 0


@pytest.mark.parametrize("damage, problem", [
    ("zero-middle", None),  # a chunk's CRC, its compression or the record framing: which depends on the bytes
    ("junk-after", "trailing-data"),
    ("two-logs", "trailing-data"),
    ("flip-one-bit", None),
    ("truncated", None),
], ids=lambda x: str(x))
def test_a_damaged_log_is_refused_naming_the_problem(client, log_bytes, damage, problem):
    data = {
        "zero-middle": _zeroed(log_bytes, len(log_bytes) // 2),
        "junk-after": log_bytes + os.urandom(3000),
        "two-logs": log_bytes + log_bytes,
        "flip-one-bit": log_bytes[:len(log_bytes) // 3] + bytes([log_bytes[len(log_bytes) // 3] ^ 0x10])
        + log_bytes[len(log_bytes) // 3 + 1:],
        "truncated": log_bytes[:-1000],
    }[damage]
    b = h.assert_problem(_post(client, data), 422, "corrupt-file")
    assert "damaged" in b["detail"] or "truncated" in b["detail"]
    if problem is not None:
        assert b["context"]["problem"] == problem, b
        assert "follow the end of the log" in b["detail"]
    assert "/" not in b["detail"].replace("N/A", ""), b["detail"]  # no server path
    _nothing_left(client)


def test_every_single_bit_flip_is_caught(tmp_path, log_bytes):
    """Flip one bit at 60 places spread over the file: the verifier refuses every one (the CRCs cover the data, the
    summary and the footer)."""
    path = tmp_path / "x.mcap"
    path.write_bytes(log_bytes)
    verify_mcap(path, 256 << 20)
    n = len(log_bytes)
    missed = []
    for off in range(8, n, max(1, n // 60)):
        path.write_bytes(log_bytes[:off] + bytes([log_bytes[off] ^ 0x04]) + log_bytes[off + 1:])
        try:
            verify_mcap(path, 256 << 20)
            missed.append(off)
        except CorruptFileError:
            pass
    assert missed == []


def _records(data: bytes):
    """``(offset, opcode, length)`` of every top-level record after the opening magic, up to the footer."""
    import struct

    pos = 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        yield pos, op, length
        if op == 0x02:  # footer
            return
        pos += 9 + length


@pytest.mark.parametrize("field", ["log_time", "offset"])
def test_a_bit_flip_in_a_message_index_is_caught(tmp_path, log_bytes, field):
    """Message indexes lie outside every CRC (the writer stores no data-section CRC), and readers seek and filter by
    them: each index entry (log time, offset) must name a message of its channel in the chunk before it. Every
    entry's field is damaged in turn, at one byte of it."""
    import struct

    indexes = [pos for pos, op, _ in _records(log_bytes) if op == 0x07]
    assert len(indexes) > 10  # one per channel and chunk
    path = tmp_path / "x.mcap"
    missed, tried = [], 0
    for pos in indexes[::3]:
        n_entries = struct.unpack_from("<I", log_bytes, pos + 9 + 2)[0] // 16
        for k in range(n_entries):
            at = pos + 9 + 6 + 16 * k + (0 if field == "log_time" else 8)  # (log time u64, offset u64)
            path.write_bytes(log_bytes[:at] + bytes([log_bytes[at] ^ 0x10]) + log_bytes[at + 1:])
            tried += 1
            try:
                verify_mcap(path, 256 << 20)
                missed.append(at)
            except CorruptFileError as exc:
                assert exc.detail["problem"] == "bad-index", exc.message
    assert tried > 10 and missed == []


def test_a_good_log_still_becomes_ready(client, log_bytes):
    r = _post(client, log_bytes)
    assert r.status_code == 201, r.text
    assert r.json()["status"] == "ready"


def _receiving_row(c, upload_id: str, owner: str, age_s: float) -> Path:
    s = c.app.state.services
    now = utcnow()
    with s.db.write() as ses:
        ses.add(UploadRow(id=upload_id, filename=None, content_type="application/octet-stream", size_bytes=0,
                          status="receiving", created_at=now - timedelta(seconds=age_s), owner=owner,
                          heartbeat_at=now - timedelta(seconds=age_s)))
    part = s.uploads.tmp / f"{upload_id}.part"
    part.write_bytes(b"partial")
    return part


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_the_sweep_removes_only_dead_owners_uploads(client):
    import socket

    from service.ids import new_id

    c = client
    s = c.app.state.services
    host = socket.gethostname()
    alive_other = f"api-{host}-{os.getppid()}-aaaaaaaa"  # a live process on this host (pytest's parent)
    dead_here = f"api-{host}-{_dead_pid()}-bbbbbbbb"
    elsewhere = "api-another-host-123-cccccccc"
    keep_fresh = _receiving_row(c, new_id("upl"), alive_other, 1)
    keep_remote = _receiving_row(c, new_id("upl"), elsewhere, 1)
    gone_dead = _receiving_row(c, new_id("upl"), dead_here, 1)
    gone_stale = _receiving_row(c, new_id("upl"), elsewhere, s.settings.upload_stale_seconds + 5)
    assert s.uploads.sweep_stale() == 2
    assert keep_fresh.exists() and keep_remote.exists()
    assert not gone_dead.exists() and not gone_stale.exists()
    with sqlite3.connect(s.db.sqlite_path) as con:
        owners = sorted(r[0] for r in con.execute("SELECT owner FROM uploads WHERE status='receiving'"))
    assert owners == sorted([alive_other, elsewhere])


def test_a_second_app_starting_on_the_same_data_dir_leaves_the_first_ones_upload_alone(tmp_path, log_bytes):
    """Two app instances share one data dir; the second's start-up sweep must not touch the upload the first is
    receiving (before issue 16 it deleted every 'receiving' row and .part file)."""
    import anyio

    settings = h.settings(tmp_path / "data", embedded_worker=False)
    with h.app_client(settings) as a:
        store = a.app.state.services.uploads
        result: dict = {}

        async def body():
            yield log_bytes[:1000]
            # the first part is on disk: now a second app instance starts on the same data dir and sweeps
            with h.app_client(settings) as b:
                assert b.get("/healthz").status_code == 200
                result["b_swept"] = b.app.state.services.uploads.sweep_stale()
            yield log_bytes[1000:]

        async def run():
            return await store.receive(body(), content_type="application/octet-stream", filename="x.mcap",
                                       expected_sha256=None, created_by="test")

        up = anyio.run(run)
        assert up.status == "ready" and result["b_swept"] == 0
        assert a.get(f"/v1/uploads/{up.id}").json()["status"] == "ready"


@pytest.mark.slow
def test_a_stalled_upload_is_aborted_and_cleaned_up(tmp_path, log_bytes):
    """A live server with a 1 s idle timeout: a client that sends part of the body and stops gets a 408 and leaves
    no row and no file behind."""
    import socket

    data = tmp_path / "data"
    server = h.LiveServer(data, env={"CALIBBEV_UPLOAD_IDLE_TIMEOUT_SECONDS": "1", "CALIBBEV_EMBEDDED_WORKER": "false"})
    try:
        _wait_health(server)
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            s.sendall(b"POST /v1/uploads HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                      + f"Content-Length: {len(log_bytes)}\r\n\r\n".encode() + log_bytes[:20000])
            t0 = time.monotonic()
            reply = s.recv(65536).decode("latin-1")
            waited = time.monotonic() - t0
            while chunk := s.recv(65536):  # the body may come in a second segment; the server closes after it
                reply += chunk.decode("latin-1")
        assert reply.startswith("HTTP/1.1 408"), reply[:300]
        assert "application/problem+json" in reply and "request-timeout" in reply
        assert 0.8 < waited < 10, waited
        deadline = time.monotonic() + 5
        while list((data / "tmp").glob("*.part")):
            assert time.monotonic() < deadline, list((data / "tmp").iterdir())
            time.sleep(0.1)
        with sqlite3.connect(data / "calibbev.db") as con:
            assert con.execute("SELECT count(*) FROM uploads").fetchone()[0] == 0
        assert server.proc.poll() is None
    finally:
        server.stop()


def _wait_health(server: h.LiveServer, timeout: float = 60.0) -> None:
    """Up and answering (without a worker /readyz stays false)."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        assert server.proc.poll() is None, server.log.read_text()[-2000:]
        try:
            if httpx.get(f"{server.url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, server.log.read_text()[-2000:]
        time.sleep(0.1)


@h.needs_double
def test_a_job_over_a_log_damaged_after_upload_warns_with_the_frames_lost(tmp_path, log_bytes, rig):
    """The file is damaged on disk after it was verified (bit rot, a bad copy): the job still runs on what can be
    read, and its result's first warning counts the frames lost."""
    with h.app_client(h.settings(tmp_path / "data")) as c:
        r = _post(c, log_bytes)
        assert r.status_code == 201, r.text
        up = r.json()
        path = c.app.state.services.uploads.path(up["id"])
        # damage one chunk in the middle of the data section (its CRC fails; the summary stays readable)
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        victim = chunks[len(chunks) // 2]
        raw = bytearray(path.read_bytes())
        mid = victim.chunk_start_offset + victim.chunk_length // 2
        raw[mid:mid + 64] = b"\0" * 64
        path.write_bytes(bytes(raw))
        job = c.post("/v1/calibration-jobs", json={"upload_id": up["id"], "rig": rig.to_dict()}).json()
        done = h.wait_job(c, job["id"])
        assert done["state"] == "succeeded", done
        res = c.get(f"/v1/calibration-jobs/{job['id']}/result").json()
        first = res["warnings"][0]
        assert first.startswith("the log is damaged:"), res["warnings"]
        assert " of 6 frames lost" in first and not first.startswith("the log is damaged: 0 of"), first
        assert str(path) not in first and str(tmp_path) not in first


def test_an_upload_swept_while_it_was_received_is_a_409_and_leaves_nothing(client, log_bytes):
    """If another process swept this upload (this one looked dead to it: a stalled heartbeat), the receiver says so
    instead of failing with a 500, and removes what it wrote."""
    import anyio

    s = client.app.state.services
    store = s.uploads

    async def body():
        yield log_bytes[:1000]
        with s.db.write() as ses:  # what a sweeper elsewhere does to a row it believes dead
            ses.execute(UploadRow.__table__.delete())
        yield log_bytes[1000:]

    async def run():
        return await store.receive(body(), content_type="application/octet-stream", filename=None,
                                   expected_sha256=None, created_by="test")

    from calibbev.errors import ConflictError

    with pytest.raises(ConflictError, match="removed while it was being received"):
        anyio.run(run)
    _nothing_left(client)
