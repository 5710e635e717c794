"""Evidence: candidate poses scored by the image-alignment objective on frames held out from their fit, and the paired
test that decides whether one is better than the prior.

* **Objective.** The edge objective of :mod:`calibbev.edge_align` (Geman-McClure cost of LiDAR edge samples against
  image-edge distance maps) at a fixed scale, per view (one camera in one frame), over the samples in view at the
  prior (:meth:`EdgeProblem.view_costs`), so every candidate is scored on the same samples.
* **Held out.** Frames are split into ``folds`` interleaved groups. A candidate that was fitted to the objective (an
  edge-alignment solution) is refitted on the other groups, warm-started from its full solution, and scored on the
  held-out group; a candidate that was not fitted to it (the prior, the network's estimate) is scored as it is. Every
  view is thus scored by a pose that did not see it.
* **Paired test.** Per frame, the sample-weighted mean of (prior cost - candidate cost) over its views; the candidate
  is better when the mean over frames is positive with an exact one-sided sign-flip p-value (all 2^n sign patterns
  for n <= 16 frames, a seeded Monte-Carlo beyond) at or below ``alpha``, and the relative gain is at least
  ``min_gain``. Frames are the unit because the cameras of one frame share its motion, timing and scene. With n frames
  the smallest attainable p-value is 2^-n: five frames cannot reach 0.01 (docs/RESULTS.md, "Decision by evidence").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from calibbev.edge_align import AlignConfig, EdgeProblem
from calibbev.geometry import matrix_to_axis_angle, se3_inverse

# the held-out refit of an edge solution: warm-started from the full solution, the two finest scales
HOLDOUT_FIT = AlignConfig(taus_px=(3.0, 1.5), iterations=8)
HOLDOUT_FIT_CAMERA = AlignConfig(taus_px=(3.0, 1.5), iterations=8, rotation_only=True, focal=True)
EXACT_MAX_FRAMES = 16
MONTE_CARLO_DRAWS = 20_000


def sign_flip_p(d: np.ndarray, seed: int = 0) -> float:
    """One-sided p-value of ``mean(d) > 0`` under the null that each ``d_i`` is symmetric about 0 (exact for up to
    16 values, else 20,000 seeded random sign patterns). ``d (n,)``; an empty ``d`` gives 1."""
    d = np.asarray(d, np.float64)
    n = len(d)
    if n == 0:
        return 1.0
    # (row 0: every sign +, the observed mean; patterns of over 16 MB are drawn afresh rather than kept)
    small = n <= EXACT_MAX_FRAMES or MONTE_CARLO_DRAWS * n * 8 <= 16 << 20
    signs = _sign_patterns(n, seed) if small else _sign_patterns.__wrapped__(n, seed)
    means = signs @ d / n
    return float(np.mean(means >= means[0] - 1e-12))


@functools.lru_cache(maxsize=8)
def _sign_patterns(n: int, seed: int) -> np.ndarray:
    """The sign patterns of :func:`sign_flip_p` for ``n`` values ``(2^n or MONTE_CARLO_DRAWS, n)``, all + first;
    kept per ``n`` (a decision tests hundreds of candidates on the same frames; making the patterns cost more than
    the test) and read-only."""
    if n <= EXACT_MAX_FRAMES:
        signs = 1.0 - 2.0 * ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1)  # 2^n, n
    else:
        signs = np.random.default_rng(seed).choice((-1.0, 1.0), size=(MONTE_CARLO_DRAWS, n))
        signs[0] = 1.0
    signs.setflags(write=False)
    return signs


@dataclass
class Comparison:
    """``b`` against ``a`` on the same views: positive gains mean ``b`` is better (lower cost)."""

    gain: float  # relative: sum_v n_v (a_v - b_v) / sum_v n_v a_v
    p_value: float  # one-sided sign-flip p of "b is better", over frames
    frames: int  # frames with at least one scored view
    per_frame: np.ndarray  # frames, sample-weighted mean of a_v - b_v

    def better(self, alpha: float, min_gain: float) -> bool:
        return self.p_value <= alpha and self.gain >= min_gain


def compare(a: np.ndarray, b: np.ndarray, counts: np.ndarray, frame_of: np.ndarray) -> Comparison:
    """Paired comparison of per-view costs ``a (V,)`` and ``b (V,)`` weighted by ``counts (V,)``, grouped by the
    views' frames ``frame_of (V,)``."""
    w = counts.astype(np.float64)
    frames = [f for f in np.unique(frame_of) if w[frame_of == f].sum() > 0]
    per_frame = np.array([np.sum(w[frame_of == f] * (a - b)[frame_of == f]) / w[frame_of == f].sum()
                          for f in frames])
    total = float(np.sum(w * a))
    gain = float(np.sum(w * (a - b)) / total) if total > 0 else 0.0
    return Comparison(gain=gain, p_value=sign_flip_p(per_frame), frames=len(frames), per_frame=per_frame)


