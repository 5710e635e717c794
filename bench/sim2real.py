"""Sim-only against sim + real training, with the real sets held out by set (issue 17, item 1).

    python bench/sim2real.py --out runs/sim2real [--init CKPT] [--train-real kitti_raw]
        [--held-out kitti_object,dgp,nuscenes] [--steps 240,80] [--real-share 0.3] [--threads 1]
        [--variants sim,sim+real] [--domain-randomisation] [--no-start]

Two fine-tunes from the same checkpoint (default: the shipped one), identical in everything (config, seed, steps,
simulator frames) but the real set in the training draws (``calibbev train --real-data``):

* ``sim``: the simulator alone;
* ``sim+real``: the simulator and the ``--train-real`` set at ``--real-share`` of the draws.

Both run side by side (``--threads`` torch threads each), then every checkpoint (the start, ``sim``, ``sim+real``) is
measured the way the engine runs it: ``bench/real.py --network --perturb 10`` on the held-out sets and the training
set (priors 10° / 0.5 m off, the network's aggregate against the refinement's 5° / 0.25 m basin), and ``calibbev
evaluate`` on the simulator's held-out seeds (drift and sixdof, 6 cameras). Results: ``<out>/summary.json`` and a
markdown table on stdout (docs/MODEL_CARD.md, "Sim-to-real").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("CALIBBEV_REAL_DATA", REPO.parent / "shared" / "data" / "real"))
#: bench/real.py's set name -> the data spec ``calibbev train --real-data`` takes for it
TRAIN_SPECS = {"kitti_raw": "kitti_raw:{real}/kitti_raw_2011_09_26_seq",
               "kitti_object": "kitti:{real}/kitti_object_openpcdet_pr653",
               "dgp": "dgp:{real}/dgp_ddad_test_scene"}


def _run(cmd: list[str], log: Path, threads: int) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           "PYTHONPATH": str(REPO)}
    print("$", " ".join(cmd), f"> {log}", file=sys.stderr, flush=True)
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env, cwd=REPO)


def _wait(procs: dict[str, subprocess.Popen]) -> None:
    for name, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"{name} failed (exit {p.returncode}); see its log")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--init", default=str(REPO / "calibbev" / "weights" / "calibbev-lite.pt"))
    ap.add_argument("--train-real", default="kitti_raw", choices=sorted(TRAIN_SPECS))
    ap.add_argument("--held-out", default="kitti_object,dgp,nuscenes")
    ap.add_argument("--steps", default="240,80", help="implicit,explicit fine-tuning steps")
    ap.add_argument("--real-share", type=float, default=0.3)
    ap.add_argument("--protocol", default="sixdof")
    ap.add_argument("--sim-frames", type=int, default=400)
    ap.add_argument("--sim-cache", default=None, help="rendered simulator frames (default <out>/cache)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per fine-tune (both run at once)")
    ap.add_argument("--time-budget", type=float, default=2400.0, help="seconds per fine-tune (a guard)")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--eval-frames", type=int, default=48, help="simulator frames per protocol for evaluate")
    ap.add_argument("--skip-train", action="store_true", help="measure the runs already in --out")
    ap.add_argument("--variants", default="sim,sim+real", help="which fine-tunes: sim, sim+real or both")
    ap.add_argument("--domain-randomisation", action="store_true",
                    help="render the simulator's training frames with domain randomisation (runs named *_dr)")
    ap.add_argument("--no-start", action="store_true", help="do not measure the start checkpoint again")
    args = ap.parse_args()
    if args.train_real in args.held_out.split(","):
        raise SystemExit(f"{args.train_real} is both trained on and held out: hold sets out by set")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    imp, exp = (int(x) for x in args.steps.split(","))
    cache = args.sim_cache or str(out / "cache")
    common = ["-m", "calibbev", "train", "--init", args.init, "--protocol", args.protocol, "--no-progress",
              "--time-budget", str(args.time_budget),
              *(f"--set={k}={v}" for k, v in {
                  "implicit.steps": imp, "implicit.lr": 1e-4, "implicit.warmup_steps": 20,
                  "implicit.lr_halve_every": max(1, imp // 2), "explicit.steps": exp, "explicit.lr": 5e-5,
                  "explicit.warmup_steps": 10, "explicit.lr_halve_every": max(1, exp // 2),
                  "curriculum_steps": 0, "val_every": max(imp, exp), "val_frames": 24, "ckpt_every": max(imp, exp),
                  "synthetic.train_frames": args.sim_frames, "synthetic.val_frames": 24,
                  "synthetic.frames_per_scene": 20, "synthetic.workers": 2, "synthetic.cache_dir": cache,
                  "synthetic.domain_randomisation": args.domain_randomisation}.items())]
    real_spec = TRAIN_SPECS[args.train_real].format(real=REAL)
    dr = "_dr" if args.domain_randomisation else ""
    every = {"sim": [], "sim+real": ["--real-data", real_spec, "--real-share", str(args.real_share)]}
    runs = {name + dr: every[name] for name in args.variants.split(",")}
    t0 = time.time()
    if not args.skip_train:
        # render the shared simulator frames once, before the two runs race for the cache
        render = _RENDER.format(n=args.sim_frames, cache=cache, dr=args.domain_randomisation)
        _wait({"render": _run([py, "-c", render], out / f"render{dr}.log", 2)})
        _wait({name: _run([py, *common, "--out", str(out / name.replace("+", "_")), *extra],
                          out / f"train_{name.replace('+', '_')}.log", args.threads)
               for name, extra in runs.items()})
    train_s = time.time() - t0
    ckpts = {**({} if args.no_start else {"start": args.init}),
             **{name: str(out / name.replace("+", "_") / "model.pt") for name in runs}}
    sets = ",".join(dict.fromkeys([*args.held_out.split(","), args.train_real]))
    summary: dict = {"train_real": real_spec, "held_out": args.held_out.split(","), "steps": [imp, exp],
                     "real_share": args.real_share, "protocol": args.protocol, "init": args.init,
                     "train_seconds": train_s, "checkpoints": ckpts, "real": {}, "sim": {}}
    for name, ck in ckpts.items():
        slug = name.replace("+", "_")
        p = _run([py, str(REPO / "bench" / "real.py"), "--network", "--perturb", "10", "--draws", str(args.draws),
                  "--only", sets, "--checkpoint", ck, "--out", str(out / f"real_{slug}.json")],
                 out / f"real_{slug}.log", 2)
        _wait({f"real.py {name}": p})
        summary["real"][name] = json.loads((out / f"real_{slug}.json").read_text())
        for proto in ("drift", "sixdof"):
            p = _run([py, "-m", "calibbev", "evaluate", "--checkpoint", ck, "--protocol", proto, "--frames",
                      str(args.eval_frames), "--seed", "0", "--cache-dir", str(out / "eval_cache"), "--out",
                      str(out / f"eval_{slug}_{proto}.json"), "--json"], out / f"eval_{slug}_{proto}.log", 2)
            _wait({f"evaluate {name} {proto}": p})
            summary["sim"].setdefault(name, {})[proto] = json.loads((out / f"eval_{slug}_{proto}.json").read_text())
    (out / f"summary{dr}.json").write_text(json.dumps(summary, indent=1) + "\n")
    plot_curves(out, [out / name.replace("+", "_") for name in runs], out / f"curves{dr}.png")
    print(table(summary))


def plot_curves(out: Path, run_dirs: list[Path], png: Path) -> Path:
    """The fine-tunes' training curves side by side: the rotation and translation losses of both stages per step
    (stage 2's steps after stage 1's), one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for d in run_dirs:
        rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        rows = [r for r in rows if "loss/rot" in r]
        last_implicit = max((r["step"] for r in rows if r["stage"] == "implicit"), default=0)
        x = [r["step"] + (last_implicit if r["stage"] == "explicit" else 0) for r in rows]
        for ax, key in zip(axes, ("loss/rot", "loss/trans"), strict=True):
            ax.plot(x, [r[key] for r in rows], label=d.name.replace("_", "+", 1) if "_" in d.name else d.name)
    for ax, key in zip(axes, ("rotation loss", "translation loss"), strict=True):
        ax.set_xlabel("step (stage 1, then stage 2)")
        ax.set_ylabel(key)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


