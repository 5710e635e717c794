"""The refinement's objective terms alone and together: edges, NID (intensity vs grey), edges then NID, and both
in one objective, on a real set and on the simulator, from the true pose and from perturbed priors.

    python bench/terms.py [--sets kitti_raw,sim] [--draws 4] [--perturb 2,5] [--out bench/results/terms.json]

Each set is turned into the engine's edge frames (:func:`calibbev.engine.edges.edge_frames`: pyramid maps, masks)
and intensity views (the returns each camera sees, :mod:`calibbev.intensity_align`). Per prior (the true pose, then
``--draws`` random directions at each ``--perturb`` level k° / k·0.05 m, seeded as bench/real.py does):

- ``edges``: the edge objective's solve from the prior, the lower-cost of the local solve and the one after the
  rotation search (the engine's two prior starts);
- ``nid``: NID alone, Nelder-Mead from the prior;
- ``edges+nid``: NID started from the edge solution;
- ``joint``: both in one objective from the edge solution, each term divided by its spread over 12 probe poses
  (±0.5°, ±0.05 m about each axis) so neither dominates by its units.

Errors against the set's calibration; docs/RESULTS.md, "Objective terms on real data".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from decision import err  # noqa: E402  (a sibling benchmark's helper)


def _kitti_raw(real: Path):
    from calibbev.data.kitti_raw import KittiRawSource

    src = KittiRawSource(real / "kitti_raw_2011_09_26_seq")
    return src.rig, list(src)


def _dgp(real: Path):
    from calibbev.data.dgp import DgpSceneSource

    src = DgpSceneSource(real / "dgp_ddad_test_scene" / "scene_02")
    return src.rig, list(src)


def _sim(_real: Path):
    from calibbev.rig import Rig
    from calibbev.sim import simulate

    rig = Rig.load(REPO / "rigs" / "synthetic_surround6.json")
    return rig, list(simulate(rig, 8, 5150))


SETS = {"kitti_raw": _kitti_raw, "dgp_scene_02": _dgp, "sim": _sim}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="kitti_raw,sim")
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--perturb", default="2,5")
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA", str(REPO.parent / "shared" / "data"
                                                                                   / "real")))
    ap.add_argument("--out")
    args = ap.parse_args()
    from scipy.optimize import minimize

    from calibbev.data.perturb import offset_pose
    from calibbev.edge_align import EdgeProblem, _exp
    from calibbev.engine import edges as E
    from calibbev.engine.visibility import hidden
    from calibbev.geometry import se3_inverse
    from calibbev.intensity_align import NidProblem, intensity_view

    rows = []
    for name in args.sets.split(","):
        rig, frames = SETS[name](Path(args.real_data))
        lid = rig.lidars[0].id
        truth = rig.base_T(lid)
        cams = [c.id for c in rig.cameras]
        t0 = time.perf_counter()
        efs = E.edge_frames(rig, frames, lid, use_motion=False)
        print(f"{name}: {len(frames)} frames, edge frames in {time.perf_counter() - t0:.1f} s", flush=True)
        priors = [("true", 0.0, truth)]
        for deg in (float(x) for x in args.perturb.split(",")):
            priors += [(f"{deg:g}°", deg, truth @ offset_pose(deg, deg * 0.05,
                                                               np.random.default_rng([d, int(deg * 10)])))
                       for d in range(args.draws)]
        for label, deg, prior in priors:
            for ef in efs:
                ef.visible.clear()  # each prior's own visibility
            views, _ = E._views(rig, efs, cams, prior, kinds=(0,))
            edge = EdgeProblem(views)
            iv = []
            for f in frames:
                pts = f.clouds[lid].points
                for cid in cams:
                    if cid not in f.images:
                        continue
                    intr = rig.sensor(cid).intrinsics
                    c_T_b = se3_inverse(rig.base_T(cid))
                    vis = ~hidden(c_T_b @ prior, intr.K, (intr.width, intr.height), pts[:, :3], pts[:, :3])
                    iv.append(intensity_view(c_T_b, intr.K, f.images[cid].image, pts, vis))
            nid = NidProblem(iv)

            def edge_cost(T: np.ndarray, P=edge, ref=prior) -> float:
                c, n = P.view_costs(T, ref, 3.0)
                return float(np.sum(c * n) / max(np.sum(n), 1))

            out = {}
            t = time.perf_counter()
            a, b = edge.solve(prior, E._FUSED), edge.solve(prior, E._SEARCH)
            T_edges = (a if a.cost <= b.cost else b).a_T_lidar
            out["edges"] = (T_edges, time.perf_counter() - t)
            t = time.perf_counter()
            out["nid"] = (nid.solve(prior, step_deg=2.0, step_m=0.1), time.perf_counter() - t)
            t = time.perf_counter()
            out["edges+nid"] = (nid.solve(T_edges, step_deg=0.5, step_m=0.02), time.perf_counter() - t)
            t = time.perf_counter()
            probes = []
            for k in range(6):
                xi = np.zeros(6)
                xi[k] = np.radians(0.5) if k < 3 else 0.05
                probes += [T_edges @ _exp(xi), T_edges @ _exp(-xi)]
            se = max(float(np.std([edge_cost(T) for T in probes])), 1e-9)
            sn = max(float(np.std([nid.cost(T) for T in probes])), 1e-9)

            def joint(x: np.ndarray, T0=T_edges, se=se, sn=sn, nid=nid) -> float:
                T = T0 @ _exp(x)
                return edge_cost(T) / se + nid.cost(T) / sn

            steps = np.r_[np.full(3, np.radians(0.5)), np.full(3, 0.02)]
            r = minimize(joint, np.zeros(6), method="Nelder-Mead",
                         options={"initial_simplex": np.vstack([np.zeros(6), np.diag(steps)]), "maxfev": 300})
            out["joint"] = (T_edges @ _exp(r.x), time.perf_counter() - t)
            for method, (T, secs) in out.items():
                e = err(T, truth)
                rows.append({"set": name, "prior": label, "perturb_deg": deg, "method": method,
                             "error_rot_deg": round(e[0], 4), "error_trans_m": round(e[1], 4),
                             "nid": round(nid.cost(T), 5), "edge_cost": round(edge_cost(T), 5),
                             "seconds": round(secs, 2)})
                print(json.dumps(rows[-1]), flush=True)
    print(table(rows))
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


def table(rows: list[dict]) -> str:
    lines = ["| set | prior | method | within 0.4° / 0.05 m | median error | worst error | s per solve |",
             "|---|---|---|---|---|---|---|"]
    keys = dict.fromkeys((r["set"], r["perturb_deg"], r["method"]) for r in rows)
    for s, deg, m in keys:
        rs = [r for r in rows if (r["set"], r["perturb_deg"], r["method"]) == (s, deg, m)]
        e = np.array([[r["error_rot_deg"], r["error_trans_m"]] for r in rs])
        ok = int(((e[:, 0] <= 0.4) & (e[:, 1] <= 0.05)).sum())
        med, worst = np.median(e, 0), e.max(0)
        lines.append(f"| {s} | {'true' if deg == 0 else f'{deg:g}° / {deg * 0.05:.2f} m'} | {m} | {ok}/{len(rs)} | "
                     f"{med[0]:.2f}° / {med[1]:.3f} m | {worst[0]:.2f}° / {worst[1]:.3f} m | "
                     f"{np.mean([r['seconds'] for r in rs]):.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
