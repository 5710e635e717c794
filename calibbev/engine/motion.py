"""Ego-motion for the edge frames: from the log's odometry, else from registering each sweep to the one before it.

Each camera of a frame needs ``base(t_c)_T_base(t_s)``, the rig's motion from the sweep's instant to the camera's
capture (:mod:`calibbev.data.ego_motion`). A reader that saw odometry has put it in ``frame.meta["base_motion"]``.
Without odometry, the motion over the sweep before is measured from the data: the frame's sweep is registered to the
previous sweep of the same LiDAR (GICP, ``small_gicp``), giving ``lidar(t_p)_T_lidar(t_s)``; through the prior
extrinsic that is the rig's step ``base(t_p)_T_base(t_s)`` (a prior off by a few degrees turns a 1 m step by as
much: a few centimetres); at constant velocity over the step, the motion to a camera that fired ``dt`` from the
sweep is the step's screw scaled by ``-dt / (t_s - t_p)``. A frame with no sweep before it (a log's first, or the
first after a gap) is registered forward to the next sweep instead, when the next frame holds it
(:func:`link_sweeps`, which also links the frames of a folder or of the frames API, whose reader gives none): the
same constant velocity, the step's sign reversed.

Frames whose cameras all fire within ``AT_SWEEP_NS`` of the sweep need none. A registration that does not converge,
or moves more than a vehicle can (``_MAX_SPEED_MPS``, ``_MAX_YAW_RATE``), gives no motion for that frame. Which
source was used is counted per frame and reported in the result's warnings.

A sweep with per-point times (``LidarSweep.time_ns``, a rolling sweep) is deskewed too (:func:`deskew`): each point
is moved from its own instant to the sweep's stamp, ``p_lidar(t_s) = lidar_T_base · base(t_s)_T_base(t_p) ·
base_T_lidar · p(t_p)``, through the prior extrinsic, at constant velocity over the sweep, with the rig's motion over
the sweep (``frame.meta["sweep_motion"]``, :mod:`calibbev.data.ego_motion`) from the log's odometry, else from the
same registration (the step to the previous sweep). The per-camera motion then takes the points from ``t_s`` to each
camera. The registration itself runs on the sweeps as measured (both skewed alike at a steady speed, so the step
between them is nearly unbiased; docs/RESULTS.md, "Ego-motion and surround timing").
"""

from __future__ import annotations

import dataclasses
import itertools
from collections import Counter
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from calibbev.data.ego_motion import (
    LIDAR_MOTION_KEY,
    META_KEY,
    MOTION_SOURCE_KEY,
    NEXT_SWEEP_KEY,
    PREVIOUS_SWEEP_KEY,
    READOUT_MOTION_KEY,
    SWEEP_MOTION_KEY,
    LazySweep,
    motion_of,
    readout_motion_of,
    readout_span_ns,
    sweep_motion_entry,
    sweep_motion_of,
)
from calibbev.data.frame import Frame, LidarSweep
from calibbev.edge_align import LidarEdges
from calibbev.errors import BadInputError, CalibBEVError, ShapeError
from calibbev.geometry import axis_angle_to_matrix, matrix_to_axis_angle, se3_inverse
from calibbev.rig import Rig, RollingShutter

REGISTRATION_KEY = "registration"  # Frame.meta: the reference LiDAR's sweep registered to its previous one
# Frame.meta: the frame's cameras all fire at the sweep and it was registered for its velocity alone (fill_motion's
# ``velocity``); the velocity serves the camera-delay checks only (velocity_registration)
VELOCITY_ONLY_KEY = "velocity_registered"
AT_SWEEP_NS = 2_000_000  # cameras this close to the sweep need no motion
_MAX_SPEED_MPS = 60.0
_MAX_YAW_RATE = 2.0  # rad/s
_VOXEL_M = 0.3  # GICP downsampling
_AMBIGUITY_START_M = 0.5  # register_sweeps: the two extra starts along the least constrained direction ...
_AMBIGUITY_TOL_M = 0.05  # ... must end this close to the first solution
_LINK_MAX_GAP_NS = 300_000_000  # link_sweeps: frames farther apart than this are not registered to each other
# a camera's odometry motion gives the rig's velocity for a rolling shutter's readout when it spans at least this
# long (a shorter one scales the odometry's noise up to the readout)
_VELOCITY_MIN_NS = 10_000_000


