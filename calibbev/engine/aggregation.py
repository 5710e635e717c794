"""Aggregation: one pose from the per-frame network estimates, with its spread, and each camera's own estimate.

The math lives in :mod:`calibbev.aggregate` (geodesic median rotation, geometric median translation, MAD outlier
rejection, a batched bootstrap); this stage applies it with the engine's options and words its warnings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibbev.aggregate import bootstrap_interval, median_pose, robust_aggregate
from calibbev.engine.inference import FrameInput
from calibbev.engine.options import CalibrationOptions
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
