"""Volume geometry: lifting, scattering and warping against independent computations."""

from __future__ import annotations

import math

import numpy as np
import torch

from calibbev import geometry as g
from calibbev.model.volume import VoxelGrid, lift_images, scatter_points, volume_origin_for_rig, warp_volume

GRID = VoxelGrid(size=(20, 4, 24), half_extent_m=(10.0, 2.0, 12.0))  # 1 m voxels


def camera_at_origin_looking_forward() -> tuple[np.ndarray, np.ndarray]:
    # cam frame == volume frame axes (x right, y down, z forward), camera 0.25 m behind the volume origin
    cam_T_vol = np.eye(4)
    cam_T_vol[2, 3] = 0.25
    K = np.array([[40.0, 0, 47.5], [0, 40.0, 15.5], [0, 0, 1]])  # 96 x 32 image -> 12 x 4 features at stride 8
    return K, cam_T_vol


def test_one_hot_pixel_lights_exactly_its_voxels():
    K, cam_T_vol = camera_at_origin_looking_forward()
    H, W, stride = 32, 96, 8
    h, w = H // stride, W // stride
    feats = torch.zeros(1, 1, 1, h, w, dtype=torch.float64)
    hi, hj = 2, 7
    feats[0, 0, 0, hi, hj] = 1.0
    vol, valid = lift_images(feats, torch.tensor(K)[None, None], torch.tensor(cam_T_vol)[None, None], (H, W), GRID,
                             stride=stride)
    # Independent computation: project every centre with the pinhole formula, bilinear weight of the hot cell.
    centres = GRID.centres(torch.float64, "cpu").numpy().reshape(-1, 3)
    cam = centres + cam_T_vol[:3, 3]
    z = cam[:, 2]
    u = K[0, 0] * cam[:, 0] / np.where(z > 0, z, 1) + K[0, 2]
    v = K[1, 1] * cam[:, 1] / np.where(z > 0, z, 1) + K[1, 2]
    inside = (z > 1e-3) & (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    uf, vf = u / stride, v / stride
    expected = np.clip(1 - np.abs(uf - hj), 0, None) * np.clip(1 - np.abs(vf - hi), 0, None) * inside
    got = vol[0, 0].reshape(-1).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert (expected > 0).sum() > 3  # the test lights several voxels
    np.testing.assert_array_equal(valid[0, 0].reshape(-1).numpy(), inside.astype(float))
    # voxels behind the camera get nothing
    behind = z <= 0
    assert behind.any() and np.all(got[behind] == 0) and np.all(valid[0, 0].reshape(-1).numpy()[behind] == 0)


def test_overlapping_cameras_average_and_masked_cameras_do_not_count():
    K, cam_T_vol = camera_at_origin_looking_forward()
    H, W = 32, 96
    # camera 2: same place, yawed 90° about the vertical (y) axis; sees the +x side
    R = g.euler_zyx_to_matrix(np.array([0.0, math.pi / 2, 0.0]))
    cam2_T_vol = g.make_se3(R.T, np.zeros(3)) @ np.linalg.inv(np.linalg.inv(cam_T_vol))
    feats = torch.stack([torch.full((1, 4, 12), 2.0), torch.full((1, 4, 12), 6.0)], 0)[None].double()
    Ks = torch.tensor(np.stack([K, K]))[None]
    Ts = torch.tensor(np.stack([cam_T_vol, cam2_T_vol]))[None]
    vol, valid = lift_images(feats, Ks, Ts, (H, W), GRID)
    v0, v1 = valid[0, 0].bool(), valid[0, 1].bool()
    both, only0, only1 = v0 & v1, v0 & ~v1, v1 & ~v0
    assert both.any() and only0.any() and only1.any()
    torch.testing.assert_close(vol[0, 0][both], torch.full_like(vol[0, 0][both], 4.0))
    torch.testing.assert_close(vol[0, 0][only0], torch.full_like(vol[0, 0][only0], 2.0))
    torch.testing.assert_close(vol[0, 0][only1], torch.full_like(vol[0, 0][only1], 6.0))
    assert torch.all(vol[0, 0][~(v0 | v1)] == 0)
    vol_m, valid_m = lift_images(feats, Ks, Ts, (H, W), GRID, cam_mask=torch.tensor([[True, False]]))
    assert torch.all(valid_m[0, 1] == 0)
    torch.testing.assert_close(vol_m[0, 0][v0], torch.full_like(vol_m[0, 0][v0], 2.0))


def test_scatter_mean_is_exact_and_empty_voxels_stay_zero():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-11, 11, size=(2, 400, 3)) * np.array([1, 0.2, 1.1])
    feats = rng.normal(size=(2, 400, 5))
    mask = rng.random((2, 400)) > 0.1
    vol, count = scatter_points(torch.tensor(feats), torch.tensor(xyz), GRID, torch.tensor(mask))
    X, Y, Z = GRID.size
    expected = np.zeros((2, 5, Z, Y, X))
    n = np.zeros((2, Z, Y, X))
    sums: dict = {}
    for b in range(2):
        for p in range(400):
            ix, iy, iz = np.floor((xyz[b, p] - np.array([-10, -2, -12])) / 1.0).astype(int)
            if not mask[b, p] or not (0 <= ix < X and 0 <= iy < Y and 0 <= iz < Z):
                continue
            sums.setdefault((b, iz, iy, ix), []).append(feats[b, p])
    for (b, iz, iy, ix), fs in sums.items():
        expected[b, :, iz, iy, ix] = np.mean(fs, axis=0)
        n[b, iz, iy, ix] = len(fs)
    np.testing.assert_allclose(vol.numpy(), expected, atol=1e-12)
    np.testing.assert_array_equal(count.numpy(), n)


