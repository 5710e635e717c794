"""simulate(): determinism, motion between frames, stamps, metadata, several sensors, argument errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import matrix_to_euler_zyx
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SceneConfig, SimConfig
from calibbev.sim.primitives import Primitives
from calibbev.sim.scene import StreetScene
from calibbev.sim.simulate import render_frame, simulate

SMALL_LIDAR = BeamPattern.uniform(16, -30, 10, 0.8)


def small_rig(rig: Rig, scale: float = 0.25, **changes) -> Rig:
    """The same rig with images scaled down (every property here holds at any resolution)."""
    d = rig.to_dict()
    for s in d["sensors"]:
        it = s.get("intrinsics")
        if it:
            for k in ("fx", "fy", "cx", "cy"):
                it[k] *= scale
            it["width"] = round(it["width"] * scale)
            it["height"] = round(it["height"] * scale)
    d.update(changes)
    return Rig.parse(d)


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return small_rig(Rig.load(rigs_dir / "synthetic_surround6.json"))


CFG = SimConfig(lidar=SMALL_LIDAR)


def assert_frames_equal(a, b) -> None:
    assert a.timestamp_ns == b.timestamp_ns and a.index == b.index
    assert a.images.keys() == b.images.keys() and a.clouds.keys() == b.clouds.keys()
    for k in a.images:
        np.testing.assert_array_equal(a.images[k].image, b.images[k].image)
        assert a.images[k].stamp_ns == b.images[k].stamp_ns
    for k in a.clouds:
        np.testing.assert_array_equal(a.clouds[k].points, b.clouds[k].points)


def test_same_seed_is_bit_identical_and_prefix_stable(rig):
    a = list(simulate(rig, 3, 42, CFG))
    b = list(simulate(rig, 2, 42, CFG))
    for fa, fb in zip(a, b, strict=False):
        assert_frames_equal(fa, fb)
    assert a[2].meta["world_T_rig"] != a[1].meta["world_T_rig"]


def test_different_seed_different_scene(rig):
    a = next(simulate(rig, 1, 1, CFG))
    b = next(simulate(rig, 1, 2, CFG))
    diff = np.mean([np.abs(a.images[k].image.astype(int) - b.images[k].image).mean() for k in a.images])
    assert diff > 10
    assert len(a.clouds["lidar_top"]) != len(b.clouds["lidar_top"]) or not np.array_equal(
        a.clouds["lidar_top"].points, b.clouds["lidar_top"].points)


def test_blocks_do_not_depend_on_generation_order():
    s1, s2 = StreetScene(9), StreetScene(9)
    first = s1.block(3)
    for b in (-2, 7, 0):
        s2.block(b)
    second = s2.block(3)
    for name in ("center", "rot", "size", "color", "material"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert len(first) > 30
    assert (first.size > 0).all()


def test_trajectory_moves_forward_and_turns_with_the_road(rig):
    scene = StreetScene(3, SceneConfig(max_curve_amplitude_m=6.0))
    frames = list(simulate(rig, 4, 3, SimConfig(lidar=SMALL_LIDAR, frame_rate_hz=10.0)))
    poses = np.array([f.meta["world_T_rig"] for f in frames])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    traj = scene.trajectory
    for i, st in enumerate(steps):
        v = traj.speed(0.1 * i + 0.05)
        assert st == pytest.approx(0.1 * v, rel=0.05)
        assert 0.1 * 3.0 < st < 0.1 * 16.0
    yaw = matrix_to_euler_zyx(poses[:, :3, :3])[:, 2]
    assert np.abs(np.diff(yaw)).max() < math.radians(3)  # smooth
    assert np.abs(poses[:, 2, 3]).max() < 1e-9  # base frame on the ground
    # Over a long drive the heading changes (curved street) and the rig stays in its lane.
    yaws = [traj.yaw(t) for t in np.linspace(0, 60, 61)]
    s = [traj.s(t) for t in np.linspace(0, 60, 61)]
    lane = scene.layout.lanes()[scene.ego_lane][0]
    assert max(abs(v - lane) for v in s) < 0.5
    if scene.layout.curve:
        assert np.ptp(yaws) > math.radians(1)
    # Stamps: 10 Hz, cameras at the LiDAR stamp.
    stamps = [f.timestamp_ns for f in frames]
    assert np.all(np.diff(stamps) == 100_000_000)
    for f in frames:
        assert {im.stamp_ns for im in f.images.values()} == {f.timestamp_ns}
        assert f.clouds["lidar_top"].stamp_ns == f.timestamp_ns


def test_moving_cars_move_between_frames():
    scene = StreetScene(5, SceneConfig(traffic_density=1.0))
    a = scene.moving_cars(0.0, -50, 50)
    b = scene.moving_cars(0.1, -50, 50)
    assert len(a) > 20
    speeds = {round(lane.speed, 6) for lane in scene.lanes}
    # Every car body moved along x by its lane's speed * 0.1 s (up to the road's curvature).
    bodies_a = a.center[a.material == 3]
    bodies_b = b.center[b.material == 3]
    moved = np.linalg.norm(bodies_b[:, None, :2] - bodies_a[None, :, :2], axis=2).min(axis=1)  # nearest body at t=0
    inside = np.abs(bodies_b[:, 0]) < 45  # cars that were inside the window at t = 0 as well
    assert np.median(moved[inside]) > 0.15
    assert moved[inside].max() <= 0.1 * max(abs(v) for v in speeds) * 1.2 + 1e-6
    # The static blocks do not move.
    s0 = scene.primitives_near(np.zeros(2), 40, 0.0)
    s1 = scene.primitives_near(np.zeros(2), 40, 0.1)
    static0 = {tuple(np.round(c, 6)) for c in s0.center}
    static1 = {tuple(np.round(c, 6)) for c in s1.center}
    assert len(static0 & static1) > 0.6 * len(static0)


def test_the_ego_never_drives_through_anything():
    """Along the drive, no primitive (static or moving) has its centre or a corner inside the ego's footprint."""
    for seed in range(12):
        scene = StreetScene(seed, SceneConfig(traffic_density=1.0, lead_car_prob=1.0, parked_car_prob=1.0))
        for t in np.arange(0.0, 20.0, 0.5):
            T = scene.trajectory.pose(float(t))
            prims = scene.primitives_near(T[:2, 3], 15.0, float(t))
            pts = np.concatenate([prims.center[:, None, :], prims.corners()], axis=1).reshape(-1, 3)
            rig_pts = (pts - T[:3, 3]) @ T[:3, :3]  # world -> rig frame
            inside = (np.abs(rig_pts[:, 0] - 1.2) < 2.6) & (np.abs(rig_pts[:, 1]) < 1.1) & (rig_pts[:, 2] < 2.0)
            assert not inside.any(), f"seed {seed}, t = {t}: a primitive inside the ego's footprint"


