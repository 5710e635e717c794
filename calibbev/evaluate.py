"""Evaluation in the paper's table format: RTE (m) and RRE (°) mean ± std, accuracy (%), plus the geodesic angle and
the translation difference, for the coarse and the final estimate; JSON and an error-histogram PNG.

Estimates come from the engine's batched inference path (:func:`calibbev.engine.run_network` on a model loaded by
:func:`calibbev.engine.load_model`: BatchNorm folded, bf16 where the device runs it natively), so the numbers in the
model card are those of the code that calibrates in production.

Errors compare ``rig_T_lidar`` predicted vs ground truth. Because the cameras' poses in the rig are fixed and known,
``inv(P_pred) @ P_gt`` is the same for ``P = rig_T_lidar`` and for ``P = cam_T_lidar`` of any camera, so these are the
point-to-pixel papers' RRE/RTE of the camera-LiDAR transform.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calibbev.engine.inference import LoadedModel, load_model, run_network
from calibbev.engine.options import InferenceSettings
from calibbev.errors import BadInputError
from calibbev.geometry import (
    registration_accuracy,
    rotation_geodesic_deg,
    rre_i2p,
    rte_i2p,
    se3_inverse,
    translation_error_m,
)
from calibbev.model.inputs import ModelSample


def summarise(rre: np.ndarray, rte: np.ndarray, geo: np.ndarray, tdiff: np.ndarray) -> dict[str, Any]:
    """Mean ± std over all samples (no outlier removal); accuracy in percent (RTE < 2 m and RRE < 5°)."""
    def ms(x: np.ndarray) -> tuple[float, float]:
        return (float(np.mean(x)), float(np.std(x))) if len(x) else (float("nan"), float("nan"))

    out: dict[str, Any] = {"n": len(rre)}
    for name, arr in (("rte", rte), ("rre", rre), ("geodesic_deg", geo), ("trans_diff_m", tdiff)):
        out[f"{name}_mean"], out[f"{name}_std"] = ms(arr)
    out["rre_median"] = float(np.median(rre)) if len(rre) else float("nan")
    out["rte_median"] = float(np.median(rte)) if len(rte) else float("nan")
    out["rre_max"] = float(np.max(rre)) if len(rre) else float("nan")  # the worst frame (issue 17: under 20°)
    out["rte_max"] = float(np.max(rte)) if len(rte) else float("nan")
    out["accuracy"] = 100.0 * registration_accuracy(rre, rte)
    return out


def errors(P_pred: np.ndarray, P_gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample errors of ``(N, 4, 4)`` estimates against ground truth."""
    return {"rre": rre_i2p(P_pred, P_gt), "rte": rte_i2p(P_pred, P_gt),
            "geo": rotation_geodesic_deg(P_pred, P_gt), "tdiff": translation_error_m(P_pred, P_gt)}


def predict(lm: LoadedModel, samples: Sequence[ModelSample]) -> dict[str, np.ndarray]:
    """``rig_T_lidar`` estimates ``(N, 4, 4)`` float64, coarse and final (the two-stage network; a stage-1 model's
    final estimate is its coarse one), through the engine's batched pass (:func:`calibbev.engine.run_network`)."""
    net = run_network(lm, samples, iterations=1)
    return {"coarse": net.coarse, "final": net.final}


def predict_iterations(lm: LoadedModel, samples: Sequence[ModelSample], iterations: int, tol_deg: float = 0.01,
                       tol_m: float = 0.001) -> np.ndarray:
    """Estimates after 0 (coarse) .. ``iterations`` explicit refinement steps, ``(iterations + 1, N, 4, 4)``; a batch
    whose updates fell below the tolerance keeps its last estimate for the remaining steps."""
    if not lm.explicit_trained:
        raise BadInputError("a stage-1 checkpoint has no explicit stage to iterate")
    net = run_network(lm, samples, iterations=iterations, history=True, tol_deg=tol_deg, tol_m=tol_m)
    assert net.history is not None
    return net.history


def evaluate_samples(lm: LoadedModel, samples: Sequence[ModelSample]) -> dict[str, Any]:
    """Summaries for the initial guess and the coarse and final estimates, and the per-sample errors."""
    if not samples:
        raise BadInputError("no samples to evaluate")
    gt = np.stack([_gt(s) for s in samples])
    pred = predict(lm, samples)
    out: dict[str, Any] = {"per_sample": {}}
    for name in ("coarse", "final"):
        e = errors(pred[name], gt)
        out[name] = summarise(e["rre"], e["rte"], e["geo"], e["tdiff"])
        out["per_sample"][name] = {k: v.tolist() for k, v in e.items()}
    init_e = errors(np.stack([s.rig_T_lidar_init for s in samples]), gt)
    out["initial"] = summarise(init_e["rre"], init_e["rte"], init_e["geo"], init_e["tdiff"])
    return out


