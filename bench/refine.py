"""Does test-time iterative explicit refinement help? Errors after 0 (coarse), 1 (the two-stage network), 2, ...
explicit steps of a stage-2 checkpoint on held-out synthetic frames, per protocol.

    python bench/refine.py --checkpoint calibbev/weights/calibbev-lite.pt --frames 60 --iterations 4 \\
        [--cache-dir /tmp/eval-cache] [--out refine.json]

docs/RESULTS.md records the result and the engine's default (``CalibrationOptions.refine_iterations``) follows it.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from calibbev.evaluate import _gt, errors, evaluation_samples, predict_iterations, summarise


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default="synthetic")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--protocol", action="append", help="default: drift and sixdof")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir")
    ap.add_argument("--out")
    args = ap.parse_args()
    report: dict = {"checkpoint": args.checkpoint, "frames": args.frames, "results": {}}
    print("| protocol | explicit steps | RRE (°) | RTE (m) | median RRE (°) | median RTE (m) | Acc. (%) |")
    print("|---|---|---|---|---|---|---|")
    for proto in args.protocol or ["drift", "sixdof"]:
        lm, samples, meta = evaluation_samples(args.checkpoint, args.data, proto, args.frames, args.seed,
                                               cache_dir=args.cache_dir,
                                               progress=lambda m: print(m, file=sys.stderr))
        if meta["stage"] != "explicit":
            raise SystemExit(f"{args.checkpoint} is a stage-1 ({meta['stage']}) checkpoint: nothing to refine")
        gt = np.stack([_gt(s) for s in samples])
        est = predict_iterations(lm, samples, args.iterations)
        rows = []
        for i, e_i in enumerate(est):
            e = errors(e_i, gt)
            r = summarise(e["rre"], e["rte"], e["geo"], e["tdiff"])
            rows.append(r)
            print(f"| {proto} | {i} | {r['rre_mean']:.3f} ± {r['rre_std']:.3f} | {r['rte_mean']:.4f} ± "
                  f"{r['rte_std']:.4f} | {r['rre_median']:.3f} | {r['rte_median']:.4f} | {r['accuracy']:.1f} |")
        report["results"][proto] = rows
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
