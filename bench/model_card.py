"""Measure the model card's tables: ``calibbev evaluate`` for each protocol (6 cameras and 1 camera) and the
ablation checkpoints, on held-out synthetic scenes. Writes a JSON file and prints markdown tables.

    python bench/model_card.py --checkpoint calibbev/weights/calibbev-lite.pt --frames 120 --out card.json \\
        [--ablation "implicit only=runs/noclip/implicit.pt" --ablation "+ CLIP=runs/main/implicit.pt"]

The numbers in docs/MODEL_CARD.md were produced by this script with the command given there. Evaluation runs
through the engine's own inference path (``calibbev.evaluate`` -> ``calibbev.engine.run_network``); the JSON records
the arithmetic it used on the host (``auto``: bf16 where the CPU has native bf16 units, else fp32).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from calibbev.evaluate import evaluate_checkpoint, json_summary

PROTOCOLS = ("drift", "sixdof", "planar360")


def row(name: str, r: dict) -> str:
    return (f"| {name} | {r['rte_mean']:.3f} ± {r['rte_std']:.3f} | {r['rre_mean']:.3f} ± {r['rre_std']:.3f} | "
            f"{r['accuracy']:.1f} | {r['geodesic_deg_mean']:.3f} | {r['trans_diff_m_mean']:.3f} | {r['n']} |")


HEADER = ("| | RTE (m) | RRE (°) | Acc. (%) | geodesic (°) | ‖Δt‖ (m) | n |\n|---|---|---|---|---|---|---|")


def compact_card(checkpoint: str, out: dict) -> dict:
    """Final-estimate means per protocol (6 and 1 cameras) and the checkpoint's provenance."""
    from calibbev.model.checkpoint import load_checkpoint

    blob = load_checkpoint(checkpoint)
    keys = ("rre_mean", "rte_mean", "accuracy", "n")
    return {"preset": blob["config"]["preset"], "data": blob["config"]["data"], "stage": blob["stage"],
            "steps": {"implicit": blob["config"]["implicit"]["steps"], "explicit": blob["config"]["explicit"]["steps"]},
            "evaluation": {"frames": out["frames"], "seed": out["seed"], "split": "synthetic test (held-out seeds)",
                           **{k: {m: r[m] for m in keys} for k, r in out["results"].items() if "/" in k and
                              not k.startswith("ablation/")}},
            "doc": "docs/MODEL_CARD.md"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default="synthetic")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--ablation", action="append", default=[], metavar="NAME=CKPT")
    ap.add_argument("--out", default="model_card_eval.json")
    ap.add_argument("--card-json", help="also write the compact card the service reports at /v1/models "
                                        "(calibbev/weights/<name>.json beside the checkpoint)")
    args = ap.parse_args()
    out: dict = {"checkpoint": args.checkpoint, "frames": args.frames, "seed": args.seed, "results": {}}

    def ev(ckpt: str, proto: str, cams: int | None) -> dict:
        res = evaluate_checkpoint(ckpt, args.data, proto, frames=args.frames, seed=args.seed,
                                  cache_dir=args.cache_dir, progress=lambda m: print(m, file=sys.stderr),
                                  max_cameras=cams)
        # the engine's inference path (calibbev.engine.run_network): say with which arithmetic it ran here
        out["inference"] = {"path": "calibbev.engine.run_network (load_model: BatchNorm folded, channels-last)",
                            "precision": res["meta"]["precision"], "batch_size": res["meta"]["batch_size"]}
        return json_summary(res)

    for proto in PROTOCOLS:
        for cams in (None, 1):
            key = f"{proto}/{'6' if cams is None else '1'}cam"
            out["results"][key] = ev(args.checkpoint, proto, cams)
            print(f"done {key}", file=sys.stderr, flush=True)
    for item in args.ablation:
        name, _, ckpt = item.partition("=")
        for proto in PROTOCOLS:
            out["results"][f"ablation/{name}/{proto}"] = ev(ckpt, proto, None)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    if args.card_json:
        Path(args.card_json).write_text(json.dumps(compact_card(args.checkpoint, out), indent=2) + "\n")

    for proto in PROTOCOLS:
        print(f"\n**{proto}**\n\n{HEADER}")
        print(row("initial (the perturbed prior)", out["results"][f"{proto}/6cam"]["initial"]))
        for cams in ("6", "1"):
            r = out["results"][f"{proto}/{cams}cam"]
            print(row(f"coarse, {cams} camera(s)", r["coarse"]))
            print(row(f"final, {cams} camera(s)", r))
    if args.ablation:
        print("\n**ablation (final estimate, 6 cameras)**\n\n| variant | protocol | RTE (m) | RRE (°) | Acc. (%) | "
              "geodesic (°) | ‖Δt‖ (m) | n |\n|---|---|---|---|---|---|---|---|")
        for item in args.ablation:
            name = item.partition("=")[0]
            for proto in PROTOCOLS:
                r = out["results"][f"ablation/{name}/{proto}"]
                print(row(f"{name} | {proto}", r))


if __name__ == "__main__":
    main()
