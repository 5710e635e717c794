"""Deskewing rolling sweeps: a known rolling motion undone to within the simulator's sector residual, the rig's motion
over each sweep from the log's odometry and from registration (frame meta, counts, the result's ego-motion line),
and the engine on a short rolling log with odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from calibbev import geometry as g
from calibbev.data.ego_motion import SWEEP_MOTION_KEY, sweep_motion_of
from calibbev.data.frame import LidarSweep
from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_write import write_log
from calibbev.engine.motion import describe, deskew, deskewed_sweep, fill_motion, scaled_motion
from calibbev.errors import BadInputError, ShapeError
from calibbev.geometry import axis_angle_to_matrix, se3_inverse
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SceneConfig, SimConfig
from calibbev.sim.lidar import cast_lidar, cast_lidar_rolling
from calibbev.sim.scene import StreetScene
from calibbev.sim.simulate import simulate

PERIOD_NS = 100_000_000
SMALL_LIDAR = BeamPattern.uniform(16, -30, 10, 0.8)


def _turning(start: np.ndarray, v: float = 12.0, w: float = 0.3):
    """``world_T_rig(t)``: from ``start`` (the rig's pose at t = 0) on a circle at speed v, yaw rate w."""

    def pose(t: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, w * t]))
        T[:3, 3] = [v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), 0.0]
        return start @ T

    return pose


def test_scaled_motion_takes_an_array_of_fractions():
    step = _turning(np.eye(4))(-0.1)
    f = np.array([0.0, 0.25, -1.0, 1.0])
    many = scaled_motion(step, f)
    assert many.shape == (4, 4, 4)
    for k, x in enumerate(f):
        np.testing.assert_allclose(many[k], scaled_motion(step, float(x)), atol=1e-12)


def test_deskew_undoes_a_known_rolling_motion():
    """A rolling sweep of a static street at 12 m/s while turning at 0.3 rad/s, deskewed with the rig's step over
    the sweep at constant velocity: every point lands where the street is seen from the stamp's pose (within the
    simulator's 1 cm sector residual plus the constant-velocity chord), and the deskewed sweep overlays the
    non-rolling sweep cast at the stamp."""
    rig = Rig.load("rigs/synthetic_surround6.json")
    B = rig.base_T("lidar_top")
    scene = StreetScene(4, SceneConfig(traffic_density=0.0, lead_car_prob=0.0), (10.0, 12.0))
    pose = _turning(scene.trajectory.pose(0.0))
    pat = SimConfig().lidar
    ts = 0.0
    roll = cast_lidar_rolling(scene, pose, B, pat, stamp_s=ts, period_ns=PERIOD_NS)
    step = se3_inverse(pose(ts - 0.1)) @ pose(ts)  # base(t_s - T)_T_base(t_s)
    fixed = deskew(roll.points, roll.time_ns, B, step, -PERIOD_NS)
    assert fixed.dtype == np.float32 and np.array_equal(fixed[:, 3], roll.points[:, 3])
    # where each return is (the pose it was cast from) seen from the LiDAR at the stamp
    truth = np.empty((len(roll.points), 3))
    for t_cast in np.unique(roll.cast_time_ns):
        sel = roll.cast_time_ns == t_cast
        s_T_c = se3_inverse(pose(ts) @ B) @ pose(ts + t_cast * 1e-9) @ B
        truth[sel] = roll.points[sel, :3] @ s_T_c[:3, :3].T + s_T_c[:3, 3]
    err = np.linalg.norm(fixed[:, :3] - truth, axis=1)
    skew = np.linalg.norm(roll.points[:, :3] - truth, axis=1)
    assert np.percentile(err, 99) < 0.015 and err.max() < 0.03, np.percentile(err, [50, 99, 100])
    assert skew.max() > 1.0 and np.median(skew) > 0.3  # what was undone
    # against the sweep a non-rolling LiDAR measures at the stamp: the deskewed points lie on its surfaces (the
    # distance to the plane through the 8 nearest of its points; the two sample the surfaces at other places)
    still = cast_lidar(scene, pose(ts) @ B, pat, time_s=ts).points[:, :3].astype(np.float64)
    tree = cKDTree(still)

    def to_surface(q: np.ndarray) -> np.ndarray:
        q = q[np.linalg.norm(q, axis=1) < 25].astype(np.float64)  # where the sweep is dense enough to compare
        d, idx = tree.query(q, k=8)
        q, nb = q[d[:, -1] < 0.5], still[idx[d[:, -1] < 0.5]]
        c = nb.mean(axis=1)
        normal = np.linalg.eigh(np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None]))[1][:, :, 0]
        return np.abs(np.einsum("ni,ni->n", q - c, normal))

    d_fixed, d_skew = np.percentile(to_surface(fixed[:, :3]), 90), np.percentile(to_surface(roll.points[:, :3]), 90)
    assert d_fixed < 0.02 and d_skew > 5 * d_fixed, (d_fixed, d_skew)


