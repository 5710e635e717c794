"""Model speed and memory: forward latency and peak memory per configuration, and training-step time.

    python bench/model.py                      # this machine's CPUs (all threads torch uses by default)
    python bench/model.py --device cuda --bf16 # a CUDA device (bench/gpu.sh)

Each case runs in a fresh subprocess so that its peak RSS (CPU) or peak allocated memory (CUDA) is its own.
Prints a markdown table; docs/BENCHMARKS.md records the results.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

CASES = [
    # name, preset, cameras, batch, mode
    ("lite, 6 cameras, inference", "lite", 6, 1, "infer"),
    ("lite, 1 camera, inference", "lite", 1, 1, "infer"),
    ("paper, 1 camera, inference", "paper", 1, 1, "infer"),
    ("lite, 6 cameras, train step (batch 4, stage 1)", "lite", 6, 4, "train"),
]


def run_case(preset: str, cameras: int, batch: int, mode: str, device: str, bf16: bool, repeats: int) -> dict:
    import torch

    from calibbev.model.calibbev import CalibBEV
    from calibbev.model.config import get_config
    from calibbev.model.info import dummy_batch
    from calibbev.model.losses import calibbev_losses

    cfg = get_config(preset)
    model = CalibBEV(cfg).to(device)
    b = dummy_batch(cfg, cameras, batch=batch).to(device)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    autocast = torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=bf16 and device == "cuda")
    times = []
    if mode == "infer":
        model.eval()
        for i in range(repeats + 1):
            if device == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            with torch.no_grad(), autocast:
                model(b, run_explicit=True)
            if device == "cuda":
                torch.cuda.synchronize()
            if i:  # the first call warms up allocators and kernels
                times.append(time.perf_counter() - t)
    else:
        model.set_stage("implicit").train()
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        delta = torch.eye(4, device=device).expand(batch, 4, 4)
        for i in range(repeats + 1):
            t = time.perf_counter()
            opt.zero_grad()
            with autocast:
                out = model(b)
                loss = calibbev_losses(out, b, delta, "implicit", model.clip_logit_scale, cfg.image_size)["total"]
            loss.backward()
            opt.step()
            if device == "cuda":
                torch.cuda.synchronize()
            if i:
                times.append(time.perf_counter() - t)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"median_ms": 1000 * statistics.median(times), "min_ms": 1000 * min(times), "peak_mb": peak,
            "baseline_mb": base_rss, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--case", type=int, help=argparse.SUPPRESS)  # internal: run one case and print JSON
    args = ap.parse_args()
    if args.case is not None:
        _, preset, cams, batch, mode = CASES[args.case]
        print(json.dumps(run_case(preset, cams, batch, mode, args.device, args.bf16, args.repeats)))
        return
    print(f"| case | median ms | min ms | peak memory MB ({'CUDA allocated' if args.device == 'cuda' else 'RSS'}) |")
    print("|---|---|---|---|")
    for i, (name, *_rest) in enumerate(CASES):
        cmd = [sys.executable, __file__, "--case", str(i), "--device", args.device, "--repeats", str(args.repeats)]
        if args.bf16:
            cmd.append("--bf16")
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"| {name} | failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode} | | |")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| {name} | {r['median_ms']:.0f} | {r['min_ms']:.0f} | {r['peak_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
