"""Ego-motion: the pose track against closed-form motion, odometry written to and read back from MCAP /tf (the
motion each frame gets equals the simulator's own poses), cameras that fire as the beam passes them, and the edge
objective: with the motion, the true rig fits a moving, azimuth-triggered log better than without it."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from calibbev.data.ego_motion import META_KEY, PoseTrack, TfBuffer, base_motion, motion_of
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


def test_frames_captured_at_the_sweep_are_registered_for_their_velocity_alone(tmp_path, rig):
    """Cameras stamped at the sweep need no motion, but the camera-timing checks test those stamps against the rig's
    motion: with ``velocity``, such a frame without odometry is registered for its velocity, which matches the
    simulator's own motion over the step, and its cameras still get no motion."""
    from calibbev.engine.edges import edge_frames
    from calibbev.engine.motion import describe, fill_motion

    cfg = SimConfig(speed_mps=(10.0, 10.0))  # cameras fire at the sweep's stamp
    frames = list(simulate(rig, 3, 5, cfg))
    L = rig.base_T("lidar_top")
    got = list(iter_frames(open_log(write_log(tmp_path / "at_sweep.mcap", rig, frames)), rig))
    assert fill_motion(got, "lidar_top", L) == {"at_sweep": 3}  # as before: nothing registered
    assert all(ef.velocity is None for ef in edge_frames(rig, got, "lidar_top"))
    assert describe(Counter({"at_sweep": 3})) is None
    used = fill_motion(got, "lidar_top", L, velocity=True)
    assert used == {"at_sweep": 3, "velocity_registration": 2, "velocity_no_previous_sweep": 1}
    assert "velocity of the frames captured at the sweep" in describe(used)
    assert all(META_KEY not in g.meta for g in got)  # no camera motion: they fire at the sweep
    efs = edge_frames(rig, got, "lidar_top")
    pose_at = {f.timestamp_ns: np.array(f.meta["world_T_rig"]) for f in frames}
    assert efs[0].registered_velocity is None  # no sweep before it
    for g, ef in zip(got[1:], efs[1:], strict=True):
        # no camera motion and no velocity for the common delay profile: the per-camera check's velocity alone
        assert ef.motion == {} and ef.velocity is None and ef.registered_velocity is not None
        step, d = ef.registered_velocity  # lidar(t + d)_T_lidar(t), in the LiDAR's own frame
        assert d == -100_000_000
        want = se3_inverse(L) @ se3_inverse(pose_at[g.timestamp_ns + d]) @ pose_at[g.timestamp_ns] @ L
        assert np.linalg.norm(step[:3, 3] - want[:3, 3]) < 0.03, (step[:3, 3], want[:3, 3])
        assert np.linalg.norm(want[:3, 3]) > 0.9  # 10 m/s over 100 ms
    fill_motion(got, "lidar_top", L)  # a later call without velocity forgets it
    assert all(ef.registered_velocity is None for ef in edge_frames(rig, got, "lidar_top"))


def test_a_logs_first_frame_is_registered_forward_to_the_next_sweep(tmp_path, rig):
    """The first frame has no sweep before it; linked to the next frame's sweep, its motion is registered forward and
    matches the simulator's poses as closely as the others' does backward."""
    from calibbev.data.ego_motion import NEXT_SWEEP_KEY
    from calibbev.engine.motion import fill_motion, frame_motion, link_sweeps

    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    frames = list(simulate(rig, 3, 5, cfg))
    got = list(iter_frames(open_log(write_log(tmp_path / "first.mcap", rig, frames)), rig))
    L = rig.base_T("lidar_top")
    assert frame_motion(got[0], "lidar_top", L)[1] == "no_previous_sweep"
    assert link_sweeps([got[0], got[2]], "lidar_top") == 0  # not consecutive sweeps: nothing linked
    assert link_sweeps(got, "lidar_top") == 1 and NEXT_SWEEP_KEY in got[0].meta
    assert got[0].meta[NEXT_SWEEP_KEY].stamp_ns == got[1].timestamp_ns
    pose_at = {f.timestamp_ns: np.array(f.meta["world_T_rig"]) for f in frames}
    for f in frames:
        pose_at.update({f.images[c].stamp_ns: np.array(T) for c, T in f.meta["camera_world_T_rig"].items()})
    motion, source = frame_motion(got[0], "lidar_top", L)
    assert source == "registration" and len(motion) == len(rig.cameras)
    moved = 0.0
    for c, M in motion.items():
        want = se3_inverse(pose_at[got[0].images[c].stamp_ns]) @ pose_at[got[0].timestamp_ns]
        moved = max(moved, float(np.linalg.norm(want[:3, 3])))
        assert np.linalg.norm(M[:3, 3] - want[:3, 3]) < 0.03, (c, M[:3, 3], want[:3, 3])
        d = M[:3, :3].T @ want[:3, :3]
        assert math.degrees(math.acos(np.clip((np.trace(d) - 1) / 2, -1, 1))) < 0.1
    assert moved > 0.3  # cameras really fired away from the sweep
    assert fill_motion(got, "lidar_top", L) == {"registration": 3}


