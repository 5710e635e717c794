"""Intensity alignment: the normalised information distance (NID) between LiDAR intensity and image grey level, as a
second objective next to the edge objective of :mod:`calibbev.edge_align` (in the spirit of Pandey et al., JFR 2015,
and of koide3's direct_visual_lidar_calibration, which score NID between equalised intensities).

- **Inputs** (:class:`IntensityView`): per camera and frame, the sweep's returns the camera sees (a depth-buffer
  test, :func:`calibbev.engine.visibility.hidden`, so a hidden return does not vote), their intensities and the
  image's grey level, both histogram-equalised (ranks, so a LiDAR's intensity scale and a camera's exposure do not
  matter), the grey image blurred once per scale of the coarse-to-fine schedule.
- **Objective** (:meth:`NidProblem.cost`): the joint histogram of (intensity, grey) over every view's returns in
  view, with linear (two-bin) voting so that it changes smoothly with the pose;
  ``NID = (H(X, Y) - I(X; Y)) / H(X, Y)`` (0: one determines the other, 1: independent).
- **Solve** (:meth:`NidProblem.solve`): Nelder-Mead over the six pose parameters (the cost has no useful analytic
  gradient), from coarse to fine image blur, with the simplex bounded to ``step_deg`` / ``step_m`` at the start of
  each scale. scipy's implementation is used: a well-kept solver for a six-parameter, derivative-free problem.

docs/RESULTS.md, "Objective terms on real data", compares it alone and with the edge term on the real sets: on them,
it did not help (it is nearly flat in translation and in one rotation axis on the KITTI raw sequence), so the
engine's decision uses the edge objective; this module is the measured alternative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize

from calibbev.edge_align import _exp
from calibbev.errors import BadInputError


def equalised(x: np.ndarray) -> np.ndarray:
    """Histogram equalisation of values ``x (N,)``: each value's rank in [0, 1] (ties share the mean rank)."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return np.zeros(len(x))
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    cum = np.cumsum(counts)
    mid = (cum - (counts - 1) / 2.0 - 1) / (len(x) - 1)
    return mid[inv]


@dataclass
class IntensityView:
    """One camera in one frame: ``c_T_a`` (4x4, camera from the solved frame ``a``), pinhole ``K`` (3x3), the grey
    image ``grey (H, W)`` uint8, the returns ``xyz (N, 3)`` it sees (frame of the LiDAR) and their equalised
    intensities ``inten (N,)`` in [0, 1]."""

    c_T_a: np.ndarray
    K: np.ndarray
    grey: np.ndarray
    xyz: np.ndarray
    inten: np.ndarray


