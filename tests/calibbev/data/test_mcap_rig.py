"""Drafting a rig from a log: camera-info pairing, tf trees, distortion models, and the errors for sensors that are not
connected to the tree."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_rig import draft_rig_from_log
from calibbev.data.mcap_write import ROS2_MSGDEFS
from calibbev.errors import InsufficientDataError
from calibbev.geometry import make_se3, matrix_to_quat, quat_to_matrix, se3_inverse

T = 1_700_000_000_000_000_000


def _hdr(frame):
    return {"stamp": {"sec": T // 10**9, "nanosec": 0}, "frame_id": frame}


def _tf(parent, child, M):
    w, x, y, z = matrix_to_quat(M[:3, :3])
    return {"header": _hdr(parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", M[:3, 3].tolist(), strict=True)),
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}}


def _info(frame, model="plumb_bob", D=(0.0,) * 5, K=(400.0, 0, 32, 0, 401.0, 24, 0, 0, 1)):
    return {"header": _hdr(frame), "height": 48, "width": 64, "distortion_model": model, "d": list(D), "k": list(K),
            "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1], "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _image(frame):
    return {"header": _hdr(frame), "height": 48, "width": 64, "encoding": "mono8", "is_bigendian": 0, "step": 64,
            "data": bytes(64 * 48)}


def _cloud(frame):
    fields = [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")]
    return {"header": _hdr(frame), "height": 1, "width": 1, "fields": fields, "is_bigendian": False,
            "point_step": 12, "row_step": 12, "data": np.ones(3, np.float32).tobytes(), "is_dense": True}


def write(path, messages):
    from mcap_ros2.writer import Writer

    kinds = {"tf": "tf2_msgs/msg/TFMessage", "info": "sensor_msgs/msg/CameraInfo", "image": "sensor_msgs/msg/Image",
             "cloud": "sensor_msgs/msg/PointCloud2"}
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {k: w.register_msgdef(v, ROS2_MSGDEFS[v]) for k, v in kinds.items()}
        for i, (topic, kind, msg) in enumerate(messages):
            w.write_message(topic, schemas[kind], msg, log_time=T + i)
        w.finish()
    return path


def _pose(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    return make_se3(quat_to_matrix(q / np.linalg.norm(q)), rng.normal(size=3))


def test_ros_style_tree_with_mount_frames_and_camera_pairing(tmp_path):
    base_T_kit, kit_T_lidar, kit_T_cam, cam_T_opt = _pose(1), _pose(2), _pose(3), _pose(4)
    msgs = [
        ("/tf_static", "tf", {"transforms": [_tf("base_link", "sensor_kit", base_T_kit),
                                             _tf("sensor_kit", "velodyne", kit_T_lidar),
                                             _tf("sensor_kit", "camera_link", kit_T_cam),
                                             _tf("camera_link", "camera_optical", cam_T_opt),
                                             _tf("base_link", "imu", _pose(5))]}),
        ("/camera/left/camera_info", "info", _info("camera_optical")),
        ("/camera/left/image_raw", "image", _image("camera_optical")),
        ("/camera/left/image_rect", "image", _image("camera_optical")),
        ("/camera/left/image_raw", "image", _image("camera_optical")),
        ("/camera/right/image_raw", "image", _image("right_optical")),  # no camera info: left out
        ("/velodyne_points", "cloud", _cloud("velodyne")),
    ]
    rig = draft_rig_from_log(write(tmp_path / "a.mcap", msgs))
    assert rig.base_frame == "base_link"
    assert {s.id: s.topic for s in rig.sensors} == {"camera": "/camera/left/image_raw",
                                                    "velodyne_points": "/velodyne_points"}
    cam = rig.sensor("camera")
    assert cam.camera_info_topic == "/camera/left/camera_info" and cam.frame_id == "camera_optical"
    assert cam.intrinsics.fx == 400 and cam.intrinsics.fy == 401 and cam.intrinsics.distortion_model == "none"
    assert sorted(f.frame_id for f in rig.frames) == ["camera_link", "sensor_kit"]
    np.testing.assert_allclose(rig.base_T("camera"), base_T_kit @ kit_T_cam @ cam_T_opt, atol=1e-9)
    np.testing.assert_allclose(rig.T("velodyne_points", "camera"),
                               se3_inverse(kit_T_lidar) @ kit_T_cam @ cam_T_opt, atol=1e-9)
    notes = " ".join(rig.metadata["draft_notes"])
    assert "/camera/right/image_raw has no camera info" in notes and "imu" in notes and "image_rect" in notes


def test_tree_rooted_at_a_sensor_gets_a_base_frame(tmp_path):
    M = _pose(7)
    rig = draft_rig_from_log(write(tmp_path / "b.mcap", [
        ("/tf_static", "tf", {"transforms": [_tf("lidar", "cam", M)]}),
        ("/cam/camera_info", "info", _info("cam", "equidistant", (0.1, 0.01, 0.001, 0.0001))),
        ("/cam/image", "image", _image("cam")),
        ("/lidar/points", "cloud", _cloud("lidar")),
    ]))
    assert rig.base_frame == "base_link" and rig.sensor("lidar").extrinsic.parent == "base_link"
    np.testing.assert_allclose(rig.T("lidar", "cam"), M, atol=1e-9)
    assert rig.sensor("cam").intrinsics.distortion_model == "equidistant"
    assert rig.sensor("cam").intrinsics.D == [0.1, 0.01, 0.001, 0.0001]


@pytest.mark.parametrize("case,match", [
    ("no_tf", "no static transforms"),
    ("unconnected", "sensor frame 'lidar2' .* is not connected to the tf tree"),
    ("two_trees", "disconnected tf trees"),
    ("nothing", "no point-cloud topic and no image topic with camera info"),
])
def test_clear_errors(tmp_path, case, match):
    tf = {"no_tf": None,
          "unconnected": [_tf("base", "cam", _pose(1)), _tf("base", "lidar", _pose(2))],
          "two_trees": [_tf("base", "cam", _pose(1)), _tf("other", "lidar", _pose(2)),
                        _tf("other", "lidar2", _pose(3))],
          "nothing": [_tf("base", "cam", _pose(1))]}[case]
    msgs = [("/tf_static", "tf", {"transforms": tf})] if tf else []
    if case != "nothing":
        msgs += [("/cam/camera_info", "info", _info("cam")), ("/cam/image", "image", _image("cam")),
                 ("/lidar/points", "cloud", _cloud("lidar"))]
        if case in ("unconnected", "two_trees"):
            msgs.append(("/lidar2/points", "cloud", _cloud("lidar2")))
    else:
        msgs.append(("/cam/image", "image", _image("cam")))
    with pytest.raises(InsufficientDataError, match=match):
        draft_rig_from_log(write(tmp_path / "e.mcap", msgs))


def test_unrepresentable_distortion_is_left_out_with_a_note(tmp_path):
    rig = draft_rig_from_log(open_log(write(tmp_path / "d.mcap", [
        ("/tf_static", "tf", {"transforms": [_tf("base", "cam", _pose(1)), _tf("base", "lidar", _pose(2))]}),
        ("/cam/camera_info", "info", _info("cam", "fisheye62", (0.1,) * 7)),
        ("/cam/image", "image", _image("cam")),
        ("/lidar/points", "cloud", _cloud("lidar")),
    ])), name="custom")
    assert rig.name == "custom" and [s.id for s in rig.sensors] == ["lidar"]
    assert any("fisheye62" in n for n in rig.metadata["draft_notes"])
