"""calibbev.rig_formats: round trips per format, the conventions of each file (checked against scipy as an independent
oracle), and broken inputs (every import raises a calibbev error with a clear message, never a bare exception)."""

from __future__ import annotations

import copy
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibbev.errors import (
    BadInputError,
    CalibBEVError,
    CorruptFileError,
    NotFoundError,
    RigValidationError,
    UnsupportedFormatError,
)
from calibbev.geometry import VOL_R_RIG, make_se3, quat_to_matrix
from calibbev.rig import Extrinsic, Intrinsics, Rig, Sensor, StaticFrame
from calibbev.rig_formats import FORMATS, export_rig, get_format, import_rig, rig_from_transforms, transforms_from_rig
from calibbev.rig_formats.autoware import CAMERA_LINK_T_OPTICAL
from calibbev.rig_formats.nuscenes import DEFAULT_IMAGE_SIZE

RIGS_DIR = Path(__file__).resolve().parents[2] / "rigs"
EXAMPLE_PATHS = sorted(p for p in RIGS_DIR.glob("*.json") if p.name != "rig.schema.json")
EXAMPLES = {p.stem: Rig.load(p) for p in EXAMPLE_PATHS}
BASE_R_OPTICAL = VOL_R_RIG.T  # an optical camera looking along base +x
TOL = 1e-9
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ----------------------------------------------------------------------------------------------------------------------
# Rig builders and comparisons
# ----------------------------------------------------------------------------------------------------------------------

#: Distortion kinds; the "lossy_" ones cannot be written by Kalibr/koide (non-zero k3 or k4..k6).
DISTORTIONS = ("none", "plumb_bob4", "plumb_bob5", "equidistant", "lossy_plumb_bob5", "lossy_plumb_bob8")
PORTABLE = DISTORTIONS[:4]


def _distortion(kind: str, rng: np.random.Generator) -> tuple[str, list[float]]:
    coeffs = lambda n: [float(v) for v in rng.uniform(-0.2, 0.2, n)]  # noqa: E731
    if kind == "none":
        return "none", []
    if kind == "plumb_bob4":
        return "plumb_bob", coeffs(4)
    if kind == "plumb_bob5":
        return "plumb_bob", [*coeffs(4), 0.0]
    if kind == "equidistant":
        return "equidistant", coeffs(4)
    if kind == "lossy_plumb_bob5":
        return "plumb_bob", coeffs(5)
    return "plumb_bob", coeffs(8)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_se3(quat_to_matrix(q / np.linalg.norm(q)), rng.uniform(-3.0, 3.0, 3))


def make_rig(seed: int, n_cams: int, n_lidars: int, nested: bool, distortions: list[str]) -> Rig:
    """A random rig: random poses and intrinsics; ``nested`` adds a static ``mount`` frame and lets sensors hang off
    the mount or off earlier sensors."""
    rng = np.random.default_rng(seed)
    parents = ["base_link"]
    frames = []
    if nested:
        frames.append(StaticFrame(frame_id="mount", extrinsic=Extrinsic.from_matrix("base_link", _random_pose(rng))))
        parents.append("mount")
    sensors = []
    for i in range(n_lidars):
        parent = parents[int(rng.integers(len(parents)))]
        sensors.append(Sensor(id=f"lidar{i}", type="lidar", frame_id=f"lidar{i}", topic=f"/lidar{i}/points",
                              extrinsic=Extrinsic.from_matrix(parent, _random_pose(rng), "measured")))
        if nested:
            parents.append(f"lidar{i}")
    for i in range(n_cams):
        parent = parents[int(rng.integers(len(parents)))]
        w, h = int(rng.integers(64, 4000)), int(rng.integers(64, 3000))
        model, D = _distortion(distortions[i % len(distortions)], rng)
        intr = Intrinsics(width=w, height=h, fx=float(rng.uniform(100, 3000)), fy=float(rng.uniform(100, 3000)),
                          cx=float(rng.uniform(0, w)), cy=float(rng.uniform(0, h)), distortion_model=model, D=D)
        sensors.append(Sensor(id=f"cam{i}", type="camera", frame_id=f"cam{i}_optical", topic=f"/cam{i}/image",
                              intrinsics=intr, extrinsic=Extrinsic.from_matrix(parent, _random_pose(rng), "cad")))
        if nested:
            parents.append(f"cam{i}_optical")
    return Rig(name=f"random-{seed}", sensors=sensors, frames=frames)


@st.composite
def rigs(draw: st.DrawFn, nested: bool | None = None, distortions: tuple[str, ...] = DISTORTIONS,
         min_cams: int = 1, min_lidars: int = 0) -> Rig:
    n_cams = draw(st.integers(min_cams, 4))
    n_lidars = draw(st.integers(max(min_lidars, 1 if n_cams == 0 else 0), 2))
    return make_rig(
        seed=draw(st.integers(0, 2**32 - 1)),
        n_cams=n_cams,
        n_lidars=n_lidars,
        nested=draw(st.booleans()) if nested is None else nested,
        distortions=draw(st.lists(st.sampled_from(distortions), min_size=1, max_size=4)),
    )


def simple_rig(*sensors: Sensor, frames: tuple[StaticFrame, ...] = ()) -> Rig:
    return Rig(name="hand", sensors=list(sensors), frames=list(frames))


def camera(sensor_id: str, base_T_cam: np.ndarray, parent: str = "base_link", **intr: Any) -> Sensor:
    intrinsics = Intrinsics(**{"width": 640, "height": 480, "fx": 500.0, "fy": 501.0, "cx": 320.0, "cy": 240.0,
                               **intr})
    return Sensor(id=sensor_id, type="camera", frame_id=f"{sensor_id}_optical", topic=f"/{sensor_id}/image",
                  intrinsics=intrinsics, extrinsic=Extrinsic.from_matrix(parent, base_T_cam))


def lidar(sensor_id: str, base_T_lidar: np.ndarray, parent: str = "base_link") -> Sensor:
    return Sensor(id=sensor_id, type="lidar", frame_id=sensor_id, extrinsic=Extrinsic.from_matrix(parent, base_T_lidar))


def yaw(deg: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    return make_se3(Rotation.from_euler("z", deg, degrees=True).as_matrix(), np.array(t))


def assert_pose(actual: np.ndarray, expected: np.ndarray, what: str = "") -> None:
    np.testing.assert_allclose(actual, expected, rtol=0, atol=TOL, err_msg=what)


def assert_same_intrinsics(a: Intrinsics, b: Intrinsics) -> None:
    """Equal as a lens model: sizes, K, distortion family, coefficients up to trailing zeros."""
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=0, atol=TOL)
    family = lambda i: "equidistant" if i.distortion_model == "equidistant" else "pinhole"  # noqa: E731
    assert family(a) == family(b)
    padded = lambda i: np.pad(np.array(i.D, dtype=float), (0, 8 - len(i.D)))  # noqa: E731
    np.testing.assert_allclose(padded(a), padded(b), rtol=0, atol=1e-12)


