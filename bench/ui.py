"""Server-side cost of the review page's jobs page with a full database (results in docs/BENCHMARKS.md, "Review page").

1. Fills a fresh SQLite database (migrated as the service does) with ``--jobs`` (1,000) calibration jobs over
   ``--rigs`` (20) registry rigs: mostly succeeded, each with a result document of the engine's shape (two LiDARs, six
   cameras, evidence with its candidates, edge alignment) and its summary, the rest failed, cancelled, running or
   queued, as a fleet's job table looks.
2. Starts ``uvicorn --factory service.app:create_app`` on that data dir (no embedded worker: nothing may change the
   rows while they are measured) on a free loopback port, in its own process.
3. Loads the jobs page as the browser does, ``--repeats`` (50) times, one request after the other on a keep-alive
   connection: the HTML shell (``/ui/``), its script and style sheet, the rig list for the filter
   (``/v1/rigs?limit=200``) and the page of jobs (``/v1/calibration-jobs?limit=50``, the page size of
   service/ui/static/app.js), which is also what the page polls every 2 s. Median and p90 per request and for the
   page (the sum), for the newest page, a page deep in the list (by cursor) and the list filtered by rig.

    .venv/bin/python bench/ui.py [--jobs 1000] [--rigs 20] [--repeats 50] [--markdown]

Times are measured by the client on loopback, so they include the client's own share: an upper bound of the server's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

PAGE_SIZE = int(re.search(r"const PAGE_SIZE = (\d+);", (REPO / "service/ui/static/app.js").read_text()).group(1))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _result(rig: Any, rng: random.Random) -> dict[str, Any]:
    """A result document of the engine's shape for ``rig`` (every LiDAR moved a little, evidence included)."""
    from calibbev.geometry import euler_zyx_to_matrix, make_se3
    from calibbev.results import (
        CalibrationResult,
        CameraDiagnostics,
        CameraEvidence,
        CandidateScore,
        EdgeAlignment,
        Evidence,
        LidarResult,
        ModelInfo,
        RotTrans,
        Uncertainty,
        pose_fields,
    )

    lidars = []
    for lid in rig.lidars:
        prior = rig.base_T(lid.id)
        a = np.deg2rad(rng.uniform(0.0, 1.5))
        est = prior @ make_se3(np.asarray(euler_zyx_to_matrix(np.array([a, 0.0, 0.0]))),
                               np.array([rng.uniform(0, 0.05), 0.0, 0.0]))
        T, t, q = pose_fields(est)
        d = RotTrans(rot_deg=float(np.degrees(a)), trans_m=float(np.linalg.norm(est[:3, 3] - prior[:3, 3])))
        cams = [CameraDiagnostics(camera_id=c.id, cam_T_lidar=(np.linalg.inv(rig.base_T(c.id)) @ est).tolist(),
                                  status=rng.choice(["ok"] * 5 + ["suspect"]), message="aligned with the others",
                                  points_in_view=rng.randint(2000, 9000), coverage=rng.uniform(0.2, 0.7),
                                  feature_score=rng.uniform(0.3, 0.9), edge_score=rng.uniform(1.0, 2.5),
                                  disagreement=RotTrans(rot_deg=rng.uniform(0, 0.3), trans_m=rng.uniform(0, 0.02)),
                                  estimate_rig_T_lidar=T, focal_scale=rng.uniform(0.99, 1.01),
                                  overlay=f"overlay_{lid.id}_{c.id}.png") for c in rig.cameras]
        cands = [CandidateScore(name=n, rig_T_lidar=T, from_prior=d, held_out_cost=rng.uniform(0.3, 0.6),
                                gain=rng.uniform(0, 0.2), p_value=rng.uniform(0, 0.2))
                 for n in ("prior", "network", "edges@network", "edges@prior", "edges@+0.5deg", "edges@-0.5deg")]
        ev = Evidence(tau_px=2.0, folds=5, frames=40, views=240, samples=120000, alpha=0.05, min_gain=0.02,
                      prior_cost=0.52, result_cost=0.41, p_value=0.01, candidates=cands,
                      cameras=[CameraEvidence(camera_id=c.id, views=40, samples=20000, prior_cost=0.5,
                                              result_cost=0.4) for c in rig.cameras])
        ea = EdgeAlignment(applied=True, reason="lower held-out cost than the network", network_rig_T_lidar=T,
                           change_from_network=RotTrans(rot_deg=0.2, trans_m=0.01), frames=40, samples=120000,
                           inliers=80000, cost_start=0.5, cost=0.41)
        lidars.append(LidarResult(lidar_id=lid.id, rig_T_lidar=T, translation=t, rotation=q,
                                  uncertainty=Uncertainty(rot_deg=0.02, trans_m=0.002, method="jackknife",
                                                          bound_rot_deg=0.05, bound_trans_m=0.005),
                                  prior_rig_T_lidar=prior.tolist(), delta_from_prior=d, drift=d.rot_deg > 0.5,
                                  frames_used=40, frames_rejected=2, cameras=cams, verdict="calibrated",
                                  verdict_reason="calibrated: moved, and the held-out evidence says it is better",
                                  evidence=ev, network_rig_T_lidar=T, edge_alignment=ea))
    model = ModelInfo(id="0123456789ab", preset="lite", version="bench", checkpoint_sha256="0" * 64)
    return CalibrationResult(rig_name=rig.name, lidars=lidars, model=model, frames_total=42,
                             timings_s={"total": 60.0}, artifacts=[c.overlay for lr in lidars for c in lr.cameras]
                             ).model_dump(mode="json")


