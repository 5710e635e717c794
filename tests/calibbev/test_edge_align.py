"""Edge alignment (calibbev.edge_align): edge extraction against analytic scenes, the Jacobian against finite
differences, and pose recovery on simulated frames with known ground truth."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.aggregate import residuals
from calibbev.edge_align import (
    AlignConfig,
    EdgeConfig,
    EdgeMap,
    EdgeProblem,
    LidarEdges,
    View,
    _exp,
    _Stack,
    align,
    edge_map,
    lidar_edges,
    ring_order,
)
from calibbev.errors import BadInputError, ShapeError
from calibbev.rig import Rig
from calibbev.sim.simulate import simulate

AZ_STEP_DEG = 0.2
ELEVATIONS_DEG = np.linspace(-20.0, 5.0, 16)


def ring_scan(range_fn, intensity_fn=None, wobble_deg: float = 0.0) -> np.ndarray:
    """A ring-scanning sweep (P, 4) in scan order: rays on ELEVATIONS_DEG x a 0.2° azimuth grid, ranges from
    ``range_fn(dirs)`` (inf = no return). ``wobble_deg``: each ring's elevation drifts smoothly along its azimuth by
    up to this much (like KITTI's corrected HDL-64 rings, which no elevation histogram separates)."""
    az = np.radians(np.arange(-60.0, 60.0, AZ_STEP_DEG))
    el = np.radians(ELEVATIONS_DEG)
    A, E = np.meshgrid(az, el)
    E = E + np.radians(wobble_deg) * np.sin(3 * A + np.arange(len(el))[:, None])
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    r = range_fn(d)
    ok = np.isfinite(r)
    xyz = d[ok] * r[ok, None]
    inten = intensity_fn(xyz) if intensity_fn is not None else np.full(len(xyz), 0.3)
    return np.c_[xyz, inten].astype(np.float32)


def wall_and_box(d: np.ndarray) -> np.ndarray:
    """A wall at x = 20 m and, in front of it, the face of a box at x = 10 m spanning y in [-1, 1], z in [-1, 1]."""
    t_box = 10.0 / d[:, 0]
    y, z = d[:, 1] * t_box, d[:, 2] * t_box
    on_box = (np.abs(y) <= 1.0) & (np.abs(z) <= 1.0)
    return np.where(on_box, t_box, 20.0 / d[:, 0])


def test_range_edges_sit_on_the_box_silhouette():
    e = lidar_edges(ring_scan(wall_and_box))
    geo = e.xyz[e.kind == 0]
    assert len(geo) > 0
    # every range-edge sample is on the near surface, within half an azimuth step of the box's side edges
    assert np.allclose(geo[:, 0], 10.0, atol=0.05)
    az = np.degrees(np.arctan2(geo[:, 1], geo[:, 0]))
    edge_az = np.degrees(np.arctan2(1.0, 10.0))
    assert np.all(np.abs(np.abs(az) - edge_az) <= AZ_STEP_DEG / 2 + 1e-6)
    # both sides, every ring that crosses the box
    rings_on_box = int(np.sum(np.abs(10.0 * np.tan(np.radians(ELEVATIONS_DEG))) <= 1.0))
    assert (az > 0).sum() == rings_on_box and (az < 0).sum() == rings_on_box


def test_a_ground_plane_gives_no_range_edges():
    """Vertical neighbours on the ground differ in range at every grazing ring; only ring neighbours are compared."""
    def ground(d):
        return np.where(d[:, 2] < -1e-3, -1.8 / np.minimum(d[:, 2], -1e-3), np.inf)

    e = lidar_edges(ring_scan(ground))
    assert (e.kind == 0).sum() == 0


def test_intensity_edges_outline_a_painted_stripe():
    def ground(d):
        return np.where(d[:, 2] < -1e-3, -1.8 / np.minimum(d[:, 2], -1e-3), np.inf)

    def paint(xyz):  # a 0.15 m lane line at y in [1.0, 1.15]
        return np.where((xyz[:, 1] >= 1.0) & (xyz[:, 1] <= 1.15), 0.65, 0.12)

    e = lidar_edges(ring_scan(ground, paint))
    tex = e.xyz[e.kind == 1]
    assert len(tex) >= 20  # both boundaries on every ring where the stripe spans two returns or more
    # each sample is the midpoint of two neighbours straddling a boundary: within half a step's arc of y = 1 or 1.15
    half_arc = np.linalg.norm(tex[:, :2], axis=1) * math.radians(AZ_STEP_DEG) / 2
    near = np.minimum(np.abs(tex[:, 1] - 1.0), np.abs(tex[:, 1] - 1.15))
    assert np.all(near <= half_arc + 1e-6)
    assert np.allclose(tex[:, 2], -1.8, atol=1e-4)


def test_lone_bright_returns_are_no_texture_edges():
    """Speckle (single returns far brighter than their neighbours on an even surface) is no texture edge: a step
    needs an even run on both sides. The same cloud with the run rule off gives one on each side of every speck."""
    def ground(d):
        return np.where(d[:, 2] < -1e-3, -1.8 / np.minimum(d[:, 2], -1e-3), np.inf)

    pts = ring_scan(ground)
    specks = np.zeros(len(pts), bool)
    specks[::37] = True
    pts[:, 3] = np.where(specks, 0.9, 0.1)
    assert (lidar_edges(pts).kind == 1).sum() == 0
    loose = lidar_edges(pts, EdgeConfig(texture_runs=False))
    assert (loose.kind == 1).sum() > specks.sum()


def test_storage_order_does_not_matter():
    pts = ring_scan(wall_and_box)
    a = lidar_edges(pts)
    b = lidar_edges(pts[np.random.default_rng(0).permutation(len(pts))])
    key = lambda e: e.xyz[np.lexsort(e.xyz.T)]  # noqa: E731
    assert len(a) == len(b)
    np.testing.assert_allclose(key(a), key(b), atol=1e-9)


def test_a_scan_ordered_sweep_with_smeared_rings_uses_its_stored_order():
    pts = ring_scan(wall_and_box, wobble_deg=0.45)
    el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    assert np.ptp(el[:600]) > 0.6  # the first ring alone is wider than a ring may be: no clean elevation rings
    e = lidar_edges(pts)
    geo = e.xyz[e.kind == 0]
    assert len(geo) > 0 and np.allclose(geo[:, 0], 10.0, atol=0.05)
    # shuffled, the order is no scan order and the rings are not clean: the per-sector clustering still finds them,
    # and the contour samples are still on the box's silhouette against the wall at x = 10
    e = lidar_edges(pts[np.random.default_rng(0).permutation(len(pts))])
    geo = e.xyz[e.kind == 0]
    assert e.method == "sector_clusters" and len(geo) > 0 and np.allclose(geo[:, 0], 10.0, atol=0.05)


def test_a_column_major_firing_order_is_recognised():
    """Lasers firing in turn, stored column by column (nuScenes' HDL-32E), with smeared rings: laser = index mod n."""
    pts = ring_scan(wall_and_box, wobble_deg=0.45)
    n_rings = len(ELEVATIONS_DEG)
    col_major = pts.reshape(n_rings, -1, 4).transpose(1, 0, 2).reshape(-1, 4)  # every ray hits the wall or the box
    e = lidar_edges(col_major)
    ref = lidar_edges(pts)
    key = lambda e: e.xyz[np.lexsort(e.xyz.T)]  # noqa: E731
    assert len(e) == len(ref) > 0
    np.testing.assert_allclose(key(e), key(ref), atol=1e-9)


def test_a_sweep_without_rings_gives_no_samples():
    d = np.random.default_rng(1).normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.c_[d * 10.0, np.full(len(d), 0.3)].astype(np.float32)
    assert ring_order(pts[:, :3].astype(np.float64)) is None
    assert len(lidar_edges(pts)) == 0
    noise = np.c_[d * np.random.default_rng(2).uniform(4, 30, (len(d), 1)), np.full(len(d), 0.3)].astype(np.float32)
    assert len(lidar_edges(noise)) == 0  # random ranges: the range image's neighbours continue no surface


def test_bad_inputs_are_refused():
    with pytest.raises(BadInputError, match="shape"):
        lidar_edges(np.zeros((10, 2), np.float32))
    with pytest.raises(BadInputError, match="at least one view"):
        align([], np.eye(4))
    empty = LidarEdges(np.zeros((0, 3)), np.zeros(0, np.uint8))
    view = View(np.eye(4), np.eye(3), EdgeMap(np.zeros((10, 10), np.float32)), empty)
    with pytest.raises(BadInputError, match="no LiDAR edge samples"):
        align([view], np.eye(4))


def test_edge_map_is_the_distance_to_the_nearest_edge():
    img = np.zeros((64, 96, 3), np.uint8)
    img[:, 48:] = 200  # one vertical step edge between columns 47 and 48
    D = edge_map(img).dist
    cols = np.flatnonzero(D[32] == 0)
    assert len(cols) and np.all(np.abs(cols - 47.5) <= 1.5)
    edge_col = cols.mean()
    # away from the edge the distance grows by one pixel per column
    np.testing.assert_allclose(D[32, 10:30], np.abs(np.arange(10, 30) - edge_col), atol=1.0)


def _motions(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random rigid motions (N, 4, 4): up to 3° and 0.6 m, the size of a rolling sweep's motion."""
    return np.stack([g.make_se3(g.euler_zyx_to_matrix(np.radians(rng.uniform(-3, 3, 3))), rng.uniform(-0.6, 0.6, 3))
                     for _ in range(n)])


def _finite_difference_agreement(st: _Stack, T: np.ndarray) -> float:
    """The share of in-view samples whose (N, 7) Jacobian agrees with central differences of the distances."""
    _, d, inside, J = st.evaluate(T, 4.0, 0.5, True)
    assert J is not None and inside.sum() > 300
    h = 1e-7
    fd = np.zeros((len(d), 7))
    for k in range(7):
        e = np.zeros(6)
        if k < 6:  # the pose
            e[k] = h
            dp = st.evaluate(T @ _exp(e), 4.0, 0.5, False)[1]
            dm = st.evaluate(T @ _exp(-e), 4.0, 0.5, False)[1]
        else:  # the log of the focal scale
            st.scale = math.exp(h)
            dp = st.evaluate(T, 4.0, 0.5, False)[1]
            st.scale = math.exp(-h)
            dm = st.evaluate(T, 4.0, 0.5, False)[1]
            st.scale = 1.0
        with np.errstate(invalid="ignore"):  # samples out of view have d = inf
            fd[:, k] = (dp - dm) / (2 * h)
    ok = inside & np.all(np.isfinite(fd), axis=1)
    # the interpolant is smooth inside a pixel cell: agreement everywhere but at the rare cell-boundary crossings
    return float(np.all(np.abs(fd[ok] - J[ok]) <= 1e-4 * (1 + np.abs(J[ok])), axis=1).mean())


def test_jacobian_matches_finite_differences():
    base = _blocks_view(2)
    c_T_a = g.make_se3(g.euler_zyx_to_matrix(np.radians([2.0, -1.0, 0.5])), np.array([0.1, 0.0, -0.2]))
    T = g.make_se3(g.euler_zyx_to_matrix(np.radians([1.0, 0.5, -0.5])), np.array([0.05, -0.02, 0.1]))
    assert _finite_difference_agreement(_Stack([View(c_T_a, base.K, base.edges, base.samples)]), T) > 0.97
    # every sample with its own motion after the pose (View.sample_T): the chain rule through it
    moving = View(c_T_a, base.K, base.edges, base.samples,
                  sample_T=_motions(np.random.default_rng(7), len(base.samples)))
    assert _finite_difference_agreement(_Stack([moving]), T) > 0.97


def _reference_costs(views: list[View], T: np.ndarray, tau: float, min_depth: float, scale: float = 1.0):
    """The objective per sample, computed independently of the compiled loop: each view's samples projected with
    plain matrix products, the distance map sampled bilinearly by scipy's map_coordinates (order 1), a sample beyond
    the border at the nearest image point plus its distance from it."""
    from scipy.ndimage import map_coordinates

    out = []
    for v in views:
        xyz = v.samples.xyz
        M = [v.c_T_a @ T] * len(xyz) if v.sample_T is None else [v.c_T_a @ S @ T for S in v.sample_T]
        pc = np.array([m[:3, :3] @ q + m[:3, 3] for m, q in zip(M, xyz, strict=True)])
        K = v.K
        z = pc[:, 2]
        u = scale * K[0, 0] * pc[:, 0] / np.maximum(z, 1e-3) + K[0, 2]
        w = scale * K[1, 1] * pc[:, 1] / np.maximum(z, 1e-3) + K[1, 2]
        D = v.edges.dist.astype(np.float64)
        h, wd = D.shape
        uc, wc = np.clip(u, 0, wd - 1.001), np.clip(w, 0, h - 1.001)
        d = map_coordinates(D, [wc, uc], order=1) + np.hypot(u - uc, w - wc)
        front = z > min_depth
        rho = np.where(front, d * d / (d * d + tau * tau), 1.0)
        d = np.where(front, d, np.inf)
        inside = front & (u >= 0) & (w >= 0) & (u <= wd - 1.001) & (w <= h - 1.001)
        out.append((rho, d, inside))
    return [np.concatenate([o[k] for o in out]) for k in range(3)]


def test_the_compiled_objective_matches_an_independent_computation():
    """The compiled evaluation (calibbev.edge_kernels) against _reference_costs, sample for sample: two views of
    different sizes and camera poses, one with a motion per sample, samples behind the camera and beyond the border,
    and a focal scale; the Jacobian is checked against finite differences above."""
    rng = np.random.default_rng(11)
    base, other = _blocks_view(5), _blocks_view(6)
    c_T_a = g.make_se3(g.euler_zyx_to_matrix(np.radians([4.0, -3.0, 2.0])), np.array([0.2, -0.1, 0.3]))
    pts = np.r_[base.samples.xyz, [[0.0, 0.0, 0.2], [0.5, 0.1, -3.0], [40.0, 0.0, 5.0], [0.0, -30.0, 6.0]]]
    edges = LidarEdges(pts, np.zeros(len(pts), np.uint8))
    moving = View(c_T_a, base.K, base.edges, edges, sample_T=_motions(rng, len(pts)))
    big = View(np.eye(4), np.array([[300.0, 0, 150], [0, 300.0, 100], [0, 0, 1]]),
               edge_map(rng.integers(0, 255, (200, 300, 3)).astype(np.uint8)), other.samples)
    T = g.make_se3(g.euler_zyx_to_matrix(np.radians([1.5, 0.7, -0.9])), np.array([0.05, -0.03, 0.08]))
    for views in ([big, View(c_T_a, base.K, base.edges, edges)], [moving, big]):
        st = _Stack(views)
        order = np.argsort(st.all_view, kind="stable")  # (the stack sorts by camera pose; views in order here)
        assert np.array_equal(order, np.arange(len(order)))
        for scale in (1.0, 1.03):
            st.scale = scale
            got = st.evaluate(T, 3.0, 0.5, False)[:3]
            want = _reference_costs(views, T, 3.0, 0.5, scale)
            np.testing.assert_array_equal(got[2], want[2])
            np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-12)
            assert np.isinf(got[1]).sum() >= 1 and (~got[2] & np.isfinite(got[1])).sum() >= 2
        st.scale = 1.0


def test_the_objective_compiles_without_a_writable_cache(monkeypatch):
    """Where numba finds no cache directory it can write (a read-only install without a home), the loop is compiled
    without a cache and gives the same costs."""
    import numba.core.caching as caching

    from calibbev import edge_kernels

    st = _Stack([_blocks_view(3)])
    T = g.make_se3(g.euler_zyx_to_matrix(np.radians([1.0, -0.5, 0.4])), np.array([0.02, 0.0, -0.03]))
    want = st.evaluate(T, 3.0, 0.5, True)
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    edge_kernels.kernel.cache_clear()
    try:
        with pytest.raises(RuntimeError, match="no locator"):  # what numba does with cache=True here
            numba.njit(cache=True)(lambda x: x)
        got = st.evaluate(T, 3.0, 0.5, True)
    finally:
        edge_kernels.kernel.cache_clear()
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_motion_per_sample_projects_as_that_motion_in_the_views_pose():
    """A view whose samples each carry a motion (``sample_T``, applied after the solved pose) costs, sample for
    sample, what views of the same samples with that motion folded into ``c_T_a`` cost, next to a view without one;
    the solve and the per-view costs see the same; a ``sample_T`` of the wrong shape is refused."""
    rng = np.random.default_rng(5)
    base = _blocks_view(3)
    n = len(base.samples)
    S = _motions(rng, 4)
    which = rng.integers(0, 4, n)  # four groups of samples, one motion each
    moving = View(base.c_T_a, base.K, base.edges, base.samples, "moving", sample_T=S[which])
    folded = [View(base.c_T_a @ S[k], base.K, base.edges, base.samples.subset(which == k), "moving")
              for k in range(4)]
    still = _blocks_view(4)
    T = g.make_se3(g.euler_zyx_to_matrix(np.radians([0.8, -0.4, 0.3])), np.array([0.04, 0.02, -0.05]))
    got = _Stack([still, moving]).evaluate(T, 4.0, 0.5, False)
    want_still = _Stack([still]).evaluate(T, 4.0, 0.5, False)
    want = [_Stack([v]).evaluate(T, 4.0, 0.5, False) for v in folded]
    for k in range(3):  # rho, d, inside
        moved = np.empty(n, got[k].dtype)
        for grp in range(4):
            moved[which == grp] = want[grp][k]
        np.testing.assert_allclose(got[k], np.concatenate([want_still[k], moved]), atol=1e-9)
    costs, counts = EdgeProblem([still, moving]).view_costs(T, T)
    folded_costs, folded_counts = EdgeProblem([still, *folded]).view_costs(T, T)
    assert counts[1] == folded_counts[1:].sum() and counts[0] == folded_counts[0]
    assert costs[1] == pytest.approx(np.sum(folded_costs[1:] * folded_counts[1:]) / folded_counts[1:].sum())
    a = EdgeProblem([still, moving]).solve(T, AlignConfig(taus_px=(8.0, 4.0), iterations=8)).a_T_lidar
    b = EdgeProblem([still, *folded]).solve(T, AlignConfig(taus_px=(8.0, 4.0), iterations=8)).a_T_lidar
    np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ShapeError, match="one per sample"):
        View(base.c_T_a, base.K, base.edges, base.samples, sample_T=S)
    # a subset keeps each sample's measured position and motion with it
    e = LidarEdges(base.samples.xyz, base.samples.kind, measured=base.samples.xyz + 1.0, motion=S[which])
    sub = e.subset(which == 2)
    np.testing.assert_array_equal(sub.measured, base.samples.xyz[which == 2] + 1.0)
    np.testing.assert_array_equal(sub.motion, S[which][which == 2])