def perturbed(rig: Rig, sensor_ids: list[str], seed: int = 0) -> Rig:
    """``rig`` with the given sensors moved (and cameras' intrinsics changed) at random."""
    rng = np.random.default_rng(seed)
    for sid in sensor_ids:
        rig = rig.with_sensor_pose(sid, _random_pose(rng), "prior")
        s = rig.sensor(sid)
        if s.intrinsics is not None:
            intr = s.intrinsics.model_copy(update={"fx": s.intrinsics.fx * 1.1, "cx": s.intrinsics.cx + 3.0})
            rig = rig.replace_sensor(s.model_copy(update={"intrinsics": intr}))
    return rig


def all_rigs() -> list[tuple[str, Rig]]:
    return [*EXAMPLES.items(), *((f"random{i}", make_rig(i, 3, 2, i % 2 == 1, list(PORTABLE))) for i in range(4))]


RIG_PARAMS = pytest.mark.parametrize(("label", "rig"), all_rigs(), ids=[label for label, _ in all_rigs()])

# ----------------------------------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------------------------------


def test_registry_lists_every_format() -> None:
    assert set(FORMATS) == {"calibbev", "tf_static", "urdf", "nuscenes", "kalibr", "autoware", "koide"}
    assert get_format("urdf").import_ is None


def test_unknown_format_is_unsupported() -> None:
    rig = EXAMPLES["kitti_2011_09_26"]
    with pytest.raises(UnsupportedFormatError, match=r"unknown rig format 'dbc'.*known: calibbev"):
        export_rig(rig, "dbc")
    with pytest.raises(UnsupportedFormatError, match="unknown rig format"):
        import_rig("{}", "dbc")


def test_import_of_export_only_format_is_unsupported() -> None:
    text = export_rig(EXAMPLES["kitti_2011_09_26"], "urdf")
    with pytest.raises(UnsupportedFormatError, match="'urdf' is export-only"):
        import_rig(text, "urdf")


def test_bad_options_are_bad_input() -> None:
    rig = EXAMPLES["kitti_2011_09_26"]
    with pytest.raises(BadInputError, match=r"kalibr export: .*unexpected keyword.*options: camera_ids"):
        export_rig(rig, "kalibr", base_rig=rig)
    with pytest.raises(BadInputError, match=r"koide import: .*base_rig"):
        import_rig(export_rig(rig, "koide"), "koide")
    with pytest.raises(BadInputError, match="base_rig must be a calibbev Rig"):
        import_rig(export_rig(rig, "koide"), "koide", base_rig=rig.to_dict())
    with pytest.raises(BadInputError, match="needs a calibbev Rig"):
        export_rig(rig.to_dict(), "urdf")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------------
# calibbev (native)
# ----------------------------------------------------------------------------------------------------------------------


