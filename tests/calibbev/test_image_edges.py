"""Image edges of the edge objective (calibbev.image_edges): the scan-line direction, the crossing-edge filter, the
pyramid's reduced intrinsics and maps, and the solver's coarse stages, rotation search and bounded steps
(calibbev.edge_align)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.aggregate import residuals
from calibbev.edge_align import AlignConfig, CoarseStage, EdgeProblem, LidarEdges, View, _exp
from calibbev.image_edges import EdgeMap, crossing_edges, edge_map, reduced_K, scan_tangent

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ K.T
    return x[..., :2] / x[..., 2:3]


@pytest.mark.parametrize("axis", [(0.0, -1.0, 0.0), (0.3, -0.9, 0.2), (0.0, -0.5, -0.8)])
def test_scan_tangent_is_the_image_direction_of_the_ring(axis):
    """Against finite differences: the image of a point turned by a small angle about the spin axis moves along
    the tangent the function gives."""
    a = np.asarray(axis) / np.linalg.norm(axis)
    t = scan_tangent(K, (480, 640), a)
    rng = np.random.default_rng(0)
    for _ in range(50):
        u, v = rng.uniform(0, 639), rng.uniform(0, 479)
        X = np.linalg.solve(K, [u, v, 1.0]) * rng.uniform(3, 30)
        R = np.asarray(g.axis_angle_to_matrix(a * 1e-4))
        d = _project(K, R @ X) - _project(K, X)
        ui, vi = round(u), round(v)
        expect = d / np.linalg.norm(d)
        got = t[vi, ui]
        if np.linalg.norm(got) == 0:
            continue
        assert abs(abs(float(np.dot(got, expect))) - 1.0) < 2e-3  # parallel (the sign is the spin's, irrelevant)


def test_scan_tangent_is_undefined_along_the_axis():
    """A camera looking along the spin axis: at the principal point the ring has no image direction."""
    t = scan_tangent(K, (480, 640), np.array([0.0, 0.0, 1.0]))
    assert np.all(t[240, 320] == 0)
    assert np.linalg.norm(t[0, 0]) == pytest.approx(1.0, abs=1e-6)


def test_an_upright_camera_keeps_vertical_edges_only():
    """An upright camera (spin axis = -y in the camera): the scan lines are horizontal, so the edges of a vertical
    stripe (horizontal gradient) cross them and stay; those of a horizontal stripe run along them and go."""
    img = np.full((480, 640), 60, np.uint8)
    img[:, 300:340] = 200  # vertical stripe
    img[100:140, :] = 200  # horizontal stripe
    e = crossing_edges(img, K, np.array([0.0, -1.0, 0.0]))
    cols = np.flatnonzero(e[300:400].any(axis=0))
    assert len(cols) and np.all(np.abs(cols - 320) <= 22)  # the vertical stripe's two sides, below the other one
    assert not e[90:150, 360:].any()  # no horizontal edge kept away from the crossing
    assert crossing_edges(img, K, None)[90:150, 360:].any()  # without an axis every edge stays


def test_reduced_intrinsics_project_to_the_reduced_pixel():
    X = np.array([[1.3, -0.4, 7.0], [-2.0, 1.1, 4.0]])
    for f in (2, 4, 8):
        full = _project(K, X)
        small = _project(reduced_K(K, f), X)
        np.testing.assert_allclose(small, (full + 0.5) / f - 0.5, atol=1e-12)


def test_pyramid_levels_and_their_fallback():
    img = np.zeros((120, 200, 3), np.uint8)
    img[:, 100:] = 255
    m = edge_map(img, K, np.array([0.0, -1.0, 0.0]))
    assert set(m.levels) == {2, 4, 8}
    for f, d in m.levels.items():
        assert d.shape == (120 // f, 200 // f)
        # the edge is at x = 100 full-res, 100 / f reduced: the distance there is ~0, 10 reduced pixels away it is ~10
        row = d[d.shape[0] // 2]
        assert row[int(100 / f) - 1: int(100 / f) + 1].min() <= 1.0
        assert row[max(int(100 / f) - 10, 0)] == pytest.approx(min(10.0, 100 / f), abs=1.5)
    bare = EdgeMap(np.abs(np.arange(64, dtype=np.float32)[None].repeat(32, 0) - 32))
    lvl = bare.level(4)
    assert lvl.shape == (8, 16)
    np.testing.assert_allclose(lvl, np.abs(np.arange(16) * 4 + 1.5 - 32)[None].repeat(8, 0) / 4, atol=0.2)


def _box_views(n_frames: int = 4):
    """Synthetic views: point samples on the silhouettes of a few boxes, images with those silhouettes drawn, from
    an upright camera (x right, y down, z forward; the LiDAR's z axis up)."""
    import cv2

    rng = np.random.default_rng(3)
    c_T_l = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    views = []
    for _ in range(n_frames):
        img = np.full((480, 640, 3), 40, np.uint8)
        pts = []
        for _ in range(6):
            x, y = rng.uniform(6, 20), rng.uniform(-6, 6)
            w, h = rng.uniform(0.8, 2.0), rng.uniform(1.0, 2.5)
            zs = np.linspace(-1.0, -1.0 + h, 20)
            for side in (y - w / 2, y + w / 2):
                pts.append(np.stack([np.full(20, x), np.full(20, side), zs], 1))
            corners = np.array([[x, y - w / 2, -1.0], [x, y + w / 2, -1.0 + h]])
            pc = corners @ c_T_l[:3, :3].T
            uv = _project(K, pc).round().astype(int)
            cv2.rectangle(img, tuple(uv[0].tolist()), tuple(uv[1].tolist()), (220, 220, 220), -1)
        P = np.concatenate(pts)
        views.append(View(c_T_l, K, edge_map(img, K, c_T_l[:3, 2]), LidarEdges(P, np.zeros(len(P), np.uint8))))
    return views


_STAGES = (CoarseStage(reduce=8, tau_px=16.0, rotation_only=True), CoarseStage(reduce=4, tau_px=8.0))


def _yawed(deg: float) -> np.ndarray:
    return _exp(np.r_[np.radians([0.0, 0.0, deg]), 0.0, 0.0, 0.0])


def test_the_pyramid_widens_the_basin():
    """Yaw 4° (the boxes ~28 px off): the full-resolution solve stays there, the coarse stages bring it home."""
    problem = EdgeProblem(_box_views())
    fine = AlignConfig(taus_px=(3.0, 1.5), rotation_only=True, iterations=30)
    assert residuals(problem.solve(_yawed(4.0), fine).a_T_lidar[None], np.eye(4))[0][0] > 3.0
    r = problem.solve(_yawed(4.0), fine.replace(pyramid=_STAGES))
    assert residuals(r.a_T_lidar[None], np.eye(4))[0][0] < 0.15


def test_the_rotation_search_finds_a_start_outside_the_local_basin():
    """Yaw 6°: outside even the pyramid's basin (it settles 8° off); the grid search's start is inside it."""
    problem = EdgeProblem(_box_views())
    cfg = AlignConfig(pyramid=_STAGES, taus_px=(3.0, 1.5), rotation_only=True, iterations=30)
    assert residuals(problem.solve(_yawed(6.0), cfg).a_T_lidar[None], np.eye(4))[0][0] > 3.0
    searched = problem.solve(_yawed(6.0), cfg.replace(search_deg=6.0))
    assert residuals(searched.a_T_lidar[None], np.eye(4))[0][0] < 0.15
    assert searched.cost < searched.cost_start


def test_a_step_is_never_longer_than_the_bound():
    """With max_step_deg = 0.2 and one iteration per scale, a 2° error shrinks by at most 0.2° per stage."""
    views = _box_views(2)
    problem = EdgeProblem(views)
    start = _yawed(2.0)
    cfg = AlignConfig(taus_px=(8.0, 4.0, 2.0), iterations=1, rotation_only=True, max_step_deg=0.2)
    r = problem.solve(start, cfg)
    moved = math.degrees(np.linalg.norm(g.matrix_to_axis_angle((np.linalg.inv(start) @ r.a_T_lidar)[:3, :3])))
    assert 0.0 < moved <= 3 * 0.2 + 1e-9
    free = problem.solve(start, cfg.replace(max_step_deg=10.0))
    moved_free = math.degrees(np.linalg.norm(g.matrix_to_axis_angle(
        (np.linalg.inv(start) @ free.a_T_lidar)[:3, :3])))
    assert moved_free > moved


def test_leaving_the_image_costs_gradually():
    """A sample just outside the image is at the nearest border pixel's distance plus its own distance to the border
    (continuous across the border), and its gradient points back in."""
    dist = np.full((100, 100), 5.0, np.float32)
    views = [View(np.eye(4), np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), EdgeMap(dist),
                  LidarEdges(np.array([[0.52, 0.0, 1.0]]), np.zeros(1, np.uint8)))]
    st = EdgeProblem(views)._at(1)
    rho, d, inside, J = st.evaluate(np.eye(4), 3.0, 0.5, True)
    assert not inside[0]
    u = 100 * 0.52 + 50  # 102 px: 3.001 px beyond the last pixel the lookup uses
    assert d[0] == pytest.approx(5.0 + (u - (100 - 1.001)), abs=1e-6)
    assert rho[0] == pytest.approx(d[0] ** 2 / (d[0] ** 2 + 9.0))
    # moving the point left (translation -x) brings it back: the derivative of d along -x is negative
    assert J is not None and J[0, 3] > 0