@pytest.fixture(scope="module")
def sim(rigs_dir):
    truth = Rig.load(rigs_dir / "synthetic_surround6.json")
    frames = list(simulate(truth, 4, 777))
    data = [(lidar_edges(f.clouds["lidar_top"].points), {c.id: edge_map(f.images[c.id].image) for c in truth.cameras})
            for f in frames]
    return truth, data


def test_align_recovers_a_drifted_lidar_pose(sim):
    truth, data = sim
    gt = truth.base_T("lidar_top")
    views = [View(g.se3_inverse(truth.base_T(c.id)), c.intrinsics.K, maps[c.id], s, c.id)
             for s, maps in data for c in truth.cameras]
    start = gt @ g.make_se3(g.euler_zyx_to_matrix(np.radians([2.5, -2.0, 1.5])), np.array([0.15, -0.1, 0.12]))
    r = align(views, start, AlignConfig(taus_px=(48.0, 24.0, 12.0, 6.0, 3.0, 1.5), rotation_first_px=24.0))
    rot, trans = residuals(r.a_T_lidar[None], gt)
    assert rot[0] < 0.2 and trans[0] < 0.02, (rot, trans)
    assert r.cost < r.cost_start


def test_one_camera_alone_finds_its_own_rotation(sim):
    """A camera whose rig extrinsic is 5° off: its own (rotation-only, multi-start) solution is the true one."""
    truth, data = sim
    cam = truth.sensor("cam_front")
    true_c_T_l = truth.T("cam_front", "lidar_top")
    views = [View(np.eye(4), cam.intrinsics.K, maps[cam.id], s, cam.id) for s, maps in data]
    start = g.make_se3(g.euler_zyx_to_matrix(np.radians([0.0, 5.0, 0.0])), np.zeros(3)) @ true_c_T_l
    r = align(views, start, AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, starts_deg=5.0))
    rot, _ = residuals(r.a_T_lidar[None], true_c_T_l)
    assert rot[0] < 0.5, rot
    # rotation-only: the translation is untouched
    np.testing.assert_allclose(r.a_T_lidar[:3, 3], start[:3, 3], atol=1e-12)


