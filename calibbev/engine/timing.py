"""The cameras' delay against their stamps, as far as a log tells it (docs/RESULTS.md, "Camera stamps that are late").

On a moving rig, every camera taken as captured ``δ`` later than its stamp sees the scene from ``v·δ`` farther along
the drive. An extrinsic moved along the drive mimics that exactly when the speed is constant, and not when it changes
between frames (a frame at 5 m/s moves by half what one at 10 m/s does) or the rig turns. So the delay is profiled:
for each delay of a grid the pose is refitted on the fine scales of the edge objective (warm-started from the
neighbouring delay's fit), and every delay whose fit is significantly worse than the best one's, over frames, is ruled
out (at the decision's ``alpha``). What is left is the log's range of plausible delays:

- 0 ruled out, and the fitted pose moves over the plausible delays by no more than the result's limits (the log
  pins the delay down): the stamps are off, and the best delay, refined, is the estimate
  (:func:`calibbev.engine.edges.edge_stage` solves again with it);
- 0 plausible and the fitted poses over the plausible delays within the result's limits: the timing does not matter;
- otherwise the translation along the drive cannot be told from a delay on this log, and how far it moves over the
  plausible delays (``reach``) says by how much; the engine then uses the plausible delay that keeps that
  translation at the prior's value (:func:`least_move_delay`).

The test is the decision's paired sign-flip over frames (:func:`calibbev.engine.evidence.compare`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from calibbev.aggregate import residuals
from calibbev.edge_align import AlignConfig, CoarseStage, EdgeProblem
from calibbev.engine.evidence import compare
from calibbev.rig import Rig

#: the delays profiled (s): images captured this long after their stamps (negative: before)
DELAY_GRID_S = (-0.08, -0.05, -0.03, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03, 0.05, 0.08)
#: the pose refitted at each delay: the last pyramid stage and the fine scales (the delays' poses differ by v·δ)
DELAY_FIT = AlignConfig(pyramid=(CoarseStage(reduce=2, tau_px=4.0),), taus_px=(3.0, 1.5), iterations=15)
#: a delay is ruled out when its fit's edge cost is at least this much higher (relative) than the best delay's
DELAY_MIN_GAIN = 0.005


def stamps_checked(setting: str, rig: Rig) -> bool:
    """Whether the camera stamps are checked against the log (``CalibrationOptions.camera_stamps``): "checked",
    or "auto" on a rig whose cameras do not all declare their stamps as exposure instants (``stamp_source``)."""
    if setting not in ("auto", "checked", "trusted"):
        raise ValueError(f"camera_stamps must be auto, checked or trusted, got {setting!r}")
    return setting == "checked" or (setting == "auto" and not rig.camera_stamps_at_exposure)


@dataclass
class DelayProfile:
    """The edge cost over camera delays, each with its refitted pose."""

    delays: list[float]  # s, ascending
    poses: list[np.ndarray]  # (4, 4) per delay, the fit
    costs: list[np.ndarray]  # (V,) per delay: mean robust cost per view, on one reference's samples
    counts: np.ndarray  # (V,) samples per view (at the zero delay's views)
    frame_of: np.ndarray  # (V,) frame per view
    p_values: list[float]  # per delay: one-sided sign-flip p over frames of "the best delay fits better" (1 at best)
    gains: list[float]  # per delay: the best delay's relative edge-cost gain over it (0 at best)
    alpha: float  # the level a delay is ruled out at
    speeds_mps: list[float]  # the frames' speeds (those with a velocity)

    @property
    def ruled_out(self) -> list[bool]:
        """Per delay: significantly worse than the best delay (at ``alpha``)."""
        return [p <= self.alpha and g >= DELAY_MIN_GAIN for p, g in zip(self.p_values, self.gains, strict=True)]

    @property
    def best(self) -> float:
        return self.delays[int(np.argmin(self.mean_costs))]

    @property
    def mean_costs(self) -> list[float]:
        return [_mean_cost(c, self.counts) for c in self.costs]

    @property
    def plausible(self) -> list[float]:
        return [d for d, out in zip(self.delays, self.ruled_out, strict=True) if not out]

    @property
    def stamps_off(self) -> bool:
        """Zero delay is ruled out: the images were not captured at their stamps."""
        return self.ruled_out[self.delays.index(0.0)]

    def pose_at(self, delay: float) -> np.ndarray:
        return self.poses[self.delays.index(delay)]

    def reach(self, about: float = 0.0) -> tuple[float, float]:
        """How far the fitted pose moves over the plausible delays from its fit at the delay ``about`` (a delay of
        the grid; zero: what the timing leaves undetermined if the stamps are right), ``(deg, m)``."""
        r, t = residuals(np.stack([self.pose_at(d) for d in self.plausible]), self.pose_at(about))
        return float(np.max(r)), float(np.max(t))

    def summary(self) -> str:
        lo, hi = min(self.plausible), max(self.plausible)
        span = f"{1e3 * lo:+.0f} to {1e3 * hi:+.0f} ms" if hi > lo else f"{1e3 * lo:+.0f} ms"
        speeds = f"; speeds {min(self.speeds_mps):.1f}-{max(self.speeds_mps):.1f} m/s" if self.speeds_mps else ""
        frames = len(set(self.frame_of.tolist()))
        return f"plausible camera delays {span} (best {1e3 * self.best:+.0f} ms, {frames} frames{speeds})"


def delay_profile(problem_at: Callable[[float], EdgeProblem | None], pose: np.ndarray, reference: np.ndarray,
                  frame_of: np.ndarray, tau: float, alpha: float, speeds_mps: Sequence[float] = (),
                  grid: Sequence[float] = DELAY_GRID_S, fit: AlignConfig | None = DELAY_FIT) -> DelayProfile | None:
    """The profile over ``grid`` (must hold 0): ``problem_at(δ)`` gives the views with every camera delayed by ``δ``
    (None: no views), ``pose`` (4, 4) the fit to start from (the decision's result), ``reference`` (K, 4, 4) the poses
    whose in-view samples are scored, ``frame_of`` (V,) the frame of each view. ``fit`` None: ``pose`` is scored at
    every delay as it is (one camera's delay against a pose the other cameras fix). None when some delay has no
    views or their number changes (the comparison needs the same views)."""
    delays = sorted(float(d) for d in grid)
    if 0.0 not in delays:
        raise ValueError(f"the delay grid must hold 0, got {delays}")
    fits: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for d in sorted(delays, key=abs):  # outward from 0, each from its inner neighbour's fit
        problem = problem_at(d)
        if problem is None:
            return None
        inner = [k for k in fits if abs(k) < abs(d) and (k == 0.0 or math.copysign(1.0, k) == math.copysign(1.0, d))]
        start = fits[max(inner, key=abs)][0] if inner else pose
        at = pose if fit is None else problem.solve(start, fit).a_T_lidar
        c, n = problem.view_costs(at, reference, tau)
        if fits and len(c) != len(next(iter(fits.values()))[1]):
            return None
        fits[d] = (at, c, n)
    counts = fits[0.0][2]
    best = delays[int(np.argmin([_mean_cost(fits[d][1], counts) for d in delays]))]
    tests = [compare(fits[d][1], fits[best][1], counts, frame_of) if d != best else None for d in delays]
    return DelayProfile(delays, [fits[d][0] for d in delays], [fits[d][1] for d in delays], counts,
                        np.asarray(frame_of), [1.0 if c is None else c.p_value for c in tests],
                        [0.0 if c is None else c.gain for c in tests], alpha, [float(s) for s in speeds_mps])


def held_out_delay_costs(profile: DelayProfile, fold: np.ndarray) -> np.ndarray:
    """Per view ``(V,)``: its cost at the delay of the profile's grid that fits the other folds' views best (the
    delay, one number, fitted without the views it is scored on, as the decision scores its candidates); ``fold``
    ``(V,)`` the fold of each view."""
    out = np.array(profile.costs[profile.delays.index(0.0)], np.float64)
    for k in np.unique(fold):
        train = fold != k
        if not train.any():
            continue
        j = int(np.argmin([_mean_cost(c[train], profile.counts[train]) for c in profile.costs]))
        out[~train] = profile.costs[j][~train]
    return out


def _mean_cost(costs: np.ndarray, counts: np.ndarray) -> float:
    """The sample-weighted mean of per-view costs ``(V,)`` with their sample counts ``(V,)``."""
    w = np.asarray(counts, np.float64)
    return float(np.sum(costs * w) / max(float(w.sum()), 1.0))


def refine_delay(profile: DelayProfile) -> float:
    """The best delay refined by a parabola through it and its grid neighbours (s); the grid's best at the grid's
    ends or where the three do not make a minimum."""
    k = profile.delays.index(profile.best)
    if k == 0 or k == len(profile.delays) - 1:
        return profile.best
    (x0, x1, x2), (y0, y1, y2) = profile.delays[k - 1:k + 2], profile.mean_costs[k - 1:k + 2]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    if a <= 0:
        return profile.best
    return float(np.clip(-b / (2 * a), x0, x2))


def drive_direction(directions: Sequence[np.ndarray], base_T_lidar: np.ndarray, frame: str
                    ) -> tuple[np.ndarray, int | None]:
    """The mean drive direction in the LiDAR's own axes, a unit (3,), and the LiDAR axis (0-2) it lies within 25°
    of (None: none). ``directions``: each frame's displacement over its velocity span (3,), either way along the
    drive, in the rig's base frame (``frame`` "base", turned into the LiDAR's by ``base_T_lidar``) or the LiDAR's
    own ("lidar")."""
    if not directions:
        raise ValueError("the drive direction needs at least one frame's displacement")
    signs = [np.sign(float(np.dot(v, directions[0]))) or 1.0 for v in directions]
    mean = np.sum([s * np.asarray(v, np.float64) for s, v in zip(signs, directions, strict=True)], axis=0)
    if frame == "base":
        mean = np.asarray(base_T_lidar, np.float64)[:3, :3].T @ mean
    norm = float(np.linalg.norm(mean))
    if norm <= 0:
        raise ValueError("the drive direction is undefined: the frames' displacements cancel or are zero")
    u = mean / norm
    a = int(np.argmax(np.abs(u)))
    return u, (a if abs(u[a]) >= math.cos(math.radians(25.0)) else None)


def least_move_delay(profile: DelayProfile, prior: np.ndarray, direction: np.ndarray) -> float:
    """The plausible delay at which the fitted pose's translation along ``direction`` (unit (3,), the LiDAR's own
    axes) equals the prior's: where the log cannot tell a delay from a translation along the drive, the one that
    moves the rig least along it. Linear between the grid's plausible delays (the fit moves by ``v·δ``); the
    plausible delay of the smallest move when no two of them bracket the prior's value."""
    inv = np.linalg.inv(np.asarray(prior, np.float64))
    delays = profile.plausible
    along = [float(direction @ (inv @ profile.pose_at(d))[:3, 3]) for d in delays]
    for (d0, a0), (d1, a1) in zip(zip(delays, along, strict=True), zip(delays[1:], along[1:], strict=True),
                                  strict=False):
        if a0 == 0.0:
            return d0
        if a0 * a1 < 0:
            return d0 + (d1 - d0) * a0 / (a0 - a1)
    return delays[int(np.argmin(np.abs(along)))]