@dataclass
class Candidate:
    """A pose that might be the result, with its held-out per-view costs."""

    name: str  # "prior", "network", "edges from the network", "edges from the prior", ...
    pose: np.ndarray  # 4, 4 the pose the result would report (fitted on all frames)
    costs: np.ndarray  # V, held-out cost per view
    fold_poses: list[np.ndarray] = field(default_factory=list)  # the refits, one per fold (fitted candidates)
    rotation_only: bool = False  # solved for the rotation alone (the translation is the prior's)
    bound: ProfileBound | None = None  # profile bound (deg, m, and per axis), when computed
    fixed: tuple[int, ...] = ()  # ξ components kept at the prior's value (0-2 rotation, 3-5 translation axes)

    @property
    def kept(self) -> tuple[int, ...]:
        """The axes this candidate claims nothing about (the prior's values): its fixed axes, and the translation of a
        rotation-only solve."""
        return tuple(sorted(set(self.fixed) | ({3, 4, 5} if self.rotation_only else set())))

    @property
    def fitted(self) -> bool:
        return bool(self.fold_poses)


def folds_of(frame_of: np.ndarray, folds: int) -> np.ndarray:
    """Fold index per view: frames are dealt to ``folds`` groups in turn (interleaved, so each group spans the log)."""
    frames = np.unique(frame_of)
    rank = {f: i for i, f in enumerate(frames)}
    return np.array([rank[f] % folds for f in frame_of], np.int64)


def score_fixed(problem: EdgeProblem, name: str, pose: np.ndarray, reference: np.ndarray, tau: float) -> Candidate:
    """A candidate that was not fitted to the objective: scored as it is on every view."""
    return Candidate(name, pose, problem.view_costs(pose, reference, tau)[0])


def score_fitted(problem: EdgeProblem, name: str, pose: np.ndarray, reference: np.ndarray, tau: float,
                 fold: np.ndarray, cfg: AlignConfig = HOLDOUT_FIT, to_rig: np.ndarray | None = None,
                 rotation_only: bool = False, fixed: tuple[int, ...] = ()) -> Candidate:
    """A candidate fitted to the objective: per fold, refitted on the other folds (warm start at ``pose``) and
    scored on the fold's views (with the focal scale each refit found, when ``cfg`` solves for one). ``to_rig`` maps
    the problem's solved pose into the candidate's frame (a single camera's problem solves ``cam_T_lidar``; its
    candidate is ``rig_T_cam @ cam_T_lidar``)."""
    costs = np.ones(len(fold))
    refits = []
    for k in np.unique(fold):
        train = fold != k
        if not train.any():
            continue
        res = problem.solve(pose, cfg.replace(rotation_only=rotation_only or cfg.rotation_only, fixed=fixed),
                            use=train)
        fit = res.a_T_lidar
        held = problem.view_costs(fit, reference, tau, focal_scale=res.focal_scale)[0]  # 1 unless cfg.focal
        costs[~train] = held[~train]
        refits.append(fit if to_rig is None else to_rig @ fit)
    full = pose if to_rig is None else to_rig @ pose
    return Candidate(name, full, costs, refits, rotation_only=rotation_only, fixed=tuple(fixed))


def jackknife(pose: np.ndarray, refits: list[np.ndarray]) -> tuple[float, float]:
    """Delete-a-group jackknife standard error (rotation deg, translation m) of ``pose`` from its fold refits."""
    g = len(refits)
    if g < 3:
        return float("nan"), float("nan")
    dev = []
    for T in refits:
        rel = se3_inverse(pose) @ T
        dev.append(np.r_[np.degrees(matrix_to_axis_angle(rel[:3, :3])), T[:3, 3] - pose[:3, 3]])
    d = np.array(dev)
    var = (g - 1) / g * ((d - d.mean(0)) ** 2).sum(0)
    return float(np.sqrt(var[:3].sum())), float(np.sqrt(var[3:].sum()))


