"""Write rigs and frames to MCAP logs in ROS 2 (CDR), Foxglove protobuf or Foxglove JSON encoding.

A log written here carries its own rig: ``/tf_static`` (``tf2_msgs/msg/TFMessage`` or ``foxglove.FrameTransforms``)
with every ``parent_T_frame`` of the rig, one camera-info message (``sensor_msgs/msg/CameraInfo`` or
``foxglove.CameraCalibration``) next to every image (as real camera drivers publish them), and optionally the rig
JSON as an MCAP metadata record named ``calibbev.rig`` (the ground truth, for simulated logs).

Topics come from the rig (``Sensor.topic``, ``Sensor.camera_info_topic``); when a sensor has none, the defaults are
``/<id>/image`` (raw), ``/<id>/image/compressed`` (jpeg/png) or ``/<id>/video`` (h264, h265, vp9:
``foxglove.CompressedVideo`` or ``foxglove_msgs/msg/CompressedVideo``, one packet per image), ``/<id>/camera_info`` and
``/<id>/points``.

The ROS 2 path uses ``mcap_ros2.writer.Writer`` with the hand-written message definitions below (nested types are
named ``std_msgs/Header``, not ``std_msgs/msg/Header``: the library's parser needs that form). The protobuf path uses
``mcap_protobuf.writer.Writer`` with the ``foxglove_schemas_protobuf`` classes. Foxglove JSON has no helper library,
so it uses ``mcap.writer.Writer`` directly, with JSON Schemas derived from the same protobuf descriptors.
"""

from __future__ import annotations

import base64
import hashlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np

from calibbev.data.ego_motion import CAMERA_POSE_KEY, LIDAR_POSE_KEY, POSE_KEY
from calibbev.data.frame import Frame
from calibbev.data.video import VIDEO_ENCODERS, VideoEncoder
from calibbev.errors import BadInputError, ShapeError, UnsupportedFormatError
from calibbev.rig import Rig, Sensor

Encoding = Literal["ros2", "foxglove-protobuf", "foxglove-json"]
ImageFormat = Literal["raw", "jpeg", "png", "h264", "h265", "vp9"]
Compression = Literal["zstd", "lz4", "none"]
ENCODINGS: tuple[str, ...] = ("ros2", "foxglove-protobuf", "foxglove-json")
IMAGE_FORMATS: tuple[str, ...] = ("raw", "jpeg", "png", *VIDEO_ENCODERS)
COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")

#: Name of the MCAP metadata record that holds a rig (the ground truth of a simulated log).
RIG_METADATA_NAME = "calibbev.rig"
TF_STATIC_TOPIC = "/tf_static"

# ----------------------------------------------------------------------------------------------------------------------
# Topic names
# ----------------------------------------------------------------------------------------------------------------------


def image_topic(sensor: Sensor, image_format: str = "raw") -> str:
    """The topic a camera's images go to: the rig's ``topic``, else ``/<id>/image``, ``/<id>/image/compressed`` or
    ``/<id>/video``."""
    if sensor.topic:
        return sensor.topic
    if image_format in VIDEO_ENCODERS:
        return f"/{sensor.id}/video"
    return f"/{sensor.id}/image" + ("" if image_format == "raw" else "/compressed")


def camera_info_topic(sensor: Sensor) -> str:
    return sensor.camera_info_topic or f"/{sensor.id}/camera_info"


def cloud_topic(sensor: Sensor) -> str:
    return sensor.topic or f"/{sensor.id}/points"


# ----------------------------------------------------------------------------------------------------------------------
# ROS 2 message definitions (the ros2msg text a rosbag2 recorder would write, with dependencies appended)
# ----------------------------------------------------------------------------------------------------------------------

_SEP = "\n" + "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"

ROS2_MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/Image": _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data",
        _HEADER, _TIME,
    ]),
    "sensor_msgs/msg/CompressedImage": _SEP.join([
        "std_msgs/Header header\nstring format\nuint8[] data", _HEADER, _TIME,
    ]),
    "foxglove_msgs/msg/CompressedVideo": _SEP.join([
        "builtin_interfaces/Time timestamp\nstring frame_id\nuint8[] data\nstring format", _TIME,
    ]),
    "sensor_msgs/msg/CameraInfo": _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
        "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi",
        _HEADER, _TIME,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
        "bool do_rectify",
    ]),
    "sensor_msgs/msg/PointCloud2": _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
        _HEADER, _TIME,
        "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\n"
        "uint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count",
    ]),
    "tf2_msgs/msg/TFMessage": _SEP.join([
        "geometry_msgs/TransformStamped[] transforms",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform",
        _HEADER, _TIME,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    ]),
    "nav_msgs/msg/Odometry": _SEP.join([
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist",
        _HEADER, _TIME,
        "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance",
        "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
        "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z",
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
        "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance",
        "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
    ]),
}

