"""Decoding single image and point-cloud files (from bytes or paths), and a reader for "a folder of frames".

Everything here validates strictly, because it also serves uploads: a file that is not what its name claims, is
truncated, lies in its header or exceeds a :class:`DecodeLimits` limit raises a :mod:`calibbev.errors` exception that
names the file and the problem (the service turns these into 4xx problem responses).

Formats
-------
* Images: ``.png``, ``.jpg`` / ``.jpeg``. The magic bytes must match the extension; the dimensions are read from the
  header and checked against the limits *before* decoding (no decompression bombs); PNGs must end with an ``IEND``
  chunk and JPEGs with an EOI marker (truncated uploads are refused even where a decoder would return a partial
  image). Decoded with OpenCV ignoring EXIF orientation (the intrinsics describe the sensor's pixel grid, not a
  rotated view) and returned as ``(H, W, 3) uint8`` **RGB**; grey images are expanded to 3 channels, alpha dropped.
* Clouds, all returned as ``(P, 4) float32`` = x, y, z, intensity:
  - ``.bin`` (also ``.pcd.bin``): little-endian float32 records of ``point_fields`` values (4 for KITTI, 5 for
    nuScenes' x, y, z, intensity, ring). The file size must be a multiple of ``4 * point_fields``; the first four
    values of each record are kept. The field count is never guessed from the size (a size divisible by both 16 and
    20 is common).
  - ``.npy``: a numeric ``(P, 3)`` or ``(P, >=4)`` float32/float64 array, loaded with ``allow_pickle=False``
    (object/pickle arrays are refused); ``(P, 3)`` gets zero intensity, extra columns are dropped.
  - ``.pcd`` (PCL): header ``VERSION/FIELDS/SIZE/TYPE/COUNT/WIDTH/HEIGHT/VIEWPOINT/POINTS/DATA`` with ``DATA
    ascii``, ``binary`` or ``binary_compressed`` (LZF). Fields ``x y z`` are required; intensity is taken from a
    field named ``intensity``, ``i`` or ``reflectance`` (zero when absent). ``POINTS`` must equal ``WIDTH*HEIGHT`` and
    the data must hold exactly that many points. ``VIEWPOINT`` is ignored (PCL does not apply it to the points either).
* Non-finite points (NaN/inf in x, y, z or intensity): ``on_nonfinite="error"`` (the default, for uploads) refuses
  the file; ``"drop"`` removes them and reports how many in :attr:`DecodedCloud.n_nonfinite`.
* Extra per-point fields: :func:`decode_pcd_fields` returns every named field of a ``.pcd`` (``ring``,
  ``timestamp``, ...) in its declared type, and :func:`decode_pcd_with_fields` the cloud above together with those
  fields, aligned point for point after non-finite points are dropped. :func:`decode_npz_array` reads one numeric
  array of a NumPy ``.npz`` archive (``allow_pickle=False``, sizes checked before inflating).

Frame folders
-------------
:class:`FolderFrameSource` reads a folder whose files are named ``<sensor_id>__<frame_index>[__<stamp_ns>].<ext>``
(two underscores), e.g. ``cam_front__000003.png``, ``lidar_top__000003.bin``, ``lidar_top__3__1700000000123456789.pcd``:
``sensor_id`` is a sensor id of the rig (cameras take image files, LiDARs cloud files), ``frame_index`` a decimal
integer grouping the files of one frame (leading zeros do not matter), and the optional ``stamp_ns`` the capture time
in integer nanoseconds (0 when absent). See ``docs/DATA_READERS.md``.

A folder may instead list its files in a ``manifest.json`` (:class:`FrameManifest`): each entry names a plain file of
the folder with its sensor id, frame index, stamp and, optionally, its SHA-256, which is checked when the file is
read. This is how the service stores uploaded frames (under generated names, since sensor ids may contain ``/``),
and any tool can write one to keep its own file names.
"""

from __future__ import annotations

import functools
import hashlib
import io
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibbev.config_model import ConfigModel
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import (
    BadInputError,
    CorruptFileError,
    InsufficientDataError,
    LimitExceededError,
    NotFoundError,
    ShapeError,
    UnsupportedFormatError,
)
from calibbev.rig import Rig

