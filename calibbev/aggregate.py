"""Robust aggregation of per-frame pose estimates: rotation on SO(3), translation in R³, outliers, spread, bootstrap.

- Rotation: the geodesic L1 median on SO(3) (Weiszfeld iterations in the tangent space, as in Hartley et al.,
  "Rotation Averaging", IJCV 2013), started from the chordal L2 mean (the SVD projection of the summed matrices).
- Translation: the geometric median (Weiszfeld in R³), which unlike a per-axis median does not depend on the frame
  the translations are expressed in.
- Outliers: frames whose rotation or translation residual from the median exceeds ``max(floor, k · 1.4826 · MAD)``
  are rejected, and the estimate is recomputed from the rest.

Written here rather than taken from a library: the few libraries with SO(3) medians pull in large dependencies for
twenty lines of numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibbev.errors import InsufficientDataError, ShapeError
from calibbev.geometry import axis_angle_to_matrix, make_se3, matrix_to_axis_angle, rotation_geodesic_deg


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to a 3x3 matrix ``(..., 3, 3)`` in the Frobenius norm (SVD, determinant fixed to +1)."""
    U, _, Vt = np.linalg.svd(M)
    sign = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(M.shape)
    D[..., 0, 0] = D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(sign == 0, 1.0, sign)
    return U @ D @ Vt


def chordal_mean(R: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``R (..., N, 3, 3)`` -> the chordal L2 mean rotation ``(..., 3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    w = np.ones(R.shape[:-2]) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), R.shape[:-2])
    return project_to_so3((w[..., None, None] * R).sum(-3))


# The medians take any leading batch shape, so that a bootstrap runs its resamples as one array computation: a
# Weiszfeld step on 200 x 50 rotations costs about what one on 50 does, where a Python loop over resamples spent
# about 2 s per calibration in call overhead. Every batch element iterates until all have converged.


def geodesic_median(R: np.ndarray, iters: int = 50, tol: float = 1e-10) -> np.ndarray:
    """``R (..., N, 3, 3)`` -> the rotation ``(..., 3, 3)`` minimising the sum of geodesic distances (Weiszfeld on
    SO(3))."""
    R = np.asarray(R, dtype=np.float64)
    cur = chordal_mean(R)
    for _ in range(iters):
        v = matrix_to_axis_angle(np.swapaxes(cur, -1, -2)[..., None, :, :] @ R)  # ..., N, 3 tangent vectors at cur
        w = 1.0 / np.maximum(np.linalg.norm(v, axis=-1), 1e-9)  # a sample at the median gets a large, finite weight
        step = (w[..., None] * v).sum(-2) / w.sum(-1)[..., None]
        cur = cur @ axis_angle_to_matrix(step)
        if float(np.max(np.linalg.norm(step, axis=-1))) < tol:
            break
    return cur


def geometric_median(t: np.ndarray, iters: int = 100, tol: float = 1e-10) -> np.ndarray:
    """``t (..., N, 3)`` -> the point ``(..., 3)`` minimising the sum of Euclidean distances (Weiszfeld)."""
    t = np.asarray(t, dtype=np.float64)
    cur = np.median(t, axis=-2)
    for _ in range(iters):
        d = np.linalg.norm(t - cur[..., None, :], axis=-1)
        w = 1.0 / np.maximum(d, 1e-12)
        nxt = (w[..., None] * t).sum(-2) / w.sum(-1)[..., None]
        if float(np.max(np.linalg.norm(nxt - cur, axis=-1))) < tol:
            return nxt
        cur = nxt
    return cur


def median_pose(T: np.ndarray) -> np.ndarray:
    """``T (..., N, 4, 4)`` -> geodesic-median rotation and geometric-median translation as ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=np.float64)
    return make_se3(geodesic_median(T[..., :3, :3]), geometric_median(T[..., :3, 3]))


def residuals(T: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (geodesic degrees) and translation (metres) distance of every ``T (N, 4, 4)`` from ``ref (4, 4)``."""
    rot = rotation_geodesic_deg(T, np.broadcast_to(ref, T.shape).copy())
    trans = np.linalg.norm(T[:, :3, 3] - ref[:3, 3], axis=1)
    return rot, trans


@dataclass
class Aggregate:
    pose: np.ndarray  # 4, 4
    inliers: np.ndarray  # N bool
    spread_rot_deg: float  # median geodesic distance of the inliers from the pose
    spread_trans_m: float  # median translation distance of the inliers from the pose
    rot_residual_deg: np.ndarray  # N
    trans_residual_m: np.ndarray  # N


def robust_aggregate(T: np.ndarray, k: float = 3.0, floor_rot_deg: float = 0.5, floor_trans_m: float = 0.05
                     ) -> Aggregate:
    """Median pose, MAD-based outlier rejection, median pose of the inliers (see the module docstring)."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ShapeError(f"poses must be (N, 4, 4), got {T.shape}")
    if len(T) == 0:
        raise InsufficientDataError("no per-frame estimates to aggregate")
    first = median_pose(T)
    rot, trans = residuals(T, first)
    sigma_r = 1.4826 * np.median(np.abs(rot - np.median(rot)))
    sigma_t = 1.4826 * np.median(np.abs(trans - np.median(trans)))
    keep = (rot <= max(floor_rot_deg, np.median(rot) + k * sigma_r)) & \
        (trans <= max(floor_trans_m, np.median(trans) + k * sigma_t))
    if keep.sum() < max(1, len(T) // 2):  # never reject a majority: fall back to the plain median
        keep = np.ones(len(T), dtype=bool)
    pose = median_pose(T[keep])
    rot, trans = residuals(T, pose)
    return Aggregate(pose=pose, inliers=keep, spread_rot_deg=float(np.median(rot[keep])),
                     spread_trans_m=float(np.median(trans[keep])), rot_residual_deg=rot, trans_residual_m=trans)


def bootstrap_interval(T: np.ndarray, pose: np.ndarray, n_boot: int = 200, level: float = 0.95,
                       seed: int = 0) -> tuple[float, float]:
    """The ``level`` quantile of how far bootstrap re-aggregates (resampling frames with replacement) land from
    ``pose``: ``(rot_deg, trans_m)``. Small when the per-frame estimates agree, whatever their number."""
    T = np.asarray(T, dtype=np.float64)
    if len(T) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(T), size=(n_boot, len(T)))  # the same draws as one resample at a time
    rots, transs = residuals(median_pose(T[idx]), pose)
    return float(np.quantile(rots, level)), float(np.quantile(transs, level))