def assert_same_json(a: Any, b: Any, where: str = "rig") -> None:
    """Equal JSON trees, floats within 1e-15 (Rig.parse renormalises quaternions, which may move the last bit)."""
    if isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-15, abs=1e-15), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            assert_same_json(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_json(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@RIG_PARAMS
def test_native_round_trip_is_lossless(label: str, rig: Rig) -> None:
    assert_same_json(import_rig(export_rig(rig, "calibbev"), "calibbev").to_dict(), rig.to_dict())


@FAST
@given(rigs())
def test_native_round_trip_random(rig: Rig) -> None:
    assert_same_json(import_rig(export_rig(rig, "calibbev").encode(), "calibbev").to_dict(), rig.to_dict())


# ----------------------------------------------------------------------------------------------------------------------
# tf_static
# ----------------------------------------------------------------------------------------------------------------------


def _tf_hints(rig: Rig) -> dict[str, Any]:
    return {"sensor_types": {s.frame_id: s.type for s in rig.sensors},
            "intrinsics": {s.frame_id: s.intrinsics for s in rig.cameras}}


def _check_tf_round_trip(rig: Rig, back: Rig) -> None:
    assert back.base_frame == rig.base_frame
    assert sorted(back.frame_ids) == sorted(rig.frame_ids)
    for frame in rig.frame_ids:
        assert_pose(back.base_T(frame), rig.base_T(frame), frame)
    for s in rig.sensors:
        b = back.sensor(s.frame_id)  # ids of imported sensors are their frame ids
        assert b.type == s.type
        assert b.extrinsic.parent == s.extrinsic.parent
        assert b.intrinsics == s.intrinsics
    assert {f.frame_id for f in back.frames} == {f.frame_id for f in rig.frames}


@RIG_PARAMS
def test_tf_static_round_trip(label: str, rig: Rig) -> None:
    back = import_rig(export_rig(rig, "tf_static"), "tf_static", **_tf_hints(rig))
    _check_tf_round_trip(rig, back)
    assert all(s.extrinsic.source == "prior" for s in back.sensors)


@FAST
@given(rigs())
def test_tf_static_round_trip_random(rig: Rig) -> None:
    _check_tf_round_trip(rig, rig_from_transforms(transforms_from_rig(rig), **_tf_hints(rig)))


def test_tf_static_writes_ros_xyzw_quaternions() -> None:
    rig = simple_rig(lidar("lidar", yaw(90.0, (1.0, 2.0, 3.0))), lidar("lidar60", yaw(60.0)))
    msg = json.loads(export_rig(rig, "tf_static", stamp_ns=1_500_000_000))
    tf90, tf60 = msg["transforms"]
    assert tf90["header"] == {"stamp": {"sec": 1, "nanosec": 500_000_000}, "frame_id": "base_link"}
    assert tf90["child_frame_id"] == "lidar"
    assert tf90["transform"]["translation"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    rot = tf90["transform"]["rotation"]
    assert list(rot) == ["x", "y", "z", "w"]
    np.testing.assert_allclose([rot["x"], rot["y"], rot["z"], rot["w"]], [0, 0, math.sqrt(0.5), math.sqrt(0.5)],
                               atol=1e-12)
    # 60° tells w from z: w = cos 30° > z = sin 30°; scipy's from_quat is scalar-last, as ROS.
    r60 = tf60["transform"]["rotation"]
    np.testing.assert_allclose([r60["z"], r60["w"]], [0.5, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat([r60[k] for k in "xyzw"]).as_matrix(), yaw(60.0)[:3, :3],
                               atol=1e-12)


def _tf(parent: str, child: str, xyz: tuple[float, ...] = (0.0, 0.0, 0.0),
        xyzw: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)) -> dict[str, Any]:
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": parent}, "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", xyz, strict=True)),
                          "rotation": dict(zip("xyzw", xyzw, strict=True))}}


CAMERA_INFO = {"width": 640, "height": 480, "distortion_model": "plumb_bob", "d": [0.1, -0.05, 0.001, 0.002, 0.0],
               "k": [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]}


def test_tf_static_hints_camera_info_and_static_frames() -> None:
    transforms = [_tf("base_link", "sensor_kit", (1.0, 0.0, 2.0)),
                  _tf("sensor_kit", "cam_optical", (0.1, 0.0, 0.0), (-0.5, 0.5, -0.5, 0.5)),
                  _tf("sensor_kit", "os_lidar", (0.0, 0.0, 0.03), (0.0, 0.0, 1.0, 0.0))]
    rig = rig_from_transforms(transforms, sensor_types={"os_lidar": "lidar"},
                              intrinsics={"cam_optical": CAMERA_INFO}, name="kit")
    assert rig.base_frame == "base_link" and rig.name == "kit"
    assert [f.frame_id for f in rig.frames] == ["sensor_kit"]
    cam = rig.sensor("cam_optical")  # a frame with intrinsics is a camera without a type hint
    assert cam.type == "camera" and cam.extrinsic.parent == "sensor_kit"
    assert cam.intrinsics == Intrinsics(width=640, height=480, fx=500.0, fy=501.0, cx=320.0, cy=240.0,
                                        distortion_model="plumb_bob", D=[0.1, -0.05, 0.001, 0.002, 0.0])
    # (-0.5, 0.5, -0.5, 0.5) xyzw is the optical frame of a camera looking along +x.
    assert_pose(rig.base_T("cam_optical")[:3, :3], BASE_R_OPTICAL)
    assert_pose(rig.T("sensor_kit", "os_lidar"), yaw(180.0, (0.0, 0.0, 0.03)))
    ros1 = {"width": 640, "height": 480, "K": CAMERA_INFO["k"], "D": [], "distortion_model": ""}
    rig1 = rig_from_transforms(transforms, intrinsics={"cam_optical": ros1})
    assert rig1.sensor("cam_optical").intrinsics.distortion_model == "none"  # type: ignore[union-attr]
    assert rig1.frame_ids == ["base_link", "cam_optical", "sensor_kit", "os_lidar"]


def test_tf_static_base_frame_cuts_a_forest() -> None:
    transforms = [_tf("map", "odom"), _tf("base_footprint", "base_link", (0.0, 0.0, 0.3)),
                  _tf("base_link", "lidar", (1.0, 0.0, 1.8)), _tf("odom", "other_lidar")]
    with pytest.raises(BadInputError, match=r"2 trees \(roots: base_footprint, map\); pass base_frame"):
        rig_from_transforms(transforms, sensor_types={"lidar": "lidar"})
    rig = rig_from_transforms(transforms, base_frame="base_link", sensor_types={"lidar": "lidar"})
    assert rig.frame_ids == ["base_link", "lidar"]
    assert_pose(rig.base_T("lidar"), make_se3(np.eye(3), np.array([1.0, 0.0, 1.8])))
    with pytest.raises(BadInputError, match="'other_lidar' is not below the base frame 'base_link'"):
        rig_from_transforms(transforms, base_frame="base_link", sensor_types={"other_lidar": "lidar"})


def test_tf_static_repeated_transform_keeps_the_last() -> None:
    transforms = [_tf("base_link", "lidar", (1.0, 0.0, 0.0)), _tf("base_link", "lidar", (2.0, 0.0, 0.0))]
    rig = rig_from_transforms(transforms, sensor_types={"lidar": "lidar"})
    assert rig.base_T("lidar")[0, 3] == 2.0


# ----------------------------------------------------------------------------------------------------------------------
# URDF
# ----------------------------------------------------------------------------------------------------------------------


def urdf_base_T(text: str) -> dict[str, np.ndarray]:
    """Parse URDF text independently (scipy for the fixed-axis rpy) -> link -> ``root_T_link``."""
    robot = ET.fromstring(text)
    links = [link.get("name") for link in robot.findall("link")]
    joints = {}
    for joint in robot.findall("joint"):
        assert joint.get("type") == "fixed"
        origin = joint.find("origin")
        xyz = [float(v) for v in origin.get("xyz").split()]  # type: ignore[union-attr]
        rpy = [float(v) for v in origin.get("rpy").split()]  # type: ignore[union-attr]
        parent_T_child = make_se3(Rotation.from_euler("xyz", rpy).as_matrix(), np.array(xyz))  # extrinsic xyz
        joints[joint.find("child").get("link")] = (joint.find("parent").get("link"), parent_T_child)  # type: ignore
    roots = [link for link in links if link not in joints]
    assert len(roots) == 1

    def base_T(link: str) -> np.ndarray:
        if link == roots[0]:
            return np.eye(4)
        parent, parent_T_child = joints[link]
        return base_T(parent) @ parent_T_child

    return {link: base_T(link) for link in links}


@RIG_PARAMS
def test_urdf_parses_back_to_the_same_poses(label: str, rig: Rig) -> None:
    text = export_rig(rig, "urdf")
    assert text.startswith('<?xml version="1.0"?>')
    poses = urdf_base_T(text)
    assert set(poses) == set(rig.frame_ids)
    for frame, base_T in poses.items():
        assert_pose(base_T, rig.base_T(frame), frame)


@FAST
@given(rigs())
def test_urdf_random(rig: Rig) -> None:
    poses = urdf_base_T(export_rig(rig, "urdf", robot_name="r"))
    for frame in rig.frame_ids:
        assert_pose(poses[frame], rig.base_T(frame), frame)


def test_urdf_optical_camera_rpy() -> None:
    rig = simple_rig(camera("front", make_se3(BASE_R_OPTICAL, np.array([1.0, 0.0, 1.5]))))
    origin = ET.fromstring(export_rig(rig, "urdf")).find("joint/origin")
    assert origin.get("xyz") == "1.0 0.0 1.5"  # type: ignore[union-attr]
    np.testing.assert_allclose([float(v) for v in origin.get("rpy").split()],  # type: ignore[union-attr]
                               [-math.pi / 2, 0.0, -math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("pitch_deg", [90.0, -90.0, 90.0 - 1e-6, 45.0])
@pytest.mark.parametrize("fmt", ["urdf", "autoware"])
def test_rpy_formats_survive_gimbal_lock(fmt: str, pitch_deg: float) -> None:
    R = Rotation.from_euler("xyz", [20.0, pitch_deg, -30.0], degrees=True).as_matrix()
    rig = simple_rig(lidar("lidar", make_se3(R, np.array([1.0, 2.0, 3.0]))),
                     camera("cam", make_se3(R @ BASE_R_OPTICAL, np.zeros(3))))
    if fmt == "urdf":
        poses = urdf_base_T(export_rig(rig, "urdf"))
        back = {"lidar": poses["lidar"], "cam": poses["cam_optical"]}
    else:
        out = import_rig(export_rig(rig, "autoware"), "autoware", base_rig=perturbed(rig, rig.sensor_ids))
        back = {s: out.base_T(s) for s in ("lidar", "cam")}
    # 1e-6 degrees from gimbal lock roll and yaw are conditioned like 1 / cos(pitch) ~ 6e7: allow 1e-7.
    for sid, base_T in back.items():
        np.testing.assert_allclose(base_T, rig.base_T(sid), rtol=0, atol=1e-7, err_msg=sid)


# ----------------------------------------------------------------------------------------------------------------------
# nuScenes
# ----------------------------------------------------------------------------------------------------------------------


def _check_nuscenes(rig: Rig, back: Rig) -> None:
    assert back.base_frame == rig.base_frame
    assert back.sensor_ids == rig.sensor_ids
    for s in rig.sensors:
        b = back.sensor(s.id)
        assert b.type == s.type and b.extrinsic.parent == rig.base_frame and b.extrinsic.source == "calibrated"
        assert_pose(back.base_T(s.id), rig.base_T(s.id), s.id)
        if s.intrinsics is not None:
            assert b.intrinsics is not None
            np.testing.assert_allclose(b.intrinsics.K, s.intrinsics.K, rtol=0, atol=TOL)
            assert (b.intrinsics.width, b.intrinsics.height) == (s.intrinsics.width, s.intrinsics.height)


def _sizes(rig: Rig) -> dict[str, tuple[int, int]]:
    return {c.id: (c.intrinsics.width, c.intrinsics.height) for c in rig.cameras}  # type: ignore[union-attr]


@RIG_PARAMS
def test_nuscenes_round_trip(label: str, rig: Rig) -> None:
    text = export_rig(rig, "nuscenes", drop_distortion=True)
    _check_nuscenes(rig, import_rig(text, "nuscenes", image_sizes=_sizes(rig), base_frame=rig.base_frame))


@FAST
@given(rigs(distortions=("none",)))
def test_nuscenes_round_trip_random(rig: Rig) -> None:
    _check_nuscenes(rig, import_rig(export_rig(rig, "nuscenes"), "nuscenes", image_sizes=_sizes(rig)))


def test_nuscenes_writes_wxyz_and_deterministic_tokens() -> None:
    rig = simple_rig(lidar("LIDAR_TOP", yaw(60.0, (0.9, 0.0, 1.8))), camera("CAM_FRONT", yaw(0.0)))
    text = export_rig(rig, "nuscenes")
    assert text == export_rig(rig, "nuscenes")
    data = json.loads(text)
    lidar_rec, cam_rec = data["calibrated_sensor"]
    np.testing.assert_allclose(lidar_rec["rotation"], [math.sqrt(3) / 2, 0.0, 0.0, 0.5], atol=1e-12)  # w first
    assert lidar_rec["translation"] == [0.9, 0.0, 1.8]
    assert lidar_rec["camera_intrinsic"] == []
    assert cam_rec["camera_intrinsic"] == [[500.0, 0.0, 320.0], [0.0, 501.0, 240.0], [0.0, 0.0, 1.0]]
    tokens = [r["token"] for r in data["sensor"]] + [r["token"] for r in data["calibrated_sensor"]]
    assert len(set(tokens)) == 4 and all(len(t) == 32 and int(t, 16) >= 0 for t in tokens)
    assert [r["sensor_token"] for r in data["calibrated_sensor"]] == [r["token"] for r in data["sensor"]]
    assert [(r["channel"], r["modality"]) for r in data["sensor"]] == [("LIDAR_TOP", "lidar"), ("CAM_FRONT", "camera")]
    renamed = json.loads(export_rig(rig.model_copy(update={"name": "other"}), "nuscenes"))
    assert renamed["sensor"][0]["token"] != data["sensor"][0]["token"]


def test_nuscenes_defaults_size_and_skips_radar() -> None:
    data = json.loads(export_rig(EXAMPLES["nuscenes_n015"], "nuscenes"))
    data["sensor"].append({"token": "r" * 32, "channel": "RADAR_FRONT", "modality": "radar"})
    data["calibrated_sensor"].append({"token": "c" * 32, "sensor_token": "r" * 32, "translation": [3.4, 0, 0.5],
                                      "rotation": [1, 0, 0, 0], "camera_intrinsic": []})
    rig = import_rig(json.dumps(data), "nuscenes", name="n015")
    assert "RADAR_FRONT" not in rig.sensor_ids and rig.name == "n015"
    cam = rig.sensor("CAM_FRONT").intrinsics
    assert cam is not None and (cam.width, cam.height) == DEFAULT_IMAGE_SIZE == (1600, 900)


def test_nuscenes_refuses_distortion_unless_dropped() -> None:
    rig = simple_rig(camera("CAM", yaw(0.0), distortion_model="plumb_bob", D=[0.1, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(BadInputError, match=r"camera 'CAM' has plumb_bob distortion.*drop_distortion=True"):
        export_rig(rig, "nuscenes")
    assert json.loads(export_rig(rig, "nuscenes", drop_distortion=True))["calibrated_sensor"][0]["camera_intrinsic"]


# ----------------------------------------------------------------------------------------------------------------------
# Kalibr
# ----------------------------------------------------------------------------------------------------------------------


def _check_kalibr(rig: Rig, base_rig: Rig, back: Rig) -> None:
    cam0 = rig.cameras[0].id
    assert_pose(back.base_T(cam0), base_rig.base_T(cam0), "cam0 keeps its base_rig pose")
    for cam in rig.cameras:
        assert_pose(back.T(cam0, cam.id), rig.T(cam0, cam.id), cam.id)
        assert_same_intrinsics(back.sensor(cam.id).intrinsics, cam.intrinsics)  # type: ignore[arg-type]
        assert back.sensor(cam.id).extrinsic.parent == cam.extrinsic.parent
    for s in rig.cameras[1:]:
        assert back.sensor(s.id).extrinsic.source == "calibrated"


@RIG_PARAMS
def test_kalibr_round_trip(label: str, rig: Rig) -> None:
    base_rig = perturbed(rig, [c.id for c in rig.cameras[1:]])
    back = import_rig(export_rig(rig, "kalibr"), "kalibr", base_rig=base_rig)
    _check_kalibr(rig, base_rig, back)
    if not rig.frames:  # flat rig: cam0 was not moved, so the whole rig comes back
        for s in rig.sensors:
            assert_pose(back.base_T(s.id), rig.base_T(s.id), s.id)


@FAST
@given(rigs(distortions=PORTABLE), st.integers(0, 1000))
def test_kalibr_round_trip_random(rig: Rig, seed: int) -> None:
    base_rig = perturbed(rig, [c.id for c in rig.cameras[1:]], seed)
    _check_kalibr(rig, base_rig, import_rig(export_rig(rig, "kalibr"), "kalibr", base_rig=base_rig))


def test_kalibr_chain_convention() -> None:
    # cam1 is 0.5 m left (+y) of cam0, same orientation: cam0's origin is 0.5 m to cam1's right (+x optical).
    cam0 = camera("cam0", make_se3(BASE_R_OPTICAL, np.array([1.0, 0.0, 1.5])), distortion_model="equidistant",
                  D=[0.01, 0.02, 0.03, 0.04])
    cam1 = camera("cam1", make_se3(BASE_R_OPTICAL, np.array([1.0, 0.5, 1.5])))
    data = yaml.safe_load(export_rig(simple_rig(cam0, cam1), "kalibr"))
    assert list(data) == ["cam0", "cam1"] and "T_cn_cnm1" not in data["cam0"]
    np.testing.assert_allclose(data["cam1"]["T_cn_cnm1"], make_se3(np.eye(3), np.array([0.5, 0.0, 0.0])), atol=1e-12)
    assert data["cam0"] == {"camera_model": "pinhole", "distortion_coeffs": [0.01, 0.02, 0.03, 0.04],
                            "distortion_model": "equidistant", "intrinsics": [500.0, 501.0, 320.0, 240.0],
                            "resolution": [640, 480], "rostopic": "/cam0/image"}
    assert data["cam1"]["distortion_model"] == "radtan" and data["cam1"]["distortion_coeffs"] == [0.0] * 4


def test_kalibr_accepts_rounded_matrices() -> None:
    rig = EXAMPLES["nuscenes_n015"]
    data = yaml.safe_load(export_rig(rig, "kalibr"))
    for entry in list(data.values())[1:]:
        entry["T_cn_cnm1"] = [[round(v, 5) for v in row] for row in entry["T_cn_cnm1"]]
    back = import_rig(yaml.safe_dump(data), "kalibr", base_rig=rig)
    for cam in rig.cameras:
        np.testing.assert_allclose(back.base_T(cam.id), rig.base_T(cam.id), atol=1e-4)
        R = back.base_T(cam.id)[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_kalibr_refuses_nonzero_k3() -> None:
    rig = simple_rig(camera("cam_a", yaw(0.0)),
                     camera("cam_b", yaw(10.0), distortion_model="plumb_bob", D=[0.1, 0.01, 0.0, 0.0, 0.002]))
    with pytest.raises(BadInputError, match=r"kalibr: camera 'cam_b': .*non-zero terms beyond the 4.*\[0.002\]"):
        export_rig(rig, "kalibr")
    assert "cam_b" not in export_rig(rig, "kalibr", camera_ids=["cam_a"])


def test_kalibr_matches_by_camera_ids_when_topics_differ() -> None:
    rig = EXAMPLES["synthetic_surround6"]
    data = yaml.safe_load(export_rig(rig, "kalibr", camera_ids=["cam_back", "cam_front"]))
    for entry in data.values():
        entry["rostopic"] = "/recorded/elsewhere"
    text = yaml.safe_dump(data)
    with pytest.raises(BadInputError, match=r"rostopic '/recorded/elsewhere' matches no camera.*camera_ids"):
        import_rig(text, "kalibr", base_rig=rig)
    base_rig = perturbed(rig, ["cam_front"])
    back = import_rig(text, "kalibr", base_rig=base_rig, camera_ids=["cam_back", "cam_front"])
    assert_pose(back.base_T("cam_front"), rig.base_T("cam_front"))
    assert back.sensor("cam_back") == base_rig.sensor("cam_back").model_copy(
        update={"intrinsics": back.sensor("cam_back").intrinsics})


# ----------------------------------------------------------------------------------------------------------------------
# Autoware
# ----------------------------------------------------------------------------------------------------------------------


def _check_all_poses(rig: Rig, base_rig: Rig, back: Rig) -> None:
    """Every sensor back at its ``rig`` pose, in its ``base_rig`` parent, with ``base_rig``'s intrinsics."""
    for s in rig.sensors:
        assert_pose(back.base_T(s.id), rig.base_T(s.id), s.id)
        assert back.sensor(s.id).extrinsic.parent == base_rig.sensor(s.id).extrinsic.parent
        assert back.sensor(s.id).intrinsics == base_rig.sensor(s.id).intrinsics


@RIG_PARAMS
def test_autoware_round_trip(label: str, rig: Rig) -> None:
    base_rig = perturbed(rig, rig.sensor_ids)
    back = import_rig(export_rig(rig, "autoware"), "autoware", base_rig=base_rig)
    _check_all_poses(rig, base_rig, back)
    assert all(s.extrinsic.source == "calibrated" for s in back.sensors)


@FAST
@given(rigs(nested=True), st.integers(0, 1000))
def test_autoware_round_trip_random_in_a_kit_frame(rig: Rig, seed: int) -> None:
    base_rig = perturbed(rig, rig.sensor_ids, seed)
    back = import_rig(export_rig(rig, "autoware", frame="mount"), "autoware", base_rig=base_rig)
    _check_all_poses(rig, base_rig, back)


def test_autoware_camera_link_of_an_optical_camera() -> None:
    # An optical camera looking along base +x is an unrotated camera_link.
    front = camera("camera0", make_se3(BASE_R_OPTICAL, np.array([1.2, 0.1, 1.6])))
    left = camera("camera1", yaw(90.0) @ make_se3(BASE_R_OPTICAL, np.zeros(3)))  # looking along +y
    rig = simple_rig(front, left, lidar("velodyne_top", yaw(-90.0, (0.9, 0.0, 1.8))))
    data = yaml.safe_load(export_rig(rig, "autoware"))
    kit = data["base_link"]
    assert list(kit) == ["camera0/camera_link", "camera1/camera_link", "velodyne_top_base_link"]
    assert kit["camera0/camera_link"] == {"x": 1.2, "y": 0.1, "z": 1.6, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    np.testing.assert_allclose([kit["camera1/camera_link"][k] for k in ("roll", "pitch", "yaw")],
                               [0.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(kit["velodyne_top_base_link"]["yaw"], -math.pi / 2, atol=1e-12)
    # camera_link_T_optical: optical x = -y, y = -z, z = +x of camera_link.
    np.testing.assert_array_equal(CAMERA_LINK_T_OPTICAL[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    base_rig = perturbed(rig, rig.sensor_ids)
    _check_all_poses(rig, base_rig, import_rig(export_rig(rig, "autoware"), "autoware", base_rig=base_rig))


def test_autoware_names_strict_and_frame() -> None:
    rig = EXAMPLES["kitti_2011_09_26"]
    names = {"image_2": "camera2/camera_link", "velodyne": "velodyne_top_base_link"}
    data = yaml.safe_load(export_rig(rig, "autoware", names=names))
    assert set(data["base_link"]) == set(names.values())
    data["base_link"]["gnss_link"] = {"x": 0.0, "y": 0.0, "z": 2.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    text = yaml.safe_dump(data)
    with pytest.raises(BadInputError, match=r"base_link.gnss_link: names no sensor.*strict=False"):
        import_rig(text, "autoware", base_rig=rig, names=names)
    base_rig = perturbed(rig, rig.sensor_ids)
    _check_all_poses(rig, base_rig, import_rig(text, "autoware", base_rig=base_rig, names=names, strict=False))
    renamed = yaml.safe_dump({"sensor_kit_base_link": data["base_link"]})
    with pytest.raises(BadInputError, match=r"'sensor_kit_base_link' is not a frame of rig.*pass frame="):
        import_rig(renamed, "autoware", base_rig=rig, names=names, strict=False)
    back = import_rig(renamed, "autoware", base_rig=rig, names=names, strict=False, frame="base_link")
    _check_all_poses(rig, rig, back)


# ----------------------------------------------------------------------------------------------------------------------
# koide3 calib.json
# ----------------------------------------------------------------------------------------------------------------------


def _check_koide(rig: Rig, base_rig: Rig, back: Rig, cam: str, lid: str) -> None:
    assert_pose(back.T(lid, cam), rig.T(lid, cam))
    assert_pose(back.base_T(cam), base_rig.base_T(cam), "the camera stays where base_rig has it")
    assert back.sensor(lid).extrinsic.source == "calibrated"
    assert back.sensor(lid).extrinsic.parent == base_rig.sensor(lid).extrinsic.parent


@RIG_PARAMS
def test_koide_round_trip(label: str, rig: Rig) -> None:
    cam, lid = rig.cameras[-1].id, rig.lidars[-1].id
    base_rig = perturbed(rig, [lid])
    text = export_rig(rig, "koide", camera_id=cam, lidar_id=lid)
    back = import_rig(text, "koide", base_rig=base_rig, camera_id=cam, lidar_id=lid)
    _check_koide(rig, base_rig, back, cam, lid)
    if base_rig.sensor(cam).extrinsic.parent == base_rig.base_frame:
        assert back.sensor(cam) == base_rig.sensor(cam)  # the anchor is left untouched, bit for bit


@FAST
@given(rigs(distortions=PORTABLE, min_lidars=1), st.integers(0, 1000))
def test_koide_round_trip_random(rig: Rig, seed: int) -> None:
    base_rig = perturbed(rig, [rig.lidars[0].id], seed)
    back = import_rig(export_rig(rig, "koide"), "koide", base_rig=base_rig)
    _check_koide(rig, base_rig, back, rig.cameras[0].id, rig.lidars[0].id)


def test_koide_writes_xyz_qxqyqzqw() -> None:
    rig = simple_rig(camera("cam", yaw(60.0, (0.5, 0.2, 0.1)), distortion_model="equidistant", D=[0.1, 0.0, 0.0, 0.0]),
                     lidar("lidar", np.eye(4)))
    data = json.loads(export_rig(rig, "koide"))
    assert data["camera"] == {"camera_model": "fisheye", "intrinsics": [500.0, 501.0, 320.0, 240.0],
                              "distortion_coeffs": [0.1, 0.0, 0.0, 0.0]}
    T = data["results"]["T_lidar_camera"]
    np.testing.assert_allclose(T, [0.5, 0.2, 0.1, 0.0, 0.0, 0.5, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(T[3:]).as_matrix(), yaw(60.0)[:3, :3], atol=1e-12)


def test_koide_camera_mounted_on_the_lidar_stays_put() -> None:
    rig = simple_rig(lidar("lidar", yaw(30.0, (1.0, 0.0, 2.0))),
                     camera("cam", make_se3(BASE_R_OPTICAL, np.array([0.1, 0.0, -0.2])), parent="lidar"))
    base_rig = perturbed(rig, ["lidar"])  # moves the camera with it
    back = import_rig(export_rig(rig, "koide"), "koide", base_rig=base_rig)
    _check_koide(rig, base_rig, back, "cam", "lidar")
    assert back.sensor("cam").extrinsic.parent == "lidar"


def test_koide_checks_intrinsics() -> None:
    rig = EXAMPLES["nuscenes_n015"]
    data = json.loads(export_rig(rig, "koide"))
    data["camera"]["intrinsics"][0] += 10.0
    with pytest.raises(BadInputError, match=r"does not match camera 'CAM_FRONT'.*check_intrinsics=False"):
        import_rig(json.dumps(data), "koide", base_rig=rig)
    import_rig(json.dumps(data), "koide", base_rig=rig, check_intrinsics=False)
    with pytest.raises(BadInputError, match="'LIDAR_TOP' is a lidar, expected a camera"):
        import_rig(json.dumps(data), "koide", base_rig=rig, camera_id="LIDAR_TOP")
    with pytest.raises(NotFoundError, match="'CAM_NOPE'"):
        import_rig(json.dumps(data), "koide", base_rig=rig, camera_id="CAM_NOPE")


# ----------------------------------------------------------------------------------------------------------------------
# Broken inputs
# ----------------------------------------------------------------------------------------------------------------------

KITTI = EXAMPLES["kitti_2011_09_26"]
SURROUND = EXAMPLES["synthetic_surround6"]
TF_OPTS: dict[str, Any] = {"sensor_types": {"velodyne": "lidar"}}


def _edit_json(fmt: str, rig: Rig, edit: Callable[[Any], None], **export_opts: Any) -> str:
    data = json.loads(export_rig(rig, fmt, **export_opts))
    edit(data)
    return json.dumps(data)


def _edit_yaml(fmt: str, rig: Rig, edit: Callable[[Any], None]) -> str:
    data = yaml.safe_load(export_rig(rig, fmt))
    edit(data)
    return yaml.safe_dump(data)


def _set(path: tuple[Any, ...], value: Any) -> Callable[[Any], None]:
    def edit(data: Any) -> None:
        for key in path[:-1]:
            data = data[key]
        data[path[-1]] = value
    return edit


def _delete(path: tuple[Any, ...]) -> Callable[[Any], None]:
    def edit(data: Any) -> None:
        for key in path[:-1]:
            data = data[key]
        del data[path[-1]]
    return edit


_TF0 = ("transforms", 0)
_NUS0 = ("calibrated_sensor", 0)
_CAM_TOPIC = "/cam_front/image/compressed"
BROKEN: list[tuple[str, str, str | Callable[[], str | bytes], dict[str, Any], type[Exception], str]] = [
    # (label, format, text or text factory, import options, error, message pattern)
    ("malformed", "calibbev", '{"name": ', {}, CorruptFileError, "calibbev: not valid JSON"),
    ("invalid-rig", "calibbev", '{"name": "x", "sensors": []}', {}, RigValidationError, "sensors"),
    ("not-utf8", "calibbev", lambda: b"\xff\xfe", {}, CorruptFileError, "calibbev: file is not UTF-8"),
    ("malformed", "tf_static", "{transforms: []", TF_OPTS, CorruptFileError, "tf_static: not valid JSON"),
    ("no-transforms", "tf_static", '{"tf": []}', TF_OPTS, BadInputError, "missing key 'transforms'"),
    ("not-a-list", "tf_static", '{"transforms": {}}', TF_OPTS, BadInputError, "transforms: expected a list"),
    ("missing-child", "tf_static", lambda: _edit_json("tf_static", KITTI, _delete((*_TF0, "child_frame_id"))),
     TF_OPTS, BadInputError, r"transforms\[0\]: missing key 'child_frame_id'"),
    ("non-numeric", "tf_static", lambda: _edit_json("tf_static", KITTI, _set((*_TF0, "transform", "translation",
                                                                               "x"), "1.0")),
     TF_OPTS, BadInputError, r"transforms\[0\]\.transform\.translation\.x: expected a number, got str"),
    ("nan", "tf_static", lambda: _edit_json("tf_static", KITTI, _set((*_TF0, "transform", "translation", "y"),
                                                                     float("nan"))),
     TF_OPTS, BadInputError, "expected a finite number"),
    ("non-unit-quat", "tf_static", lambda: _edit_json("tf_static", KITTI, _set((*_TF0, "transform", "rotation",
                                                                                "w"), 2.0)),
     TF_OPTS, BadInputError, r"transforms\[0\]\.transform\.rotation: quaternion norm is 2, expected 1"),
    ("unknown-frame", "tf_static", lambda: export_rig(KITTI, "tf_static"), {"sensor_types": {"velo": "lidar"}},
     BadInputError, "sensor frame 'velo' is not in the transforms"),
    ("bad-type", "tf_static", lambda: export_rig(KITTI, "tf_static"), {"sensor_types": {"velodyne": "radar"}},
     BadInputError, "expected 'camera' or 'lidar', got 'radar'"),
    ("no-intrinsics", "tf_static", lambda: export_rig(KITTI, "tf_static"),
     {"sensor_types": {"camera_image_2_rect": "camera"}}, BadInputError, "needs intrinsics"),
    ("no-sensors", "tf_static", lambda: export_rig(KITTI, "tf_static"), {}, BadInputError, "no sensor frames"),
    ("cycle", "tf_static", lambda: json.dumps([_tf("base_link", "a"), _tf("a", "b"), _tf("b", "a")]), {},
     BadInputError, "two parents|cycle"),
    ("pure-cycle", "tf_static", lambda: json.dumps([_tf("a", "b"), _tf("b", "c"), _tf("c", "a")]),
     {"sensor_types": {"a": "lidar"}}, BadInputError, r"cycle \(child -> parent\): b -> a -> c -> b"),
    ("self-parent", "tf_static", lambda: json.dumps([_tf("a", "a")]), {}, BadInputError, "its own parent"),
    ("two-parents", "tf_static", lambda: json.dumps([_tf("base_link", "a"), _tf("odom", "a")]), {},
     BadInputError, "frame 'a' has two parents"),
    ("bad-camera-info", "tf_static", lambda: export_rig(KITTI, "tf_static"),
     {"intrinsics": {"camera_image_2_rect": {**CAMERA_INFO, "k": [1, 2, 3]}}}, BadInputError,
     r"intrinsics\['camera_image_2_rect'\]\.k: expected 9 numbers, got 3"),
    ("skewed-camera-info", "tf_static", lambda: export_rig(KITTI, "tf_static"),
     {"intrinsics": {"camera_image_2_rect": {**CAMERA_INFO, "k": [500, 1, 320, 0, 500, 240, 0, 0, 1]}}},
     BadInputError, "skewed"),
    ("unknown-distortion", "tf_static", lambda: export_rig(KITTI, "tf_static"),
     {"intrinsics": {"camera_image_2_rect": {**CAMERA_INFO, "distortion_model": "fov"}}}, UnsupportedFormatError,
     "distortion model 'fov' is not supported"),
    ("malformed", "nuscenes", "[{", {}, CorruptFileError, "nuscenes: not valid JSON"),
    ("not-an-object", "nuscenes", "[]", {}, BadInputError, "nuscenes: expected an object"),
    ("missing-key", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _delete(("calibrated_sensor",))), {},
     BadInputError, "missing key 'calibrated_sensor'"),
    ("missing-rotation", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _delete((*_NUS0, "rotation"))), {},
     BadInputError, r"calibrated_sensor\[0\]: missing key 'rotation'"),
    ("short-rotation", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "rotation"), [1, 0, 0])),
     {}, BadInputError, r"calibrated_sensor\[0\]\.rotation: expected 4 numbers, got 3"),
    ("xyzw-rotation", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "rotation"), [0, 0, 0, 2])),
     {}, BadInputError, r"quaternion norm is 2.*\(w, x, y, z\)"),
    ("non-numeric", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "translation"), [0, None, 0])),
     {}, BadInputError, r"translation\[1\]: expected a number, got null"),
    ("bool", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "translation"), [0, True, 0])),
     {}, BadInputError, r"translation\[1\]: expected a number, got bool"),
    ("unknown-sensor", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "sensor_token"), "ab")), {},
     BadInputError, "sensor_token 'ab' is not in the sensor table"),
    ("bad-K", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set(("calibrated_sensor", 1, "camera_intrinsic"),
                                                                     [[1, 0, 0], [0, 1, 0]])),
     {}, BadInputError, "camera_intrinsic: expected 3 rows, got 2"),
    ("lidar-K", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set((*_NUS0, "camera_intrinsic"), [[1]])), {},
     BadInputError, "a lidar has no intrinsics"),
    ("bad-modality", "nuscenes", lambda: _edit_json("nuscenes", KITTI, _set(("sensor", 0, "modality"), "sonar")),
     {}, BadInputError, "modality: expected one of camera, lidar, radar, got 'sonar'"),
    ("two-records", "nuscenes", lambda: _edit_json("nuscenes", KITTI,
                                                   lambda d: d["calibrated_sensor"].append(d["calibrated_sensor"][0])),
     {}, BadInputError, "channel 'velodyne' already has calibrated_sensor"),
    ("bad-size", "nuscenes", lambda: export_rig(KITTI, "nuscenes"), {"image_sizes": {"image_2": (1242,)}},
     BadInputError, r"image_sizes\['image_2'\]: expected \(width, height\)"),
    ("malformed", "kalibr", "cam0: [unclosed", {"base_rig": SURROUND}, CorruptFileError, "kalibr: not valid YAML"),
    ("not-a-mapping", "kalibr", "- cam0", {"base_rig": SURROUND}, BadInputError, "kalibr: expected an object"),
    ("missing-intrinsics", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _delete(("cam0", "intrinsics"))),
     {"base_rig": SURROUND}, BadInputError, "kalibr cam0: missing key 'intrinsics'"),
    ("short-intrinsics", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam1", "intrinsics"), [1, 2, 3])),
     {"base_rig": SURROUND}, BadInputError, r"cam1\.intrinsics: expected 4 numbers, got 3"),
    ("non-numeric", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam1", "T_cn_cnm1", 2, 3), "x")),
     {"base_rig": SURROUND}, BadInputError, r"cam1\.T_cn_cnm1\[2\]\[3\]: expected a number, got str"),
    ("not-rigid", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam1", "T_cn_cnm1", 0, 0), 2.0)),
     {"base_rig": SURROUND}, BadInputError, r"cam1\.T_cn_cnm1: the 3x3 block is not a rotation"),
    ("missing-chain", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _delete(("cam2", "T_cn_cnm1"))),
     {"base_rig": SURROUND}, BadInputError, "kalibr cam2: missing key 'T_cn_cnm1'"),
    ("gap", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _delete(("cam1",))), {"base_rig": SURROUND},
     BadInputError, "missing cam1"),
    ("extra-key", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("imu0",), {})), {"base_rig": SURROUND},
     BadInputError, "unexpected top-level key 'imu0'"),
    ("unknown-topic", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam0", "rostopic"), "/x")),
     {"base_rig": SURROUND}, BadInputError, "rostopic '/x' matches no camera"),
    ("omni", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam0", "camera_model"), "omni")),
     {"base_rig": SURROUND}, UnsupportedFormatError, "only 'pinhole' is supported, got 'omni'"),
    ("fov", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam0", "distortion_model"), "fov")),
     {"base_rig": SURROUND}, UnsupportedFormatError, "'fov' is not supported"),
    ("bad-resolution", "kalibr", lambda: _edit_yaml("kalibr", SURROUND, _set(("cam0", "resolution"), [640.5, 3])),
     {"base_rig": SURROUND}, BadInputError, r"resolution\[0\]: expected an integer"),
    ("wrong-camera-ids", "kalibr", lambda: export_rig(SURROUND, "kalibr"),
     {"base_rig": SURROUND, "camera_ids": ["cam_front", "lidar_top"]}, BadInputError, "'lidar_top' is a lidar"),
    ("malformed", "autoware", "base_link: {a: [", {"base_rig": KITTI}, CorruptFileError, "autoware: not valid YAML"),
    ("missing-yaw", "autoware", lambda: _edit_yaml("autoware", KITTI, _delete(("base_link", "velodyne_base_link",
                                                                              "yaw"))),
     {"base_rig": KITTI}, BadInputError, "base_link.velodyne_base_link: missing key 'yaw'"),
    ("non-numeric", "autoware", lambda: _edit_yaml("autoware", KITTI, _set(("base_link", "velodyne_base_link", "x"),
                                                                          [1.0])),
     {"base_rig": KITTI}, BadInputError, r"velodyne_base_link\.x: expected a number, got list"),
    ("unknown-name", "autoware", lambda: _edit_yaml("autoware", KITTI, _set(("base_link", "imu_link"), {})),
     {"base_rig": KITTI}, BadInputError, "base_link.imu_link: names no sensor of rig"),
    ("two-parents", "autoware", lambda: _edit_yaml("autoware", KITTI, _set(("odom",), {})), {"base_rig": KITTI},
     BadInputError, "expected one top-level parent frame, got 2"),
    ("unknown-parent", "autoware", lambda: yaml.safe_dump({"kit": {}}), {"base_rig": KITTI}, BadInputError,
     "parent frame 'kit' is not a frame"),
    ("malformed", "koide", '{"camera": {]', {"base_rig": KITTI}, CorruptFileError, "koide: not valid JSON"),
    ("missing-results", "koide", lambda: _edit_json("koide", KITTI, _delete(("results",))), {"base_rig": KITTI},
     BadInputError, "koide: missing key 'results'"),
    ("short-pose", "koide", lambda: _edit_json("koide", KITTI, _set(("results", "T_lidar_camera"), [0] * 6)),
     {"base_rig": KITTI}, BadInputError, "T_lidar_camera: expected 7 numbers, got 6"),
    ("non-unit-quat", "koide", lambda: _edit_json("koide", KITTI, _set(("results", "T_lidar_camera"),
                                                                      [0, 0, 0, 0, 0, 0, 0.5])),
     {"base_rig": KITTI}, BadInputError, r"quaternion norm is 0\.5.*\(x, y, z, qx, qy, qz, qw\)"),
    ("non-numeric", "koide", lambda: _edit_json("koide", KITTI, _set(("camera", "intrinsics", 2), "cx")),
     {"base_rig": KITTI}, BadInputError, r"camera\.intrinsics\[2\]: expected a number"),
    ("omnidir", "koide", lambda: _edit_json("koide", KITTI, _set(("camera", "camera_model"), "omnidir")),
     {"base_rig": KITTI}, UnsupportedFormatError, "'omnidir' is not supported"),
    ("short-D", "koide", lambda: _edit_json("koide", KITTI, _set(("camera", "distortion_coeffs"), [0.0])),
     {"base_rig": KITTI}, BadInputError, "distortion_coeffs: expected 5 numbers, got 1"),
]