# ----------------------------------------------------------------------------------------------------------------------
# Message contents, encoding-neutral
# ----------------------------------------------------------------------------------------------------------------------


def _split_ns(stamp_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nsec


def _frames_parents_first(rig: Rig) -> list[tuple[str, Any]]:
    """``(frame_id, Extrinsic)`` for every sensor and static frame, each after its parent."""
    entries = {s.frame_id: s.extrinsic for s in rig.sensors}
    entries.update({f.frame_id: f.extrinsic for f in rig.frames})
    done: set[str] = {rig.base_frame}
    out: list[tuple[str, Any]] = []
    pending = list(entries)
    while pending:
        rest = []
        for fid in pending:
            if entries[fid].parent in done:
                out.append((fid, entries[fid]))
                done.add(fid)
            else:
                rest.append(fid)
        if len(rest) == len(pending):  # cannot happen for a validated rig
            raise BadInputError(f"rig {rig.name!r}: frames {rest} are not connected to {rig.base_frame!r}")
        pending = rest
    return out


def _t_q_xyzw(parent_T_child: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 transform as ``(t (3,), q_xyzw (4,))``, the order ROS and Foxglove messages spell a rotation in."""
    from calibbev.geometry import matrix_to_quat

    T = np.asarray(parent_T_child, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ShapeError(f"a transform must be a finite 4x4 matrix, got shape {T.shape}")
    w, x, y, z = np.asarray(matrix_to_quat(T[:3, :3]), np.float64)
    return T[:3, 3].copy(), np.array([x, y, z, w])


def _transforms(rig: Rig) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(parent, child, t (3,), q_xyzw (4,))`` for every frame of the rig, parents first."""
    out = []
    for fid, ext in _frames_parents_first(rig):
        t = ext.translation.as_array()
        r = ext.rotation
        out.append((ext.parent, fid, t, np.array([r.qx, r.qy, r.qz, r.qw])))
    return out


def _frame_poses(frame: Frame) -> list[tuple[int, np.ndarray]]:
    """``(stamp, world_T_rig)`` a frame knows: at its sweep (meta ``world_T_rig``), at each camera's capture (meta
    ``camera_world_T_rig``: one 4x4 for all cameras, or camera id -> 4x4), at each LiDAR stamped away from the frame
    (meta ``lidar_world_T_rig``: LiDAR id -> 4x4) and where a rolling sweep began (meta ``sweep_start``:
    ``stamp_ns`` and ``world_T_rig``)."""
    meta = frame.meta or {}
    if POSE_KEY not in meta:
        return []
    out = {int(frame.timestamp_ns): np.asarray(meta[POSE_KEY], np.float64)}
    start = meta.get("sweep_start")
    if isinstance(start, dict) and "stamp_ns" in start and "world_T_rig" in start:
        out.setdefault(int(start["stamp_ns"]), np.asarray(start["world_T_rig"], np.float64))
    for lid, T in (meta.get(LIDAR_POSE_KEY) or {}).items():  # LiDARs stamped away from the frame
        if lid in frame.clouds:
            out[int(frame.clouds[lid].stamp_ns)] = np.asarray(T, np.float64)
    cams = meta.get(CAMERA_POSE_KEY)
    if cams is not None:
        per = cams if isinstance(cams, dict) else {c: cams for c in frame.images}
        for c, T in per.items():
            if c in frame.images:
                out[int(frame.images[c].stamp_ns)] = np.asarray(T, np.float64)
    return sorted(out.items())


def _camera_info_values(sensor: Sensor) -> tuple[str, list[float], list[float], list[float]]:
    """``(distortion_model, D, K (9), P (12))`` as ROS writes them. An undistorted camera is written as ``plumb_bob``
    with five zeros, which is what ROS drivers publish for a rectified image."""
    intr = sensor.intrinsics
    assert intr is not None
    if intr.distortion_model == "none":
        model, D = "plumb_bob", [0.0] * 5
    else:
        model, D = intr.distortion_model, [float(d) for d in intr.D]
    K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return model, D, [float(v) for v in K], [float(v) for v in P]


def foxglove_camera_model(sensor: Sensor) -> tuple[str, list[float]]:
    """``(distortion_model, D)`` of a camera as Foxglove's ``CameraCalibration`` names them: ``plumb_bob`` (k1, k2,
    p1, p2, k3; four coefficients get k3 = 0, the same model), ``rational_polynomial`` (eight), ``kannala_brandt``
    (OpenCV's fisheye, the rig's ``equidistant``); an undistorted camera is ``plumb_bob`` with five zeros. The
    reader maps these names back (:mod:`calibbev.data.mcap_rig`)."""
    intr = sensor.intrinsics
    assert intr is not None
    D = [float(d) for d in intr.D]
    if intr.distortion_model == "none":
        return "plumb_bob", [0.0] * 5
    if intr.distortion_model == "equidistant":
        return "kannala_brandt", D
    if len(D) == 8:
        return "rational_polynomial", D
    return "plumb_bob", D + [0.0] * (5 - len(D))


def _cloud_layout(ring: np.ndarray | None, time_ns: np.ndarray | None) -> tuple[int, list[tuple[str, int, str]]]:
    """``(point_step, [(name, offset, type)])`` of :func:`_cloud_bytes` records: x, y, z, intensity float32 (16
    bytes), then with ``ring`` a uint16 ring index at byte 16 (2 bytes of padding after it), then with ``time_ns`` an
    int32 ``t`` (ns from the stamp, the convention of Ouster's ``t``; :data:`calibbev.data.frame.MAX_POINT_TIME_NS`
    keeps it in range)."""
    fields = [(name, off, "f4") for name, off in _XYZI_FIELDS]
    step = 16
    if ring is not None:
        fields.append(("ring", step, "u2"))
        step += 4
    if time_ns is not None:
        fields.append(("t", step, "i4"))
        step += 4
    return step, fields


def _cloud_bytes(points: np.ndarray, ring: np.ndarray | None = None, time_ns: np.ndarray | None = None) -> bytes:
    """Packed records (:func:`_cloud_layout`)."""
    pts = np.ascontiguousarray(points, dtype="<f4")  # P, 4: x, y, z, intensity
    if ring is None and time_ns is None:
        return pts.tobytes()
    step, fields = _cloud_layout(ring, time_ns)
    extra = fields[4:]
    rec = np.zeros(len(pts), np.dtype({"names": ["p", *(f[0] for f in extra)],
                                       "formats": [("<f4", 4), *("<" + f[2] for f in extra)],
                                       "offsets": [0, *(f[1] for f in extra)], "itemsize": step}))
    rec["p"] = pts
    if ring is not None:
        rec["ring"] = ring
    if time_ns is not None:
        rec["t"] = time_ns
    return rec.tobytes()


def _encode_image(rgb: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    import cv2

    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise BadInputError(f"cv2.imencode failed to encode a {rgb.shape} image as {image_format}")
    return buf.tobytes()


_XYZI_FIELDS = (("x", 0), ("y", 4), ("z", 8), ("intensity", 12))
_ROS_TYPES = {"f4": 7, "u2": 4, "i4": 5}  # sensor_msgs/PointField datatypes
_FOXGLOVE_TYPES = {"f4": 7, "u2": 3, "i4": 6}  # foxglove PackedElementField.NumericType

# ----------------------------------------------------------------------------------------------------------------------
# Backends
# ----------------------------------------------------------------------------------------------------------------------


def _mcap_compression(compression: str) -> Any:
    from mcap.writer import CompressionType

    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]


class _Ros2Backend:
    log_delay_ns = 0  # log time - header stamp (McapLogWriter's log_delay_ns)

    def __init__(self, stream: Any, compression: str, chunk_size: int) -> None:
        from mcap_ros2.writer import Writer

        self.w = Writer(stream, chunk_size=chunk_size, compression=_mcap_compression(compression))
        self.schemas = {name: self.w.register_msgdef(name, text) for name, text in ROS2_MSGDEFS.items()}

    def _write(self, topic: str, schema: str, msg: dict, stamp_ns: int) -> None:
        t = stamp_ns + self.log_delay_ns
        self.w.write_message(topic, self.schemas[schema], msg, log_time=t, publish_time=t)

    @staticmethod
    def _header(stamp_ns: int, frame_id: str) -> dict:
        sec, nsec = _split_ns(stamp_ns)
        return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}

    def tf_static(self, topic: str, rig: Rig, stamp_ns: int) -> None:
        self.tf(topic, _transforms(rig), stamp_ns)

    def tf(self, topic: str, items: list[tuple[str, str, np.ndarray, np.ndarray]], stamp_ns: int) -> None:
        transforms = [
            {"header": self._header(stamp_ns, parent), "child_frame_id": child,
             "transform": {"translation": {"x": t[0], "y": t[1], "z": t[2]},
                           "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}}
            for parent, child, t, q in items
        ]
        self._write(topic, "tf2_msgs/msg/TFMessage", {"transforms": transforms}, stamp_ns)

    def odometry(self, topic: str, parent: str, child: str, t: np.ndarray, q: np.ndarray, stamp_ns: int) -> None:
        zero3, zero36 = {"x": 0.0, "y": 0.0, "z": 0.0}, [0.0] * 36
        msg = {"header": self._header(stamp_ns, parent), "child_frame_id": child,
               "pose": {"pose": {"position": {"x": t[0], "y": t[1], "z": t[2]},
                                 "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}},
                        "covariance": zero36},
               "twist": {"twist": {"linear": zero3, "angular": zero3}, "covariance": zero36}}
        self._write(topic, "nav_msgs/msg/Odometry", msg, stamp_ns)

    def camera_info(self, topic: str, sensor: Sensor, stamp_ns: int) -> None:
        model, D, K, P = _camera_info_values(sensor)
        intr = sensor.intrinsics
        assert intr is not None
        msg = {"header": self._header(stamp_ns, sensor.frame_id), "height": intr.height, "width": intr.width,
               "distortion_model": model, "d": D, "k": K, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": P,
               "binning_x": 0, "binning_y": 0,
               "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        self._write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns)

    def image(self, topic: str, frame_id: str, rgb: np.ndarray, stamp_ns: int, image_format: str,
              jpeg_quality: int) -> None:
        header = self._header(stamp_ns, frame_id)
        if image_format == "raw":
            h, w = rgb.shape[:2]
            msg = {"header": header, "height": h, "width": w, "encoding": "rgb8", "is_bigendian": 0, "step": w * 3,
                   "data": np.ascontiguousarray(rgb).tobytes()}
            self._write(topic, "sensor_msgs/msg/Image", msg, stamp_ns)
        else:
            msg = {"header": header, "format": image_format, "data": _encode_image(rgb, image_format, jpeg_quality)}
            self._write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns)

    def video(self, topic: str, frame_id: str, packet: bytes, stamp_ns: int, fmt: str) -> None:
        sec, nsec = _split_ns(stamp_ns)
        msg = {"timestamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id, "data": packet, "format": fmt}
        self._write(topic, "foxglove_msgs/msg/CompressedVideo", msg, stamp_ns)

    def cloud(self, topic: str, frame_id: str, points: np.ndarray, stamp_ns: int,
              ring: np.ndarray | None = None, time_ns: np.ndarray | None = None) -> None:
        n = int(points.shape[0])
        step, layout = _cloud_layout(ring, time_ns)
        fields = [{"name": name, "offset": off, "datatype": _ROS_TYPES[t], "count": 1} for name, off, t in layout]
        msg = {"header": self._header(stamp_ns, frame_id), "height": 1, "width": n, "fields": fields,
               "is_bigendian": False, "point_step": step, "row_step": step * n,
               "data": _cloud_bytes(points, ring, time_ns),
               "is_dense": True}
        self._write(topic, "sensor_msgs/msg/PointCloud2", msg, stamp_ns)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.w.add_metadata(name, data)

    def finish(self) -> None:
        self.w.finish()


class _FoxgloveBase:
    """Builds Foxglove messages as dicts; the protobuf and JSON backends serialise them differently."""

    log_delay_ns = 0  # log time - header stamp (McapLogWriter's log_delay_ns)

    @staticmethod
    def _ts(stamp_ns: int) -> dict:
        sec, nsec = _split_ns(stamp_ns)
        return {"sec": sec, "nsec": nsec}

    def _tf_dict(self, items: list[tuple[str, str, np.ndarray, np.ndarray]], stamp_ns: int) -> dict:
        return {"transforms": [
            {"timestamp": self._ts(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
             "translation": {"x": t[0], "y": t[1], "z": t[2]},
             "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}
            for parent, child, t, q in items
        ]}

    def _calib_dict(self, sensor: Sensor, stamp_ns: int) -> dict:
        _, _, K, P = _camera_info_values(sensor)
        model, D = foxglove_camera_model(sensor)
        intr = sensor.intrinsics
        assert intr is not None
        return {"timestamp": self._ts(stamp_ns), "frame_id": sensor.frame_id, "width": intr.width,
                "height": intr.height, "distortion_model": model, "D": D, "K": K,
                "R": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "P": P}

    def _image_dict(self, frame_id: str, rgb: np.ndarray, stamp_ns: int, image_format: str,
                    jpeg_quality: int) -> tuple[str, dict]:
        if image_format == "raw":
            h, w = rgb.shape[:2]
            return "foxglove.RawImage", {"timestamp": self._ts(stamp_ns), "frame_id": frame_id, "width": w,
                                         "height": h, "encoding": "rgb8", "step": w * 3,
                                         "data": np.ascontiguousarray(rgb).tobytes()}
        return "foxglove.CompressedImage", {"timestamp": self._ts(stamp_ns), "frame_id": frame_id,
                                            "format": image_format,
                                            "data": _encode_image(rgb, image_format, jpeg_quality)}

    def _cloud_dict(self, frame_id: str, points: np.ndarray, stamp_ns: int, ring: np.ndarray | None = None,
                    time_ns: np.ndarray | None = None) -> dict:
        step, layout = _cloud_layout(ring, time_ns)
        return {"timestamp": self._ts(stamp_ns), "frame_id": frame_id,
                "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "point_stride": step,
                "fields": [{"name": name, "offset": off, "type": _FOXGLOVE_TYPES[t]} for name, off, t in layout],
                "data": _cloud_bytes(points, ring, time_ns)}


def _pb_classes() -> dict[str, Any]:
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    return {"foxglove.CameraCalibration": CameraCalibration, "foxglove.CompressedImage": CompressedImage,
            "foxglove.CompressedVideo": CompressedVideo,
            "foxglove.FrameTransforms": FrameTransforms, "foxglove.PointCloud": PointCloud,
            "foxglove.RawImage": RawImage}


def _fill_pb(msg: Any, d: dict) -> Any:
    """Fill a protobuf message from a Foxglove-style dict (timestamps as ``{sec, nsec}``)."""
    for k, v in d.items():
        fd = msg.DESCRIPTOR.fields_by_name[k]
        if fd.message_type is not None and fd.message_type.full_name == "google.protobuf.Timestamp":
            getattr(msg, k).seconds, getattr(msg, k).nanos = int(v["sec"]), int(v["nsec"])
        elif fd.message_type is not None and isinstance(v, list):
            for item in v:
                _fill_pb(getattr(msg, k).add(), item)
        elif fd.message_type is not None:
            _fill_pb(getattr(msg, k), v)
        elif isinstance(v, list):
            getattr(msg, k).extend(v)
        else:
            setattr(msg, k, v)
    return msg


class _ProtobufBackend(_FoxgloveBase):
    def __init__(self, stream: Any, compression: str, chunk_size: int) -> None:
        from mcap_protobuf.writer import Writer

        self.w = Writer(stream, chunk_size=chunk_size, compression=_mcap_compression(compression))
        self.classes = _pb_classes()

    def _write(self, topic: str, schema: str, d: dict, stamp_ns: int) -> None:
        msg = _fill_pb(self.classes[schema](), d)
        t = stamp_ns + self.log_delay_ns
        self.w.write_message(topic, msg, log_time=t, publish_time=t)

    def tf_static(self, topic: str, rig: Rig, stamp_ns: int) -> None:
        self.tf(topic, _transforms(rig), stamp_ns)

    def tf(self, topic: str, items: list[tuple[str, str, np.ndarray, np.ndarray]], stamp_ns: int) -> None:
        self._write(topic, "foxglove.FrameTransforms", self._tf_dict(items, stamp_ns), stamp_ns)

    def camera_info(self, topic: str, sensor: Sensor, stamp_ns: int) -> None:
        self._write(topic, "foxglove.CameraCalibration", self._calib_dict(sensor, stamp_ns), stamp_ns)

    def image(self, topic: str, frame_id: str, rgb: np.ndarray, stamp_ns: int, image_format: str,
              jpeg_quality: int) -> None:
        schema, d = self._image_dict(frame_id, rgb, stamp_ns, image_format, jpeg_quality)
        self._write(topic, schema, d, stamp_ns)

    def video(self, topic: str, frame_id: str, packet: bytes, stamp_ns: int, fmt: str) -> None:
        d = {"timestamp": self._ts(stamp_ns), "frame_id": frame_id, "data": packet, "format": fmt}
        self._write(topic, "foxglove.CompressedVideo", d, stamp_ns)

    def cloud(self, topic: str, frame_id: str, points: np.ndarray, stamp_ns: int,
              ring: np.ndarray | None = None, time_ns: np.ndarray | None = None) -> None:
        self._write(topic, "foxglove.PointCloud", self._cloud_dict(frame_id, points, stamp_ns, ring, time_ns),
                    stamp_ns)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.w.add_metadata(name, data)

    def finish(self) -> None:
        self.w.finish()


def foxglove_json_schema(schema_name: str) -> dict[str, Any]:
    """The JSON Schema of a Foxglove message type, derived from its protobuf descriptor with Foxglove's JSON
    conventions: timestamps ``{sec, nsec}``, ``bytes`` as base64 strings, enums as integers."""
    cls = _pb_classes()[schema_name]

    def message(desc: Any) -> dict[str, Any]:
        if desc.full_name == "google.protobuf.Timestamp":
            return {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                     "nsec": {"type": "integer", "minimum": 0}}}
        props = {f.name: field(f) for f in desc.fields}
        return {"type": "object", "title": desc.full_name, "properties": props}

    def scalar(f: Any) -> dict[str, Any]:
        t = f.type
        if f.message_type is not None:
            return message(f.message_type)
        if f.enum_type is not None:
            return {"type": "integer", "description": f"enum {f.enum_type.full_name}",
                    "oneOf": [{"const": v.number, "title": v.name} for v in f.enum_type.values]}
        if t in (f.TYPE_DOUBLE, f.TYPE_FLOAT):
            return {"type": "number"}
        if t == f.TYPE_BOOL:
            return {"type": "boolean"}
        if t == f.TYPE_STRING:
            return {"type": "string"}
        if t == f.TYPE_BYTES:
            return {"type": "string", "contentEncoding": "base64"}
        return {"type": "integer"}

    def field(f: Any) -> dict[str, Any]:
        is_repeated = getattr(f, "is_repeated", None)
        repeated = is_repeated if isinstance(is_repeated, bool) else f.label == f.LABEL_REPEATED
        return {"type": "array", "items": scalar(f)} if repeated else scalar(f)

    out = message(cls.DESCRIPTOR)
    out["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return out


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_jsonable(v) for v in d]
    if isinstance(d, (bytes, bytearray)):
        return base64.b64encode(d).decode("ascii")
    if isinstance(d, np.generic):
        return d.item()
    return d


class _JsonBackend(_FoxgloveBase):
    def __init__(self, stream: Any, compression: str, chunk_size: int) -> None:
        from mcap.writer import Writer

        self.w = Writer(stream, chunk_size=chunk_size, compression=_mcap_compression(compression))
        self.w.start(profile="", library="calibbev")
        self.schema_ids: dict[str, int] = {}
        self.channel_ids: dict[str, int] = {}

    def _write(self, topic: str, schema: str, d: dict, stamp_ns: int) -> None:
        if schema not in self.schema_ids:
            self.schema_ids[schema] = self.w.register_schema(
                schema, "jsonschema", json.dumps(foxglove_json_schema(schema)).encode())
        if topic not in self.channel_ids:
            self.channel_ids[topic] = self.w.register_channel(topic, "json", self.schema_ids[schema])
        data = json.dumps(_jsonable(d), separators=(",", ":")).encode()
        t = stamp_ns + self.log_delay_ns
        self.w.add_message(self.channel_ids[topic], log_time=t, data=data, publish_time=t)

    tf_static = _ProtobufBackend.tf_static
    tf = _ProtobufBackend.tf
    camera_info = _ProtobufBackend.camera_info
    image = _ProtobufBackend.image
    video = _ProtobufBackend.video
    cloud = _ProtobufBackend.cloud

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.w.add_metadata(name, data)

    def finish(self) -> None:
        self.w.finish()


_BACKENDS = {"ros2": _Ros2Backend, "foxglove-protobuf": _ProtobufBackend, "foxglove-json": _JsonBackend}

# ----------------------------------------------------------------------------------------------------------------------
# Public writer
# ----------------------------------------------------------------------------------------------------------------------


def rig_metadata(rig: Rig, role: str = "ground_truth") -> dict[str, str]:
    """The key/value map of the ``calibbev.rig`` metadata record (MCAP metadata values are strings), with the
    SHA-256 of the rig's text: MCAP covers a metadata record with no CRC, and a rig altered in place (a digit of an
    extrinsic) would still parse (the reader checks it, :func:`calibbev.data.mcap_log.McapLog.embedded_rig`)."""
    text = rig.to_json(indent=None)
    return {"rig": text, "role": role, "schema_version": str(rig.schema_version),
            "sha256": hashlib.sha256(text.encode()).hexdigest()}


class McapLogWriter:
    """Writes a rig's frames to an MCAP log, streaming (one frame in memory at a time).

    ``/tf_static`` (and the ``calibbev.rig`` metadata when ``embed_rig``) is written before the first frame, stamped
    with that frame's earliest stamp (or 0 for a log without frames). Each frame's messages are written in stamp
    order: every cloud on its LiDAR's topic, every image on its camera's topic with a camera-info message of the
    same stamp. ``log_time`` = ``publish_time`` = header stamp + ``log_delay_ns``: a recorder that stores messages
    some time after their capture (``log_delay_ns`` > 0, common on real vehicles) writes header stamps that lag log
    time.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, rig: Rig, *, encoding: Encoding = "ros2", compression: Compression = "zstd",
                 image_format: ImageFormat = "raw", jpeg_quality: int = 95, chunk_size: int = 4 * 1024 * 1024,
                 embed_rig: bool = True, gt_rig: Rig | None = None, log_delay_ns: int = 0,
                 odometry_frame: str | None = None, video_keyframe_interval: int = 10) -> None:
        if encoding not in ENCODINGS:
            raise BadInputError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
        if image_format not in IMAGE_FORMATS:
            raise BadInputError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
        if compression not in COMPRESSIONS:
            raise BadInputError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        self.path = Path(path)
        self.rig = rig
        self.encoding = encoding
        self.image_format = image_format
        self.jpeg_quality = jpeg_quality
        if video_keyframe_interval < 1:
            raise BadInputError(f"video_keyframe_interval must be >= 1, got {video_keyframe_interval}")
        self.video_keyframe_interval = int(video_keyframe_interval)
        self._video: dict[str, VideoEncoder] = {}  # one encoder (one stream) per camera topic
        self._embed = (gt_rig or rig) if embed_rig else None
        # with a fixed frame name (e.g. "odom"), frames that carry their poses (the simulator's meta "world_T_rig",
        # and "camera_world_T_rig" per camera when cameras fire at other instants) are written as /tf odometry
        rig_frames = {rig.base_frame, *(s.frame_id for s in rig.sensors)}
        if odometry_frame is not None and (not odometry_frame or odometry_frame in rig_frames):
            raise BadInputError(f"odometry_frame {odometry_frame!r} must be a fixed frame outside the rig")
        self.odometry_frame = odometry_frame
        topics: dict[str, str] = {}
        for s in rig.sensors:
            names = [image_topic(s, image_format), camera_info_topic(s)] if s.type == "camera" else [cloud_topic(s)]
            for t in names:
                if t in topics or t == TF_STATIC_TOPIC:
                    raise BadInputError(f"rig {rig.name!r}: topic {t} is used by both {topics.get(t, 'tf')!r} and "
                                        f"{s.id!r}")
                topics[t] = s.id
        self._stream = open(self.path, "wb")  # closed in close()
        try:
            self._backend = _BACKENDS[encoding](self._stream, compression, chunk_size)
            self._backend.log_delay_ns = int(log_delay_ns)
        except Exception:
            self._stream.close()
            raise
        self._started = False
        self._closed = False
        self.frames_written = 0

    def _start(self, stamp_ns: int) -> None:
        if self._embed is not None:
            self._backend.metadata(RIG_METADATA_NAME, rig_metadata(self._embed))
        self._backend.tf_static(TF_STATIC_TOPIC, self.rig, stamp_ns)
        self._started = True

    def write_frame(self, frame: Frame) -> None:
        """Write one frame's clouds, images and camera infos. The frame must fit the rig (sensor ids, image sizes)."""
        self._check_open()
        frame.check_against(self.rig)
        items: list[tuple[int, int, str, Any]] = []
        for lid, sweep in frame.clouds.items():
            items.append((int(sweep.stamp_ns), 0, lid, sweep))
        for cid, img in frame.images.items():
            items.append((int(img.stamp_ns), 1, cid, img))
        if not items:
            return
        for stamp, _, _, _ in items:
            if stamp < 0 or stamp + self._backend.log_delay_ns < 0:
                raise BadInputError(f"frame {frame.index}: negative stamp or log time ({stamp}, log delay "
                                    f"{self._backend.log_delay_ns} ns)")
        if self.odometry_frame is not None:
            for stamp, pose in _frame_poses(frame):
                if stamp >= 0 and stamp + self._backend.log_delay_ns >= 0:  # (a sweep's start may precede the epoch)
                    items.append((stamp, -1, "", pose))
        items.sort(key=lambda it: (it[0], it[1], it[2]))
        if not self._started:
            self._start(items[0][0])
        for stamp, kind, sid, obj in items:
            if kind == -1:
                self._write_odometry(obj, stamp)
                continue
            s = self.rig.sensor(sid)
            if kind == 0:
                pts = obj.points
                if pts.ndim != 2 or pts.shape[1] != 4:
                    raise ShapeError(f"cloud {sid}: points must be (P, 4), got {pts.shape}")
                self._backend.cloud(cloud_topic(s), s.frame_id, pts, stamp, getattr(obj, "ring", None),
                                    getattr(obj, "time_ns", None))
                continue
            topic = image_topic(s, self.image_format)
            if self.image_format in VIDEO_ENCODERS:
                enc = self._video.get(topic)
                if enc is None:
                    enc = self._video[topic] = VideoEncoder(topic, self.image_format,
                                                            keyframe_interval=self.video_keyframe_interval)
                self._backend.video(topic, s.frame_id, enc.encode(obj.image), stamp, self.image_format)
            else:
                self._backend.image(topic, s.frame_id, obj.image, stamp, self.image_format, self.jpeg_quality)
            self._backend.camera_info(camera_info_topic(s), s, stamp)
        self.frames_written += 1

    def _write_odometry(self, world_T_base: np.ndarray, stamp_ns: int) -> None:
        assert self.odometry_frame is not None
        self._backend.tf("/tf", [(self.odometry_frame, self.rig.base_frame, *_t_q_xyzw(world_T_base))], stamp_ns)

    def write_transforms(self, topic: str, transforms: Sequence[tuple[str, str, np.ndarray]], stamp_ns: int) -> None:
        """One transform message (``tf2_msgs/TFMessage`` or ``foxglove.FrameTransforms``) on ``topic``: each item is
        ``(parent, child, parent_T_child (4, 4))``. ``/tf`` carries transforms that change over time; a topic ending
        in ``tf_static`` carries fixed ones."""
        self._check_open()
        items = [(str(p), str(c), *_t_q_xyzw(T)) for p, c, T in transforms]
        if not self._started:
            self._start(int(stamp_ns))
        self._backend.tf(topic, items, int(stamp_ns))

    def write_odometry(self, topic: str, parent: str, child: str, parent_T_child: np.ndarray, stamp_ns: int) -> None:
        """One ``nav_msgs/Odometry`` message (ROS 2 encoding only: Foxglove has no odometry schema): the pose of
        ``child`` in ``parent`` (zero twist and covariances)."""
        self._check_open()
        if not hasattr(self._backend, "odometry"):
            raise UnsupportedFormatError(f"encoding {self.encoding!r} has no odometry message; use ros2, or "
                                         "write_transforms on /tf")
        t, q = _t_q_xyzw(parent_T_child)
        if not self._started:
            self._start(int(stamp_ns))
        self._backend.odometry(topic, str(parent), str(child), t, q, int(stamp_ns))

    def _check_open(self) -> None:
        if self._closed:
            raise BadInputError(f"{self.path}: writer is closed")

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        """An extra MCAP metadata record (string keys and values)."""
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise BadInputError(f"metadata {name!r}: keys and values must be strings")
        self._backend.metadata(name, data)

    def close(self) -> None:
        if self._closed:
            return
        try:
            if not self._started:
                self._start(0)
            self._backend.finish()
        finally:
            self._closed = True
            self._stream.close()

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def write_log(path: str | Path, rig: Rig, frames: Iterable[Frame], *, encoding: Encoding = "ros2",
              compression: Compression = "zstd", image_format: ImageFormat = "raw", jpeg_quality: int = 95,
              chunk_size: int = 4 * 1024 * 1024, embed_rig: bool = True, gt_rig: Rig | None = None,
              log_delay_ns: int = 0, odometry_frame: str | None = None) -> Path:
    """Write ``frames`` of ``rig`` to ``path`` (see :class:`McapLogWriter`); returns the path.

    ``embed_rig`` stores ``gt_rig`` (or ``rig`` when ``gt_rig`` is None) as the ``calibbev.rig`` metadata record;
    ``/tf_static`` and the camera infos always carry ``rig``.
    """
    with McapLogWriter(path, rig, encoding=encoding, compression=compression, image_format=image_format,
                       jpeg_quality=jpeg_quality, chunk_size=chunk_size, embed_rig=embed_rig, gt_rig=gt_rig,
                       log_delay_ns=log_delay_ns, odometry_frame=odometry_frame) as w:
        for f in frames:
            w.write_frame(f)
    return Path(path)


__all__ = ["ENCODINGS", "IMAGE_FORMATS", "RIG_METADATA_NAME", "ROS2_MSGDEFS", "TF_STATIC_TOPIC", "McapLogWriter",
           "camera_info_topic", "cloud_topic", "foxglove_camera_model", "foxglove_json_schema", "image_topic",
           "rig_metadata", "write_log"]