def test_frames_no_reader_linked_are_registered_to_their_neighbours(rig):
    """Frames of a folder or of the frames API carry no previous sweep: consecutive ones are linked to each other
    (the first forward), and each camera's motion is registered; frames sent far apart are not linked."""
    from calibbev.data.ego_motion import (
        CAMERA_POSE_KEY,
        LIDAR_POSE_KEY,
        NEXT_SWEEP_KEY,
        POSE_KEY,
        PREVIOUS_SWEEP_KEY,
    )
    from calibbev.engine.motion import frame_motion, link_sweeps

    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    frames = list(simulate(rig, 5, 6, cfg))
    poses = [dict(f.meta) for f in frames]
    for f in frames:  # as a folder without poses gives them
        for key in (POSE_KEY, CAMERA_POSE_KEY, LIDAR_POSE_KEY):
            f.meta.pop(key, None)
    L = rig.base_T("lidar_top")
    assert frame_motion(frames[1], "lidar_top", L)[1] == "no_previous_sweep"
    assert link_sweeps([frames[0], frames[4]], "lidar_top") == 0  # 0.4 s apart, the only spacing: too far
    assert link_sweeps(frames, "lidar_top") == 5
    assert frames[0].meta[NEXT_SWEEP_KEY].stamp_ns == frames[1].timestamp_ns
    assert [f.meta[PREVIOUS_SWEEP_KEY].stamp_ns for f in frames[1:]] == [f.timestamp_ns for f in frames[:-1]]
    for f, p in zip(frames, poses, strict=True):
        motion, source = frame_motion(f, "lidar_top", L)
        assert source == "registration"
        for c, M in motion.items():
            want = se3_inverse(np.array(p[CAMERA_POSE_KEY][c])) @ np.array(p[POSE_KEY])
            assert np.linalg.norm(M[:3, 3] - want[:3, 3]) < 0.03, (c, M[:3, 3], want[:3, 3])


def test_a_windows_first_frame_is_registered_to_the_sweep_before_the_window(tmp_path, rig):
    """The sweep logged just before a time window is read as context: the window's first frame gets it as its
    previous sweep (and so its motion), as it would reading the whole log."""
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.data.mcap_sync import SyncOptions
    from calibbev.engine.motion import fill_motion

    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    frames = list(simulate(rig, 4, 5, cfg))
    log = open_log(write_log(tmp_path / "w.mcap", rig, frames))
    start = frames[1].timestamp_ns - 1_000_000  # log time = stamp: the window opens just before sweep 1
    got = list(iter_frames(log, rig, SyncOptions(start_ns=start)))
    assert [g.timestamp_ns for g in got] == [f.timestamp_ns for f in frames[1:]]
    for g in got:
        assert g.meta[PREVIOUS_SWEEP_KEY].stamp_ns == g.timestamp_ns - 100_000_000
    np.testing.assert_array_equal(got[0].meta[PREVIOUS_SWEEP_KEY].points, frames[0].clouds["lidar_top"].points)
    assert fill_motion(got, "lidar_top", rig.base_T("lidar_top")) == {"registration": 3}