def test_deskew_refuses_what_it_cannot_use():
    pts = np.ones((3, 4), np.float32)
    with pytest.raises(ShapeError, match="3 points and 2 times"):
        deskew(pts, np.zeros(2, np.int64), np.eye(4), np.eye(4), -PERIOD_NS)
    with pytest.raises(BadInputError, match="step_dt_ns"):
        deskew(pts, np.zeros(3, np.int64), np.eye(4), np.eye(4), 0)


@pytest.fixture(scope="module")
def rig():
    from tests.conftest import small_rig_dict

    return Rig.parse(small_rig_dict())


@pytest.fixture(scope="module")
def rolling(rig):
    cfg = SimConfig(lidar=SMALL_LIDAR, camera_trigger="azimuth", rolling_sweep=True, speed_mps=(10.0, 10.5))
    return list(simulate(rig, 4, 5, cfg))


def _trajectory():
    cfg = SimConfig(speed_mps=(10.0, 10.5))
    return StreetScene(5, cfg.scene, cfg.speed_mps).trajectory  # the drive of the `rolling` frames


def test_odometry_gives_each_rolling_sweep_the_motion_over_it(tmp_path, rig, rolling):
    L = rig.base_T("lidar_top")
    log = open_log(write_log(tmp_path / "odom.mcap", rig, rolling, odometry_frame="odom"))
    got = list(iter_frames(log, rig))
    assert len(got) == 4 and log.sync_report.frames_with_sweep_motion == 4
    traj = _trajectory()
    for gf in got:
        step, d, source = sweep_motion_of(gf.meta, "lidar_top")
        # the far end of the sweep: where it began (its first column, or the first that returned)
        assert source == "odometry" and -PERIOD_NS <= d < -0.99 * PERIOD_NS
        t = (gf.timestamp_ns - SimConfig().start_time_ns) * 1e-9
        want = se3_inverse(traj.pose(t + d * 1e-9)) @ traj.pose(t)
        np.testing.assert_allclose(step, want, atol=1e-5)
    used = fill_motion(got, "lidar_top", L)
    assert used == {"odometry": 4, "deskewed": 4}
    line = describe(used)
    assert line is not None and "odometry 4" in line and "deskewed 4" in line
    sweep = deskewed_sweep(got[2], "lidar_top", L)
    assert isinstance(sweep, LidarSweep) and len(sweep) == len(got[2].clouds["lidar_top"])
    assert not sweep.time_ns.any()  # every point now at the stamp
    rec = got[2].meta["deskewed"]["lidar_top"]
    assert rec["source"] == "odometry" and rec["points"] == len(sweep) and 0.5 < rec["max_shift_m"] < 1.5
    # off: nothing about the sweeps is counted; a sweep without times is not deskewed
    assert fill_motion(got, "lidar_top", L, deskew=False) == {"odometry": 4}
    plain = got[0]
    plain.clouds["lidar_top"] = LidarSweep(plain.clouds["lidar_top"].points, plain.timestamp_ns)
    assert deskewed_sweep(plain, "lidar_top", L) is None


