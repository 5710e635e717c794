"""Helpers shared by tests/service and tests/clients: small simulated logs, settings, in-process and real servers.

The engine the service under test runs is chosen here and injected (``create_app(engine_factory=...)``): the engine
double (``tests/service/engine_double.py``) by default, the real CalibBEV engine with ``CALIBBEV_TEST_REAL_ENGINE=1``.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibbev.rig import Rig

REPO = Path(__file__).resolve().parents[2]
RIGS = REPO / "rigs"
LOOPBACK_CLIENT = ("127.0.0.1", 50000)
FINAL = ("succeeded", "failed", "cancelled")


def real_engine_requested() -> bool:
    return os.environ.get("CALIBBEV_TEST_REAL_ENGINE", "") not in ("", "0")


def real_engine_unavailable_reason() -> str | None:
    """Why the real engine cannot run here (None when it can): it must import and have a checkpoint to load."""
    try:
        if importlib.util.find_spec("calibbev.engine") is None:
            return "calibbev.engine is not importable yet (the engine issue)"
    except ImportError as exc:
        return f"calibbev.engine cannot be imported: {exc}"
    ckpt = os.environ.get("CALIBBEV_CHECKPOINT")
    if ckpt:
        return None if Path(ckpt).is_file() else f"CALIBBEV_CHECKPOINT={ckpt} does not exist"
    try:
        from calibbev.weights import default_checkpoint

        default_checkpoint()
    except Exception as exc:
        return f"the engine has no checkpoint to load: {exc}"
    return None


def engine_factory_for_tests(**double_options: Any) -> Any:
    """The engine factory the service under test is created with: the engine double (a picklable
    ``DoubleEngine(**double_options)``), or None (the real engine) when ``CALIBBEV_TEST_REAL_ENGINE`` is set."""
    if real_engine_requested():
        return None
    from tests.service.engine_double import DoubleEngine

    return functools.partial(DoubleEngine, **double_options) if double_options else DoubleEngine


#: ``app_client(..., engine_factory=REAL_ENGINE)``: the CalibBEV engine whatever the environment asks.
REAL_ENGINE = None
_CHOSEN = object()


def small_rig(width: int = 64, height: int = 48, n_cameras: int | None = None) -> Rig:
    """rigs/synthetic_surround6.json with every camera shrunk (fast to simulate and to decode)."""
    d = json.loads((RIGS / "synthetic_surround6.json").read_text())
    cams = [s for s in d["sensors"] if s["type"] == "camera"]
    if n_cameras is not None:
        keep = {s["id"] for s in cams[:n_cameras]}
        d["sensors"] = [s for s in d["sensors"] if s["type"] != "camera" or s["id"] in keep]
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["intrinsics"].update(width=width, height=height, fx=width * 0.8, fy=width * 0.8, cx=width / 2,
                                   cy=height / 2)
    return Rig.parse(d)


def perturbed(rig: Rig, lidar_id: str, rot_deg: float, trans_m: float) -> Rig:
    """``rig`` with the LiDAR's pose moved by a rotation about z and a translation along x (a wrong prior)."""
    from calibbev.geometry import euler_zyx_to_matrix, make_se3

    a = np.deg2rad(rot_deg)
    delta = make_se3(np.asarray(euler_zyx_to_matrix(np.array([a, 0.0, 0.0]))), np.array([trans_m, 0.0, 0.0]))
    return rig.with_sensor_pose(lidar_id, rig.base_T(lidar_id) @ delta, "prior")


def sim_config(beams: int = 16, azimuth_res_deg: float = 1.0) -> Any:
    from calibbev.sim.config import BeamPattern, SimConfig

    return SimConfig(lidar=BeamPattern.uniform(beams, -30.0, 10.0, azimuth_res_deg))


def simulate_frames(rig: Rig, n: int, seed: int = 7, config: Any = None) -> list[Any]:
    from calibbev.sim.simulate import simulate

    return list(simulate(rig, n, seed=seed, config=config or sim_config()))


def write_sim_log(path: Path, rig: Rig, n: int = 3, seed: int = 7, config: Any = None) -> Path:
    """A small simulated MCAP log of ``rig`` (its poses are the ground truth, embedded as calibbev.rig metadata)."""
    from calibbev.data.mcap_write import write_log

    return write_log(path, rig, simulate_frames(rig, n, seed, config), image_format="png")


def frame_files(frames: list[Any]) -> list[tuple[str, bytes]]:
    """The frames as ``<sensor_id>__<index>__<stamp>.png/.bin`` files (the multipart job's format)."""
    import cv2

    files = []
    for f in frames:
        for cid, img in f.images.items():
            ok, png = cv2.imencode(".png", img.image[:, :, ::-1])
            assert ok
            files.append((f"{cid}__{f.index}__{img.stamp_ns}.png", png.tobytes()))
        for lid, sweep in f.clouds.items():
            files.append((f"{lid}__{f.index}__{sweep.stamp_ns}.bin", sweep.points.astype("<f4").tobytes()))
    return files