def fill(data_dir: Path, n_jobs: int, n_rigs: int, seed: int = 0) -> tuple[list[str], int]:
    """Migrate a database under ``data_dir`` and write ``n_rigs`` rigs and ``n_jobs`` jobs; (rig ids, result bytes)."""
    from calibbev.rig import Rig
    from service.core.rigs import RigRegistry
    from service.db.database import Database
    from service.db.models import JobRow
    from service.ids import new_id
    from service.schemas.jobs import summarise
    from service.settings import Settings

    settings = Settings(data_dir=data_dir, embedded_worker=False, log_level="warning")
    data_dir.mkdir(parents=True, exist_ok=True)
    db = Database(settings.db_url)
    db.migrate()
    d = json.loads((REPO / "rigs" / "synthetic_surround6.json").read_text())
    second = {**next(s for s in d["sensors"] if s["type"] == "lidar"), "id": "lidar_rear", "frame_id": "lidar_rear"}
    d["sensors"].append(second)  # two LiDARs: a summary line each
    rig = Rig.parse(d)
    registry = RigRegistry(db, settings)
    rig_ids = [registry.create(rig, f"van-{k:03d}").rig_id for k in range(n_rigs)]
    rng = random.Random(seed)
    results = [_result(rig, rng) for _ in range(8)]  # a few distinct documents, reused
    rig_json = rig.to_dict()
    now = datetime.now(timezone.utc)
    rows = []
    for k in range(n_jobs):
        created = now - timedelta(minutes=5 * (n_jobs - k))
        state = rng.choices(["succeeded", "failed", "cancelled", "running", "queued"], [85, 8, 3, 2, 2])[0]
        res = results[k % len(results)] if state == "succeeded" else None
        done = state in ("succeeded", "failed", "cancelled")
        rows.append(JobRow(
            id=new_id("job"), state=state, stage={"succeeded": "done", "failed": "failed", "cancelled": "cancelled",
                                                  "running": "inference", "queued": "queued"}[state],
            progress=1.0 if done else (0.4 if state == "running" else 0.0), cancel_requested=False,
            attempts=1 if state != "queued" else 0, max_attempts=3, created_at=created, updated_at=created,
            started_at=created if state != "queued" else None, finished_at=created + timedelta(seconds=60) if done
            else None, duration_s=60.0 if done else None, source="upload", rig_id=rng.choice(rig_ids), rig_version=1,
            rig_name=rig.name, rig_json=rig_json, upload_id=None,
            options={"lidar_ids": None, "max_frames": 50, "refine": True, "start_ns": None, "end_ns": None,
                     "tolerance_ns": None},
            error={"type": "https://calibbev.dev/problems/insufficient-data", "title": "Insufficient data",
                   "status": 422, "detail": "no usable frames", "code": "insufficient-data"} if state == "failed"
            else None, notes=[], result=res, summary=summarise(res) if res else None,
            artifacts=list(res["artifacts"]) if res else [], created_by="bench"))
        time.sleep(0.0011)  # ids are time-ordered by the millisecond: keep them in creation order
    with db.write() as s:
        s.add_all(rows)
    db.dispose()
    return rig_ids, len(json.dumps(results[0]))


def _median_p90(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs) * 1e3
    return float(np.median(a)), float(np.percentile(a, 90))


