from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as SciRot

from calibbev import geometry as g
from calibbev.aggregate import (
    bootstrap_interval,
    chordal_mean,
    geodesic_median,
    geometric_median,
    median_pose,
    project_to_so3,
    residuals,
    robust_aggregate,
)
from calibbev.errors import InsufficientDataError


def around(center: np.ndarray, n: int, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = SciRot.from_rotvec(rng.normal(size=(n, 3)) * np.radians(deg)).as_matrix()
    return center[None] @ noise


def test_project_to_so3_is_nearest_rotation():
    R = SciRot.random(random_state=0).as_matrix()
    np.testing.assert_allclose(project_to_so3(R * 3.0), R, atol=1e-12)
    noisy = R + 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
    P = project_to_so3(noisy)
    np.testing.assert_allclose(P @ P.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(P) == pytest.approx(1.0)


def test_symmetric_set_has_its_centre_as_mean_and_median():
    C = SciRot.random(random_state=1).as_matrix()
    axes = np.eye(3) * np.radians(4)
    deltas = SciRot.from_rotvec(np.concatenate([axes, -axes])).as_matrix()
    R = C[None] @ deltas
    assert g.rotation_geodesic_deg(chordal_mean(R), C) < 1e-9
    assert g.rotation_geodesic_deg(geodesic_median(R), C) < 1e-6


def test_geodesic_median_resists_outliers_that_move_the_mean():
    C = SciRot.random(random_state=2).as_matrix()
    good = around(C, 20, 0.2, seed=3)
    bad = around(C @ g.euler_zyx_to_matrix(np.radians([0, 0, 40.0])), 8, 0.2, seed=4)
    R = np.concatenate([good, bad])
    assert g.rotation_geodesic_deg(chordal_mean(R), C) > 5
    assert g.rotation_geodesic_deg(geodesic_median(R), C) < 1.0


def test_geometric_median():
    pts = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 50]])
    m = geometric_median(pts)
    assert np.linalg.norm(m) < 0.6  # the outlier barely moves it (a mean would be at z = 10)
    # rotating the set rotates the median (unlike a per-axis median)
    R = SciRot.random(random_state=5).as_matrix()
    np.testing.assert_allclose(geometric_median(pts @ R.T), m @ R.T, atol=1e-6)


def test_robust_aggregate_rejects_outliers_and_reports_spread():
    C = g.make_se3(SciRot.random(random_state=6).as_matrix(), np.array([1.0, 2.0, 3.0]))
    rng = np.random.default_rng(7)
    T = np.tile(C, (30, 1, 1))
    T[:, :3, :3] = around(C[:3, :3], 30, 0.1, seed=8)
    T[:, :3, 3] += rng.normal(size=(30, 3)) * 0.01
    T[:4, :3, 3] += 2.0  # four wrong frames
    agg = robust_aggregate(T)
    assert agg.inliers[:4].sum() == 0 and agg.inliers[4:].all()
    assert np.linalg.norm(agg.pose[:3, 3] - C[:3, 3]) < 0.01
    assert g.rotation_geodesic_deg(agg.pose, C) < 0.1
    assert 0 < agg.spread_trans_m < 0.05 and 0 < agg.spread_rot_deg < 0.3
    rot, trans = bootstrap_interval(T[agg.inliers], agg.pose, n_boot=100)
    assert 0 < trans < 0.02 and 0 < rot < 0.15
    # identical estimates: no spread, zero-width interval
    same = robust_aggregate(np.tile(C, (5, 1, 1)))
    assert same.spread_rot_deg < 1e-6 and same.spread_trans_m < 1e-9
    with pytest.raises(InsufficientDataError):
        robust_aggregate(np.zeros((0, 4, 4)))


def test_batched_medians_equal_one_at_a_time():
    rng = np.random.default_rng(11)
    T = np.stack([g.make_se3(SciRot.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix(), rng.normal(0, 0.1, 3))
                  for _ in range(3 * 7)]).reshape(3, 7, 4, 4)
    T[1, 2, :3, :3] = SciRot.from_rotvec([0.0, 0.0, 2.5]).as_matrix()  # an outlier in one batch element
    batched = median_pose(T)
    assert batched.shape == (3, 4, 4)
    for b in range(3):
        np.testing.assert_allclose(batched[b], median_pose(T[b]), atol=1e-8)
    assert np.allclose(project_to_so3(T[..., :3, :3] * 1.1), T[..., :3, :3], atol=1e-9)  # batched projection


def test_bootstrap_matches_resampling_one_at_a_time():
    rng = np.random.default_rng(12)
    T = np.stack([g.make_se3(SciRot.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix(), rng.normal(0, 0.05, 3))
                  for _ in range(15)])
    pose = median_pose(T)
    got = bootstrap_interval(T, pose, n_boot=40, level=0.9, seed=3)
    draw = np.random.default_rng(3)
    rots, trans = [], []
    for _ in range(40):
        r, t = residuals(median_pose(T[draw.integers(0, 15, size=15)])[None], pose)
        rots.append(r[0])
        trans.append(t[0])
    np.testing.assert_allclose(got, (np.quantile(rots, 0.9), np.quantile(trans, 0.9)), rtol=1e-6, atol=1e-9)
    assert got[0] > 0 and got[1] > 0