def register_sweeps(previous: np.ndarray, current: np.ndarray) -> tuple[np.ndarray | None, str]:
    """``(prev_T_cur (4x4), "ok")`` aligning ``current (P, >=3)`` onto ``previous (Q, >=3)`` by GICP, or ``(None,
    reason)``: ``registration_failed`` when it does not converge, ``registration_degenerate`` when the scene does
    not pin the translation down (a tunnel, a corridor of walls, an open road).

    The degeneracy test starts GICP again from the solution moved ±``_AMBIGUITY_START_M`` along the direction its
    Hessian constrains least (translation, the rotation marginalised out) and calls the solution ambiguous when
    either start ends more than ``_AMBIGUITY_TOL_M`` away. The Hessian alone cannot tell: on a simulated street of
    uniform walls GICP stops 0.6 m short of the true 0.7-1 m step with a curvature as high as on a good street, but
    its two extra starts end 1.2-1.3 m apart; on good streets and the KITTI raw sequence they end within 2 mm
    (docs/RESULTS.md, "Ego-motion and surround timing")."""
    import small_gicp

    a = np.ascontiguousarray(previous[:, :3], np.float64)
    b = np.ascontiguousarray(current[:, :3], np.float64)
    if len(a) < 100 or len(b) < 100:
        return None, "registration_failed"
    # (downsampled and with their covariances once, for the three starts)
    ta, tree = small_gicp.preprocess_points(a, downsampling_resolution=_VOXEL_M, num_threads=2)
    tb, _ = small_gicp.preprocess_points(b, downsampling_resolution=_VOXEL_M, num_threads=2)
    r = small_gicp.align(ta, tb, tree, registration_type="GICP", num_threads=2)
    if not r.converged:
        return None, "registration_failed"
    T = np.asarray(r.T_target_source, np.float64)
    H = np.asarray(r.H, np.float64)  # 6x6, rotation then translation
    try:
        S = H[3:, 3:] - H[3:, :3] @ np.linalg.solve(H[:3, :3], H[:3, 3:])
    except np.linalg.LinAlgError:
        return None, "registration_degenerate"
    weakest = np.linalg.eigh(S)[1][:, 0]
    for sign in (-1.0, 1.0):
        start = T.copy()
        start[:3, 3] += sign * _AMBIGUITY_START_M * weakest
        again = small_gicp.align(ta, tb, tree, init_T_target_source=start, registration_type="GICP", num_threads=2)
        if not again.converged or \
                np.linalg.norm(np.asarray(again.T_target_source)[:3, 3] - T[:3, 3]) > _AMBIGUITY_TOL_M:
            return None, "registration_degenerate"
    return T, "ok"


def scaled_motion(step: np.ndarray, fraction: float | np.ndarray, rotvec: np.ndarray | None = None) -> np.ndarray:
    """The screw ``step`` (4x4) scaled by ``fraction`` (rotation angle and translation scaled together: constant
    velocity; exact for straight driving, first order in the yaw over the step otherwise): ``(4, 4)`` for a number,
    ``(..., 4, 4)`` for an array of fractions. ``rotvec``: the step's rotation vector, when already known."""
    w = np.asarray(matrix_to_axis_angle(np.asarray(step, np.float64)[:3, :3]) if rotvec is None else rotvec,
                   np.float64)
    f = np.asarray(fraction, np.float64)
    out = np.zeros((*f.shape, 4, 4))
    out[..., 3, 3] = 1.0
    if f.ndim:  # every rotation about one axis: Rodrigues in numpy (thousands per call: a rolling shutter's samples)
        theta = float(np.linalg.norm(w))
        if theta < 1e-12:
            out[..., :3, :3] = np.eye(3)
        else:
            k = w / theta
            K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            a = f * theta
            out[..., :3, :3] = np.eye(3) + np.sin(a)[..., None, None] * K + (1.0 - np.cos(a))[..., None, None] * (K @ K)
    else:
        out[..., :3, :3] = axis_angle_to_matrix(float(f) * w)
    out[..., :3, 3] = f[..., None] * step[:3, 3]
    return out


def deskew(points: np.ndarray, time_ns: np.ndarray, base_T_lidar: np.ndarray, step: np.ndarray, step_dt_ns: int
           ) -> np.ndarray:
    """A sweep's points ``(P, >=3)`` (LiDAR frame, each at its instant ``t_s + time_ns (P,)``) moved to the stamp
    ``t_s``: ``lidar_T_base · base(t_s)_T_base(t_p) · base_T_lidar · p``, with ``base(t_s + dt)_T_base(t_s) =
    scaled_motion(step, dt / step_dt_ns)`` (``step`` = base(t_s + step_dt_ns)_T_base(t_s): constant velocity).
    Returns the same shape and dtype, extra columns (intensity) unchanged."""
    if len(points) != len(time_ns):
        raise ShapeError(f"deskew: {len(points)} points and {len(time_ns)} times")
    if step_dt_ns == 0:
        raise BadInputError("deskew: the step's time (step_dt_ns) is 0")
    L = np.asarray(base_T_lidar, np.float64)
    p_b = points[:, :3].astype(np.float64) @ L[:3, :3].T + L[:3, 3]  # base(t_p)
    M = scaled_motion(step, np.asarray(time_ns, np.float64) / float(step_dt_ns))  # P, 4, 4: base(t_p)_T_base(t_s)
    # base(t_s)_T_base(t_p) = inverse(M): R_Mᵀ (p - t_M)
    q = np.einsum("nji,nj->ni", M[:, :3, :3], p_b - M[:, :3, 3])
    out = points.copy()
    out[:, :3] = ((q - L[:3, 3]) @ L[:3, :3]).astype(points.dtype)  # lidar_T_base
    return out


_deskew = deskew  # for functions whose ``deskew`` argument is the switch


