"""Image / point-cloud file decoding (good and broken files of every format) and the frame-folder reader."""

from __future__ import annotations

import io
import struct

import cv2
import numpy as np
import pytest

from calibbev.data.files import (
    DecodeLimits,
    FolderFrameSource,
    decode_cloud_bytes,
    decode_image_bytes,
    image_size_from_bytes,
    lzf_decompress,
    parse_frame_file_name,
    read_cloud,
)
from calibbev.data.frame import FrameSource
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

RNG = np.random.default_rng(0)


def _rgb(h: int = 48, w: int = 64) -> np.ndarray:
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _encode(rgb: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb)
    assert ok
    return buf.tobytes()


# -- images --------------------------------------------------------------------------------------------------------


def test_png_decodes_to_the_same_rgb_pixels():
    rgb = _rgb()
    out = decode_image_bytes(_encode(rgb), "a.png")
    assert out.dtype == np.uint8 and out.shape == (48, 64, 3)
    np.testing.assert_array_equal(out, rgb)  # RGB, not BGR
    assert image_size_from_bytes(_encode(rgb), "a.png") == (64, 48)


def test_jpeg_decodes_and_grey_and_16bit_pngs_become_rgb8():
    rgb = np.zeros((40, 80, 3), np.uint8)
    rgb[..., 0] = 220  # pure red survives JPEG well
    data = _encode(rgb, ".jpg")
    out = decode_image_bytes(data, "a.JPEG")
    assert out.shape == (40, 80, 3) and out[..., 0].mean() > 200 and out[..., 2].mean() < 30
    assert image_size_from_bytes(data, "b.jpg") == (80, 40)
    grey = RNG.integers(0, 256, (20, 30), dtype=np.uint8)
    out = decode_image_bytes(_encode(grey), "g.png")
    assert out.shape == (20, 30, 3) and all(np.array_equal(out[..., c], grey) for c in range(3))
    deep = (RNG.integers(0, 256, (10, 12, 3)) * 257).astype(np.uint16)
    out = decode_image_bytes(_encode(deep), "d.png")
    assert out.dtype == np.uint8 and out.shape == (10, 12, 3)
    np.testing.assert_array_equal(out, (deep // 257).astype(np.uint8))


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1,
                                                                                   orientation, 0)
    tiff += struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def test_exif_orientation_is_ignored():
    rgb = np.zeros((40, 80, 3), np.uint8)
    data = _with_exif_orientation(_encode(rgb, ".jpg"), 6)  # "rotate 90°": a viewer would show 40 wide
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (80, 40)  # OpenCV would rotate
    assert decode_image_bytes(data, "r.jpg").shape[:2] == (40, 80)  # the sensor's pixel grid


def test_broken_images():
    png = _encode(_rgb())
    jpg = _encode(_rgb(), ".jpg")
    with pytest.raises(CorruptFileError, match="empty"):
        decode_image_bytes(b"", "e.png")
    with pytest.raises(CorruptFileError, match="not a PNG or JPEG"):
        decode_image_bytes(b"GIF89a" + bytes(100), "x.png")
    with pytest.raises(CorruptFileError, match="not a PNG or JPEG"):
        decode_image_bytes(RNG.bytes(5000), "noise.jpg")
    with pytest.raises(CorruptFileError, match="content is PNG"):
        decode_image_bytes(png, "mislabelled.jpg")
    with pytest.raises(UnsupportedFormatError, match=r"\.bmp"):
        decode_image_bytes(png, "a.bmp")
    with pytest.raises(CorruptFileError, match="truncated"):
        decode_image_bytes(png[: len(png) // 2], "t.png")
    with pytest.raises(CorruptFileError, match="truncated"):
        decode_image_bytes(jpg[: len(jpg) // 2], "t.jpg")
    with pytest.raises(CorruptFileError):
        decode_image_bytes(png[:20], "short.png")  # cut inside the IHDR chunk
    bad = bytearray(png)
    idat = bad.find(b"IDAT")
    bad[idat + 10 : idat + 40] = bytes(30)  # corrupt the compressed pixels (CRC mismatch)
    with pytest.raises(CorruptFileError, match="does not decode"):
        decode_image_bytes(bytes(bad), "crc.png")
    with pytest.raises(CorruptFileError, match="start-of-frame"):
        decode_image_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(5) + b"\xff\xd9", "nosof.jpg")


def test_oversize_images_are_refused_before_decoding():
    png = bytearray(_encode(_rgb(8, 8)))
    png[16:24] = struct.pack(">II", 100_000, 100_000)  # a header that claims 10 gigapixels
    with pytest.raises(LimitExceededError, match="100000x100000"):
        decode_image_bytes(bytes(png), "bomb.png")
    data = _encode(_rgb(300, 200))
    with pytest.raises(LimitExceededError, match="200x300"):
        decode_image_bytes(data, "big.png", DecodeLimits(max_image_side=256))
    with pytest.raises(LimitExceededError, match="pixels"):
        decode_image_bytes(data, "big.png", DecodeLimits(max_image_pixels=50_000))
    with pytest.raises(LimitExceededError, match="bytes"):
        decode_image_bytes(data, "big.png", DecodeLimits(max_bytes=1000))


# -- .bin and .npy clouds ------------------------------------------------------------------------------------------


def _pts(n: int, fields: int = 4) -> np.ndarray:
    return RNG.normal(size=(n, fields)).astype(np.float32)


def test_bin_clouds():
    p4 = _pts(100)
    dc = decode_cloud_bytes(p4.tobytes(), "a.bin")
    np.testing.assert_array_equal(dc.points, p4)
    assert dc.fmt == "bin" and dc.n_nonfinite == 0
    p5 = _pts(100, 5)
    np.testing.assert_array_equal(decode_cloud_bytes(p5.tobytes(), "n.pcd.bin", point_fields=5).points, p5[:, :4])
    assert decode_cloud_bytes(b"", "empty.bin").points.shape == (0, 4)
    with pytest.raises(CorruptFileError, match="not a multiple of 16"):
        decode_cloud_bytes(p4.tobytes()[:-4], "t.bin")
    with pytest.raises(CorruptFileError, match="multiple of 20"):
        decode_cloud_bytes(p4.tobytes()[:16 * 3], "x.bin", point_fields=5)  # 48 bytes: 3 KITTI points, not nuScenes
    with pytest.raises(BadInputError, match="point_fields"):
        decode_cloud_bytes(p4.tobytes(), "a.bin", point_fields=3)
    with pytest.raises(LimitExceededError, match="100 points"):
        decode_cloud_bytes(p4.tobytes(), "a.bin", limits=DecodeLimits(max_points=99))
    with pytest.raises(UnsupportedFormatError, match=r"\.ply"):
        decode_cloud_bytes(p4.tobytes(), "a.ply")


def test_non_finite_points():
    p = _pts(50)
    p[[2, 7], 1] = np.nan
    p[9, 3] = -np.inf
    with pytest.raises(BadInputError, match="3 of 50 points"):
        decode_cloud_bytes(p.tobytes(), "nan.bin")
    dc = decode_cloud_bytes(p.tobytes(), "nan.bin", on_nonfinite="drop")
    assert dc.n_nonfinite == 3
    np.testing.assert_array_equal(dc.points, np.delete(p, [2, 7, 9], axis=0))
    with pytest.raises(BadInputError, match="on_nonfinite"):
        decode_cloud_bytes(p.tobytes(), "nan.bin", on_nonfinite="ignore")


def _npy(arr: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, **kw)
    return buf.getvalue()


def test_npy_clouds():
    xyz = RNG.normal(size=(30, 3))
    dc = decode_cloud_bytes(_npy(xyz), "a.npy")
    np.testing.assert_array_equal(dc.points[:, :3], xyz.astype(np.float32))
    np.testing.assert_array_equal(dc.points[:, 3], 0)
    p6 = _pts(30, 6)
    np.testing.assert_array_equal(decode_cloud_bytes(_npy(p6), "b.npy").points, p6[:, :4])
    fortran = np.asfortranarray(_pts(30))
    np.testing.assert_array_equal(decode_cloud_bytes(_npy(fortran), "f.npy").points, fortran)


def test_broken_npy():
    with pytest.raises(UnsupportedFormatError, match="refused"):
        decode_cloud_bytes(_npy(np.array([{"a": 1}, None], dtype=object), allow_pickle=True), "pickle.npy")
    structured = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    with pytest.raises(UnsupportedFormatError):
        decode_cloud_bytes(_npy(structured), "s.npy")
    with pytest.raises(UnsupportedFormatError, match="int64"):
        decode_cloud_bytes(_npy(np.zeros((5, 4), np.int64)), "i.npy")
    with pytest.raises(ShapeError, match=r"\(20,\)"):
        decode_cloud_bytes(_npy(np.zeros(20, np.float32)), "flat.npy")
    with pytest.raises(ShapeError):
        decode_cloud_bytes(_npy(np.zeros((5, 2), np.float32)), "two.npy")
    good = _npy(_pts(30))
    with pytest.raises(CorruptFileError, match="holds"):
        decode_cloud_bytes(good[:-10], "trunc.npy")
    with pytest.raises(CorruptFileError, match=r"not a valid \.npy"):
        decode_cloud_bytes(b"NUMPY" + good[6:], "magic.npy")
    lying = good.replace(b"(30, 4)", b"(90, 4)")
    with pytest.raises(CorruptFileError, match="header says"):
        decode_cloud_bytes(lying, "lie.npy")
    with pytest.raises(CorruptFileError, match="empty"):
        decode_cloud_bytes(b"", "e.npy")


# -- PCD -----------------------------------------------------------------------------------------------------------


def lzf_compress(data: bytes) -> bytes:
    """A small greedy LZF compressor (liblzf's format), written independently of the decoder under test."""
    out = bytearray()
    lit = bytearray()
    table: dict[bytes, int] = {}
    i, n = 0, len(data)

    def flush():
        for k in range(0, len(lit), 32):
            chunk = lit[k : k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    while i < n:
        key = data[i : i + 3]
        ref = table.get(key) if len(key) == 3 else None
        table[key] = i
        if ref is not None and i - ref - 1 < 8192:
            length = 3
            while i + length < n and length < 264 and data[ref + length] == data[i + length]:
                length += 1
            flush()
            off = i - ref - 1
            L = length - 2
            if L < 7:
                out.append((L << 5) | (off >> 8))
            else:
                out.append((7 << 5) | (off >> 8))
                out.append(L - 7)
            out.append(off & 0xFF)
            i += length
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def test_lzf_decompression():
    # Hand-made stream: literal 'a', then a back reference of length 9 at distance 1 (an overlapping copy).
    assert lzf_decompress(bytes([0, ord("a"), 0xE0, 0, 0]), 10) == b"a" * 10
    for data in (RNG.bytes(3000), b"abcabcabc" * 500, bytes(20000), RNG.integers(0, 4, 10000, np.uint8).tobytes()):
        comp = lzf_compress(data)
        assert lzf_decompress(comp, len(data)) == data
    with pytest.raises(CorruptFileError, match="before the start"):
        lzf_decompress(bytes([0x20, 0x05]), 10)
    with pytest.raises(CorruptFileError, match="past the end"):
        lzf_decompress(bytes([10, 1, 2]), 11)
    with pytest.raises(CorruptFileError, match="announced"):
        lzf_decompress(lzf_compress(b"x" * 100), 50)
    with pytest.raises(CorruptFileError, match="announced"):
        lzf_decompress(lzf_compress(b"x" * 100), 150)


FIELDS = [("x", "F", 4), ("y", "F", 4), ("z", "F", 4), ("intensity", "U", 1), ("_", "U", 1), ("t", "F", 8)]
_NP = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1"}


def _pcd(n: int, mode: str, fields=FIELDS, width=None, height=1, points=None, values=None, comments=True) -> tuple:
    """A PCD file with fields ``fields`` (name, TYPE, SIZE), ``n`` points; returns (bytes, expected xyzi)."""
    dt = np.dtype([(f if f != "_" else "pad", "<" + _NP[(t, s)]) for f, t, s in fields])
    rec = np.zeros(n, dtype=dt) if values is None else values
    if values is None:
        for f, t, _ in fields:
            name = f if f != "_" else "pad"
            rec[name] = RNG.integers(0, 255, n) if t == "U" else RNG.normal(size=n) * 20
    width = n if width is None else width
    head = "# .PCD v0.7 - Point Cloud Data file format\n" if comments else ""
    head += ("VERSION 0.7\nFIELDS " + " ".join(f for f, _, _ in fields) + "\nSIZE " + " ".join(str(s) for *_, s in
             fields) + "\nTYPE " + " ".join(t for _, t, _ in fields) + "\nCOUNT " + " ".join("1" for _ in fields)
             + f"\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n if points is None else points}"
             f"\nDATA {mode}\n")
    if mode == "ascii":
        body = "".join(" ".join(repr(float(r[k])) if dt[k].kind == "f" else str(int(r[k])) for k in dt.names) + "\n"
                       for r in rec).encode()
    elif mode == "binary":
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k in dt.names)
        comp = lzf_compress(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    names = dt.names
    if not {"x", "y", "z"} <= set(names):
        return head.encode() + body, None
    inten = rec["intensity"].astype(np.float64) if "intensity" in names else np.zeros(n)
    expected = np.stack([rec["x"], rec["y"], rec["z"], inten], 1).astype(np.float32)
    return head.encode() + body, expected


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_modes(mode):
    data, expected = _pcd(500, mode)
    dc = decode_cloud_bytes(data, "c.pcd")
    assert dc.fmt == f"pcd-{mode}"
    np.testing.assert_array_equal(dc.points, expected)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_empty_pcd(mode):
    assert decode_cloud_bytes(_pcd(0, mode)[0], "empty.pcd").points.shape == (0, 4)


def test_pcd_field_variants():
    fields = [("i", "F", 4), ("z", "F", 8), ("x", "F", 8), ("y", "F", 8)]  # any order, F8, intensity named "i"
    data, _ = _pcd(40, "binary", fields)
    dc = decode_cloud_bytes(data, "v.pcd")
    rec = np.frombuffer(data[data.index(b"DATA binary\n") + 12 :], dtype=[("i", "<f4"), ("z", "<f8"), ("x", "<f8"),
                                                                          ("y", "<f8")])
    np.testing.assert_array_equal(dc.points, np.stack([rec["x"], rec["y"], rec["z"], rec["i"]], 1).astype(np.float32))
    data, expected = _pcd(40, "ascii", [("x", "F", 4), ("y", "F", 4), ("z", "F", 4)], comments=False)
    dc = decode_cloud_bytes(data.replace(b"COUNT 1 1 1\n", b""), "nocount.pcd")  # COUNT is optional
    np.testing.assert_array_equal(dc.points, expected)
    assert (dc.points[:, 3] == 0).all()


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_with_a_multi_count_field(mode):
    n = 30
    rec = np.zeros(n, dtype=[("normal", "<f4", (3,)), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u2")])
    for k in ("normal", "x", "y", "z"):
        rec[k] = RNG.normal(size=rec[k].shape)
    rec["intensity"] = RNG.integers(0, 60000, n)
    head = (f"FIELDS normal x y z intensity\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 3 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"POINTS {n}\nDATA {mode}\n").encode()
    if mode == "ascii":
        body = "".join(" ".join(repr(float(v)) for v in [*r["normal"], r["x"], r["y"], r["z"]])
                       + f" {int(r['intensity'])}\n" for r in rec).encode()
    elif mode == "binary":
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k in rec.dtype.names)
        comp = lzf_compress(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    dc = decode_cloud_bytes(head + body, "normals.pcd")
    np.testing.assert_array_equal(dc.points, np.stack([rec["x"], rec["y"], rec["z"], rec["intensity"]], 1)
                                  .astype(np.float32))


def test_organised_pcd_with_nan_points():
    dt = np.dtype([(f if f != "_" else "pad", "<" + _NP[(t, s)]) for f, t, s in FIELDS])
    vals = np.zeros(24, dt)
    for k in ("x", "y", "z"):
        vals[k] = RNG.normal(size=24)
    vals["x"][[0, 5]] = np.nan  # an organised 6x4 cloud with two invalid returns
    data, expected = _pcd(24, "binary_compressed", width=6, height=4, values=vals)
    with pytest.raises(BadInputError, match="2 of 24"):
        decode_cloud_bytes(data, "org.pcd")
    dc = decode_cloud_bytes(data, "org.pcd", on_nonfinite="drop")
    assert dc.n_nonfinite == 2
    np.testing.assert_array_equal(dc.points, np.delete(expected, [0, 5], axis=0))


def test_broken_pcds():
    data, _ = _pcd(100, "binary")
    with pytest.raises(CorruptFileError, match="holds"):
        decode_cloud_bytes(data[:-7], "trunc.pcd")
    with pytest.raises(CorruptFileError, match="holds"):
        decode_cloud_bytes(data + b"\x00" * 22, "extra.pcd")
    with pytest.raises(CorruptFileError, match="WIDTH x HEIGHT"):
        decode_cloud_bytes(_pcd(100, "binary", points=120)[0], "lie.pcd")
    lying = _pcd(100, "binary", width=120, points=120)[0]
    with pytest.raises(CorruptFileError, match="120 points"):
        decode_cloud_bytes(lying, "lie2.pcd")  # header self-consistent, data too short
    with pytest.raises(CorruptFileError, match="different lengths"):
        decode_cloud_bytes(data.replace(b"SIZE 4 4 4 1 1 8", b"SIZE 4 4 4 1 1"), "fields.pcd")
    with pytest.raises(CorruptFileError, match="not a PCD"):
        decode_cloud_bytes(b"ply\nformat binary_little_endian 1.0\n" + bytes(100), "magic.pcd")
    with pytest.raises(CorruptFileError):
        decode_cloud_bytes(RNG.bytes(2000), "noise.pcd")
    with pytest.raises(UnsupportedFormatError, match="binary_scrambled"):
        decode_cloud_bytes(data.replace(b"DATA binary", b"DATA binary_scrambled"), "mode.pcd")
    with pytest.raises(CorruptFileError, match="'z'"):
        decode_cloud_bytes(_pcd(10, "binary", [("x", "F", 4), ("y", "F", 4), ("w", "F", 4)])[0], "noz.pcd")
    with pytest.raises(UnsupportedFormatError, match="TYPE F SIZE 2"):
        decode_cloud_bytes(data.replace(b"SIZE 4 4 4", b"SIZE 4 4 2"), "half.pcd")
    with pytest.raises(CorruptFileError, match="no DATA"):
        decode_cloud_bytes(data[: data.index(b"DATA")], "nodata.pcd")
    with pytest.raises(CorruptFileError, match="integers"):
        decode_cloud_bytes(data.replace(b"WIDTH 100", b"WIDTH many"), "w.pcd")
    asc, _ = _pcd(20, "ascii")
    with pytest.raises(CorruptFileError, match="lines"):
        decode_cloud_bytes(asc.rsplit(b"\n", 2)[0] + b"\n", "asc.pcd")
    split = asc.index(b"DATA ascii\n") + 11
    with pytest.raises(CorruptFileError, match="values"):
        decode_cloud_bytes(asc[:split] + asc[split:].replace(b"\n", b" 7\n", 1), "asc2.pcd")  # one extra value
    with pytest.raises(CorruptFileError, match="non-numeric"):
        decode_cloud_bytes(asc[:-3] + b"zz\n", "asc3.pcd")
    comp, _ = _pcd(100, "binary_compressed")
    with pytest.raises(CorruptFileError, match="truncated"):
        decode_cloud_bytes(comp[:-30], "ctrunc.pcd")
    head = comp.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    c_size, r_size = struct.unpack("<II", comp[head : head + 8])
    with pytest.raises(CorruptFileError, match="announces"):
        decode_cloud_bytes(comp[:head] + struct.pack("<II", c_size, r_size + 4) + comp[head + 8 :], "csize.pcd")
    garbled = bytearray(comp)
    garbled[head + 8] = 0xFF  # first token becomes a back reference into nothing
    with pytest.raises(CorruptFileError, match="LZF"):
        decode_cloud_bytes(bytes(garbled), "lzf.pcd")
    with pytest.raises(LimitExceededError):
        decode_cloud_bytes(data, "big.pcd", limits=DecodeLimits(max_points=50))


def test_read_cloud_from_path(tmp_path):
    p = tmp_path / "c.pcd"
    data, expected = _pcd(10, "binary")
    p.write_bytes(data)
    np.testing.assert_array_equal(read_cloud(p).points, expected)
    with pytest.raises(NotFoundError):
        read_cloud(tmp_path / "missing.bin")
    with pytest.raises(LimitExceededError):
        read_cloud(p, limits=DecodeLimits(max_bytes=100))


# -- frame folders -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return Rig.load(rigs_dir / "synthetic_surround6.json")


def test_parse_frame_file_names():
    ids = ["cam", "cam__2", "lidar_top"]
    assert parse_frame_file_name("cam__000005.png", ids) == ("cam", 5, 0)
    assert parse_frame_file_name("cam__2__000005.png", ids) == ("cam__2", 5, 0)  # longest sensor id wins
    assert parse_frame_file_name("cam__2__7__123456789.jpg", ids) == ("cam__2", 7, 123456789)
    assert parse_frame_file_name("lidar_top__3.pcd.bin", ids) == ("lidar_top", 3, 0)
    for bad in ("cam_000005.png", "radar__1.bin", "cam__x.png", "cam__1__2__3.png"):
        with pytest.raises(BadInputError):
            parse_frame_file_name(bad, ids)
    with pytest.raises(UnsupportedFormatError):
        parse_frame_file_name("cam__1.tiff", ids)


def test_folder_frame_source(tmp_path, rig):
    imgs = {k: _rgb(320, 640) for k in range(3)}
    (tmp_path / "cam_front__000000.png").write_bytes(_encode(imgs[0]))
    (tmp_path / "cam_back__0.png").write_bytes(_encode(imgs[1]))
    p0 = _pts(200)
    (tmp_path / "lidar_top__000000.bin").write_bytes(p0.tobytes())
    (tmp_path / "cam_front__000001__1700000000000000100.png").write_bytes(_encode(imgs[2]))
    pcd, p1 = _pcd(300, "binary")
    (tmp_path / "lidar_top__000001__1700000000000000000.pcd").write_bytes(pcd)
    p2 = RNG.normal(size=(50, 3))
    (tmp_path / "lidar_top__12.npy").write_bytes(_npy(p2))
    (tmp_path / "rig.json").write_text(rig.to_json())  # ignored
    (tmp_path / ".DS_Store").write_bytes(b"\x00")  # ignored
    src = FolderFrameSource(tmp_path, rig)
    assert isinstance(src, FrameSource) and len(src) == 3 and src.frame_indices == [0, 1, 12]
    f0, f1, f2 = list(src)
    np.testing.assert_array_equal(f0.images["cam_front"].image, imgs[0])
    np.testing.assert_array_equal(f0.images["cam_back"].image, imgs[1])
    np.testing.assert_array_equal(f0.clouds["lidar_top"].points, p0)
    assert f0.timestamp_ns == 0 and f0.index == 0
    assert f0.meta["files"] == {"cam_back": "cam_back__0.png", "cam_front": "cam_front__000000.png",
                                "lidar_top": "lidar_top__000000.bin"}
    assert f1.timestamp_ns == 1_700_000_000_000_000_000 and f1.images["cam_front"].stamp_ns == 1_700_000_000_000_000_100
    np.testing.assert_array_equal(f1.clouds["lidar_top"].points, p1)
    assert f2.images == {} and f2.index == 12
    np.testing.assert_array_equal(f2.clouds["lidar_top"].points[:, :3], p2.astype(np.float32))


def test_folder_naming_problems_are_all_reported(tmp_path, rig):
    (tmp_path / "cam_front__1.png").write_bytes(_encode(_rgb(320, 640)))
    (tmp_path / "cam_front__000001.jpg").write_bytes(_encode(_rgb(320, 640), ".jpg"))  # duplicate of frame 1
    (tmp_path / "radar__1.bin").write_bytes(_pts(3).tobytes())  # not a sensor of the rig
    (tmp_path / "lidar_top__1.png").write_bytes(b"")  # an image for a LiDAR
    (tmp_path / "cam_back__1.bin").write_bytes(b"")  # a cloud for a camera
    (tmp_path / "notes.docx").write_bytes(b"")
    with pytest.raises(BadInputError) as exc:
        FolderFrameSource(tmp_path, rig)
    msg = exc.value.message
    assert "5 file(s)" in msg
    for name in ("cam_front__000001.jpg", "radar__1.bin", "lidar_top__1.png", "cam_back__1.bin", "notes.docx"):
        assert name in msg
    assert len(exc.value.detail["problems"]) == 5


def test_folder_errors(tmp_path, rig):
    with pytest.raises(NotFoundError):
        FolderFrameSource(tmp_path / "nope", rig)
    with pytest.raises(InsufficientDataError, match="no frame files"):
        FolderFrameSource(tmp_path, rig)
    (tmp_path / "cam_front__0.png").write_bytes(_encode(_rgb(300, 640)))  # the rig says 640x320
    with pytest.raises(BadInputError, match="640x300"):
        list(FolderFrameSource(tmp_path, rig))
    (tmp_path / "cam_front__0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(CorruptFileError, match=r"cam_front__0\.png"):
        list(FolderFrameSource(tmp_path, rig))
    (tmp_path / "cam_front__0.png").unlink()
    p = _pts(10)
    p[3, 0] = np.nan
    (tmp_path / "lidar_top__0.bin").write_bytes(p.tobytes())
    with pytest.raises(BadInputError, match="NaN"):
        list(FolderFrameSource(tmp_path, rig))
    f = next(iter(FolderFrameSource(tmp_path, rig, on_nonfinite="drop")))
    assert len(f.clouds["lidar_top"]) == 9 and f.meta["nonfinite_dropped"] == {"lidar_top": 1}
    (tmp_path / "lidar_top__0.bin").write_bytes(_pts(10, 5).tobytes())
    assert len(next(iter(FolderFrameSource(tmp_path, rig, point_fields=5))).clouds["lidar_top"]) == 10
    with pytest.raises(CorruptFileError, match="multiple of 16"):
        list(FolderFrameSource(tmp_path, rig))
    (tmp_path / "lidar_top__1.bin").write_bytes(b"")
    with pytest.raises(LimitExceededError, match="frames"):
        FolderFrameSource(tmp_path, rig, max_frames=1)