def test_one_camera_alone_finds_a_wrong_focal_length(sim):
    """Intrinsics 4 % too long: solving for the focal scale recovers it (the rotation stays put)."""
    truth, data = sim
    cam = truth.sensor("cam_back")
    K = cam.intrinsics.K.copy()
    K[0, 0] *= 1.04
    K[1, 1] *= 1.04
    c_T_l = truth.T("cam_back", "lidar_top")
    views = [View(np.eye(4), K, maps[cam.id], s, cam.id) for s, maps in data]
    r = align(views, c_T_l, AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, focal=True))
    assert abs(r.focal_scale * 1.04 - 1.0) < 0.01, r.focal_scale
    assert residuals(r.a_T_lidar[None], c_T_l)[0][0] < 0.3
    plain = align(views, c_T_l, AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True))
    assert plain.focal_scale == 1.0 and r.cost < plain.cost


def test_views_of_different_image_sizes_evaluate_as_they_do_alone():
    """Maps of different sizes share one padded stack: each sample must see its own map and its own bounds."""
    rng = np.random.default_rng(4)

    def view(h, w, seed):
        img = np.zeros((h, w, 3), np.uint8)
        r = np.random.default_rng(seed)
        for _ in range(5):
            x, y = r.integers(0, w - 20), r.integers(0, h - 20)
            img[y:y + 15, x:x + 25] = r.integers(60, 255)
        K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]])
        pts = np.c_[rng.uniform(-4, 4, 300), rng.uniform(-2, 2, 300), rng.uniform(4, 12, 300)]
        return View(np.eye(4), K, edge_map(img), LidarEdges(pts, np.zeros(300, np.uint8)))

    big, small = view(120, 200, 1), view(60, 90, 2)
    T = g.make_se3(g.euler_zyx_to_matrix(np.radians([0.5, 0.3, 0.0])), np.zeros(3))
    both = _Stack([big, small]).evaluate(T, 4.0, 0.5, False)
    alone = [_Stack([v]).evaluate(T, 4.0, 0.5, False) for v in (big, small)]
    for k in range(3):  # rho, d, inside
        np.testing.assert_array_equal(both[k], np.concatenate([alone[0][k], alone[1][k]]))


