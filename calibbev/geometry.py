"""Rigid-body geometry, projection and registration metrics.

Conventions (see docs/ARCHITECTURE.md):

* ``a_T_b`` is a 4x4 that maps points in frame ``b`` into frame ``a``: ``p_a = a_T_b @ p_b``. Composition reads right
  to left: ``a_T_c = compose(a_T_b, b_T_c)``.
* Euler angles are ``(θ, φ, ψ)`` about (x, y, z) with ``R = Rz(ψ) @ Ry(φ) @ Rx(θ)`` (the paper's decoding).
* sin/cos vectors are interleaved pairs ``(sin θ, cos θ, sin φ, cos φ, sin ψ, cos ψ)``.
* Quaternions are ``(w, x, y, z)`` inside the code; files use named keys.
* Radians and metres everywhere; degrees only in the metric functions whose names say ``deg``.

Every function is batched over leading dimensions, works in the dtype and on the device of its inputs (no hidden
defaults), and accepts numpy arrays too: when any array argument is a numpy array, the torch computation runs on its
values and the results come back as numpy arrays (the data layer works in numpy).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch

from calibbev.errors import ShapeError

Array = TypeVar("Array", torch.Tensor, np.ndarray)

__all__ = [
    "VOL_R_RIG",
    "angles_to_sincos",
    "axis_angle_to_matrix",
    "compose",
    "euler_xzy_extrinsic",
    "euler_zyx_to_matrix",
    "make_se3",
    "matrix_to_axis_angle",
    "matrix_to_euler_zyx",
    "matrix_to_euler_zyx_upright",
    "matrix_to_quat",
    "project_points",
    "quat_to_matrix",
    "registration_accuracy",
    "rotation_geodesic_deg",
    "rre_i2p",
    "rte_i2p",
    "se3_inverse",
    "sincos_to_matrix",
    "skew",
    "transform_points",
    "translation_error_m",
    "vol_T_rig",
]

_F = TypeVar("_F", bound=Callable[..., Any])


def numpy_compatible(fn: _F) -> _F:
    """Let a torch function take numpy arrays: if any positional/keyword argument is an ndarray, convert all ndarray
    arguments to tensors (sharing memory where possible) and convert every tensor in the result back to numpy."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if not any(isinstance(a, np.ndarray) for a in (*args, *kwargs.values())):
            return fn(*args, **kwargs)
        args = tuple(torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a for a in args)
        kwargs = {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
                  for k, v in kwargs.items()}
        out = fn(*args, **kwargs)
        return _to_numpy(out)

    return wrapper  # type: ignore[return-value]


def _to_numpy(out: Any) -> Any:
    if isinstance(out, torch.Tensor):
        return out.detach().cpu().numpy()
    if isinstance(out, tuple):
        return tuple(_to_numpy(o) for o in out)
    return out


