"""Message decoders for MCAP logs: ROS 2 (CDR), ROS 1, Foxglove protobuf and Foxglove JSON, normalised to a few
small message types (:class:`CloudMessage`, :class:`ImageMessage`, :class:`CameraInfoMessage`,
:class:`TransformsMessage`).

The wire decoding is done by the maintained libraries (``mcap-ros2-support``, ``mcap-ros1-support``,
``mcap-protobuf-support``; JSON by :mod:`json`). What is hand-written here is what those libraries leave to the user:
turning a packed ``data`` byte blob into numpy arrays. Big arrays (PointCloud2 / Image ``data``) arrive as ``bytes``
and are *viewed* with numpy (``np.ndarray`` over the buffer with explicit strides), never iterated in Python. Pixel and
point conversion is lazy (:meth:`ImageMessage.to_rgb`, :meth:`CloudMessage.points`) so that a synchroniser can read
stamps and frame ids of every message and pay for pixels only for the messages it keeps.

Every failure to make sense of one message raises :class:`MessageDecodeError` (a :class:`CorruptFileError`) whose
message names the topic and the field; sizes beyond :class:`McapLimits` raise :class:`LimitExceededError`; a schema or
encoding we do not read raises :class:`UnsupportedFormatError`.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field

from calibbev.config_model import ConfigModel
from calibbev.data.frame import MAX_POINT_TIME_NS
from calibbev.data.video import VIDEO_DECODERS, VideoDecoder, video_format
from calibbev.errors import LimitExceededError, MessageDecodeError, UnsupportedFormatError

MiB = 1024 * 1024

# ----------------------------------------------------------------------------------------------------------------------
# Limits
# ----------------------------------------------------------------------------------------------------------------------


class McapLimits(ConfigModel):
    """Upper bounds checked before anything big is allocated. Exceeding one raises :class:`LimitExceededError`.
    Frozen (shared defaults); :meth:`~calibbev.config_model.ConfigModel.replace` makes a validated copy."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    max_record_bytes: int = Field(256 * MiB, gt=0)  # any top-level record; a chunk's compressed and uncompressed size
    max_message_bytes: int = Field(256 * MiB, gt=0)  # one message's payload
    max_image_width: int = Field(8192, gt=0)  # pixels
    max_image_height: int = Field(8192, gt=0)  # pixels
    max_points: int = Field(4_000_000, gt=0)  # points in one cloud (width * height, before dropping invalid points)
    max_channels: int = Field(10_000, gt=0)  # channels in one file
    max_schemas: int = Field(10_000, gt=0)  # schemas in one file
    max_metadata_bytes: int = Field(16 * MiB, gt=0)  # the embedded rig JSON, and any metadata record we parse


DEFAULT_LIMITS = McapLimits()


# ----------------------------------------------------------------------------------------------------------------------
# Schema names -> kinds
# ----------------------------------------------------------------------------------------------------------------------

MessageKind = Literal["cloud", "image", "camera_info", "tf"]

#: Normalised schema name (ROS ``pkg/msg/Type`` written as ``pkg/Type``) -> kind.
SCHEMA_KINDS: dict[str, MessageKind] = {
    "sensor_msgs/PointCloud2": "cloud",
    "foxglove.PointCloud": "cloud",
    "sensor_msgs/Image": "image",
    "sensor_msgs/CompressedImage": "image",
    "foxglove.RawImage": "image",
    "foxglove.CompressedImage": "image",
    "foxglove.CompressedVideo": "image",  # one packet a message, decoded in order (calibbev.data.video)
    "foxglove_msgs/CompressedVideo": "image",  # the same message in ROS 2 / ROS 1 (foxglove_msgs package)
    "ffmpeg_image_transport_msgs/FFMPEGPacket": "image",  # ROS ffmpeg_image_transport (encoder name, size, pts)
    "sensor_msgs/CameraInfo": "camera_info",
    "foxglove.CameraCalibration": "camera_info",
    "tf2_msgs/TFMessage": "tf",
    "foxglove.FrameTransform": "tf",
    "foxglove.FrameTransforms": "tf",
    "nav_msgs/Odometry": "tf",  # header.frame_id -> child_frame_id: one dynamic transform (calibbev.data.ego_motion)
}

#: MCAP message encoding -> the schema encodings we can decode it with.
SUPPORTED_ENCODINGS: dict[str, tuple[str, ...]] = {
    "cdr": ("ros2msg",),
    "ros1": ("ros1msg",),
    "protobuf": ("protobuf",),
    "json": ("jsonschema", ""),
}


