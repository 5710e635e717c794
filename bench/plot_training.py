"""Plot a run's training curve from its ``metrics.jsonl``: smoothed losses and the per-protocol validation errors.

    python bench/plot_training.py runs/lite/metrics.jsonl --out docs/images/training_curve.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def smooth(y: np.ndarray, k: int) -> np.ndarray:
    if len(y) < k:
        return y
    return np.convolve(y, np.ones(k) / k, mode="valid")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("metrics")
    ap.add_argument("--out", required=True)
    ap.add_argument("--smooth", type=int, default=20)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [json.loads(line) for line in Path(args.metrics).read_text().splitlines() if line.strip()]
    # A resumed run logs again the steps after its last checkpoint: the later record of a (stage, step) wins.
    def latest(rs: list[dict]) -> list[dict]:
        return sorted({(r["stage"], r["step"]): r for r in rs}.values(),
                      key=lambda r: (r["stage"] != "implicit", r["step"]))

    train = latest([r for r in recs if "loss/total" in r])
    vals = latest([r for r in recs if any(k.startswith("val/") for k in r)])
    offset = {"implicit": 0}
    last = max((r["step"] for r in train if r["stage"] == "implicit"), default=0)
    offset["explicit"] = last

    def x(r: dict) -> int:
        return r["step"] + offset[r["stage"]]

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for key in ("loss/rot", "loss/trans", "loss/clip"):
        for stage in ("implicit", "explicit"):
            rs = [r for r in train if r["stage"] == stage]
            if not rs or (key == "loss/clip" and stage == "explicit"):
                continue
            xs = np.array([x(r) for r in rs])
            ys = smooth(np.array([r[key] for r in rs]), args.smooth)
            axes[0].plot(xs[len(xs) - len(ys):], ys, label=f"{key[5:]} ({stage})")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step (stage 2 continues after stage 1)")
    axes[0].set_title(f"training losses (moving mean of {args.smooth} logs)")
    axes[0].legend(fontsize=7)
    protos = sorted({k.split("/", 1)[1] for r in vals for k in r if k.startswith("val/")})
    for ax, metric, unit in ((axes[1], "rre_mean", "RRE (°)"), (axes[2], "rte_mean", "RTE (m)")):
        for p in protos:
            xs = [x(r) for r in vals if f"val/{p}" in r]
            ax.plot(xs, [r[f"val/{p}"][metric] for r in vals if f"val/{p}" in r], marker="o", label=p)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(f"validation {unit}, final estimate")
        ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    print(out)


if __name__ == "__main__":
    main()
