"""Ego-motion: the pose track against closed-form motion, odometry written to and read back from MCAP /tf (the
motion each frame gets equals the simulator's own poses), cameras that fire as the beam passes them, and the edge
objective: with the motion, the true rig fits a moving, azimuth-triggered log better than without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibbev.data.ego_motion import META_KEY, PoseTrack, base_motion, motion_of
from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_write import McapLogWriter, write_log
from calibbev.errors import BadInputError
from calibbev.geometry import axis_angle_to_matrix, se3_inverse
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SimConfig
from calibbev.sim.simulate import simulate, trigger_offsets_ns

SMALL_LIDAR = BeamPattern.uniform(16, -30, 10, 0.8)


def _arc(t: float, v: float = 10.0, w: float = 0.3) -> np.ndarray:
    """A vehicle on a circle: speed v, yaw rate w (closed form)."""
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, w * t]))
    T[:3, 3] = [v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), 0.0]
    return T


def test_pose_track_interpolates_constant_turns_and_refuses_what_it_does_not_cover():
    tr = PoseTrack(max_gap_ns=300_000_000, max_extrapolation_ns=20_000_000)
    for k in range(0, 11):  # 10 Hz odometry over 1 s
        tr.add(k * 100_000_000, _arc(k * 0.1))
    for t in (0.05, 0.333, 0.91):
        got = tr.pose_at(round(t * 1e9))
        want = _arc(t)
        assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-9  # slerp is exact for a constant yaw rate
        assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 0.004  # the chord vs the arc: at most v w dt^2 / 8
    assert tr.pose_at(1_010_000_000) is not None and tr.pose_at(1_030_000_000) is None  # extrapolation limit
    assert tr.pose_at(-30_000_000) is None
    tr.add(5_000_000_000, _arc(5.0))
    assert tr.pose_at(3_000_000_000) is None  # a gap of 4 s is not interpolated
    tr.add(7, np.full((4, 4), np.nan))  # a broken sample is ignored
    assert 7 not in tr.stamps
    m = base_motion(tr, 500_000_000, {"a": 400_000_000, "far": 3_000_000_000})
    assert set(m) == {"a"}
    np.testing.assert_allclose(m["a"], se3_inverse(_arc(0.4)) @ _arc(0.5), atol=2e-3)


@pytest.fixture(scope="module")
def rig():
    from tests.conftest import small_rig_dict

    return Rig.parse(small_rig_dict())


def test_azimuth_trigger_offsets(rig):
    offs = trigger_offsets_ns(rig, SimConfig(camera_trigger="azimuth"))
    for cam in rig.cameras:
        axis = rig.base_T(cam.id)[:3, 2]
        az = math.degrees(math.atan2(axis[1], axis[0]))
        frac = ((az - 180.0) % 360.0) / 360.0
        assert offs[cam.id] == pytest.approx(-100e6 + frac * 100e6, abs=1)
        assert -100e6 <= offs[cam.id] <= 0


def test_odometry_round_trip_gives_each_camera_the_rigs_motion(tmp_path, rig):
    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth")
    frames = list(simulate(rig, 6, 3, cfg))
    offs = trigger_offsets_ns(rig, cfg)
    for f in frames:  # the simulator renders each camera where the rig was when it fired
        for c, im in f.images.items():
            assert im.stamp_ns == f.timestamp_ns + offs[c]
    path = write_log(tmp_path / "odom.mcap", rig, frames, odometry_frame="odom")
    log = open_log(path)
    got = list(iter_frames(log, rig))
    assert [g.timestamp_ns for g in got] == [f.timestamp_ns for f in frames]  # the default sync pairs them all
    assert log.sync_report.frames_with_motion == len(frames) and log.sync_report.odometry_samples > 0
    # where the simulator had the rig at every stamp it rendered (sweeps and camera captures)
    pose_at = {f.timestamp_ns: np.array(f.meta["world_T_rig"]) for f in frames}
    for f in frames:
        pose_at.update({f.images[c].stamp_ns: np.array(T) for c, T in f.meta["camera_world_T_rig"].items()})
    moved, n = 0.0, 0
    for g in got:
        W_s = pose_at[g.timestamp_ns]
        for c, im in g.images.items():  # (cam_back fires at the seam and may pair with either sweep: both fit)
            want = se3_inverse(pose_at[im.stamp_ns]) @ W_s
            np.testing.assert_allclose(motion_of(g.meta, c), want, atol=1e-6)
            moved = max(moved, float(np.linalg.norm(want[:3, 3])))
            n += 1
    assert n >= len(frames) * len(rig.cameras) - 2
    assert moved > 0.3  # the rig moves a good fraction of a metre within a sweep: worth compensating
    plain = list(iter_frames(open_log(write_log(tmp_path / "plain.mcap", rig, frames)), rig))
    assert all(META_KEY not in g.meta for g in plain)  # no odometry, no motion


def test_writer_refuses_a_rig_frame_as_the_odometry_frame(tmp_path, rig):
    with pytest.raises(BadInputError, match="fixed frame outside the rig"):
        McapLogWriter(tmp_path / "x.mcap", rig, odometry_frame=rig.base_frame)


@pytest.mark.slow
def test_motion_makes_the_true_rig_fit_a_moving_log_better():
    """On a drive whose cameras fire as the beam passes them (up to 100 ms before the sweep at ~10 m/s), the edge
    objective at the true rig is lower with each camera's motion than without it, and the edge solution started
    at the true rig stays nearer to it."""
    from calibbev.data.mcap_frames import iter_frames as frames_of_log
    from calibbev.edge_align import EdgeProblem
    from calibbev.engine.edges import EdgeFrame, _views
    from calibbev.engine.edges import edge_frames as make_edge_frames

    rig = Rig.load("rigs/synthetic_surround6.json")
    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 12.0))
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = write_log(Path(tmp) / "m.mcap", rig, simulate(rig, 4, 21, cfg), odometry_frame="odom")
        frames = list(frames_of_log(open_log(path), rig))
    with_motion = make_edge_frames(rig, frames, "lidar_top")
    without = [EdgeFrame(ef.samples, ef.maps) for ef in with_motion]
    truth = rig.base_T("lidar_top")
    cams = [c.id for c in rig.cameras]
    costs, errs = {}, {}
    for name, efs in (("with", with_motion), ("without", without)):
        views, _ = _views(rig, efs, cams, truth)
        prob = EdgeProblem(views)
        c, n = prob.view_costs(truth, truth, 3.0)
        costs[name] = float(np.sum(c * n) / np.sum(n))
        sol = prob.solve(truth).a_T_lidar
        d = se3_inverse(truth) @ sol
        errs[name] = math.degrees(math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    assert costs["with"] < 0.9 * costs["without"], costs
    assert errs["with"] < errs["without"] and errs["with"] < 0.2, errs


def test_scaled_motion_is_constant_velocity():
    from calibbev.engine.motion import scaled_motion

    step = _arc(0.1)  # 1 m and 0.03 rad in 0.1 s
    np.testing.assert_allclose(scaled_motion(step, 1.0), step, atol=1e-12)
    np.testing.assert_allclose(scaled_motion(step, 0.0), np.eye(4), atol=1e-12)
    half = scaled_motion(step, 0.5)
    np.testing.assert_allclose(half[:3, :3], _arc(0.05)[:3, :3], atol=1e-12)  # the rotation exactly
    assert np.linalg.norm(half[:3, 3] - _arc(0.05)[:3, 3]) < 0.01  # the translation to first order in the yaw
    np.testing.assert_allclose(scaled_motion(step, -1.0)[:3, :3], step[:3, :3].T, atol=1e-12)


def test_registration_measures_the_motion_when_the_log_has_no_odometry(tmp_path, rig):
    """Without /tf, the reader hands each frame its previous sweep and the engine registers the two: the motion
    each camera gets matches the simulator's own poses."""
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.engine.motion import fill_motion, frame_motion

    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    frames = list(simulate(rig, 4, 5, cfg))
    got = list(iter_frames(open_log(write_log(tmp_path / "noodom.mcap", rig, frames)), rig))
    assert PREVIOUS_SWEEP_KEY not in got[0].meta  # the first sweep has none before it
    for g in got[1:]:
        assert g.meta[PREVIOUS_SWEEP_KEY].stamp_ns == g.timestamp_ns - 100_000_000
    pose_at = {f.timestamp_ns: np.array(f.meta["world_T_rig"]) for f in frames}
    for f in frames:
        pose_at.update({f.images[c].stamp_ns: np.array(T) for c, T in f.meta["camera_world_T_rig"].items()})
    L = rig.base_T("lidar_top")
    for g in got[1:]:
        motion, source = frame_motion(g, "lidar_top", L)
        assert source == "registration"
        for c, M in motion.items():
            want = se3_inverse(pose_at[g.images[c].stamp_ns]) @ pose_at[g.timestamp_ns]
            assert np.linalg.norm(M[:3, 3] - want[:3, 3]) < 0.03, (c, M[:3, 3], want[:3, 3])
            d = M[:3, :3].T @ want[:3, :3]
            assert math.degrees(math.acos(np.clip((np.trace(d) - 1) / 2, -1, 1))) < 0.1
    used = fill_motion(got, "lidar_top", L)
    assert used == {"registration": 3, "no_previous_sweep": 1}
    assert all(META_KEY in g.meta for g in got[1:])
    assert fill_motion(got, "lidar_top", L, "off") == {}
    bare = list(iter_frames(open_log(tmp_path / "noodom.mcap"), rig))
    assert fill_motion(bare, "lidar_top", L, "odometry") == {"no_odometry": 4}


def test_registration_refuses_what_it_cannot_trust(rig):
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.data.frame import LidarSweep
    from calibbev.engine.motion import frame_motion

    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth")
    f = next(iter(simulate(rig, 1, 6, cfg)))
    f.meta[PREVIOUS_SWEEP_KEY] = LidarSweep(np.zeros((20, 4), np.float32) + 1, f.timestamp_ns - 100_000_000)
    assert frame_motion(f, "lidar_top", rig.base_T("lidar_top")) == ({}, "registration_failed")  # too few points
    f.meta.pop(PREVIOUS_SWEEP_KEY)
    assert frame_motion(f, "lidar_top", rig.base_T("lidar_top"))[1] == "no_previous_sweep"
    at = next(iter(simulate(rig, 1, 6, SimConfig(lidar=SMALL_LIDAR))))  # cameras at the sweep: nothing to do
    assert frame_motion(at, "lidar_top", rig.base_T("lidar_top")) == ({}, "at_sweep")
