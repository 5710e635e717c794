"""Load benchmark of the calibration service on loopback (results in docs/BENCHMARKS.md, "Service").

1. Starts ``uvicorn --factory service.app:create_app`` (SQLite + the embedded worker) on a free loopback port, in its
   own process, with the real engine when ``calibbev.engine`` is importable and the engine double otherwise (the
   output says which; ``--engine`` forces one).
2. Polling: ``--clients`` (50) concurrent clients, each with its own connection, poll one job's status
   (``GET /v1/calibration-jobs/{id}``) for ``--seconds`` (30) s, about ``--interval`` s apart (0.1 s, each pause drawn
   from 0.5-1.5x, each client starting at a random phase, as independent pollers do; 0 = closed loop, as fast as the
   server answers). Latency p50/p90/p99/max, requests/s, errors. The clients are a minimal HTTP/1.1 keep-alive
   client on asyncio streams, so that the load generator's own CPU does not dominate the numbers.
3. Burst: ``--jobs`` (20) jobs submitted at once (concurrently) on one uploaded log; all must succeed. Submit
   latency and the time until the last one finished.

    .venv/bin/python bench/service.py [--clients 50] [--seconds 30] [--interval 0.1] [--jobs 20] [--markdown]
    .venv/bin/python bench/service.py --floor-ms 0.5   # the same polling against bench/floor_app.py instead

``--floor-ms X`` runs only the polling phase, against a bare ASGI app that spins X ms per request: the latency this
host gives any server doing that much work, which is the floor under the service's own numbers.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import os
import platform
import random
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _small_rig():  # rigs/synthetic_surround6.json with 64x48 cameras
    from calibbev.rig import Rig

    d = json.loads((REPO / "rigs" / "synthetic_surround6.json").read_text())
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["intrinsics"].update(width=64, height=48, fx=51.2, fy=51.2, cx=32.0, cy=24.0)
    return Rig.parse(d)


def _write_log(path: Path, rig, frames: int) -> Path:
    from calibbev.data.mcap_write import write_log
    from calibbev.sim.config import BeamPattern, SimConfig
    from calibbev.sim.simulate import simulate

    cfg = SimConfig(lidar=BeamPattern.uniform(16, -30.0, 10.0, 1.0))
    return write_log(path, rig, list(simulate(rig, frames, seed=7, config=cfg)), image_format="png")


def _real_engine_usable() -> bool:
    """``calibbev.engine`` is importable and has a checkpoint to load (CALIBBEV_CHECKPOINT or the shipped one)."""
    if importlib.util.find_spec("calibbev.engine") is None:
        return False
    if os.environ.get("CALIBBEV_CHECKPOINT"):
        return Path(os.environ["CALIBBEV_CHECKPOINT"]).is_file()
    try:
        from calibbev.weights import default_checkpoint

        default_checkpoint()
        return True
    except Exception:
        return False


def _server_side(url: str, route: str) -> dict:
    """Server-side latency of ``route`` from the app's own histogram (time inside the app, not queueing before it)."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    buckets: list[tuple[float, float]] = []
    for line in text.splitlines():
        if line.startswith("calibbev_http_request_duration_seconds_bucket") and f'route="{route}"' in line \
                and 'method="GET"' in line:
            le = line.split('le="')[1].split('"')[0]
            buckets.append((float("inf") if le == "+Inf" else float(le), float(line.rsplit(" ", 1)[1])))
    buckets.sort()
    total = buckets[-1][1] if buckets else 0.0

    def q(p: float) -> float:  # upper bound of the bucket holding the p-quantile
        return next((b for b, c in buckets if c >= p * total), float("nan")) * 1e3

    return {"count": int(total), "p50_le_ms": q(0.5), "p99_le_ms": q(0.99)}


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


async def _get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes) -> int:
    """One keep-alive HTTP/1.1 GET on an open connection; returns the status code."""
    writer.write(request)
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head[9:12])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        if line[:15].lower() == b"content-length:":
            length = int(line[15:])
    await reader.readexactly(length)
    return status