def normalise_schema_name(name: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs/Image`` (ROS 2 and ROS 1 spellings compare equal)."""
    return name.replace("/msg/", "/")


def is_static_tf_topic(topic: str) -> bool:
    """``/tf_static`` and namespaced spellings (``/robot/tf_static``): transforms that do not change over time."""
    return topic.rstrip("/").endswith("tf_static")


def kind_of(schema_name: str | None) -> MessageKind | None:
    """The kind of message a schema carries, or ``None`` for schemas this module does not decode."""
    if not schema_name:
        return None
    return SCHEMA_KINDS.get(normalise_schema_name(schema_name))


# ----------------------------------------------------------------------------------------------------------------------
# Packed point clouds
# ----------------------------------------------------------------------------------------------------------------------

#: ROS ``sensor_msgs/PointField`` datatype -> numpy type code (without byte order).
ROS_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
#: Foxglove ``PackedElementField.NumericType`` -> numpy type code. NOT the same numbering as ROS.
FOXGLOVE_NUMERIC_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
_FOXGLOVE_NUMERIC_NAMES = {"UINT8": 1, "INT8": 2, "UINT16": 3, "INT16": 4, "UINT32": 5, "INT32": 6, "FLOAT32": 7,
                           "FLOAT64": 8}
#: Field names accepted for the intensity channel, in order of preference.
INTENSITY_NAMES = ("intensity", "reflectivity", "i")
#: Field names of a per-point ring / laser index (Velodyne, Ouster, Hesai, RoboSense ``ring``; ``laser_id``,
#: ``channel``; Livox ``line``), in order of preference.
RING_NAMES = ("ring", "laser_id", "channel", "line")


@dataclass(frozen=True)
class PointField:
    """One field of a packed point record: ``name`` at byte ``offset`` with numpy type code ``dtype`` (``'f4'``...)."""

    name: str
    offset: int
    dtype: str
    count: int = 1


@dataclass(frozen=True)
class CloudLayout:
    """How points are packed in ``data``: ``height`` rows of ``width`` points, ``point_step`` bytes apart, rows
    ``row_step`` bytes apart."""

    fields: tuple[PointField, ...]
    point_step: int
    width: int
    height: int = 1
    row_step: int = 0  # 0 means width * point_step
    big_endian: bool = False

    @property
    def n_points(self) -> int:
        return self.width * self.height


def unpack_points(data: bytes | bytearray | memoryview, layout: CloudLayout, *, topic: str = "",
                  drop_origin: bool = True) -> tuple[np.ndarray, int, int]:
    """Packed point records -> ``(points (P, 4) float32 = x, y, z, intensity, n_nonfinite, n_origin)``
    (:func:`unpack_points_and_ring` without the ring)."""
    u = _unpack(data, layout, topic, drop_origin, with_ring=False)
    return u.points, u.n_nonfinite, u.n_origin


def unpack_points_and_ring(data: bytes | bytearray | memoryview, layout: CloudLayout, *, topic: str = "",
                           drop_origin: bool = True) -> tuple[np.ndarray, np.ndarray | None, int, int]:
    """Packed point records -> ``(points (P, 4) float32 = x, y, z, intensity, ring (P,) int32 or None, n_nonfinite,
    n_origin)``.

    Builds a numpy structured dtype from the field offsets/types/``point_step`` and views ``data`` with explicit row
    and point strides (so padding between fields, after each point and after each row is skipped, organised clouds
    work and nothing is copied before the four columns are gathered). Intensity is the first of
    :data:`INTENSITY_NAMES` present (0 when none is). Points with a non-finite coordinate or intensity are dropped
    and counted; so are points exactly at the origin when ``drop_origin`` (the "no return" convention of several
    drivers, e.g. Ouster's organised clouds), counted separately.

    ``ring`` is the first of :data:`RING_NAMES` present, for the same points (those dropped from ``points`` are
    dropped from it); None when the cloud has none, or when its values are no ring index (negative, fractional or
    non-finite: the field is then ignored rather than the cloud refused).
    """
    u = _unpack(data, layout, topic, drop_origin, with_ring=True)
    return u.points, u.ring, u.n_nonfinite, u.n_origin


def unpack_sweep(data: bytes | bytearray | memoryview, layout: CloudLayout, stamp_ns: int, *, topic: str = "",
                 drop_origin: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str | None]:
    """:func:`unpack_points_and_ring` plus the per-point times: ``(points (P, 4) float32, ring (P,) int32 or None,
    time_ns (P,) int64 or None, time_issue)``.

    ``time_ns`` is each point's time minus ``stamp_ns`` (:func:`point_times`: units and absolute or relative times
    inferred), for the same points as ``points``; None when the cloud has no time field, or when the field is
    broken: then ``time_issue`` says why (``unreadable``: it does not fit the record or has no numeric type;
    ``nonfinite``: some kept point's time is NaN or infinite; ``implausible``: the times spread over more than
    :data:`calibbev.data.frame.MAX_POINT_TIME_NS` or lie farther than that from the stamp, as times of another
    clock or unit do). A broken time field is ignored (the sweep is still used, as a sweep without times), never
    the cloud refused; the readers count it."""
    u = _unpack(data, layout, topic, drop_origin, with_ring=True, stamp_ns=int(stamp_ns))
    return u.points, u.ring, u.time_ns, u.time_issue


@dataclass
class _Unpacked:
    points: np.ndarray  # P, 4 float32
    ring: np.ndarray | None  # P int32
    n_nonfinite: int
    n_origin: int
    time_ns: np.ndarray | None = None  # P int64 from the stamp
    time_issue: str | None = None  # why a per-point time field the cloud has was not used


def _unpack(data: bytes | bytearray | memoryview, layout: CloudLayout, topic: str, drop_origin: bool,
            with_ring: bool, stamp_ns: int | None = None) -> _Unpacked:
    """The points (and ``ring``; and, with ``stamp_ns``, the per-point times, :func:`point_times`)."""
    where = f"point cloud on {topic or '?'}"
    by_name = {f.name: f for f in layout.fields}
    missing = [c for c in ("x", "y", "z") if c not in by_name]
    if missing:
        raise MessageDecodeError(
            f"{where}: no {'/'.join(missing)} field (fields: {', '.join(by_name) or 'none'})"
        )
    inten = next((by_name[n] for n in INTENSITY_NAMES if n in by_name), None)
    use = [by_name["x"], by_name["y"], by_name["z"], *([inten] if inten is not None else [])]
    step, width, height = int(layout.point_step), int(layout.width), int(layout.height)
    row_step = int(layout.row_step) or width * step
    if step <= 0 and width * height > 0:
        raise MessageDecodeError(f"{where}: point_step is {step}")
    order = ">" if layout.big_endian else "<"
    names, formats, offsets = [], [], []
    for f in use:
        try:
            dt = np.dtype(order + f.dtype)
        except TypeError:
            raise MessageDecodeError(f"{where}: field {f.name!r} has unknown type {f.dtype!r}") from None
        if f.offset < 0 or f.offset + dt.itemsize > step:
            raise MessageDecodeError(
                f"{where}: field {f.name!r} at offset {f.offset} ({dt.itemsize} bytes) does not fit in "
                f"point_step {step}"
            )
        names.append(f.name)
        formats.append(dt)
        offsets.append(f.offset)
    n = width * height
    if n == 0:
        ring_field = next((by_name[k] for k in RING_NAMES if k in by_name), None) if with_ring else None
        return _Unpacked(np.zeros((0, 4), np.float32), None if ring_field is None else np.zeros(0, np.int32), 0, 0)
    if row_step < width * step:
        raise MessageDecodeError(f"{where}: row_step {row_step} < width {width} * point_step {step}")
    need = (height - 1) * row_step + width * step
    if len(data) < need:
        raise MessageDecodeError(
            f"{where}: data has {len(data)} bytes, the layout ({height}x{width}, point_step {step}, "
            f"row_step {row_step}) needs {need}"
        )
    rec = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    view = np.ndarray((height, width), dtype=rec, buffer=data, offset=0, strides=(row_step, step))
    out = np.empty((height, width, 4), np.float32)  # H, W, 4
    for i, f in enumerate(use):
        out[..., i] = view[f.name]  # strided gather + cast (handles f8, ints, big-endian)
    if inten is None:
        out[..., 3] = 0.0
    out = out.reshape(n, 4)  # P, 4
    finite = np.isfinite(out).all(axis=1)
    n_nonfinite = int(n - np.count_nonzero(finite))
    keep = finite
    n_origin = 0
    if drop_origin:
        origin = (out[:, 0] == 0) & (out[:, 1] == 0) & (out[:, 2] == 0)
        n_origin = int(np.count_nonzero(origin & finite))
        keep = finite & ~origin
    ring = _ring_column(data, layout, by_name, row_step) if with_ring else None
    times = _point_time_column(data, layout, stamp_ns) if stamp_ns is not None else None
    if n_nonfinite or n_origin:
        out = out[keep]
        ring = None if ring is None else ring[keep]
        times = None if times is None else (times[0][keep], times[1][keep])
    res = _Unpacked(out, ring, n_nonfinite, n_origin)
    if times is not None:
        res.time_ns, res.time_issue = _checked_times(*times)
    elif stamp_ns is not None and _time_field(layout) is not None:
        res.time_issue = "unreadable"
    return res


def _ring_column(data: bytes | bytearray | memoryview, layout: CloudLayout, by_name: dict[str, PointField],
                 row_step: int) -> np.ndarray | None:
    """The first :data:`RING_NAMES` field as ``(P,) int32``, or None (no such field, one that does not fit in the
    record, or values that are no ring index)."""
    f = next((by_name[k] for k in RING_NAMES if k in by_name), None)
    if f is None:
        return None
    try:
        dt = np.dtype((">" if layout.big_endian else "<") + f.dtype)
    except TypeError:
        return None
    if dt.kind not in "iuf" or f.offset < 0 or f.offset + dt.itemsize > layout.point_step:
        return None
    col = np.ndarray((layout.height, layout.width), dtype=dt, buffer=data, offset=f.offset,
                     strides=(row_step, layout.point_step)).ravel()
    v = col.astype(np.float64)
    if v.size and (not np.isfinite(v).all() or v.min() < 0 or v.max() >= 2**31 or np.any(v != np.round(v))):
        return None
    return v.astype(np.int32)


#: Per-point time fields of common drivers (Ouster ``t``, Velodyne ``time``, Hesai ``timestamp``, Livox
#: ``offset_time``), relative to the sweep stamp or absolute, in seconds (floats) or ns / µs (integers).
TIME_NAMES = ("t", "time", "timestamp", "time_stamp", "offset_time")


def _time_field(layout: CloudLayout) -> PointField | None:
    by_name = {f.name: f for f in layout.fields}
    return next((by_name[n] for n in TIME_NAMES if n in by_name), None)


def _point_time_column(data: bytes | bytearray | memoryview, layout: CloudLayout, stamp_ns: int
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(time_ns (n,) int64, finite (n,) bool)`` for every record: its time minus ``stamp_ns`` (0 where the value is
    not finite), units inferred as :func:`point_time_span` says; None when the cloud has no time field or it cannot
    be read (no numeric type, outside the record, data shorter than the layout)."""
    f = _time_field(layout)
    n = layout.n_points
    if f is None or n == 0:
        return None
    try:
        dt = np.dtype((">" if layout.big_endian else "<") + f.dtype)
    except TypeError:
        return None
    step, width, height = int(layout.point_step), int(layout.width), int(layout.height)
    row_step = int(layout.row_step) or width * step
    if dt.kind not in "iuf" or step <= 0 or f.offset < 0 or f.offset + dt.itemsize > step or \
            row_step < width * step or len(data) < (height - 1) * row_step + width * step:
        return None
    col = np.ndarray((height, width), dtype=dt, buffer=data, offset=f.offset, strides=(row_step, step)).ravel()
    if dt.kind == "f":
        v = col.astype(np.float64)
        finite = np.isfinite(v)
        if not finite.any():
            return np.zeros(n, np.int64), finite
        hi = float(np.abs(v[finite]).max())
        if hi > 1e6:  # absolute seconds: subtract the stamp's whole seconds first (the difference is exact)
            sec, frac = divmod(int(stamp_ns), 1_000_000_000)
            v = (v - float(sec)) - frac * 1e-9
        with np.errstate(invalid="ignore", over="ignore"):
            t = np.where(finite, np.round(np.clip(v * 1e9, -9e18, 9e18)), 0.0).astype(np.int64)
        return t, finite
    finite = np.ones(n, bool)
    if dt.kind == "u" and dt.itemsize == 8 and int(col.max()) >= 2**63:
        return None  # no time in ns since the epoch (or within a sweep) is that large
    v = col.astype(np.int64)
    lo, hi = int(v.min()), int(v.max())
    if max(abs(lo), abs(hi)) > 10**15:  # absolute ns
        return v - int(stamp_ns), finite
    if 0 < hi - lo < 2_000_000:  # a sweep shorter than 2 ms in ns is a sweep in µs
        return v * 1000, finite
    return v, finite


def _checked_times(t: np.ndarray, finite: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """The per-point times when they are a sweep's, else ``(None, why)`` (see :func:`unpack_sweep`)."""
    if not finite.all():
        return None, "nonfinite"
    if t.size and (int(t.max()) - int(t.min()) > MAX_POINT_TIME_NS or
                   max(abs(int(t.min())), abs(int(t.max()))) > MAX_POINT_TIME_NS):
        return None, "implausible"
    return t, None


def point_times(data: bytes | bytearray | memoryview, layout: CloudLayout, stamp_ns: int
                ) -> tuple[np.ndarray | None, str | None]:
    """Each record's time minus ``stamp_ns``, ``(n,) int64`` ns, from the cloud's per-point time field (the first of
    :data:`TIME_NAMES`), for every record of the layout (points with a bad coordinate included: :func:`unpack_sweep`
    gives them for the kept points only); ``(None, None)`` when the cloud has no time field, ``(None, why)`` when it
    is broken (see :func:`unpack_sweep`). Units as :func:`point_time_span` infers them."""
    col = _point_time_column(data, layout, stamp_ns)
    if col is None:
        return None, None if _time_field(layout) is None or layout.n_points == 0 else "unreadable"
    return _checked_times(*col)


def point_time_span(data: bytes | bytearray | memoryview, layout: CloudLayout, stamp_ns: int
                    ) -> tuple[float, float] | None:
    """``(first, last)`` point time of a sweep relative to its stamp (ns), from its per-point time field, or None
    when the cloud has none (or the field's values cannot be read as a sweep's times; non-finite values are left
    out).

    Units are inferred from the values: floats are seconds (absolute when larger than 10^6 s, i.e. epoch times);
    integers are ns, or µs when their range is too short to be a sweep in ns; integers beyond 10^15 are absolute ns.
    """
    col = _point_time_column(data, layout, stamp_ns)
    if col is None or not col[1].any():
        return None
    t = col[0][col[1]]
    return float(t.min()), float(t.max())


# ----------------------------------------------------------------------------------------------------------------------
# Raw and compressed images
# ----------------------------------------------------------------------------------------------------------------------

#: Raw image encodings we convert to RGB: encoding -> (bytes per pixel, converter name). ROS (sensor_msgs
#: image_encodings) and Foxglove names; ``yuv422`` is UYVY in both.
_RAW_ENCODINGS: dict[str, tuple[int, str]] = {
    "rgb8": (3, "rgb"), "bgr8": (3, "bgr"), "rgba8": (4, "rgba"), "bgra8": (4, "bgra"),
    "mono8": (1, "mono8"), "8uc1": (1, "mono8"), "8uc3": (3, "bgr"), "8uc4": (4, "bgra"),
    "mono16": (2, "mono16"), "16uc1": (2, "mono16"),
    "rgb16": (6, "rgb16"), "bgr16": (6, "bgr16"), "rgba16": (8, "rgba16"), "bgra16": (8, "bgra16"),
    "16uc3": (6, "bgr16"), "16uc4": (8, "bgra16"),
    "yuv422": (2, "uyvy"), "uyvy": (2, "uyvy"), "yuv422_yuy2": (2, "yuyv"), "yuyv": (2, "yuyv"), "yuy2": (2, "yuyv"),
    **{
        f"bayer_{pat}{bits}": (bits // 8, f"bayer_{pat}")
        for pat in ("rggb", "bggr", "gbrg", "grbg")
        for bits in (8, 16)
    },
}

#: OpenCV names a Bayer pattern by the 2x2 block starting at pixel (1, 1), ROS by the one at (0, 0): ROS ``rggb``
#: is OpenCV's ``BG`` (checked against a hand-made mosaic in the tests).
_BAYER_TO_RGB = {"rggb": "COLOR_BayerBG2RGB", "bggr": "COLOR_BayerRG2RGB", "gbrg": "COLOR_BayerGR2RGB",
                 "grbg": "COLOR_BayerGB2RGB"}


def _to_8bit(px: np.ndarray) -> np.ndarray:
    """16-bit samples -> uint8 by the image's own bit depth: ``v >> (bits(max) - 8)``. A full 16-bit image keeps its
    high byte; a 10- or 12-bit sensor in a 16-bit container (values below 1024 / 4096) is scaled to the full 8-bit
    range instead of coming out black."""
    top = int(px.max()) if px.size else 0
    shift = max(0, top.bit_length() - 8)
    return (px >> shift).astype(np.uint8)


def raw_image_to_rgb(data: bytes | bytearray | memoryview, width: int, height: int, encoding: str, step: int,
                     big_endian: bool = False, *, topic: str = "") -> np.ndarray:
    """A raw image buffer -> ``(H, W, 3) uint8`` RGB (a fresh, writable array).

    Honours ``step`` (row padding). Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped), mono8 / 8UC1 (grey
    replicated), 8UC3 / 8UC4 (BGR order, as cv_bridge reads them); 16-bit mono16 / 16UC1, rgb16, bgr16, rgba16,
    bgra16, 16UC3 / 16UC4 (scaled to 8 bits by the image's bit depth, :func:`_to_8bit`); YUV 4:2:2 ``yuv422`` /
    ``uyvy`` (UYVY) and ``yuyv`` / ``yuy2`` / ``yuv422_yuy2`` (YUYV), converted by OpenCV (BT.601); Bayer mosaics
    ``bayer_{rggb,bggr,gbrg,grbg}{8,16}``, demosaiced by OpenCV (bilinear).
    """
    where = f"image on {topic or '?'}"
    spec = _RAW_ENCODINGS.get(encoding.lower())
    if spec is None:
        raise UnsupportedFormatError(
            f"{where}: raw encoding {encoding!r} is not supported (supported: {', '.join(sorted(_RAW_ENCODINGS))})"
        )
    bpp, conv = spec
    width, height, step = int(width), int(height), int(step) or int(width) * spec[0]
    if width <= 0 or height <= 0:
        raise MessageDecodeError(f"{where}: image is {width}x{height}")
    if conv in ("uyvy", "yuyv") and width % 2:
        raise MessageDecodeError(f"{where}: a {encoding} image needs an even width (two pixels share U and V), got "
                                 f"{width}")
    if conv.startswith("bayer") and (width < 2 or height < 2):
        raise MessageDecodeError(f"{where}: a {encoding} mosaic needs at least 2x2 pixels, got {width}x{height}")
    if step < width * bpp:
        raise MessageDecodeError(f"{where}: step {step} < width {width} * {bpp} bytes per pixel ({encoding})")
    need = (height - 1) * step + width * bpp
    if len(data) < need:
        raise MessageDecodeError(
            f"{where}: data has {len(data)} bytes, a {width}x{height} {encoding} image with step {step} needs {need}"
        )
    if conv.startswith("bayer"):
        import cv2

        if bpp == 2:
            raw = np.ndarray((height, width), dtype=np.dtype(">u2" if big_endian else "<u2"), buffer=data,
                             strides=(step, 2))
            mosaic = _to_8bit(raw)
        else:
            mosaic = np.ascontiguousarray(np.ndarray((height, width), dtype=np.uint8, buffer=data, strides=(step, 1)))
        return cv2.cvtColor(mosaic, getattr(cv2, _BAYER_TO_RGB[conv.split("_", 1)[1]]))
    if conv in ("uyvy", "yuyv"):
        import cv2

        yuv = np.ascontiguousarray(np.ndarray((height, width, 2), dtype=np.uint8, buffer=data, strides=(step, 2, 1)))
        return cv2.cvtColor(yuv, cv2.COLOR_YUV2RGB_UYVY if conv == "uyvy" else cv2.COLOR_YUV2RGB_YUYV)
    if bpp in (2, 6, 8) and conv != "mono8":  # 16-bit samples
        ch = bpp // 2
        dt = np.dtype(">u2" if big_endian else "<u2")
        px16 = np.ndarray((height, width, ch), dtype=dt, buffer=data, strides=(step, bpp, 2))
        px8 = _to_8bit(px16)
        if conv == "mono16":
            return np.repeat(px8[:, :, :1], 3, axis=2)
        return np.ascontiguousarray(px8[:, :, :3] if conv.startswith("rgb") else px8[:, :, 2::-1])
    ch = bpp
    px = np.ndarray((height, width, ch), dtype=np.uint8, buffer=data, strides=(step, ch, 1))
    if conv == "rgb":
        return np.array(px, copy=True)
    if conv == "bgr":
        return np.ascontiguousarray(px[:, :, ::-1])
    if conv == "rgba":
        return np.ascontiguousarray(px[:, :, :3])
    if conv == "bgra":
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.repeat(px[:, :, :1], 3, axis=2)  # mono8


def _webp_size(b: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a WebP file's first chunk (RFC 9649: ``VP8 `` key frame, ``VP8L`` or ``VP8X``)."""
    kind = b[12:16]
    if kind == b"VP8 " and len(b) >= 30 and b[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", b[26:30])
        return int(w & 0x3FFF), int(h & 0x3FFF)
    if kind == b"VP8L" and len(b) >= 25 and b[20] == 0x2F:
        v = int.from_bytes(b[21:25], "little")
        return int((v & 0x3FFF) + 1), int(((v >> 14) & 0x3FFF) + 1)
    if kind == b"VP8X" and len(b) >= 30:
        return int.from_bytes(b[24:27], "little") + 1, int.from_bytes(b[27:30], "little") + 1
    return None


def compressed_image_size(data: bytes | bytearray | memoryview) -> tuple[int, int] | None:
    """``(width, height)`` read from a PNG, JPEG or WebP header without decoding pixels, or ``None`` if not found.

    Hand-written because OpenCV has no header-only query; it lets the dimension limit be checked before
    ``cv2.imdecode`` allocates the pixels.
    """
    b = bytes(data[:65536]) if len(data) > 65536 else bytes(data)
    if b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) >= 24 and b[12:16] == b"IHDR":
        w, h = struct.unpack(">II", b[16:24])
        return int(w), int(h)
    if b[:4] == b"RIFF" and b[8:12] == b"WEBP":
        return _webp_size(b)
    if b[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(b):
            if b[i] != 0xFF:
                i += 1
                continue
            marker = b[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            seg_len = struct.unpack(">H", b[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 <= len(b):
                    h, w = struct.unpack(">HH", b[i + 5:i + 9])
                    return int(w), int(h)
                return None
            i += 2 + seg_len
    return None


def compressed_image_to_rgb(data: bytes | bytearray | memoryview, fmt: str, *, topic: str = "",
                            limits: McapLimits = DEFAULT_LIMITS, reduce: int = 1) -> np.ndarray:
    """JPEG / PNG / WebP bytes -> ``(H, W, 3) uint8`` RGB with ``cv2.imdecode`` (BGR converted to RGB), reduced by
    ``reduce`` (1, 2, 4, 8; JPEG while decoding, see :mod:`calibbev.data.image_scale`).

    The dimensions are checked against ``limits`` from the file header before decoding.
    """
    import cv2

    from calibbev.data.image_scale import decode_reduced, reduced_size

    where = f"compressed image on {topic or '?'}"
    size = compressed_image_size(data)
    if size is not None:
        check_image_size(size[0], size[1], topic, limits)
    buf = np.frombuffer(data, dtype=np.uint8)
    img = decode_reduced(buf, reduce) if buf.size else None
    if img is None:
        raise MessageDecodeError(f"{where}: cv2.imdecode could not decode {len(data)} bytes (format {fmt!r})")
    if size is not None and reduce > 1 and (img.shape[1], img.shape[0]) != reduced_size(size[0], size[1], reduce):
        raise MessageDecodeError(f"{where}: decoded at 1/{reduce} as {img.shape[1]}x{img.shape[0]}, expected "
                                 f"{reduced_size(size[0], size[1], reduce)} from its {size[0]}x{size[1]} header")
    check_image_size(img.shape[1], img.shape[0], topic, limits)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def check_image_size(width: int, height: int, topic: str, limits: McapLimits) -> None:
    if width > limits.max_image_width or height > limits.max_image_height:
        raise LimitExceededError(
            f"image on {topic} is {width}x{height}, over the limit of {limits.max_image_width}x"
            f"{limits.max_image_height} (McapLimits.max_image_width/max_image_height)",
            detail={"topic": topic, "width": width, "height": height},
        )


# ----------------------------------------------------------------------------------------------------------------------
# Normalised messages
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class CloudMessage:
    """A point cloud message: header fields now, points on demand (:meth:`points`)."""

    topic: str
    frame_id: str
    stamp_ns: int  # header stamp, 0 when the message has none
    layout: CloudLayout
    data: bytes | bytearray | memoryview = field(repr=False)
    #: Foxglove ``PointCloud.pose`` (``frame_T_cloud``, 4x4) or None for identity.
    frame_T_cloud: np.ndarray | None = None
    n_nonfinite: int = 0
    n_origin: int = 0
    time_issue: str | None = None  # why the per-point time field was not used (set by points_ring_time)

    @property
    def n_points_raw(self) -> int:
        return self.layout.n_points

    def time_span(self) -> tuple[float, float] | None:
        """First and last per-point time relative to the stamp (ns), or None (:func:`point_time_span`)."""
        return point_time_span(self.data, self.layout, self.stamp_ns)

    def points(self, drop_origin: bool = True) -> np.ndarray:
        """``(P, 4) float32`` x, y, z, intensity in ``frame_id`` (the Foxglove pose applied); invalid points dropped
        (their counts land in ``n_nonfinite`` / ``n_origin``)."""
        return self._decode(drop_origin, with_ring=False).points

    def points_and_ring(self, drop_origin: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`points` and the per-point ring index of the same points (``(P,) int32``; None when the cloud has no
        ring field, see :func:`unpack_points_and_ring`)."""
        u = self._decode(drop_origin, with_ring=True)
        return u.points, u.ring

    def points_ring_time(self, drop_origin: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """:meth:`points_and_ring` and each point's time minus the stamp (``(P,) int64`` ns; None when the cloud has
        no per-point time field or a broken one, whose reason lands in ``time_issue``; :func:`unpack_sweep`)."""
        u = self._decode(drop_origin, with_ring=True, with_time=True)
        self.time_issue = u.time_issue
        return u.points, u.ring, u.time_ns

    def _decode(self, drop_origin: bool, with_ring: bool, with_time: bool = False) -> _Unpacked:
        u = _unpack(self.data, self.layout, self.topic, drop_origin, with_ring, self.stamp_ns if with_time else None)
        self.n_nonfinite, self.n_origin = u.n_nonfinite, u.n_origin
        pts = u.points
        if self.frame_T_cloud is not None and pts.shape[0]:
            T = self.frame_T_cloud
            xyz = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            pts[:, :3] = xyz.astype(np.float32)
        return u


@dataclass
class ImageMessage:
    """An image message (raw, compressed or one video packet): header fields now, pixels on demand (:meth:`to_rgb`).

    A video packet's picture is decoded when the message is (its channel's :class:`~calibbev.data.video.VideoDecoder`
    must see every packet in order) and kept in ``frame`` until the message is dropped.
    """

    topic: str
    frame_id: str
    stamp_ns: int
    compressed: bool
    encoding: str  # raw encoding (rgb8, ...), compressed format (jpeg, png, webp) or video format (h264, ...)
    data: bytes | bytearray | memoryview = field(repr=False)
    width: int = 0  # 0 when unknown (compressed without a parsable header, video not decoded yet)
    height: int = 0
    step: int = 0
    big_endian: bool = False
    video: Any = field(default=None, repr=False, compare=False)  # the VideoDecoder of a video packet's channel
    frame: Any = field(default=None, repr=False, compare=False)  # its decoded picture (av.VideoFrame)
    video_error: str | None = None  # why its picture cannot be used (known once decoded)

    @property
    def is_video(self) -> bool:
        return self.compressed and self.encoding in VIDEO_DECODERS

    def to_rgb(self, limits: McapLimits = DEFAULT_LIMITS, reduce: int = 1) -> np.ndarray:
        """``(H, W, 3) uint8`` RGB, reduced by ``reduce`` (:mod:`calibbev.data.image_scale`)."""
        from calibbev.data.image_scale import reduce_image

        if self.is_video:
            if self.video is None:
                raise MessageDecodeError(f"video on {self.topic}: this packet was read without its stream "
                                         "(MessageDecoder(decode_video=False)); its picture is unknown")
            return reduce_image(self.video.rgb(self), reduce)
        if self.compressed:
            return compressed_image_to_rgb(self.data, self.encoding, topic=self.topic, limits=limits, reduce=reduce)

        return reduce_image(raw_image_to_rgb(self.data, self.width, self.height, self.encoding, self.step,
                                             self.big_endian, topic=self.topic), reduce)


@dataclass
class CameraInfoMessage:
    """``sensor_msgs/CameraInfo`` or ``foxglove.CameraCalibration``."""

    topic: str
    frame_id: str
    stamp_ns: int
    width: int
    height: int
    K: np.ndarray  # 3, 3
    D: list[float]
    distortion_model: str


@dataclass
class StampedTransform:
    parent: str
    child: str
    parent_T_child: np.ndarray  # 4, 4 float64
    stamp_ns: int = 0


@dataclass
class TransformsMessage:
    topic: str
    transforms: list[StampedTransform]
    stamp_ns: int = 0

    @property
    def frame_id(self) -> str:
        return self.transforms[0].parent if self.transforms else ""


Decoded = CloudMessage | ImageMessage | CameraInfoMessage | TransformsMessage

# ----------------------------------------------------------------------------------------------------------------------
# Field access shared by ROS objects, protobuf objects and JSON dicts
# ----------------------------------------------------------------------------------------------------------------------


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _first(obj: Any, *names: str, default: Any = None) -> Any:
    for n in names:
        v = _get(obj, n)
        if v is not None:
            return v
    return default


def stamp_to_ns(stamp: Any) -> int:
    """A ROS 2 (``sec``/``nanosec``), ROS 1 (``secs``/``nsecs``), protobuf (``seconds``/``nanos``) or Foxglove JSON
    (``sec``/``nsec``) time -> integer nanoseconds (0 when absent)."""
    if stamp is None:
        return 0
    sec = _first(stamp, "sec", "secs", "seconds", default=0)
    nsec = _first(stamp, "nanosec", "nsecs", "nanos", "nsec", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def _header(obj: Any) -> tuple[str, int]:
    h = _get(obj, "header")
    if h is not None:
        return str(_get(h, "frame_id", "") or ""), stamp_to_ns(_get(h, "stamp"))
    ts = _get(obj, "timestamp")
    if isinstance(obj, dict) or ts is None or not hasattr(obj, "HasField"):
        return str(_get(obj, "frame_id", "") or ""), stamp_to_ns(ts)
    return str(_get(obj, "frame_id", "") or ""), stamp_to_ns(ts) if obj.HasField("timestamp") else 0


def _bytes(v: Any, where: str) -> bytes | bytearray | memoryview:
    """``data`` fields: bytes from the binary decoders, base64 text in Foxglove JSON (or a list of ints)."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return v
    if isinstance(v, str):
        try:
            return base64.b64decode(v, validate=True)
        except (ValueError, TypeError):
            raise MessageDecodeError(f"{where}: 'data' is not valid base64") from None
    if isinstance(v, (list, tuple)):
        try:
            return bytes(v)
        except (ValueError, TypeError):
            raise MessageDecodeError(f"{where}: 'data' is a list that is not bytes") from None
    if v is None:
        return b""
    raise MessageDecodeError(f"{where}: 'data' has type {type(v).__name__}")


def _matrix_from_tq(t: Any, q: Any, where: str) -> np.ndarray:
    from calibbev.geometry import make_se3, quat_to_matrix

    tx, ty, tz = (float(_get(t, k, 0.0) or 0.0) for k in ("x", "y", "z")) if t is not None else (0.0, 0.0, 0.0)
    if q is None:
        qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
    else:
        qx, qy, qz, qw = (float(_get(q, k, 0.0) or 0.0) for k in ("x", "y", "z", "w"))
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    vals = (tx, ty, tz, qw, qx, qy, qz)
    if not all(math.isfinite(v) for v in vals):
        raise MessageDecodeError(f"{where}: transform has non-finite values {vals}")
    if n < 1e-9:
        raise MessageDecodeError(f"{where}: rotation quaternion is all zeros")
    R = quat_to_matrix(np.array([qw, qx, qy, qz]) / n)
    return make_se3(R, np.array([tx, ty, tz]))


# ----------------------------------------------------------------------------------------------------------------------
# Converters: decoded object -> normalised message
# ----------------------------------------------------------------------------------------------------------------------


def _check_points(n: int, topic: str, limits: McapLimits) -> None:
    if n > limits.max_points:
        raise LimitExceededError(
            f"point cloud on {topic} has {n} points, over the limit of {limits.max_points} (McapLimits.max_points)",
            detail={"topic": topic, "points": n},
        )


def _ros_cloud(msg: Any, topic: str, limits: McapLimits) -> CloudMessage:
    frame_id, stamp = _header(msg)
    fields = []
    for f in _get(msg, "fields") or []:
        code = int(_get(f, "datatype", 0))
        if code not in ROS_POINTFIELD_TYPES:
            raise MessageDecodeError(f"PointCloud2 on {topic}: field {_get(f, 'name')!r} has datatype {code}, "
                                     "expected 1..8 (sensor_msgs/PointField)")
        fields.append(PointField(str(_get(f, "name")), int(_get(f, "offset")), ROS_POINTFIELD_TYPES[code],
                                 int(_get(f, "count", 1) or 1)))
    layout = CloudLayout(tuple(fields), int(_get(msg, "point_step")), int(_get(msg, "width")),
                         int(_get(msg, "height")), int(_get(msg, "row_step")), bool(_get(msg, "is_bigendian")))
    _check_points(layout.n_points, topic, limits)
    return CloudMessage(topic, frame_id, stamp, layout, _bytes(_get(msg, "data"), f"PointCloud2 on {topic}"))


def _foxglove_numeric(v: Any, where: str) -> str:
    if isinstance(v, str):
        v = _FOXGLOVE_NUMERIC_NAMES.get(v.upper(), v)
    try:
        return FOXGLOVE_NUMERIC_TYPES[int(v)]
    except (KeyError, ValueError, TypeError):
        raise MessageDecodeError(f"{where}: numeric type {v!r} is not 1..8 (foxglove.NumericType)") from None


def _foxglove_cloud(msg: Any, topic: str, limits: McapLimits) -> CloudMessage:
    where = f"foxglove.PointCloud on {topic}"
    frame_id, stamp = _header(msg)
    fields = tuple(
        PointField(str(_get(f, "name")), int(_get(f, "offset", 0) or 0), _foxglove_numeric(_get(f, "type"), where))
        for f in _get(msg, "fields") or []
    )
    data = _bytes(_get(msg, "data"), where)
    stride = int(_get(msg, "point_stride", 0) or 0)
    if stride <= 0:
        if len(data):
            raise MessageDecodeError(f"{where}: point_stride is {stride}")
        n = 0
    else:
        if len(data) % stride:
            raise MessageDecodeError(f"{where}: data has {len(data)} bytes, not a multiple of point_stride {stride}")
        n = len(data) // stride
    _check_points(n, topic, limits)
    pose = _get(msg, "pose")
    has_pose = pose is not None and (not hasattr(msg, "HasField") or msg.HasField("pose"))
    T = None
    if has_pose:
        q = _get(pose, "orientation")
        qv = [float(_get(q, k, 0.0) or 0.0) for k in ("x", "y", "z", "w")] if q is not None else [0.0] * 4
        if not any(qv):
            q = None  # an unset orientation means identity
        T = _matrix_from_tq(_get(pose, "position"), q, where)
        if np.allclose(T, np.eye(4)):
            T = None
    return CloudMessage(topic, frame_id, stamp, CloudLayout(fields, max(stride, 1), n), data, frame_T_cloud=T)


def _ros_image(msg: Any, topic: str, limits: McapLimits) -> ImageMessage:
    frame_id, stamp = _header(msg)
    w, h = int(_get(msg, "width")), int(_get(msg, "height"))
    check_image_size(w, h, topic, limits)
    return ImageMessage(topic, frame_id, stamp, False, str(_get(msg, "encoding")), _bytes(_get(msg, "data"), topic),
                        w, h, int(_get(msg, "step", 0) or 0), bool(_get(msg, "is_bigendian", False)))


def _compressed_format(fmt: str, data: bytes | bytearray | memoryview) -> str:
    f = fmt.lower()
    if "png" in f or bytes(data[:4]) == b"\x89PNG":
        return "png"
    if "jpeg" in f or "jpg" in f or bytes(data[:2]) == b"\xff\xd8":
        return "jpeg"
    if "webp" in f or (bytes(data[:4]) == b"RIFF" and bytes(data[8:12]) == b"WEBP"):
        return "webp"
    return f


def _compressed_image(msg: Any, topic: str, limits: McapLimits) -> ImageMessage:
    frame_id, stamp = _header(msg)
    data = _bytes(_get(msg, "data"), topic)
    fmt = _compressed_format(str(_get(msg, "format", "") or ""), data)
    if fmt not in ("jpeg", "png", "webp") and video_format(fmt) in VIDEO_DECODERS:
        # some drivers publish video packets as CompressedImage (format "h264"): decoded as a stream
        return _compressed_video(msg, topic, limits)
    if fmt not in ("jpeg", "png", "webp"):
        raise UnsupportedFormatError(f"compressed image on {topic}: format {fmt!r} is not supported "
                                     f"(jpeg, png, webp, or video: {', '.join(sorted(VIDEO_DECODERS))})")
    size = compressed_image_size(data)
    w, h = size if size is not None else (0, 0)
    if size is not None:
        check_image_size(w, h, topic, limits)
    return ImageMessage(topic, frame_id, stamp, True, fmt, data, w, h)


def _compressed_video(msg: Any, topic: str, limits: McapLimits) -> ImageMessage:
    frame_id, stamp = _header(msg)
    data = _bytes(_get(msg, "data"), topic)
    raw = str(_get(msg, "format", "") or "")
    fmt = video_format(raw)
    if fmt not in VIDEO_DECODERS:
        raise UnsupportedFormatError(f"video on {topic}: format {raw!r} is not supported "
                                     f"({', '.join(sorted(VIDEO_DECODERS))})")
    if not data:
        raise MessageDecodeError(f"video on {topic}: empty packet")
    return ImageMessage(topic, frame_id, stamp, True, fmt, data)


def _ffmpeg_packet(msg: Any, topic: str, limits: McapLimits) -> ImageMessage:
    """``ffmpeg_image_transport_msgs/FFMPEGPacket``: ``encoding`` names the FFmpeg encoder that wrote it (libx264,
    h264_nvenc, hevc_vaapi, libsvtav1, ...); the codec is read from that name."""
    frame_id, stamp = _header(msg)
    data = _bytes(_get(msg, "data"), topic)
    enc = str(_get(msg, "encoding", "") or "").lower()
    fmt = next((f for key, f in (("264", "h264"), ("265", "h265"), ("hevc", "h265"), ("vp9", "vp9"), ("av1", "av1"))
                if key in enc), None)
    if fmt is None:
        raise UnsupportedFormatError(f"video on {topic}: FFMPEGPacket encoder {enc!r} is not a supported codec "
                                     f"({', '.join(sorted(VIDEO_DECODERS))})")
    if not data:
        raise MessageDecodeError(f"video on {topic}: empty packet")
    w, h = int(_get(msg, "width", 0) or 0), int(_get(msg, "height", 0) or 0)
    check_image_size(w, h, topic, limits)
    return ImageMessage(topic, frame_id, stamp, True, fmt, data, w, h)


def _camera_info(msg: Any, topic: str, limits: McapLimits) -> CameraInfoMessage:
    frame_id, stamp = _header(msg)
    K = list(_first(msg, "k", "K", default=[]) or [])
    if len(K) != 9:
        raise MessageDecodeError(f"camera info on {topic}: K has {len(K)} values, expected 9")
    D = [float(v) for v in (_first(msg, "d", "D", default=[]) or [])]
    w, h = int(_get(msg, "width", 0) or 0), int(_get(msg, "height", 0) or 0)
    check_image_size(w, h, topic, limits)
    return CameraInfoMessage(topic, frame_id, stamp, w, h, np.asarray(K, dtype=np.float64).reshape(3, 3), D,
                             str(_get(msg, "distortion_model", "") or ""))


def _ros_tf(msg: Any, topic: str, limits: McapLimits) -> TransformsMessage:
    out = []
    for i, ts in enumerate(_get(msg, "transforms") or []):
        parent, stamp = _header(ts)
        tr = _get(ts, "transform")
        T = _matrix_from_tq(_get(tr, "translation"), _get(tr, "rotation"), f"TFMessage on {topic} transforms[{i}]")
        out.append(StampedTransform(parent, str(_get(ts, "child_frame_id", "")), T, stamp))
    return TransformsMessage(topic, out, out[0].stamp_ns if out else 0)


def _ros_odometry(msg: Any, topic: str, limits: McapLimits) -> TransformsMessage:
    parent, stamp = _header(msg)
    pose = _get(_get(msg, "pose"), "pose")
    T = _matrix_from_tq(_get(pose, "position"), _get(pose, "orientation"), f"Odometry on {topic} pose")
    return TransformsMessage(topic, [StampedTransform(parent, str(_get(msg, "child_frame_id", "") or ""), T, stamp)],
                             stamp)


def _foxglove_tf_one(msg: Any, topic: str, where: str) -> StampedTransform:
    _, stamp = _header(msg)
    T = _matrix_from_tq(_get(msg, "translation"), _get(msg, "rotation"), where)
    return StampedTransform(str(_get(msg, "parent_frame_id", "")), str(_get(msg, "child_frame_id", "")), T, stamp)


def _foxglove_tf(msg: Any, topic: str, limits: McapLimits) -> TransformsMessage:
    if _get(msg, "transforms") is not None and _get(msg, "child_frame_id") is None:
        out = [_foxglove_tf_one(m, topic, f"foxglove.FrameTransforms on {topic} transforms[{i}]")
               for i, m in enumerate(_get(msg, "transforms") or [])]
    else:
        out = [_foxglove_tf_one(msg, topic, f"foxglove.FrameTransform on {topic}")]
    return TransformsMessage(topic, out, out[0].stamp_ns if out else 0)


_Converter = Callable[[Any, str, McapLimits], Decoded]

#: Normalised schema name -> converter (decoded object or JSON dict -> normalised message).
CONVERTERS: dict[str, _Converter] = {
    "sensor_msgs/PointCloud2": _ros_cloud,
    "foxglove.PointCloud": _foxglove_cloud,
    "sensor_msgs/Image": _ros_image,
    "foxglove.RawImage": _ros_image,
    "sensor_msgs/CompressedImage": _compressed_image,
    "foxglove.CompressedImage": _compressed_image,
    "foxglove.CompressedVideo": _compressed_video,
    "foxglove_msgs/CompressedVideo": _compressed_video,
    "ffmpeg_image_transport_msgs/FFMPEGPacket": _ffmpeg_packet,
    "sensor_msgs/CameraInfo": _camera_info,
    "foxglove.CameraCalibration": _camera_info,
    "tf2_msgs/TFMessage": _ros_tf,
    "foxglove.FrameTransform": _foxglove_tf,
    "foxglove.FrameTransforms": _foxglove_tf,
    "nav_msgs/Odometry": _ros_odometry,
}

#: Schemas whose messages are packets of a video stream (decoded in order, :mod:`calibbev.data.video`).
VIDEO_SCHEMAS = frozenset(name for name, conv in CONVERTERS.items() if conv in (_compressed_video, _ffmpeg_packet))


def is_video_schema(name: str | None) -> bool:
    return bool(name) and normalise_schema_name(str(name)) in VIDEO_SCHEMAS

# ----------------------------------------------------------------------------------------------------------------------
# The decoder
# ----------------------------------------------------------------------------------------------------------------------


def _json_decoder(data: bytes) -> Any:
    return json.loads(data)


class MessageDecoder:
    """Decodes MCAP messages of the supported schemas into normalised messages, caching one decoder per channel.

    ``decode(schema, channel, message)`` returns a :data:`Decoded` message, ``None`` for schemas this module does not
    handle, and raises :class:`UnsupportedFormatError` for a supported schema in an encoding we cannot read
    (e.g. ``ros2idl``) and :class:`MessageDecodeError` for a malformed payload.

    Video packets are decoded as they are met, one :class:`~calibbev.data.video.VideoDecoder` per channel, so every
    packet of a video channel must pass through :meth:`decode` in file order. ``decode_video=False`` skips that (a
    pass that reads stamps only); the messages then have no pictures.
    """

    def __init__(self, limits: McapLimits = DEFAULT_LIMITS, decode_video: bool = True) -> None:
        self.limits = limits
        self.decode_video = decode_video
        self._factories: list[Any] | None = None
        self._cache: dict[int, tuple[Callable[[bytes], Any], _Converter] | None] = {}
        self._video: dict[int, VideoDecoder] = {}

    def _load_factories(self) -> list[Any]:
        if self._factories is None:
            from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory

            facs: list[Any] = [Ros2Factory(), ProtobufFactory()]
            try:
                from mcap_ros1.decoder import DecoderFactory as Ros1Factory

                facs.append(Ros1Factory())
            except ImportError:  # optional: ROS 1 logs are then refused with a clear message
                pass
            self._factories = facs
        return self._factories

    def _setup(self, schema: Any, channel: Any) -> tuple[Callable[[bytes], Any], _Converter] | None:
        name = normalise_schema_name(schema.name) if schema is not None else ""
        conv = CONVERTERS.get(name)
        if conv is None:
            return None
        enc = channel.message_encoding
        schema_enc = schema.encoding
        if enc not in SUPPORTED_ENCODINGS or schema_enc not in SUPPORTED_ENCODINGS[enc]:
            hint = ""
            if schema_enc == "ros2idl":
                hint = " (ros2idl schemas have no Python decoder; record with ros2msg definitions)"
            raise UnsupportedFormatError(
                f"topic {channel.topic}: {schema.name} in message encoding {enc!r} / schema encoding "
                f"{schema_enc!r} is unsupported{hint}; supported: cdr/ros2msg, ros1/ros1msg, protobuf, json"
            )
        if enc == "json":
            return _json_decoder, conv
        for fac in self._load_factories():
            try:
                fn = fac.decoder_for(enc, schema)
            except Exception as exc:  # a schema the library cannot parse
                raise UnsupportedFormatError(f"topic {channel.topic}: cannot parse schema {schema.name!r} "
                                             f"({schema_enc}): {exc}") from None
            if fn is not None:
                return fn, conv
        if enc == "ros1":
            raise UnsupportedFormatError(
                f"topic {channel.topic}: message encoding 'ros1' is unsupported without the mcap-ros1-support "
                "package (pip install mcap-ros1-support)"
            )
        raise UnsupportedFormatError(f"topic {channel.topic}: no decoder for {enc!r} / {schema_enc!r}")

    def supports(self, schema: Any, channel: Any) -> bool:
        """Whether messages of this channel decode to something (raises like :meth:`decode` on bad encodings)."""
        return self._entry(schema, channel) is not None

    def _entry(self, schema: Any, channel: Any) -> tuple[Callable[[bytes], Any], _Converter] | None:
        cid = channel.id
        if cid not in self._cache:
            self._cache[cid] = self._setup(schema, channel)
        return self._cache[cid]

    def decode(self, schema: Any, channel: Any, message: Any) -> Decoded | None:
        entry = self._entry(schema, channel)
        if entry is None:
            return None
        fn, conv = entry
        try:
            obj = fn(message.data)
        except Exception as exc:  # the libraries raise assorted errors (struct.error, IndexError, DecodeError...)
            raise MessageDecodeError(
                f"topic {channel.topic}: cannot decode {schema.name} message at log time {message.log_time}: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        try:
            out = conv(obj, channel.topic, self.limits)
        except (LimitExceededError, UnsupportedFormatError, MessageDecodeError):
            raise
        except (AttributeError, TypeError, ValueError, KeyError, IndexError) as exc:
            raise MessageDecodeError(
                f"topic {channel.topic}: malformed {schema.name} message at log time {message.log_time}: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        if isinstance(out, ImageMessage) and out.is_video and self.decode_video:
            self._video_decoder(channel, out.encoding).push(out)
        return out

    def _video_decoder(self, channel: Any, fmt: str) -> VideoDecoder:
        dec = self._video.get(channel.id)
        if dec is None:
            dec = self._video[channel.id] = VideoDecoder(channel.topic, fmt, self.limits)
        elif dec.fmt != fmt:
            raise MessageDecodeError(f"video on {channel.topic}: format changed from {dec.fmt} to {fmt} mid-stream")
        return dec


def message_stamp(decoded: Decoded, log_time_ns: int, source: Literal["header", "log_time"] = "header") -> tuple[
        int, str]:
    """The stamp a reader uses for ``decoded``: the header stamp when present and non-zero (``source='header'``),
    else the MCAP log time. Returns ``(stamp_ns, 'header' | 'log_time')``."""
    if source == "header" and decoded.stamp_ns > 0:
        return int(decoded.stamp_ns), "header"
    return int(log_time_ns), "log_time"


__all__ = [
    "DEFAULT_LIMITS",
    "FOXGLOVE_NUMERIC_TYPES",
    "RING_NAMES",
    "ROS_POINTFIELD_TYPES",
    "TIME_NAMES",
    "CameraInfoMessage",
    "CloudLayout",
    "CloudMessage",
    "Decoded",
    "ImageMessage",
    "McapLimits",
    "MessageDecodeError",
    "MessageDecoder",
    "PointField",
    "StampedTransform",
    "TransformsMessage",
    "compressed_image_size",
    "compressed_image_to_rgb",
    "is_static_tf_topic",
    "is_video_schema",
    "kind_of",
    "message_stamp",
    "normalise_schema_name",
    "point_time_span",
    "point_times",
    "raw_image_to_rgb",
    "stamp_to_ns",
    "unpack_points",
    "unpack_points_and_ring",
    "unpack_sweep",
]
