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
    with pytest.raises(UnsupportedFormatError, match="nv21"):
        raw_image_to_rgb(b"\0" * 100, 4, 2, "nv21", 8)


@pytest.mark.parametrize("ext", [".png", ".jpg", ".webp"])
def test_compressed_header_size_and_decode(ext):
    rng = np.random.default_rng(2)
    rgb = (np.add.outer(np.arange(37), np.arange(53))[:, :, None] * np.array([1, 2, 3])).astype(np.uint8)
    rgb = np.ascontiguousarray(rgb) + rng.integers(0, 2, rgb.shape, dtype=np.uint8)
    ok, buf = cv2.imencode(ext, rgb[:, :, ::-1])
    assert ok
    data = buf.tobytes()
    assert compressed_image_size(data) == (53, 37)
    msg = ImageMessage("/c", "cam", 0, True, {".jpg": "jpeg", ".png": "png", ".webp": "webp"}[ext], data, 53, 37)
    got = msg.to_rgb()
    if ext == ".webp":  # lossless (VP8L) and lossy (VP8, quality < 101) WebP have different headers
        ok, lossy = cv2.imencode(ext, rgb[:, :, ::-1], [cv2.IMWRITE_WEBP_QUALITY, 90])
        assert ok and lossy.tobytes()[12:16] == b"VP8 " and compressed_image_size(lossy.tobytes()) == (53, 37)
        lossy_rgb = ImageMessage("/c", "cam", 0, True, "webp", lossy.tobytes(), 53, 37).to_rgb()
        assert np.abs(lossy_rgb.astype(int) - rgb.astype(int)).mean() < 6
        assert data[12:16] == b"VP8L"
        np.testing.assert_array_equal(got, rgb)
    elif ext == ".png":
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


# ---- Bayer, YUV 4:2:2 and 16-bit colour (real camera drivers) ----


def _smooth_rgb(h: int, w: int) -> np.ndarray:
    """A smooth colour image: a demosaicer recovers it to within a few grey levels away from the border."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 128 + 100 * np.sin(x / 9.0)
    g = 128 + 100 * np.cos(y / 11.0)
    b = 128 + 80 * np.sin((x + y) / 13.0)
    return np.clip(np.stack([r, g, b], 2), 0, 255).round().astype(np.uint8)


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic of ``rgb`` written by hand: ``pattern`` names the colours of the 2x2 block at (0, 0) in
    reading order (ROS naming), e.g. ``rggb`` = R at (0,0), G at (0,1) and (1,0), B at (1,1)."""
    idx = {"r": 0, "g": 1, "b": 2}
    out = np.zeros(rgb.shape[:2], np.uint8)
    for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, idx[pattern[k]]]
    return out


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_mosaics_demosaic_to_the_image_they_were_made_from(pattern):
    rgb = _smooth_rgb(24, 32)
    mosaic = _mosaic(rgb, pattern)
    step = 32 + 6
    got = raw_image_to_rgb(_padded(mosaic, step), 32, 24, f"bayer_{pattern}8", step)
    assert got.shape == (24, 32, 3) and got.flags.writeable
    inner = (slice(2, -2), slice(2, -2))
    err = np.abs(got[inner].astype(int) - rgb[inner].astype(int))
    assert err.mean() < 3 and err.max() < 20, (err.mean(), err.max())
    # a wrong pattern (another ROS name for the same bytes) gives channels swapped or green shifted: far off
    other = {"rggb": "bggr", "bggr": "rggb", "gbrg": "grbg", "grbg": "gbrg"}[pattern]
    wrong = raw_image_to_rgb(_padded(mosaic, step), 32, 24, f"bayer_{other}8", step)
    assert np.abs(wrong[inner].astype(int) - rgb[inner].astype(int)).mean() > 10
    # 16-bit: a 12-bit sensor's mosaic in 16-bit words (values up to 4095) gives the same picture
    m16 = (mosaic.astype(np.uint16) << 4) | 0x7
    got16 = raw_image_to_rgb(_padded(m16.astype("<u2"), 64 + 4), 32, 24, f"bayer_{pattern}16", 64 + 4)
    assert np.abs(got16.astype(int) - got.astype(int)).max() <= 1


