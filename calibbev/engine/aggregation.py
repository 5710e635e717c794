"""Aggregation: one pose from the per-frame network estimates, with its spread, and each camera's own estimate.

The math lives in :mod:`calibbev.aggregate` (geodesic median rotation, geometric median translation, MAD outlier
rejection, a batched bootstrap); this stage applies it with the engine's options and words its warnings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibbev.aggregate import bootstrap_interval, median_pose, robust_aggregate
from calibbev.data.perturb import Protocol, range_excess
from calibbev.engine.inference import FrameInput, LoadedModel
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import rotation_geodesic_deg, se3_inverse
from calibbev.results import Interval, Uncertainty


@dataclass
class FrameAggregate:
    pose: np.ndarray  # 4, 4 rig_T_lidar
    used: int  # frames that agree (inliers)
    rejected: int  # frames rejected as outliers
    uncertainty: Uncertainty
    warnings: list[str] = field(default_factory=list)


def aggregate_frames(estimates: np.ndarray, opts: CalibrationOptions) -> FrameAggregate:
    """``estimates (N, 4, 4)`` -> the robust aggregate, its spread and (``opts.bootstrap`` > 0) a 95 % interval."""
    agg = robust_aggregate(estimates)
    used = int(agg.inliers.sum())
    boot = None
    if opts.bootstrap > 0 and used >= 3:
        r, tr = bootstrap_interval(estimates[agg.inliers], agg.pose, opts.bootstrap, 0.95, seed=opts.seed)
        boot = Interval(level=0.95, rot_deg=r, trans_m=tr)
    warnings = [f"only {used} frames agree: the uncertainty estimate is weak"] if used < 5 else []
    return FrameAggregate(agg.pose, used, len(estimates) - used,
                          Uncertainty(rot_deg=agg.spread_rot_deg, trans_m=agg.spread_trans_m, bootstrap=boot),
                          warnings)


def own_estimates(per_camera: dict[int, np.ndarray], inputs: list[FrameInput], camera_ids: list[str]
                  ) -> dict[str, np.ndarray]:
    """Each camera's own ``rig_T_lidar`` over the frames it was estimated on (``per_camera``: input index ->
    ``(NC, 4, 4)`` in that frame's camera order), as a median pose."""
    own = {}
    for cid in camera_ids:
        mine = [per_camera[i][inputs[i].sample.camera_ids.index(cid)] for i in per_camera
                if cid in inputs[i].sample.camera_ids]
        if mine:
            own[cid] = median_pose(np.stack(mine))
    return own


def in_trained_range(lm: LoadedModel, inputs: list[FrameInput], estimates: np.ndarray, opts: CalibrationOptions
                     ) -> np.ndarray:
    """Per frame ``(N,)`` bool: its network estimate ``estimates[i] (4, 4)`` corrects the prior by no more than the
    checkpoint's training half-ranges widened by ``opts.network_range_margin``, and by no more than
    ``opts.network_max_correction_deg`` / ``_m`` (geodesic rotation and translation distance from the prior in the
    rig frame). The trained range is measured as the training protocols draw it: the perturbation ``P = inv(Δ_vol)``
    in the volume frame, ``Δ_vol = vol_T_rig @ est @ inv(init) @ inv(vol_T_rig)`` (calibbev.data.perturb). A check
    whose limit is None (or, for the trained range, a checkpoint that does not know its range) passes every frame."""
    n = len(estimates)
    out = np.ones(n, bool)
    check_range = lm.trained is not None and opts.network_range_margin is not None
    cap_deg, cap_m = opts.network_max_correction_deg, opts.network_max_correction_m
    for i, x in enumerate(inputs[:n]):
        init = x.sample.rig_T_lidar_init
        if check_range:
            v_T_r = x.sample.vol_T_rig
            delta = v_T_r @ estimates[i] @ se3_inverse(init) @ se3_inverse(v_T_r)
            out[i] = range_excess(lm.trained, se3_inverse(delta), opts.network_range_margin) <= 1.0
        if cap_deg is not None and rotation_geodesic_deg(estimates[i], init) > cap_deg:
            out[i] = False
        if cap_m is not None and float(np.linalg.norm(estimates[i][:3, 3] - init[:3, 3])) > cap_m:
            out[i] = False
    return out


def range_words(lm: LoadedModel, opts: CalibrationOptions) -> str:
    """The limits :func:`in_trained_range` applied, in words."""
    parts = []
    if lm.trained is not None and opts.network_range_margin is not None:
        parts.append(f"the checkpoint was trained for ({trained_words(lm.trained)})")
    caps = [f"{v:g}{u}" for v, u in ((opts.network_max_correction_deg, "°"), (opts.network_max_correction_m, " m"))
            if v is not None]
    if caps:
        parts.append(" / ".join(caps) + " (network_max_correction)")
    return " or ".join(parts)


def trained_words(p: Protocol) -> str:
    """The half-ranges in words, e.g. ``±20° / ±180° / ±20°, ±10 / ±1.5 / ±10 m (mix)``."""
    rot = " / ".join(f"±{x:g}°" for x in p.rot_max_deg)
    trans = " / ".join(f"±{x:g}" for x in p.trans_max_m)
    return f"{rot}, {trans} m ({p.name})"