@pytest.mark.parametrize(("label", "fmt", "text", "opts", "error", "pattern"), BROKEN,
                         ids=[f"{fmt}-{label}" for label, fmt, *_ in BROKEN])
def test_broken_input(label: str, fmt: str, text: str | Callable[[], str | bytes], opts: dict[str, Any],
                      error: type[Exception], pattern: str) -> None:
    with pytest.raises(error, match=pattern):
        import_rig(text() if callable(text) else text, fmt, **opts)


def test_export_errors_name_the_sensor() -> None:
    with pytest.raises(BadInputError, match="stamp_ns must be a non-negative integer"):
        export_rig(KITTI, "tf_static", stamp_ns=-1)
    with pytest.raises(BadInputError, match="rig 'hand' has no lidar"):
        export_rig(simple_rig(camera("c", yaw(0.0))), "koide")
    with pytest.raises(BadInputError, match="rig 'hand' has no cameras"):
        export_rig(simple_rig(lidar("l", yaw(0.0))), "kalibr")
    lossy = simple_rig(camera("c", yaw(0.0), distortion_model="plumb_bob", D=[0.0] * 5 + [0.1, 0.0, 0.0]),
                       lidar("l", yaw(0.0)))
    with pytest.raises(BadInputError, match=r"koide: camera 'c'.*beyond the 5"):
        export_rig(lossy, "koide")


