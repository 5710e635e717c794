"""Decoders: PointCloud2 / foxglove.PointCloud of any layout (checked against a per-point ``struct`` packer), raw and
compressed images, camera infos and transforms, in every encoding."""

from __future__ import annotations

import base64
import json
import struct

import cv2
import numpy as np
import pytest

from calibbev.data.mcap_decode import (
    FOXGLOVE_NUMERIC_TYPES,
    ROS_POINTFIELD_TYPES,
    CloudLayout,
    ImageMessage,
    MessageDecodeError,
    MessageDecoder,
    PointField,
    compressed_image_size,
    raw_image_to_rgb,
    unpack_points,
)
from calibbev.data.mcap_log import _PassState, open_log
from calibbev.data.mcap_write import ROS2_MSGDEFS
from calibbev.errors import UnsupportedFormatError
from calibbev.geometry import make_se3, quat_to_matrix

_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def pack_cloud(values: dict[str, np.ndarray], types: dict[str, str], offsets: dict[str, int], point_step: int,
               width: int, height: int, row_step: int, big_endian: bool) -> bytes:
    """Reference packer: one ``struct.pack_into`` per field per point, padding bytes filled with 0xAB."""
    buf = bytearray(b"\xab" * (row_step * height))
    order = ">" if big_endian else "<"
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for name, v in values.items():
                struct.pack_into(order + _STRUCT[types[name]], buf, base + offsets[name], v[r * width + c].item())
    return bytes(buf)


def expected_points(values: dict[str, np.ndarray], intensity: str | None) -> np.ndarray:
    """x, y, z, intensity as float32 row by row (the reference for unpack_points), invalid points dropped."""
    n = len(values["x"])
    out = np.zeros((n, 4), np.float32)
    for i, k in enumerate("xyz"):
        out[:, i] = values[k].astype(np.float64).astype(np.float32)
    if intensity:
        out[:, 3] = values[intensity].astype(np.float64).astype(np.float32)
    keep = np.isfinite(out).all(1) & ~(out[:, :3] == 0).all(1)
    return out[keep]


LAYOUTS = {
    # name: (types, offsets, point_step, intensity field, extra fields)
    "packed16": ({"x": "f4", "y": "f4", "z": "f4", "intensity": "f4"}, {"x": 0, "y": 4, "z": 8, "intensity": 12}, 16),
    "padded_ouster": ({"x": "f4", "y": "f4", "z": "f4", "intensity": "f4", "t": "u4", "reflectivity": "u2",
                       "ring": "u1"}, {"x": 0, "y": 4, "z": 8, "intensity": 16, "t": 20, "reflectivity": 24,
                                       "ring": 26}, 48),
    "float64": ({"x": "f8", "y": "f8", "z": "f8", "intensity": "f8"}, {"x": 0, "y": 8, "z": 16, "intensity": 24}, 40),
    "shuffled_uint16_intensity": ({"intensity": "u2", "z": "f4", "x": "f4", "y": "f4"},
                                  {"intensity": 0, "z": 4, "x": 8, "y": 12}, 18),
    "no_intensity": ({"x": "f4", "y": "f4", "z": "f4"}, {"x": 0, "y": 4, "z": 8}, 12),
    "reflectivity_only": ({"x": "f4", "y": "f4", "z": "f4", "reflectivity": "u2"},
                          {"x": 0, "y": 4, "z": 8, "reflectivity": 12}, 16),
    "i_int8": ({"x": "f4", "y": "f4", "z": "f4", "i": "i1"}, {"x": 0, "y": 4, "z": 8, "i": 12}, 13),
}


def _values(types, n, rng, with_invalid):
    vals = {}
    for name, t in types.items():
        if t.startswith("f"):
            v = rng.normal(0, 20, n).astype(t)
        else:
            info = np.iinfo(np.dtype(t))
            v = rng.integers(info.min, info.max, n, endpoint=True).astype(t)
        vals[name] = v
    if with_invalid:
        vals["x"][3] = np.nan
        vals["y"][5] = np.inf
        for k in "xyz":
            vals[k][7] = 0
    return vals