def _times_span(frame: Frame, lid: str) -> np.ndarray | None:
    """The sweep's per-point times when they spread over more than ``AT_SWEEP_NS`` (a sweep worth deskewing)."""
    c = frame.clouds.get(lid)
    t = None if c is None else c.time_ns
    if t is None or not t.size or int(t.max()) - int(t.min()) <= AT_SWEEP_NS:
        return None
    return t


class _Registration:
    """The rig's step to the previous sweep, ``base(t_p)_T_base(t_s)`` by GICP through the prior extrinsic of the
    LiDAR that sweep is from (the frame's reference LiDAR): ``(step, t_p - t_s)`` or the reason there is none. The
    GICP itself runs once per frame (:func:`_registered`). The step is the rig's: at constant velocity it moves any
    LiDAR's points and any camera, whichever LiDAR is being calibrated."""

    def __init__(self, frame: Frame, lid: str, base_T: Callable[[str], np.ndarray]) -> None:
        self.frame, self.lid, self.base_T = frame, lid, base_T
        self._out: tuple[np.ndarray, int] | str | None = None

    def get(self) -> tuple[np.ndarray, int] | str:
        if self._out is None:
            self._out = self._run()
        return self._out

    def _run(self) -> tuple[np.ndarray, int] | str:
        frame = self.frame
        meta = frame.meta or {}
        # the sweep before, else (linked by the engine) the one after: either gives the step at constant velocity
        forward = PREVIOUS_SWEEP_KEY not in meta
        prev = meta.get(NEXT_SWEEP_KEY) if forward else meta[PREVIOUS_SWEEP_KEY]
        # the sweep is the reference LiDAR's; a reader that does not say which LiDAR is taken to mean this one
        ref = getattr(prev, "lidar_id", None) or self.lid
        if prev is None or ref not in frame.clouds:
            return "no_previous_sweep"
        span = frame.clouds[ref].stamp_ns - prev.stamp_ns  # > 0 for the sweep before, < 0 for the one after
        if span == 0 or (span < 0) != forward:
            return "no_previous_sweep"
        try:
            base_T_ref = self.base_T(ref)
        except CalibBEVError:  # the rig does not have the reader's reference LiDAR
            return "no_previous_sweep"
        lp_T_lc, why = _registered(frame, ref, prev)
        if lp_T_lc is None:
            return why
        step = base_T_ref @ lp_T_lc @ se3_inverse(base_T_ref)  # base(t_p)_T_base(t_ref)
        return step, -span


def _registered(frame: Frame, ref: str, prev: LazySweep | LidarSweep) -> tuple[np.ndarray | None, str]:
    """``(lidar(t_p)_T_lidar(t_s), "ok")`` of the reference LiDAR ``ref``, its sweep registered to the previous one
    once per frame, or ``(None, why)`` (:func:`register_sweeps`): the result (or why there is none) is kept in
    ``meta["registration"]``, so that every LiDAR of the rig, every stage and every later call reuse it. It does not
    depend on any extrinsic (the prior enters only when it is turned into the rig's step), so a kept one is valid
    for any prior."""
    kept = frame.meta.get(REGISTRATION_KEY)
    if kept is not None and kept.get("lidar") == ref and kept.get("previous_ns") == int(prev.stamp_ns):
        if kept.get("lidar_T") is None:
            return None, str(kept.get("failure", "registration_failed"))
        return np.asarray(kept["lidar_T"], np.float64), "ok"
    lp_T_lc, why = register_sweeps(prev.points, frame.clouds[ref].points)
    dt_s = abs(int(frame.clouds[ref].stamp_ns) - int(prev.stamp_ns)) * 1e-9
    # more than a vehicle can move: refused. (Checked in the LiDAR's frame: the angle is the rig's, and the step's
    # length differs from the rig's by the turn times the LiDAR's lever arm, centimetres against the 6 m per 100 ms
    # of the limit.)
    if lp_T_lc is not None and (np.linalg.norm(lp_T_lc[:3, 3]) > _MAX_SPEED_MPS * dt_s or
                                np.linalg.norm(matrix_to_axis_angle(lp_T_lc[:3, :3])) > _MAX_YAW_RATE * dt_s):
        lp_T_lc, why = None, "registration_failed"
    frame.meta[REGISTRATION_KEY] = {"lidar": ref, "previous_ns": int(prev.stamp_ns),
                                    "lidar_T": None if lp_T_lc is None else lp_T_lc.tolist()}
    if lp_T_lc is None:
        frame.meta[REGISTRATION_KEY]["failure"] = why
    return lp_T_lc, why


def registration_refused(frame: Frame) -> bool:
    """Whether the frame's sweep was registered to the previous one and the registration refused (it did not
    converge, it moves more than a vehicle can, or the scene does not pin the motion down: :func:`register_sweeps`)."""
    kept = (frame.meta or {}).get(REGISTRATION_KEY)
    return kept is not None and kept.get("lidar_T") is None