def test_registration_refuses_what_it_cannot_trust(rig):
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.data.frame import LidarSweep
    from calibbev.engine.motion import frame_motion

    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth")
    f = next(iter(simulate(rig, 1, 6, cfg)))
    f.meta.pop("world_T_rig")  # the simulator's poses would be the frame's odometry
    f.meta[PREVIOUS_SWEEP_KEY] = LidarSweep(np.zeros((20, 4), np.float32) + 1, f.timestamp_ns - 100_000_000)
    assert frame_motion(f, "lidar_top", rig.base_T("lidar_top")) == ({}, "registration_failed")  # too few points
    from calibbev.engine.motion import registration_refused

    assert registration_refused(f)
    f.meta.pop(PREVIOUS_SWEEP_KEY)
    f.meta.pop("registration")
    assert frame_motion(f, "lidar_top", rig.base_T("lidar_top"))[1] == "no_previous_sweep"
    assert not registration_refused(f)
    at = next(iter(simulate(rig, 1, 6, SimConfig(lidar=SMALL_LIDAR))))  # cameras at the sweep: nothing to do
    assert frame_motion(at, "lidar_top", rig.base_T("lidar_top")) == ({}, "at_sweep")


@pytest.mark.parametrize(("step", "refused"), [((2.0, 0.0), False), ((7.0, 0.0), True), ((0.5, 0.25), True)])
def test_a_registration_that_moves_more_than_a_vehicle_can_is_refused_and_kept_so(rig, monkeypatch, step, refused):
    """A registered step of 7 m, or 0.25 rad, over the 0.1 s between sweeps (70 m/s, 2.5 rad/s: more than a vehicle
    does) gives no motion, and the frame records it as refused, so its cameras away from the sweep are left out; 2 m
    (20 m/s) is a motion."""
    import calibbev.engine.motion as motion
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.data.frame import LidarSweep
    from calibbev.engine.motion import frame_motion, registration_refused

    f = next(iter(simulate(rig, 1, 6, SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth"))))
    f.meta.pop("world_T_rig")
    f.meta[PREVIOUS_SWEEP_KEY] = LidarSweep(f.clouds["lidar_top"].points, f.timestamp_ns - 100_000_000)
    T = _offset(step[0], 0.0, 0.0, step[1])
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: (T, "ok"))
    moved, source = frame_motion(f, "lidar_top", rig.base_T("lidar_top"))
    assert (source == "registration_failed") == refused and bool(moved) != refused
    assert registration_refused(f) == refused


def _offset(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, yaw]))
    T[:3, 3] = [x, y, z]
    return T