# ----------------------------------------------------------------------------------------------------------------------
# Fuzzing: a mangled file gives a Rig or a calibbev error, never another exception
# ----------------------------------------------------------------------------------------------------------------------

_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.floats(allow_nan=True), st.text(max_size=3),
                  st.just([]), st.just({}), st.just([1.0, 0.0, 0.0, 0.0]), st.just(1e308), st.just(["a"]),
                  st.just({"a": 1}))
_IMPORT_OPTS: dict[str, dict[str, Any]] = {
    "calibbev": {}, "tf_static": _tf_hints(SURROUND), "nuscenes": {}, "kalibr": {"base_rig": SURROUND},
    "autoware": {"base_rig": SURROUND}, "koide": {"base_rig": SURROUND},
}


def _leaves(data: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path (keys/indices) into ``data``, containers included."""
    out = [path]
    if isinstance(data, dict):
        for k, v in data.items():
            out += _leaves(v, (*path, k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += _leaves(v, (*path, i))
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fmt=st.sampled_from(sorted(_IMPORT_OPTS)), pick=st.integers(0, 10**6), junk=_JUNK, delete=st.booleans())
def test_mangled_files_raise_only_calibbev_errors(fmt: str, pick: int, junk: Any, delete: bool) -> None:
    text = export_rig(SURROUND, fmt)
    is_yaml = fmt in ("kalibr", "autoware")
    data = yaml.safe_load(text) if is_yaml else json.loads(text)
    paths = _leaves(data)[1:]
    path = paths[pick % len(paths)]
    mangled = copy.deepcopy(data)
    (_delete if delete else lambda p: _set(p, junk))(path)(mangled)
    out = yaml.safe_dump(mangled) if is_yaml else json.dumps(mangled)
    try:
        assert isinstance(import_rig(out, fmt, **_IMPORT_OPTS[fmt]), Rig)
    except CalibBEVError as exc:
        assert str(exc)


@settings(max_examples=60, deadline=None)
@given(fmt=st.sampled_from(sorted(_IMPORT_OPTS)), text=st.text(max_size=40))
def test_arbitrary_text_raises_only_calibbev_errors(fmt: str, text: str) -> None:
    try:
        import_rig(text, fmt, **_IMPORT_OPTS[fmt])
    except CalibBEVError as exc:
        assert str(exc)


@pytest.mark.parametrize("fmt", ["kalibr", "autoware", "koide"])
def test_an_import_onto_a_rig_keeps_its_rolling_shutters(fmt: str) -> None:
    """The formats that update a rig carry no readout; the rig they update keeps each camera's, changed or not."""
    d = json.loads((RIGS_DIR / "synthetic_surround6.json").read_text())
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["rolling_shutter"] = {"readout_s": 0.028, "stamp_at": 0.0, "direction": "bottom_to_top"}
    rig = Rig.parse(d)
    text = export_rig(rig, fmt)
    assert "rolling_shutter" not in text and "readout" not in text
    back = import_rig(text, fmt, base_rig=rig)
    assert back.rolling_shutters == rig.rolling_shutters and len(back.rolling_shutters) == 6