def _blobs(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    centres = np.array([[-4, 0, 5], [3, 0.5, -6], [6, -0.5, 3], [-2, 0, -3]], dtype=float)
    sizes = np.array([[3, 2, 2], [2, 2, 4], [2.5, 1.5, 2.5], [2, 2, 2]], dtype=float)
    k = rng.integers(0, 4, size=n)
    return centres[k] + (rng.random((n, 3)) - 0.5) * sizes[k]


def test_warp_matches_scattering_the_moved_points():
    # Dense blobs on a 0.5 m grid; trilinear interpolation blurs a binary occupancy by up to a voxel, so the warped
    # occupancy is thresholded at 0.3 and compared by IoU.
    grid = VoxelGrid(size=(40, 8, 48), half_extent_m=(10.0, 2.0, 12.0))
    rng = np.random.default_rng(0)
    xyz = _blobs(rng, 20_000)
    ones = torch.ones(1, len(xyz), 1, dtype=torch.float64)
    occ, _ = scatter_points(ones, torch.tensor(xyz)[None], grid)
    for angles, t in [((0, 0, 0), (1.3, 0, -0.7)), ((0, math.radians(12), 0), (0.4, 0, 0.8)),
                      ((math.radians(4), math.radians(-8), math.radians(3)), (-0.6, 0.2, 0.5))]:
        delta = g.make_se3(g.euler_zyx_to_matrix(np.array(angles)), np.array(t))
        warped = warp_volume(occ, torch.tensor(delta)[None], grid)[0, 0] > 0.3
        target, _ = scatter_points(ones, torch.tensor(g.transform_points(delta, xyz))[None], grid)
        target = target[0, 0] > 0.5
        iou = (warped & target).sum() / (warped | target).sum()
        assert iou > 0.7, (angles, t, float(iou))
        # and warping the other way is clearly worse: the direction convention is pinned
        wrong = warp_volume(occ, torch.tensor(np.linalg.inv(delta))[None], grid)[0, 0] > 0.3
        assert (wrong & target).sum() / (wrong | target).sum() < iou - 0.2


def test_warp_by_whole_voxels_is_exact():
    vol = torch.zeros(1, 1, 24, 4, 20, dtype=torch.float64)
    vol[0, 0, 10, 1, 5] = 1.0
    delta = torch.eye(4, dtype=torch.float64)[None].clone()
    delta[0, :3, 3] = torch.tensor([3.0, 1.0, -2.0])  # metres = voxels here
    out = warp_volume(vol, delta, GRID)
    assert out[0, 0, 8, 2, 8] == 1.0 and out.sum() == 1.0


def test_grid_metric_helpers_round_trip():
    pts = torch.tensor([[-10.0, -2.0, -12.0], [0.0, 0.0, 0.0], [9.99, 1.99, 11.99]])
    ijk = GRID.metres_to_voxel(pts)
    torch.testing.assert_close(GRID.voxel_to_metres(ijk), pts)
    idx, inside = GRID.flat_index(torch.tensor([[0.5, 0.5, 0.5], [10.5, 0, 0]]))
    assert inside.tolist() == [True, False]
    X, Y, Z = GRID.size
    assert idx[0] == 12 * Y * X + 2 * X + 10
    c = GRID.centres(torch.float64, "cpu")
    assert c.shape == (Z, Y, X, 3)
    torch.testing.assert_close(c[0, 0, 0], torch.tensor([-9.5, -1.5, -11.5], dtype=torch.float64))


def test_volume_origin_is_camera_centroid():
    Ts = np.tile(np.eye(4), (3, 1, 1))
    Ts[:, :3, 3] = [[1, 0, 1.5], [0, 1, 1.5], [-1, -1, 1.5]]
    np.testing.assert_allclose(volume_origin_for_rig(Ts), [0, 0, 1.5])


def test_sparse_lift_equals_dense_sampling_and_its_gradient():
    gen = torch.Generator().manual_seed(5)
    B, NC, C, h, w, stride = 2, 3, 4, 6, 10, 8
    H, W = h * stride, w * stride
    K = torch.tensor([[W / 2, 0, W / 2], [0, W / 2, H / 2], [0, 0, 1.0]]).expand(B, NC, 3, 3).contiguous()
    Ts = []
    for yaw in (0.0, 2.1, -2.1):  # three cameras around the origin, partly overlapping
        R = torch.tensor([[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]],
                         dtype=torch.float32)
        T = torch.eye(4)
        T[:3, :3] = R
        Ts.append(T)
    cam_T_vol = torch.stack(Ts).expand(B, NC, 4, 4).contiguous()
    mask = torch.tensor([[True, True, True], [True, False, True]])
    feats = torch.randn(B, NC, C, h, w, generator=gen, requires_grad=True)
    vol, valid = lift_images(feats, K, cam_T_vol, (H, W), GRID, mask, stride=stride)
    ref, ref_valid = lift_images(feats, K, cam_T_vol, (H, W), GRID, mask, stride=stride, sparse=False)
    assert torch.equal(valid, ref_valid)
    assert float(valid.sum()) > 0 and float((vol != 0).float().mean()) > 0.05
    torch.testing.assert_close(vol, ref, atol=1e-6, rtol=1e-5)
    w_out = torch.randn(vol.shape, generator=gen)
    (ga,) = torch.autograd.grad((vol * w_out).sum(), feats)
    (gb,) = torch.autograd.grad((ref * w_out).sum(), feats)
    torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-4)
    assert float(ga[1, 1].abs().max()) == 0.0  # the masked camera gets no gradient