def own_registration(frame: Frame, lid: str) -> tuple[np.ndarray, int] | None:
    """``(lidar(t_p)_T_lidar(t_l), t_p - t_l)``: the step of LiDAR ``lid`` to its previous sweep, when the frame's
    motion (the cameras', or the motion over the sweep) was derived from registering ``lid``'s own sweeps; None
    otherwise (odometry, no motion, or another LiDAR's registration).

    The motion is then known in the LiDAR's own frame, free of any extrinsic: at constant velocity, camera ``c`` sees
    the sweep's points moved by ``lidar(t_c)_T_lidar(t_l) = scaled_motion(step, (t_c - t_l) / d)`` *before* the
    LiDAR's pose, ``c_T_base · base_T_lidar · lidar(t_c)_T_lidar(t_l) · p``, exact for any ``base_T_lidar``; the rig's
    motion the registration gives in ``meta`` goes through the prior (``base_T_lidar · step · lidar_T_base``), which
    5° off turns a 1 m step by 9 cm."""
    meta = frame.meta or {}
    sweep = sweep_motion_of(meta, lid)
    derived = meta.get(MOTION_SOURCE_KEY) == "registration" or (sweep is not None and sweep[2] == "registration")
    return _kept_step(frame, lid) if derived else None


def velocity_registration(frame: Frame, lid: str) -> tuple[np.ndarray, int] | None:
    """``(lidar(t_p)_T_lidar(t_l), t_p - t_l)``, as :func:`own_registration` gives it, for a frame whose cameras all
    fire at the sweep and that :func:`fill_motion` registered for its velocity alone (``velocity``); None otherwise.
    It serves the camera-delay checks only: the engine computes no camera motion for such a frame, and profiles a
    delay common to its cameras only when a camera's stamps were found off or the stamps are explicitly "checked"."""
    return _kept_step(frame, lid) if (frame.meta or {}).get(VELOCITY_ONLY_KEY) else None


def _kept_step(frame: Frame, lid: str) -> tuple[np.ndarray, int] | None:
    """The step of ``lid``'s sweep to the one it was registered to, kept in ``meta["registration"]``, or None."""
    kept = (frame.meta or {}).get(REGISTRATION_KEY)
    if kept is None or kept.get("lidar") != lid or kept.get("lidar_T") is None or lid not in frame.clouds:
        return None
    span = int(frame.clouds[lid].stamp_ns) - int(kept["previous_ns"])  # (< 0: registered to the next sweep)
    if span == 0:
        return None
    return np.asarray(kept["lidar_T"], np.float64), -span


def link_sweeps(frames: Sequence[Frame], lid: str) -> int:
    """Give frames that have no previous sweep a neighbouring sweep to register to, from ``frames`` (time order):

    * frames from a reader that links them (an MCAP log: ``meta["previous_sweep"]`` where the sweep before is at most
      1.5 periods earlier): a frame without one (a log's first, the first after a gap) gets the next frame's sweep as
      ``meta["next_sweep"]`` when the reader gave that frame this one's sweep as its previous, so the two are
      consecutive sweeps of the reference LiDAR;
    * frames no reader linked (a frame folder, the frames API, frames in memory): each gets the previous frame's sweep
      of ``lid`` (the first frame, the next one's) when the two are at most 1.5 times the list's median spacing apart,
      and at most ``_LINK_MAX_GAP_NS``: consecutive sweeps of a drive sent whole, not frames picked far apart.

    Its motion is then registered (forward, to a next sweep: the same constant velocity, the step's sign reversed).
    Returns how many frames were linked."""
    if any(PREVIOUS_SWEEP_KEY in (f.meta or {}) for f in frames):
        return _link_next_to_reader_linked(frames)
    stamps = [int(f.clouds[lid].stamp_ns) if lid in f.clouds else None for f in frames]
    gaps = [b - a for a, b in itertools.pairwise(stamps) if a is not None and b is not None and b > a]
    if not gaps:
        return 0
    limit = min(1.5 * float(np.median(gaps)), _LINK_MAX_GAP_NS)
    n = 0
    for i, f in enumerate(frames):
        t = stamps[i]
        if f.meta is None or t is None or NEXT_SWEEP_KEY in f.meta:
            continue
        before = i - 1 if i > 0 and stamps[i - 1] is not None and 0 < t - stamps[i - 1] <= limit else None
        after = i + 1 if i + 1 < len(frames) and stamps[i + 1] is not None and 0 < stamps[i + 1] - t <= limit \
            else None
        k = before if before is not None else after
        if k is None:
            continue
        c = frames[k].clouds[lid]
        f.meta[PREVIOUS_SWEEP_KEY if k == before else NEXT_SWEEP_KEY] = \
            LazySweep(c.stamp_ns, lambda c=c: c.points, lidar_id=lid)
        n += 1
    return n


def _link_next_to_reader_linked(frames: Sequence[Frame]) -> int:
    n = 0
    for a, b in itertools.pairwise(frames):
        if a.meta is None or PREVIOUS_SWEEP_KEY in a.meta:
            continue
        after = (b.meta or {}).get(PREVIOUS_SWEEP_KEY)
        ref = getattr(after, "lidar_id", None)
        if after is None or ref is None or ref not in a.clouds or ref not in b.clouds:
            continue
        if int(after.stamp_ns) != int(a.clouds[ref].stamp_ns):
            continue
        nxt = b.clouds[ref]
        a.meta[NEXT_SWEEP_KEY] = LazySweep(nxt.stamp_ns, lambda c=nxt: c.points, lidar_id=ref)
        n += 1
    return n


