"""The service driving the real CalibBEV engine with a tiny untrained checkpoint (the fixture of
tests/conftest.py): the wiring, not the accuracy. Options reach the engine, progress and stages are recorded,
cancellation stops it between batches, its overlays are served and its result is stored as it returned it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from calibbev.rig import Rig
from tests.service import helpers as h

pytestmark = [pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory, tiny_rig_path: Path, tiny_checkpoint: Path):
    rig = Rig.load(tiny_rig_path)
    log = h.write_sim_log(tmp_path_factory.mktemp("tiny") / "drive.mcap", rig, 4, seed=3,
                          config=h.sim_config(beams=32, azimuth_res_deg=0.5))
    s = h.settings(tmp_path_factory.mktemp("tiny-data"), checkpoint=str(tiny_checkpoint), lease_seconds=30.0,
                   batch_size=1,
                   precision="fp32")  # "auto" would pick bf16 on a CPU with AMX: the setting must reach the engine
    with h.app_client(s, engine_factory=h.REAL_ENGINE) as c:
        h.wait_ready(c, timeout=120)
        yield c, rig, h.upload(c, log), log


def test_a_job_runs_through_the_real_engine(tiny):
    client, rig, upload_id, _ = tiny
    models = client.get("/v1/models").json()
    assert models["loaded"] and models["models"][0]["preset"]
    prior = h.perturbed(rig, "lidar_top", 1.0, 0.05)
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": prior.to_dict(), "max_frames": 2,
                                                     "refine": False})
    assert job.status_code == 202, job.text
    done = h.wait_job(client, job.json()["id"], timeout=300)
    assert done["state"] == "succeeded", done
    res = client.get(f"/v1/calibration-jobs/{job.json()['id']}/result").json()
    assert res["model"]["checkpoint_sha256"] == models["models"][0]["checkpoint_sha256"]
    assert res["model"]["precision"] == "fp32"
    (lid,) = res["lidars"]
    assert lid["frames_used"] <= 2 and [c["camera_id"] for c in lid["cameras"]] == [c.id for c in rig.cameras]
    assert sorted(done["artifacts"]) == sorted(res["artifacts"]) and done["artifacts"]
    assert "review.mcap" in done["artifacts"]  # the Foxglove review log (docs/FOXGLOVE.md)
    for url in done["links"]["artifacts"]:
        r = client.get(url)
        if url.endswith(".png"):
            assert r.status_code == 200 and r.content.startswith(b"\x89PNG")
        else:
            assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
            assert r.content.startswith(b"\x89MCAP0\r\n") and url.endswith("/artifacts/review.mcap")
            _check_review_log(r.content, res, rig)


def _check_review_log(data: bytes, res: dict, rig: Rig) -> None:
    """The downloaded review log decodes with the Foxglove schemas: the job's frames, the cameras' annotations,
    and the LiDAR at the result's estimate and prior."""
    import io

    import numpy as np
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from scipy.spatial.transform import Rotation

    counts: dict[str, int] = {}
    tf = None
    for _, ch, _, m in make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            log_time_order=False):
        counts[ch.topic] = counts.get(ch.topic, 0) + 1
        tf = m if ch.topic == "/tf_static" else tf
    n = len(res["frames"])
    assert n == res["lidars"][0]["frames_used"] + res["lidars"][0]["frames_rejected"]
    for c in rig.cameras:
        assert counts[f"/{c.id}/image/compressed"] == counts[f"/{c.id}/projected/lidar_top/estimate"] == n
        assert counts[f"/{c.id}/projected/lidar_top/prior"] == n
    assert tf is not None
    for t in tf.transforms:
        if t.child_frame_id in ("lidar_top", "lidar_top_prior"):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]).as_matrix()
            T[:3, 3] = [t.translation.x, t.translation.y, t.translation.z]
            key = "rig_T_lidar" if t.child_frame_id == "lidar_top" else "prior_rig_T_lidar"
            np.testing.assert_allclose(T, res["lidars"][0][key], atol=1e-9)


def test_cancelling_a_real_engine_job(tiny):
    client, rig, upload_id, _ = tiny
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict(),
                                                     "max_frames": 4}).json()
    h.wait_job(client, job["id"], until=("running", "succeeded", "failed"), timeout=120)
    client.post(f"/v1/calibration-jobs/{job['id']}:cancel")
    done = h.wait_job(client, job["id"], timeout=300)
    assert done["state"] in ("cancelled", "succeeded"), done  # it may have finished before the next batch