def test_tf_buffer_composes_a_chain_of_any_length_up_to_the_lowest_fixed_frame():
    S = _offset(0.1, 0.0, 0.35, 0.02)  # base_footprint_T_base_link, static
    M = [_offset(5.0, -2.0, 0.0, 0.1), _offset(5.5, -2.0, 0.0, 0.12)]  # map_T_odom at 0 s and 1 s: jumps, slowly
    buf = TfBuffer("base_link", exclude=frozenset({"base_link", "lidar", "cam_front"}))
    assert buf.pose_at(0) is None and buf.fixed_frame is None and len(buf) == 0
    assert buf.add("base_footprint", "base_link", 0, S, static=True)
    assert buf.pose_at(0) is None  # a static chain alone is not odometry
    for k in range(11):
        assert buf.add("odom", "base_footprint", k * 100_000_000, _arc(k * 0.1) @ se3_inverse(S))
    for k, m in enumerate(M):
        assert buf.add("map", "odom", k * 1_000_000_000, m)
    assert buf.fixed_frame == "odom" and buf.describe() == "odom -> base_footprint -> base_link"
    for t in (0.0, 0.25, 0.5):  # odom_T_base_link = odom_T_footprint . footprint_T_link: the arc itself
        np.testing.assert_allclose(buf.pose_at(round(t * 1e9)), _arc(t), atol=4e-3)
    assert len(buf) == 11
    # tf2's fixed frame named: map_T_odom (interpolated: 0.5 s lies between its two samples) joins the chain
    wide = TfBuffer("base_link", fixed_frame="map", max_gap_ns=2_000_000_000)
    wide.add("base_footprint", "base_link", 0, S, static=True)
    for k in range(11):
        wide.add("odom", "base_footprint", k * 100_000_000, _arc(k * 0.1) @ se3_inverse(S))
    for k, m in enumerate(M):
        wide.add("map", "odom", k * 1_000_000_000, m)
    half = _offset(5.25, -2.0, 0.0, 0.11)
    np.testing.assert_allclose(wide.pose_at(500_000_000), half @ _arc(0.5), atol=4e-3)
    assert wide.describe() == "map -> odom -> base_footprint -> base_link"
    # what is refused or ignored: a second parent, a rig frame (the rig places those), a broken matrix; a cycle ends
    # the walk; a named fixed frame the chain never reaches gives no odometry
    assert not buf.add("other_odom", "base_footprint", 0, np.eye(4)) and buf.refused == 1
    assert not buf.add("base_link", "lidar", 0, np.eye(4)) and buf.refused == 1
    assert not buf.add("odom2", "odom3", 0, np.full((4, 4), np.nan)) and buf.refused == 2
    assert buf.fixed_frame == "odom"
    cyc = TfBuffer("b")
    cyc.add("a", "b", 0, np.eye(4))
    cyc.add("b", "a", 0, np.eye(4))  # accepted ("a" had no parent yet): the walk up from "b" stops at the cycle
    assert cyc.describe() == "a -> b"
    assert TfBuffer("base_link", fixed_frame="earth").pose_at(0) is None
    lost = TfBuffer("base_link", fixed_frame="earth")
    lost.add("odom", "base_link", 0, np.eye(4))
    assert lost.chain() == [] and lost.pose_at(0) is None


def _pose_stamps(frames) -> dict[int, np.ndarray]:
    """The simulator's ``world_T_rig`` at every stamp it rendered (sweeps and camera captures)."""
    out = {}
    for f in frames:
        out[f.timestamp_ns] = np.array(f.meta["world_T_rig"])
        out.update({f.images[c].stamp_ns: np.array(T) for c, T in f.meta["camera_world_T_rig"].items()})
    return out


@pytest.mark.parametrize("layout", ["tf_chain", "nav_odometry"])
def test_odometry_through_a_multi_hop_tree_or_nav_msgs_odometry_equals_the_direct_track(tmp_path, rig, layout):
    """Real logs rarely publish ``odom -> base``: a vehicle's tree is ``map -> odom -> base_footprint`` on /tf with
    ``base_footprint -> base_link`` on /tf_static, or a ``nav_msgs/Odometry`` topic. Both must give each camera the
    same motion as the simulator's poses (the single-hop log's)."""
    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth")
    frames = list(simulate(rig, 4, 5, cfg))
    poses = _pose_stamps(frames)
    S = _offset(-0.4, 0.05, 0.3, 0.03)  # base_footprint_T_<rig base>
    base = rig.base_frame
    path = tmp_path / f"{layout}.mcap"
    with McapLogWriter(path, rig) as w:
        w.write_transforms("/tf_static", [("base_footprint", base, S)], frames[0].timestamp_ns - 200_000_000)
        for f in frames:
            stamps = sorted(t for t in poses if f.timestamp_ns - 150_000_000 <= t <= f.timestamp_ns + 150_000_000)
            for t in stamps:
                odom_T_fp = poses[t] @ se3_inverse(S)
                if layout == "tf_chain":
                    w.write_transforms("/tf", [("map", "odom", _offset(3.0, 1.0, 0.0, 0.5)),
                                               ("odom", "base_footprint", odom_T_fp)], t)
                else:
                    w.write_odometry("/odom", "odom", "base_footprint", odom_T_fp, t)
            w.write_frame(f)
    log = open_log(path)
    got = list(iter_frames(log, rig))
    rep = log.sync_report
    assert rep.odometry_chain == f"odom -> base_footprint -> {base}"
    assert rep.frames_with_motion == len(frames) and rep.odometry_samples > 0
    n = 0
    for g in got:
        for c, im in g.images.items():
            np.testing.assert_allclose(motion_of(g.meta, c), se3_inverse(poses[im.stamp_ns]) @ poses[g.timestamp_ns],
                                       atol=1e-6)
            n += 1
    assert n >= len(frames) * len(rig.cameras) - 2
    # naming a fixed frame the tree does not have: no motion, and the report says why
    log2 = open_log(path)
    from calibbev.data.mcap_sync import SyncOptions

    none = list(iter_frames(log2, rig, SyncOptions(odometry_frame="earth")))
    assert all(META_KEY not in g.meta for g in none)
    assert any("odometry_frame 'earth'" in w for w in log2.sync_report.warnings)