def _lidar_stamp(frame: Frame, lid: str) -> int:
    c = frame.clouds.get(lid)
    return int(c.stamp_ns) if c is not None else int(frame.timestamp_ns)


def _camera_motion(frame: Frame, lid: str, reg: _Registration | None) -> tuple[dict[str, np.ndarray], str]:
    """``({camera: base(t_c)_T_base(t_s)}, source)``: the motion from the frame's sweep instant ``t_s``; the motion
    from LiDAR ``lid``'s sweep adds ``meta["lidar_motion"][lid]`` (:func:`calibbev.data.ego_motion.motion_of`)."""
    t_l = _lidar_stamp(frame, lid)
    if all(abs(im.stamp_ns - t_l) <= AT_SWEEP_NS for im in frame.images.values()):
        return {}, "at_sweep"
    # the reader's odometry; motion an earlier registration put in meta went through that call's prior: derived again
    if (frame.meta or {}).get(MOTION_SOURCE_KEY) == "registration":
        given = {}
    else:
        given = {c: m for c in frame.images if (m := motion_of(frame.meta, c)) is not None}
    if given:
        return given, str((frame.meta or {}).get(MOTION_SOURCE_KEY, "odometry"))
    if reg is None:
        return {}, "no_odometry"
    got = reg.get()
    if isinstance(got, str):
        return {}, got
    step, d = got
    # base(t_s + dt)_T_base(t_s): for dt = -span it is the step itself
    return {c: scaled_motion(step, (im.stamp_ns - frame.timestamp_ns) / d) for c, im in frame.images.items()}, \
        "registration"


def _lidar_motion(frame: Frame, step: np.ndarray, d: int) -> dict[str, list]:
    """``{lidar: base(t_l)_T_base(t_s)}`` at constant velocity for the LiDARs stamped away from the frame."""
    return {lid: scaled_motion(step, (c.stamp_ns - frame.timestamp_ns) / d).tolist()
            for lid, c in frame.clouds.items() if abs(c.stamp_ns - frame.timestamp_ns) > AT_SWEEP_NS}


def frame_motion(frame: Frame, lid: str, base_T_lidar: np.ndarray, register: bool = True,
                 base_T: Callable[[str], np.ndarray] | None = None) -> tuple[dict[str, np.ndarray], str]:
    """``({camera: base(t_c)_T_base(t_l)}, source)`` for one frame: each camera's motion from the sweep of ``lid``;
    source is ``odometry``, ``registration``, ``at_sweep`` (no camera far from the sweep), ``no_odometry`` (and
    ``register`` false), ``no_previous_sweep``, ``registration_failed`` or ``registration_degenerate``. ``base_T``
    gives the other LiDARs' prior extrinsics (the registration uses the reference LiDAR's sweeps); None: this LiDAR
    is the reference."""
    reg = _Registration(frame, lid, _base_T(lid, base_T_lidar, base_T)) if register else None
    motion, source = _camera_motion(frame, lid, reg)
    if not motion:
        return motion, source
    if source != "registration":  # the frame's own motion, from this LiDAR's sweep (motion_of composes it)
        return {c: m for c in motion if (m := motion_of(frame.meta, c, lid)) is not None}, source
    step, d = reg.get()  # type: ignore[union-attr, misc]
    lm = _lidar_motion(frame, step, d).get(lid)
    if lm is not None:
        off = se3_inverse(np.asarray(lm, np.float64))
        motion = {c: m @ off for c, m in motion.items()}
    return motion, source


def _base_T(lid: str, base_T_lidar: np.ndarray, base_T: Callable[[str], np.ndarray] | None
            ) -> Callable[[str], np.ndarray]:
    def get(sid: str) -> np.ndarray:
        if sid == lid:
            return base_T_lidar
        if base_T is None:
            raise CalibBEVError(f"no prior extrinsic for {sid!r}")
        return base_T(sid)
    return get


def _forget_registered_motion(frame: Frame) -> None:
    """Drop the motion an earlier :func:`fill_motion` derived from a registration: it went through that call's
    prior (and mode). It is derived again from the kept registration (``meta["registration"]``: no second GICP);
    the reader's odometry stays."""
    meta = frame.meta
    meta.pop(VELOCITY_ONLY_KEY, None)
    if meta.get(MOTION_SOURCE_KEY) == "registration":
        for key in (META_KEY, LIDAR_MOTION_KEY, MOTION_SOURCE_KEY):
            meta.pop(key, None)
    for key in (SWEEP_MOTION_KEY, READOUT_MOTION_KEY):
        entries = meta.get(key)
        if entries:
            for k in [k for k, v in entries.items() if v.get("source") == "registration"]:
                del entries[k]