def _intensity_name(types):
    return next((n for n in ("intensity", "reflectivity", "i") if n in types), None)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("organised", [False, True])
def test_unpack_points_matches_reference_packer(layout, big_endian, organised):
    types, offsets, step = LAYOUTS[layout]
    rng = np.random.default_rng(hash((layout, big_endian, organised)) % 2**32)
    height, width = (4, 9) if organised else (1, 36)
    row_step = width * step + (13 if organised else 0)  # row padding on organised clouds
    vals = _values(types, height * width, rng, with_invalid=True)
    data = pack_cloud(vals, types, offsets, step, width, height, row_step, big_endian)
    fields = tuple(PointField(n, offsets[n], types[n]) for n in types)
    pts, n_nonfinite, n_origin = unpack_points(data, CloudLayout(fields, step, width, height, row_step, big_endian))
    np.testing.assert_array_equal(pts, expected_points(vals, _intensity_name(types)))
    assert (n_nonfinite, n_origin) == (2, 1)
    assert pts.dtype == np.float32 and pts.flags.writeable
    keep_origin, _, n0 = unpack_points(data, CloudLayout(fields, step, width, height, row_step, big_endian),
                                       drop_origin=False)
    assert len(keep_origin) == len(pts) + 1 and n0 == 0


def test_unpack_points_rejects_inconsistent_layouts():
    f = (PointField("x", 0, "f4"), PointField("y", 4, "f4"), PointField("z", 8, "f4"))
    with pytest.raises(MessageDecodeError, match="needs 120"):
        unpack_points(b"\0" * 119, CloudLayout(f, 12, 10))
    with pytest.raises(MessageDecodeError, match="does not fit"):
        unpack_points(b"\0" * 100, CloudLayout((*f[:2], PointField("z", 8, "f8")), 12, 1))
    with pytest.raises(MessageDecodeError, match="no z field"):
        unpack_points(b"\0" * 100, CloudLayout(f[:2], 12, 1))
    with pytest.raises(MessageDecodeError, match="row_step"):
        unpack_points(b"\0" * 100, CloudLayout(f, 12, 4, 2, row_step=40))
    assert unpack_points(b"", CloudLayout(f, 12, 0))[0].shape == (0, 4)


def test_enum_tables_differ_between_ros_and_foxglove():
    assert ROS_POINTFIELD_TYPES[1] == "i1" and FOXGLOVE_NUMERIC_TYPES[1] == "u1"
    assert ROS_POINTFIELD_TYPES[2] == "u1" and FOXGLOVE_NUMERIC_TYPES[2] == "i1"
    assert ROS_POINTFIELD_TYPES[6] == "u4" and FOXGLOVE_NUMERIC_TYPES[6] == "i4"
    assert ROS_POINTFIELD_TYPES[7] == FOXGLOVE_NUMERIC_TYPES[7] == "f4"


# ----------------------------------------------------------------------------------------------------------------------
# Whole messages through the libraries
# ----------------------------------------------------------------------------------------------------------------------

_ROS_CODE = {v: k for k, v in ROS_POINTFIELD_TYPES.items()}
_FOX_CODE = {v: k for k, v in FOXGLOVE_NUMERIC_TYPES.items()}