def test_odometry_writer_and_reader_refuse_what_they_cannot_carry(tmp_path, rig):
    from calibbev.errors import ShapeError, UnsupportedFormatError

    with McapLogWriter(tmp_path / "pb.mcap", rig, encoding="foxglove-protobuf") as w:
        with pytest.raises(UnsupportedFormatError, match="no odometry message"):
            w.write_odometry("/odom", "odom", "base_link", np.eye(4), 0)
        with pytest.raises(ShapeError, match="4x4"):
            w.write_transforms("/tf", [("odom", "base_link", np.eye(3))], 0)
    # an odometry message with a broken pose is counted as a decode error, and the frames still come
    frames = list(simulate(rig, 2, 1, SimConfig(lidar=SMALL_LIDAR)))
    path = tmp_path / "bad.mcap"
    with McapLogWriter(path, rig) as w:
        w._backend.odometry("/odom", "odom", rig.base_frame, np.zeros(3), np.zeros(4), frames[0].timestamp_ns)
        for f in frames:
            w.write_frame(f)
    log = open_log(path)
    assert len(list(iter_frames(log, rig))) == len(frames)
    assert log.sync_report.decode_errors.get("/odom") == 1
    assert "all zeros" in " ".join(log.sync_report.errors)


def _dual_lidar_rig() -> Rig:
    """The small surround rig with a second LiDAR ahead of the first, turned 30° (so a mix-up of the two shows)."""
    from tests.conftest import small_rig_dict

    d = small_rig_dict()
    h = math.radians(30.0) / 2
    d["sensors"].append({"id": "lidar_front", "type": "lidar", "frame_id": "lidar_front",
                         "topic": "/lidar_front/points",
                         "extrinsic": {"parent": d["base_frame"], "translation": {"x": 2.2, "y": 0.3, "z": 1.9},
                                       "rotation": {"qw": math.cos(h), "qx": 0.0, "qy": 0.0, "qz": math.sin(h)},
                                       "source": "cad"}})
    return Rig.parse(d)


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("odometry", [True, False])
def test_a_lidar_that_sweeps_at_another_instant_gets_the_motion_from_its_own_sweep(tmp_path, odometry):
    """A second LiDAR stamped 30 ms after the reference (not phase-locked): each camera's motion for it is
    ``base(t_c)_T_base(t_l)`` from the simulator's poses, from the log's odometry or, without odometry, from
    registering the reference LiDAR's sweeps (never the other LiDAR's sweep against the reference's)."""
    from calibbev.data.ego_motion import LIDAR_MOTION_KEY, PREVIOUS_SWEEP_KEY
    from calibbev.engine.motion import fill_motion, frame_motion

    rig = _dual_lidar_rig()
    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(10.0, 10.5), lidar_offset_ns={"lidar_front": 30_000_000})
    frames = list(simulate(rig, 4, 5, cfg))
    assert all(f.clouds["lidar_front"].stamp_ns == f.timestamp_ns + 30_000_000 for f in frames)
    poses = _pose_stamps(frames)
    for f in frames:
        poses[f.clouds["lidar_front"].stamp_ns] = np.array(f.meta["lidar_world_T_rig"]["lidar_front"])
    path = write_log(tmp_path / "dual.mcap", rig, frames, odometry_frame="odom" if odometry else None)
    got = list(iter_frames(open_log(path), rig))
    assert len(got) == len(frames) and all(set(g.clouds) == {"lidar_top", "lidar_front"} for g in got)
    if odometry:
        assert all(LIDAR_MOTION_KEY in g.meta and "lidar_top" not in g.meta[LIDAR_MOTION_KEY] for g in got)
    else:
        assert all(g.meta[PREVIOUS_SWEEP_KEY].lidar_id == "lidar_top" for g in got[1:])
    checked = 0
    for g in got[1:]:
        t_l = g.clouds["lidar_front"].stamp_ns
        motion, source = frame_motion(g, "lidar_front", rig.base_T("lidar_front"), base_T=rig.base_T)
        assert source == ("odometry" if odometry else "registration")
        for c, im in g.images.items():
            want = se3_inverse(poses[im.stamp_ns]) @ poses[t_l]  # base(t_c)_T_base(t_l)
            assert np.linalg.norm(motion[c][:3, 3] - want[:3, 3]) < (1e-6 if odometry else 0.03), c
            assert _angle_deg(motion[c][:3, :3].T @ want[:3, :3]) < (1e-5 if odometry else 0.1), c
            checked += 1
    assert checked >= 3 * len(rig.cameras) - 2
    # filled once, the frame's motion serves both LiDARs, each from its own sweep (what edge_frames reads)
    used = fill_motion(got, "lidar_front", rig.base_T("lidar_front"), base_T=rig.base_T)
    assert used == ({"odometry": 4} if odometry else {"registration": 3, "no_previous_sweep": 1})
    for g in got[1:]:
        for lid in ("lidar_top", "lidar_front"):
            t_l = g.clouds[lid].stamp_ns
            for c, im in g.images.items():
                want = se3_inverse(poses[im.stamp_ns]) @ poses[t_l]
                assert np.linalg.norm(motion_of(g.meta, c, lid)[:3, 3] - want[:3, 3]) < 0.03, (lid, c)
    # the 30 ms between the two LiDARs is 0.3 m at this speed: what a shared motion would get wrong
    gap = se3_inverse(poses[got[1].clouds["lidar_front"].stamp_ns]) @ poses[got[1].timestamp_ns]
    assert np.linalg.norm(gap[:3, 3]) > 0.28