def frame_velocity(frame: Frame, lid: str, reg: _Registration | None = None) -> tuple[np.ndarray, int, str] | None:
    """The rig's motion over some span of the frame, ``(base(t + d)_T_base(t), d, source)``, taken as its velocity
    (constant over a frame): the odometry's motion over the sweep, else the motion to the camera farthest from the
    sweep (at least ``_VELOCITY_MIN_NS`` away; odometry, or a registration's constant-velocity share), else the
    registered step (``reg``, run if needed), else a rolling shutter's readout motion; None when none is known."""
    meta = frame.meta or {}
    sweep = sweep_motion_of(meta, lid)
    if sweep is not None and sweep[2] != "registration":
        return sweep
    t_l = _lidar_stamp(frame, lid)
    far = sorted(((abs(im.stamp_ns - t_l), c) for c, im in frame.images.items()), reverse=True)
    for dt, c in far:
        if dt < _VELOCITY_MIN_NS:
            break
        if (m := motion_of(meta, c, lid)) is not None:
            return m, int(frame.images[c].stamp_ns) - t_l, str(meta.get(MOTION_SOURCE_KEY, "odometry"))
    if reg is not None and not isinstance(got := reg.get(), str):
        return got[0], got[1], "registration"
    return next((r for c in frame.images if (r := readout_motion_of(meta, c)) is not None), None)


def _fill_readout(frame: Frame, lid: str, shutters: Mapping[str, RollingShutter], reg: _Registration | None,
                  used: Counter) -> None:
    """Put the rig's motion over each rolling-shutter camera's readout in ``meta["readout_motion"]`` where the
    reader gave none (:func:`frame_velocity`), counting each camera's source as ``readout_<source>``."""
    for cam, shutter in shutters.items():
        if cam not in frame.images:
            continue
        given = readout_motion_of(frame.meta, cam)
        if given is not None:
            used[f"readout_{given[2]}"] += 1
            continue
        vel = frame_velocity(frame, lid, reg)
        if vel is None:
            used["readout_none"] += 1
            continue
        step, d, source = vel
        span = readout_span_ns(shutter)
        frame.meta.setdefault(READOUT_MOTION_KEY, {})[cam] = sweep_motion_entry(scaled_motion(step, span / d), span,
                                                                                source)
        used[f"readout_{source}"] += 1


def fill_motion(frames: Sequence[Frame], lid: str, base_T_lidar: np.ndarray, mode: str = "auto",
                deskew: bool = True, base_T: Callable[[str], np.ndarray] | None = None,
                shutters: Mapping[str, RollingShutter] | None = None, velocity: bool = False) -> Counter:
    """Put each frame's motion in its ``meta``: where the log had no odometry and ``mode`` is ``auto``, the
    registered step gives ``meta["base_motion"]`` per camera (and ``meta["lidar_motion"]`` for the LiDARs stamped
    away from the frame, ``meta["motion_source"] = "registration"``), so one registration serves every LiDAR of the
    rig; with ``deskew``, the rig's motion over the sweep of ``lid`` when it has per-point times goes to
    ``meta["sweep_motion"]`` (from the odometry the reader put there, else from the same registration). ``base_T``
    gives the other LiDARs' prior extrinsics (the registration runs on the reference LiDAR's sweeps). ``shutters``
    names the rolling-shutter cameras (camera id -> its readout, :meth:`calibbev.rig.Rig.rolling_shutters`): each
    gets the rig's motion over its readout in ``meta["readout_motion"]`` (registered even for frames whose cameras
    all fire at the sweep). With ``velocity``, a frame whose cameras all fire at the sweep and whose velocity nothing
    else gives (:func:`frame_velocity`) is registered too, for the velocity alone (``meta["velocity_registered"]``,
    no camera motion; :func:`velocity_registration`): the per-camera delay check tests each camera's stamps against
    the others' with the rig's motion (and the common delay profile does, with the stamps explicitly "checked"), and
    images stamped with the sweep's time are worth testing (a camera whose trigger broke, a driver or a
    synchroniser that restamps images with the LiDAR's time).

    Returns how many frames got the cameras' motion from which source (``off``: none counted), ``deskewed`` /
    ``not_deskewed``: the frames whose sweep has per-point times with / without the motion over it, and
    ``readout_<source>`` / ``readout_none``: the rolling-shutter camera images with / without the readout's
    motion, and ``velocity_<source>``: the frames registered for their velocity alone (``velocity_registration``)
    or why that failed."""
    used: Counter = Counter()
    if mode == "off":
        return used
    for f in frames:
        _forget_registered_motion(f)
        reg = _Registration(f, lid, _base_T(lid, base_T_lidar, base_T)) if mode == "auto" else None
        motion, source = _camera_motion(f, lid, reg)
        used[source] += 1
        if motion and source == "registration":
            step, d = reg.get()  # type: ignore[union-attr, misc]
            f.meta[META_KEY] = {c: m.tolist() for c, m in motion.items()}
            f.meta[MOTION_SOURCE_KEY] = "registration"
            if lm := _lidar_motion(f, step, d):
                f.meta[LIDAR_MOTION_KEY] = lm
        elif velocity and source == "at_sweep" and reg is not None and frame_velocity(f, lid) is None:
            got = reg.get()
            if not isinstance(got, str):  # the velocity from the registration (velocity_registration), no motion
                f.meta[VELOCITY_ONLY_KEY] = True
            used[f"velocity_{'registration' if not isinstance(got, str) else got}"] += 1
        if shutters:
            _fill_readout(f, lid, shutters, reg, used)
        if not deskew or _times_span(f, lid) is None:
            continue
        if sweep_motion_of(f.meta, lid) is None and reg is not None and not isinstance(got := reg.get(), str):
            f.meta.setdefault(SWEEP_MOTION_KEY, {})[lid] = sweep_motion_entry(got[0], got[1], "registration")
        used["deskewed" if sweep_motion_of(f.meta, lid) is not None else "not_deskewed"] += 1
    return used


