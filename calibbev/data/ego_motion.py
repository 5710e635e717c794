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
Frames carry the result as ``frame.meta["base_motion"] = {camera id: 4x4 nested list}``, and for every other LiDAR
stamped away from the reference sweep ``frame.meta["lidar_motion"] = {lidar id: base(t_l)_T_base(t_s)}``, so
:func:`motion_of` gives each camera's motion from any LiDAR's sweep.

A spinning LiDAR also measures its sweep over a period while the rig moves, and reports each point in the sensor
frame at its own instant (``LidarSweep.time_ns``). The rig's motion over the sweep is kept per frame and LiDAR as
``frame.meta["sweep_motion"] = {lidar id: {"step": base(t_s + d)_T_base(t_s) as a 4x4 nested list, "dt_ns": d,
"source": "odometry" | "registration"}}``, with ``d`` the offset of the sweep's far end (its per-point time
farthest from the stamp; for registration, the previous sweep's stamp). At constant velocity a point measured at
``t_s + dt`` is moved to the stamp by the step's screw scaled by ``dt / d`` (:func:`calibbev.engine.motion.deskew`).

A rolling-shutter camera (:class:`calibbev.rig.RollingShutter`) reads its lines out over a readout time, each from
where the rig was at that line's instant. The rig's motion over each such camera's readout is kept as
``frame.meta["readout_motion"] = {camera id: {"step": base(t_c + d)_T_base(t_c), "dt_ns": d, "source": ...}}``, ``d``
the readout's end farther from the stamp ``t_c``; a line read ``δ`` after the stamp sees the rig moved by the step's
screw scaled by ``δ / d`` (:func:`calibbev.engine.edges`).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Mapping

import numpy as np

from calibbev.errors import CalibBEVError
from calibbev.geometry import matrix_to_quat, quat_to_matrix, se3_inverse
from calibbev.rig import RollingShutter

META_KEY = "base_motion"
#: ``frame.meta`` key of the rig's motion over each LiDAR's sweep (see the module docstring)
SWEEP_MOTION_KEY = "sweep_motion"
#: ``frame.meta`` key of the reference LiDAR's previous sweep (``stamp_ns`` and ``points``, e.g. a LidarSweep or a
#: :class:`LazySweep` that also names its ``lidar_id``), when the reader has it
PREVIOUS_SWEEP_KEY = "previous_sweep"
#: Frame.meta: the next sweep of the reference LiDAR, for a frame with no previous one (a log's first, or the first
#: after a gap); the engine links it from the next frame (calibbev.engine.motion.link_sweeps)
NEXT_SWEEP_KEY = "next_sweep"
#: ``frame.meta`` key of ``{lidar id: base(t_l)_T_base(t_s)}`` (4x4 nested lists) for the LiDARs whose sweep is
#: stamped ``t_l`` away from the frame's (the reference LiDAR's) ``t_s``: LiDARs that are not phase-locked
LIDAR_MOTION_KEY = "lidar_motion"
#: ``frame.meta`` key naming where ``base_motion`` came from when it was not the reader's odometry
#: (``"registration"``, :func:`calibbev.engine.motion.fill_motion`)
MOTION_SOURCE_KEY = "motion_source"
#: ``frame.meta`` key of the rig's motion over each rolling-shutter camera's readout (see the module docstring)
READOUT_MOTION_KEY = "readout_motion"


class LazySweep:
    """A sweep decoded on first use: ``stamp_ns`` now, ``points (P, 4)`` when asked (an empty array when it does not
    decode). Readers attach the previous sweep this way, so only the frames whose motion is registered pay for it."""

    def __init__(self, stamp_ns: int, load: Callable[[], np.ndarray], lidar_id: str | None = None) -> None:
        self.stamp_ns = int(stamp_ns)
        self.lidar_id = lidar_id  # the LiDAR the sweep is from (the frame's reference LiDAR)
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


#: Fixed frames of ROS REP 105, lowest first. The odometry chain above a rig's base frame ends at the first of these
#: it meets (``odom`` is continuous; ``map`` may jump when localisation corrects it, so a chain through ``odom`` never
#: takes ``map -> odom`` into the motion between a sweep and a camera), else at the tree's root.
FIXED_FRAMES = ("odom", "map", "earth", "world")