def test_registration_gives_the_motion_over_the_sweep_without_odometry(tmp_path, rig, rolling):
    """Without /tf the step to the previous sweep (registered as measured: both skewed alike) deskews the sweep;
    the first frame has no sweep before it and is not deskewed."""
    L = rig.base_T("lidar_top")
    got = list(iter_frames(open_log(write_log(tmp_path / "noodom.mcap", rig, rolling)), rig))
    assert all(SWEEP_MOTION_KEY not in gf.meta for gf in got)
    used = fill_motion(got, "lidar_top", L)
    assert used == {"registration": 3, "no_previous_sweep": 1, "deskewed": 3, "not_deskewed": 1}
    assert "not deskewed 1" in describe(used) and "its points stay at their own instants" in describe(used)
    traj = _trajectory()
    for gf in got[1:]:
        step, d, source = sweep_motion_of(gf.meta, "lidar_top")
        assert source == "registration" and d == -PERIOD_NS  # the step to the previous sweep
        t = (gf.timestamp_ns - SimConfig().start_time_ns) * 1e-9
        want = se3_inverse(traj.pose(t - 0.1)) @ traj.pose(t)
        assert np.linalg.norm(step[:3, 3] - want[:3, 3]) < 0.05, (step[:3, 3], want[:3, 3])
        assert g.rotation_geodesic_deg(step, want) < 0.2
    bare = list(iter_frames(open_log(tmp_path / "noodom.mcap"), rig))
    assert fill_motion(bare, "lidar_top", L, mode="odometry") == {"no_odometry": 4, "not_deskewed": 4}


def test_a_rolling_sweep_is_deskewed_even_when_the_cameras_fire_at_its_stamp(tmp_path, rig):
    cfg = SimConfig(lidar=SMALL_LIDAR, rolling_sweep=True, speed_mps=(10.0, 10.5))  # cameras at the stamp
    frames = list(simulate(rig, 2, 6, cfg))
    got = list(iter_frames(open_log(write_log(tmp_path / "s.mcap", rig, frames, odometry_frame="odom")), rig))
    used = fill_motion(got, "lidar_top", rig.base_T("lidar_top"))
    assert used == {"at_sweep": 2, "deskewed": 2}  # the sweep's start is in /tf even for the first frame
    assert "deskewed 2" in describe(used)
    assert describe(fill_motion(got, "lidar_top", rig.base_T("lidar_top"), deskew=False)) is None


def test_deskewed_edge_frames_fit_the_true_rig_better(tmp_path, rig):
    """The edge frames of a rolling, azimuth-triggered log at 10-12 m/s with odometry: with the sweeps deskewed the
    edge cost at the true rig is lower, and the edge solution started there stays there; without, it walks off."""
    from calibbev.edge_align import EdgeProblem
    from calibbev.engine.edges import _views, edge_frames

    cfg = SimConfig(camera_trigger="azimuth", rolling_sweep=True, speed_mps=(10.0, 12.0))
    path = write_log(tmp_path / "m.mcap", rig, simulate(rig, 4, 21, cfg), odometry_frame="odom")
    frames = list(iter_frames(open_log(path), rig))
    truth = rig.base_T("lidar_top")
    cost, moved = {}, {}
    for desk in (True, False):
        efs = edge_frames(rig, frames, "lidar_top", deskew=desk)
        views, _ = _views(rig, efs, [c.id for c in rig.cameras], truth)
        prob = EdgeProblem(views)
        c, n = prob.view_costs(truth, truth, 3.0)
        cost[desk] = float(np.sum(c * n) / np.sum(n))
        sol = prob.solve(truth).a_T_lidar
        moved[desk] = (g.rotation_geodesic_deg(sol, truth), float(np.linalg.norm(sol[:3, 3] - truth[:3, 3])))
    assert all("deskewed" in f.meta for f in frames)
    assert cost[True] < 0.95 * cost[False], cost
    assert moved[True][0] < 0.1 and moved[True][1] < 0.02, moved
    assert moved[False][0] > 2 * moved[True][0] or moved[False][1] > 0.05, moved