def _blocks_view(seed: int = 2) -> View:
    rng = np.random.default_rng(seed)
    img = np.zeros((120, 160, 3), np.uint8)
    for _ in range(6):
        x, y = rng.integers(0, 140), rng.integers(0, 100)
        img[y:y + 20, x:x + 30] = rng.integers(60, 255)
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    pts = np.c_[rng.uniform(-3, 3, 400), rng.uniform(-2, 2, 400), rng.uniform(5, 15, 400)]
    return View(np.eye(4), K, edge_map(img), LidarEdges(pts, np.zeros(len(pts), np.uint8)))


@pytest.mark.parametrize("kind", ["rotation", "translation"])
def test_the_search_keeps_the_lowest_local_minima_of_its_grid(kind):
    """_search against a brute-force scan of the same grid, of rotations (search_deg) or of translations
    (search_m): the poses it returns are grid points no neighbour undercuts, lower than the start, ascending, at
    most search_keep of them, and the first is the grid's minimum."""
    from calibbev.edge_align import _search

    st = _Stack([_blocks_view()])
    if kind == "rotation":
        T0 = g.make_se3(g.euler_zyx_to_matrix(np.radians([3.0, -2.0, 1.0])), np.zeros(3))
        cfg = AlignConfig(search_deg=4.0, search_step_deg=2.0, search_keep=3, search_samples=100_000)
        steps, at = np.radians(np.arange(-4.0, 4.0 + 1e-9, 2.0)), 0
    else:
        T0 = g.make_se3(np.eye(3), np.array([0.3, -0.2, 0.4]))
        cfg = AlignConfig(search_m=0.4, search_step_m=0.2, search_keep=3, search_samples=100_000)
        steps, at = np.arange(-0.4, 0.4 + 1e-9, 0.2), 3

    def cost(T):
        return float(st.evaluate(T, 8.0, 0.5, False)[0].sum())

    def moved(i, j, k):
        xi = np.zeros(6)
        xi[at:at + 3] = steps[i], steps[j], steps[k]
        return T0 @ _exp(xi)

    found = _search(st, T0, 8.0, cfg)
    st.restrict(T0, margin_px=0.0, min_depth=0.5)  # the search's sample set (every sample: max_samples is large)
    index = {(i, j, k): moved(i, j, k) for i in range(len(steps)) for j in range(len(steps)) for k in range(len(steps))}
    grid = {key: cost(T) for key, T in index.items()}
    assert 1 <= len(found) <= 3
    keys = [next(key for key, T in index.items() if np.allclose(T, F)) for F in found]
    costs = [grid[key] for key in keys]
    assert costs == sorted(costs) and all(c < cost(T0) for c in costs)
    assert costs[0] == min(grid.values())
    for i, j, k in keys:
        nbrs = [grid[(i + a, j + b, k + c)] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                if (a or b or c) and (i + a, j + b, k + c) in grid]
        assert grid[(i, j, k)] <= min(nbrs)
    if kind == "translation":  # the grid moves the translation alone
        for F in found:
            np.testing.assert_allclose(F[:3, :3], T0[:3, :3], atol=1e-12)