async def _poller(url: str, path: str, stop_at: float, interval: float, lat: list[float], errors: list[str]) -> None:
    # A minimal HTTP/1.1 client on asyncio streams: a full client library costs more CPU per request than the
    # server's own work, and on a small machine the load generator's latency would swamp the server's.
    host, port = url.removeprefix("http://").split(":")
    request = f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAccept: application/json\r\n\r\n".encode()
    reader, writer = await asyncio.open_connection(host, int(port))
    rng = random.Random()
    if interval > 0:  # independent pollers: random phase and jittered pauses, not 50 requests in lock-step
        await asyncio.sleep(rng.uniform(0, interval))
    try:
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            try:
                status = await _get(reader, writer, request)
                if status != 200:
                    errors.append(f"HTTP {status}")
            except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
                errors.append(type(exc).__name__)
                writer.close()
                reader, writer = await asyncio.open_connection(host, int(port))
            lat.append(time.perf_counter() - t0)
            if interval > 0:
                await asyncio.sleep(max(0.0, rng.uniform(0.5, 1.5) * interval - (time.perf_counter() - t0)))
    finally:
        writer.close()


async def _poll_phase(url: str, job_path: str, clients: int, seconds: float, interval: float) -> dict:
    lat: list[float] = []
    errors: list[str] = []
    stop_at = time.perf_counter() + seconds
    await asyncio.gather(*(_poller(url, job_path, stop_at, interval, lat, errors) for _ in range(clients)))
    return {"requests": len(lat), "rps": len(lat) / seconds, "p50_ms": 1e3 * _pct(lat, 50),
            "p90_ms": 1e3 * _pct(lat, 90), "p99_ms": 1e3 * _pct(lat, 99), "max_ms": 1e3 * max(lat, default=0),
            "errors": len(errors), "error_kinds": sorted(set(errors))[:5]}


async def _burst(url: str, upload_id: str, rig: dict, n: int, timeout: float) -> dict:
    async with httpx.AsyncClient(base_url=url, timeout=60) as c:
        t0 = time.perf_counter()

        async def submit(i: int) -> tuple[float, str, int]:
            s = time.perf_counter()
            r = await c.post("/v1/calibration-jobs", json={"upload_id": upload_id, "rig": rig, "max_frames": 3},
                             headers={"Idempotency-Key": f"bench-{os.getpid()}-{i}"})
            return time.perf_counter() - s, r.json().get("id", ""), r.status_code

        subs = await asyncio.gather(*(submit(i) for i in range(n)))
        ids = [j for _, j, code in subs if code == 202]
        states: dict[str, str] = {}
        deadline = time.perf_counter() + timeout
        while len(states) < len(ids) and time.perf_counter() < deadline:
            for j in ids:
                if j not in states:
                    st = (await c.get(f"/v1/calibration-jobs/{j}")).json()["state"]
                    if st in ("succeeded", "failed", "cancelled"):
                        states[j] = st
            await asyncio.sleep(0.1)
        total = time.perf_counter() - t0
    sub_lat = [s for s, _, _ in subs]
    return {"submitted": len(ids), "rejected": n - len(ids),
            "succeeded": sum(s == "succeeded" for s in states.values()),
            "failed": sum(s != "succeeded" for s in states.values()), "unfinished": len(ids) - len(states),
            "submit_p50_ms": 1e3 * _pct(sub_lat, 50), "submit_max_ms": 1e3 * max(sub_lat), "all_done_s": total}