def test_each_edge_sample_keeps_its_instant_and_moves_through_the_pose_solved_for(tmp_path, rig, rolling):
    """timed_samples on a rolling sweep with a prior 5° / 0.25 m off: a sample that is one of the sweep's returns
    keeps where the LiDAR measured it, its ``xyz`` is that return deskewed through the prior, and its motion after any
    pose X puts it where deskewing through X itself puts the return (X · deskew(p; X) = motion · X · p): the solve
    deskews through the pose it is at. A sample between two returns takes the instant of one of them."""
    from calibbev.data.perturb import offset_pose
    from calibbev.edge_align import LidarEdges
    from calibbev.engine.motion import timed_samples

    got = list(iter_frames(open_log(write_log(tmp_path / "inst.mcap", rig, rolling, odometry_frame="odom")), rig))
    truth = rig.base_T("lidar_top")
    prior = truth @ offset_pose(5.0, 0.25, np.random.default_rng(1))
    fill_motion(got, "lidar_top", prior)
    f = got[2]
    raw = f.clouds["lidar_top"]
    pts = raw.points[:, :3].astype(np.float64)
    step, d, _ = sweep_motion_of(f.meta, "lidar_top")
    idx = np.random.default_rng(2).choice(len(pts), 500, replace=False)
    samples = LidarEdges(pts[idx], np.zeros(500, np.uint8))
    out = timed_samples(f, "lidar_top", samples, prior)
    assert out.measured.shape == (500, 3) and out.motion.shape == (500, 4, 4)
    np.testing.assert_array_equal(out.measured, samples.xyz)
    np.testing.assert_allclose(out.xyz, deskew(pts[idx], raw.time_ns[idx], prior, step, d), atol=1e-9)
    for X in (truth, prior, truth @ offset_pose(3.0, 0.3, np.random.default_rng(3))):
        want = deskew(pts[idx], raw.time_ns[idx], X, step, d) @ X[:3, :3].T + X[:3, 3]
        Xp = out.measured @ X[:3, :3].T + X[:3, 3]
        moved = np.einsum("nij,nj->ni", out.motion[:, :3, :3], Xp) + out.motion[:, :3, 3]
        np.testing.assert_allclose(moved, want, atol=1e-6)
    # the prior's deskew seen from a pose 5° away is off by centimetres at these ranges: what moving per sample fixes
    wrong = out.xyz @ truth[:3, :3].T + truth[:3, 3]
    right = deskew(pts[idx], raw.time_ns[idx], truth, step, d) @ truth[:3, :3].T + truth[:3, 3]
    assert np.percentile(np.linalg.norm(wrong - right, axis=1), 90) > 0.02
    # halfway between a return and its nearest neighbour (a sample between two returns): the instant of one of the two
    pair = cKDTree(pts).query(pts[idx], k=2)[1][:, 1]
    mid = timed_samples(f, "lidar_top", LidarEdges(0.5 * (pts[idx] + pts[pair]), np.zeros(500, np.uint8)), prior)

    def stamp_shift(t):  # the translation of base(t_s)_T_base(t_i) for returns at times t
        M = scaled_motion(step, t.astype(np.float64) / d)
        return -np.einsum("nji,nj->ni", M[:, :3, :3], M[:, :3, 3])

    gap = np.minimum(np.linalg.norm(mid.motion[:, :3, 3] - stamp_shift(raw.time_ns[idx]), axis=1),
                     np.linalg.norm(mid.motion[:, :3, 3] - stamp_shift(raw.time_ns[pair]), axis=1))
    assert gap.max() < 1e-9
    # nothing to time: a sweep without times, a frame without the motion over it, no samples
    assert timed_samples(f, "lidar_top", samples.subset(np.zeros(500, bool)), prior).measured is None
    bare = got[0]
    bare.meta.pop(SWEEP_MOTION_KEY, None)
    assert timed_samples(bare, "lidar_top", samples, prior) is samples
    plain = got[1]
    plain.clouds["lidar_top"] = LidarSweep(plain.clouds["lidar_top"].points, plain.timestamp_ns)
    assert timed_samples(plain, "lidar_top", samples, prior) is samples