NonFinite = Literal["drop", "error"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
CLOUD_EXTENSIONS = (".bin", ".npy", ".pcd")
#: Files with these extensions (and dot-files) are ignored in a frame folder (notes, a rig file, checksums...).
IGNORED_EXTENSIONS = (".json", ".yaml", ".yml", ".md", ".txt", ".sha256")

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


class DecodeLimits(ConfigModel):
    """Upper bounds checked before (or while) decoding, so that a hostile file cannot exhaust memory. Frozen (shared
    defaults); :meth:`~calibbev.config_model.ConfigModel.replace` makes a validated copy."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    max_bytes: int = Field(512 * 2**20, gt=0)  # size of one file
    max_image_side: int = Field(8192, gt=0)  # width and height, pixels
    max_image_pixels: int = Field(40_000_000, gt=0)  # width * height
    max_points: int = Field(5_000_000, gt=0)  # points in one cloud (before dropping non-finite ones)


DEFAULT_LIMITS = DecodeLimits()


@dataclass
class DecodedCloud:
    """A decoded point cloud: ``points (P, 4) float32`` (x, y, z, intensity), all finite."""

    points: np.ndarray  # P, 4 float32
    n_nonfinite: int  # points removed because a value was NaN/inf (always 0 with on_nonfinite="error")
    fmt: str  # "bin", "npy", "pcd-ascii", "pcd-binary", "pcd-binary_compressed"


# ----------------------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------------------


def _image_kind(name: str) -> str:
    ext = Path(name).suffix.lower()
    if ext == ".png":
        return "png"
    if ext in (".jpg", ".jpeg"):
        return "jpeg"
    raise UnsupportedFormatError(f"{name}: unsupported image extension {ext!r}; expected one of "
                                 f"{', '.join(IMAGE_EXTENSIONS)}")


def _png_size(data: bytes, name: str) -> tuple[int, int]:
    # Signature (8) + IHDR chunk: length (4) 'IHDR' (4) width (4) height (4) ...
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise CorruptFileError(f"{name}: PNG has no IHDR header chunk")
    w, h = struct.unpack(">II", data[16:24])
    return int(w), int(h)


# JPEG start-of-frame markers carry the image size (C4 = DHT, C8 = JPG extension, CC = DAC are not SOF).
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes, name: str) -> tuple[int, int]:
    """Walk the JPEG marker segments up to the first SOF and read its height/width."""
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise CorruptFileError(f"{name}: JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise CorruptFileError(f"{name}: JPEG segment at byte {i} has length {length}")
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
        if marker == 0xDA:  # start of scan before any SOF
            break
        i += 2 + length
    raise CorruptFileError(f"{name}: JPEG has no start-of-frame header (truncated or not a JPEG)")


def image_size_from_bytes(data: bytes, name: str) -> tuple[int, int]:
    """``(width, height)`` from a PNG/JPEG header without decoding; checks the magic against the extension."""
    kind = _image_kind(name)
    if data.startswith(_PNG_MAGIC):
        actual = "png"
    elif data.startswith(_JPEG_MAGIC):
        actual = "jpeg"
    else:
        raise CorruptFileError(f"{name}: not a PNG or JPEG file (magic bytes {data[:8]!r})")
    if actual != kind:
        raise CorruptFileError(f"{name}: the name says {kind.upper()} but the content is {actual.upper()}")
    return _png_size(data, name) if kind == "png" else _jpeg_size(data, name)


def _check_image_limits(w: int, h: int, name: str, limits: DecodeLimits) -> None:
    if w <= 0 or h <= 0:
        raise CorruptFileError(f"{name}: image header says {w}x{h}")
    if w > limits.max_image_side or h > limits.max_image_side or w * h > limits.max_image_pixels:
        raise LimitExceededError(
            f"{name}: image is {w}x{h}, the limit is {limits.max_image_side} pixels per side and "
            f"{limits.max_image_pixels} pixels in all"
        )


def decode_image_bytes(data: bytes, name: str, limits: DecodeLimits = DEFAULT_LIMITS, reduce: int = 1
                       ) -> np.ndarray:
    """Decode a PNG/JPEG file's bytes into ``(H, W, 3) uint8`` RGB (see the module docstring for the checks),
    reduced by ``reduce`` (1, 2, 4, 8: :mod:`calibbev.data.image_scale`; JPEG reduces while decoding)."""
    from calibbev.data.image_scale import _REDUCED_FLAGS, reduce_image, reduced_size

    if len(data) > limits.max_bytes:
        raise LimitExceededError(f"{name}: {len(data)} bytes, the limit is {limits.max_bytes}")
    if not data:
        raise CorruptFileError(f"{name}: empty file")
    w, h = image_size_from_bytes(data, name)
    _check_image_limits(w, h, name, limits)
    if data.startswith(_PNG_MAGIC):
        if data.rfind(b"IEND", max(0, len(data) - 64)) < 0:
            raise CorruptFileError(f"{name}: PNG is truncated (no IEND chunk at the end)")
    elif data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise CorruptFileError(f"{name}: JPEG is truncated (no end-of-image marker)")
    if reduce != 1 and reduce not in _REDUCED_FLAGS:
        raise BadInputError(f"image reduction must be 1, 2, 4 or 8, got {reduce}")
    jpeg_reduce = reduce if reduce > 1 and not data.startswith(_PNG_MAGIC) else 1
    flag = _REDUCED_FLAGS[jpeg_reduce] if jpeg_reduce > 1 else cv2.IMREAD_COLOR
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise CorruptFileError(f"{name}: image data does not decode")
    want_w, want_h = reduced_size(w, h, jpeg_reduce)
    if bgr.shape[:2] != (want_h, want_w):
        raise CorruptFileError(f"{name}: decoded {bgr.shape[1]}x{bgr.shape[0]}, the header says {w}x{h}"
                               + (f" (expected {want_w}x{want_h} at 1/{jpeg_reduce})" if jpeg_reduce > 1 else ""))
    if reduce > 1 and jpeg_reduce == 1:
        bgr = reduce_image(bgr, reduce)
    if bgr.dtype != np.uint8:  # IMREAD_COLOR already converts 16-bit to 8-bit; keep the guarantee explicit
        bgr = cv2.convertScaleAbs(bgr)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _read_bytes(path: str | Path, limits: DecodeLimits) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"file not found: {p}")
    size = p.stat().st_size
    if size > limits.max_bytes:
        raise LimitExceededError(f"{p}: {size} bytes, the limit is {limits.max_bytes}")
    return p.read_bytes()


def read_image(path: str | Path, limits: DecodeLimits = DEFAULT_LIMITS) -> np.ndarray:
    """:func:`decode_image_bytes` of a file (``(H, W, 3) uint8`` RGB); :class:`NotFoundError` if it is missing."""
    return decode_image_bytes(_read_bytes(path, limits), str(path), limits)


def read_image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of a PNG/JPEG file from its header (reads at most 1 MiB)."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"file not found: {p}")
    with p.open("rb") as f:
        head = f.read(1 << 20)
    return image_size_from_bytes(head, str(p))


# ----------------------------------------------------------------------------------------------------------------------
# Point clouds
# ----------------------------------------------------------------------------------------------------------------------


def _finish_cloud(xyzi: np.ndarray, name: str, fmt: str, on_nonfinite: NonFinite) -> DecodedCloud:
    """``xyzi (P, 4)`` any float dtype -> validated float32 cloud, non-finite points handled per ``on_nonfinite``."""
    if on_nonfinite not in ("drop", "error"):
        raise BadInputError(f"on_nonfinite must be 'drop' or 'error', got {on_nonfinite!r}")
    pts = np.ascontiguousarray(xyzi, dtype=np.float32)
    finite = np.isfinite(pts).all(axis=1)
    n_bad = int(pts.shape[0] - finite.sum())
    if n_bad:
        if on_nonfinite == "error":
            raise BadInputError(f"{name}: {n_bad} of {pts.shape[0]} points have NaN or infinite values "
                                "(pass on_nonfinite='drop' to remove them)")
        pts = pts[finite]
    return DecodedCloud(points=pts, n_nonfinite=n_bad, fmt=fmt)


def _check_points(n: int, name: str, limits: DecodeLimits) -> None:
    if n > limits.max_points:
        raise LimitExceededError(f"{name}: {n} points, the limit is {limits.max_points}")


def decode_bin_bytes(
    data: bytes, name: str, point_fields: int = 4, on_nonfinite: NonFinite = "error",
    limits: DecodeLimits = DEFAULT_LIMITS,
) -> DecodedCloud:
    """KITTI/nuScenes-style raw float32 records of ``point_fields`` values -> ``(P, 4)`` (first four kept)."""
    if point_fields < 4:
        raise BadInputError(f"point_fields must be >= 4 (x, y, z, intensity, ...), got {point_fields}")
    rec = 4 * point_fields
    if len(data) % rec:
        raise CorruptFileError(
            f"{name}: {len(data)} bytes is not a multiple of {rec} (float32 x{point_fields} per point); the file is "
            "truncated or has another field count"
        )
    n = len(data) // rec
    _check_points(n, name, limits)
    arr = np.frombuffer(data, dtype="<f4").reshape(n, point_fields)[:, :4]
    return _finish_cloud(arr, name, "bin", on_nonfinite)


def _npy_header(buf: io.BytesIO, where: str, what: str) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` from a ``.npy`` header, leaving ``buf`` at the data (never unpickles)."""
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    except Exception as exc:  # numpy raises ValueError/EOFError/SyntaxError for bad headers
        raise CorruptFileError(f"{where}: not a valid .npy {what} ({exc})") from None
    return shape, dtype


def decode_npy_bytes(
    data: bytes, name: str, on_nonfinite: NonFinite = "error", limits: DecodeLimits = DEFAULT_LIMITS
) -> DecodedCloud:
    """A ``(P, 3)`` or ``(P, >=4)`` float32/float64 ``.npy`` array -> ``(P, 4)``; pickles are refused."""
    buf = io.BytesIO(data)
    shape, dtype = _npy_header(buf, name, "file")
    if dtype.hasobject or dtype.names is not None:
        raise UnsupportedFormatError(f"{name}: .npy arrays of dtype {dtype} are refused (object/pickled or "
                                     "structured); save a plain (P, 3) or (P, 4) float32 array")
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise UnsupportedFormatError(f"{name}: .npy dtype must be float32 or float64, got {dtype}")
    if len(shape) != 2 or shape[1] < 3:
        raise ShapeError(f"{name}: .npy array must have shape (P, 3) or (P, >=4), got {shape}")
    _check_points(int(shape[0]), name, limits)
    expected = int(np.prod(shape)) * dtype.itemsize
    if len(data) - buf.tell() != expected:
        raise CorruptFileError(f"{name}: .npy header says {shape} {dtype} ({expected} bytes of data) but the file "
                               f"holds {len(data) - buf.tell()}")
    buf.seek(0)
    try:
        arr = np.load(buf, allow_pickle=False)
    except Exception as exc:
        raise CorruptFileError(f"{name}: .npy does not load ({exc})") from None
    if arr.shape[1] == 3:
        arr = np.concatenate([arr, np.zeros((arr.shape[0], 1), dtype=arr.dtype)], axis=1)
    return _finish_cloud(arr[:, :4], name, "npy", on_nonfinite)


# -- PCD ---------------------------------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_INTENSITY_NAMES = ("intensity", "i", "reflectance")
_MAX_PCD_HEADER = 64 * 1024


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF block (liblzf's format, used by PCL's ``binary_compressed``) into exactly ``expected_size``
    bytes; :class:`CorruptFileError` on any inconsistency.

    Hand-written because the maintained binding (``python-lzf``) ships only as a C source distribution; LZF is a
    20-line format. Pure Python: about 5-20 MB/s, fine for single clouds.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise CorruptFileError("LZF literal run past the end of the data")
            out += data[i : i + run]
            i += run
        else:  # back reference: length (3 bits, extended by one byte if 7) + 2, offset (13 bits) + 1
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise CorruptFileError("LZF back reference truncated")
                length += data[i]
                i += 1
            if i >= n:
                raise CorruptFileError("LZF back reference truncated")
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            length += 2
            if ref < 0:
                raise CorruptFileError("LZF back reference before the start of the output")
            if ref + length <= len(out):
                out += out[ref : ref + length]
            else:  # overlapping copy: repeat the period
                period = out[ref:]
                reps = -(-length // len(period))
                out += (period * reps)[:length]
        if len(out) > expected_size:
            raise CorruptFileError(f"LZF data decompresses to more than the {expected_size} bytes announced")
    if len(out) != expected_size:
        raise CorruptFileError(f"LZF data decompresses to {len(out)} bytes, {expected_size} announced")
    return bytes(out)


@dataclass
class _PcdHeader:
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    data: str
    data_offset: int  # byte offset of the data section


def _parse_pcd_header(data: bytes, name: str) -> _PcdHeader:
    head = data[:_MAX_PCD_HEADER]
    values: dict[str, list[str]] = {}
    pos = 0
    first = True
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            raise CorruptFileError(f"{name}: PCD header has no DATA line in its first {_MAX_PCD_HEADER} bytes"
                                   if not first else f"{name}: not a PCD file (no header lines)")
        line = head[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        if first and key not in _PCD_KEYS:
            raise CorruptFileError(f"{name}: not a PCD file (first header line {line[:40]!r})")
        first = False
        if key not in _PCD_KEYS:
            raise CorruptFileError(f"{name}: unknown PCD header line {line[:60]!r}")
        values[key] = rest
        if key == "DATA":
            break

    def need(key: str) -> list[str]:
        if key not in values:
            raise CorruptFileError(f"{name}: PCD header has no {key} line")
        return values[key]

    def ints(key: str) -> list[int]:
        try:
            out = [int(v) for v in need(key)]
        except ValueError:
            raise CorruptFileError(f"{name}: PCD {key} must be integers, got {' '.join(values[key])!r}") from None
        if any(v < 0 for v in out):
            raise CorruptFileError(f"{name}: PCD {key} has negative values")
        return out

    fields = need("FIELDS")
    sizes = ints("SIZE")
    types = [t.upper() for t in need("TYPE")]
    counts = ints("COUNT") if "COUNT" in values else [1] * len(fields)
    if not fields or not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise CorruptFileError(f"{name}: PCD FIELDS/SIZE/TYPE/COUNT have different lengths "
                               f"({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})")
    for f, s, t, c in zip(fields, sizes, types, counts, strict=True):
        if (t, s) not in _PCD_TYPES:
            raise UnsupportedFormatError(f"{name}: PCD field {f!r} has TYPE {t} SIZE {s}, which is not a known type")
        if c < 1:
            raise CorruptFileError(f"{name}: PCD field {f!r} has COUNT {c}")
    (width,) = ints("WIDTH")[:1] or [0]
    (height,) = ints("HEIGHT")[:1] or [0]
    points_list = ints("POINTS") if "POINTS" in values else [width * height]
    points = points_list[0] if points_list else -1
    if points != width * height:
        raise CorruptFileError(f"{name}: PCD header says POINTS {points} but WIDTH x HEIGHT = {width} x {height}")
    mode = values["DATA"][0].lower() if values["DATA"] else ""
    if mode not in ("ascii", "binary", "binary_compressed"):
        raise UnsupportedFormatError(f"{name}: PCD DATA {mode!r} is not ascii, binary or binary_compressed")
    return _PcdHeader(fields, sizes, types, counts, width, height, points, mode, pos)


def decode_pcd_bytes(
    data: bytes, name: str, on_nonfinite: NonFinite = "error", limits: DecodeLimits = DEFAULT_LIMITS
) -> DecodedCloud:
    """A PCL ``.pcd`` file (ascii, binary or binary_compressed) -> ``(P, 4)`` x, y, z, intensity."""
    h = _parse_pcd_header(data, name)
    lower = [f.lower() for f in h.fields]
    for axis in ("x", "y", "z"):
        if axis not in lower:
            raise CorruptFileError(f"{name}: PCD has no {axis!r} field (FIELDS {' '.join(h.fields)})")
    _check_points(h.points, name, limits)
    # One structured dtype for a point; padding fields ("_") and duplicates get unique names.
    names: list[str] = []
    for k, f in enumerate(lower):
        names.append(f if f not in names and f != "_" else f"_pad{k}")
    formats = [("<" + _PCD_TYPES[(t, s)], (c,)) if c > 1 else "<" + _PCD_TYPES[(t, s)]
               for t, s, c in zip(h.types, h.sizes, h.counts, strict=True)]
    point_dtype = np.dtype({"names": names, "formats": formats})
    body = data[h.data_offset :]
    n = h.points
    if h.data == "ascii":
        arrays = _pcd_ascii(body, h, name)
    elif h.data == "binary":
        need = n * point_dtype.itemsize
        if len(body) != need:
            raise CorruptFileError(f"{name}: PCD header says {n} points ({need} bytes of binary data) but the file "
                                   f"holds {len(body)} bytes")
        rec = np.frombuffer(body, dtype=point_dtype, count=n)
        arrays = {f: rec[f] for f in names}
    else:
        arrays = _pcd_compressed(body, h, names, name)
    if n == 0:
        return _finish_cloud(np.zeros((0, 4)), name, f"pcd-{h.data}", on_nonfinite)
    inten_name = next((c for c in _INTENSITY_NAMES if c in names), None)
    cols = [np.asarray(arrays[a], dtype=np.float64).reshape(n, -1)[:, 0] for a in ("x", "y", "z")]
    cols.append(np.asarray(arrays[inten_name], dtype=np.float64).reshape(n, -1)[:, 0] if inten_name
                else np.zeros(n))
    return _finish_cloud(np.stack(cols, axis=1), name, f"pcd-{h.data}", on_nonfinite)


def _pcd_ascii(body: bytes, h: _PcdHeader, name: str) -> dict[str, np.ndarray]:
    per_point = sum(h.counts)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise CorruptFileError(f"{name}: PCD ascii data has non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) != h.points:
        raise CorruptFileError(f"{name}: PCD header says {h.points} points, the ascii data has {len(lines)} lines")
    tokens = text.split()
    if len(tokens) != h.points * per_point:
        raise CorruptFileError(f"{name}: PCD ascii data has {len(tokens)} values, expected {h.points} x {per_point}")
    try:
        vals = np.array(tokens, dtype=np.float64).reshape(h.points, per_point)
    except ValueError:
        raise CorruptFileError(f"{name}: PCD ascii data has non-numeric values") from None
    out: dict[str, np.ndarray] = {}
    col = 0
    for k, (f, c) in enumerate(zip(h.fields, h.counts, strict=True)):
        key = f.lower() if f.lower() not in out and f != "_" else f"_pad{k}"
        out[key] = vals[:, col : col + c]
        col += c
    return out


def _pcd_compressed(body: bytes, h: _PcdHeader, names: list[str], name: str) -> dict[str, np.ndarray]:
    if len(body) < 8:
        raise CorruptFileError(f"{name}: PCD binary_compressed data is truncated (no size header)")
    comp_size, raw_size = struct.unpack("<II", body[:8])
    expected = h.points * sum(s * c for s, c in zip(h.sizes, h.counts, strict=True))
    if raw_size != expected:
        raise CorruptFileError(f"{name}: PCD binary_compressed announces {raw_size} bytes, {h.points} points need "
                               f"{expected}")
    if len(body) - 8 < comp_size:
        raise CorruptFileError(f"{name}: PCD binary_compressed data is truncated ({len(body) - 8} of {comp_size} "
                               "compressed bytes)")
    try:
        raw = lzf_decompress(body[8 : 8 + comp_size], raw_size) if raw_size else b""
    except CorruptFileError as exc:
        raise CorruptFileError(f"{name}: {exc.message}") from None
    # binary_compressed stores the fields one after another (structure of arrays), each for all points.
    out: dict[str, np.ndarray] = {}
    off = 0
    for key, t, s, c in zip(names, h.types, h.sizes, h.counts, strict=True):
        nbytes = h.points * s * c
        out[key] = np.frombuffer(raw, dtype="<" + _PCD_TYPES[(t, s)], count=h.points * c, offset=off)
        off += nbytes
    return out


def cloud_kind(name: str) -> str:
    """``"bin"``, ``"npy"`` or ``"pcd"`` from a file name (``.pcd.bin`` is ``"bin"``)."""
    ext = Path(name).suffix.lower()
    if ext in (".bin", ".npy", ".pcd"):
        return ext[1:]
    raise UnsupportedFormatError(f"{name}: unsupported point-cloud extension {ext!r}; expected one of "
                                 f"{', '.join(CLOUD_EXTENSIONS)}")


def decode_cloud_bytes(
    data: bytes,
    name: str,
    point_fields: int = 4,
    on_nonfinite: NonFinite = "error",
    limits: DecodeLimits = DEFAULT_LIMITS,
) -> DecodedCloud:
    """Decode a point-cloud file's bytes by its extension (``.bin`` with ``point_fields`` float32 values per point,
    ``.npy``, ``.pcd``) into ``(P, 4) float32`` x, y, z, intensity. Empty clouds are valid (P = 0)."""
    if len(data) > limits.max_bytes:
        raise LimitExceededError(f"{name}: {len(data)} bytes, the limit is {limits.max_bytes}")
    kind = cloud_kind(name)
    if kind == "bin":
        return decode_bin_bytes(data, name, point_fields, on_nonfinite, limits)
    if not data:
        raise CorruptFileError(f"{name}: empty file")
    if kind == "npy":
        return decode_npy_bytes(data, name, on_nonfinite, limits)
    return decode_pcd_bytes(data, name, on_nonfinite, limits)


def read_cloud(
    path: str | Path,
    point_fields: int = 4,
    on_nonfinite: NonFinite = "error",
    limits: DecodeLimits = DEFAULT_LIMITS,
) -> DecodedCloud:
    """:func:`decode_cloud_bytes` of a file; :class:`NotFoundError` if it is missing."""
    return decode_cloud_bytes(_read_bytes(path, limits), str(path), point_fields, on_nonfinite, limits)


# -- PCD fields and .npz arrays (for dataset readers that need more than x, y, z, intensity) ---------------------------


def decode_pcd_fields(data: bytes, name: str, limits: DecodeLimits = DEFAULT_LIMITS) -> dict[str, np.ndarray]:
    """Every named field of a PCL ``.pcd`` file (ascii, binary or binary_compressed), with the header checks of
    :func:`decode_pcd_bytes`.

    Returns ``{field name (lower case): array}``, in the file's field order: ``(P,)`` for ``COUNT 1`` and
    ``(P, COUNT)`` otherwise, in the field's declared type (``F 4`` -> float32, ``U 2`` -> uint16, ...; ascii values
    are cast to it). Padding fields (``_``) and repeated names are left out. Values are returned as stored:
    nothing is dropped for being non-finite (see :func:`decode_pcd_with_fields`).
    """
    if len(data) > limits.max_bytes:
        raise LimitExceededError(f"{name}: {len(data)} bytes, the limit is {limits.max_bytes}")
    if not data:
        raise CorruptFileError(f"{name}: empty file")
    h = _parse_pcd_header(data, name)
    _check_points(h.points, name, limits)
    lower = [f.lower() for f in h.fields]
    names: list[str] = []
    for k, f in enumerate(lower):
        names.append(f if f not in names and f != "_" else f"_pad{k}")
    dtypes = [np.dtype("<" + _PCD_TYPES[(t, s)]) for t, s in zip(h.types, h.sizes, strict=True)]
    body = data[h.data_offset :]
    n = h.points
    if h.data == "ascii":
        raw = _pcd_ascii(body, h, name)
    elif h.data == "binary":
        formats = [(dt, (c,)) if c > 1 else dt for dt, c in zip(dtypes, h.counts, strict=True)]
        point_dtype = np.dtype({"names": names, "formats": formats})
        need = n * point_dtype.itemsize
        if len(body) != need:
            raise CorruptFileError(f"{name}: PCD header says {n} points ({need} bytes of binary data) but the file "
                                   f"holds {len(body)} bytes")
        rec = np.frombuffer(body, dtype=point_dtype, count=n)
        raw = {f: rec[f] for f in names}
    else:
        raw = _pcd_compressed(body, h, names, name)
    out: dict[str, np.ndarray] = {}
    for key, dt, c in zip(names, dtypes, h.counts, strict=True):
        if key.startswith("_pad"):
            continue
        arr = np.asarray(raw[key]).reshape(n, c)
        out[key] = np.array(arr[:, 0] if c == 1 else arr, dtype=dt)  # a copy that owns its memory
    return out


def decode_pcd_with_fields(
    data: bytes, name: str, on_nonfinite: NonFinite = "error", limits: DecodeLimits = DEFAULT_LIMITS
) -> tuple[DecodedCloud, dict[str, np.ndarray]]:
    """:func:`decode_pcd_bytes`' cloud and :func:`decode_pcd_fields`' fields from one decoding, aligned: a point
    dropped from the cloud for a non-finite x, y, z or intensity (``on_nonfinite="drop"``) is dropped from every
    field too, so ``fields[k][i]`` belongs to ``cloud.points[i]``. The cloud is the one :func:`decode_pcd_bytes`
    returns for the same bytes (same intensity field, same checks)."""
    fields = decode_pcd_fields(data, name, limits)
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CorruptFileError(f"{name}: PCD has no {axis!r} field (FIELDS {' '.join(fields)})")
    h = _parse_pcd_header(data, name)
    fmt = f"pcd-{h.data}"
    n = h.points
    if n == 0:
        return _finish_cloud(np.zeros((0, 4)), name, fmt, on_nonfinite), fields
    inten_name = next((c for c in _INTENSITY_NAMES if c in fields), None)
    cols = [np.asarray(fields[a], dtype=np.float64).reshape(n, -1)[:, 0] for a in ("x", "y", "z")]
    cols.append(np.asarray(fields[inten_name], dtype=np.float64).reshape(n, -1)[:, 0] if inten_name
                else np.zeros(n))
    xyzi = np.stack(cols, axis=1)
    keep = np.isfinite(xyzi.astype(np.float32)).all(axis=1)  # the test _finish_cloud applies
    cloud = _finish_cloud(xyzi, name, fmt, on_nonfinite)
    if cloud.n_nonfinite:
        fields = {k: v[keep] for k, v in fields.items()}
    return cloud, fields


def read_pcd_with_fields(
    path: str | Path, on_nonfinite: NonFinite = "error", limits: DecodeLimits = DEFAULT_LIMITS
) -> tuple[DecodedCloud, dict[str, np.ndarray]]:
    """:func:`decode_pcd_with_fields` of a file; :class:`NotFoundError` if it is missing."""
    return decode_pcd_with_fields(_read_bytes(path, limits), str(path), on_nonfinite, limits)


def decode_npz_array(data: bytes, name: str, key: str, limits: DecodeLimits = DEFAULT_LIMITS) -> np.ndarray:
    """The numeric array ``key`` of a NumPy ``.npz`` archive (``np.savez`` / ``np.savez_compressed``).

    The archive is read with :mod:`zipfile` and the member with ``allow_pickle=False``: object, pickled and
    structured arrays are refused (:class:`UnsupportedFormatError`). The member's uncompressed size is checked
    against ``limits.max_bytes`` before it is inflated, and its header against the data it holds. The shape is not
    checked here (the caller knows what it expects). A broken archive or member is a :class:`CorruptFileError`.
    """
    import zipfile
    import zlib

    if len(data) > limits.max_bytes:
        raise LimitExceededError(f"{name}: {len(data)} bytes, the limit is {limits.max_bytes}")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise CorruptFileError(f"{name}: not a valid .npz (zip) archive ({exc})") from None
    with zf:
        member = f"{key}.npy"
        names = zf.namelist()
        if member not in names:
            have = ", ".join(n.removesuffix(".npy") for n in names) or "none"
            raise CorruptFileError(f"{name}: .npz has no array {key!r} (arrays: {have})")
        info = zf.getinfo(member)
        if info.file_size > limits.max_bytes:
            raise LimitExceededError(f"{name}: array {key!r} is {info.file_size} bytes uncompressed, the limit is "
                                     f"{limits.max_bytes}")
        try:
            raw = zf.read(member)
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError) as exc:
            raise CorruptFileError(f"{name}: array {key!r} does not inflate ({exc})") from None
    where = f"{name}[{key}]"
    buf = io.BytesIO(raw)
    shape, dtype = _npy_header(buf, where, "array")
    if dtype.hasobject or dtype.names is not None:
        raise UnsupportedFormatError(f"{where}: arrays of dtype {dtype} are refused (object/pickled or structured)")
    if dtype.kind not in "fiub":
        raise UnsupportedFormatError(f"{where}: dtype {dtype} is not numeric")
    expected = int(np.prod(shape)) * dtype.itemsize
    if len(raw) - buf.tell() != expected:
        raise CorruptFileError(f"{where}: header says {shape} {dtype} ({expected} bytes of data) but the member "
                               f"holds {len(raw) - buf.tell()}")
    buf.seek(0)
    try:
        return np.load(buf, allow_pickle=False)
    except Exception as exc:
        raise CorruptFileError(f"{where}: does not load ({exc})") from None


def read_npz_array(path: str | Path, key: str, limits: DecodeLimits = DEFAULT_LIMITS) -> np.ndarray:
    """:func:`decode_npz_array` of a file; :class:`NotFoundError` if it is missing."""
    return decode_npz_array(_read_bytes(path, limits), str(path), key, limits)


# ----------------------------------------------------------------------------------------------------------------------
# A folder of frames
# ----------------------------------------------------------------------------------------------------------------------

_TAIL = re.compile(r"^(\d{1,18})(?:__(\d{1,20}))?$")


@dataclass(frozen=True)
class FrameFile:
    """One file of a frame folder: parsed from its name ``<sensor_id>__<frame_index>[__<stamp_ns>].<ext>``, or
    listed in the folder's manifest (then with its expected SHA-256)."""

    path: Path
    sensor_id: str
    frame_index: int
    stamp_ns: int
    sha256: str | None = None


MANIFEST_NAME = "manifest.json"
MAX_MANIFEST_BYTES = 16 * 2**20


class FrameManifestEntry(BaseModel):
    """One file of a frame folder's manifest."""

    model_config = ConfigDict(extra="forbid")

    file: str = Field(min_length=1, max_length=255)  # a plain file name inside the folder
    sensor_id: str = Field(min_length=1)
    frame_index: int = Field(ge=0, le=10**18)
    stamp_ns: int = Field(0, ge=0, le=2**63 - 1)
    sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")  # checked when the file is read
    bytes: int | None = Field(None, ge=0)  # informative


class FrameManifest(BaseModel):
    """``manifest.json`` of a frame folder: its files, and the float32 values per point of its ``.bin`` clouds."""

    model_config = ConfigDict(extra="forbid")

    point_fields: Literal[4, 5] | None = None
    files: list[FrameManifestEntry] = Field(max_length=1_000_000)

    @classmethod
    def read(cls, path: Path) -> FrameManifest:
        """Parse and validate a manifest file; a broken one is a :class:`CorruptFileError` naming the problem."""
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise LimitExceededError(f"{path}: manifest is over {MAX_MANIFEST_BYTES} bytes")
        try:
            return cls.model_validate_json(path.read_bytes())
        except ValidationError as exc:
            errs = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()[:5])
            raise CorruptFileError(f"{path}: not a valid frame manifest ({errs})") from None


def parse_frame_file_name(name: str, sensor_ids: list[str]) -> tuple[str, int, int]:
    """``(sensor_id, frame_index, stamp_ns)`` from a file name; the sensor id is matched against ``sensor_ids``
    (longest match wins, so ids may themselves contain ``__``). :class:`BadInputError` if the name does not fit."""
    stem = name
    for ext in (".pcd.bin", *IMAGE_EXTENSIONS, *CLOUD_EXTENSIONS):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    else:
        raise UnsupportedFormatError(f"{name}: unsupported extension; expected one of "
                                     f"{', '.join(IMAGE_EXTENSIONS + CLOUD_EXTENSIONS)}")
    for sid in sorted(sensor_ids, key=len, reverse=True):
        if stem.startswith(sid + "__"):
            m = _TAIL.match(stem[len(sid) + 2 :])
            if m:
                return sid, int(m.group(1)), int(m.group(2) or 0)
    raise BadInputError(
        f"{name}: expected '<sensor_id>__<frame_index>[__<stamp_ns>].<ext>' with a sensor id of the rig "
        f"({', '.join(sensor_ids)})"
    )


def _check_kind(name: str, sid: str, kinds: dict[str, str]) -> None:
    is_image = name.lower().endswith(IMAGE_EXTENSIONS)
    if (kinds[sid] == "camera") != is_image:
        want = "an image (.png/.jpg)" if kinds[sid] == "camera" else "a cloud (.bin/.npy/.pcd)"
        raise BadInputError(f"{name}: sensor {sid!r} is a {kinds[sid]}, expected {want}")


def _add(frames: dict[int, dict[str, FrameFile]], problems: list[str], ff: FrameFile) -> None:
    slot = frames.setdefault(ff.frame_index, {})
    if ff.sensor_id in slot:
        problems.append(f"{ff.path.name}: frame {ff.frame_index} already has {slot[ff.sensor_id].path.name} for "
                        f"{ff.sensor_id!r}")
        return
    slot[ff.sensor_id] = ff


class FolderFrameSource:
    """Frames from a folder of files named ``<sensor_id>__<frame_index>[__<stamp_ns>].<ext>``, or listed in its
    ``manifest.json`` (see the module docstring). The folder is scanned on construction (names only, so naming errors
    surface at once); files are decoded lazily, frame by frame, in increasing ``frame_index``.

    A frame's ``timestamp_ns`` is its first LiDAR file's stamp (else its first image's; 0 when the names carry
    none). Cameras or LiDARs missing from a frame are simply absent from it. Frames are checked against the rig
    (image sizes must match the camera intrinsics). ``meta`` holds ``files`` (sensor id -> file name) and
    ``nonfinite_dropped`` (LiDAR id -> count, with ``on_nonfinite="drop"``).
    """

    def __init__(
        self,
        root: str | Path,
        rig: Rig,
        point_fields: int = 4,
        on_nonfinite: NonFinite = "error",
        limits: DecodeLimits = DEFAULT_LIMITS,
        max_frames: int = 100_000,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise NotFoundError(f"frame folder not found: {self.root}")
        self.rig = rig
        self.point_fields = point_fields
        self.on_nonfinite: NonFinite = on_nonfinite
        self.limits = limits
        self.image_reduce: dict[str, int] = {}  # camera id -> decode reduction (set by the engine)
        # pictures decoded on first use (CameraImage.deferred), not as the frame is read: set by the engine, which
        # keeps few of a folder's frames (docs/DATA_READERS.md, "Deferred decoding")
        self.defer_images = False
        kinds = {s.id: s.type for s in rig.sensors}
        manifest = self.root / MANIFEST_NAME
        if manifest.is_file():
            frames, problems = self._from_manifest(FrameManifest.read(manifest), kinds)
        else:
            frames, problems = self._from_names(kinds)
        if problems:
            shown = "; ".join(problems[:10]) + (f"; ... ({len(problems) - 10} more)" if len(problems) > 10 else "")
            what = "its manifest" if manifest.is_file() else "the frame naming"
            raise BadInputError(f"{self.root}: {len(problems)} file(s) do not fit {what}: {shown}",
                                detail={"problems": problems})
        if not frames:
            raise InsufficientDataError(f"{self.root}: no frame files (expected names like "
                                          f"'{rig.sensors[0].id}__000000.<ext>')")
        if len(frames) > max_frames:
            raise LimitExceededError(f"{self.root}: {len(frames)} frames, the limit is {max_frames}")
        self._frames = [frames[i] for i in sorted(frames)]
        self._indices = sorted(frames)

    def _from_names(self, kinds: dict[str, str]) -> tuple[dict[int, dict[str, FrameFile]], list[str]]:
        frames: dict[int, dict[str, FrameFile]] = {}
        problems: list[str] = []
        for p in sorted(self.root.iterdir()):
            if p.name.startswith(".") or p.suffix.lower() in IGNORED_EXTENSIONS:
                continue
            if not p.is_file():
                problems.append(f"{p.name}: not a regular file")
                continue
            try:
                sid, idx, stamp = parse_frame_file_name(p.name, list(kinds))
                _check_kind(p.name, sid, kinds)
            except BadInputError as exc:
                problems.append(exc.message)
                continue
            _add(frames, problems, FrameFile(p, sid, idx, stamp))
        return frames, problems

    def _from_manifest(self, m: FrameManifest, kinds: dict[str, str]
                       ) -> tuple[dict[int, dict[str, FrameFile]], list[str]]:
        if m.point_fields is not None and m.point_fields != self.point_fields:
            raise BadInputError(f"{self.root}: its manifest says {m.point_fields} float32 values per point in .bin "
                                f"clouds, the reader was asked for {self.point_fields} (point_fields)")
        frames: dict[int, dict[str, FrameFile]] = {}
        problems: list[str] = []
        for e in m.files:
            p = self.root / e.file
            try:
                if Path(e.file).name != e.file or e.file.startswith(".") or e.file == MANIFEST_NAME:
                    raise BadInputError(f"{e.file!r}: manifest entries must name plain files of the folder")
                if e.sensor_id not in kinds:
                    raise BadInputError(f"{e.file}: sensor {e.sensor_id!r} is not a sensor of the rig")
                _check_kind(e.file, e.sensor_id, kinds)
                if not p.is_file():
                    raise BadInputError(f"{e.file}: listed in the manifest but not a file of the folder")
            except BadInputError as exc:
                problems.append(exc.message)
                continue
            _add(frames, problems, FrameFile(p, e.sensor_id, e.frame_index, e.stamp_ns, e.sha256))
        return frames, problems

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frame_indices(self) -> list[int]:
        return list(self._indices)

    def load(self, position: int) -> Frame:
        """Decode the ``position``-th frame (0-based, in frame-index order)."""
        files = self._frames[position]
        images: dict[str, CameraImage] = {}
        clouds: dict[str, LidarSweep] = {}
        dropped: dict[str, int] = {}
        for sid, ff in files.items():
            if ff.path.suffix.lower() in IMAGE_EXTENSIONS:
                reduce = self.image_reduce.get(sid, 1)
                if self.defer_images:
                    images[sid] = _deferred_picture(ff, self.limits, reduce)
                else:
                    images[sid] = CameraImage(_picture(ff, self.limits, reduce), ff.stamp_ns)
            else:
                data = _checked_bytes(ff, self.limits)
                dc = decode_cloud_bytes(data, str(ff.path), self.point_fields, self.on_nonfinite, self.limits)
                clouds[sid] = LidarSweep(dc.points, ff.stamp_ns)
                dropped[sid] = dc.n_nonfinite
        stamps = [files[s].stamp_ns for s in clouds] or [files[s].stamp_ns for s in images]
        frame = Frame(
            timestamp_ns=stamps[0] if stamps else 0,
            images=images,
            clouds=clouds,
            gt_rig=None,
            index=self._indices[position],
            meta={"files": {sid: ff.path.name for sid, ff in files.items()}, "nonfinite_dropped": dropped},
        )
        frame.check_against(self._check_rig())
        return frame

    def _check_rig(self) -> Rig:
        """The rig the decoded frames match: the rig at the decode reductions (cached per reductions)."""
        key = tuple(sorted(self.image_reduce.items()))
        if getattr(self, "_checked", (None, None))[0] != key:
            from calibbev.data.image_scale import working_rig

            self._checked = (key, working_rig(self.rig, self.image_reduce))
        return self._checked[1]

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self._frames)):
            yield self.load(i)


def _checked_bytes(ff: FrameFile, limits: DecodeLimits) -> bytes:
    """The file's bytes, checked against its manifest's SHA-256 when it has one."""
    data = _read_bytes(ff.path, limits)
    if ff.sha256 is not None and hashlib.sha256(data).hexdigest() != ff.sha256:
        raise CorruptFileError(f"{ff.path}: its SHA-256 is not the manifest's: the file changed after it was stored")
    return data


def _picture(ff: FrameFile, limits: DecodeLimits, reduce: int) -> np.ndarray:
    return decode_image_bytes(_checked_bytes(ff, limits), str(ff.path), limits, reduce)


def _deferred_picture(ff: FrameFile, limits: DecodeLimits, reduce: int) -> CameraImage:
    """The picture of ``ff`` decoded on first use; its size comes from its header now (so a file that is no image,
    or one over the limits, is refused as the frame is read), its bytes are read, hashed and decoded then."""
    from calibbev.data.image_scale import reduced_size

    if not ff.path.is_file():
        raise NotFoundError(f"file not found: {ff.path}")
    if (size := ff.path.stat().st_size) > limits.max_bytes:
        raise LimitExceededError(f"{ff.path}: {size} bytes, the limit is {limits.max_bytes}")
    w, h = read_image_size(ff.path)
    _check_image_limits(w, h, str(ff.path), limits)
    return CameraImage.deferred(functools.partial(_picture, ff, limits, reduce), ff.stamp_ns,
                                *reduced_size(w, h, reduce))


def write_frame_folder(root: str | Path, frames: Iterator[Frame] | list[Frame]) -> Path:
    """Write ``frames`` as a frame folder that :class:`FolderFrameSource` reads back: images as PNG (lossless) and
    clouds as float32 ``.bin`` (x, y, z, intensity) under generated names, listed with their sensor ids, frame
    indices, stamps and SHA-256 in ``manifest.json`` (any sensor id works, ``/`` included). ``root`` must not exist
    or be empty; returns it."""
    out = Path(root)
    if out.exists() and any(out.iterdir()):
        raise BadInputError(f"{out} is not empty: a frame folder is written into a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    entries: list[FrameManifestEntry] = []
    for f in frames:
        items: list[tuple[str, int, str, bytes]] = []
        for cid, img in f.images.items():
            ok, png = cv2.imencode(".png", np.ascontiguousarray(img.image[:, :, ::-1]))
            if not ok:
                raise BadInputError(f"frame {f.index}: camera {cid!r} image could not be encoded as PNG")
            items.append((cid, img.stamp_ns, ".png", png.tobytes()))
        for lid, sweep in f.clouds.items():
            items.append((lid, sweep.stamp_ns, ".bin", sweep.points.astype("<f4").tobytes()))
        for sid, stamp, ext, data in items:
            name = f"{len(entries):06d}{ext}"
            (out / name).write_bytes(data)
            entries.append(FrameManifestEntry(file=name, sensor_id=sid, frame_index=f.index, stamp_ns=stamp,
                                              sha256=hashlib.sha256(data).hexdigest(), bytes=len(data)))
    (out / MANIFEST_NAME).write_text(FrameManifest(point_fields=4, files=entries).model_dump_json(indent=1))
    return out