def measure(url: str, steps: list[tuple[str, str]], repeats: int) -> dict[str, Any]:
    """Each step's time and the page's (the sum of the steps, one page load after the other)."""
    times: dict[str, list[float]] = {name: [] for name, _ in steps}
    pages: list[float] = []
    with httpx.Client(base_url=url, timeout=30) as c:
        for _name, path in steps:  # warm-up: connection, first-request imports, SQLite page cache
            assert c.get(path).status_code == 200, path
        for _ in range(repeats):
            total = 0.0
            for name, path in steps:
                t0 = time.perf_counter()
                r = c.get(path)
                dt = time.perf_counter() - t0
                assert r.status_code == 200, (path, r.status_code, r.text[:200])
                times[name].append(dt)
                total += dt
            pages.append(total)
    return {"steps": {n: _median_p90(v) for n, v in times.items()}, "page": _median_p90(pages)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=1000)
    ap.add_argument("--rigs", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="calibbev-bench-ui-") as tmp:
        data = Path(tmp) / "data"
        t0 = time.perf_counter()
        rig_ids, result_bytes = fill(data, args.jobs, args.rigs)
        filled_s = time.perf_counter() - t0
        port = _free_port()
        env = {**os.environ, "CALIBBEV_DATA_DIR": str(data), "CALIBBEV_EMBEDDED_WORKER": "false",
               "CALIBBEV_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO)}
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.app:create_app", "--host",
                                 "127.0.0.1", "--port", str(port), "--log-level", "warning"], cwd=REPO, env=env)
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                assert proc.poll() is None and time.monotonic() < deadline, "the server did not start"
                time.sleep(0.1)
            with httpx.Client(base_url=url, timeout=30) as c:
                first = c.get("/v1/calibration-jobs", params={"limit": PAGE_SIZE}).json()
                assert len(first["items"]) == PAGE_SIZE and first["next_cursor"]
                cursor = first["next_cursor"]
                for _ in range(8):  # the tenth page
                    cursor = c.get("/v1/calibration-jobs", params={"limit": PAGE_SIZE, "cursor": cursor}
                                   ).json()["next_cursor"]
                page_bytes = len(c.get("/v1/calibration-jobs", params={"limit": PAGE_SIZE}).content)
            shell = [("/ui/", "/ui/"), ("app.js", "/ui/static/app.js"), ("style.css", "/ui/static/style.css"),
                     ("rigs", "/v1/rigs?limit=200")]
            runs = {
                "newest page": measure(url, [*shell, ("jobs", f"/v1/calibration-jobs?limit={PAGE_SIZE}")],
                                       args.repeats),
                "tenth page (cursor)": measure(url, [*shell, ("jobs", f"/v1/calibration-jobs?limit={PAGE_SIZE}"
                                                                      f"&cursor={cursor}")], args.repeats),
                "one rig's jobs": measure(url, [*shell, ("jobs", f"/v1/calibration-jobs?limit={PAGE_SIZE}"
                                                                 f"&rig_id={rig_ids[0]}")], args.repeats),
            }
        finally:
            proc.terminate()
            proc.wait(20)

    info = (f"{args.jobs} jobs ({result_bytes / 1024:.0f} KiB result documents), {args.rigs} rigs, page of "
            f"{PAGE_SIZE} jobs = {page_bytes / 1024:.0f} KiB of JSON; database filled in {filled_s:.1f} s; "
            f"{args.repeats} page loads each; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"load average {os.getloadavg()[0]:.1f}")
    if args.markdown:
        names = [n for n, _ in [*shell, ("jobs", "")]]
        print(info + "\n")
        print("| page | " + " | ".join(f"{n} ms" for n in names) + " | page p50 ms | page p90 ms |")
        print("|---" * (len(names) + 3) + "|")
        for label, r in runs.items():
            print(f"| {label} | " + " | ".join(f"{r['steps'][n][0]:.1f}" for n in names) +
                  f" | {r['page'][0]:.1f} | {r['page'][1]:.1f} |")
    else:
        print(info)
        for label, r in runs.items():
            steps = ", ".join(f"{n} {m:.1f}" for n, (m, _) in r["steps"].items())
            print(f"{label}: page p50 {r['page'][0]:.1f} ms, p90 {r['page'][1]:.1f} ms ({steps} ms)")
    worst = max(r["page"][0] for r in runs.values())
    print(f"target: the jobs page under 300 ms server-side: {'met' if worst < 300 else 'NOT met'} "
          f"(worst median {worst:.1f} ms)")


if __name__ == "__main__":
    main()