def _floor(args: argparse.Namespace) -> int:
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "FLOOR_COST_MS": str(args.floor_ms), "PYTHONPATH": str(REPO / "bench")}
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "floor_app:app", "--host", "127.0.0.1", "--port",
                               str(port), "--log-level", "warning", "--no-access-log"], cwd=REPO, env=env)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                httpx.get(f"{url}/", timeout=2)
                break
            except httpx.TransportError:
                if time.monotonic() > deadline or server.poll() is not None:
                    return 1
                time.sleep(0.1)
        r = asyncio.run(_poll_phase(url, "/v1/calibration-jobs/job_floor", args.clients, args.seconds, args.interval))
    finally:
        server.terminate()
        server.wait(20)
    print(f"floor app ({args.floor_ms:g} ms of CPU per request), {args.clients} clients, pause {args.interval:g} s: "
          f"{r['requests']} requests, {r['rps']:.0f} req/s, p50 {r['p50_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms, "
          f"p99 {r['p99_ms']:.1f} ms, max {r['max_ms']:.1f} ms, errors {r['errors']}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--interval", type=float, default=0.1, help="pause between one client's polls (0: closed loop)")
    ap.add_argument("--closed-loop", action="store_true", help="also run the polling phase with no pause")
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--engine", choices=("auto", "real", "double"), default="auto")
    ap.add_argument("--markdown", action="store_true", help="print the tables as markdown")
    ap.add_argument("--server-nice", type=int, default=0,
                    help="run the server and the load generator at this nice value (negative needs root): on a "
                         "shared machine, a stand-in for hosts of their own")
    ap.add_argument("--floor-ms", type=float, default=None,
                    help="poll bench/floor_app.py (a bare ASGI app spinning this many ms per request) instead")
    args = ap.parse_args()
    if args.floor_ms is not None:
        return _floor(args)

    real = args.engine == "real" or (args.engine == "auto" and _real_engine_usable())
    engine = "calibbev.engine" if real else "service.testing.engine_double"
    load_before = os.getloadavg()[0]
    if args.server_nice:
        os.nice(args.server_nice)  # the load generator too (the server inherits it)
    tmp = Path(tempfile.mkdtemp(prefix="calibbev-bench-"))
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "CALIBBEV_DATA_DIR": str(tmp / "data"), "CALIBBEV_ENGINE_MODULE": engine,
           "CALIBBEV_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO)}
    log_file = open(tmp / "server.log", "wb")
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.app:create_app", "--host",
                               "127.0.0.1", "--port", str(port), "--log-level", "warning", "--no-access-log"],
                              cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        rig = _small_rig()
        log = _write_log(tmp / "drive.mcap", rig, 3)
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                print((tmp / "server.log").read_text()[-3000:], file=sys.stderr)
                return 1
            time.sleep(0.2)
        with httpx.Client(base_url=url, timeout=60) as c:
            up = c.post("/v1/uploads", content=log.read_bytes(),
                        headers={"Content-Type": "application/octet-stream"}).json()
            job = c.post("/v1/calibration-jobs", json={"upload_id": up["id"], "rig": rig.to_dict()}).json()
            while c.get(f"/v1/calibration-jobs/{job['id']}").json()["state"] not in ("succeeded", "failed"):
                time.sleep(0.1)
        job_path = f"/v1/calibration-jobs/{job['id']}"
        phases = [("poll", args.interval)] + ([("poll closed-loop", 0.0)] if args.closed_loop else [])
        poll = [(name, iv, asyncio.run(_poll_phase(url, job_path, args.clients, args.seconds, iv)))
                for name, iv in phases]
        server_side = _server_side(url, "/v1/calibration-jobs/{job_id}")
        burst = asyncio.run(_burst(url, up["id"], rig.to_dict(), args.jobs, timeout=600))
    finally:
        server.terminate()
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
        log_file.close()

    cpu = platform.processor() or platform.machine()
    print(f"engine: {'REAL calibbev.engine' if real else 'engine DOUBLE (service.testing.engine_double)'}; "
          f"server: uvicorn, 1 process, SQLite WAL, embedded worker; machine: {os.cpu_count()} CPUs ({cpu}), "
          f"python {platform.python_version()}; nice {args.server_nice}; load average before "
          f"{load_before:.2f}")
    if args.markdown:
        print("\n| phase | clients | pause s | requests | req/s | p50 ms | p90 ms | p99 ms | max ms | errors |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for name, iv, r in poll:
            print(f"| {name} | {args.clients} | {iv:g} | {r['requests']} | {r['rps']:.0f} | {r['p50_ms']:.1f} | "
                  f"{r['p90_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | {r['errors']} |")
        b = burst
        print("\n| jobs at once | accepted | succeeded | failed | unfinished | submit p50 ms | submit max ms | "
              "all done s |")
        print("|---|---|---|---|---|---|---|---|")
        print(f"| {args.jobs} | {b['submitted']} | {b['succeeded']} | {b['failed']} | {b['unfinished']} | "
              f"{b['submit_p50_ms']:.1f} | {b['submit_max_ms']:.1f} | {b['all_done_s']:.1f} |")
    else:
        for name, iv, r in poll:
            print(f"{name} ({args.clients} clients, pause {iv:g} s, {args.seconds:g} s): {r}")
        print(f"burst of {args.jobs} jobs: {burst}")
    print(f"server-side (app histogram, all polling phases): {server_side['count']} polls, p50 <= "
          f"{server_side['p50_le_ms']:g} ms, p99 <= {server_side['p99_le_ms']:g} ms")
    ok = all(r["errors"] == 0 for _, _, r in poll) and burst["succeeded"] == args.jobs
    target = poll[0][2]["p99_ms"] < 50
    print(f"targets: p99 < 50 ms {'met' if target else 'MISSED'}; zero errors and all jobs succeeded: "
          f"{'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