def test_camera_offset_renders_at_the_camera_stamp(rig):
    cfg = SimConfig(lidar=SMALL_LIDAR, camera_offset_ns=20_000_000)
    f = list(simulate(rig, 2, 8, cfg))[1]
    assert all(im.stamp_ns == f.timestamp_ns + 20_000_000 for im in f.images.values())
    cam_pose = np.array(f.meta["camera_world_T_rig"])
    lidar_pose = np.array(f.meta["world_T_rig"])
    assert np.linalg.norm(cam_pose[:3, 3] - lidar_pose[:3, 3]) > 0.05  # the ego moved in 20 ms
    same = next(simulate(rig, 1, 8, SimConfig(lidar=SMALL_LIDAR)))
    assert "camera_world_T_rig" not in same.meta


def test_frame_metadata_and_gt_rig(rig):
    f = next(simulate(rig, 1, 4, SimConfig(lidar=SMALL_LIDAR, keep_depth=True)))
    assert f.gt_rig is rig
    f.check_against(rig)
    assert f.meta["scene_seed"] == 4 and f.meta["source"] == "calibbev.sim"
    assert np.array(f.meta["world_T_rig"]).shape == (4, 4)
    assert set(f.meta["depth"]) == {c.id for c in rig.cameras}
    pts = f.clouds["lidar_top"].points
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    assert len(pts) > 0.5 * 16 * 450


def test_several_lidars_and_cameras_with_patterns(rig):
    d = rig.to_dict()
    d["sensors"].append({"id": "lidar_front", "type": "lidar", "frame_id": "lidar_front",
                         "extrinsic": {"parent": "base_link", "translation": {"x": 3.5, "y": 0, "z": 0.6},
                                       "rotation": {"qw": 1, "qx": 0, "qy": 0, "qz": 0}}})
    two = Rig.parse(d)
    cfg = SimConfig(lidar=SMALL_LIDAR, lidar_patterns={"lidar_front": BeamPattern.uniform(4, -10, 5, 1.0)})
    f = next(simulate(two, 1, 6, cfg))
    assert set(f.clouds) == {"lidar_top", "lidar_front"}
    assert len(f.clouds["lidar_front"]) <= 4 * 360 < len(f.clouds["lidar_top"])
    assert len(f.images) == 6


def test_render_frame_on_explicit_pose(rig):
    scene = StreetScene(2)
    T = scene.trajectory.pose(1.0)
    a = render_frame(scene, rig, T, time_s=1.0, config=CFG, index=10)
    b = render_frame(scene, rig, T, time_s=1.0, config=CFG, index=10)
    assert_frames_equal(a, b)
    assert a.timestamp_ns == CFG.start_time_ns + 1_000_000_000
    with pytest.raises(BadInputError, match="4x4"):
        render_frame(scene, rig, np.eye(3), config=CFG)