def _check_trailing(name: str, x: torch.Tensor | np.ndarray, shape: tuple[int, ...]) -> None:
    if x.ndim < len(shape) or tuple(x.shape[-len(shape):]) != shape:
        want = "(..., " + ", ".join(str(s) for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {tuple(x.shape)}")


# ----------------------------------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------------------------------


def _rot_from_cos_sin(c: torch.Tensor, s: torch.Tensor, axis: int) -> torch.Tensor:
    """Elementary rotation about ``axis`` (0=x, 1=y, 2=z) from cos/sin tensors of shape (...,) -> (..., 3, 3)."""
    o, z = torch.ones_like(c), torch.zeros_like(c)
    if axis == 0:
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        rows = [c, z, s, z, o, z, -s, z, c]
    else:
        rows = [c, -s, z, s, c, z, z, z, o]
    return torch.stack(rows, dim=-1).reshape(*c.shape, 3, 3)


@numpy_compatible
def euler_zyx_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Angles ``(..., 3)`` = (θ about x, φ about y, ψ about z), radians -> ``R = Rz(ψ) Ry(φ) Rx(θ)`` ``(..., 3, 3)``."""
    _check_trailing("angles", angles, (3,))
    c, s = torch.cos(angles), torch.sin(angles)
    return _compose_xyz(c, s)


def _compose_xyz(c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    # c, s: (..., 3) cos/sin of (θ, φ, ψ).
    rx = _rot_from_cos_sin(c[..., 0], s[..., 0], 0)
    ry = _rot_from_cos_sin(c[..., 1], s[..., 1], 1)
    rz = _rot_from_cos_sin(c[..., 2], s[..., 2], 2)
    return rz @ ry @ rx


@numpy_compatible
def matrix_to_euler_zyx(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_zyx_to_matrix`: ``(..., 3, 3)`` -> ``(..., 3)`` = (θ, φ, ψ), φ in [-π/2, π/2].

    At gimbal lock (|φ| = π/2) only θ-ψ (or θ+ψ) is defined; ψ is then set to 0.
    """
    _check_trailing("R", R, (3, 3))
    cos_phi = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    phi = torch.atan2(-R[..., 2, 0], cos_phi)
    eps = 1e-6 if R.dtype == torch.float32 else 1e-10
    locked = cos_phi < eps
    theta = torch.where(locked, torch.atan2(-R[..., 1, 2], R[..., 1, 1]), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    psi = torch.where(locked, torch.zeros_like(phi), torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    return torch.stack([theta, phi, psi], dim=-1)


@numpy_compatible
def matrix_to_euler_zyx_upright(R: torch.Tensor) -> torch.Tensor:
    """Like :func:`matrix_to_euler_zyx`, but on the branch with |θ|, |ψ| <= π/2 and φ in (-π, π].

    ``R = Rz(ψ) Ry(φ) Rx(θ)`` has two solutions, ``(θ, φ, ψ)`` and ``(θ+π, π−φ, ψ+π)``. In the volume frame y is
    vertical, so this branch keeps a rotation about the vertical axis (any yaw, small tilts) as one angle φ — the
    natural coordinates for the planar 360° protocol. ``(..., 3, 3)`` -> ``(..., 3)``.
    """
    a = matrix_to_euler_zyx(R)
    theta, phi, psi = a.unbind(-1)
    flip = (theta.abs() > math.pi / 2) | (psi.abs() > math.pi / 2)
    wrap = lambda x: torch.atan2(torch.sin(x), torch.cos(x))  # noqa: E731
    alt = torch.stack([wrap(theta + math.pi), wrap(math.pi - phi), wrap(psi + math.pi)], dim=-1)
    return torch.where(flip.unsqueeze(-1), alt, a)


@numpy_compatible
def angles_to_sincos(angles: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` angles (θ, φ, ψ) -> ``(..., 6)`` interleaved (sin θ, cos θ, sin φ, cos φ, sin ψ, cos ψ)."""
    _check_trailing("angles", angles, (3,))
    return torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)


@numpy_compatible
def sincos_to_matrix(sc: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``(..., 6)`` interleaved sin/cos of (θ, φ, ψ) -> ``R = Rz(ψ) Ry(φ) Rx(θ)``, ``(..., 3, 3)``.

    Each (sin, cos) pair is normalised to the unit circle first, so raw network outputs decode to a proper rotation.
    """
    _check_trailing("sc", sc, (6,))
    pairs = sc.reshape(*sc.shape[:-1], 3, 2)  # ..., 3 angles, (sin, cos)
    norm = torch.linalg.vector_norm(pairs, dim=-1, keepdim=True).clamp_min(eps)
    pairs = pairs / norm
    return _compose_xyz(pairs[..., 1], pairs[..., 0])


@numpy_compatible
def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> the cross-product matrix ``(..., 3, 3)`` with ``skew(v) @ w == cross(v, w)``."""
    _check_trailing("v", v, (3,))
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(*v.shape[:-1], 3, 3)


@numpy_compatible
def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``(..., 3)`` (axis * angle, radians) -> ``(..., 3, 3)`` by Rodrigues' formula (the SO(3) exp)."""
    _check_trailing("rotvec", rotvec, (3,))
    theta2 = (rotvec * rotvec).sum(-1)
    theta = torch.sqrt(theta2.clamp_min(torch.finfo(rotvec.dtype).tiny))
    small = theta2 < 1e-8
    # sin(θ)/θ and (1 - cos θ)/θ² with Taylor expansions near zero for stable gradients.
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-30))
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


@numpy_compatible
def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` -> rotation vector ``(..., 3)`` with angle in [0, π] (the SO(3) log), via the quaternion."""
    q = matrix_to_quat(R)
    w, xyz = q[..., 0], q[..., 1:]
    n = torch.linalg.vector_norm(xyz, dim=-1)
    angle = 2 * torch.atan2(n, w)  # w >= 0 after canonicalisation, so angle in [0, π]
    scale = torch.where(n < 1e-12, 2.0 / w.clamp_min(1e-12), angle / n.clamp_min(1e-30))
    return xyz * scale[..., None]


@numpy_compatible
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion ``(..., 4)`` = (w, x, y, z), normalised first -> rotation ``(..., 3, 3)``."""
    _check_trailing("q", q, (4,))
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


@numpy_compatible
def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation ``(..., 3, 3)`` -> unit quaternion ``(..., 4)`` = (w, x, y, z) with w >= 0.

    Shepperd's method: each of the four candidate formulas is evaluated and the one with the largest pivot is kept,
    which is stable for every rotation (including 180° turns).
    """
    _check_trailing("R", R, (3, 3))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    pivots = torch.stack([tr, m00, m11, m22], dim=-1)  # ..., 4
    # Candidate 4*(w, x, y, z) * component for each pivot choice.
    c_w = torch.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                       R[..., 1, 0] - R[..., 0, 1]], -1)
    c_x = torch.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                       R[..., 0, 2] + R[..., 2, 0]], -1)
    c_y = torch.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                       R[..., 1, 2] + R[..., 2, 1]], -1)
    c_z = torch.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                       1 - m00 - m11 + m22], -1)
    cands = torch.stack([c_w, c_x, c_y, c_z], dim=-2)  # ..., 4 choices, 4 components
    best = pivots.argmax(dim=-1)
    q = torch.take_along_dim(cands, best[..., None, None].expand(*best.shape, 1, 4), dim=-2).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


# ----------------------------------------------------------------------------------------------------------------------
# SE(3)
# ----------------------------------------------------------------------------------------------------------------------


@numpy_compatible
def make_se3(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R (..., 3, 3)`` and ``t (..., 3)`` -> homogeneous ``(..., 4, 4)``. Leading dimensions broadcast."""
    _check_trailing("R", R, (3, 3))
    _check_trailing("t", t, (3,))
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


@numpy_compatible
def se3_inverse(a_T_b: torch.Tensor) -> torch.Tensor:
    """``a_T_b (..., 4, 4)`` -> ``b_T_a`` using the rigid structure (Rᵀ, -Rᵀt), not a general matrix inverse."""
    _check_trailing("a_T_b", a_T_b, (4, 4))
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_se3(Rt, -(Rt @ t[..., None])[..., 0])


@numpy_compatible
def compose(*transforms: torch.Tensor) -> torch.Tensor:
    """``compose(a_T_b, b_T_c, ...)`` -> ``a_T_c`` (matrix product, left to right). Each ``(..., 4, 4)``, broadcast."""
    if not transforms:
        raise ShapeError("compose() needs at least one transform")
    out = transforms[0]
    _check_trailing("transforms[0]", out, (4, 4))
    for i, T in enumerate(transforms[1:], start=1):
        _check_trailing(f"transforms[{i}]", T, (4, 4))
        out = out @ T
    return out


# The two functions over point arrays take numpy arrays as numpy, not through torch: the engine calls them on numpy
# clouds hundreds of times per log (frame selection, diagnostics, overlays), and torch's intra-op threads make such a
# small product far slower on a busy host (8192 points: 9.7 ms with 2 threads while other work ran, 0.36 ms with one,
# 0.29 ms in numpy). Same arithmetic, in the same order.


def _all_numpy(*xs: Any) -> bool:
    return all(isinstance(x, np.ndarray) for x in xs)


def transform_points(a_T_b: torch.Tensor, xyz_b: torch.Tensor) -> torch.Tensor:
    """Map points ``xyz_b (..., N, 3)`` by ``a_T_b (..., 4, 4)`` -> ``xyz_a (..., N, 3)`` (numpy in, numpy out)."""
    _check_trailing("a_T_b", a_T_b, (4, 4))
    if xyz_b.ndim < 2 or xyz_b.shape[-1] != 3:
        raise ShapeError(f"xyz_b must have shape (..., N, 3), got {tuple(xyz_b.shape)}")
    if _all_numpy(a_T_b, xyz_b):
        return xyz_b @ np.swapaxes(a_T_b[..., :3, :3], -1, -2) + a_T_b[..., None, :3, 3]  # type: ignore[return-value]
    return _transform_points(a_T_b, xyz_b)


@numpy_compatible
def _transform_points(a_T_b: torch.Tensor, xyz_b: torch.Tensor) -> torch.Tensor:
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    return xyz_b @ R.transpose(-1, -2) + t[..., None, :]


def project_points(
    K: torch.Tensor, cam_T_x: torch.Tensor, xyz_x: torch.Tensor, min_depth: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pinhole projection of points in frame x into a camera (optical frame: x right, y down, z forward).

    Args:
        K: ``(..., 3, 3)`` intrinsics.
        cam_T_x: ``(..., 4, 4)``.
        xyz_x: ``(..., N, 3)``.
        min_depth: points closer than this (metres along z) are "behind".

    Returns:
        ``uv (..., N, 2)`` pixel coordinates (pixel centres at integer + 0.5 is *not* assumed: a point at the optical
        centre lands on ``(cx, cy)``), ``depth (..., N)`` (z in the camera), ``in_front (..., N)`` bool. ``uv`` of
        points behind the camera is computed with the depth clamped and must be masked by ``in_front``.
    """
    _check_trailing("K", K, (3, 3))
    if _all_numpy(K, cam_T_x, xyz_x):
        xyz_cam = transform_points(cam_T_x, xyz_x)
        depth = xyz_cam[..., 2]
        in_front = depth > min_depth
        z = np.where(in_front, depth, np.asarray(min_depth, depth.dtype))
        uvw = xyz_cam @ np.swapaxes(K, -1, -2)
        return uvw[..., :2] / z[..., None], depth, in_front  # type: ignore[return-value]
    return _project_points(K, cam_T_x, xyz_x, min_depth)


@numpy_compatible
def _project_points(K: torch.Tensor, cam_T_x: torch.Tensor, xyz_x: torch.Tensor, min_depth: float
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    xyz_cam = transform_points(cam_T_x, xyz_x)
    depth = xyz_cam[..., 2]
    in_front = depth > min_depth
    z = torch.where(in_front, depth, torch.full_like(depth, min_depth))
    uvw = xyz_cam @ K.transpose(-1, -2)
    uv = uvw[..., :2] / z[..., None]
    return uv, depth, in_front


# ----------------------------------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------------------------------

#: Rotation from the rig frame (REP-103: x forward, y left, z up) to the volume frame (the paper's East-Down-North:
#: x right, y down, z forward): ``xyz_vol = VOL_R_RIG @ xyz_rig``. The one place this axis change is defined.
VOL_R_RIG = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def vol_T_rig(origin_rig: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """``vol_T_rig`` (4x4, float64): the volume frame's axes (:data:`VOL_R_RIG`) with its origin at ``origin_rig``
    (a point given in rig coordinates, e.g. lifted to the LiDAR height)."""
    o = np.asarray(origin_rig, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = VOL_R_RIG
    T[:3, 3] = -VOL_R_RIG @ o
    return T


# ----------------------------------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------------------------------


@numpy_compatible
def euler_xzy_extrinsic(R: torch.Tensor) -> torch.Tensor:
    """Angles ``(..., 3)`` (a about x, b about z, c about y) with ``R = Ry(c) Rz(b) Rx(a)``: the same decomposition
    as ``scipy.spatial.transform.Rotation.as_euler('xzy')`` (extrinsic), b in [-π/2, π/2]; at gimbal lock c = 0."""
    _check_trailing("R", R, (3, 3))
    sin_b = R[..., 1, 0].clamp(-1.0, 1.0)
    cos_b = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 2, 0] ** 2)
    b = torch.atan2(sin_b, cos_b)
    eps = 1e-6 if R.dtype == torch.float32 else 1e-9
    locked = cos_b < eps
    a = torch.where(locked, torch.atan2(R[..., 2, 1], R[..., 2, 2]), torch.atan2(-R[..., 1, 2], R[..., 1, 1]))
    c = torch.where(locked, torch.zeros_like(b), torch.atan2(-R[..., 2, 0], R[..., 0, 0]))
    return torch.stack([a, b, c], dim=-1)


def _relative(P_pred: torch.Tensor, P_gt: torch.Tensor) -> torch.Tensor:
    _check_trailing("P_pred", P_pred, (4, 4))
    _check_trailing("P_gt", P_gt, (4, 4))
    return se3_inverse(P_pred) @ P_gt


@numpy_compatible
def rre_i2p(P_pred: torch.Tensor, P_gt: torch.Tensor) -> torch.Tensor:
    """Relative rotation error of the image-to-point-cloud papers, in degrees, ``(...,)``.

    ``P_diff = inv(P_pred) @ P_gt``; RRE = sum of the absolute 'xzy' Euler angles of P_diff's rotation.
    """
    P_diff = _relative(P_pred, P_gt)
    return torch.rad2deg(euler_xzy_extrinsic(P_diff[..., :3, :3]).abs().sum(-1))


@numpy_compatible
def rte_i2p(P_pred: torch.Tensor, P_gt: torch.Tensor) -> torch.Tensor:
    """Relative translation error of the image-to-point-cloud papers, in metres: ``‖t(inv(P_pred) @ P_gt)‖``."""
    P_diff = _relative(P_pred, P_gt)
    return torch.linalg.vector_norm(P_diff[..., :3, 3], dim=-1)


@numpy_compatible
def rotation_geodesic_deg(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between two rotations in degrees, ``(...,)``, in [0, 180]. Takes 3x3 rotations or 4x4 poses.

    Uses ``atan2(‖vee(Rd - Rdᵀ)‖/2, (tr Rd - 1)/2)`` with ``Rd = R_predᵀ R_gt``, accurate for small and large angles.
    """
    if tuple(R_pred.shape[-2:]) not in ((3, 3), (4, 4)) or tuple(R_gt.shape[-2:]) not in ((3, 3), (4, 4)):
        raise ShapeError(f"expected (..., 3, 3) or (..., 4, 4), got {tuple(R_pred.shape)} and {tuple(R_gt.shape)}")
    Ra = R_pred[..., :3, :3]
    Rb = R_gt[..., :3, :3]
    Rd = Ra.transpose(-1, -2) @ Rb
    cos = (Rd[..., 0, 0] + Rd[..., 1, 1] + Rd[..., 2, 2] - 1) / 2
    v = torch.stack([Rd[..., 2, 1] - Rd[..., 1, 2], Rd[..., 0, 2] - Rd[..., 2, 0], Rd[..., 1, 0] - Rd[..., 0, 1]], -1)
    sin = torch.linalg.vector_norm(v, dim=-1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


@numpy_compatible
def translation_error_m(P_pred: torch.Tensor, P_gt: torch.Tensor) -> torch.Tensor:
    """``‖t_pred − t_gt‖`` in metres (the LCCNet-style translation error), ``(...,)``."""
    _check_trailing("P_pred", P_pred, (4, 4))
    _check_trailing("P_gt", P_gt, (4, 4))
    return torch.linalg.vector_norm(P_pred[..., :3, 3] - P_gt[..., :3, 3], dim=-1)


def registration_accuracy(rre: Any, rte: Any, max_rre_deg: float = 5.0, max_rte_m: float = 2.0) -> float:
    """Share of samples (a fraction in [0, 1]) with ``RTE < max_rte_m`` and ``RRE < max_rre_deg``.

    ``rre`` and ``rte`` are same-length sequences (numpy, torch or lists) of per-sample errors. NaN counts as a miss.
    """
    rre_a = np.asarray(rre.detach().cpu() if isinstance(rre, torch.Tensor) else rre, dtype=np.float64).reshape(-1)
    rte_a = np.asarray(rte.detach().cpu() if isinstance(rte, torch.Tensor) else rte, dtype=np.float64).reshape(-1)
    if rre_a.shape != rte_a.shape:
        raise ShapeError(f"rre and rte must have the same number of samples, got {rre_a.size} and {rte_a.size}")
    if rre_a.size == 0:
        return math.nan
    ok = (rte_a < max_rte_m) & (rre_a < max_rre_deg)
    return float(ok.mean())