def test_coarse_maps_that_mislead_do_not_make_the_result_worse():
    """Coarse maps shifted by 40 px (a wrong pyramid: ~5.7° of yaw) pull the coarse stages away from the truth; the
    solve then keeps the pose that is best at the finest scale, refined locally from the start: the truth."""
    views = _box_views()
    for v in views:
        for f in (2, 4, 8):
            v.edges.levels[f] = np.roll(v.edges.level(f), 40 // f, axis=1)
    problem = EdgeProblem(views)
    cfg = AlignConfig(pyramid=_STAGES, taus_px=(3.0, 1.5), rotation_only=True, iterations=30)
    start = _yawed(0.3)
    r = problem.solve(start, cfg)
    assert residuals(r.a_T_lidar[None], np.eye(4))[0][0] < 0.15
    assert r.cost <= r.cost_start


def test_histogram_median_equals_numpys_on_odd_even_and_narrow_arrays():
    from calibbev.image_edges import median_u8

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 11, 1000, 640 * 320):
        for narrow in (False, True):  # a narrow range makes the two middle values differ often
            a = rng.integers(100, 103, n, dtype=np.uint8) if narrow else rng.integers(0, 256, n, dtype=np.uint8)
            assert median_u8(a) == float(np.median(a)), (n, narrow)
    assert np.isnan(median_u8(np.zeros(0, np.uint8)))


def test_scan_tangent_is_cached_per_camera_and_equal_to_the_direct_computation():
    from calibbev.image_edges import _scan_tangent, scan_tangent

    K = np.array([[500.0, 0, 320], [0, 500, 160], [0, 0, 1]])
    axis = np.array([0.1, -0.99, 0.05])
    got = scan_tangent(K, (320, 640), axis)
    assert np.array_equal(got, _scan_tangent(K, (320, 640), axis))
    assert scan_tangent(K.copy(), (320, 640), axis.copy()) is got  # the same camera: the same array
    assert not got.flags.writeable
    assert not np.array_equal(scan_tangent(K, (320, 640), np.array([0.0, -1.0, 0.0])), got)
