"""The benchmark perturbation protocols (docs/ARCHITECTURE.md, "Metrics and protocols") as seeded samplers of
4x4 perturbations.

A perturbation ``P`` is defined in the **volume frame** (x right, y down = vertical, z forward; see
:data:`calibbev.geometry.VOL_R_RIG`) and applied to the LiDAR: the mis-calibrated initial guess is

    vol_T_lidar_init = P @ vol_T_lidar_gt
    (equivalently rig_T_lidar_init = rig_T_vol @ P @ vol_T_rig @ rig_T_lidar_gt)

so the correction the network has to predict, in the volume frame, is ``Δ_vol = inv(P)``.

Distributions (all independent, uniform, half-open intervals as numpy draws them):

==========  ===========================================================  ===============================================
protocol    rotation: angles (θ about x, φ about y, ψ about z),            translation (x, y, z) in metres
            ``R = Rz(ψ) Ry(φ) Rx(θ)``
==========  ===========================================================  ===============================================
planar360   θ = ψ = 0, φ ~ U(-180°, 180°) (a full turn about vertical)    x, z ~ U(-10, 10), y = 0
sixdof      θ, φ, ψ ~ U(-20°, 20°)                                        x, y, z ~ U(-1.5, 1.5)
drift       θ, φ, ψ ~ U(-3°, 3°)                                          x, y, z ~ U(-0.2, 0.2)
mix         each sample draws one of the three above with equal probability (training only)
==========  ===========================================================  ===============================================

"±360°" in the paper's wording and U(-180°, 180°) are the same distribution of rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibbev.errors import BadInputError
from calibbev.geometry import euler_zyx_to_matrix, se3_inverse


@dataclass(frozen=True)
class Protocol:
    """Half-ranges of a uniform perturbation, per volume axis (x right, y down, z forward)."""

    name: str
    rot_max_deg: tuple[float, float, float]  # half-range of (θ, φ, ψ), degrees
    trans_max_m: tuple[float, float, float]  # half-range of (tx, ty, tz), metres


PROTOCOLS: dict[str, Protocol] = {
    "planar360": Protocol("planar360", (0.0, 180.0, 0.0), (10.0, 0.0, 10.0)),
    "sixdof": Protocol("sixdof", (20.0, 20.0, 20.0), (1.5, 1.5, 1.5)),
    "drift": Protocol("drift", (3.0, 3.0, 3.0), (0.2, 0.2, 0.2)),
}
PROTOCOL_NAMES = (*PROTOCOLS, "mix")


def get_protocol(name: str) -> Protocol:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise BadInputError(f"unknown perturbation protocol {name!r}; expected one of {', '.join(PROTOCOLS)}") from None


def _draw(protocol: Protocol, n: int, rng: np.random.Generator) -> np.ndarray:
    rot = np.deg2rad(np.asarray(protocol.rot_max_deg))
    trans = np.asarray(protocol.trans_max_m)
    angles = rng.uniform(-1.0, 1.0, size=(n, 3)) * rot
    t = rng.uniform(-1.0, 1.0, size=(n, 3)) * trans
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = euler_zyx_to_matrix(angles)
    P[:, :3, 3] = t
    return P


def sample_perturbations(protocol: str, n: int, seed: int | np.random.Generator | None = None,
                         mix_weights: dict[str, float] | None = None) -> np.ndarray:
    """Draw ``n`` perturbations ``P (n, 4, 4)`` float64 of the named protocol (see the module docstring).

    ``seed`` is an int (reproducible), a ``numpy.random.Generator`` (advanced in place) or None (fresh entropy).
    ``mix_weights`` (protocol name -> weight) changes the shares of ``mix`` (default: equal).
    """
    if n < 0:
        raise BadInputError(f"n must be >= 0, got {n}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if protocol != "mix":
        return _draw(get_protocol(protocol), n, rng)
    w = np.ones(len(PROTOCOLS)) if mix_weights is None else np.array(
        [float(mix_weights.get(name, 0.0)) for name in PROTOCOLS])
    for name in mix_weights or {}:
        get_protocol(name)
    if not np.all(w >= 0) or w.sum() <= 0:
        raise BadInputError(f"mix weights must be >= 0 and not all zero, got {mix_weights}")
    which = rng.choice(len(PROTOCOLS), size=n, p=w / w.sum())
    out = np.empty((n, 4, 4))
    for i, proto in enumerate(PROTOCOLS.values()):
        idx = np.flatnonzero(which == i)
        out[idx] = _draw(proto, idx.size, rng)
    return out


def perturb_extrinsic(rig_T_lidar: np.ndarray, P_vol: np.ndarray, vol_T_rig: np.ndarray) -> np.ndarray:
    """The mis-calibrated initial guess ``rig_T_lidar_init = inv(vol_T_rig) @ P_vol @ vol_T_rig @ rig_T_lidar``.

    Shapes broadcast: ``rig_T_lidar (..., 4, 4)``, ``P_vol (..., 4, 4)``, ``vol_T_rig (4, 4)``.
    """
    return se3_inverse(vol_T_rig) @ P_vol @ vol_T_rig @ rig_T_lidar


def correction_in_rig(P_vol: np.ndarray, vol_T_rig: np.ndarray) -> np.ndarray:
    """The ground-truth correction in the rig frame, ``Δ_rig`` with ``rig_T_lidar_gt = Δ_rig @ rig_T_lidar_init``."""
    return se3_inverse(vol_T_rig) @ se3_inverse(P_vol) @ vol_T_rig


def offset_pose(rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """A rigid offset ``(4, 4)`` of exactly ``rot_deg`` degrees about a uniformly random axis and ``trans_m`` metres
    in a uniformly random direction: ``prior = truth @ offset_pose(...)`` is a prior that far from the truth (the
    real-data and decision benchmarks use it)."""
    from calibbev.geometry import axis_angle_to_matrix, make_se3

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return make_se3(np.asarray(axis_angle_to_matrix(axis * np.radians(rot_deg))), direction * trans_m)


def trained_range(protocol: str) -> Protocol:
    """The half-ranges a network trained on ``protocol`` has seen: the protocol's own, or for ``mix`` the largest of
    its protocols' per axis (a mix with planar360 has seen any turn about the vertical)."""
    if protocol != "mix":
        return get_protocol(protocol)
    rot = np.max([p.rot_max_deg for p in PROTOCOLS.values()], axis=0)
    trans = np.max([p.trans_max_m for p in PROTOCOLS.values()], axis=0)
    return Protocol("mix", tuple(float(x) for x in rot), tuple(float(x) for x in trans))  # type: ignore[arg-type]


