"""Rig model: validation messages, frame-tree queries, schema freshness, example rigs against the real calibrations."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.kitti_calib import read_calib_file
from calibbev.errors import BadInputError, NotFoundError, RigValidationError
from calibbev.rig import Extrinsic, Rig, rig_json_schema


def ext(parent="base_link", t=(0, 0, 0), q=(1, 0, 0, 0), source="cad"):
    return {"parent": parent, "translation": dict(zip("xyz", t, strict=True)),
            "rotation": dict(zip(("qw", "qx", "qy", "qz"), q, strict=True)), "source": source}


def cam(id_="cam", frame=None, parent="base_link", **intr):
    intrinsics = {"width": 640, "height": 320, "fx": 500, "fy": 500, "cx": 320, "cy": 160, **intr}
    return {"id": id_, "type": "camera", "frame_id": frame or id_, "intrinsics": intrinsics, "extrinsic": ext(parent)}


def lidar(id_="lidar", frame=None, parent="base_link", t=(0, 0, 0), q=(1, 0, 0, 0)):
    return {"id": id_, "type": "lidar", "frame_id": frame or id_, "extrinsic": ext(parent, t, q)}


def rig_dict(*sensors, **kw):
    return {"name": "test", "base_frame": "base_link", "sensors": list(sensors), **kw}


def test_valid_rig_parses():
    rig = Rig.parse(rig_dict(cam(), lidar()))
    assert rig.sensor_ids == ["cam", "lidar"]
    assert [s.id for s in rig.cameras] == ["cam"] and [s.id for s in rig.lidars] == ["lidar"]


def test_camera_stamps_at_exposure_needs_every_camera():
    assert not Rig.parse(rig_dict(cam(), lidar())).camera_stamps_at_exposure  # the default: unknown
    one = Rig.parse(rig_dict({**cam(), "stamp_source": "exposure"}, cam("cam2"), lidar()))
    assert not one.camera_stamps_at_exposure
    both = Rig.parse(rig_dict({**cam(), "stamp_source": "exposure"}, {**cam("cam2"), "stamp_source": "exposure"},
                              lidar()))
    assert both.camera_stamps_at_exposure
    assert Rig.parse(both.model_dump(mode="json")).camera_stamps_at_exposure  # (a round trip keeps it)


@pytest.mark.parametrize(
    ("mutate", "field", "fragment"),
    [
        (lambda d: d["sensors"].append(cam()), "sensors", "duplicate sensor id 'cam'"),
        (lambda d: d["sensors"][0]["intrinsics"].update(fx=-1), "sensors[0].intrinsics.fx", "greater than 0"),
        (lambda d: d["sensors"][0]["intrinsics"].update(width=0), "sensors[0].intrinsics.width", "greater than 0"),
        (lambda d: d["sensors"][0]["intrinsics"].update(distortion_model="plumb_bob", D=[0.1]),
         "sensors[0].intrinsics", "D must have 4 or 5 or 8 coefficients"),
        (lambda d: d["sensors"][1]["extrinsic"]["rotation"].update(qw=0.5), "sensors[1].extrinsic.rotation",
         "quaternion norm is 0.5"),
        (lambda d: d["sensors"][1]["extrinsic"]["translation"].update(x=float("nan")),
         "sensors[1].extrinsic.translation.x", "finite"),
        (lambda d: d["sensors"][1]["extrinsic"].update(parent="nowhere"), "rig", "'nowhere' is neither the base"),
        (lambda d: d["sensors"][1]["extrinsic"].update(source="guess"), "sensors[1].extrinsic.source", "cad"),
        (lambda d: d["sensors"][0].pop("intrinsics"), "sensors[0]", "camera 'cam' needs intrinsics"),
        (lambda d: d["sensors"][1].update(frame_id="cam"), "rig", "already used"),
        (lambda d: d["sensors"][1].update(frame_id="base_link"), "rig", "is the base frame"),
        (lambda d: d["sensors"][1].update(unknown=1), "sensors[1].unknown", "Extra inputs"),
        (lambda d: d.update(sensors=[]), "sensors", "at least 1"),
        (lambda d: d.update(schema_version=2), "schema_version", "1"),
        (lambda d: d["sensors"][0].update(image_mask=[[[0, 0], [10, 0]]]), "sensors[0].image_mask[0]",
         "at least 3"),
        (lambda d: d["sensors"][0].update(image_mask=[[[0, 0], [700, 0], [0, 10]]]), "sensors[0]",
         "outside its 640x320 image"),
        (lambda d: d["sensors"][0].update(image_mask=[[[0, 0], [1, float("inf")], [0, 10]]]),
         "sensors[0].image_mask[0][1][1]", "finite"),
        (lambda d: d["sensors"][1].update(image_mask=[[[0, 0], [1, 0], [0, 1]]]), "sensors[1]",
         "only a camera has an image_mask"),
        (lambda d: d["sensors"][1].update(stamp_source="exposure"), "sensors[1]", "stamp_source is a camera's"),
        (lambda d: d["sensors"][0].update(stamp_source="arrival"), "sensors[0].stamp_source", "'unknown' or"),
    ],
)
def test_broken_rigs_name_the_field(mutate, field, fragment):
    d = rig_dict(cam(), lidar())
    mutate(d)
    with pytest.raises(RigValidationError) as info:
        Rig.parse(d)
    msg = str(info.value)
    assert fragment in msg
    assert any(e["field"] == field for e in info.value.detail.get("errors", [])) or field in msg


def test_cycle_is_rejected():
    d = rig_dict(cam(parent="b"), lidar("a", parent="b"), lidar("b", parent="a"))
    with pytest.raises(RigValidationError, match="cycle"):
        Rig.parse(d)


def test_slightly_off_quaternion_is_normalised():
    rig = Rig.parse(rig_dict(cam(), lidar(q=(0.71, 0, 0, 0.71))))
    q = rig.sensor("lidar").extrinsic.rotation.as_wxyz()
    np.testing.assert_allclose(np.linalg.norm(q), 1.0)
    np.testing.assert_allclose(q, [2**-0.5, 0, 0, 2**-0.5])


def test_T_between_frames_through_a_chain():
    # base -> mount (1 m up) -> lidar (yawed 90°, 0.5 m forward in the mount) ; camera at base
    q_yaw90 = (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))
    d = rig_dict(cam(), lidar(parent="mount", t=(0.5, 0, 0), q=q_yaw90),
                 frames=[{"frame_id": "mount", "extrinsic": ext(t=(0, 0, 1))}])
    rig = Rig.parse(d)
    base_T_lidar = rig.base_T("lidar")
    np.testing.assert_allclose(base_T_lidar[:3, 3], [0.5, 0, 1], atol=1e-12)
    np.testing.assert_allclose(base_T_lidar[:3, 0], [0, 1, 0], atol=1e-12)  # lidar x points left
    np.testing.assert_allclose(rig.T("lidar", "base_link"), np.linalg.inv(base_T_lidar), atol=1e-12)
    np.testing.assert_allclose(rig.T("cam", "lidar") @ rig.T("lidar", "cam"), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rig.T("mount", "lidar") @ [0, 0, 0, 1], [0.5, 0, 0, 1], atol=1e-12)
    with pytest.raises(NotFoundError, match="'nope'"):
        rig.T("nope", "cam")


def test_with_sensor_pose_keeps_parent_and_other_sensors():
    d = rig_dict(cam(), lidar(parent="mount"), frames=[{"frame_id": "mount", "extrinsic": ext(t=(0, 0, 1))}])
    rig = Rig.parse(d)
    target = g.make_se3(g.euler_zyx_to_matrix(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    new = rig.with_sensor_pose("lidar", target, source="calibrated")
    np.testing.assert_allclose(new.base_T("lidar"), target, atol=1e-12)
    assert new.sensor("lidar").extrinsic.parent == "mount" and new.sensor("lidar").extrinsic.source == "calibrated"
    np.testing.assert_allclose(new.base_T("cam"), rig.base_T("cam"))
    with pytest.raises(BadInputError, match="not a rigid transform"):
        rig.with_sensor_pose("lidar", np.diag([2.0, 1, 1, 1]), source="calibrated")


def test_poses_handed_out_are_the_callers_own():
    """The sensors' poses are memoised by value (calibbev.rig._se3_of): each call hands out a fresh array, so a
    caller that changes one changes neither the rig nor the next answer, and an edited rig answers with its edit."""
    rig = Rig.parse(rig_dict(cam(), lidar(t=(0.5, 0, 1))))
    first = rig.base_T("lidar")
    want = first.copy()
    first[:3, 3] = 99.0
    rig.sensor("lidar").extrinsic.parent_T_sensor[0, 0] = -5.0
    np.testing.assert_array_equal(rig.base_T("lidar"), want)
    assert rig.base_T("lidar").flags.writeable
    moved = rig.with_sensor_pose("lidar", g.make_se3(np.eye(3), np.array([0.0, 2.0, 0.0])), source="calibrated")
    np.testing.assert_array_equal(moved.base_T("lidar")[:3, 3], [0.0, 2.0, 0.0])
    np.testing.assert_array_equal(rig.base_T("lidar"), want)  # (the memo is keyed by value: the old rig unchanged)


def test_json_round_trip(tmp_path, rigs_dir):
    for path in rigs_dir.glob("*.json"):
        if path.name == "rig.schema.json":
            continue
        rig = Rig.load(path)
        out = tmp_path / path.name
        rig.save(out)
        assert Rig.load(out) == rig
        for s in rig.sensors:
            np.testing.assert_allclose(Extrinsic.from_matrix("base_link", rig.base_T(s.id)).parent_T_sensor,
                                       rig.base_T(s.id), atol=1e-12)


def test_load_errors(tmp_path):
    with pytest.raises(NotFoundError):
        Rig.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RigValidationError, match="not valid JSON"):
        Rig.load(bad)
    trunc = tmp_path / "trunc.json"
    trunc.write_text(json.dumps(rig_dict(cam(), lidar()))[:-40])
    with pytest.raises(RigValidationError):
        Rig.load(trunc)


def test_committed_schema_is_current(rigs_dir):
    committed = json.loads((rigs_dir / "rig.schema.json").read_text())
    assert committed == rig_json_schema(), "rigs/rig.schema.json is stale: run `python rigs/make_examples.py`"


def test_schema_rejects_what_the_model_rejects(rigs_dir):
    # The published schema is usable by other tools: the example rigs validate, a bad one does not.
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((rigs_dir / "rig.schema.json").read_text())
    good = json.loads((rigs_dir / "synthetic_surround6.json").read_text())
    jsonschema.validate(good, schema)
    bad = copy.deepcopy(good)
    bad["sensors"][0]["intrinsics"]["fx"] = -3
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_synthetic_rig_geometry(rigs_dir):
    rig = Rig.load(rigs_dir / "synthetic_surround6.json")
    assert len(rig.cameras) == 6 and len(rig.lidars) == 1
    # Each camera's optical axis (z) is horizontal and points outward at its nominal yaw.
    yaws = {"cam_front": 0, "cam_front_left": 55, "cam_front_right": -55, "cam_back": 180, "cam_back_left": 110,
            "cam_back_right": -110}
    for cid, yaw in yaws.items():
        z_axis = rig.base_T(cid)[:3, 2]
        np.testing.assert_allclose(z_axis, [np.cos(np.radians(yaw)), np.sin(np.radians(yaw)), 0], atol=1e-9)
        np.testing.assert_allclose(rig.base_T(cid)[:3, 1], [0, 0, -1], atol=1e-9)  # image down = world down


@pytest.mark.realdata
def test_kitti_rig_projects_like_the_kitti_calib(real_data, rigs_dir):
    rig = Rig.load(rigs_dir / "kitti_2011_09_26.json")
    root = real_data / "kitti_object_openpcdet_pr653"
    frames = [("training", "000001"), ("training", "000003"), ("testing", "000002")]
    for split, fid in frames:
        calib = read_calib_file(root / split / "calib" / f"{fid}.txt")
        xyz = np.fromfile(root / split / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
        xyz = xyz.astype(np.float64)
        R0 = np.eye(4)
        R0[:3, :3] = calib["R0_rect"]
        Tr = np.eye(4)
        Tr[:3, :] = calib["Tr_velo_to_cam"]
        homog = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
        uvw = (calib["P2"] @ R0 @ Tr @ homog.T).T
        front_ref = uvw[:, 2] > 0.5
        uv_ref = uvw[front_ref, :2] / uvw[front_ref, 2:]
        cam = rig.sensor("image_2")
        uv, depth, front = g.project_points(cam.intrinsics.K, rig.T("image_2", "velodyne"), xyz)
        assert np.array_equal(front_ref, depth > 0.5)
        # KITTI's printed R0_rect/Tr are orthonormal only to ~1e-6, the rig stores an exact rotation (quaternion):
        # the two projections agree to a hundredth of a pixel.
        np.testing.assert_allclose(uv[front_ref], uv_ref, atol=0.02)
        assert np.median(np.abs(uv[front_ref] - uv_ref)) < 1e-3
        inside = ((uv[front, 0] >= 0) & (uv[front, 0] < cam.intrinsics.width) & (uv[front, 1] >= 0)
                  & (uv[front, 1] < cam.intrinsics.height))
        assert 15_000 < inside.sum() < 25_000  # SOURCE.md: about 17.7k–20.5k points land in the image


@pytest.mark.realdata
def test_nuscenes_rig_matches_static_lidar2cam(real_data, rigs_dir):
    rig = Rig.load(rigs_dir / "nuscenes_n015.json")
    data = json.loads((real_data / "nuscenes_mmdet3d_demo" / "calib_from_pkl.json").read_text())
    for cam_id, c in data["cameras"].items():
        np.testing.assert_allclose(rig.T(cam_id, "LIDAR_TOP"), np.array(c["lidar2cam_static"]), atol=1e-6)
        np.testing.assert_allclose(rig.sensor(cam_id).intrinsics.K, np.array(c["cam2img"]), atol=1e-9)


def test_quaternion_edge_cases():
    with pytest.raises(RigValidationError, match="qw must be a number"):
        Rig.parse(rig_dict(cam(), {**lidar(), "extrinsic": {**ext(), "rotation": {"qw": True, "qx": 0, "qy": 0,
                                                                                    "qz": 0}}}))
    with pytest.raises(RigValidationError, match="quaternion norm"):
        Rig.parse(rig_dict(cam(), lidar(q=(1e200, 0, 0, 0))))
    rig = Rig.parse(rig_dict(cam(), lidar(q=(0.5, 0.5, 0.5, 0.5))))
    assert Rig.parse(rig.to_json()) == rig  # unit quaternions are kept bit-identical


def test_intrinsics_from_K_refuses_skew():
    from calibbev.rig import Intrinsics

    with pytest.raises(BadInputError, match="no skew"):
        Intrinsics.from_K(np.array([[500.0, 3.0, 320], [0, 500, 160], [0, 0, 1]]), 640, 320)


def test_image_mask_round_trips_and_scales_with_the_image():
    """A camera's image_mask survives JSON; working_rig moves its vertices with the pixel centres (as cx, cy), so the
    reduced raster is the full one averaged down."""
    from calibbev.data.image_scale import working_rig
    from calibbev.engine.visibility import image_mask

    hood = [[-0.5, 239.5], [639.5, 239.5], [639.5, 319.5], [-0.5, 319.5]]  # the bottom quarter
    rig = Rig.parse(rig_dict(cam() | {"image_mask": [hood]}, lidar()))
    assert Rig.parse(json.loads(rig.to_json())) == rig
    assert "image_mask" not in Rig.parse(rig_dict(cam(), lidar())).to_dict()["sensors"][0]  # none: not written
    full = image_mask(rig.sensor("cam"))
    assert full.shape == (320, 640) and full.sum() == 80 * 640 and full[240:].all() and not full[:240].any()
    half = working_rig(rig, {"cam": 2})
    assert half.sensor("cam").image_mask == [[(-0.5, 119.5), (319.5, 119.5), (319.5, 159.5), (-0.5, 159.5)]]
    small = image_mask(half.sensor("cam"))
    assert small.shape == (160, 320)
    np.testing.assert_array_equal(small, full.reshape(160, 2, 320, 2).any(axis=(1, 3)))