def _comparable(res: dict) -> dict:
    """A result without what may differ between two runs of the same computation (timings, overlay file names)."""
    out = {k: v for k, v in res.items() if k not in ("timings_s", "artifacts")}
    out["lidars"] = [{**lr, "cameras": [{k: v for k, v in c.items() if k != "overlay"} for c in lr["cameras"]]}
                     for lr in res["lidars"]]
    return out


def _assert_same_result(a: dict, b: dict, path: str = "") -> None:
    """Equal structure, strings and flags; numbers equal to float round-off (two processes, same arithmetic)."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in a:
            _assert_same_result(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_result(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-7), f"{path}: {a} vs {b}"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def _cli(tmp_path: Path, checkpoint: Path, log: Path, rig_path: Path, *extra: str) -> dict:
    from calibbev.cli import main

    out = tmp_path / f"cli-{len(list(tmp_path.iterdir()))}"
    assert main(["calibrate", "--log", str(log), "--rig", str(rig_path), "--out", str(out), "--checkpoint",
                 str(checkpoint), "--batch-size", "1", "--precision", "fp32", "--no-progress", *extra]) == 0
    return json.loads((out / "result.json").read_text())


def _job(client, upload_id: str, rig: Rig, **options) -> dict:
    job = client.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig.to_dict(), **options})
    assert job.status_code == 202, job.text
    done = h.wait_job(client, job.json()["id"], timeout=300)
    assert done["state"] == "succeeded", done
    return client.get(f"/v1/calibration-jobs/{done['id']}/result").json()


def test_the_cli_and_a_service_job_give_the_same_result(tiny, tmp_path, tiny_checkpoint):
    """One engine seam: `calibbev calibrate` and a job on the same log, rig and options compute the same result
    (the server runs batch size 1 and fp32, as the CLI is told to)."""
    client, rig, upload_id, log = tiny
    prior = h.perturbed(rig, "lidar_top", 1.0, 0.05)
    prior.save(tmp_path / "prior.json")
    via_service = _job(client, upload_id, prior, max_frames=3, tolerance_ns=40_000_000)
    via_cli = _cli(tmp_path, tiny_checkpoint, log, tmp_path / "prior.json", "--max-frames", "3",
                   "--tolerance-ms", "40")
    _assert_same_result(_comparable(via_service), _comparable(via_cli))
    assert via_service["artifacts"] and len(via_service["artifacts"]) == len(via_cli["artifacts"])
    # and the comparison can tell results apart: another option changes the answer
    other = _cli(tmp_path, tiny_checkpoint, log, tmp_path / "prior.json", "--max-frames", "3", "--tolerance-ms",
                 "40", "--no-refine")
    with pytest.raises(AssertionError):
        _assert_same_result(_comparable(via_service), _comparable(other))


@pytest.fixture(scope="module")
def lagging(tiny, tmp_path_factory: pytest.TempPathFactory):
    """A log whose header stamps lag its log time by 0.5 s (a recorder writing late), uploaded."""
    from calibbev.data.mcap_write import write_log

    client, rig, _, _ = tiny
    frames = h.simulate_frames(rig, 4, seed=8, config=h.sim_config(beams=32, azimuth_res_deg=0.5))
    log = write_log(tmp_path_factory.mktemp("lag") / "lag.mcap", rig, frames, image_format="png",
                    log_delay_ns=LAG_NS)
    return log, h.upload(client, log), [f.timestamp_ns + LAG_NS for f in frames]


LAG_NS = 500_000_000


def test_a_time_window_is_log_time_in_the_cli_and_in_a_job(tiny, lagging, tmp_path, tiny_checkpoint):
    """The window is applied once, on log time: over the whole log every frame is read, over its second half half
    of them, although every header stamp lies before the window's start."""
    client, rig, _, _ = tiny
    log, upload_id, log_times = lagging
    rig.save(tmp_path / "rig.json")
    windows = {"whole": (log_times[0], log_times[-1] + 1), "second half": (log_times[2], log_times[-1] + 1)}
    for name, (start, end) in windows.items():
        want = 4 if name == "whole" else 2
        res = _job(client, upload_id, rig, start_ns=start, end_ns=end, max_frames=4, refine=False)
        assert res["frames_total"] == want, (name, res["frames_total"], res["warnings"])
        assert not any("before_start" in w for w in res["warnings"]), res["warnings"]
        cli = _cli(tmp_path, tiny_checkpoint, log, tmp_path / "rig.json", "--start-ns", str(start), "--end-ns",
                   str(end), "--max-frames", "4", "--no-refine")
        assert cli["frames_total"] == want, (name, cli["frames_total"])