def settings(data_dir: Path, **kw: Any) -> Any:
    from service.settings import Settings

    base: dict[str, Any] = {"data_dir": data_dir, "lease_seconds": 10.0,
                            "poll_seconds": 0.05, "reaper_seconds": 0.5, "log_level": "warning"}
    base.update(kw)
    return Settings(**base)


@contextlib.contextmanager
def app_client(s: Any, client: tuple[str, int] = LOOPBACK_CLIENT, raise_server_exceptions: bool = True,
               engine_factory: Any = _CHOSEN) -> Iterator[Any]:
    """A TestClient over ``create_app(s, engine_factory=...)`` with its lifespan (migrations, worker) running; the
    engine is :func:`engine_factory_for_tests` unless given (``REAL_ENGINE`` for the CalibBEV engine)."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    factory = engine_factory_for_tests() if engine_factory is _CHOSEN else engine_factory
    with TestClient(create_app(s, engine_factory=factory), client=client,
                    raise_server_exceptions=raise_server_exceptions) as c:
        yield c


def wait_job(client: Any, job_id: str, timeout: float = 60.0, until: tuple[str, ...] = FINAL) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/calibration-jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if job["state"] in until:
            return job
        assert time.monotonic() < deadline, f"job {job_id} still {job['state']} ({job['stage']}) after {timeout} s"
        time.sleep(0.05)


def wait_ready(client: Any, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, f"not ready after {timeout} s: {client.get('/readyz').json()}"
        time.sleep(0.1)


def upload(client: Any, path: Path) -> str:
    r = client.post("/v1/uploads", content=path.read_bytes(), headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def assert_problem(r: Any, status: int, code: str | None = None) -> dict[str, Any]:
    """The response is an RFC 9457 problem with this status (and code)."""
    assert r.status_code == status, f"{r.status_code} != {status}: {r.text[:500]}"
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers["content-type"]
    body = r.json()
    for key in ("type", "title", "status", "detail"):
        assert key in body, body
    assert body["status"] == status
    if code is not None:
        assert body["code"] == code, body
    return body


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """``uvicorn --factory tests.service.live_app:create_app`` (the service with the tests' engine injected) on a
    free loopback port, in its own process."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.data_dir = data_dir
        self.log = data_dir.parent / f"uvicorn-{self.port}.log"
        e = {**os.environ, "CALIBBEV_DATA_DIR": str(data_dir), "CALIBBEV_LEASE_SECONDS": "10",
             "CALIBBEV_POLL_SECONDS": "0.05", "CALIBBEV_REAPER_SECONDS": "0.5",
             "CALIBBEV_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO)}
        e.update(env or {})
        self._out = open(self.log, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "tests.service.live_app:create_app", "--host", "127.0.0.1",
             "--port", str(self.port), "--log-level", "warning"],
            cwd=REPO, env=e, stdout=self._out, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 60.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while True:
            assert self.proc.poll() is None, f"uvicorn exited: {self.log.read_text()[-2000:]}"
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"server not ready: {self.log.read_text()[-2000:]}"
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._out.close()


def with_knobs(rig: Rig, **knobs: Any) -> Rig:
    """``rig`` with per-job knobs for the engine double in ``metadata["engine_double"]`` (delay_s, crash_once)."""
    return Rig.parse({**rig.to_dict(), "metadata": {**rig.metadata, "engine_double": knobs}})


def real_tolerance() -> tuple[float, float]:
    """How far (deg, m) the engine's estimate may be from the simulated ground truth (test_e2e_engine.py). The
    defaults hold what the engine reaches from the tests' 3° / 0.15 m prior, with margin: the network alone leaves
    3.09° / 0.086 m (docs/MODEL_CARD.md), its edge-alignment stage brings that to 0.006-0.007° / 2 mm
    (docs/RESULTS.md, "Edge alignment")."""
    return float(os.environ.get("CALIBBEV_TEST_MAX_ROT_DEG", "0.2")), \
        float(os.environ.get("CALIBBEV_TEST_MAX_TRANS_M", "0.02"))


def assert_ground_truth_reached(result_rig_T_lidar: Any, gt: Rig, lidar_id: str = "lidar_top") -> None:
    """With the double, the estimate IS the log's embedded ground truth: this checks that the ground truth travelled
    from the upload to the engine and the estimate back to the stored result. (The real engine's accuracy on these
    tiny images means nothing; test_e2e_engine.py measures it at full size.)"""
    if real_engine_requested():
        return
    rot, trans = pose_error(result_rig_T_lidar, gt.base_T(lidar_id))
    assert rot <= 1e-6 and trans <= 1e-6, (rot, trans)


#: For tests that steer the engine double (delay, crash) and mean nothing with the real engine.
needs_double = pytest.mark.skipif(real_engine_requested(), reason="steers the engine double (delay/crash knobs)")


def pose_error(a: Any, b: Any) -> tuple[float, float]:
    """Geodesic rotation angle (deg) and translation distance (m) between two 4x4 poses."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