def _gt(s: ModelSample) -> np.ndarray:
    """``rig_T_lidar_gt = inv(vol_T_rig) @ Δ_gt @ vol_T_rig @ rig_T_lidar_init``."""
    if s.delta_gt_vol is None:
        raise BadInputError("a sample without ground truth cannot be evaluated")
    return se3_inverse(s.vol_T_rig) @ s.delta_gt_vol @ s.vol_T_rig @ s.rig_T_lidar_init


def format_table(res: dict[str, Any], title: str) -> str:
    """The paper's table layout, one row per estimate."""
    rows = [f"{title}", "| estimate | RTE (m) | RRE (°) | Acc. (%) | geodesic (°) | ‖Δt‖ (m) | n |",
            "|---|---|---|---|---|---|---|"]
    for name in ("initial", "coarse", "final"):
        r = res[name]
        rows.append(f"| {name} | {r['rte_mean']:.3f} ± {r['rte_std']:.3f} | {r['rre_mean']:.3f} ± {r['rre_std']:.3f} "
                    f"| {r['accuracy']:.2f} | {r['geodesic_deg_mean']:.3f} ± {r['geodesic_deg_std']:.3f} "
                    f"| {r['trans_diff_m_mean']:.3f} ± {r['trans_diff_m_std']:.3f} | {r['n']} |")
    return "\n".join(rows)


def json_summary(res: dict[str, Any]) -> dict[str, Any]:
    """The final estimate's keys at the top level, ``coarse`` and ``initial`` nested."""
    return {**res["final"], "coarse": res["coarse"], "initial": res["initial"]}


def write_histogram(res: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """RRE and RTE histograms (coarse vs final) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, key, unit in ((axes[0], "rre", "RRE (°)"), (axes[1], "rte", "RTE (m)")):
        data = [np.asarray(res["per_sample"][n][key]) for n in ("coarse", "final")]
        hi = max(float(np.percentile(np.concatenate(data), 99)), 1e-6)
        bins = np.linspace(0, hi, 40)
        for d, name in zip(data, ("coarse", "final"), strict=True):
            ax.hist(np.clip(d, 0, hi), bins=bins, alpha=0.6, label=f"{name} (mean {np.mean(d):.3f})")
        ax.set_xlabel(unit)
        ax.set_ylabel("samples")
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def evaluation_samples(checkpoint: str | Path, data: str, protocol: str, frames: int = 200, seed: int = 0,
                       runtime: InferenceSettings | None = None, cache_dir: str | Path | None = None,
                       progress: Any = None, max_cameras: int | None = None
                       ) -> tuple[LoadedModel, list[ModelSample], dict[str, Any]]:
    """The checkpoint loaded as the engine loads it (:func:`calibbev.engine.load_model`), the held-out samples that
    :func:`evaluate_checkpoint` scores, and the checkpoint's stage and step."""
    from calibbev.data.specs import open_frames
    from calibbev.model.checkpoint import config_from_checkpoint, load_checkpoint
    from calibbev.samples import build_sample, sample_rng

    blob = load_checkpoint(checkpoint)
    cfg = config_from_checkpoint(blob)
    cfg.data = data
    # the checkpoint's synthetic options, but not its training machine's cache folder: frames go to ``cache_dir``
    cfg.synthetic = cfg.synthetic.replace(val_frames=frames, seed=seed, cache_dir=None)
    lm = load_model(checkpoint, runtime)
    ds = open_frames(data, "test", synthetic=cfg.synthetic, cache_dir=cache_dir, progress=progress,
                     max_frames=frames)
    n = min(frames, len(ds))
    samples = []
    for i in range(n):
        s = build_sample(ds[i], cfg, protocol, sample_rng(seed, 0, i, salt=1234), mode="center")
        if max_cameras is not None:
            from calibbev.model.inputs import select_cameras

            s = select_cameras(s, range(min(max_cameras, len(s.camera_ids))))
        samples.append(s)
    return lm, samples, {"stage": blob["stage"], "step": blob["step"]}


def evaluate_checkpoint(checkpoint: str | Path, data: str, protocol: str, frames: int = 200, seed: int = 0,
                        runtime: InferenceSettings | None = None, cache_dir: str | Path | None = None,
                        progress: Any = None, max_cameras: int | None = None) -> dict[str, Any]:
    """Evaluate a checkpoint on the held-out (``test``) split of ``data`` under ``protocol``, through the engine's
    inference path (BatchNorm folded, the device's arithmetic: ``runtime``, default CPU and ``auto``).

    Perturbations and (for synthetic data) the test scenes are drawn from ``seed``. ``max_cameras`` keeps only the
    first N cameras of each frame (the 1-camera vs 6-camera comparison).
    """
    lm, samples, meta = evaluation_samples(checkpoint, data, protocol, frames, seed, runtime, cache_dir, progress,
                                           max_cameras)
    res = evaluate_samples(lm, samples)
    res["meta"] = {"checkpoint": str(checkpoint), "data": data, "protocol": protocol, "seed": seed, **meta,
                   "cameras": max_cameras or "all", "precision": lm.precision, "batch_size": lm.batch_size}
    return res