_RENDER = ("from calibbev.data.specs import SyntheticOptions, open_frames\n"
           "if __name__ == '__main__':\n"
           "    o = SyntheticOptions(train_frames={n}, val_frames=24, frames_per_scene=20, workers=2, "
           "cache_dir='{cache}', domain_randomisation={dr})\n"
           "    [open_frames('synthetic', s, synthetic=o, progress=print) for s in ('train', 'val')]\n")


def table(summary: dict) -> str:
    """Per checkpoint and real set: draws whose network aggregate lands in the basin, median error (bench/real.py's
    grouping); then the simulator's drift/sixdof numbers."""
    sys.path.insert(0, str(REPO / "bench"))
    from real import BASIN, _groups, _medians

    rows = ["| checkpoint | set | held out | in basin (≤ 5° / 0.25 m) | network error (median) |",
            "|---|---|---|---|---|"]
    trained = summary["train_real"].split(":")[0]
    for name, runs in summary["real"].items():
        for s, rs, _prior in _groups([r for r in runs if r["perturb_deg"] == 10]):
            med = _medians(rs, "network_rot_deg", "network_trans_m")
            n_in = sum(r["network_rot_deg"] <= BASIN[0] and r["network_trans_m"] <= BASIN[1] for r in rs)
            held = "no (trained on)" if s.startswith(trained) else "yes"
            rows.append(f"| {name} | {s} | {held} | {n_in}/{len(rs)} | {med['network_rot_deg']:.2f}° / "
                        f"{med['network_trans_m']:.3f} m |")
    rows += ["", "| checkpoint | protocol | prior RRE / RTE mean | RRE mean (°) | RTE mean (m) | RRE median | "
             "RTE median | RRE max | accuracy (%) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, protos in summary["sim"].items():
        for proto, res in protos.items():
            f = res  # calibbev evaluate --out: the final estimate's numbers at the top level
            ini = res["initial"]
            rows.append(f"| {name} | {proto} | {ini['rre_mean']:.2f}° / {ini['rte_mean']:.3f} m | "
                        f"{f['rre_mean']:.2f} | {f['rte_mean']:.3f} | {f['rre_median']:.2f} | {f['rte_median']:.3f} | "
                        f"{f['rre_max']:.1f} | {f['accuracy']:.1f} |")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
