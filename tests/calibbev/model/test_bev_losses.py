from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from calibbev import geometry as g
from calibbev.errors import ShapeError
from calibbev.model.bev import PoseHead, pose_from_head, volume_to_bev
from calibbev.model.losses import clip_loss, correspondences, pose_targets


def test_volume_to_bev_channel_order():
    vol = torch.randn(2, 3, 5, 4, 6)  # B, C, Z, Y, X
    bev = volume_to_bev(vol)
    assert bev.shape == (2, 12, 5, 6)
    for c in range(3):
        for y in range(4):
            torch.testing.assert_close(bev[:, c * 4 + y], vol[:, c, :, y, :])


def test_head_outputs_from_known_angles_decode_to_the_same_transform():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-math.pi, math.pi, size=(16, 3)) * np.array([0.45, 1, 0.45])
    t = rng.normal(size=(16, 3))
    sc = g.angles_to_sincos(angles) * rng.uniform(0.5, 2.0, size=(16, 1))  # unnormalised, as a head emits
    T = pose_from_head(torch.tensor(t), torch.tensor(sc)).numpy()
    expected = g.make_se3(g.euler_zyx_to_matrix(angles), t)
    np.testing.assert_allclose(T, expected, atol=1e-12)
    # and the regression targets of that transform are the same sin/cos (upright branch)
    t_target, sc_target = pose_targets(torch.tensor(expected))
    np.testing.assert_allclose(sc_target.numpy(), g.angles_to_sincos(angles), atol=1e-9)
    np.testing.assert_allclose(t_target.numpy(), t)


def test_untrained_head_predicts_identity():
    # Seeded: the bound is on a random initialisation. Over 300 seeds the largest rotation was 0.62° median and
    # 1.38° worst (unseeded, a 1° bound failed 3.7 % of runs); a default-scale output layer gave 110°.
    torch.manual_seed(0)
    head = PoseHead(32, 16)
    t, sc = head(torch.randn(4, 32))
    T = pose_from_head(t, sc)
    assert g.rotation_geodesic_deg(T, torch.eye(4).expand(4, 4, 4)).max() < 2.0
    assert t.abs().max() < 0.05