def test_more_search_seeds_never_end_worse(sim):
    """search_keep > 1 runs the stages from more grid minima and keeps the lowest final cost: never above one seed's,
    and a grid on the full-resolution map (search_reduce=1) works as a start."""
    truth, data = sim
    gt = truth.base_T("lidar_top")
    views = [View(g.se3_inverse(truth.base_T(c.id)), c.intrinsics.K, maps[c.id], s, c.id)
             for s, maps in data[:2] for c in truth.cameras]
    start = gt @ g.make_se3(g.euler_zyx_to_matrix(np.radians([2.0, -1.5, 1.0])), np.array([0.05, -0.05, 0.05]))
    base = AlignConfig(taus_px=(3.0, 1.5), iterations=15, search_deg=2.0, search_step_deg=1.0, search_reduce=1,
                       search_tau_px=3.0)
    one = align(views, start, base)
    four = align(views, start, base.replace(search_keep=4))
    assert four.cost <= one.cost + 1e-12
    assert four.cost < four.cost_start
    rot, _ = residuals(four.a_T_lidar[None], gt)
    assert rot[0] < 0.3, rot


def test_view_costs_on_several_references_use_the_samples_in_view_at_all_of_them():
    """Scoring against several reference poses takes the samples inside the image at every one of them (so no pose
    among them is charged for the samples another moves out), whatever their order, and the cached set of one
    reference is not handed to another."""
    v = _blocks_view(5)
    A = np.eye(4)
    B = g.make_se3(g.euler_zyx_to_matrix(np.radians([9.0, 0.0, 0.0])), np.zeros(3))  # moves samples out sideways
    X = g.make_se3(g.euler_zyx_to_matrix(np.radians([2.0, 1.0, 0.0])), np.array([0.05, 0.0, 0.0]))
    st = _Stack([v])
    in_a, in_b = st.evaluate(A, 3.0, 0.5, False)[2], st.evaluate(B, 3.0, 0.5, False)[2]
    rho_x = st.evaluate(X, 3.0, 0.5, False)[0]
    both = in_a & in_b
    assert 0 < both.sum() < min(in_a.sum(), in_b.sum())  # the case is a real one: each pose loses some samples
    prob = EdgeProblem([v])
    for ref, mask in ((A, in_a), (np.stack([A, B]), both), (np.stack([B, A]), both), (B, in_b)):
        cost, n = prob.view_costs(X, ref, 3.0)
        assert n[0] == mask.sum()
        assert cost[0] == pytest.approx(rho_x[mask].mean(), rel=1e-9)


