"""The Python client (sync and async) and the calibbev-client CLI against a real service on loopback."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest
from calibbev_client import AsyncClient, CalibBEVClientError, Client, JobTimeoutError
from calibbev_client import _core as core
from calibbev_client.cli import main as cli

from tests.service import helpers as h

pytestmark = pytest.mark.slow


@pytest.fixture
def client(server):
    with Client(server.url) as c:
        yield c


def test_the_client_does_not_import_torch_or_calibbev():
    code = "import sys, calibbev_client, calibbev_client.cli; print(sorted(m for m in sys.modules " \
           "if m.split('.')[0] in ('torch', 'calibbev', 'numpy', 'service')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd="/")
    assert out.stdout.strip() == "[]"


def test_backoff_schedule():
    g = core.backoff(0.25, 2.0, 1.0)
    assert [next(g) for _ in range(5)] == [0.25, 0.5, 1.0, 1.0, 1.0]


def test_sync_client_full_flow(client: Client, sim_log: Path, rig, tmp_path: Path):
    assert client.health().status == "ok"
    assert client.ready().ready is True
    assert client.models().loaded is True
    seen: list[int] = []
    up = client.upload(sim_log, progress=seen.append)
    assert sum(seen) == sim_log.stat().st_size == up.size_bytes and up.status == "ready"
    assert client.get_upload(up.id).sha256 == up.sha256
    assert client.inspect_upload(up.id).sync["frames_synced"] == 3

    prior = h.perturbed(rig, "lidar_top", 2.0, 0.10)  # a drifted prior: the job has a LiDAR to calibrate
    r = client.create_rig(prior.to_dict(), "client-rig")
    assert (r.rig_id, r.version) == ("client-rig", 1)
    assert "client-rig" in [x.id for x in client.iter_rigs(page_size=1)]
    job = client.create_job(upload_id=up.id, rig_id="client-rig", max_frames=3, camera_stamps="trusted",
                            idempotency_key="c-1")
    assert job.options["camera_stamps"] == "trusted"
    again = client.create_job(upload_id=up.id, rig_id="client-rig", max_frames=3, camera_stamps="trusted",
                              idempotency_key="c-1")
    assert again.id == job.id
    with pytest.raises(CalibBEVClientError) as e:
        client.create_job(upload_id=up.id, rig_id="client-rig", max_frames=2, idempotency_key="c-1")
    assert (e.value.status, e.value.code) == (422, "idempotency-key-reused") and e.value.title and e.value.detail

    updates: list[str] = []
    done = client.wait(job.id, timeout=60, on_update=lambda j: updates.append(j.state))
    assert done.state == "succeeded" and updates[-1] == "succeeded"
    res = client.get_result(job.id)
    lid = res.lidar("lidar_top")
    assert lid.frames_used + lid.frames_rejected == 3 and {c.overlay for c in lid.cameras} <= set(res.artifacts)
    assert lid.verdict in ("calibrated", "confirmed", "inconclusive") and lid.verdict_reason.startswith(lid.verdict)
    assert done.summary is not None and done.summary[0].verdict == lid.verdict
    assert (lid.bound is None) == (lid.uncertainty.get("bound_rot_deg") is None)
    out = client.download_artifact(job.id, res.artifacts[0], tmp_path)
    assert out.read_bytes().startswith(b"\x89PNG")
    assert job.id in [j.id for j in client.list_jobs(rig_id="client-rig").items]

    v2 = client.apply_job("client-rig", job.id)
    assert (v2.version, v2.source_job_id) == (2, job.id)
    assert [v.version for v in client.list_rig_versions("client-rig").items] == [1, 2]
    text = client.export_rig("client-rig", "kalibr")
    assert "cam0" in text
    imported = client.import_rig(text, "kalibr", rig_id="client-rig")
    assert imported.version == 3 and imported.source == "import:kalibr"
    assert client.update_rig("client-rig", rig.to_dict(), expected_version=3).version == 4
    client.delete_rig("client-rig")
    with pytest.raises(CalibBEVClientError) as e:
        client.get_rig("client-rig")
    assert e.value.status == 404 and e.value.code == "not-found"
    assert "calibbev_jobs" in client.metrics()


@h.needs_double
def test_frames_job_wait_timeout_and_cancel(client: Client, rig):
    frames = h.simulate_frames(rig, 2)
    slow = h.with_knobs(rig, delay_s=1.0).to_dict()
    job = client.create_job_from_frames(slow, h.frame_files(frames), options={"max_frames": 2})
    with pytest.raises(JobTimeoutError) as e:
        client.wait(job.id, timeout=0.3, initial=0.1)
    assert e.value.job_id == job.id and isinstance(e.value, TimeoutError)
    client.cancel_job(job.id)
    assert client.wait(job.id, timeout=30).state == "cancelled"


def test_errors_carry_the_problem(client: Client, tmp_path: Path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 50)
    with pytest.raises(CalibBEVClientError) as e:
        client.upload(bad)
    assert e.value.status == 422 and e.value.code == "corrupt-file" and "MCAP" in e.value.detail
    with pytest.raises(CalibBEVClientError) as e:
        client.create_rig({"name": "x"})
    assert e.value.status == 422 and {x["field"] for x in e.value.errors} >= {"body.rig.sensors"}
    with Client("http://127.0.0.1:9", timeout=2) as dead, pytest.raises(CalibBEVClientError) as e:
        dead.health()
    assert e.value.status is None and e.value.code == "connection"


def test_async_client(server, sim_log: Path, rig):
    async def flow() -> None:
        async with AsyncClient(server.url) as c:
            assert (await c.health()).status == "ok"
            up = await c.upload(sim_log)
            job = await c.create_job(upload_id=up.id, rig=rig.to_dict(), max_frames=2)
            done = await c.wait(job.id, timeout=60)
            assert done.state == "succeeded"
            res = await c.get_result(job.id)
            assert res.lidars[0].frames_used + res.lidars[0].frames_rejected == 2
            page = await c.list_jobs(limit=1)
            assert len(page.items) == 1
            ids = [r.id async for r in c.iter_rigs()]
            assert isinstance(ids, list)
            with pytest.raises(CalibBEVClientError):
                await c.get_job("job_01ARZ3NDEKTSV4RRFFQ69G5FAV")

    asyncio.run(flow())


def test_cli_submit_wait_out_and_rigs(server, sim_log: Path, rig, tmp_path: Path, capsys: pytest.CaptureFixture):
    rig_file = tmp_path / "rig.json"
    rig_file.write_text(rig.to_json())
    out = tmp_path / "result"
    url = ["--url", server.url]
    assert cli([*url, "submit", "--rig", str(rig_file), "--log", str(sim_log), "--max-frames", "2", "--wait",
                "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "lidar_top" in printed and "cam_front" in printed
    result = json.loads((out / "result.json").read_text())
    assert result["lidars"][0]["frames_used"] + result["lidars"][0]["frames_rejected"] == 2
    assert sorted(p.name for p in out.iterdir() if p.name != "result.json") == sorted(result["artifacts"])

    assert cli([*url, "jobs", "--limit", "1"]) == 0
    job_id = capsys.readouterr().out.split()[0]
    assert cli([*url, "status", job_id]) == 0 and "succeeded" in capsys.readouterr().out
    assert cli([*url, "result", job_id, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rig_name"] == rig.name

    assert cli([*url, "rigs", "create", str(rig_file), "--id", "cli-rig"]) == 0
    assert capsys.readouterr().out.strip() == "cli-rig v1"
    assert cli([*url, "rigs", "put", "cli-rig", str(rig_file)]) == 0
    assert capsys.readouterr().out.strip() == "cli-rig v2"
    assert cli([*url, "rigs", "list"]) == 0 and "cli-rig" in capsys.readouterr().out
    exported = tmp_path / "rig.nuscenes.json"
    assert cli([*url, "rigs", "export", "cli-rig", "--format", "nuscenes", "--out", str(exported)]) == 0
    assert cli([*url, "rigs", "import", str(exported), "--format", "nuscenes", "--rig-id", "cli-nus"]) == 0
    assert capsys.readouterr().out.strip().endswith("cli-nus v1")
    got = tmp_path / "got.json"
    assert cli([*url, "rigs", "get", "cli-rig", "--version", "1", "--out", str(got)]) == 0
    assert json.loads(got.read_text())["name"] == rig.name
    assert cli([*url, "rigs", "get", "no-such-rig"]) == 2
    assert "404" in capsys.readouterr().err
    assert cli(["--url", "http://127.0.0.1:9", "status", job_id]) == 2


def test_cli_exit_code_of_a_failed_job(server, sim_log: Path, rig, tmp_path: Path):
    d = rig.to_dict()
    for s in d["sensors"]:
        if s["type"] == "lidar":
            s.update(topic="/none", frame_id="none")
    rig_file = tmp_path / "rig.json"
    rig_file.write_text(json.dumps(d))
    assert cli(["--url", server.url, "submit", "--rig", str(rig_file), "--log", str(sim_log), "--wait",
                "--quiet"]) == 1