def test_edge_frames_from_a_prior_5_degrees_off_fit_the_true_rig_as_well_as_from_the_true_rig(tmp_path, rig):
    """Edge frames of a rolling, azimuth-triggered log with odometry, built through a prior 5° / 0.25 m off: with the
    edges of the sweep as measured, each sample moved through the pose solved for (per_sample, the default), the
    solution started at the true rig lands where it does when the frames are built through the true rig (the prior
    enters only the cameras' visibility test); with the samples of the sweep deskewed through the prior it walks off
    several times farther."""
    from calibbev.data.perturb import offset_pose
    from calibbev.edge_align import EdgeProblem
    from calibbev.engine.edges import _views, edge_frames

    cfg = SimConfig(camera_trigger="azimuth", rolling_sweep=True, speed_mps=(10.0, 12.0))
    path = write_log(tmp_path / "p.mcap", rig, simulate(rig, 4, 21, cfg), odometry_frame="odom")
    truth = rig.base_T("lidar_top")
    prior_rig = rig.with_sensor_pose("lidar_top", truth @ offset_pose(5.0, 0.25, np.random.default_rng(4)), "prior")
    moved = {}
    for name, built_on, per_sample in (("true rig", rig, True), ("per sample", prior_rig, True),
                                       ("through the prior", prior_rig, False)):
        frames = list(iter_frames(open_log(path), rig))
        fill_motion(frames, "lidar_top", built_on.base_T("lidar_top"))
        efs = edge_frames(built_on, frames, "lidar_top", per_sample=per_sample)
        assert all((ef.samples.motion is not None) == per_sample for ef in efs)
        views, _ = _views(rig, efs, [c.id for c in rig.cameras], truth)
        assert all((v.sample_T is not None) == per_sample for v in views)
        sol = EdgeProblem(views).solve(truth).a_T_lidar
        moved[name] = (g.rotation_geodesic_deg(sol, truth), float(np.linalg.norm(sol[:3, 3] - truth[:3, 3])))
    assert moved["per sample"][0] < 0.1 and moved["per sample"][1] < 0.015, moved
    assert abs(moved["per sample"][1] - moved["true rig"][1]) < 0.003, moved
    assert moved["through the prior"][1] > 3 * moved["per sample"][1], moved


