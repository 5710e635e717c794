"""The network's error with its input points as measured or moved to the cameras' instants, paired per log.

    python bench/network_points.py [--logs 20] [--frames 8] [--seed 3600] [--perturb 0,5] [--sweeps both]
        [--out network_points.json]

Each log is a fresh simulated drive of ``rigs/synthetic_surround6.json`` with azimuth-triggered cameras (each fires
as the LiDAR's beam passes it, up to a sweep period before the stamp, at 5-12 m/s), written to MCAP with ``/tf``
odometry and read back, as in ``bench/decision.py --motion odometry``. ``--sweeps`` picks snapshot sweeps (every
point at the stamp), rolling sweeps (each column at its own instant, per-point times in the log), both, or ``all``:
both and a control, ``stamp``, whose cameras fire at the stamp of a snapshot sweep, as in training (nothing is
moved there, so both modes must agree, and its errors show what the timing costs the network). Every log
is calibrated from its true rig and from priors moved by k° / k·0.05 m (seeded), with the network alone
(``edge_align`` and ``per_camera`` off), once per ``CalibrationOptions.network_points``: ``measured`` (the points as
the LiDAR gave them) and ``at_cameras`` (each point at the capture instant of the camera that sees it). The same
frames, priors and sampled points go into both, so the comparison is paired: reported per sweep kind and prior are
the median errors of the network's aggregate (``network_rig_T_lidar``) against the truth, and in how many logs
``at_cameras`` is closer in rotation and in translation, with the sign-flip p-value of the mean paired difference.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MODES = ("measured", "at_cameras")
KINDS = ("stamp", "snapshot", "rolling")


def _kind(run: dict) -> str:
    """A run's sweep kind (runs written before the ``stamp`` control say ``rolling: true|false``)."""
    return run.get("sweeps") or ("rolling" if run["rolling"] else "snapshot")


def sign_flip_p(d: np.ndarray, draws: int = 20000, seed: int = 0) -> float:
    """Two-sided p-value of a zero mean of the paired differences ``d``: all sign patterns for up to 14 pairs, else
    ``draws`` random ones."""
    d = np.asarray(d, np.float64)
    n = len(d)
    if n == 0:
        return float("nan")
    if n <= 14:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
    else:
        signs = np.random.default_rng(seed).choice((1.0, -1.0), size=(draws, n))
    means = np.abs(signs @ d) / n
    return float(np.mean(means >= abs(d.mean()) - 1e-12))


def summary(runs: list[dict]) -> list[dict]:
    """Per sweep kind and prior: median errors per mode, and the paired comparison."""
    out = []
    for kind, deg in sorted({(_kind(r), r["perturb_deg"]) for r in runs}, key=lambda k: (KINDS.index(k[0]), k[1])):
        rs = [r for r in runs if _kind(r) == kind and r["perturb_deg"] == deg]
        by = {(r["seed"], r["mode"]): r for r in rs}
        seeds = sorted({r["seed"] for r in rs if (r["seed"], "measured") in by and (r["seed"], "at_cameras") in by})
        if not seeds:  # no log with both modes
            continue
        row: dict = {"sweeps": kind, "perturb_deg": deg, "logs": len(seeds)}
        for m in MODES:
            row[f"{m}_rot_deg"] = float(np.median([by[s, m]["network_rot_deg"] for s in seeds]))
            row[f"{m}_trans_m"] = float(np.median([by[s, m]["network_trans_m"] for s in seeds]))
        for k in ("rot_deg", "trans_m"):
            d = np.array([by[s, "at_cameras"][f"network_{k}"] - by[s, "measured"][f"network_{k}"] for s in seeds])
            row[f"at_cameras_closer_{k}"] = int((d < 0).sum())
            row[f"mean_difference_{k}"] = float(d.mean())
            row[f"p_{k}"] = sign_flip_p(d)
        out.append(row)
    return out


def table(rows: list[dict]) -> str:
    lines = ["| sweeps | prior | logs | measured: network error (median) | at cameras: network error (median) | "
             "at cameras closer (rotation / translation) | mean paired difference (p) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        deg = r["perturb_deg"]
        prior = "true rig" if deg == 0 else f"{deg:g}° / {deg * 0.05:.2f} m"
        lines.append(
            f"| {r['sweeps']} | {prior} | "
            f"{r['logs']} | {r['measured_rot_deg']:.2f}° / {r['measured_trans_m']:.3f} m | "
            f"{r['at_cameras_rot_deg']:.2f}° / {r['at_cameras_trans_m']:.3f} m | "
            f"{r['at_cameras_closer_rot_deg']} / {r['at_cameras_closer_trans_m']} of {r['logs']} | "
            f"{r['mean_difference_rot_deg']:+.3f}° (p {r['p_rot_deg']:.3f}) / "
            f"{r['mean_difference_trans_m']:+.4f} m (p {r['p_trans_m']:.3f}) |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=int, default=20)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=3600)
    ap.add_argument("--perturb", default="0,5", help="prior perturbations, degrees (and x 0.05 m)")
    ap.add_argument("--sweeps", choices=(*KINDS, "both", "all"), default="all")
    ap.add_argument("--checkpoint", default=None, help="default: the shipped model")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "bench"))
    from decision import err, perturb

    from calibbev.data.mcap_write import write_log
    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model
    from calibbev.rig import Rig
    from calibbev.sim.config import SimConfig
    from calibbev.sim.simulate import simulate

    truth = Rig.load(REPO / "rigs" / "synthetic_surround6.json")
    lid = truth.lidars[0].id
    model = load_model(args.checkpoint)
    opts = CalibrationOptions(max_frames=args.frames, overlays=False, edge_align=False, per_camera=False,
                              lidar_ids=[lid])
    levels = [float(x) for x in args.perturb.split(",")]
    kinds = {"both": ["snapshot", "rolling"], "all": list(KINDS)}.get(args.sweeps, [args.sweeps])
    runs = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="calibbev-netpoints-") as tmp:
        for i, kind in itertools.product(range(args.logs), kinds):
            seed = args.seed + i
            cfg = SimConfig(camera_trigger="stamp" if kind == "stamp" else "azimuth", rolling_sweep=kind == "rolling")
            path = write_log(Path(tmp) / f"drive{seed}_{kind}.mcap", truth,
                             list(simulate(truth, args.frames, seed=seed, config=cfg)), image_format="jpeg",
                             odometry_frame="odom")
            for deg, mode in itertools.product(levels, MODES):
                prior = perturb(truth, lid, deg, np.random.default_rng([seed, int(deg * 10)]))
                res = calibrate(prior, McapSource(path=path), opts.replace(network_points=mode), model=model).lidars[0]
                e = err(np.array(res.network_rig_T_lidar), truth.base_T(lid))
                runs.append({"seed": seed, "sweeps": kind, "perturb_deg": deg, "mode": mode,
                             "network_rot_deg": e[0], "network_trans_m": e[1]})
            done = [r for r in runs if r["seed"] == seed and r["sweeps"] == kind]
            print(f"log {i + 1}/{args.logs} ({kind}, seed {seed}): "
                  + ", ".join(f"{r['perturb_deg']:g}° {r['mode']} {r['network_rot_deg']:.2f}° "
                              f"{r['network_trans_m']:.3f} m" for r in done)
                  + f"  [{time.perf_counter() - t_all:.0f} s]", file=sys.stderr, flush=True)
    rows = summary(runs)
    print(table(rows))
    if args.out:
        Path(args.out).write_text(json.dumps({"runs": runs, "summary": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
