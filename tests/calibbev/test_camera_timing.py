"""The camera-delay profile (calibbev.engine.timing): which delays a log rules out, the estimate, and the axis a delay
moves; on stand-in problems whose cost over the delay is known in closed form."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from calibbev.engine.timing import (
    DELAY_GRID_S,
    DelayProfile,
    delay_profile,
    drive_direction,
    held_out_delay_costs,
    least_move_delay,
    refine_delay,
    stamps_checked,
)
from calibbev.geometry import axis_angle_to_matrix, make_se3
from calibbev.rig import Rig

FRAMES, CAMS = 12, 3


@dataclass
class _Solved:
    a_T_lidar: np.ndarray


class _Problem:
    """Views of one delay δ: the fit lands at x = x0 + v̄·δ (a delay seen as a translation along the drive), and each
    frame's cost is ``base + k·(v_f − v̄)²·(δ − δ0)²``: only frames whose speed differs from the mean see a wrong
    delay (at constant speed the translation absorbs it), plus per-frame noise that does not depend on δ."""

    def __init__(self, delay: float, speeds: np.ndarray, true_delay: float, k: float, noise: np.ndarray):
        self.delay, self.speeds, self.true_delay, self.k, self.noise = delay, speeds, true_delay, k, noise
        self.starts: list[np.ndarray] = []

    def solve(self, start, cfg):
        self.starts.append(np.asarray(start))
        T = np.eye(4)
        T[0, 3] = float(np.mean(self.speeds)) * self.delay
        return _Solved(T)

    def view_costs(self, T, reference, tau=3.0):
        dv = self.speeds - self.speeds.mean()
        per_frame = 0.2 + self.noise + self.k * dv**2 * (self.delay - self.true_delay) ** 2
        return np.repeat(per_frame, CAMS), np.full(FRAMES * CAMS, 100)


def _profile(speeds, true_delay, k=50.0, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 0.01, FRAMES)
    made: dict[float, _Problem] = {}

    def problem_at(d):
        made[d] = made.get(d) or _Problem(d, np.asarray(speeds, float), true_delay, k, noise)
        return made[d]

    frame_of = np.repeat(np.arange(FRAMES), CAMS)
    prof = delay_profile(problem_at, np.eye(4), np.eye(4)[None], frame_of, 3.0, 0.01, speeds)
    return prof, made


def test_a_drive_that_changes_speed_rules_out_the_stamps_and_estimates_the_delay():
    speeds = np.linspace(4.0, 14.0, FRAMES)  # a drive that speeds up
    prof, _ = _profile(speeds, true_delay=-0.02)
    assert prof is not None
    assert prof.best == pytest.approx(-0.02)
    assert prof.stamps_off  # zero delay is significantly worse over the frames
    assert min(prof.plausible) <= -0.02 <= max(prof.plausible)
    assert 0.0 not in prof.plausible and 0.08 not in prof.plausible
    # the parabola through the grid's best and its neighbours of a quadratic profile is its vertex
    assert refine_delay(prof) == pytest.approx(-0.02, abs=1e-9)
    # how far the pose moves over the plausible delays: v̄·δ along x
    r, t = prof.reach()
    assert r == pytest.approx(0.0, abs=1e-9)
    assert t == pytest.approx(np.mean(speeds) * max(abs(d) for d in prof.plausible))
    # ... and from the estimate's fit
    assert prof.reach(prof.best)[1] == pytest.approx(np.mean(speeds) * max(abs(d - prof.best) for d in prof.plausible))


def test_at_constant_speed_no_delay_is_ruled_out():
    prof, _ = _profile(np.full(FRAMES, 10.0), true_delay=-0.02)
    assert prof is not None
    assert not prof.stamps_off
    assert prof.plausible == sorted(DELAY_GRID_S)  # every delay fits as well: the translation absorbs it
    assert prof.reach()[1] == pytest.approx(10.0 * 0.08)


def test_correct_stamps_on_a_drive_that_changes_speed_are_kept():
    prof, _ = _profile(np.linspace(4.0, 14.0, FRAMES), true_delay=0.0)
    assert prof is not None and prof.best == 0.0 and not prof.stamps_off
    assert 0.08 not in prof.plausible and -0.08 not in prof.plausible
    assert refine_delay(prof) == pytest.approx(0.0, abs=1e-12)


def test_each_delay_is_fitted_from_its_inner_neighbour():
    start = make_se3(np.eye(3), np.array([1.0, 2.0, 3.0]))
    speeds = np.linspace(4.0, 14.0, FRAMES)
    made: dict[float, _Problem] = {}

    def problem_at(d):
        made[d] = made.get(d) or _Problem(d, speeds, 0.0, 50.0, np.zeros(FRAMES))
        return made[d]

    delay_profile(problem_at, start, np.eye(4)[None], np.repeat(np.arange(FRAMES), CAMS), 3.0, 0.01)
    assert np.array_equal(made[0.0].starts[0], start)
    v = float(np.mean(speeds))
    for inner, outer in ((0.0, 0.01), (0.01, 0.02), (0.05, 0.08), (0.0, -0.01), (-0.05, -0.08)):
        assert made[outer].starts[0][0, 3] == pytest.approx(v * inner)


def test_a_profile_needs_views_at_every_delay_and_a_zero_delay():
    def none_at(d):
        return None

    frame_of = np.repeat(np.arange(FRAMES), CAMS)
    assert delay_profile(none_at, np.eye(4), np.eye(4)[None], frame_of, 3.0, 0.01) is None
    with pytest.raises(ValueError, match="must hold 0"):
        delay_profile(none_at, np.eye(4), np.eye(4)[None], frame_of, 3.0, 0.01, grid=(-0.01, 0.01))


class _Fixed:
    """One camera's views of delay δ against a pose the other cameras fix: each frame's cost is
    ``k·v_f²·(δ − δ0)²`` at that pose, worse elsewhere (scoring must not move it)."""

    def __init__(self, delay: float, speeds: np.ndarray, true_delay: float):
        self.delay, self.speeds, self.true_delay = delay, speeds, true_delay

    def solve(self, start, cfg):
        raise AssertionError("an evaluate-only profile must not fit")

    def view_costs(self, T, reference, tau=3.0):
        off = float(np.linalg.norm(T[:3, 3]))  # any other pose costs more
        return 0.2 + off + 80.0 * self.speeds**2 * (self.delay - self.true_delay) ** 2, np.full(len(self.speeds), 50)


def test_a_profile_without_a_fit_scores_the_pose_as_it_is():
    speeds = np.full(FRAMES, 10.0)  # a steady speed: against a fixed pose a camera's own delay still shows
    prof = delay_profile(lambda d: _Fixed(d, speeds, -0.03), np.eye(4), np.eye(4)[None], np.arange(FRAMES), 3.0,
                         0.01, speeds, fit=None)
    assert prof is not None
    assert all(np.array_equal(T, np.eye(4)) for T in prof.poses)
    assert prof.best == pytest.approx(-0.03) and prof.stamps_off
    assert prof.plausible == [-0.03]  # every frame sees each other delay: all ruled out (12 frames, p = 1/4096)
    # the closed form: each delay's mean cost is 0.2 + 80·v²·(δ + 0.03)²
    for d, c in zip(prof.delays, prof.mean_costs, strict=True):
        assert c == pytest.approx(0.2 + 80.0 * 100.0 * (d + 0.03) ** 2)


def test_held_out_delay_costs_choose_each_folds_delay_without_it():
    # two delays; frames 0-3 fit delay a, frames 4-7 delay b; fold 0 = frames 0-3, fold 1 = frames 4-7
    a = np.array([0.1, 0.1, 0.1, 0.1, 0.9, 0.9, 0.9, 0.9])
    b = np.array([0.5, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2, 0.2])
    prof = DelayProfile([0.0, 0.01], [np.eye(4)] * 2, [a, b], np.full(8, 10), np.arange(8), [1.0, 1.0],
                        [0.0, 0.0], 0.05, [])
    fold = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    # fold 0 is scored at the delay the other fold prefers (b), and the other way round: the fit never sees its test
    assert held_out_delay_costs(prof, fold).tolist() == [0.5, 0.5, 0.5, 0.5, 0.9, 0.9, 0.9, 0.9]
    # with one fold nothing is held out: the stamps' costs
    assert held_out_delay_costs(prof, np.zeros(8, int)).tolist() == a.tolist()


def test_the_drive_direction_is_in_the_lidars_axes():
    forward = [np.array([1.0, 0.02, 0.0]), np.array([-0.9, 0.0, 0.01])]  # signs differ: a span either way
    u, axis = drive_direction(forward, np.eye(4), "base")
    assert axis == 0 and u[0] == pytest.approx(1.0, abs=1e-3)
    # a LiDAR turned 90° about z: the base's x is its -y
    turned = make_se3(axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3))
    u, axis = drive_direction(forward, turned, "base")
    assert axis == 1 and u[1] == pytest.approx(-1.0, abs=1e-3)
    # in the LiDAR's own frame the direction is used as it is
    assert drive_direction([np.array([0.0, 0.0, 2.0])], turned, "lidar")[1] == 2
    # 40° off every axis: no axis named, the direction still exact
    oblique = np.array([np.cos(np.radians(40)), np.sin(np.radians(40)), 0.0])
    u, axis = drive_direction([oblique], np.eye(4), "base")
    assert axis is None and np.allclose(u, oblique)
    with pytest.raises(ValueError, match="at least one"):
        drive_direction([], np.eye(4), "base")
    with pytest.raises(ValueError, match="undefined"):
        drive_direction([np.zeros(3)], np.eye(4), "base")


def test_the_least_move_delay_keeps_the_translation_along_the_drive_at_the_priors():
    # constant speed: every delay plausible; the fit at δ lies at x = v̄·δ, and the prior at x = 0.25 m
    prof, _ = _profile(np.full(FRAMES, 10.0), true_delay=0.0)
    prior = make_se3(np.eye(3), np.array([0.25, 0.0, 0.0]))
    ex = np.array([1.0, 0.0, 0.0])
    assert least_move_delay(prof, prior, ex) == pytest.approx(0.025)  # between the grid's 0.02 and 0.03
    # the same seen from a prior turned 90° about z: the LiDAR's x is the base's y
    turned = make_se3(axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3))
    assert least_move_delay(prof, turned @ make_se3(np.eye(3), np.array([0.0, -0.3, 0.0])),
                            np.array([0.0, 1.0, 0.0])) == pytest.approx(0.03)
    # a prior beyond what any plausible delay reaches: the plausible delay of the smallest move
    far = make_se3(np.eye(3), np.array([5.0, 0.0, 0.0]))
    assert least_move_delay(prof, far, ex) == max(DELAY_GRID_S)
    # only the plausible delays count: a drive that changes speed rules out all but those near the truth
    prof, _ = _profile(np.linspace(4.0, 14.0, FRAMES), true_delay=-0.02)
    assert min(prof.plausible) <= least_move_delay(prof, prior, ex) <= max(prof.plausible)


def test_auto_checks_the_stamps_unless_every_camera_declares_them_at_exposure():
    rig = Rig.load("rigs/synthetic_surround6.json")
    declared = Rig.model_validate({**rig.model_dump(), "sensors": [
        {**s.model_dump(), "stamp_source": "exposure"} if s.type == "camera" else s.model_dump()
        for s in rig.sensors]})
    assert stamps_checked("auto", rig) and not stamps_checked("auto", declared)
    assert stamps_checked("checked", declared) and not stamps_checked("trusted", rig)
    with pytest.raises(ValueError, match="auto, checked or trusted"):
        stamps_checked("sometimes", rig)