# steps tried along each rotation axis and each translation axis, factors of √2 apart: the bound is the first step
# found significantly worse, so a ladder overstates it by up to its factor (×2 before: a KITTI raw draw was declined
# for a 0.12 m bound against the 0.10 m limit)
PROFILE_ROT_DEG = tuple(round(0.05 * 2 ** (k / 2), 4) for k in range(15))  # 0.05° ... 6.4°
PROFILE_TRANS_M = tuple(round(0.005 * 2 ** (k / 2), 5) for k in range(15))  # 5 mm ... 0.64 m


@dataclass(frozen=True)
class ProfileBound:
    """:func:`profile_bound`'s answer: the bound (``rot_deg``, ``trans_m``: the root sum of squares over the axes)
    and each axis's reach (rotation about, translation along the LiDAR's own x, y, z; ``None`` for a rotation-only
    profile's translation)."""

    rot_deg: float
    trans_m: float
    rot_axes_deg: tuple[float | None, float | None, float | None] = (0.0, 0.0, 0.0)  # None: a kept axis
    trans_axes_m: tuple[float | None, float | None, float | None] | None = (0.0, 0.0, 0.0)

    def __iter__(self):  # (rot_deg, trans_m), as the bound is used
        return iter((self.rot_deg, self.trans_m))


def profile_bound(problem: EdgeProblem, pose: np.ndarray, costs: np.ndarray, reference: np.ndarray,
                  counts: np.ndarray, frame_of: np.ndarray, tau: float, alpha: float, min_gain: float,
                  translation: bool = True, fixed: tuple[int, ...] = ()) -> ProfileBound:
    """How far the pose can move before the held-out evidence says it got worse: along each rotation and translation
    axis of ``pose`` (the LiDAR's own axes: ``pose · exp(ξ)``), both ways, the smallest tried step at which ``pose``
    (per-view held-out ``costs``) is significantly better than the moved pose; per axis the larger of the two
    directions, and over the three axes their root sum of squares (a sphere holding the box). A direction in which no
    tried step is worse counts twice the largest step (the objective is flat there). ``translation=False`` profiles
    the rotation only (a rotation-only candidate claims nothing about the translation: its translation bound is
    returned as 0, its axes as None); the ``fixed`` axes (kept at the prior's value) are not profiled either (None
    in the axes, left out of the bound)."""
    from calibbev.edge_align import _exp  # the solver's own exponential map (numpy Rodrigues)

    out = [0.0, 0.0]
    axes: list[tuple | None] = [(0.0, 0.0, 0.0), None]
    for steps, offset in ((PROFILE_ROT_DEG, 0), (PROFILE_TRANS_M, 3))[: 2 if translation else 1]:
        per_axis: list[float | None] = []
        for axis in range(3):
            if offset + axis in fixed:
                per_axis.append(None)
                continue
            reach = []
            for sign in (-1.0, 1.0):
                found = 2 * steps[-1]
                for step in steps:
                    xi = np.zeros(6)
                    xi[offset + axis] = sign * (np.radians(step) if offset == 0 else step)
                    moved = problem.view_costs(pose @ _exp(xi), reference, tau)[0]
                    if compare(moved, costs, counts, frame_of).better(alpha, min_gain):
                        found = step
                        break
                reach.append(found)
            per_axis.append(max(reach))
        out[offset // 3] = float(np.sqrt(np.sum(np.square([r for r in per_axis if r is not None]))))
        axes[offset // 3] = tuple(None if r is None else float(r) for r in per_axis)
    return ProfileBound(out[0], out[1], axes[0] or (0.0, 0.0, 0.0), axes[1])


AXIS_NAMES = ("rotation about x", "rotation about y", "rotation about z", "translation along x",
              "translation along y", "translation along z")  # ξ's components, in words (the LiDAR's own axes)


def weak_directions(bound: ProfileBound, max_deg: float, max_m: float) -> list[str]:
    """The directions the data do not pin down: each axis whose own reach exceeds the limit the whole bound must
    meet (``"rotation about x"``, ``"translation along z"``: the LiDAR's axes), widest first."""
    out = [(r / max_deg, f"rotation about {a}") for a, r in zip("xyz", bound.rot_axes_deg, strict=True)
           if r is not None and r > max_deg]
    if bound.trans_axes_m is not None:
        out += [(t / max_m, f"translation along {a}") for a, t in zip("xyz", bound.trans_axes_m, strict=True)
                if t is not None and t > max_m]
    return [name for _, name in sorted(out, key=lambda x: -x[0])]