def test_argument_errors(rig):
    for n, s in ((-1, 0), (2, -3), (1.5, 0), (True, 0)):
        with pytest.raises(BadInputError):
            simulate(rig, n, s)
    d = rig.to_dict()
    d["sensors"][0]["intrinsics"].update(distortion_model="plumb_bob", D=[0.1, 0, 0, 0, 0])
    with pytest.raises(UnsupportedFormatError, match=d["sensors"][0]["id"]):
        simulate(Rig.parse(d), 1, 0)
    with pytest.raises(BadInputError, match="dropout"):
        SimConfig(dropout=1.0)
    with pytest.raises(BadInputError, match="traffic_density"):
        SceneConfig(traffic_density=2.0)
    assert list(simulate(rig, 0, 0)) == []
    assert len(Primitives.empty()) == 0


@pytest.mark.parametrize(("field", "bad", "ok"), [
    ("frame_rate_hz", 0.05, 0.1), ("frame_rate_hz", 1001.0, 1000.0), ("speed_mps", (0.0, 5.0), (0.1, 5.0)),
    ("speed_mps", (10.0, 5.0), (5.0, 5.0)), ("speed_mps", (5.0, 41.0), (5.0, 40.0)), ("image_noise_std", -0.1, 0.0),
    ("exposure_jitter", -0.1, 0.0), ("white_balance_jitter", -1.0, 0.0), ("range_noise_m", -0.01, 0.0),
    ("dropout", -0.1, 0.0), ("dropout", 1.0, 0.99), ("camera_far_m", 1.0, 1.5), ("intensity_scale", 0.0, 255.0),
    ("intensity_falloff_m", 0.0, 1.0), ("ego_box_m", (0.0,) * 5, (0.0,) * 6),
])
def test_sim_config_range_checks(field, bad, ok):
    with pytest.raises(BadInputError, match=field):
        SimConfig(**{field: bad})
    assert getattr(SimConfig(**{field: ok}), field) == ok
    with pytest.raises(BadInputError, match=field):
        CFG.replace(**{field: bad})  # replace() is validated, unlike a bare copy


@pytest.mark.parametrize(("field", "bad", "ok"), [
    ("block_m", 9.9, 10.0), ("building_prob", 1.1, 1.0), ("parked_car_prob", -0.1, 0.0), ("lead_car_prob", 2.0, 1.0),
    ("tree_prob", -1.0, 0.0), ("traffic_density", 1.01, 1.0),
])
def test_scene_config_range_checks(field, bad, ok):
    with pytest.raises(BadInputError, match=field):
        SceneConfig(**{field: bad})
    assert getattr(SceneConfig(**{field: ok}), field) == ok
    with pytest.raises(BadInputError, match=field):
        SimConfig(scene={field: bad})


def test_sim_configs_are_frozen_and_round_trip():
    cfg = SimConfig(lidar=SMALL_LIDAR, lidar_patterns={"lidar_front": BeamPattern.uniform(4, -10, 5, 1.0)},
                    scene=SceneConfig(tree_prob=0.0), keep_depth=True)
    with pytest.raises(BadInputError, match="frozen"):
        cfg.dropout = 0.5
    with pytest.raises(BadInputError, match="frozen"):
        cfg.scene.tree_prob = 1.0
    assert cfg.dropout == 0.03 and cfg.scene.tree_prob == 0.0
    quiet = cfg.noiseless()
    assert (quiet.image_noise_std, quiet.exposure_jitter, quiet.white_balance_jitter, quiet.range_noise_m,
            quiet.dropout) == (0.0,) * 5
    assert quiet.replace(image_noise_std=cfg.image_noise_std, exposure_jitter=cfg.exposure_jitter,
                         white_balance_jitter=cfg.white_balance_jitter, range_noise_m=cfg.range_noise_m,
                         dropout=cfg.dropout) == cfg
    d = json.loads(json.dumps(cfg.to_dict()))  # the manifest's form
    assert d["speed_mps"] == [5.0, 12.0] and d["lidar_patterns"]["lidar_front"]["elevations_deg"][0] == -10.0
    back = SimConfig.from_dict(d)
    assert back == cfg and isinstance(back.lidar_patterns["lidar_front"], BeamPattern)
    assert back.pattern_for("lidar_front") == BeamPattern.uniform(4, -10, 5, 1.0)
    assert back.pattern_for("lidar_top") == SMALL_LIDAR
    assert hash(SceneConfig()) == hash(SceneConfig())  # every field is hashable

