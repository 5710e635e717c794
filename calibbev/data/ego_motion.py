"""Ego-motion from odometry: where the rig was when each camera fired, relative to where it was at the sweep.

A moving vehicle's cameras fire at other instants than the sweep's stamp (up to a sweep period apart on a surround
rig). A LiDAR point ``p`` measured at the sweep time ``t_s`` lies, seen from the rig at a camera's time ``t_c``, at
``base(t_c)_T_base(t_s) · base_T_lidar · p``, with

    base(t_c)_T_base(t_s) = inverse(fixed_T_base(t_c)) · fixed_T_base(t_s)

from any odometry that gives ``fixed_T_base`` over time (a ``/tf`` chain from a fixed frame such as ``odom`` or
``map`` to the rig's base frame). The extrinsic being calibrated stays at the right end, so the edge objective only
swaps each view's ``cam_T_base`` for ``cam_T_base · base(t_c)_T_base(t_s)`` (:func:`calibbev.engine.edges`).

:class:`PoseTrack` holds the odometry samples and interpolates between them (translation linearly, rotation by
slerp); it extrapolates at most ``max_extrapolation_ns`` past its ends and refuses gaps wider than ``max_gap_ns``.
Frames carry the result as ``frame.meta["base_motion"] = {camera id: 4x4 nested list}``.

A spinning LiDAR also measures its sweep over a period while the rig moves, and reports each point in the sensor
frame at its own instant (``LidarSweep.time_ns``). The rig's motion over the sweep is kept per frame and LiDAR as
``frame.meta["sweep_motion"] = {lidar id: {"step": base(t_s + d)_T_base(t_s) as a 4x4 nested list, "dt_ns": d,
"source": "odometry" | "registration"}}``, with ``d`` the offset of the sweep's far end (its per-point time
farthest from the stamp; for registration, the previous sweep's stamp). At constant velocity a point measured at
``t_s + dt`` is moved to the stamp by the step's screw scaled by ``dt / d`` (:func:`calibbev.engine.motion.deskew`).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Mapping

import numpy as np

from calibbev.errors import CalibBEVError
from calibbev.geometry import matrix_to_quat, quat_to_matrix, se3_inverse

META_KEY = "base_motion"
#: ``frame.meta`` key of the rig's motion over each LiDAR's sweep (see the module docstring)
SWEEP_MOTION_KEY = "sweep_motion"
#: ``frame.meta`` key of the reference LiDAR's previous sweep (``stamp_ns`` and ``points``, e.g. a LidarSweep or a
#: :class:`LazySweep`), when the reader has it
PREVIOUS_SWEEP_KEY = "previous_sweep"


class LazySweep:
    """A sweep decoded on first use: ``stamp_ns`` now, ``points (P, 4)`` when asked (an empty array when it does not
    decode). Readers attach the previous sweep this way, so only the frames whose motion is registered pay for it."""

    def __init__(self, stamp_ns: int, load: Callable[[], np.ndarray]) -> None:
        self.stamp_ns = int(stamp_ns)
        self._load: Callable[[], np.ndarray] | None = load
        self._points: np.ndarray | None = None

    @property
    def points(self) -> np.ndarray:
        if self._points is None:
            assert self._load is not None
            try:
                self._points = self._load()
            except CalibBEVError:
                self._points = np.zeros((0, 4), np.float32)
            self._load = None
        return self._points


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 1.0 - 1e-10:  # (nearly) the same rotation: slerp would divide by ~0
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(min(d, 1.0))
    return (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)


class PoseTrack:
    """``fixed_T_base`` samples over time, interpolated."""

    def __init__(self, max_gap_ns: int = 500_000_000, max_extrapolation_ns: int = 50_000_000) -> None:
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.max_gap_ns = int(max_gap_ns)
        self.max_extrapolation_ns = int(max_extrapolation_ns)

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp_ns: int, fixed_T_base: np.ndarray) -> None:
        T = np.asarray(fixed_T_base, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            return  # a broken sample is not odometry
        k = bisect.bisect_left(self.stamps, int(stamp_ns))
        if k < len(self.stamps) and self.stamps[k] == int(stamp_ns):
            self.poses[k] = T
            return
        self.stamps.insert(k, int(stamp_ns))
        self.poses.insert(k, T)

    def prune_before(self, stamp_ns: int) -> None:
        """Forget samples older than ``stamp_ns`` (keeping one before it for interpolation)."""
        k = bisect.bisect_left(self.stamps, int(stamp_ns)) - 1
        if k > 0:
            del self.stamps[:k]
            del self.poses[:k]

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """``fixed_T_base`` at ``t_ns``, or None when the track does not cover it."""
        n = len(self.stamps)
        if n == 0:
            return None
        if n == 1:
            return self.poses[0].copy() if self.stamps[0] == t_ns else None
        k = bisect.bisect_left(self.stamps, int(t_ns))
        if k < n and self.stamps[k] == t_ns:
            return self.poses[k].copy()
        i, j = (0, 1) if k == 0 else ((n - 2, n - 1) if k >= n else (k - 1, k))
        t0, t1 = self.stamps[i], self.stamps[j]
        if (k == 0 and t0 - t_ns > self.max_extrapolation_ns) or (k >= n and t_ns - t1 > self.max_extrapolation_ns):
            return None
        if t1 - t0 > self.max_gap_ns:
            return None
        a = (t_ns - t0) / (t1 - t0)
        P0, P1 = self.poses[i], self.poses[j]
        out = np.eye(4)
        q0, q1 = np.asarray(matrix_to_quat(P0[:3, :3]), np.float64), np.asarray(matrix_to_quat(P1[:3, :3]), np.float64)
        out[:3, :3] = quat_to_matrix(_slerp(q0, q1, a))
        out[:3, 3] = (1 - a) * P0[:3, 3] + a * P1[:3, 3]
        return out


def base_motion(track: PoseTrack, sweep_ns: int, camera_ns: Mapping[str, int]) -> dict[str, np.ndarray]:
    """``{camera: base(t_c)_T_base(t_s)}`` for the cameras whose times (and the sweep's) the track covers."""
    at_sweep = track.pose_at(sweep_ns)
    if at_sweep is None:
        return {}
    out = {}
    for cam, t in camera_ns.items():
        at_cam = track.pose_at(t)
        if at_cam is not None:
            out[cam] = se3_inverse(at_cam) @ at_sweep
    return out


def sweep_step(track: PoseTrack, stamp_ns: int, time_ns: np.ndarray) -> tuple[np.ndarray, int] | None:
    """``(base(t_s + d)_T_base(t_s), d)`` over a sweep stamped ``stamp_ns`` whose points were measured at
    ``stamp_ns + time_ns (P,)``, with ``d`` the per-point time farthest from the stamp; None when the sweep has no
    extent or the track does not cover it."""
    if time_ns.size == 0:
        return None
    lo, hi = int(time_ns.min()), int(time_ns.max())
    d = lo if abs(lo) >= abs(hi) else hi
    if d == 0:
        return None
    at_stamp, at_end = track.pose_at(stamp_ns), track.pose_at(stamp_ns + d)
    if at_stamp is None or at_end is None:
        return None
    return se3_inverse(at_end) @ at_stamp, d


def sweep_motion_entry(step: np.ndarray, dt_ns: int, source: str) -> dict:
    """The ``meta["sweep_motion"][lidar]`` record (JSON-able)."""
    return {"step": np.asarray(step, np.float64).tolist(), "dt_ns": int(dt_ns), "source": source}


def sweep_motion_of(meta: Mapping, lidar_id: str) -> tuple[np.ndarray, int, str] | None:
    """A frame's ``(base(t_s + d)_T_base(t_s) (4, 4), d (ns), source)`` over the sweep of ``lidar_id``, or None."""
    m = (meta or {}).get(SWEEP_MOTION_KEY, {}).get(lidar_id)
    if m is None:
        return None
    return np.asarray(m["step"], np.float64), int(m["dt_ns"]), str(m.get("source", "odometry"))


def motion_of(meta: Mapping, camera_id: str) -> np.ndarray | None:
    """A frame's ``base(t_c)_T_base(t_s)`` for ``camera_id`` (4x4), or None when the frame has none."""
    m = (meta or {}).get(META_KEY, {}).get(camera_id)
    return None if m is None else np.asarray(m, np.float64)


__all__ = ["META_KEY", "PREVIOUS_SWEEP_KEY", "SWEEP_MOTION_KEY", "LazySweep", "PoseTrack", "base_motion", "motion_of",
           "sweep_motion_entry", "sweep_motion_of", "sweep_step"]