def test_a_problem_of_the_same_views_moved_shares_their_maps_and_scores_alike(sim):
    """``EdgeProblem(views, like=...)`` (the camera-delay profiles: the same views, moved) reuses the stacked maps
    of ``like``, at every pyramid level, and gives what a problem built from scratch gives; views with other maps
    are stacked afresh."""
    truth, data = sim
    gt = truth.base_T("lidar_top")
    views = [View(g.se3_inverse(truth.base_T(c.id)), c.intrinsics.K, maps[c.id], s, c.id)
             for s, maps in data for c in truth.cameras]
    nudge = g.make_se3(g.euler_zyx_to_matrix(np.radians([0.3, 0.0, 0.0])), np.array([0.1, 0.0, 0.0]))
    moved = [View(v.c_T_a @ nudge, v.K, v.edges, v.samples, v.camera_id) for v in views]
    first = EdgeProblem(views)
    cfg = AlignConfig(taus_px=(8.0, 3.0), iterations=6)
    first.solve(gt, cfg.replace(pyramid=()))
    shared, fresh = EdgeProblem(moved, like=first), EdgeProblem(moved)
    assert shared._stack.dist is first._stack.dist and fresh._stack.dist is not first._stack.dist
    np.testing.assert_array_equal(shared.view_costs(gt, gt)[0], fresh.view_costs(gt, gt)[0])
    assert not np.array_equal(shared.view_costs(gt, gt)[0], first.view_costs(gt, gt)[0])  # (they did move)
    np.testing.assert_array_equal(shared.solve(gt, cfg).a_T_lidar, fresh.solve(gt, cfg).a_T_lidar)
    first._at(4)
    assert EdgeProblem(moved, like=first)._at(4).dist is first._at(4).dist
    fronts = views[::len(truth.cameras)]  # one camera's views, frame by frame
    other = [View(v.c_T_a, v.K, data[(k + 1) % len(data)][1][v.camera_id], v.samples, v.camera_id)
             for k, v in enumerate(fronts)]  # each with the next frame's map
    base = EdgeProblem(fronts)
    unlike = EdgeProblem(other, like=base)
    assert unlike._stack.dist is not base._stack.dist
    np.testing.assert_array_equal(unlike.view_costs(gt, gt)[0], EdgeProblem(other).view_costs(gt, gt)[0])