def test_a_frame_is_registered_once_for_every_lidar_and_prior(tmp_path, monkeypatch):
    """Two rolling LiDARs out of phase, no odometry: filling the motion for one LiDAR and then the other registers
    each frame's reference sweeps once (the second LiDAR's motion over its sweep comes from the kept registration),
    and a kept registration gives the same step through another prior as a fresh one."""
    import calibbev.engine.motion as motion
    from calibbev.data.ego_motion import sweep_motion_of

    calls = []
    real = motion.register_sweeps
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: calls.append(1) or real(a, b))
    rig = _dual_lidar_rig()
    cfg = SimConfig(lidar=BeamPattern.uniform(16, -30, 10, 0.8), camera_trigger="azimuth", rolling_sweep=True,
                    speed_mps=(10.0, 10.5), lidar_offset_ns={"lidar_front": 30_000_000})
    path = write_log(tmp_path / "dual_roll.mcap", rig, simulate(rig, 4, 5, cfg))
    got = list(iter_frames(open_log(path), rig))
    motion.fill_motion(got, "lidar_top", rig.base_T("lidar_top"), base_T=rig.base_T)
    assert len(calls) == 3  # the first frame has no sweep before it
    used = motion.fill_motion(got, "lidar_front", rig.base_T("lidar_front"), base_T=rig.base_T)
    assert len(calls) == 3 and used["deskewed"] == 3
    assert all(sweep_motion_of(g.meta, "lidar_front") is not None for g in got[1:])
    # the kept registration through another prior of the reference LiDAR: the step a fresh registration gives
    moved = rig.base_T("lidar_top") @ _offset(0.1, 0.0, 0.0, math.radians(2.0))
    other = rig.with_sensor_pose("lidar_top", moved, "prior")
    g = got[2]
    kept, _ = motion.frame_motion(g, "lidar_front", other.base_T("lidar_front"), base_T=other.base_T)
    assert len(calls) == 3
    fresh_frames = list(iter_frames(open_log(path), rig))
    fresh, _ = motion.frame_motion(fresh_frames[2], "lidar_front", other.base_T("lidar_front"), base_T=other.base_T)
    assert len(calls) == 4
    for c in kept:
        np.testing.assert_allclose(kept[c], fresh[c], atol=1e-9)
    # ... and fill_motion with that prior replaces what it derived through the first one, the sweep's motion too
    motion.fill_motion(got, "lidar_front", other.base_T("lidar_front"), base_T=other.base_T)
    motion.fill_motion(fresh_frames, "lidar_front", other.base_T("lidar_front"), base_T=other.base_T)
    assert len(calls) == 6  # only the fresh frames' two others were registered
    for c in kept:
        np.testing.assert_allclose(motion_of(g.meta, c, "lidar_front"), kept[c], atol=1e-9)
    np.testing.assert_allclose(sweep_motion_of(g.meta, "lidar_front")[0],
                               sweep_motion_of(fresh_frames[2].meta, "lidar_front")[0], atol=1e-9)
    # odometry only: what a registration gave is not kept as if the log had it
    assert motion.fill_motion(got, "lidar_front", rig.base_T("lidar_front"), mode="odometry",
                              base_T=rig.base_T) == {"no_odometry": 4, "not_deskewed": 4}
    assert all(motion_of(f.meta, "cam_front") is None for f in got)
    # a registration kept for another previous sweep is not reused
    g.meta[motion.REGISTRATION_KEY]["previous_ns"] -= 1
    motion.frame_motion(g, "lidar_front", rig.base_T("lidar_front"), base_T=rig.base_T)
    assert len(calls) == 7


