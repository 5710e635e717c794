"""Geometry: round trips, closed forms, agreement with scipy, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation as SciRot

from calibbev import geometry as g
from calibbev.errors import ShapeError

angle = st.floats(-math.pi, math.pi, allow_nan=False)
angles3 = arrays(np.float64, (3,), elements=angle)
vec3 = arrays(np.float64, (3,), elements=st.floats(-50, 50, allow_nan=False))
quat = arrays(np.float64, (4,), elements=st.floats(-1, 1, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 0.1)


def random_se3(n: int, seed: int = 0, scale: float = 5.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = SciRot.random(n, random_state=seed).as_matrix()
    return g.make_se3(R, rng.normal(size=(n, 3)) * scale)


@given(angles3)
def test_euler_matches_explicit_product(a):
    th, ph, ps = a
    Rx = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    Ry = np.array([[np.cos(ph), 0, np.sin(ph)], [0, 1, 0], [-np.sin(ph), 0, np.cos(ph)]])
    Rz = np.array([[np.cos(ps), -np.sin(ps), 0], [np.sin(ps), np.cos(ps), 0], [0, 0, 1]])
    np.testing.assert_allclose(g.euler_zyx_to_matrix(a), Rz @ Ry @ Rx, atol=1e-12)


@given(angles3)
def test_euler_round_trip(a):
    R = g.euler_zyx_to_matrix(a)
    back = g.matrix_to_euler_zyx(R)
    np.testing.assert_allclose(g.euler_zyx_to_matrix(back), R, atol=1e-9)
    if abs(a[1]) < math.pi / 2 - 1e-3:  # φ in the principal range, away from gimbal lock: the angles come back
        np.testing.assert_allclose(np.angle(np.exp(1j * (back - a))), 0, atol=1e-7)


def test_euler_gimbal_lock():
    a = np.array([0.3, math.pi / 2, 0.0])
    R = g.euler_zyx_to_matrix(a)
    np.testing.assert_allclose(g.euler_zyx_to_matrix(g.matrix_to_euler_zyx(R)), R, atol=1e-9)


@given(angles3, arrays(np.float64, (3,), elements=st.floats(0.01, 100)))
def test_sincos_robust_to_scale(a, scale):
    sc = g.angles_to_sincos(a) * np.repeat(scale, 2)
    np.testing.assert_allclose(g.sincos_to_matrix(sc), g.euler_zyx_to_matrix(a), atol=1e-9)


def test_sincos_layout_is_interleaved_pairs():
    sc = g.angles_to_sincos(np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(sc, [math.sin(0.1), math.cos(0.1), math.sin(0.2), math.cos(0.2), math.sin(0.3),
                                    math.cos(0.3)])


@given(quat)
def test_quat_round_trip_and_scipy(q):
    R = g.quat_to_matrix(q)
    qn = q / np.linalg.norm(q)
    sci = SciRot.from_quat(qn[[1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(R, sci, atol=1e-12)
    q2 = g.matrix_to_quat(R)
    assert q2[0] >= 0
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9  # q and -q are the same rotation
    np.testing.assert_allclose(g.quat_to_matrix(q2), R, atol=1e-12)


def test_matrix_to_quat_near_180_degrees():
    for axis in np.eye(3):
        R = SciRot.from_rotvec(axis * (math.pi - 1e-9)).as_matrix()
        np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(R)), R, atol=1e-9)


def test_axis_angle_against_scipy():
    R = SciRot.random(200, random_state=3)
    np.testing.assert_allclose(g.axis_angle_to_matrix(R.as_rotvec()), R.as_matrix(), atol=1e-12)
    rv = g.matrix_to_axis_angle(R.as_matrix())
    np.testing.assert_allclose(g.axis_angle_to_matrix(rv), R.as_matrix(), atol=1e-9)
    tiny = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(g.matrix_to_axis_angle(g.axis_angle_to_matrix(tiny)), tiny, atol=1e-15)


def test_se3_inverse_compose_transform():
    T = random_se3(50)
    np.testing.assert_allclose(g.compose(T, g.se3_inverse(T)), np.tile(np.eye(4), (50, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(g.se3_inverse(T), np.linalg.inv(T), atol=1e-10)
    pts = np.random.default_rng(1).normal(size=(50, 7, 3))
    homog = np.concatenate([pts, np.ones((50, 7, 1))], -1)
    np.testing.assert_allclose(g.transform_points(T, pts), (homog @ T.transpose(0, 2, 1))[..., :3], atol=1e-10)
    # a_T_c = a_T_b @ b_T_c maps like applying b_T_c then a_T_b.
    a_T_b, b_T_c = T[:2]
    np.testing.assert_allclose(g.transform_points(g.compose(a_T_b, b_T_c), pts[0]),
                               g.transform_points(a_T_b, g.transform_points(b_T_c, pts[0])), atol=1e-10)


def test_project_points_closed_form():
    K = np.array([[500.0, 0, 320], [0, 400, 160], [0, 0, 1]])
    cam_T_x = np.eye(4)
    cam_T_x[:3, 3] = [0, 0, 1]  # x frame sits 1 m behind the camera
    xyz = np.array([[0.0, 0.0, 1.0], [1.0, -0.5, 3.0], [0.0, 0.0, -2.0]])
    uv, depth, front = g.project_points(K, cam_T_x, xyz)
    np.testing.assert_allclose(depth, [2.0, 4.0, -1.0])
    np.testing.assert_allclose(uv[:2], [[320, 160], [320 + 500 * 0.25, 160 - 400 * 0.125]])
    assert front.tolist() == [True, True, False]


def test_numpy_in_numpy_out_and_torch_in_torch_out():
    a = np.array([0.1, 0.2, 0.3])
    assert isinstance(g.euler_zyx_to_matrix(a), np.ndarray)
    t = torch.tensor(a, dtype=torch.float32)
    out = g.euler_zyx_to_matrix(t)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_point_functions_give_numpy_what_torch_gives(dtype):
    """transform_points and project_points compute numpy inputs in numpy (not through torch's threads): the same
    values as the torch path, batch dimensions, points behind the camera and dtype included; mixed numpy and torch
    inputs go through torch and come back as numpy."""
    rng = np.random.default_rng(3)
    T = g.make_se3(g.axis_angle_to_matrix(rng.normal(size=(4, 3))), rng.normal(size=(4, 3))).astype(dtype)
    x = (rng.normal(size=(4, 50, 3)) * 8).astype(dtype)
    K = np.array([[500.0, 0, 320], [0, 450, 160], [0, 0, 1]], dtype)
    tol = 1e-9 if dtype == np.float64 else 1e-3

    def torch_of(*a):
        return [torch.from_numpy(np.ascontiguousarray(v)) for v in a]

    got = g.transform_points(T, x)
    assert isinstance(got, np.ndarray) and got.dtype == dtype and got.shape == (4, 50, 3)
    np.testing.assert_allclose(got, g.transform_points(*torch_of(T, x)).numpy(), rtol=tol, atol=tol)
    for cam_T, pts in ((T[1], x[1]), (T, x)):
        uv, depth, front = g.project_points(K, cam_T, pts, min_depth=0.5)
        want = [v.numpy() for v in g.project_points(*torch_of(K, cam_T, pts), min_depth=0.5)]
        assert uv.dtype == dtype and front.dtype == bool
        assert 0 < front.sum() < front.size  # some points behind the camera
        np.testing.assert_array_equal(front, want[2])
        np.testing.assert_allclose(depth, want[1], rtol=tol, atol=tol)
        np.testing.assert_allclose(uv[front], want[0][front], rtol=tol, atol=tol)
        np.testing.assert_allclose(uv[~front], want[0][~front], rtol=tol)  # (depth clamped: far out)
    mixed = g.transform_points(torch.from_numpy(T[0]), x[0])
    assert isinstance(mixed, np.ndarray)
    np.testing.assert_allclose(mixed, got[0], rtol=tol, atol=tol)


def test_shape_errors_name_the_shape():
    with pytest.raises(ShapeError, match=r"4, 4\), got \(3, 3\)"):
        g.se3_inverse(np.eye(3))
    with pytest.raises(ShapeError, match="N, 3"):
        g.transform_points(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(ShapeError, match=r"3, 3\), got \(4, 4\)"):
        g.project_points(np.eye(4), np.eye(4), np.zeros((5, 3)))
    with pytest.raises(ShapeError, match=r"4, 4\), got \(3, 4\)"):
        g.project_points(np.eye(3), np.eye(4)[:3], np.zeros((5, 3)))


# -- metrics --------------------------------------------------------------------------------------------------------


def test_rre_matches_scipy_on_random_rotations():
    P_pred, P_gt = random_se3(500, seed=4), random_se3(500, seed=5)
    diff = np.linalg.inv(P_pred) @ P_gt
    expected = np.abs(SciRot.from_matrix(diff[:, :3, :3]).as_euler("xzy", degrees=True)).sum(-1)
    np.testing.assert_allclose(g.rre_i2p(P_pred, P_gt), expected, atol=1e-8)
    np.testing.assert_allclose(g.rte_i2p(P_pred, P_gt), np.linalg.norm(diff[:, :3, 3], axis=-1), atol=1e-10)


@given(angles3, vec3)
@settings(max_examples=50)
def test_metrics_of_transform_against_itself_are_zero(a, t):
    P = g.make_se3(g.euler_zyx_to_matrix(a), t)
    assert g.rre_i2p(P, P) == pytest.approx(0, abs=1e-6)
    assert g.rte_i2p(P, P) == pytest.approx(0, abs=1e-9)
    assert g.rotation_geodesic_deg(P, P) == pytest.approx(0, abs=1e-6)
    assert g.translation_error_m(P, P) == pytest.approx(0, abs=1e-12)


@given(st.floats(-math.pi + 1e-6, math.pi - 1e-6))
def test_geodesic_of_rz_is_abs_angle(a):
    Rz = g.euler_zyx_to_matrix(np.array([0.0, 0.0, a]))
    assert g.rotation_geodesic_deg(np.eye(3), Rz) == pytest.approx(abs(math.degrees(a)), abs=1e-8)


def test_geodesic_matches_scipy_magnitude():
    A, B = SciRot.random(300, random_state=6), SciRot.random(300, random_state=7)
    expected = np.degrees((A.inv() * B).magnitude())
    np.testing.assert_allclose(g.rotation_geodesic_deg(A.as_matrix(), B.as_matrix()), expected, atol=1e-8)


def test_rte_is_not_translation_difference():
    # Same translation, rotated prediction: RTE (relative transform) is non-zero, ‖t_pred − t_gt‖ is zero.
    P_gt = g.make_se3(np.eye(3), np.array([10.0, 0, 0]))
    P_pred = g.make_se3(g.euler_zyx_to_matrix(np.array([0, 0, math.pi / 2])), np.array([10.0, 0, 0]))
    assert g.translation_error_m(P_pred, P_gt) == pytest.approx(0)
    assert g.rte_i2p(P_pred, P_gt) == pytest.approx(0)
    P_gt2 = g.make_se3(np.eye(3), np.array([11.0, 0, 0]))
    assert g.rte_i2p(P_pred, P_gt2) == pytest.approx(1.0)  # inv(P_pred) rotates the 1 m offset, keeps its norm
    assert g.rre_i2p(P_pred, P_gt) == pytest.approx(90.0)


def test_registration_accuracy():
    assert g.registration_accuracy([1, 4.9, 5.0, 1, float("nan")], [0.1, 1.9, 0.1, 2.0, 0.1]) == pytest.approx(0.4)
    assert math.isnan(g.registration_accuracy([], []))
    with pytest.raises(ShapeError):
        g.registration_accuracy([1, 2], [1])


def test_vol_T_rig_axes():
    T = g.vol_T_rig((0.0, 0.0, 1.8))
    fwd_left_up = np.array([[1.0, 0, 1.8], [0, 1.0, 1.8], [0, 0, 2.8]])
    np.testing.assert_allclose(g.transform_points(T, fwd_left_up), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)


# -- gradients ------------------------------------------------------------------------------------------------------


def _gradcheck(fn, *inputs):
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


def test_gradcheck_differentiable_functions():
    torch.manual_seed(0)
    a = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    sc = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    q = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    rv = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    t = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    pts = torch.randn(4, 5, 3, dtype=torch.float64, requires_grad=True)
    _gradcheck(g.euler_zyx_to_matrix, a)
    _gradcheck(g.sincos_to_matrix, sc)
    _gradcheck(g.quat_to_matrix, q)
    _gradcheck(g.axis_angle_to_matrix, rv)
    _gradcheck(lambda r, tt: g.make_se3(g.axis_angle_to_matrix(r), tt), rv, t)
    _gradcheck(lambda r, tt: g.se3_inverse(g.make_se3(g.axis_angle_to_matrix(r), tt)), rv, t)
    _gradcheck(lambda r, tt, p: g.transform_points(g.make_se3(g.axis_angle_to_matrix(r), tt), p), rv, t, pts)
    K = torch.tensor([[300.0, 0, 100], [0, 300, 80], [0, 0, 1]], dtype=torch.float64)
    far = (pts.detach() + torch.tensor([0, 0, 10.0], dtype=torch.float64)).requires_grad_()
    _gradcheck(lambda r, p: g.project_points(K, g.make_se3(g.axis_angle_to_matrix(0.1 * r), t.detach()), p)[0],
               rv, far)
    _gradcheck(lambda r: g.rotation_geodesic_deg(g.axis_angle_to_matrix(r), torch.eye(3, dtype=torch.float64)), rv)
