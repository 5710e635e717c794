"""Working resolution: reductions, exact intrinsics (checked against image content: a ramp whose value is the
full-resolution column), reduced JPEG decoding, and the readers and the engine seam at the reduced size."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibbev.data.frame import CameraImage, Frame
from calibbev.data.image_scale import (
    decode_reduced,
    reduce_image,
    reduced_size,
    reduction_for,
    reductions_for,
    scaled_intrinsics,
    working_rig,
)
from calibbev.errors import BadInputError
from tests.calibbev.data.mcap_testlib import make_frames, small_rig


def test_reduction_is_the_smallest_power_of_two_that_fits():
    assert reduction_for(640, 1280) == 1 and reduction_for(1280, 1280) == 1
    assert reduction_for(1920, 1280) == 2 and reduction_for(1936, 1280) == 2
    assert reduction_for(4096, 1280) == 4 and reduction_for(100_000, 1280) == 8  # at most 8
    assert reduction_for(1920, None) == 1
    assert reduced_size(101, 75, 2) == (51, 38) and reduced_size(1920, 1080, 4) == (480, 270)


def _ramp(h: int, w: int, axis: int) -> np.ndarray:
    """An image whose value is its column (axis 1) or row (axis 0) index."""
    v = np.arange(w if axis == 1 else h, dtype=np.uint8)
    img = np.broadcast_to(v[None, :] if axis == 1 else v[:, None], (h, w))
    return np.repeat(img[:, :, None], 3, axis=2).copy()


@pytest.mark.parametrize("r", [2, 4, 8])
def test_scaled_intrinsics_match_the_reduced_pixels(rig_small, r):
    """The reduced camera projects a point to the reduced pixel whose content is the full-resolution pixel the full
    camera projects it to (ramp images: value = full-resolution column / row)."""
    intr = rig_small.cameras[0].intrinsics.model_copy(update={"width": 256, "height": 200, "cx": 127.3, "cy": 99.6,
                                                             "fx": 180.0, "fy": 181.0})
    small = scaled_intrinsics(intr, r)
    assert (small.width, small.height) == reduced_size(256, 200, r)
    cols, rows = reduce_image(_ramp(200, 256, 1), r), reduce_image(_ramp(200, 256, 0), r)
    rng = np.random.default_rng(r)
    for _ in range(50):
        x, y, z = rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), rng.uniform(1.0, 5.0)
        u, v = intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy
        us, vs = small.fx * x / z + small.cx, small.fy * y / z + small.cy
        assert us == pytest.approx((u - (r - 1) / 2) / r) and vs == pytest.approx((v - (r - 1) / 2) / r)
        iu, iv = round(us), round(vs)
        if 0 <= iu < small.width and 0 <= iv < small.height and u < 255 - r and v < 199 - r:
            # the reduced pixel's centre is the full-resolution coordinate r*iu + (r-1)/2 (uint8 rounding: 0.5)
            assert abs(float(cols[iv, iu, 0]) - (r * iu + (r - 1) / 2)) <= 0.5
            assert abs(float(rows[iv, iu, 0]) - (r * iv + (r - 1) / 2)) <= 0.5
            assert abs(us - iu) <= 0.5  # and the projection lands in that pixel


def test_reduce_image_handles_sizes_that_are_not_multiples():
    img = _ramp(75, 101, 1)
    out = reduce_image(img, 2)
    assert out.shape == (38, 51, 3)
    assert out[0, 49, 0] in (98, 99)  # a full block: the mean of 98 and 99, rounded either way
    assert out[0, 50, 0] == 100  # the last column averages the pixel it has (edge replicated)
    with pytest.raises(BadInputError, match="1, 2, 4 or 8"):
        reduce_image(img, 3)


@pytest.mark.parametrize("r", [2, 4])
def test_jpeg_decodes_reduced_with_the_same_geometry(r):
    img = _ramp(120, 250, 1)
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    out = decode_reduced(np.frombuffer(buf.tobytes(), np.uint8), r)
    assert out.shape[:2] == (math.ceil(120 / r), math.ceil(250 / r))
    want = r * np.arange(out.shape[1]) + (r - 1) / 2
    inner = slice(1, out.shape[1] - 2)
    assert np.abs(out[out.shape[0] // 2, inner, 1].astype(float) - want[inner]).max() <= 2.0
    ok, png = cv2.imencode(".png", img)
    out = decode_reduced(np.frombuffer(png.tobytes(), np.uint8), r)  # PNG: decoded, then block-averaged
    np.testing.assert_array_equal(out, reduce_image(img, r))
    assert decode_reduced(np.frombuffer(b"\xff\xd8garbage", np.uint8), r) is None


@pytest.fixture
def rig_small(rigs_dir):
    return small_rig(rigs_dir, width=101, height=75, n_cameras=3)


def test_working_rig_scales_cameras_only(rig_small):
    red = {c.id: 2 for c in rig_small.cameras}
    red[rig_small.cameras[1].id] = 1
    w = working_rig(rig_small, red)
    for c in rig_small.cameras:
        assert w.sensor(c.id).intrinsics == scaled_intrinsics(c.intrinsics, red[c.id])
        np.testing.assert_array_equal(w.base_T(c.id), rig_small.base_T(c.id))
    np.testing.assert_array_equal(w.base_T("lidar_top"), rig_small.base_T("lidar_top"))
    assert reductions_for(rig_small, 64) == {c.id: 2 for c in rig_small.cameras}


def test_mcap_and_folder_sources_decode_reduced(tmp_path, rig_small):
    from calibbev.data.files import write_frame_folder
    from calibbev.data.mcap_write import write_log
    from calibbev.engine.sources import FolderSource, McapSource, at_working_resolution, open_source

    frames = make_frames(rig_small, 3, seed=1)
    red = reductions_for(rig_small, 64)  # 101 px -> 51 px
    for spec in (McapSource(path=write_log(tmp_path / "j.mcap", rig_small, frames, image_format="jpeg",
                                           jpeg_quality=95)),
                 McapSource(path=write_log(tmp_path / "r.mcap", rig_small, frames)),  # raw images
                 FolderSource(path=write_frame_folder(tmp_path / "f", frames))):
        opened = open_source(spec, rig_small)
        rig, got = at_working_resolution(rig_small, opened, opened, 64)
        got = list(got)
        assert len(got) == 3
        for g, f in zip(got, frames, strict=True):
            g.check_against(rig)  # the frames fit the working rig
            for c, im in g.images.items():
                assert im.image.shape == (38, 51, 3)
                ref = reduce_image(f.images[c].image, red[c]).astype(float)
                tol = 40.0 if spec.kind == "mcap" and "j.mcap" in str(spec.path) else 1.0  # JPEG of noise
                assert np.abs(im.image.astype(float) - ref).mean() <= tol


def test_in_memory_frames_are_reduced(rig_small):
    from calibbev.engine.sources import at_working_resolution

    frames = make_frames(rig_small, 2, seed=2)
    rig, got = at_working_resolution(rig_small, frames, None, 64)
    got = list(got)
    for g, f in zip(got, frames, strict=True):
        g.check_against(rig)
        assert g.clouds is f.clouds and g.timestamp_ns == f.timestamp_ns
        for c in f.images:
            np.testing.assert_array_equal(g.images[c].image, reduce_image(f.images[c].image, 2))
    same_rig, same = at_working_resolution(rig_small, frames, None, None)
    assert same_rig is rig_small and same is frames


def test_broken_jpeg_at_reduction_is_a_decode_error(tmp_path, rig_small):
    from calibbev.data.files import decode_image_bytes
    from calibbev.errors import CorruptFileError

    _, buf = cv2.imencode(".jpg", np.zeros((75, 101, 3), np.uint8))
    data = buf.tobytes()
    broken = data[:200] + b"\x00" * 50 + data[-2:]  # a JPEG with its scan data gone
    with pytest.raises(CorruptFileError):
        decode_image_bytes(broken, "broken.jpg", reduce=2)
    with pytest.raises(BadInputError, match="1, 2, 4 or 8"):
        decode_image_bytes(data, "x.jpg", reduce=3)
    assert decode_image_bytes(data, "x.jpg", reduce=2).shape == (38, 51, 3)
    frame = Frame(0, {rig_small.cameras[0].id: CameraImage(np.zeros((75, 101, 3), np.uint8), 0)})
    with pytest.raises(BadInputError):  # a full-size frame does not fit the working rig
        frame.check_against(working_rig(rig_small, reductions_for(rig_small, 64)))
