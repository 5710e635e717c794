"""Ego-motion for the edge frames: from the log's odometry, else from registering each sweep to the one before it.

Each camera of a frame needs ``base(t_c)_T_base(t_s)``, the rig's motion from the sweep's instant to the camera's
capture (:mod:`calibbev.data.ego_motion`). A reader that saw odometry has put it in ``frame.meta["base_motion"]``.
Without odometry, the motion over the sweep before is measured from the data: the frame's sweep is registered to the
previous sweep of the same LiDAR (GICP, ``small_gicp``), giving ``lidar(t_p)_T_lidar(t_s)``; through the prior
extrinsic that is the rig's step ``base(t_p)_T_base(t_s)`` (a prior off by a few degrees turns a 1 m step by as
much: a few centimetres); at constant velocity over the step, the motion to a camera that fired ``dt`` from the
sweep is the step's screw scaled by ``-dt / (t_s - t_p)``.

Frames whose cameras all fire within ``_AT_SWEEP_NS`` of the sweep need none. A registration that does not converge,
or moves more than a vehicle can (``_MAX_SPEED_MPS``, ``_MAX_YAW_RATE``), gives no motion for that frame. Which
source was used is counted per frame and reported in the result's warnings.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from calibbev.data.ego_motion import META_KEY, PREVIOUS_SWEEP_KEY, motion_of
from calibbev.data.frame import Frame
from calibbev.geometry import axis_angle_to_matrix, matrix_to_axis_angle, se3_inverse

_AT_SWEEP_NS = 2_000_000  # cameras this close to the sweep need no motion
_MAX_SPEED_MPS = 60.0
_MAX_YAW_RATE = 2.0  # rad/s
_VOXEL_M = 0.3  # GICP downsampling


def register_sweeps(previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:
    """``prev_T_cur`` (4x4) aligning ``current (P, >=3)`` onto ``previous (Q, >=3)`` by GICP, or None when it does
    not converge."""
    import small_gicp

    a = np.ascontiguousarray(previous[:, :3], np.float64)
    b = np.ascontiguousarray(current[:, :3], np.float64)
    if len(a) < 100 or len(b) < 100:
        return None
    r = small_gicp.align(a, b, registration_type="GICP", downsampling_resolution=_VOXEL_M, num_threads=2)
    if not r.converged:
        return None
    return np.asarray(r.T_target_source, np.float64)


def scaled_motion(step: np.ndarray, fraction: float) -> np.ndarray:
    """The screw ``step`` (4x4) scaled by ``fraction`` (rotation angle and translation scaled together: constant
    velocity; exact for straight driving, first order in the yaw over the step otherwise)."""
    out = np.eye(4)
    out[:3, :3] = axis_angle_to_matrix(fraction * np.asarray(matrix_to_axis_angle(step[:3, :3]), np.float64))
    out[:3, 3] = fraction * step[:3, 3]
    return out


def frame_motion(frame: Frame, lid: str, base_T_lidar: np.ndarray, register: bool = True
                 ) -> tuple[dict[str, np.ndarray], str]:
    """``({camera: base(t_c)_T_base(t_s)}, source)`` for one frame; source is ``odometry``, ``registration``,
    ``at_sweep`` (no camera far from the sweep), ``no_odometry`` (and ``register`` false), ``no_previous_sweep`` or
    ``registration_failed``."""
    offsets = {c: im.stamp_ns - frame.timestamp_ns for c, im in frame.images.items()}
    if all(abs(dt) <= _AT_SWEEP_NS for dt in offsets.values()):
        return {}, "at_sweep"
    given = {c: m for c in frame.images if (m := motion_of(frame.meta, c)) is not None}
    if given:
        return given, "odometry"
    if not register:
        return {}, "no_odometry"
    prev = (frame.meta or {}).get(PREVIOUS_SWEEP_KEY)
    if prev is None or lid not in frame.clouds:
        return {}, "no_previous_sweep"
    span = frame.timestamp_ns - prev.stamp_ns
    if span <= 0:
        return {}, "no_previous_sweep"
    lp_T_lc = register_sweeps(prev.points, frame.clouds[lid].points)
    if lp_T_lc is None:
        return {}, "registration_failed"
    step = base_T_lidar @ lp_T_lc @ se3_inverse(base_T_lidar)  # base(t_p)_T_base(t_s)
    dt_s = span * 1e-9
    yaw = float(np.linalg.norm(matrix_to_axis_angle(step[:3, :3])))
    if np.linalg.norm(step[:3, 3]) > _MAX_SPEED_MPS * dt_s or yaw > _MAX_YAW_RATE * dt_s:
        return {}, "registration_failed"
    # base(t_s + dt)_T_base(t_s): for dt = -span it is the step itself
    return {c: scaled_motion(step, -dt / span) for c, dt in offsets.items() if abs(dt) > _AT_SWEEP_NS}, \
        "registration"


def fill_motion(frames: Sequence[Frame], lid: str, base_T_lidar: np.ndarray, mode: str = "auto") -> Counter:
    """Put each frame's motion in its ``meta["base_motion"]`` (registering sweeps where the log had no odometry and
    ``mode`` is ``auto``); returns how many frames got it from which source (``off``: none counted)."""
    used: Counter = Counter()
    if mode == "off":
        return used
    for f in frames:
        motion, source = frame_motion(f, lid, base_T_lidar, register=mode == "auto")
        used[source] += 1
        if motion and source == "registration":
            f.meta[META_KEY] = {c: m.tolist() for c, m in motion.items()}
    return used


def describe(used: Counter) -> str | None:
    """A warning line for the result, or None when every frame was captured at its sweep."""
    if not used or set(used) == {"at_sweep"}:
        return None
    parts = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in sorted(used.items()))
    return f"ego-motion of the edge frames (cameras off the sweep's instant): {parts}"


__all__ = ["describe", "fill_motion", "frame_motion", "register_sweeps", "scaled_motion"]