class TfBuffer:
    """``fixed_T_base`` over time through a transform chain of any length, as tf2 composes it.

    Edges come from dynamic transforms (``/tf``, ``nav_msgs/Odometry``; one :class:`PoseTrack` per edge, each
    interpolated at the asked time) and static ones (``/tf_static``). Walking up from ``base_frame`` (a dynamic edge is
    preferred where a child has both), the chain ends at ``fixed_frame`` when one is named, else at the first of
    :data:`FIXED_FRAMES` above the base, else at the root. The chain is odometry only when it holds a dynamic edge.
    A child keeps the first parent it was seen with (a tf tree has one), and edges that touch ``exclude`` (the rig's
    own frames other than the base: the rig says where those are) are ignored.

    :meth:`pose_at`, :meth:`prune_before` and ``len`` match :class:`PoseTrack`, so either feeds :func:`base_motion`
    and :func:`sweep_step`.
    """

    def __init__(self, base_frame: str, *, fixed_frame: str | None = None, exclude: frozenset[str] = frozenset(),
                 max_gap_ns: int = 500_000_000, max_extrapolation_ns: int = 50_000_000) -> None:
        self.base_frame = base_frame
        self.wanted_fixed = fixed_frame
        self.exclude = frozenset(exclude) - {base_frame}
        self.max_gap_ns, self.max_extrapolation_ns = int(max_gap_ns), int(max_extrapolation_ns)
        self.dynamic: dict[str, tuple[str, PoseTrack]] = {}  # child -> (parent, samples)
        self.static: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, parent_T_child)
        self.refused = 0  # transforms refused: a second parent for a child, an unnamed frame, a broken matrix
        self._chain: list[tuple[str, str, bool]] | None = None  # (child, parent, dynamic) from the base up

    def add(self, parent: str, child: str, stamp_ns: int, parent_T_child: np.ndarray, *, static: bool = False) -> bool:
        """Record one transform; False when it is refused (see the class docstring)."""
        if parent in self.exclude or child in self.exclude:
            return False  # the rig's own frames (and below it): not odometry
        T = np.asarray(parent_T_child, np.float64)
        if not parent or not child or parent == child or T.shape != (4, 4) or not np.isfinite(T).all():
            self.refused += 1
            return False
        known = self.dynamic.get(child, self.static.get(child))
        if known is not None and known[0] != parent:
            self.refused += 1
            return False
        if static:
            if child not in self.static:
                self._chain = None
            self.static[child] = (parent, T)
            return True
        if child not in self.dynamic:
            self.dynamic[child] = (parent, PoseTrack(self.max_gap_ns, self.max_extrapolation_ns))
            self._chain = None
        self.dynamic[child][1].add(int(stamp_ns), T)
        return True

    def chain(self) -> list[tuple[str, str, bool]]:
        """``[(child, parent, dynamic), ...]`` from the base frame up to the fixed frame; empty when the transforms
        seen so far give no odometry (no dynamic edge on the way, or a named fixed frame not reached)."""
        if self._chain is None:
            out: list[tuple[str, str, bool]] = []
            cur, seen = self.base_frame, {self.base_frame}
            while cur != self.wanted_fixed and not (out and self.wanted_fixed is None and cur in FIXED_FRAMES):
                if cur in self.dynamic:
                    parent, dyn = self.dynamic[cur][0], True
                elif cur in self.static:
                    parent, dyn = self.static[cur][0], False
                else:
                    break
                if parent in seen:  # a cycle: the tree is broken above this point
                    break
                out.append((cur, parent, dyn))
                seen.add(parent)
                cur = parent
            reached = self.wanted_fixed is None or cur == self.wanted_fixed
            self._chain = out if reached and any(d for _, _, d in out) else []
        return self._chain

    @property
    def fixed_frame(self) -> str | None:
        """The frame the odometry is in (the chain's top), or None while there is no odometry."""
        c = self.chain()
        return c[-1][1] if c else None

    def describe(self) -> str | None:
        """The chain in words, top first (``"odom -> base_footprint -> base_link"``), or None."""
        c = self.chain()
        return None if not c else " -> ".join([c[-1][1], *(child for child, _, _ in reversed(c))])

    def __len__(self) -> int:
        """Samples on the chain's dynamic edges."""
        return sum(len(self.dynamic[child][1]) for child, _, d in self.chain() if d)

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """``fixed_T_base`` at ``t_ns``, or None when a dynamic edge of the chain does not cover it."""
        c = self.chain()
        if not c:
            return None
        out = np.eye(4)
        for child, _, dyn in reversed(c):  # fixed_T_base = fixed_T_a . a_T_b . ... . x_T_base
            if dyn:
                T = self.dynamic[child][1].pose_at(t_ns)
                if T is None:
                    return None
            else:
                T = self.static[child][1]
            out = out @ T
        return out

    def prune_before(self, stamp_ns: int) -> None:
        for _, track in self.dynamic.values():
            track.prune_before(stamp_ns)


def base_motion(track: PoseTrack | TfBuffer, sweep_ns: int, camera_ns: Mapping[str, int]) -> dict[str, np.ndarray]:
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


def sweep_step(track: PoseTrack | TfBuffer, stamp_ns: int, time_ns: np.ndarray) -> tuple[np.ndarray, int] | None:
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


def readout_span_ns(shutter: RollingShutter) -> int:
    """The readout's end farther from the image's stamp, ns from it (the ``d`` of a readout motion): the last line's
    offset when the stamp falls in the first half of the readout, else the first line's (negative)."""
    ahead = (1.0 - shutter.stamp_at) * shutter.readout_s
    d = ahead if shutter.stamp_at <= 0.5 else -shutter.stamp_at * shutter.readout_s
    return round(d * 1e9)


