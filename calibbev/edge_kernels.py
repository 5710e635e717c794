"""Compiled inner loops of the edge objective (:class:`calibbev.edge_align._Stack`): each sample projected, its
distance looked up bilinearly in its view's distance map, its Geman-McClure cost and, for the solver, its row of the
Jacobian, in one pass over the samples.

Written with numba (already a dependency, for the point encoder's sampling) rather than as numpy array
expressions: those made some thirty full-length temporaries per evaluation (and ``np.hypot`` over every sample),
and the evaluation is most of the edge stage's time (the solver calls it some 10^4 times per log). Measured on a
moving 6-camera log: 2.6 times faster per evaluation (docs/BENCHMARKS.md, "Engine"). The arithmetic is that of the
numpy expressions it replaced, in the same order, so results agree with them to rounding; the tests compare it with
an independent computation (scipy's ``map_coordinates``) and the Jacobian with finite differences.

Compiled on first use and cached on disk (numba's cache, next to this file or, where that is read-only, in the user's
cache directory: ``NUMBA_CACHE_DIR`` moves it); ``parallel=False``, since the engine's torch threads share the cores.

Shapes: ``N`` samples sorted by group, ``G`` groups (``bounds (G + 1,)``: group ``k`` is ``[bounds[k], bounds[k+1])``),
``c_T_l (G, 4, 4)`` each group's camera from the LiDAR; per sample ``p (N, 3)`` in the LiDAR's frame and ``attr``-like
arrays ``(N,)``; ``R (M, 3, 3)``, ``t (M, 3)`` each sample's own motion (``M = N``) or none (``M = 0``);
``dist`` every map as one flat float32 array, ``flat0 (N,)`` each sample's map offset in it, ``W`` the maps' row
length.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np


@functools.cache
def kernel() -> Callable[..., None]:
    """The compiled :func:`_evaluate` loop (compiled on first use, about 1 s; then loaded from numba's cache in
    about 0.25 s). Where no cache directory is writable (numba raises then), it is compiled without one in every
    process.

    ``kernel()(bounds, c_T_l, p, R, t, fx, fy, cx, cy, wmax, hmax, flat0, W, dist, scale, tau, min_depth, rho, d,
    inside, J, jac)`` fills ``rho (N,)`` (the Geman-McClure cost, 1 behind ``min_depth``), ``d (N,)`` (the distance to
    an edge, inf behind it), ``inside (N,)`` bool and, when ``jac``, ``J (N, 7)``: the distance's derivatives by ξ in
    ``a_T_lidar · exp(ξ)`` (rotation vector, translation) and by the log of the focal scale (0 behind ``min_depth``).
    """
    import numba

    try:
        return numba.njit(cache=True, error_model="numpy")(_evaluate)  # type: ignore[no-any-return]
    except RuntimeError:  # "cannot cache function ...: no locator available" (a read-only install, no home)
        return numba.njit(cache=False, error_model="numpy")(_evaluate)  # type: ignore[no-any-return]


def _evaluate(bounds: np.ndarray, c_T_l: np.ndarray, p: np.ndarray, R: np.ndarray, t: np.ndarray,
              fx: np.ndarray, fy: np.ndarray, cx: np.ndarray, cy: np.ndarray, wmax: np.ndarray,
              hmax: np.ndarray, flat0: np.ndarray, W: int, dist: np.ndarray, scale: float, tau: float,
              min_depth: float, rho: np.ndarray, d: np.ndarray, inside: np.ndarray, J: np.ndarray,
              jac: bool) -> None:  # pragma: no cover - compiled
    """The loop :func:`kernel` compiles (its arguments there); plain Python as written, far too slow uncompiled."""
    tau2 = tau * tau
    moving = R.shape[0] > 0  # each sample's own motion and camera, after the group's pose
    for k in range(len(bounds) - 1):
        # the group's pose in locals (read once, not per sample)
        m00, m01, m02, m03 = c_T_l[k, 0, 0], c_T_l[k, 0, 1], c_T_l[k, 0, 2], c_T_l[k, 0, 3]
        m10, m11, m12, m13 = c_T_l[k, 1, 0], c_T_l[k, 1, 1], c_T_l[k, 1, 2], c_T_l[k, 1, 3]
        m20, m21, m22, m23 = c_T_l[k, 2, 0], c_T_l[k, 2, 1], c_T_l[k, 2, 2], c_T_l[k, 2, 3]
        for i in range(bounds[k], bounds[k + 1]):
            px, py, pz = p[i, 0], p[i, 1], p[i, 2]
            x = px * m00 + py * m01 + pz * m02 + m03
            y = px * m10 + py * m11 + pz * m12 + m13
            z = px * m20 + py * m21 + pz * m22 + m23
            if moving:
                x, y, z = (R[i, 0, 0] * x + R[i, 0, 1] * y + R[i, 0, 2] * z + t[i, 0],
                           R[i, 1, 0] * x + R[i, 1, 1] * y + R[i, 1, 2] * z + t[i, 1],
                           R[i, 2, 0] * x + R[i, 2, 1] * y + R[i, 2, 2] * z + t[i, 2])
            zs = max(z, 1e-3)
            sfx, sfy = scale * fx[i], scale * fy[i]
            u = sfx * x / zs + cx[i]
            v = sfy * y / zs + cy[i]
            front = z > min_depth
            inside[i] = front and u >= 0 and v >= 0 and u <= wmax[i] and v <= hmax[i]
            if not front:
                d[i], rho[i] = np.inf, 1.0
                if jac:
                    for j in range(7):
                        J[i, j] = 0.0
                continue
            # a sample beyond the border: at the nearest image point plus its distance from it
            uc = min(max(u, 0.0), wmax[i])
            vc = min(max(v, 0.0), hmax[i])
            eu, ev = u - uc, v - vc
            beyond = eu != 0 or ev != 0
            out = np.hypot(eu, ev) if beyond else 0.0  # (hypot is slow: only where needed)
            # bilinear interpolation of the distance; its gradient is the exact one of the interpolant
            u0, v0 = int(uc), int(vc)  # floor: uc, vc >= 0
            fu, fv = uc - u0, vc - v0
            at = flat0[i] + v0 * W + u0
            a00, a01 = np.float64(dist[at]), np.float64(dist[at + 1])
            a10, a11 = np.float64(dist[at + W]), np.float64(dist[at + W + 1])
            top = a00 + (a01 - a00) * fu
            bot = a10 + (a11 - a10) * fu
            di = top + (bot - top) * fv + out
            d[i] = di
            rho[i] = di * di / (di * di + tau2)
            if not jac:
                continue
            safe = max(out, 1e-12)
            gu = eu / safe if eu != 0 else (a01 - a00) * (1 - fv) + (a11 - a10) * fv
            gv = ev / safe if ev != 0 else bot - top
            # d(u, v)/d(pc) = [[fx/Z, 0, -fx X/Z²], [0, fy/Z, -fy Y/Z²]]
            g0, g1, g2 = gu * sfx / z, gv * sfy / z, -(gu * sfx * x + gv * sfy * y) / (z * z)
            if moving:  # back through the sample's own rotation
                g0, g1, g2 = (g0 * R[i, 0, 0] + g1 * R[i, 1, 0] + g2 * R[i, 2, 0],
                              g0 * R[i, 0, 1] + g1 * R[i, 1, 1] + g2 * R[i, 2, 1],
                              g0 * R[i, 0, 2] + g1 * R[i, 1, 2] + g2 * R[i, 2, 2])
            # d(pc)/dξ = R [-[p]x | I]: translation rows g R, rotation rows p x (g R)
            l0 = g0 * m00 + g1 * m10 + g2 * m20
            l1 = g0 * m01 + g1 * m11 + g2 * m21
            l2 = g0 * m02 + g1 * m12 + g2 * m22
            J[i, 0] = py * l2 - pz * l1
            J[i, 1] = pz * l0 - px * l2
            J[i, 2] = px * l1 - py * l0
            J[i, 3], J[i, 4], J[i, 5] = l0, l1, l2
            J[i, 6] = gu * (u - cx[i]) + gv * (v - cy[i])  # d(u, v)/d log s = (u - cx, v - cy)