def _yuv422(rgb: np.ndarray, order: str) -> np.ndarray:
    """BT.601 studio-range YUV 4:2:2 of ``rgb`` written by hand (U, V averaged over each pixel pair), bytes in
    ``order`` (``uyvy`` or ``yuyv``)."""
    f = rgb.astype(np.float64)
    y = 16 + (65.481 * f[..., 0] + 128.553 * f[..., 1] + 24.966 * f[..., 2]) / 255
    u = 128 + (-37.797 * f[..., 0] - 74.203 * f[..., 1] + 112.0 * f[..., 2]) / 255
    v = 128 + (112.0 * f[..., 0] - 93.786 * f[..., 1] - 18.214 * f[..., 2]) / 255
    u2, v2 = (u[:, 0::2] + u[:, 1::2]) / 2, (v[:, 0::2] + v[:, 1::2]) / 2
    h, w = rgb.shape[:2]
    out = np.zeros((h, w, 2), np.float64)
    if order == "uyvy":
        out[:, :, 1] = y
        out[:, 0::2, 0], out[:, 1::2, 0] = u2, v2
    else:
        out[:, :, 0] = y
        out[:, 0::2, 1], out[:, 1::2, 1] = u2, v2
    return np.clip(out.round(), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("encoding,order", [("yuv422", "uyvy"), ("uyvy", "uyvy"), ("yuyv", "yuyv"),
                                            ("yuv422_yuy2", "yuyv"), ("yuy2", "yuyv")])
def test_yuv422_images_convert_back_to_their_rgb(encoding, order):
    rgb = _smooth_rgb(10, 16)
    rgb[:, :4] = [220, 30, 40]  # flat colour patches: a swapped U/V or a wrong byte order is far off there
    rgb[:, 4:8] = [30, 60, 220]
    step = 16 * 2 + 4
    got = raw_image_to_rgb(_padded(_yuv422(rgb, order), step), 16, 10, encoding, step)
    err = np.abs(got.astype(int) - rgb.astype(int))
    assert err[:, :8].max() <= 3, err[:, :8].max()
    assert err.mean() < 4
    swapped = raw_image_to_rgb(_padded(_yuv422(rgb, order), step), 16, 10, "yuyv" if order == "uyvy" else "uyvy",
                               step)
    assert np.abs(swapped[:, :8].astype(int) - rgb[:, :8].astype(int)).mean() > 30


def test_yuv422_odd_width_and_tiny_bayer_are_refused_by_name():
    with pytest.raises(MessageDecodeError, match="even width"):
        raw_image_to_rgb(b"\0" * 200, 5, 4, "yuv422", 10, topic="/cam")
    with pytest.raises(MessageDecodeError, match="2x2"):
        raw_image_to_rgb(b"\0" * 8, 8, 1, "bayer_rggb8", 8)
    with pytest.raises(MessageDecodeError, match="needs"):
        raw_image_to_rgb(b"\0" * 10, 8, 4, "bayer_rggb16", 16)


@pytest.mark.parametrize("encoding", ["rgb16", "bgr16", "rgba16", "bgra16", "16UC3"])
def test_16_bit_colour_images(encoding):
    rgb = _smooth_rgb(6, 9)
    px = rgb.astype(np.uint16) * 256 + 200  # full 16-bit range: the high byte is the picture
    if encoding in ("bgr16", "bgra16", "16UC3"):
        px = px[:, :, ::-1]
    if encoding.endswith("a16"):
        px = np.concatenate([px, np.full((6, 9, 1), 65535, np.uint16)], 2)
    ch = px.shape[2]
    step = 9 * ch * 2 + 2
    got = raw_image_to_rgb(_padded(px.astype("<u2"), step), 9, 6, encoding, step)
    np.testing.assert_array_equal(got, rgb)
    big = raw_image_to_rgb(_padded(px.astype(">u2"), step), 9, 6, encoding, step, big_endian=True)
    np.testing.assert_array_equal(big, rgb)


def test_12_bit_mono16_is_scaled_to_the_full_8_bit_range():
    grey = np.arange(0, 256, 4, dtype=np.uint16).reshape(8, 8)
    v12 = grey << 4  # 12-bit values in 16-bit words: >> 8 would make it 0..15, nearly black
    got = raw_image_to_rgb(v12.astype("<u2").tobytes(), 8, 8, "mono16", 16)
    np.testing.assert_array_equal(got[:, :, 0], grey.astype(np.uint8))
    assert got.max() == 252


def test_a_bayer_ros2_image_and_a_webp_foxglove_image_decode_from_a_log(tmp_path):
    rgb = _smooth_rgb(16, 20)
    mosaic = _mosaic(rgb, "grbg")
    img = {"header": {"stamp": {"sec": 2, "nanosec": 0}, "frame_id": "cam"}, "height": 16, "width": 20,
           "encoding": "bayer_grbg8", "is_bigendian": 0, "step": 20, "data": mosaic.tobytes()}
    _write_ros2(tmp_path / "b.mcap", [("/cam/image_raw", "sensor_msgs/msg/Image", img, 5)])
    [(_, msg)] = _decode_all(tmp_path / "b.mcap")
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(msg.to_rgb()[inner].astype(int) - rgb[inner].astype(int)).mean() < 3
    ok, buf = cv2.imencode(".webp", rgb[:, :, ::-1], [cv2.IMWRITE_WEBP_QUALITY, 101])
    assert ok
    d = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "format": "webp", "data": buf.tobytes()}
    _write_foxglove(tmp_path / "w.mcap", "protobuf", "foxglove.CompressedImage", "/cam/compressed", d)
    [(_, cmsg)] = _decode_all(tmp_path / "w.mcap")
    assert (cmsg.encoding, cmsg.width, cmsg.height) == ("webp", 20, 16)
    np.testing.assert_array_equal(cmsg.to_rgb(), rgb)


def test_broken_and_oversized_webp_are_refused_before_decoding():
    from calibbev.data.mcap_decode import McapLimits
    from calibbev.errors import LimitExceededError

    with pytest.raises(MessageDecodeError, match="imdecode"):
        ImageMessage("/c", "cam", 0, True, "webp", b"RIFF\x20\0\0\0WEBPVP8 garbage-garbage-garbage", 0, 0).to_rgb()
    # a VP8X (extended) header announcing 40000 x 30000 pixels: refused from the header, nothing is allocated
    vp8x = b"RIFF" + (100).to_bytes(4, "little") + b"WEBPVP8X" + (10).to_bytes(4, "little") + b"\0" * 4 \
        + (40000 - 1).to_bytes(3, "little") + (30000 - 1).to_bytes(3, "little") + b"\0" * 40
    assert compressed_image_size(vp8x) == (40000, 30000)
    with pytest.raises(LimitExceededError, match="40000"):
        ImageMessage("/c", "cam", 0, True, "webp", vp8x, 0, 0).to_rgb(McapLimits())