def test_motion_registered_from_the_lidars_own_sweeps_moves_the_samples_in_its_frame(tmp_path, rig, rolling):
    """Without odometry the motion comes from registering the LiDAR's own sweeps: known in the LiDAR's frame, it is
    applied before the pose, so the edge frames are the same whatever prior they are built through (the samples
    deskewed in the LiDAR's frame, each camera's motion lidar(t_c)_T_lidar(t_s)); composed with the true pose it is
    the rig's motion derived through the true extrinsic (frame_motion), which the prior's differs from by
    centimetres."""
    from calibbev.data.perturb import offset_pose
    from calibbev.engine.edges import edge_frames
    from calibbev.engine.motion import frame_motion

    truth = rig.base_T("lidar_top")
    prior_rig = rig.with_sensor_pose("lidar_top", truth @ offset_pose(5.0, 0.25, np.random.default_rng(6)), "prior")
    path = write_log(tmp_path / "own.mcap", rig, rolling)  # no /tf
    built = {}
    for name, r in (("truth", rig), ("prior", prior_rig)):
        frames = list(iter_frames(open_log(path), rig))
        fill_motion(frames, "lidar_top", r.base_T("lidar_top"))
        built[name] = (frames, edge_frames(r, frames, "lidar_top"))
    frames, efs = built["prior"]
    assert [ef.motion_frame for ef in efs] == ["base", "lidar", "lidar", "lidar"]  # the first: no sweep before it
    for k in (1, 2, 3):
        a, b = built["truth"][1][k], efs[k]
        np.testing.assert_allclose(a.samples.xyz, b.samples.xyz, atol=1e-9)
        assert a.samples.motion is None and b.samples.motion is None  # exact at the stamp: nothing per sample
        assert a.motion.keys() == b.motion.keys() == set(frames[k].images)
        through_truth, _ = frame_motion(frames[k], "lidar_top", truth)
        through_prior, _ = frame_motion(frames[k], "lidar_top", prior_rig.base_T("lidar_top"))
        worst = 0.0
        for c, A in b.motion.items():
            np.testing.assert_allclose(A, a.motion[c], atol=1e-12)
            # c_T_base · X · lidar(t_c)_T_lidar(t_s) = c_T_base · base(t_c)_T_base(t_s) [through X] · X
            np.testing.assert_allclose(truth @ A, through_truth[c] @ truth, atol=2e-4)
            worst = max(worst, float(np.linalg.norm((through_prior[c] @ truth - truth @ A)[:3, 3])))
        assert worst > 0.01  # what the rig's motion through a 5° prior is off by, for the camera farthest in time
    # the views the solve sees: the samples moved in the LiDAR's frame, the camera's rig pose alone
    from calibbev.engine.edges import _views

    views, frame_of = _views(rig, efs, [c.id for c in rig.cameras], truth)
    for v, k in zip(views, frame_of, strict=True):
        if k == 0:
            continue
        np.testing.assert_allclose(v.c_T_a, se3_inverse(rig.base_T(v.camera_id)), atol=1e-12)
        seen = efs[k].visible[v.camera_id]
        A = efs[k].motion[v.camera_id]
        np.testing.assert_allclose(v.samples.xyz, efs[k].samples.xyz[seen] @ A[:3, :3].T + A[:3, 3], atol=1e-9)
    # without per-sample motion the old path: the rig's motion through the prior
    frames = list(iter_frames(open_log(path), rig))
    fill_motion(frames, "lidar_top", prior_rig.base_T("lidar_top"))
    assert {ef.motion_frame for ef in edge_frames(prior_rig, frames, "lidar_top", per_sample=False)} == {"base"}


@pytest.mark.slow
def test_the_engine_reports_deskewing_a_short_rolling_log(tmp_path, rig, tiny_checkpoint):
    """calibrate() on a short rolling log with odometry: every edge frame is deskewed (the ego-motion line says so),
    and the true rig is not moved away; with deskew off the line says nothing about the sweeps."""
    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model

    cfg = SimConfig(camera_trigger="azimuth", rolling_sweep=True, speed_mps=(10.0, 10.5))
    source = McapSource(path=write_log(tmp_path / "roll.mcap", rig, simulate(rig, 4, 21, cfg),
                                       odometry_frame="odom"))
    model = load_model(tiny_checkpoint)
    opts = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10, overlays=False)
    for desk in (True, False):
        (lr,) = calibrate(rig, source, opts.replace(deskew=desk), model=model).lidars
        line = next(w for w in lr.warnings if w.startswith("ego-motion"))
        assert "odometry 4" in line and (("rolling sweeps (per-point times) deskewed 4" in line) == desk), line
        T, truth = np.array(lr.rig_T_lidar), rig.base_T("lidar_top")
        assert lr.verdict != "calibrated" or (g.rotation_geodesic_deg(T, truth) <= 0.4
                                              and np.linalg.norm(T[:3, 3] - truth[:3, 3]) <= 0.05)


def test_fill_motion_registers_a_frame_once_over_repeated_calls(tmp_path, rig, rolling, monkeypatch):
    """The network's frames and the edge frames overlap: the second fill_motion on a frame reads the motion the first
    put in its meta instead of registering again, and counts the same."""
    import calibbev.engine.motion as motion

    calls = []
    real = motion.register_sweeps
    monkeypatch.setattr(motion, "register_sweeps", lambda a, b: calls.append(len(b)) or real(a, b))
    got = list(iter_frames(open_log(write_log(tmp_path / "once.mcap", rig, rolling)), rig))
    L = rig.base_T("lidar_top")
    first = fill_motion(got, "lidar_top", L)
    assert len(calls) == 3  # the first frame has no sweep before it
    steps = [sweep_motion_of(f.meta, "lidar_top") for f in got]
    again = fill_motion(got, "lidar_top", L)
    assert again == first and len(calls) == 3
    for f, s in zip(got, steps, strict=True):
        got_s = sweep_motion_of(f.meta, "lidar_top")
        assert (s is None) == (got_s is None)
        if s is not None:
            np.testing.assert_array_equal(s[0], got_s[0])


