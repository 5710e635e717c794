"""Rolling-shutter cameras: the rig's readout spec, the motion over a readout from odometry and from the frame's
other motion, the per-line motion the edge views give each sample (against a projection solved independently for
the instant of the line a point lands on), the simulator's banded rendering, and the edge objective on a rendered
rolling-shutter drive (modelling the readout makes the true rig fit better)."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from calibbev.data.ego_motion import (
    META_KEY,
    READOUT_MOTION_KEY,
    PoseTrack,
    readout_motion_of,
    readout_span_ns,
    readout_step,
)
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.edge_align import LidarEdges
from calibbev.engine.edges import EdgeFrame, _views
from calibbev.engine.motion import describe, fill_motion
from calibbev.engine.shutter import line_motion, line_offsets_s
from calibbev.errors import RigValidationError
from calibbev.geometry import axis_angle_to_matrix, se3_inverse
from calibbev.image_edges import edge_map
from calibbev.rig import Intrinsics, Rig, RollingShutter


def _arc(t: float, v: float = 15.0, w: float = 0.4) -> np.ndarray:
    """world_T_base of a vehicle on a circle: speed v (m/s), yaw rate w (rad/s), closed form."""
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, w * t]))
    T[:3, 3] = [v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), 0.0]
    return T


def _rolling_rig(readout_s: float = 0.04, stamp_at: float = 0.0, direction: str = "top_to_bottom") -> Rig:
    from tests.conftest import small_rig_dict

    d = small_rig_dict()
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["rolling_shutter"] = {"readout_s": readout_s, "stamp_at": stamp_at, "direction": direction}
    return Rig.parse(d)


def test_line_offsets_follow_the_readout_in_every_direction():
    W, H = 200, 100
    u = np.array([0.0, 199.0, 0.0, 199.0, 99.5, -50.0])
    v = np.array([0.0, 0.0, 99.0, 99.0, 49.5, 500.0])
    f_row = np.clip((v + 0.5) / H, 0, 1)  # share of the readout done when each line is read
    f_col = np.clip((u + 0.5) / W, 0, 1)
    for direction, f in (("top_to_bottom", f_row), ("bottom_to_top", 1 - f_row), ("left_to_right", f_col),
                         ("right_to_left", 1 - f_col)):
        for stamp_at in (0.0, 0.5, 1.0):
            rs = RollingShutter(readout_s=0.03, direction=direction, stamp_at=stamp_at)
            np.testing.assert_allclose(rs.line_offset_s(u, v, W, H), (f - stamp_at) * 0.03, atol=1e-12)
    rs = RollingShutter(readout_s=0.03)  # defaults: top to bottom, stamped at the middle line
    assert rs.direction == "top_to_bottom" and rs.stamp_at == 0.5
    np.testing.assert_allclose(rs.line_offset_s(np.zeros(2), np.array([-0.5, H - 0.5]), W, H), [-0.015, 0.015])


def test_the_rig_takes_a_readout_for_cameras_only_and_keeps_it_through_json():
    rig = _rolling_rig(0.025, 0.25, "bottom_to_top")
    back = Rig.parse(rig.model_dump_json())
    assert back.rolling_shutters == rig.rolling_shutters and len(back.rolling_shutters) == len(rig.cameras)
    assert back.rolling_shutters["cam_front"] == RollingShutter(readout_s=0.025, stamp_at=0.25,
                                                                direction="bottom_to_top")
    d = rig.model_dump()
    lidar = next(s for s in d["sensors"] if s["type"] == "lidar")
    lidar["rolling_shutter"] = {"readout_s": 0.03}
    with pytest.raises(RigValidationError, match="only a camera has a rolling_shutter"):
        Rig.parse(d)
    for bad in ({"readout_s": 0.0}, {"readout_s": -0.01}, {"readout_s": 0.5}, {"readout_s": 0.03, "stamp_at": 1.5},
                {"readout_s": 0.03, "direction": "diagonal"}, {"readout_s": 0.03, "line_delay": 1e-5}):
        d = rig.model_dump()
        next(s for s in d["sensors"] if s["type"] == "camera")["rolling_shutter"] = bad
        with pytest.raises(RigValidationError, match="rolling_shutter"):
            Rig.parse(d)


def test_the_motion_over_a_readout_from_odometry_is_the_tracks():
    track = PoseTrack()
    for k in range(0, 101):  # 100 Hz odometry over 1 s
        track.add(k * 10_000_000, _arc(k * 0.01))
    for stamp_at, span in ((0.0, 30_000_000), (0.5, 15_000_000), (0.8, -24_000_000), (1.0, -30_000_000)):
        rs = RollingShutter(readout_s=0.03, stamp_at=stamp_at)
        assert readout_span_ns(rs) == span
        step, d = readout_step(track, 400_000_000, rs)
        assert d == span
        want = se3_inverse(_arc(0.4 + span * 1e-9)) @ _arc(0.4)
        np.testing.assert_allclose(step, want, atol=2e-4)  # (the track interpolates 10 ms samples linearly)
    assert readout_step(track, 5_000_000_000, RollingShutter(readout_s=0.03)) is None  # beyond the track


def _frame_at(rig: Rig, t_s: float, offsets_s: dict[str, float], meta: dict) -> Frame:
    images = {c.id: CameraImage(np.zeros((c.intrinsics.height, c.intrinsics.width, 3), np.uint8),
                                round((t_s + offsets_s.get(c.id, 0.0)) * 1e9)) for c in rig.cameras}
    sweep = LidarSweep(np.zeros((10, 4), np.float32), round(t_s * 1e9))
    return Frame(timestamp_ns=round(t_s * 1e9), images=images, clouds={"lidar_top": sweep}, meta=meta)


def test_fill_motion_derives_each_readout_from_the_frames_odometry():
    rig = _rolling_rig(0.04, 0.0)
    lid = "lidar_top"
    t_s = 1.0
    offs = {c.id: -0.01 * k for k, c in enumerate(rig.cameras)}  # the last camera fires 50 ms before the sweep
    far = rig.cameras[-1].id
    motion = {c: (se3_inverse(_arc(t_s + o)) @ _arc(t_s)).tolist() for c, o in offs.items()}
    f = _frame_at(rig, t_s, offs, {META_KEY: motion})
    used = fill_motion([f], lid, rig.base_T(lid), "auto", shutters=rig.rolling_shutters)
    assert used["readout_odometry"] == len(rig.cameras) and used["odometry"] == 1
    for c in rig.rolling_shutters:
        step, d, source = readout_motion_of(f.meta, c)
        assert d == 40_000_000 and source == "odometry"
        # the velocity comes from the camera farthest from the sweep (50 ms), scaled to the 40 ms readout (the
        # screw scaled to first order in the yaw over the step: the 6 mm sideways of the arc are not kept)
        want = se3_inverse(_arc(t_s + 0.04)) @ _arc(t_s)
        np.testing.assert_allclose(step[:3, :3], want[:3, :3], atol=1e-9)
        assert step[0, 3] == pytest.approx(want[0, 3], abs=1e-3) and abs(step[1, 3] - want[1, 3]) < 0.012
    assert "readout motion from odometry 6" in describe(used)
    # a reader's own readout motion is kept as given
    given = {far: {"step": np.eye(4).tolist(), "dt_ns": 40_000_000, "source": "odometry"}}
    g = _frame_at(rig, t_s, offs, {META_KEY: motion, READOUT_MOTION_KEY: given})
    fill_motion([g], lid, rig.base_T(lid), "auto", shutters=rig.rolling_shutters)
    np.testing.assert_array_equal(readout_motion_of(g.meta, far)[0], np.eye(4))
    # cameras all at the sweep, no odometry, nothing to register: no readout motion, and the warning says so
    h = _frame_at(rig, t_s, {}, {})
    used = fill_motion([h], lid, rig.base_T(lid), "auto", shutters=rig.rolling_shutters)
    assert used["readout_none"] == len(rig.cameras) and READOUT_MOTION_KEY not in h.meta
    assert "none" in describe(used) and "taken as read at the image's stamp" in describe(used)
    assert describe(Counter({"at_sweep": 1})) is None


def _project(T: np.ndarray, K: np.ndarray, p: np.ndarray) -> np.ndarray:
    pc = p @ T[:3, :3].T + T[:3, 3]
    return np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]], axis=1)


@pytest.mark.parametrize("frame", ["base", "lidar"])
@pytest.mark.parametrize("alone", [False, True])
@pytest.mark.parametrize("stamp_at", [0.0, 0.5])
def test_each_sample_is_seen_at_its_lines_instant(alone, stamp_at, frame):
    """The views' projection of each sample equals the point seen from the rig at the instant of the line it lands
    on, found independently by iterating ``line -> instant -> pose -> line`` to its fixed point on a vehicle
    turning at 15 m/s; taking the image as captured at its stamp is pixels off. The motion may be known in the rig's
    frame or in the LiDAR's own (registered from its sweeps)."""
    rig = _rolling_rig(0.04, stamp_at)
    lid = "lidar_top"
    t_s, dt_c = 2.0, -0.03  # the camera fires 30 ms before the sweep
    cam = rig.sensor("cam_front_left")
    intr = cam.intrinsics
    c_T_base = se3_inverse(rig.base_T(cam.id))
    base_T_lidar = rig.base_T(lid)
    # static points around the camera's view, in the world; the LiDAR measured them at the sweep
    rng = np.random.default_rng(0)
    world_T_cam = _arc(t_s + dt_c) @ rig.base_T(cam.id)
    uv0 = rng.uniform([10, 10], [intr.width - 10, intr.height - 10], (300, 2))
    z = rng.uniform(4.0, 25.0, 300)
    p_cam = np.stack([(uv0[:, 0] - intr.cx) / intr.fx * z, (uv0[:, 1] - intr.cy) / intr.fy * z, z], axis=1)
    p_world = p_cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    lidar_T_world = se3_inverse(_arc(t_s) @ base_T_lidar)
    xyz = p_world @ lidar_T_world[:3, :3].T + lidar_T_world[:3, 3]
    # the truth: the instant of each point's line, by fixed-point iteration
    shutter = cam.rolling_shutter
    delta = np.zeros(len(xyz))
    for _ in range(20):
        uv = np.stack([_project(c_T_base @ se3_inverse(_arc(t_s + dt_c + d)), intr.K, p[None])[0]
                       for d, p in zip(delta, p_world, strict=True)])
        delta = shutter.line_offset_s(uv[:, 0], uv[:, 1], intr.width, intr.height)
    # the engine's views: the camera's motion and the readout's from the same closed-form drive
    M = se3_inverse(_arc(t_s + dt_c)) @ _arc(t_s)
    d_ns = readout_span_ns(shutter)
    t_c = t_s + dt_c
    readout = (se3_inverse(_arc(t_c + d_ns * 1e-9)) @ _arc(t_c), d_ns)
    emap = edge_map(np.zeros((intr.height, intr.width, 3), np.uint8))
    samples = LidarEdges(xyz, np.zeros(len(xyz), np.int64))
    if frame == "lidar":  # the same motions seen in the LiDAR's frame
        M = se3_inverse(base_T_lidar) @ M @ base_T_lidar
        readout = (se3_inverse(base_T_lidar) @ readout[0] @ base_T_lidar, readout[1])
    ef = EdgeFrame(samples, {cam.id: emap}, motion={cam.id: M}, motion_frame=frame, readout={cam.id: readout})
    (view,), _ = _views(rig, [ef], [cam.id], base_T_lidar, alone=alone)
    assert len(view.samples) == len(xyz)
    assert (view.sample_T is not None) == (frame == "base")  # (in the LiDAR's frame the samples themselves move)
    a_T_lidar = (c_T_base @ base_T_lidar) if alone else base_T_lidar
    sample_T = view.sample_T if view.sample_T is not None else np.broadcast_to(np.eye(4), (len(xyz), 4, 4))
    got = np.stack([_project(view.c_T_a @ sample_T[i] @ a_T_lidar, intr.K, view.samples.xyz[i:i + 1])[0]
                    for i in range(len(view.samples))])
    err = np.linalg.norm(got - uv, axis=1)
    assert err.max() < 0.2, err.max()
    # from another pose of the LiDAR (4° of tilt and 5 cm off), the view derives each sample's line again: its points
    # in the world are then others, and so are their lines' instants (in the rig's frame; a motion known in the
    # LiDAR's own frame would be another rig motion for another extrinsic, so it is checked at the build pose only)
    assert view.relinearise is not None
    xyz0, S0 = view.relinearise(a_T_lidar)  # (one more fixed-point step from the instants found there)
    assert (S0 is None) == (view.sample_T is None)
    S0 = S0 if S0 is not None else np.broadcast_to(np.eye(4), (len(xyz), 4, 4))
    again = np.stack([_project(view.c_T_a @ S0[i] @ a_T_lidar, intr.K, xyz0[i:i + 1])[0] for i in range(len(xyz))])
    assert np.linalg.norm(again - got, axis=1).max() < 0.05
    if frame == "base":
        pose2 = base_T_lidar.copy()
        pose2[:3, :3] = axis_angle_to_matrix(np.radians([3.0, 3.0, 0.0])) @ pose2[:3, :3]
        pose2[:3, 3] += [0.05, 0.0, 0.0]
        world2 = (_arc(t_s) @ pose2)
        p2 = xyz @ world2[:3, :3].T + world2[:3, 3]
        d2 = np.zeros(len(xyz))
        for _ in range(20):
            uv2 = np.stack([_project(c_T_base @ se3_inverse(_arc(t_s + dt_c + d)), intr.K, p[None])[0]
                            for d, p in zip(d2, p2, strict=True)])
            d2 = shutter.line_offset_s(uv2[:, 0], uv2[:, 1], intr.width, intr.height)
        a2 = (c_T_base @ pose2) if alone else pose2
        xyz2, S2 = view.relinearise(a2)
        S2 = S2 if S2 is not None else np.broadcast_to(np.eye(4), (len(xyz), 4, 4))
        got2 = np.stack([_project(view.c_T_a @ S2[i] @ a2, intr.K, xyz2[i:i + 1])[0] for i in range(len(xyz))])
        assert np.linalg.norm(got2 - uv2, axis=1).max() < 0.2
        stale = np.stack([_project(view.c_T_a @ sample_T[i] @ a2, intr.K, view.samples.xyz[i:i + 1])[0]
                          for i in range(len(xyz))])  # the samples derived at the first pose, seen from the second
        assert np.linalg.norm(stale - uv2, axis=1).max() > 1.0
    # the same camera as a global shutter: the image taken as captured at its stamp
    glob = EdgeFrame(samples, {cam.id: emap}, motion={cam.id: M}, motion_frame=frame)
    (gview,), _ = _views(rig, [glob], [cam.id], base_T_lidar, alone=alone)
    assert gview.sample_T is None
    still = _project(gview.c_T_a @ a_T_lidar, intr.K, gview.samples.xyz)
    assert np.linalg.norm(still - uv, axis=1).max() > 3.0