def naive_clip(f_rgb, f_pts, pairs, gamma):
    total = []
    for b, c, cells, pts in pairs:
        w = f_rgb.shape[-1]
        rows = []
        for cell in cells.tolist():
            v = f_rgb[b, c, :, cell // w, cell % w]
            rows.append(v / v.norm())
        A = torch.stack(rows)
        Bm = torch.stack([f_pts[b, p] / f_pts[b, p].norm() for p in pts.tolist()])
        S = math.exp(gamma) * A @ Bm.t()
        M = S.shape[0]
        ce1 = -sum(torch.log_softmax(S[i], 0)[i] for i in range(M)) / M
        ce2 = -sum(torch.log_softmax(S[:, j], 0)[j] for j in range(M)) / M
        total.append((ce1 + ce2) / 2)
    return sum(total) / len(total)


def test_clip_loss_matches_naive_computation():
    torch.manual_seed(0)
    f_rgb = torch.randn(2, 2, 8, 3, 5, dtype=torch.float64)
    f_pts = torch.randn(2, 30, 8, dtype=torch.float64)
    pairs = [(0, 0, torch.tensor([0, 4, 7, 14]), torch.tensor([3, 1, 9, 2])),
             (1, 1, torch.tensor([2, 3, 11]), torch.tensor([0, 29, 5]))]
    gamma = math.log(1 / 0.07)
    got = clip_loss(f_rgb, f_pts, pairs, torch.tensor(gamma, dtype=torch.float64))
    torch.testing.assert_close(got, naive_clip(f_rgb, f_pts, pairs, gamma))


def test_clip_loss_falls_to_zero_for_identical_features():
    torch.manual_seed(0)
    f_rgb = torch.randn(1, 1, 16, 4, 8, dtype=torch.float64)
    cells = torch.arange(0, 32, 3)
    pts = torch.randperm(40)[: len(cells)]
    f_pts = torch.randn(1, 40, 16, dtype=torch.float64)
    pairs = [(0, 0, cells, pts)]
    random_loss = clip_loss(f_rgb, f_pts, pairs, torch.tensor(math.log(100.0)))
    f_pts[0, pts] = f_rgb[0, 0].flatten(1).t()[cells]
    same = clip_loss(f_rgb, f_pts, pairs, torch.tensor(math.log(100.0)))
    assert same < 0.05 < random_loss
    assert clip_loss(f_rgb, f_pts, pairs, torch.tensor(math.log(1000.0))) < same


def test_correspondences_use_ground_truth_projection_one_point_per_cell():
    # One camera at the volume origin looking along +z; three points 10 m ahead, two of them in the same cell.
    K = torch.tensor([[[[80.0, 0, 63.5], [0, 80.0, 31.5], [0, 0, 1]]]], dtype=torch.float64)
    rig_T_cam = torch.tensor(g.se3_inverse(g.vol_T_rig()), dtype=torch.float64)[None, None]  # cam axes = volume axes
    vol_T_rig = torch.tensor(g.vol_T_rig(), dtype=torch.float64)[None]
    xyz_true = torch.tensor([[[0.0, 0.0, 10.0], [0.01, 0.0, 10.0], [-3.0, 1.0, 10.0], [0.0, 0.0, -5.0]]],
                            dtype=torch.float64)
    delta_gt = torch.tensor(g.make_se3(np.eye(3), np.array([1.0, 0.0, 0.0])))[None]
    xyz_init = xyz_true - torch.tensor([1.0, 0, 0], dtype=torch.float64)  # the network sees shifted points
    pairs = correspondences(xyz_init, delta_gt, vol_T_rig, rig_T_cam, K, torch.ones(1, 1, dtype=torch.bool),
                            (64, 128), (8, 16), 8, 100)
    assert len(pairs) == 1
    _, _, cells, pts = pairs[0]
    assert sorted(pts.tolist()) in ([0, 2], [1, 2])  # point 3 is behind, 0/1 share a cell
    uv = (80 * xyz_true[0, :3, :2] / 10 + torch.tensor([63.5, 31.5], dtype=torch.float64))
    expect = {int(torch.round(uv[i, 1] / 8) * 16 + torch.round(uv[i, 0] / 8)) for i in range(3)}
    assert set(cells.tolist()) <= expect


def test_clip_loss_has_gradient_for_features_and_temperature():
    f_rgb = torch.randn(1, 1, 4, 2, 2, requires_grad=True)
    f_pts = torch.randn(1, 5, 4, requires_grad=True)
    gamma = torch.tensor(1.0, requires_grad=True)
    loss = clip_loss(f_rgb, f_pts, [(0, 0, torch.tensor([0, 3]), torch.tensor([1, 4]))], gamma)
    loss.backward()
    assert f_rgb.grad.abs().sum() > 0 and f_pts.grad.abs().sum() > 0 and gamma.grad != 0


def test_fusion_terms_sum_to_the_convolution_over_the_concatenation():
    from calibbev.model.bev import Fusion

    torch.manual_seed(0)
    fusion = Fusion(12, 8).eval()
    rgb, pts = torch.randn(2, 5, 9, 11), torch.randn(2, 7, 9, 11)
    want = fusion.act(fusion.norm(fusion.conv(torch.cat([rgb, pts], dim=1))))
    torch.testing.assert_close(fusion(rgb, pts), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fusion.combine(fusion.rgb_term(rgb), fusion.pts_term(pts)), want, atol=1e-5, rtol=1e-5)
    with pytest.raises(ShapeError, match="fusion terms differ"):
        fusion.combine(fusion.rgb_term(rgb), fusion.pts_term(pts)[:, :4])