def _in_image(rig, cam_id: str, points_lidar: np.ndarray) -> np.ndarray:
    """Which points (LiDAR frame, at the true rig) fall inside the camera's image."""
    cam = rig.sensor(cam_id)
    T = se3_inverse(rig.base_T(cam_id)) @ rig.base_T("lidar_top")
    pc = points_lidar[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    uv = pc @ cam.intrinsics.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uv[:, 0] / z, uv[:, 1] / z
    return (z > 1.0) & (u >= 0) & (u < cam.intrinsics.width) & (v >= 0) & (v < cam.intrinsics.height)


def test_the_network_sees_each_point_at_the_instant_of_the_camera_that_sees_it(tmp_path, rig, rolling):
    """A rolling sweep with azimuth-triggered cameras and odometry: a point that exactly one camera sees (where the
    point is at that camera's instant) ends where a LiDAR at the rig's pose then would have measured it, computed
    from the drive's own trajectory: ``lidar_T_base · world_T_base(t_c)⁻¹ · world_T_base(t_p) · base_T_lidar · p``."""
    from calibbev.engine.motion import sweep_at_cameras

    got = list(iter_frames(open_log(write_log(tmp_path / "cams.mcap", rig, rolling, odometry_frame="odom")), rig))
    L = rig.base_T("lidar_top")
    assert fill_motion(got, "lidar_top", L)["deskewed"] == 4
    traj = _trajectory()
    t0 = SimConfig().start_time_ns

    def at(points: np.ndarray, t_from: np.ndarray, t_to: float) -> np.ndarray:  # exact, point by point
        out = np.empty((len(points), 3))
        for i, (p, t) in enumerate(zip(points[:, :3].astype(np.float64), t_from, strict=True)):
            M = se3_inverse(L) @ se3_inverse(traj.pose(t_to)) @ traj.pose(t) @ L
            out[i] = M[:3, :3] @ p + M[:3, 3]
        return out

    checked = 0
    for f in got[1:3]:
        sweep = f.clouds["lidar_top"]
        moved = sweep_at_cameras(f, "lidar_top", rig)
        assert moved is not None and moved.shape == sweep.points.shape
        np.testing.assert_array_equal(moved[:, 3], sweep.points[:, 3])  # intensity kept
        some = np.arange(3, len(sweep), 5)  # a subset moves as in the whole sweep
        np.testing.assert_array_equal(sweep_at_cameras(f, "lidar_top", rig, index=some), moved[some])
        sub = np.arange(0, len(sweep), 7)
        t_p = (sweep.stamp_ns + sweep.time_ns[sub] - t0) * 1e-9
        want = {c.id: at(sweep.points[sub], t_p, (f.images[c.id].stamp_ns - t0) * 1e-9) for c in rig.cameras}
        seen = {c: _in_image(rig, c, w) for c, w in want.items()}
        count = sum(m.astype(int) for m in seen.values())
        for c, w in want.items():
            one = seen[c] & (count == 1)
            np.testing.assert_allclose(moved[sub[one], :3], w[one], atol=5e-3)
            checked += int(one.sum())
    assert checked > 500
    # with deskew off, the points are taken to be at the stamp: each moves by its camera's motion alone
    f = got[2]
    sweep = f.clouds["lidar_top"]
    off = sweep_at_cameras(f, "lidar_top", rig, deskew=False)
    t_s = np.full(len(sweep), (sweep.stamp_ns - t0) * 1e-9)
    sub = np.arange(0, len(sweep), 11)
    want = {c.id: at(sweep.points[sub], t_s[sub], (f.images[c.id].stamp_ns - t0) * 1e-9) for c in rig.cameras}
    seen = {c: _in_image(rig, c, w) for c, w in want.items()}
    count = sum(m.astype(int) for m in seen.values())
    one = seen["cam_front"] & (count == 1)
    assert one.sum() > 50
    np.testing.assert_allclose(off[sub[one], :3], want["cam_front"][one], atol=5e-3)


def test_cameras_at_the_stamp_see_the_sweep_deskewed_and_a_still_sweep_as_it_is(tmp_path, rig):
    from calibbev.engine.motion import sweep_at_cameras

    L = rig.base_T("lidar_top")
    cfg = SimConfig(lidar=SMALL_LIDAR, rolling_sweep=True, speed_mps=(10.0, 10.5))  # cameras at the stamp
    got = list(iter_frames(open_log(write_log(tmp_path / "s.mcap", rig, simulate(rig, 2, 6, cfg),
                                              odometry_frame="odom")), rig))
    fill_motion(got, "lidar_top", L)
    for f in got:
        np.testing.assert_array_equal(sweep_at_cameras(f, "lidar_top", rig), deskewed_sweep(f, "lidar_top", L).points)
        assert sweep_at_cameras(f, "lidar_top", rig, deskew=False) is None
    still = list(simulate(rig, 2, 6, SimConfig(lidar=SMALL_LIDAR, speed_mps=(10.0, 10.5))))
    fill_motion(still, "lidar_top", L)
    assert all(sweep_at_cameras(f, "lidar_top", rig) is None for f in still)


def test_the_network_input_takes_the_moved_points(tmp_path, rig, rolling, tiny_checkpoint):
    """calibrate()'s network input: the sampled points are the moved rows of the sweep (the same seeded sample as
    without), the frame itself is unchanged; with ego-motion off the network reads the sweep as measured."""
    from calibbev.engine import CalibrationOptions, load_model
    from calibbev.engine.calibrate import Timings, _network_motion, _Run
    from calibbev.engine.inference import prepare
    from calibbev.engine.motion import sweep_at_cameras

    got = list(iter_frames(open_log(write_log(tmp_path / "net.mcap", rig, rolling, odometry_frame="odom")), rig))
    raw = {id(f): f.clouds["lidar_top"].points.copy() for f in got}
    lm = load_model(tiny_checkpoint)

    def run_with(**kw):
        return _Run(lm, rig, CalibrationOptions(**kw), None, None, None, Timings())

    assert _network_motion(run_with(), got, "lidar_top") is None  # the default: the points as measured
    move = _network_motion(run_with(network_points="at_cameras"), got, "lidar_top")
    inputs = prepare(lm, rig, got, "lidar_top", 0, move=move)
    plain = prepare(lm, rig, got, "lidar_top", 0)
    for x, p, f in zip(inputs, plain, got, strict=True):
        assert x.frame is f and f.clouds["lidar_top"].time_ns is not None
        np.testing.assert_array_equal(f.clouds["lidar_top"].points, raw[id(f)])
        idx = x.pf.point_indices["lidar_top"]
        np.testing.assert_array_equal(idx, p.pf.point_indices["lidar_top"])
        want = sweep_at_cameras(f, "lidar_top", rig)[idx]
        np.testing.assert_allclose(x.pf.points["lidar_top"], want)
        L = rig.base_T("lidar_top")  # the sample's points are in the rig frame, through the prior
        np.testing.assert_allclose(x.sample.points[:, :3], want[:, :3].astype(np.float64) @ L[:3, :3].T + L[:3, 3],
                                   atol=1e-4)
        np.testing.assert_allclose(p.pf.points["lidar_top"], raw[id(f)][idx])
        assert np.abs(want[:, :3] - raw[id(f)][idx, :3]).max() > 0.05
    assert _network_motion(run_with(network_points="at_cameras", ego_motion="off"), got, "lidar_top") is None