def readout_step(track: PoseTrack | TfBuffer, stamp_ns: int, shutter: RollingShutter) -> tuple[np.ndarray, int] | None:
    """``(base(t_c + d)_T_base(t_c), d)`` over the readout of a rolling-shutter image stamped ``t_c = stamp_ns``
    (:func:`readout_span_ns`); None when the track does not cover it."""
    d = readout_span_ns(shutter)
    at_stamp, at_end = track.pose_at(stamp_ns), track.pose_at(stamp_ns + d)
    if d == 0 or at_stamp is None or at_end is None:
        return None
    return se3_inverse(at_end) @ at_stamp, d


def readout_motion_of(meta: Mapping, camera_id: str) -> tuple[np.ndarray, int, str] | None:
    """A frame's ``(base(t_c + d)_T_base(t_c) (4, 4), d (ns), source)`` over camera ``camera_id``'s readout, or
    None."""
    m = (meta or {}).get(READOUT_MOTION_KEY, {}).get(camera_id)
    if m is None:
        return None
    return np.asarray(m["step"], np.float64), int(m["dt_ns"]), str(m.get("source", "odometry"))


def sweep_motion_entry(step: np.ndarray, dt_ns: int, source: str) -> dict:
    """The ``meta["sweep_motion"][lidar]`` (and ``meta["readout_motion"][camera]``) record (JSON-able)."""
    return {"step": np.asarray(step, np.float64).tolist(), "dt_ns": int(dt_ns), "source": source}


def sweep_motion_of(meta: Mapping, lidar_id: str) -> tuple[np.ndarray, int, str] | None:
    """A frame's ``(base(t_s + d)_T_base(t_s) (4, 4), d (ns), source)`` over the sweep of ``lidar_id``, or None."""
    m = (meta or {}).get(SWEEP_MOTION_KEY, {}).get(lidar_id)
    if m is None:
        return None
    return np.asarray(m["step"], np.float64), int(m["dt_ns"]), str(m.get("source", "odometry"))


#: ``frame.meta`` keys of the rig's world pose a reader (a dataset's ego poses, the simulator) knows: at the frame's
#: sweep, at each camera's capture (one 4x4 for every camera, or camera id -> 4x4) and at each LiDAR stamped away
#: from the frame (LiDAR id -> 4x4); nested lists. :func:`motion_of` derives the motion from them when the frame has
#: no ``base_motion``, and the MCAP writer turns them into ``/tf`` odometry.
POSE_KEY, CAMERA_POSE_KEY, LIDAR_POSE_KEY = "world_T_rig", "camera_world_T_rig", "lidar_world_T_rig"


def _pose_motion(meta: Mapping, key: str, sensor_id: str) -> np.ndarray | None:
    """``inverse(world_T_rig(t_x)) · world_T_rig(t_s)`` from the reader's poses (``key``: the camera or LiDAR poses)."""
    at_sweep, poses = meta.get(POSE_KEY), meta.get(key)
    if at_sweep is None or poses is None:
        return None
    at = poses.get(sensor_id) if isinstance(poses, Mapping) else poses
    if at is None:
        return None
    return se3_inverse(np.asarray(at, np.float64)) @ np.asarray(at_sweep, np.float64)


def motion_of(meta: Mapping, camera_id: str, lidar_id: str | None = None) -> np.ndarray | None:
    """A frame's ``base(t_c)_T_base(t_s)`` for ``camera_id`` (4x4), or None when the frame has none. With
    ``lidar_id``, the motion from that LiDAR's sweep instead, ``base(t_c)_T_base(t_l) = base(t_c)_T_base(t_s) ·
    inverse(base(t_l)_T_base(t_s))`` when the LiDAR is stamped away from the frame (``meta["lidar_motion"]``).
    Without ``meta["base_motion"]``, from the rig's world poses the reader put in ``meta`` (:data:`POSE_KEY`)."""
    meta = meta or {}
    m = meta.get(META_KEY, {}).get(camera_id)
    out = _pose_motion(meta, CAMERA_POSE_KEY, camera_id) if m is None and META_KEY not in meta else \
        (None if m is None else np.asarray(m, np.float64))
    if out is None:
        return None
    lm = meta.get(LIDAR_MOTION_KEY, {}).get(lidar_id) if lidar_id is not None else None
    if lm is None and lidar_id is not None and LIDAR_MOTION_KEY not in meta:
        lm = _pose_motion(meta, LIDAR_POSE_KEY, lidar_id)
    if lm is not None:
        out = out @ se3_inverse(np.asarray(lm, np.float64))
    return out


__all__ = ["CAMERA_POSE_KEY", "FIXED_FRAMES", "LIDAR_MOTION_KEY", "LIDAR_POSE_KEY", "META_KEY", "MOTION_SOURCE_KEY",
           "NEXT_SWEEP_KEY", "POSE_KEY", "PREVIOUS_SWEEP_KEY", "READOUT_MOTION_KEY",
           "SWEEP_MOTION_KEY", "LazySweep", "PoseTrack", "TfBuffer", "base_motion", "motion_of", "readout_motion_of",
           "readout_span_ns", "readout_step", "sweep_motion_entry", "sweep_motion_of", "sweep_step"]