def deskewed_sweep(frame: Frame, lid: str, base_T_lidar: np.ndarray, over: tuple[np.ndarray, int] | None = None
                   ) -> LidarSweep | None:
    """The frame's sweep of ``lid`` moved to its stamp (:func:`deskew`), when it has per-point times and the frame
    the rig's motion over it (``meta["sweep_motion"]``; ``over``: this ``(step, d)`` instead, see
    :func:`timed_samples`); None otherwise. Records ``meta["deskewed"][lid]``: the points moved, the largest move (m)
    and the motion's source."""
    t = _times_span(frame, lid)
    got = sweep_motion_of(frame.meta, lid)
    if t is None or got is None:
        return None
    step, d, source = got if over is None else (*over, got[2])
    sweep = frame.clouds[lid]
    pts = deskew(sweep.points, t, base_T_lidar, step, d)
    shift = float(np.linalg.norm(pts[:, :3] - sweep.points[:, :3], axis=1).max()) if len(pts) else 0.0
    frame.meta.setdefault("deskewed", {})[lid] = {"points": len(pts), "max_shift_m": round(shift, 4),
                                                  "source": source}
    return LidarSweep(pts, sweep.stamp_ns, sweep.ring, np.zeros(len(pts), np.int64))


def timed_samples(frame: Frame, lid: str, samples: LidarEdges, base_T_lidar: np.ndarray,
                  over: tuple[np.ndarray, int] | None = None) -> LidarEdges:
    """``samples``, the edge samples of the frame's sweep of ``lid`` as the LiDAR measured it (a rolling sweep: each
    return in the LiDAR's frame at its own instant), each with that instant's motion, so that the edge solve moves
    it through the pose it solves for rather than through ``base_T_lidar`` (docs/RESULTS.md, "Rolling sweeps": a
    prior 5° off turns a 1 m deskew by 9 cm).

    The edges are found on the sweep as measured: neighbours of a ring are measured microseconds apart, so the local
    geometry an edge is found from is the one the LiDAR saw, and no extrinsic enters it. A sample's instant ``t_i``
    is that of its nearest return (a sample lies on a return's ray, between two neighbours of one ring). Returned:
    ``measured`` = the samples as given, ``motion`` = ``base(t_s)_T_base(t_i)`` per sample, and ``xyz`` the samples
    moved to the stamp through ``base_T_lidar`` (:func:`deskew`: what needs the sweep in one frame, the cameras'
    visibility and depth test, the overlays). ``samples`` unchanged when the sweep has no per-point times or the frame
    no motion over it.

    ``over``: the motion over the sweep ``(step, d)`` to use instead of the frame's, e.g. the LiDAR's own
    (:func:`own_registration`) with ``base_T_lidar = I``: every frame is then the LiDAR's, and ``xyz`` is exact."""
    from scipy.spatial import cKDTree  # (a k-d tree over the sweep's returns: one query per sample)

    t = _times_span(frame, lid)
    got = sweep_motion_of(frame.meta, lid) if over is None else (*over, "")
    if t is None or got is None or not len(samples):
        return samples
    step, d, _ = got
    raw = frame.clouds[lid].points
    nearest = cKDTree(np.asarray(raw[:, :3], np.float64)).query(samples.xyz)[1]
    ti = t[nearest]
    M = scaled_motion(step, ti.astype(np.float64) / float(d))  # N, 4, 4: base(t_i)_T_base(t_s)
    motion = np.asarray(se3_inverse(M), np.float64)  # base(t_s)_T_base(t_i)
    xyz = deskew(samples.xyz, ti, base_T_lidar, step, d)
    return dataclasses.replace(samples, xyz=xyz, measured=samples.xyz, motion=motion)