def _euler_zyx(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both (θ, φ, ψ) in radians with ``R = Rz(ψ) Ry(φ) Rx(θ)`` (``R (3, 3)``): the one with |φ| <= 90° and its twin
    (θ + π, π - φ, ψ + π), wrapped to (-π, π]."""
    phi = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    theta = np.arctan2(R[2, 1], R[2, 2])
    psi = np.arctan2(R[1, 0], R[0, 0])
    a = np.array([theta, phi, psi])
    b = np.array([theta + np.pi, np.pi - phi, psi + np.pi])
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    return wrap(a), wrap(b)


def range_excess(protocol: Protocol, P_vol: np.ndarray, margin: float = 0.25, min_deg: float = 1.0,
                 min_m: float = 0.05) -> float:
    """How far the perturbation ``P_vol (4, 4)`` (volume frame, as :func:`sample_perturbations` draws them) lies
    outside ``protocol``'s half-ranges widened by ``margin`` (a fraction) and at least ``min_deg`` / ``min_m`` per
    axis: the largest ratio |value| / allowed over the six axes, of whichever of the rotation's two Euler forms is
    lower; ``<= 1`` means inside."""
    rot_ok = np.maximum(np.asarray(protocol.rot_max_deg) * (1 + margin), min_deg)
    trans_ok = np.maximum(np.asarray(protocol.trans_max_m) * (1 + margin), min_m)
    t = np.abs(P_vol[:3, 3]) / trans_ok
    best = min(float(np.max(np.abs(np.degrees(e)) / rot_ok)) for e in _euler_zyx(P_vol[:3, :3]))
    return max(best, float(t.max()))