def _write_ros2(path, messages):
    """messages: list of (topic, schema name, dict, log_time)."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {n: w.register_msgdef(n, ROS2_MSGDEFS[n]) for n in {m[1] for m in messages}}
        for topic, name, msg, t in messages:
            w.write_message(topic, schemas[name], msg, log_time=t, publish_time=t)
        w.finish()


def _decode_all(path):
    return [(ch.topic, d) for _, ch, _, d in open_log(path).iter_decoded()]


def test_ros2_pointcloud2_organised_big_endian_with_padding(tmp_path):
    types, offsets, step = LAYOUTS["padded_ouster"]
    rng = np.random.default_rng(5)
    h, w, row_step = 3, 5, 5 * 48 + 8
    vals = _values(types, h * w, rng, with_invalid=False)
    data = pack_cloud(vals, types, offsets, step, w, h, row_step, True)
    msg = {"header": {"stamp": {"sec": 12, "nanosec": 345}, "frame_id": "os_lidar"}, "height": h, "width": w,
           "fields": [{"name": n, "offset": offsets[n], "datatype": _ROS_CODE[types[n]], "count": 1} for n in types],
           "is_bigendian": True, "point_step": step, "row_step": row_step, "data": data, "is_dense": False}
    _write_ros2(tmp_path / "c.mcap", [("/points", "sensor_msgs/msg/PointCloud2", msg, 99)])
    [(topic, d)] = _decode_all(tmp_path / "c.mcap")
    assert topic == "/points" and d.frame_id == "os_lidar" and d.stamp_ns == 12_000_000_345
    np.testing.assert_array_equal(d.points(), expected_points(vals, "intensity"))


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_foxglove_pointcloud_numeric_types_and_pose(tmp_path, encoding):
    """foxglove.PointCloud with uint16 intensity (NumericType 3, which is INT16 in ROS numbering) and a pose."""
    types = {"x": "f8", "y": "f4", "z": "f4", "intensity": "u2"}
    offsets = {"x": 0, "y": 8, "z": 12, "intensity": 16}
    step = 20
    rng = np.random.default_rng(9)
    vals = _values(types, 25, rng, with_invalid=False)
    vals["intensity"][:] = rng.integers(40000, 65535, 25)  # values an INT16 reading would turn negative
    data = pack_cloud(vals, types, offsets, step, 25, 1, 25 * step, False)
    q = np.array([0.8, 0.2, -0.1, 0.3])
    q /= np.linalg.norm(q)
    t = np.array([1.5, -2.0, 0.25])
    d = {"timestamp": {"sec": 3, "nsec": 7}, "frame_id": "lidar",
         "pose": {"position": dict(zip("xyz", t.tolist(), strict=True)),
                  "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}},
         "point_stride": step,
         "fields": [{"name": n, "offset": offsets[n], "type": _FOX_CODE[types[n]]} for n in types],
         "data": data}
    path = tmp_path / "f.mcap"
    _write_foxglove(path, encoding, "foxglove.PointCloud", "/cloud", d)
    [(_, msg)] = _decode_all(path)
    pts = msg.points()
    ref = expected_points(vals, "intensity")
    T = make_se3(quat_to_matrix(q), t)
    want_xyz = ref[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(pts[:, :3], want_xyz, atol=1e-4)
    np.testing.assert_array_equal(pts[:, 3], ref[:, 3])
    assert pts[:, 3].min() >= 40000
    assert msg.stamp_ns == 3_000_000_007


def _write_foxglove(path, encoding, schema, topic, d, log_time=1):
    from calibbev.data import mcap_write as mw

    with open(path, "wb") as f:
        backend = mw._ProtobufBackend(f, "zstd", 1 << 20) if encoding == "protobuf" else mw._JsonBackend(
            f, "zstd", 1 << 20)
        backend._write(topic, schema, d, log_time)
        backend.finish()


def test_foxglove_json_is_plain_json_with_base64_data(tmp_path):
    d = {"timestamp": {"sec": 1, "nsec": 2}, "frame_id": "cam", "width": 2, "height": 1, "encoding": "rgb8",
         "step": 6, "data": bytes([1, 2, 3, 4, 5, 6])}
    path = tmp_path / "j.mcap"
    _write_foxglove(path, "json", "foxglove.RawImage", "/img", d)
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        [(schema, ch, m)] = list(make_reader(f).iter_messages(log_time_order=False))
    assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
    raw = json.loads(m.data)
    assert base64.b64decode(raw["data"]) == bytes([1, 2, 3, 4, 5, 6])
    assert json.loads(schema.data)["properties"]["data"]["contentEncoding"] == "base64"
    [(_, img)] = _decode_all(path)
    np.testing.assert_array_equal(img.to_rgb(), np.array([[[1, 2, 3], [4, 5, 6]]], np.uint8))


# ----------------------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------------------


def _padded(rows: np.ndarray, step: int) -> bytes:
    h = rows.shape[0]
    flat = np.ascontiguousarray(rows).reshape(h, -1).view(np.uint8)
    out = np.full((h, step), 0x5A, np.uint8)
    out[:, :flat.shape[1]] = flat
    return out.tobytes()


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "8UC3"])
def test_raw_image_encodings_with_row_padding(encoding):
    rng = np.random.default_rng(1)
    h, w = 5, 7
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    grey = rng.integers(0, 256, (h, w), dtype=np.uint8)
    if encoding == "rgb8":
        px, want = rgb, rgb
    elif encoding in ("bgr8", "8UC3"):
        px, want = rgb[:, :, ::-1].copy(), rgb
    elif encoding == "rgba8":
        px, want = np.concatenate([rgb, np.full((h, w, 1), 9, np.uint8)], 2), rgb
    elif encoding == "bgra8":
        px, want = np.concatenate([rgb[:, :, ::-1], np.full((h, w, 1), 9, np.uint8)], 2), rgb
    elif encoding == "mono8":
        px, want = grey, np.repeat(grey[:, :, None], 3, 2)
    else:
        v16 = grey.astype(np.uint16) * 256 + 77  # low byte is noise: v >> 8 recovers grey
        px, want = v16.astype("<u2"), np.repeat(grey[:, :, None], 3, 2)
    bpp = px.reshape(h, w, -1).view(np.uint8).shape[2] if px.ndim == 3 else px.dtype.itemsize
    step = w * bpp + 5
    got = raw_image_to_rgb(_padded(px, step), w, h, encoding, step)
    np.testing.assert_array_equal(got, want)
    assert got.flags.writeable and got.flags.c_contiguous
    if encoding == "mono16":
        be = _padded(px.astype(">u2"), step)
        np.testing.assert_array_equal(raw_image_to_rgb(be, w, h, encoding, step, big_endian=True), want)


def test_raw_image_errors():
    with pytest.raises(MessageDecodeError, match="needs"):
        raw_image_to_rgb(b"\0" * 20, 4, 2, "rgb8", 12)
    with pytest.raises(MessageDecodeError, match="step"):
        raw_image_to_rgb(b"\0" * 100, 4, 2, "rgb8", 8)
    with pytest.raises(UnsupportedFormatError, match="yuv422"):
        raw_image_to_rgb(b"\0" * 100, 4, 2, "yuv422", 8)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_compressed_header_size_and_decode(ext):
    rng = np.random.default_rng(2)
    rgb = (np.add.outer(np.arange(37), np.arange(53))[:, :, None] * np.array([1, 2, 3])).astype(np.uint8)
    rgb = np.ascontiguousarray(rgb) + rng.integers(0, 2, rgb.shape, dtype=np.uint8)
    ok, buf = cv2.imencode(ext, rgb[:, :, ::-1])
    assert ok
    data = buf.tobytes()
    assert compressed_image_size(data) == (53, 37)
    msg = ImageMessage("/c", "cam", 0, True, "jpeg" if ext == ".jpg" else "png", data, 53, 37)
    got = msg.to_rgb()
    if ext == ".png":
        np.testing.assert_array_equal(got, rgb)
    else:
        assert np.abs(got.astype(int) - rgb.astype(int)).mean() < 4
    assert compressed_image_size(b"not an image") is None
    with pytest.raises(MessageDecodeError, match="imdecode"):
        ImageMessage("/c", "cam", 0, True, "jpeg", b"\xff\xd8garbage", 0, 0).to_rgb()


def test_camera_info_and_tf_decode_in_ros2(tmp_path):
    info = {"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam_optical"}, "height": 480, "width": 640,
            "distortion_model": "rational_polynomial", "d": [0.1, -0.2, 0.001, 0.002, 0.0, 0.01, 0.02, 0.03],
            "k": [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
    tf = {"transforms": [{"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "base"}, "child_frame_id": "cam",
                          "transform": {"translation": {"x": 1.0, "y": 2.0, "z": 3.0},
                                        "rotation": {"x": 0.0, "y": 0.0, "z": 0.7071067811865476,
                                                     "w": 0.7071067811865476}}}]}
    _write_ros2(tmp_path / "i.mcap", [("/cam/camera_info", "sensor_msgs/msg/CameraInfo", info, 5),
                                      ("/tf_static", "tf2_msgs/msg/TFMessage", tf, 5)])
    (_, ci), (_, tfm) = _decode_all(tmp_path / "i.mcap")
    np.testing.assert_allclose(ci.K, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    assert ci.D == info["d"] and ci.distortion_model == "rational_polynomial" and (ci.width, ci.height) == (640, 480)
    [t] = tfm.transforms
    assert (t.parent, t.child) == ("base", "cam")
    np.testing.assert_allclose(t.parent_T_child @ np.array([1.0, 0, 0, 1]), [1.0, 3.0, 3.0, 1.0], atol=1e-12)


def test_ros2idl_and_unknown_encodings_are_refused(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "idl.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "t")
        sid = w.register_schema("sensor_msgs/msg/Image", "ros2idl", b"module sensor_msgs { };")
        cid = w.register_channel("/img", "cdr", sid)
        w.add_message(cid, 1, b"\0\1\0\0", 1)
        sid2 = w.register_schema("sensor_msgs/msg/PointCloud2", "", b"")
        cid2 = w.register_channel("/pts", "cbor", sid2)
        w.add_message(cid2, 2, b"\0", 2)
        w.finish()
    log = open_log(path)
    dec = MessageDecoder()
    recs = list(log._iter_records(_PassState()))
    with pytest.raises(UnsupportedFormatError, match="ros2idl"):
        dec.decode(*recs[0])
    with pytest.raises(UnsupportedFormatError, match="cbor"):
        dec.decode(*recs[1])


def test_single_foxglove_frame_transform_on_a_static_topic(tmp_path):
    """``foxglove.FrameTransform`` (singular) on /tf_static feeds the draft rig like FrameTransforms does."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from mcap_protobuf.writer import Writer

    from calibbev.data.mcap_rig import draft_rig_from_log

    M = make_se3(quat_to_matrix(np.array([0.6, 0.0, 0.8, 0.0])), np.array([0.5, -0.25, 2.0]))
    path = tmp_path / "ft.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        tf = FrameTransform(parent_frame_id="base_link", child_frame_id="lidar")
        tf.translation.x, tf.translation.y, tf.translation.z = M[:3, 3]
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = 0.6, 0.0, 0.8, 0.0
        w.write_message("/tf_static", tf, log_time=1, publish_time=1)
        from calibbev.data import mcap_write as mw

        cloud = mw._FoxgloveBase()._cloud_dict("lidar", np.ones((4, 4), np.float32), 2)
        w.write_message("/lidar/points", mw._fill_pb(mw._pb_classes()["foxglove.PointCloud"](), cloud), log_time=2,
                        publish_time=2)
        w.finish()
    [(_, t)] = [x for x in _decode_all(path) if x[0] == "/tf_static"]
    assert [(s.parent, s.child) for s in t.transforms] == [("base_link", "lidar")]
    rig = draft_rig_from_log(path)
    np.testing.assert_allclose(rig.base_T("lidar"), M, atol=1e-12)
