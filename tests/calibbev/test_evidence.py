"""The statistics behind the verdict (calibbev.engine.evidence): the sign-flip test against brute force and known
values, paired comparisons, folds, held-out scoring that never scores a view with a pose fitted to it."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from calibbev.engine.evidence import compare, folds_of, jackknife, sign_flip_p


def _brute_p(d: np.ndarray) -> float:
    obs = d.mean()
    means = [np.mean(np.array(s) * d) for s in itertools.product((-1.0, 1.0), repeat=len(d))]
    return float(np.mean(np.array(means) >= obs - 1e-12))


@pytest.mark.parametrize("seed", range(5))
def test_the_exact_sign_flip_p_is_the_brute_force_one(seed):
    d = np.random.default_rng(seed).normal(0.3, 1.0, size=9)
    assert sign_flip_p(d) == pytest.approx(_brute_p(d))


def test_sign_flip_p_known_values_and_limits():
    assert sign_flip_p(np.ones(10)) == pytest.approx(2 ** -10)  # every frame better: the smallest p with 10 frames
    assert sign_flip_p(np.ones(5)) == pytest.approx(1 / 32)  # 5 frames can never reach 0.01
    assert sign_flip_p(-np.ones(6)) == 1.0
    assert sign_flip_p(np.array([])) == 1.0
    # large n: the seeded Monte-Carlo path agrees with a normal approximation of a clearly positive mean
    d = np.random.default_rng(0).normal(1.0, 1.0, size=40)
    assert sign_flip_p(d) < 1e-3 and sign_flip_p(d) == sign_flip_p(d)
    null = np.random.default_rng(1).normal(0.0, 1.0, size=40)
    assert 0.05 < sign_flip_p(null) < 0.95


def test_compare_weights_views_by_their_samples_and_groups_them_by_frame():
    a = np.array([0.5, 0.5, 0.4, 0.4])  # prior costs, two frames of two views
    b = np.array([0.4, 0.5, 0.3, 0.4])
    counts = np.array([300, 100, 100, 300])
    frame_of = np.array([0, 0, 1, 1])
    c = compare(a, b, counts, frame_of)
    assert c.frames == 2
    np.testing.assert_allclose(c.per_frame, [0.1 * 300 / 400, 0.1 * 100 / 400])
    assert c.gain == pytest.approx((0.1 * 300 + 0.1 * 100) / (0.5 * 400 + 0.4 * 400))
    assert c.p_value == pytest.approx(0.25)  # two frames, both better: 1 of 4 sign patterns
    assert not c.better(0.01, 0.0) and c.better(0.3, 0.05) and not c.better(0.3, 0.2)
    empty = compare(a, b, np.array([0, 0, 0, 0]), frame_of)
    assert empty.frames == 0 and empty.gain == 0.0 and empty.p_value == 1.0


def test_folds_interleave_the_frames():
    frame_of = np.repeat(np.arange(7), 3)  # 7 frames, 3 views each
    fold = folds_of(frame_of, 3)
    assert [int(fold[frame_of == f][0]) for f in range(7)] == [0, 1, 2, 0, 1, 2, 0]
    assert all(len(set(fold[frame_of == f])) == 1 for f in range(7))  # a frame's views share their fold


def test_jackknife_of_identical_refits_is_zero_and_grows_with_their_spread():
    from calibbev.geometry import euler_zyx_to_matrix, make_se3

    pose = np.eye(4)
    assert jackknife(pose, [pose] * 5) == (0.0, 0.0)
    assert np.isnan(jackknife(pose, [pose, pose])[0])
    spread = [make_se3(np.asarray(euler_zyx_to_matrix(np.radians([0.1 * k, 0, 0]))), np.array([0.01 * k, 0, 0]))
              for k in range(-2, 3)]
    r, t = jackknife(pose, spread)
    # the delete-a-group formula on values -0.2..0.2 (deg) and -0.02..0.02 (m): sqrt((g-1)/g * sum dev^2)
    assert r == pytest.approx(np.sqrt(4 / 5 * 0.1), rel=1e-6)
    assert t == pytest.approx(np.sqrt(4 / 5 * 0.001), rel=1e-6)


class _Recording:
    """An EdgeProblem stand-in: each solve returns a pose that names the solve, and view_costs reports that name
    for every view, so a test can see which fit scored which view."""

    def __init__(self) -> None:
        self.uses: list[np.ndarray] = []

    def solve(self, pose, cfg, use=None):
        self.uses.append(np.asarray(use, bool).copy())
        T = np.eye(4)
        T[0, 3] = len(self.uses) - 1
        return type("R", (), {"a_T_lidar": T, "focal_scale": 1.0})()

    def view_costs(self, pose, reference, tau, min_depth=0.5, focal_scale=1.0):
        n = len(self.uses[0])
        return np.full(n, float(pose[0, 3])), np.ones(n, np.int64)


def test_a_fitted_candidate_scores_every_view_with_a_fit_that_did_not_see_it():
    from calibbev.engine.evidence import score_fitted

    frame_of = np.repeat(np.arange(8), 2)
    fold = folds_of(frame_of, 4)
    problem = _Recording()
    cand = score_fitted(problem, "edges", np.eye(4), np.eye(4), 3.0, fold)  # type: ignore[arg-type]
    assert len(cand.fold_poses) == 4 and len(problem.uses) == 4
    for v, fit in enumerate(cand.costs.astype(int)):
        assert not problem.uses[fit][v], f"view {v} was scored by fit {fit}, which was fitted on it"
        assert problem.uses[fit].sum() == len(frame_of) - (fold == fold[v]).sum()


def test_views_are_the_unit_only_for_short_logs_of_several_cameras_and_no_frame_may_get_worse():
    from calibbev.engine.edges import _Units

    frame_of = np.repeat(np.arange(3), 4)  # 3 frames x 4 cameras
    counts = np.full(12, 100)
    u = _Units.of(frame_of, counts, min_frames=7, several_cameras=True)
    assert u.unit == "view" and u.scored == 12 and list(u.unit_of) == list(range(12))
    assert _Units.of(frame_of, counts, 7, several_cameras=False).unit == "frame"
    assert _Units.of(np.repeat(np.arange(8), 2), np.full(16, 5), 7, True).unit == "frame"
    unseen = counts.copy()
    unseen[:4] = 0  # frame 0 has no sample in view: it is not scored
    assert _Units.of(frame_of, unseen, 7, True).scored == 8
    a = np.full(12, 0.5)
    b = a - 0.1  # better everywhere
    assert u.consistent(a, b, counts)
    b[4:8] = 0.6  # frame 1 worse, while 8 of 12 views are better
    assert not u.consistent(a, b, counts)
    long_log = _Units.of(np.repeat(np.arange(8), 2), np.full(16, 5), 7, True)
    assert long_log.consistent(np.zeros(16), np.ones(16), np.full(16, 5))  # frames: the paired test alone decides


def test_weak_directions_are_the_axes_past_the_limits_widest_first():
    from calibbev.engine.evidence import ProfileBound, weak_directions

    pb = ProfileBound(12.9, 1.9, (12.8, 0.4, 1.2), (1.8, 0.05, 0.3))
    assert tuple(pb) == (12.9, 1.9)  # it unpacks as the bound
    # reach over the limit (1° / 0.1 m): 12.8x, 18x, 3x, 1.2x; the widest relative to its limit first
    assert weak_directions(pb, 1.0, 0.1) == ["translation along x", "rotation about x", "translation along z",
                                             "rotation about z"]
    assert weak_directions(pb, 20.0, 2.0) == []
    assert weak_directions(ProfileBound(3.0, 0.0, (3.0, 0.0, 0.0), None), 1.0, 0.1) == ["rotation about x"]
    # axes kept from the prior (None) are not profiled, so not named as weak: they are reported as kept instead
    assert weak_directions(ProfileBound(0.5, 0.3, (0.5, None, 0.2), (None, 0.05, 0.3)), 1.0, 0.1) == \
        ["translation along z"]
