"""A/B of the point encoder's CPU loops in one process: the compiled (numba) farthest point sampling and neighbour
search against the torch versions, timed alternately on the same batch so that a noisy host affects both alike.

    python bench/point_ops_ab.py [--repeats 6] [--precision bf16|fp32]

Times the shipped ``lite`` model's fused two-stage pass on a 6-camera batch of 4 (docs/BENCHMARKS.md, "Engine").
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--precision", choices=("bf16", "fp32"), default="bf16")
    args = ap.parse_args()

    import torch

    import calibbev.model.point_encoder as pe
    from calibbev.engine import load_model
    from calibbev.model.info import dummy_batch

    model = load_model().model
    batch = dummy_batch(model.cfg, 6, batch=4)
    compiled = (pe.knn, pe.farthest_point_sample)
    variants = {
        "torch loops": (lambda q, r, k, chunk=2048: pe._knn_torch(q, r, k, chunk), pe._fps_torch),
        "compiled loops": compiled,
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.precision == "bf16")
    try:
        with torch.inference_mode(), autocast:
            for _ in range(args.repeats + 1):  # the first round warms up
                for name, (knn, fps) in variants.items():
                    pe.knn, pe.farthest_point_sample = knn, fps
                    t = time.perf_counter()
                    out = model(batch, run_explicit=False)
                    model.refine(batch, 1, out=out)
                    times[name].append((time.perf_counter() - t) / 4)
    finally:
        pe.knn, pe.farthest_point_sample = compiled
    print(f"| point loops ({args.precision}) | median ms/frame | min ms/frame |")
    print("|---|---|---|")
    for name, v in times.items():
        print(f"| {name} | {1e3 * statistics.median(v[1:]):.1f} | {1e3 * min(v[1:]):.1f} |")


if __name__ == "__main__":
    main()