def sweep_at_cameras(frame: Frame, lid: str, rig: Rig, deskew: bool = True, index: np.ndarray | None = None
                     ) -> np.ndarray | None:
    """The frame's sweep of ``lid`` as the network should see it: each point at the capture instant of the camera
    that sees it, so that one point cloud agrees with every image of a rig whose cameras fire at different times.

    A rolling sweep's points are first moved to its stamp (:func:`deskew`, with ``deskew`` and the motion over the
    sweep known). Each point then goes to its camera's instant, ``p_lidar(t_c) = lidar_T_base · base(t_c)_T_base(t_l)
    · base_T_lidar · p``, with the camera's motion from ``lid``'s sweep (``meta["base_motion"]``) and the rig's prior
    poses: the motion the edge stage gives each camera's view; the network fuses all cameras over one cloud, so each
    point takes its own camera's. A point's camera (of those with a known motion) is the one whose image it falls in
    (where the point is at that camera's instant), nearest the image centre where several see it; a point no camera
    sees goes with the camera facing it most nearly in bearing.

    Returns the points ``(n, 4)`` (rows ``index`` of the sweep, all of them when None; extra columns kept), or None
    when nothing moves (no per-point times to use and every camera at the sweep's instant, or no motion known)."""
    sweep = frame.clouds.get(lid)
    if sweep is None:
        return None
    idx = np.arange(len(sweep.points)) if index is None else np.asarray(index, np.int64)
    L = rig.base_T(lid)
    pts, moved = sweep.points[idx], False
    t = _times_span(frame, lid) if deskew else None
    if t is not None and (got := sweep_motion_of(frame.meta, lid)) is not None:
        pts, moved = _deskew(pts, t[idx], L, got[0], got[1]), True
    t_l = _lidar_stamp(frame, lid)
    if all(abs(im.stamp_ns - t_l) <= AT_SWEEP_NS for im in frame.images.values()):
        return pts if moved else None  # every camera at the sweep's instant
    motions = {c: m for c in frame.images if c in rig.sensor_ids and (m := motion_of(frame.meta, c, lid)) is not None}
    if not motions or not len(pts):
        return pts if moved else None
    p_l = pts[:, :3].astype(np.float64)
    cams = sorted(motions)
    at_cam = np.empty((len(cams), len(pts), 3))  # each point at each camera's instant (LiDAR frame)
    score = np.empty((len(pts), len(cams)))  # [0, 1]: inside the image (0 at its centre); (1, 3]: outside it
    for k, c in enumerate(cams):
        M = se3_inverse(L) @ motions[c] @ L  # lidar(t_c)_T_lidar(t_l)
        at_cam[k] = p_l @ M[:3, :3].T + M[:3, 3]
        T = se3_inverse(rig.base_T(c)) @ L  # cam_T_lidar
        intr = rig.sensor(c).intrinsics
        assert intr is not None
        pc = at_cam[k] @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        zs = np.where(z > 0.1, z, 1.0)
        K = intr.K
        du = np.abs(pc[:, 0] / zs * K[0, 0] + K[0, 2] - intr.width / 2) / (intr.width / 2)
        dv = np.abs(pc[:, 1] / zs * K[1, 1] + K[1, 2] - intr.height / 2) / (intr.height / 2)
        centred = np.maximum(du, dv)
        # bearing against the optical axis in the camera's horizontal plane (x right, z forward)
        facing = pc[:, 2] / np.maximum(np.hypot(pc[:, 0], pc[:, 2]), 1e-9)
        score[:, k] = np.where((z > 0.1) & (centred <= 1.0), centred, 2.0 - facing)
    owner = np.argmin(score, axis=1)
    out = pts.copy()
    out[:, :3] = at_cam[owner, np.arange(len(pts))].astype(pts.dtype)
    return out


def describe(used: Counter) -> str | None:
    """A warning line for the result, or None when every frame was captured at its sweep (and no sweep has
    per-point times)."""
    def prefixed(prefix: str) -> dict[str, int]:  # the counts of one kind, by source
        return {k.removeprefix(prefix): n for k, n in used.items() if k.startswith(prefix)}

    readout, speed = prefixed("readout_"), prefixed("velocity_")
    cams = {k: n for k, n in used.items() if k not in ("deskewed", "not_deskewed")
            and not k.startswith(("readout_", "velocity_"))}
    sweeps = [f"{k.replace('_', ' ')} {used[k]}" for k in ("deskewed", "not_deskewed") if used.get(k)]
    if not used or (set(cams) <= {"at_sweep"} and not sweeps and not readout and not speed):
        return None
    parts = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in sorted(cams.items()))
    line = f"ego-motion of the edge frames (cameras off the sweep's instant): {parts}"
    if sweeps:
        line += "; rolling sweeps (per-point times) " + ", ".join(sweeps) + \
            (" (no motion over the sweep: its points stay at their own instants)" if used.get("not_deskewed") else "")
    if readout:
        line += "; rolling-shutter images: readout motion from " + \
            ", ".join(f"{k} {n}" for k, n in sorted(readout.items())) + \
            (" (none: their lines are taken as read at the image's stamp)" if readout.get("none") else "")
    if speed:
        line += "; velocity of the frames captured at the sweep (for the per-camera delay check): " + \
            ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in sorted(speed.items()))
    return line


__all__ = ["AT_SWEEP_NS", "REGISTRATION_KEY", "VELOCITY_ONLY_KEY", "describe", "deskew", "deskewed_sweep",
           "fill_motion", "frame_motion", "frame_velocity",
           "link_sweeps", "own_registration", "register_sweeps", "registration_refused", "scaled_motion",
           "sweep_at_cameras", "timed_samples", "velocity_registration"]