def test_line_offsets_are_read_in_the_raw_image_of_a_distorted_camera():
    import cv2

    intr = Intrinsics(width=400, height=300, fx=300.0, fy=300.0, cx=200.0, cy=150.0,
                      distortion_model="plumb_bob", D=[-0.3, 0.1, 0.0, 0.0, 0.0])
    rs = RollingShutter(readout_s=0.03, stamp_at=0.0)
    rng = np.random.default_rng(1)
    xyz = np.stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.4, 0.4, 50), np.ones(50)], axis=1) * 10.0
    got = line_offsets_s(rs, intr, np.eye(4), xyz)
    uv, _ = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.D))
    want = (np.clip((uv[:, 0, 1] + 0.5) / 300, 0, 1)) * 0.03
    np.testing.assert_allclose(got, want, atol=1e-9)
    pinhole = (np.clip((xyz[:, 1] / xyz[:, 2] * 300 + 150 + 0.5) / 300, 0, 1)) * 0.03
    assert np.abs(pinhole - want).max() > 5e-4  # the distortion moves some lines by more than 5 rows
    # behind the camera: the middle line's instant, not a number from a projection through the back
    assert line_offsets_s(rs, intr, np.eye(4), np.array([[0.0, 5.0, -3.0]]))[0] == pytest.approx(0.015)
    # line_motion: the readout's own step at its end, the identity at the stamp
    step = se3_inverse(_arc(0.03)) @ _arc(0.0)
    L = line_motion(step, 30_000_000, np.array([0.0, 0.03, 0.015]))
    np.testing.assert_allclose(L[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(L[1], step, atol=1e-9)
    np.testing.assert_allclose(L[2][:3, 3], step[:3, 3] / 2, atol=1e-3)


def test_a_frame_whose_cameras_fire_at_the_sweep_gets_its_readout_from_the_registration(monkeypatch):
    """Cameras triggered at the sweep need no motion of their own, but a rolling shutter's lines still move: the
    sweep is registered for the readout alone, through the prior, and derived again for another prior."""
    import calibbev.engine.motion as motion
    from calibbev.data.ego_motion import PREVIOUS_SWEEP_KEY

    rig = _rolling_rig(0.03, 0.0)
    lid = "lidar_top"
    f = _frame_at(rig, 1.0, {}, {})
    f.meta[PREVIOUS_SWEEP_KEY] = LidarSweep(np.zeros((10, 4), np.float32), f.timestamp_ns - 100_000_000)
    lp_T_lc = np.eye(4)
    lp_T_lc[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, -0.02]))
    lp_T_lc[:3, 3] = [-1.2, 0.05, 0.0]  # the LiDAR's step to the sweep 100 ms before
    calls = []
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: (calls.append(1), (lp_T_lc, "ok"))[1])
    for prior in (rig.base_T(lid), rig.base_T(lid) @ axis_angle_to_matrix_4(0.05)):
        used = fill_motion([f], lid, prior, "auto", shutters=rig.rolling_shutters)
        assert used["at_sweep"] == 1 and used["readout_registration"] == len(rig.cameras)
        step, d, source = readout_motion_of(f.meta, "cam_front")
        assert source == "registration" and d == 30_000_000
        # the rig's step through the prior, base(t_p)_T_base(t_s) over -100 ms, scaled to the 30 ms readout
        want = motion.scaled_motion(prior @ lp_T_lc @ se3_inverse(prior), 30e6 / -100e6)
        np.testing.assert_allclose(step, want, atol=1e-12)
    assert len(calls) == 1  # one registration, kept for the second prior