class NidProblem:
    """NID between LiDAR intensity and image grey over a set of views, for poses ``a_T_lidar`` (4x4)."""

    def __init__(self, views: Sequence[IntensityView], bins: int = 16, blur_px: Sequence[float] = (4.0, 1.0)) -> None:
        if not views:
            raise BadInputError("intensity alignment needs at least one view")
        self.views = list(views)
        self.bins = bins
        self.blur_px = tuple(blur_px)
        # per scale and view: the equalised grey image, blurred (float32 in [0, 1])
        self._grey = {b: [self._prep(v.grey, b) for v in self.views] for b in self.blur_px}
        self.blur = self.blur_px[-1]

    @staticmethod
    def _prep(grey: np.ndarray, blur: float) -> np.ndarray:
        g = cv2.equalizeHist(grey)
        if blur > 0:
            g = cv2.GaussianBlur(g, (0, 0), blur)
        return g.astype(np.float32) / 255.0

    def _pairs(self, a_T_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for v, grey in zip(self.views, self._grey[self.blur], strict=True):
            c_T_l = v.c_T_a @ a_T_lidar
            pc = v.xyz @ c_T_l[:3, :3].T + c_T_l[:3, 3]
            z = pc[:, 2]
            ok = z > 0.5
            zs = np.where(ok, z, 1.0)
            u = v.K[0, 0] * pc[:, 0] / zs + v.K[0, 2]
            w = v.K[1, 1] * pc[:, 1] / zs + v.K[1, 2]
            h, wd = grey.shape
            ok &= (u >= 0) & (w >= 0) & (u <= wd - 1.001) & (w <= h - 1.001)
            uu, ww = u[ok], w[ok]
            u0, w0 = np.floor(uu).astype(np.int64), np.floor(ww).astype(np.int64)
            fu, fw = uu - u0, ww - w0
            g = (grey[w0, u0] * (1 - fu) * (1 - fw) + grey[w0, u0 + 1] * fu * (1 - fw) +
                 grey[w0 + 1, u0] * (1 - fu) * fw + grey[w0 + 1, u0 + 1] * fu * fw)
            xs.append(v.inten[ok])
            ys.append(g)
        return np.concatenate(xs), np.concatenate(ys)

    def cost(self, a_T_lidar: np.ndarray) -> float:
        """NID in [0, 1] at ``a_T_lidar`` (1 when fewer than 100 returns are in view)."""
        x, y = self._pairs(np.asarray(a_T_lidar, np.float64))
        if len(x) < 100:
            return 1.0
        B = self.bins
        # linear voting: each pair splits its weight between the two nearest bin centres on each axis
        fx = np.clip(x * (B - 1), 0, B - 1 - 1e-9)
        fy = np.clip(y * (B - 1), 0, B - 1 - 1e-9)
        ix, iy = fx.astype(np.int64), fy.astype(np.int64)
        ax, ay = fx - ix, fy - iy
        H = np.zeros(B * B)
        for dx, wx in ((0, 1 - ax), (1, ax)):
            for dy, wy in ((0, 1 - ay), (1, ay)):
                H += np.bincount((ix + dx) * B + iy + dy, weights=wx * wy, minlength=B * B)
        p = H / H.sum()
        P = p.reshape(B, B)

        def ent(q: np.ndarray) -> float:
            q = q[q > 0]
            return float(-np.sum(q * np.log(q)))

        hj = ent(p)
        mi = ent(P.sum(1)) + ent(P.sum(0)) - hj
        return (hj - mi) / hj if hj > 0 else 1.0

    def solve(self, a_T_lidar: np.ndarray, step_deg: float = 1.0, step_m: float = 0.05, max_evals: int = 300,
              rotation_only: bool = False) -> np.ndarray:
        """The pose near ``a_T_lidar`` with the lowest NID: Nelder-Mead over ξ in ``a_T_lidar · exp(ξ)`` at each blur
        scale in turn, the initial simplex ``step_deg`` / ``step_m`` wide (halved at each finer scale)."""
        T = np.asarray(a_T_lidar, np.float64).copy()
        dof = 3 if rotation_only else 6
        scale = 1.0
        for b in self.blur_px:
            self.blur = b

            def f(x: np.ndarray, T0: np.ndarray = T) -> float:
                xi = np.zeros(6)
                xi[:dof] = x
                return self.cost(T0 @ _exp(xi))

            steps = np.r_[np.full(3, np.radians(step_deg)), np.full(3, step_m)][:dof] * scale
            simplex = np.vstack([np.zeros(dof), np.diag(steps)])
            r = minimize(f, np.zeros(dof), method="Nelder-Mead",
                         options={"initial_simplex": simplex, "maxfev": max_evals, "xatol": 1e-5, "fatol": 1e-6})
            xi = np.zeros(6)
            xi[:dof] = r.x
            T = T @ _exp(xi)
            scale *= 0.5
        self.blur = self.blur_px[-1]
        return T


def intensity_view(c_T_a: np.ndarray, K: np.ndarray, image: np.ndarray, points: np.ndarray,
                   visible: np.ndarray | None = None, max_points: int = 4000) -> IntensityView:
    """An :class:`IntensityView` from an RGB or grey uint8 ``image`` and a sweep ``points (P, >=4)`` (x, y, z,
    intensity), keeping the returns where ``visible (P,)`` (all when None), at most ``max_points`` (an even subset)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise BadInputError(f"intensity alignment needs points (P, >=4) with an intensity, got {points.shape}")
    keep = np.ones(len(points), bool) if visible is None else np.asarray(visible, bool)
    idx = np.flatnonzero(keep & np.isfinite(points[:, :4]).all(1))
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).round().astype(np.int64)]
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    inten = equalised(points[:, 3].astype(np.float64))[idx] if len(idx) else np.zeros(0)
    return IntensityView(np.asarray(c_T_a, np.float64), np.asarray(K, np.float64), grey,
                         points[idx, :3].astype(np.float64), inten)