def _surfaces(rng: np.random.Generator, features: bool) -> np.ndarray:
    """World points (n, 3) of a straight street seen along x: two uniform walls 4 m either side and the ground;
    with ``features``, also poles and boxes along it (what pins the motion along the street down)."""
    n = 40_000
    x = rng.uniform(-40, 40, n)
    side = rng.integers(0, 3, n)
    y = np.where(side == 0, -4.0, np.where(side == 1, 4.0, rng.uniform(-4, 4, n)))
    z = np.where(side == 2, -1.7, rng.uniform(-1.7, 3.0, n))
    pts = [np.c_[x, y, z]]
    if features:
        for k, px in enumerate(np.linspace(-35, 35, 9)):  # boxes against the walls, a pole beside each
            py = 3.2 if k % 2 else -3.2
            b = rng.uniform(-0.4, 0.4, (600, 3)) + np.array([px, py, -1.3])
            pts += [b, np.c_[np.full(300, px + 1.5), np.full(300, 0.5 * py), rng.uniform(-1.7, 3, 300)]]
    return np.concatenate(pts)


@pytest.mark.parametrize("features", [True, False])
def test_registration_in_a_street_of_uniform_walls_is_degenerate(features):
    """Two scans of a straight street 1 m apart along it: with poles and boxes GICP recovers the 1 m; between
    uniform walls nothing pins the motion along the street, and register_sweeps says so instead of returning the
    wrong step it converges to."""
    from calibbev.engine.motion import register_sweeps

    rng = np.random.default_rng(0)
    world = _surfaces(rng, features)
    prev = world[rng.choice(len(world), 30_000, replace=False)]
    cur = world[rng.choice(len(world), 30_000, replace=False)] - [1.0, 0.0, 0.0]  # seen from 1 m further on
    T, why = register_sweeps(prev, cur)
    if features:
        assert why == "ok" and T is not None
        np.testing.assert_allclose(T[:3, 3], [1.0, 0.0, 0.0], atol=0.03)
    else:
        assert (T, why) == (None, "registration_degenerate")
    assert register_sweeps(prev[:50], cur) == (None, "registration_failed")  # too few points


