"""Preprocessing: a 3D point must land on the same image content before and after crop/resize/undistort."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.preprocess import (
    CROP_PRESETS,
    CropSpec,
    crop_matrix,
    preprocess_frame,
    preprocess_image,
    sample_points,
    spec_for_size,
    undistort,
)
from calibbev.errors import BadInputError, InsufficientDataError, NotFoundError, ShapeError
from calibbev.rig import Intrinsics, Rig

# Original image size and intrinsics per preset (KITTI's and nuScenes' real cameras, the synthetic rig's).
CAMERAS = {
    "kitti": ((1242, 375), np.array([[721.54, 0.0, 609.56], [0.0, 721.54, 172.85], [0.0, 0.0, 1.0]])),
    "nuscenes": ((1600, 900), np.array([[1266.42, 0.0, 816.27], [0.0, 1266.42, 491.51], [0.0, 0.0, 1.0]])),
    "synthetic": ((640, 320), np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 160.0], [0.0, 0.0, 1.0]])),
}
SIGMA_OUT = 2.5  # blob size in output pixels


def _cam_T_x(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return g.make_se3(g.euler_zyx_to_matrix(rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-5, 5, 3))


def _render(size: tuple[int, int], uv: np.ndarray, colors: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blobs sampled at pixel centres (integer coordinates) — the convention under test."""
    w, h = size
    img = np.zeros((h, w, 3), dtype=np.float64)
    r = int(np.ceil(5 * sigma))
    for (u, v), c in zip(uv, colors, strict=True):
        u0, v0 = round(u), round(v)
        xs = np.arange(max(u0 - r, 0), min(u0 + r + 1, w))
        ys = np.arange(max(v0 - r, 0), min(v0 + r + 1, h))
        if not len(xs) or not len(ys):
            continue
        gx = np.exp(-((xs - u) ** 2) / (2 * sigma**2))
        gy = np.exp(-((ys - v) ** 2) / (2 * sigma**2))
        img[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1] += (gy[:, None] * gx[None, :])[..., None] * c
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _scene(size, K, sigma, seed, margin=None, cam_T_x=None, step=10.0):
    """3D points (frame x) whose projections form a jittered grid of well separated blobs in the image."""
    rng = np.random.default_rng(seed)
    w, h = size
    step = step * sigma
    margin = 6 * sigma if margin is None else margin  # whole blobs only (jitter ±σ, 5σ support)
    us = np.arange(margin, w - margin, step)
    vs = np.arange(margin, h - margin, step)
    uv = np.stack(np.meshgrid(us, vs), -1).reshape(-1, 2) + rng.uniform(-sigma, sigma, (len(us) * len(vs), 2))
    depth = rng.uniform(4.0, 60.0, len(uv))
    xyz_cam = (np.linalg.inv(K) @ np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T * depth[:, None]
    cam_T_x = _cam_T_x(seed) if cam_T_x is None else cam_T_x
    xyz_x = g.transform_points(g.se3_inverse(cam_T_x), xyz_cam)
    colors = rng.uniform(80, 255, (len(uv), 3))
    return xyz_x, cam_T_x, uv, colors


def _check_blobs(img: np.ndarray, K: np.ndarray, cam_T_x: np.ndarray, xyz_x: np.ndarray, colors: np.ndarray,
                 sigma: float, tol: float) -> int:
    """Every point that projects well inside ``img`` (through K, cam_T_x) sits on its blob: the blob's centroid is
    within ``tol`` pixels and its colour matches. Returns the number of points checked."""
    uv, _, front = g.project_points(K, cam_T_x, xyz_x)
    h, w = img.shape[:2]
    r = int(np.ceil(4 * sigma))
    f = img.astype(np.float64)
    checked = 0
    for (u, v), c, ok in zip(uv, colors, front, strict=True):
        if not ok or not (r <= u < w - 1 - r and r <= v < h - 1 - r):
            continue
        u0, v0 = round(u), round(v)
        win = f[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
        wt = win.sum(-1)
        assert wt.sum() > 0, f"no blob at {(u, v)}"
        yy, xx = np.mgrid[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
        cu, cv = (wt * xx).sum() / wt.sum(), (wt * yy).sum() / wt.sum()
        assert abs(cu - u) < tol and abs(cv - v) < tol, f"blob at ({cu:.3f}, {cv:.3f}), projection ({u:.3f}, {v:.3f})"
        mean_color = win.reshape(-1, 3).sum(0)
        cos = mean_color @ c / (np.linalg.norm(mean_color) * np.linalg.norm(c))
        assert cos > 0.999, f"blob colour {mean_color / wt.sum()} vs {c}"
        checked += 1
    return checked


@pytest.mark.parametrize("preset", list(CROP_PRESETS))
@pytest.mark.parametrize("mode,seed", [("center", None), ("random", 1), ("random", 7)])
def test_points_project_onto_the_same_content_after_preprocessing(preset, mode, seed):
    spec = CROP_PRESETS[preset]
    size, K = CAMERAS[preset]
    sigma_in = SIGMA_OUT / spec.scale
    xyz, cam_T_x, uv, colors = _scene(size, K, sigma_in, seed=3)
    img = _render(size, uv, colors, sigma_in)
    assert _check_blobs(img, K, cam_T_x, xyz, colors, sigma_in, tol=0.02) > 20  # the scene itself is right
    rng = None if seed is None else np.random.default_rng(seed)
    out, K_out, info = preprocess_image(img, K, spec, mode, rng)
    assert out.shape == (spec.out_h, spec.out_w, 3) and out.dtype == np.uint8
    n = _check_blobs(out, K_out, cam_T_x, xyz, colors, SIGMA_OUT, tol=0.06)
    # A half-pixel convention error would move every blob by (1 - s) / 2 >= 0.25 px: far outside the tolerance.
    assert n >= 15
    # Every point that projects inside the crop finds its blob there (none is lost; the crop window is the one K_out
    # describes, also near the borders where the centroid test above does not reach).
    uv_out, _, _ = g.project_points(K_out, cam_T_x, xyz)
    col, row = np.round(uv_out).astype(int).T
    inside = (col >= 0) & (col < spec.out_w) & (row >= 0) & (row < spec.out_h)
    assert inside.sum() >= n
    assert (out[row[inside], col[inside]].astype(int).sum(-1) > 100).all()
    assert not info.padded


def test_random_crops_are_seeded_and_cover_the_slack():
    size, K = CAMERAS["kitti"]
    img = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    spec = CROP_PRESETS["kitti"]
    a = preprocess_image(img, K, spec, "random", np.random.default_rng(5))
    b = preprocess_image(img, K, spec, "random", np.random.default_rng(5))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    offsets = {preprocess_image(img, K, spec, "random", np.random.default_rng(s))[2].x0 for s in range(60)}
    info = a[2]
    assert (info.scaled_w, info.scaled_h) == (621, 163)  # 1242 x 0.5, (375 - 50) x 0.5 rounded
    assert min(offsets) >= 0 and max(offsets) <= 621 - 512 and len(offsets) > 30
    center = preprocess_image(img, K, spec, "center")[2]
    assert (center.x0, center.y0) == ((621 - 512) // 2, (163 - 160) // 2)
    with pytest.raises(BadInputError, match="rng"):
        preprocess_image(img, K, spec, "random")


def test_intrinsics_update_matches_opencvs_inverse_pixel_map():
    """Independent formulation: OpenCV's documented destination -> source map, x_src = (x_dst + 0.5) / s - 0.5,
    applied to output pixels must give source pixels on the same camera rays (also with skew)."""
    size, K = CAMERAS["kitti"]
    K = K.copy()
    K[0, 1] = 1.5  # skew
    img = np.zeros((size[1], size[0], 3), np.uint8)
    for spec in (CROP_PRESETS["kitti"], CropSpec(top=13, scale=0.37, out_h=90, out_w=300),
                 CropSpec(top=0, scale=1.6, out_h=500, out_w=1800)):
        _, K_out, info = preprocess_image(img, K, spec, "random", np.random.default_rng(2))
        uv_dst = np.random.default_rng(0).uniform(-0.5, [spec.out_w - 0.5, spec.out_h - 0.5], (50, 2))
        u_src = (uv_dst[:, 0] + info.x0 + 0.5) / info.scale_x - 0.5
        v_src = (uv_dst[:, 1] + info.y0 + 0.5) / info.scale_y - 0.5 + spec.top
        ray_dst = (np.linalg.inv(K_out) @ np.c_[uv_dst, np.ones(50)].T).T
        ray_src = (np.linalg.inv(K) @ np.c_[u_src, v_src, np.ones(50)].T).T
        np.testing.assert_allclose(ray_dst, ray_src, atol=1e-12)
        np.testing.assert_allclose(K_out, crop_matrix(info) @ K, atol=1e-12)
        assert K_out[0, 0] == pytest.approx(K[0, 0] * info.scale_x)
        assert info.scale_x == info.scaled_w / size[0] and info.scale_y == info.scaled_h / (size[1] - spec.top)


def test_padding_when_the_resized_image_is_smaller_than_the_crop():
    size, K = CAMERAS["synthetic"]
    spec = CropSpec(top=0, scale=0.5, out_h=200, out_w=410)  # resized: 320 x 160
    sigma_in = SIGMA_OUT / spec.scale
    xyz, cam_T_x, uv, colors = _scene(size, K, sigma_in, seed=4)
    img = _render(size, uv, colors, sigma_in)
    for mode, rng in (("center", None), ("random", np.random.default_rng(3))):
        out, K_out, info = preprocess_image(img, K, spec, mode, rng)
        assert info.padded and sum(info.pad[::2]) == 90 and sum(info.pad[1::2]) == 40
        if mode == "center":
            assert info.pad == (45, 20, 45, 20)
        left, top, right, bottom = info.pad
        assert out[:top].max(initial=0) == 0 and out[200 - bottom :].max(initial=0) == 0
        assert out[:, :left].max(initial=0) == 0 and out[:, 410 - right :].max(initial=0) == 0
        assert _check_blobs(out, K_out, cam_T_x, xyz, colors, SIGMA_OUT, tol=0.06) >= 15


def test_spec_for_size():
    assert spec_for_size(1600, 900, (160, 320), top_fraction=1 / 9) == CROP_PRESETS["nuscenes"]
    rng = np.random.default_rng(0)
    for _ in range(40):
        w, h = int(rng.integers(200, 4000)), int(rng.integers(150, 3000))
        out = (int(rng.integers(64, 400)), int(rng.integers(64, 800)))
        spec = spec_for_size(w, h, out)
        assert spec.top == round(0.11 * h)
        img = np.zeros((h, w, 3), np.uint8)
        res, _, info = preprocess_image(img, np.eye(3), spec)
        assert res.shape[:2] == out and not info.padded  # the chosen scale always covers the output
        assert info.scaled_w == out[1] or info.scaled_h == out[0]  # ...and is the smallest that does
    with pytest.raises(BadInputError):
        spec_for_size(0, 10)


def test_bad_arguments():
    img = np.zeros((100, 200, 3), np.uint8)
    with pytest.raises(ShapeError):
        preprocess_image(img[..., 0], np.eye(3), "kitti")
    with pytest.raises(ShapeError):
        preprocess_image(img, np.eye(4), "kitti")
    with pytest.raises(BadInputError, match="preset"):
        preprocess_image(img, np.eye(3), "waymo")
    with pytest.raises(BadInputError, match="top rows"):
        preprocess_image(img, np.eye(3), CropSpec(top=100, scale=0.5, out_h=10, out_w=10))
    with pytest.raises(BadInputError):
        CropSpec(top=0, scale=0.0, out_h=10, out_w=10)


# -- undistortion --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model,D", [("plumb_bob", [-0.28, 0.09, 0.0008, -0.0011, -0.01]),
                                     ("equidistant", [0.06, -0.02, 0.004, -0.001])])
def test_undistort_moves_blobs_to_their_pinhole_projection(model, D):
    w, h = 800, 500
    intr = Intrinsics(width=w, height=h, fx=520.0, fy=515.0, cx=401.3, cy=248.7, distortion_model=model, D=D)
    K = intr.K
    sigma = 2.0
    xyz, cam_T_x, _, colors = _scene((w, h), K, sigma, seed=8, margin=60, cam_T_x=np.eye(4))
    pts = xyz.reshape(-1, 1, 3)
    if model == "equidistant":
        uv_dist, _ = cv2.fisheye.projectPoints(pts, np.zeros((3, 1)), np.zeros((3, 1)), K, np.array(D))
    else:
        uv_dist, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(D))
    uv_dist = uv_dist.reshape(-1, 2)
    assert np.abs(uv_dist - g.project_points(K, cam_T_x, xyz)[0]).max() > 5  # the distortion is not negligible
    img = _render((w, h), uv_dist, colors, sigma)
    und = undistort(img, intr)
    assert und.shape == img.shape
    assert _check_blobs(und, K, cam_T_x, xyz, colors, sigma, tol=0.15) > 30


def test_undistort_without_distortion_and_wrong_size():
    intr = Intrinsics(width=64, height=32, fx=50, fy=50, cx=32, cy=16)
    img = np.zeros((32, 64, 3), np.uint8)
    assert undistort(img, intr) is img
    bent = Intrinsics(width=64, height=32, fx=50, fy=50, cx=32, cy=16, distortion_model="plumb_bob",
                      D=[0.1, 0, 0, 0, 0])
    with pytest.raises(ShapeError, match="64x32"):
        undistort(np.zeros((30, 64, 3), np.uint8), bent)


# -- point sampling ------------------------------------------------------------------------------------------------


def _cloud(P: int) -> np.ndarray:
    pts = np.random.default_rng(P).normal(size=(P, 4)).astype(np.float32)
    pts[:, 3] = np.arange(P)  # the intensity column identifies the point
    return pts


def test_sampling_without_replacement_when_enough_points():
    pts = _cloud(1000)
    out, idx = sample_points(pts, 300, np.random.default_rng(1))
    assert out.shape == (300, 4) and out.dtype == np.float32 and idx.dtype == np.int64
    assert len(np.unique(idx)) == 300 and idx.min() >= 0 and idx.max() < 1000
    np.testing.assert_array_equal(out, pts[idx])
    _, idx2 = sample_points(pts, 300, 1)
    np.testing.assert_array_equal(idx, idx2)  # an int seed and a Generator with that seed agree
    assert not np.array_equal(idx, sample_points(pts, 300, 2)[1])
    _, idx_full = sample_points(pts, 1000, 0)
    assert sorted(idx_full.tolist()) == list(range(1000))  # P == n: a permutation


def test_sampling_with_replacement_only_when_too_few_points():
    pts = _cloud(70)
    out, idx = sample_points(pts, 256, np.random.default_rng(0))
    assert out.shape == (256, 4)
    counts = np.bincount(idx, minlength=70)
    assert counts.min() >= 1 and counts.sum() == 256  # every point kept, the rest repeats
    np.testing.assert_array_equal(out[:, 3], idx.astype(np.float32))
    one, _ = sample_points(pts[:1], 5, 0)
    np.testing.assert_array_equal(one, np.repeat(pts[:1], 5, 0))


def test_sampling_is_uniform():
    pts = _cloud(20)
    hits = np.zeros(20)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        hits[sample_points(pts, 5, rng)[1]] += 1
    np.testing.assert_allclose(hits / 2000, 0.25, atol=0.04)


def test_sampling_errors():
    with pytest.raises(InsufficientDataError):
        sample_points(np.zeros((0, 4), np.float32), 10, 0)
    with pytest.raises(ShapeError):
        sample_points(np.zeros((10, 3), np.float32), 10, 0)
    with pytest.raises(BadInputError):
        sample_points(np.zeros((10, 4), np.float32), 0, 0)


# -- frames --------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_rig(rigs_dir) -> Rig:
    return Rig.load(rigs_dir / "synthetic_surround6.json")


def _blob_frame(rig: Rig, xyz_rig: np.ndarray, colors: np.ndarray, sigma: float, distorted: dict | None = None):
    images = {}
    for cam in rig.cameras:
        intr = cam.intrinsics
        cam_T_rig = rig.T(cam.id, rig.base_frame)
        xyz_cam = g.transform_points(cam_T_rig, xyz_rig)
        front = xyz_cam[:, 2] > 0.5
        if intr.is_distorted:
            uv, _ = cv2.projectPoints(xyz_cam[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K,
                                      np.array(intr.D))
            uv = uv.reshape(-1, 2)
        else:
            uv = g.project_points(intr.K, np.eye(4), xyz_cam[front])[0]
        images[cam.id] = CameraImage(_render((intr.width, intr.height), uv, colors[front], sigma), 10)
    cloud = np.c_[xyz_rig, np.arange(len(xyz_rig))].astype(np.float32)
    return Frame(timestamp_ns=10, images=images, clouds={"lidar_top": LidarSweep(cloud, 10)}, index=3)


def test_preprocess_frame_keeps_every_camera_consistent(synthetic_rig):
    # One camera with lens distortion: it is undistorted before cropping.
    cam = synthetic_rig.sensor("cam_front_left")
    bent = cam.intrinsics.model_copy(update={"distortion_model": "plumb_bob", "D": [-0.2, 0.05, 0.0, 0.0, 0.0]})
    rig = synthetic_rig.replace_sensor(cam.model_copy(update={"intrinsics": bent}))
    sigma = SIGMA_OUT / 0.5
    # A grid of blobs per camera (back-projected to the rig frame); neighbouring cameras see some of each other's.
    parts, colors = [], []
    for k, c in enumerate(rig.cameras):
        xyz_c, _, _, col = _scene((640, 320), c.intrinsics.K, sigma, seed=k, cam_T_x=np.eye(4),
                                     step=14)
        parts.append(g.transform_points(rig.base_T(c.id), xyz_c))
        colors.append(col)
    xyz, colors = np.concatenate(parts), np.concatenate(colors)
    frame = _blob_frame(rig, xyz, colors, sigma)
    pf = preprocess_frame(frame, rig, "synthetic", n_points=4096, mode="random", rng=np.random.default_rng(4))
    assert pf.camera_ids == [c.id for c in rig.cameras]
    assert pf.images.shape == (6, 160, 320, 3) and pf.K.shape == (6, 3, 3) and pf.rig_T_cam.shape == (6, 4, 4)
    assert pf.points["lidar_top"].shape == (4096, 4) and pf.index == 3 and pf.timestamp_ns == 10
    np.testing.assert_array_equal(pf.rig_T_lidar["lidar_top"], rig.base_T("lidar_top"))
    sweep = frame.clouds["lidar_top"].points
    np.testing.assert_array_equal(pf.points["lidar_top"], sweep[pf.point_indices["lidar_top"]])
    for k, cid in enumerate(pf.camera_ids):
        np.testing.assert_array_equal(pf.rig_T_cam[k], rig.base_T(cid))
        # Blobs of other cameras' grids may overlap this camera's: check the isolated ones.
        uv, _, front = g.project_points(pf.K[k], g.se3_inverse(pf.rig_T_cam[k]), xyz)
        ins = front & (uv[:, 0] > 8) & (uv[:, 0] < 311) & (uv[:, 1] > 8) & (uv[:, 1] < 151)
        d = np.linalg.norm(uv[ins][:, None] - uv[front][None], axis=-1)
        d[d == 0] = np.inf  # a point's distance to itself
        iso = np.flatnonzero(ins)[d.min(1) > 9 * SIGMA_OUT]  # no other blob's tail in the window
        tol = 0.12 if cid == "cam_front_left" else 0.06  # undistortion resamples bilinearly
        assert _check_blobs(pf.images[k], pf.K[k], g.se3_inverse(pf.rig_T_cam[k]), xyz[iso], colors[iso],
                            SIGMA_OUT, tol) >= 10, cid


def test_preprocess_frame_options_and_errors(synthetic_rig):
    rig = synthetic_rig
    rng = np.random.default_rng(0)
    imgs = {c.id: CameraImage(rng.integers(0, 255, (320, 640, 3), dtype=np.uint8), 0) for c in rig.cameras[:4]}
    cloud = LidarSweep(rng.normal(size=(500, 4)).astype(np.float32), 0)
    frame = Frame(timestamp_ns=0, images=imgs, clouds={"lidar_top": cloud})
    a = preprocess_frame(frame, rig, CROP_PRESETS["synthetic"], 256)
    b = preprocess_frame(frame, rig, "synthetic", 256)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.point_indices["lidar_top"], b.point_indices["lidar_top"])  # deterministic
    assert a.missing_cameras == [c.id for c in rig.cameras[4:]]
    sel = preprocess_frame(frame, rig, "synthetic", 256, camera_ids=["cam_back", "cam_front"])
    assert sel.camera_ids == ["cam_back", "cam_front"]
    np.testing.assert_array_equal(sel.images[1], a.images[0])
    per_cam = {c: "synthetic" for c in imgs}
    assert preprocess_frame(frame, rig, per_cam, 256).images.shape[0] == 4
    with pytest.raises(BadInputError, match="one output size"):
        preprocess_frame(frame, rig, {**per_cam, "cam_back": CropSpec(0, 0.5, 160, 300)}, 256)
    with pytest.raises(BadInputError, match="no crop spec"):
        preprocess_frame(frame, rig, {"cam_front": "synthetic"}, 256)
    with pytest.raises(BadInputError, match="rng"):
        preprocess_frame(frame, rig, "synthetic", 256, mode="random")
    with pytest.raises(NotFoundError, match="cam_back_left"):
        preprocess_frame(frame, rig, "synthetic", 256, camera_ids=["cam_back_left"])
    with pytest.raises(InsufficientDataError, match="LiDAR"):
        preprocess_frame(Frame(timestamp_ns=0, images=imgs), rig, "synthetic", 256)
    empty = Frame(timestamp_ns=0, images=imgs, clouds={"lidar_top": LidarSweep(np.zeros((0, 4), np.float32), 0)})
    with pytest.raises(InsufficientDataError, match="no points"):
        preprocess_frame(empty, rig, "synthetic", 256)
    wrong = Frame(timestamp_ns=0, images={"cam_front": CameraImage(np.zeros((300, 640, 3), np.uint8), 0)},
                  clouds={"lidar_top": cloud})
    with pytest.raises(BadInputError, match="640x300"):
        preprocess_frame(wrong, rig, "synthetic", 256)