def axis_angle_to_matrix_4(yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, yaw]))
    return T


def test_a_rendered_rolling_shutter_drive_fits_the_true_rig_better_with_its_readout(tmp_path):
    """The simulator renders each band of lines from the rig's pose at its instant; read back from an MCAP log with
    odometry, each camera's readout motion equals the simulated drive's, and the edge objective at the true rig is
    lower with the per-line motion than with the images taken as captured at their stamps (stamped at the first
    line, 40 ms readout, 12 m/s), and the edge solution started at the true rig stays nearer to it."""
    from calibbev.data.mcap_frames import iter_frames
    from calibbev.data.mcap_log import open_log
    from calibbev.data.mcap_write import write_log
    from calibbev.edge_align import EdgeProblem
    from calibbev.engine.edges import edge_frames
    from calibbev.sim.config import SimConfig
    from calibbev.sim.scene import StreetScene
    from calibbev.sim.simulate import simulate

    rig = _rolling_rig(0.04, 0.0)
    lid = "lidar_top"
    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(12.0, 12.0))
    seed = 23
    path = write_log(tmp_path / "rs.mcap", rig, simulate(rig, 4, seed, cfg), odometry_frame="odom")
    frames = list(iter_frames(open_log(path), rig))
    traj = StreetScene(seed, cfg.scene, cfg.speed_mps).trajectory
    checked = 0
    for f in frames:
        for c, im in f.images.items():
            step, d, source = readout_motion_of(f.meta, c)
            assert d == 40_000_000 and source == "odometry"
            t_c = (im.stamp_ns - cfg.start_time_ns) * 1e-9
            want = se3_inverse(traj.pose(t_c + 0.04)) @ traj.pose(t_c)
            assert np.linalg.norm(step[:3, 3] - want[:3, 3]) < 0.01 and np.linalg.norm(step[:3, 3]) > 0.4
            checked += 1
    assert checked >= 3 * len(rig.cameras)
    with_lines = edge_frames(rig, frames, lid)
    assert all(set(ef.readout) == set(ef.maps) for ef in with_lines)
    truth = rig.base_T(lid)
    cams = [c.id for c in rig.cameras]
    costs, errs = {}, {}
    for name in ("lines", "stamp"):
        efs = with_lines if name == "lines" else [
            EdgeFrame(ef.samples, ef.maps, motion=ef.motion, motion_frame=ef.motion_frame, cloud=ef.cloud)
            for ef in with_lines]
        views, _ = _views(rig, efs, cams, truth)
        prob = EdgeProblem(views)
        c, n = prob.view_costs(truth, truth, 3.0)
        costs[name] = float(np.sum(c * n) / np.sum(n))
        d = se3_inverse(truth) @ prob.solve(truth).a_T_lidar
        errs[name] = float(np.linalg.norm(d[:3, 3]))
    assert costs["lines"] < 0.6 * costs["stamp"], costs  # (measured: 0.080 against 0.256; 9 mm against 0.26 m)
    assert errs["lines"] < errs["stamp"] and errs["lines"] < 0.05, errs
    # views built at a prior 3° off derive their lines again where the solver evaluates: the costs at the true rig
    # are those of views built there, and the solve from the prior ends where the one from the truth does
    prior = truth.copy()
    prior[:3, :3] = axis_angle_to_matrix(np.radians([2.0, -2.0, 1.0])) @ prior[:3, :3]
    at_prior = EdgeProblem(_views(rig, with_lines, cams, prior)[0])
    at_truth = EdgeProblem(_views(rig, with_lines, cams, truth)[0])
    c_truth = at_truth.view_costs(truth, truth, 3.0)[0]
    relin = abs(at_prior.view_costs(truth, truth, 3.0)[0] - c_truth).max()
    frozen = EdgeProblem([dataclasses.replace(v, relinearise=None) for v in _views(rig, with_lines, cams, prior)[0]])
    stale = abs(frozen.view_costs(truth, truth, 3.0)[0] - c_truth).max()
    assert relin < 1e-3 and stale > 10 * relin, (relin, stale)  # (measured: 0.0003 against 0.2)
    sol = at_prior.solve(prior).a_T_lidar
    assert np.linalg.norm((se3_inverse(truth) @ sol)[:3, 3]) < 0.05


def test_an_hd_rig_processed_at_half_resolution_keeps_its_readout_and_lines():
    """The working resolution scales the intrinsics; a line's share of the image, and so its instant, is the same."""
    from calibbev.data.image_scale import reductions_for, working_rig

    d = _rolling_rig(0.03, 0.0).model_dump()
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["intrinsics"].update(width=1920, height=1080, fx=1200.0, fy=1200.0, cx=959.5, cy=539.5)
    rig = Rig.model_validate(d)
    work = working_rig(rig, reductions_for(rig, 1280))
    assert work.rolling_shutters == rig.rolling_shutters and work.cameras[0].intrinsics.width == 960
    xyz = np.array([[0.3, -0.4, 5.0], [-1.0, 0.8, 9.0]])
    full = line_offsets_s(rig.rolling_shutters["cam_front"], rig.cameras[0].intrinsics, np.eye(4), xyz)
    half = line_offsets_s(work.rolling_shutters["cam_front"], work.cameras[0].intrinsics, np.eye(4), xyz)
    np.testing.assert_allclose(half, full, atol=1e-12)