def test_cameras_away_from_the_sweep_without_a_known_motion_are_left_out(tmp_path, rig, monkeypatch):
    """A log without odometry whose registrations are degenerate: fill_motion counts it (and keeps why, so a second
    call does not register again), and the edge frames of those frames leave out every camera that fired away from
    the sweep's instant, keeping those at it; the first frame, with no sweep before it to register, keeps its
    cameras as before, and with the motion known nothing is left out."""
    import calibbev.engine.motion as motion
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY
    from calibbev.engine.edges import _views, edge_frames
    from calibbev.engine.motion import AT_SWEEP_NS, REGISTRATION_KEY, fill_motion

    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    path = write_log(tmp_path / "noodom.mcap", rig, simulate(rig, 4, 5, cfg))
    calls = []
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: calls.append(1) or (None, "registration_degenerate"))
    got = list(iter_frames(open_log(path), rig))
    L = rig.base_T("lidar_top")
    assert fill_motion(got, "lidar_top", L) == {"registration_degenerate": 3, "no_previous_sweep": 1}
    assert fill_motion(got, "lidar_top", L) == {"registration_degenerate": 3, "no_previous_sweep": 1}
    assert len(calls) == 3 and all(g.meta[REGISTRATION_KEY]["failure"] == "registration_degenerate"
                                   for g in got if PREVIOUS_SWEEP_KEY in g.meta)
    efs = edge_frames(rig, got, "lidar_top")
    for g, ef in zip(got[1:], efs[1:], strict=True):
        away = {c for c, im in g.images.items() if abs(im.stamp_ns - g.clouds["lidar_top"].stamp_ns) > AT_SWEEP_NS}
        assert away and set(ef.unmoved) == away and set(ef.maps) == set(g.images) - away and not ef.motion
    assert not efs[0].unmoved and set(efs[0].maps) == set(got[0].images)  # no registration tried: kept as it is
    views, frame_of = _views(rig, efs, [c.id for c in rig.cameras], L)
    assert all(v.camera_id not in efs[k].unmoved for v, k in zip(views, frame_of, strict=True))
    assert {v.camera_id for v, k in zip(views, frame_of, strict=True) if k == 0} == set(got[0].images)
    # the registration as it should be: every camera moved, none left out
    monkeypatch.undo()
    fresh = list(iter_frames(open_log(path), rig))
    assert fill_motion(fresh, "lidar_top", L) == {"registration": 3, "no_previous_sweep": 1}
    efs = edge_frames(rig, fresh, "lidar_top")
    assert not any(ef.unmoved for ef in efs)
    assert not any(ef.unmoved for ef in edge_frames(rig, fresh, "lidar_top", use_motion=False))


def test_the_engine_says_which_views_it_left_out_and_cannot_check_their_cameras(tmp_path, rig, monkeypatch,
                                                                                 tiny_checkpoint):
    """calibrate() on an azimuth-triggered log without odometry whose registrations are degenerate: the result's
    warnings say the registration was degenerate and how many views were left out, the prior is not moved by the
    rest, and a camera every one of whose views was left out is ``insufficient_data`` with the reason."""
    import calibbev.engine.motion as motion
    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model

    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth", speed_mps=(10.0, 10.5))
    source = McapSource(path=write_log(tmp_path / "deg.mcap", rig, simulate(rig, 4, 5, cfg)))
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: (None, "registration_degenerate"))
    opts = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10, overlays=False)
    (lr,) = calibrate(rig, source, opts, model=load_model(tiny_checkpoint)).lidars
    line = next(w for w in lr.warnings if w.startswith("ego-motion of the edge frames"))
    # every frame is registered, the first one forward to the next sweep, and every registration refused
    assert "registration degenerate 4" in line and "no previous sweep" not in line
    left = next(w for w in lr.warnings if w.startswith("ego-motion unknown for"))
    n_left, n_all = (int(x) for x in left.split()[3:6:2])
    assert 0 < n_left < n_all
    T, truth = np.array(lr.rig_T_lidar), rig.base_T("lidar_top")
    assert lr.verdict != "calibrated" or np.linalg.norm(T[:3, 3] - truth[:3, 3]) <= 0.05
    # the cameras away from the sweep have no view left, and say why; those at the sweep are checked
    out = [c for c in lr.cameras if c.status == "insufficient_data"]
    assert out and all("captured away from the sweep's instant" in c.message for c in out)
    assert {c.camera_id for c in lr.cameras} - {c.camera_id for c in out}
