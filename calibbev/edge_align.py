"""Edge alignment: refine a LiDAR-camera extrinsic so LiDAR edges land on image edges (the engine's last stage).

The network's estimate is coarse (docs/MODEL_CARD.md); this stage polishes it with a classical, targetless objective
in the spirit of Levinson & Thrun (RSS 2013), solved as a robust least-squares problem:

- **LiDAR edges** (:func:`lidar_edges`): the sweep is split into rings (clusters of elevation angle) and each ring is
  sorted by azimuth. Between azimuth neighbours, a range jump marks an occluding contour: the sample is put halfway
  between the two rays, at the near range, which is where the silhouette lies (unbiased to half a step). An intensity
  jump on a continuous surface (lane paint on asphalt) marks a texture edge: the sample is the midpoint of the two
  returns. Only neighbours within a ring are compared: rings are far apart in elevation, so vertical neighbours on
  the ground would give false "jumps" at every grazing return.
- **Image edges** (:func:`edge_map`): Canny edges, and their Euclidean distance transform ``D`` (pixels) with its
  gradient.
- **Objective** (:func:`align`): over frames f, cameras c and samples p, minimise
  ``Σ ρ(D_fc(π(K_c · c_T_a · a_T_lidar · p)))`` with the Geman-McClure ``ρ(d) = d² / (d² + τ²)``, for the pose
  ``a_T_lidar``, with ``τ`` going coarse to fine (16 → 2 px). Samples outside an image cost 1, like a far outlier.
  Levenberg-Marquardt on iteratively reweighted Gauss-Newton steps, a left-invariant update
  ``a_T_lidar · exp(ξ)``, analytic Jacobians. ``a`` is the rig (one pose shared by every camera: the fused estimate)
  or a camera (``c_T_a = I``: that camera alone, optionally with a common scale of its focal lengths as a seventh
  unknown, which exposes wrong intrinsics). :class:`EdgeProblem` stacks the views once for many solves (several
  starts, subsets of the views); :func:`align` is one solve.

Hand-written rather than scipy.optimize: the problem has six unknowns and a few 10^5 residuals whose Jacobian is one
closed-form expression; a dense solver over them costs more than the solve, and a dependency for it is not needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import ConfigDict, Field, field_validator

from calibbev.config_model import ConfigModel
from calibbev.errors import BadInputError

# ----------------------------------------------------------------------------------------------------------------------
# LiDAR edges
# ----------------------------------------------------------------------------------------------------------------------


class EdgeConfig(ConfigModel):
    """How LiDAR edge samples are found in a sweep."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    ring_bin_deg: float = Field(0.02, gt=0)  # elevation histogram bin for ring clustering
    max_ring_width_deg: float = Field(0.6, gt=0)  # a wider cluster is not a ring: the sweep is not a ring scan ...
    max_rings: int = Field(256, ge=1)  # ... nor is one with more clusters than this ...
    min_ring_share: float = Field(0.8, ge=0, le=1)  # ... or with fewer of its points in rings than this
    neighbour_steps: float = Field(3.0, gt=0)  # azimuth neighbours: at most this many median azimuth steps apart
    jump_rel: float = Field(0.1, ge=0)  # a range jump: the far return is this share of the near range farther ...
    jump_abs_m: float = Field(0.3, ge=0)  # ... and at least this much
    intensity_ratio: float = Field(2.0, gt=1)  # a texture edge: intensities differ by this factor ...
    same_surface_rel: float = Field(0.05, ge=0)  # ... between returns whose ranges agree to this share
    min_range_m: float = Field(1.0, ge=0)  # returns nearer than this are not used
    max_intensity_samples: int = Field(800, ge=0)  # at most this many intensity-edge samples per sweep (strided)


@dataclass
class LidarEdges:
    """Edge samples of one sweep in the LiDAR frame: ``xyz (N, 3)`` float64 and ``kind (N,)`` (0 = range jump,
    1 = intensity jump)."""

    xyz: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)


def ring_order(xyz: np.ndarray, cfg: EdgeConfig = EdgeConfig()) -> tuple[np.ndarray, np.ndarray] | None:
    """``(order, ring)``: indices of the points sorted by ring then azimuth, and each sorted point's ring label.

    Rings are runs of occupied bins in the histogram of elevation angles, so the stored point order does not matter.
    Where the elevations do not form clean rings (KITTI's HDL-64: its per-laser corrections smear them), the stored
    order is used when it is a scan order: almost every point then follows an azimuth neighbour of its own ring
    (:func:`_scan_rows`), or a firing order of columns (:func:`_firing_columns`). None when none holds (a
    non-scanning sweep, or a shuffled unclean one).
    """
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))  # elevation and azimuth, once for all
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    for method in (_elevation_rings, _scan_rows, _firing_columns):
        rings = method(xyz, el, az, cfg)
        if rings is not None:
            return rings
    return None


def _firing_columns(xyz: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """The stored order as firing columns: ``n`` lasers fire in turn, so point ``i`` is laser ``i mod n`` (nuScenes'
    HDL-32E sweeps, stored column by column, with per-laser elevations too smeared for the histogram). Accepted for
    the smallest ``n`` of 16, 32, 40, 64, 128 at which points ``n`` apart keep their elevation (to 0.3°) for at least
    ``min_ring_share`` of the points; each ring is then sorted by azimuth."""
    for n in (16, 32, 40, 64, 128):
        if len(el) < 8 * n:
            break
        if np.mean(np.abs(el[n:] - el[:-n]) < 0.3) >= cfg.min_ring_share:
            ring = np.arange(len(el)) % n
            order = np.lexsort((az, ring))
            return order, ring[order]
    return None


def _scan_rows(xyz: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The stored order as rows: consecutive points are neighbours when they are less than 0.5° apart and the step
    is mostly in azimuth; a row breaks elsewhere. Accepted when at least ``min_ring_share`` of the steps are
    neighbour steps."""
    d = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    step = np.degrees(np.arccos(np.einsum("ij,ij->i", d[:-1], d[1:]).clip(-1.0, 1.0)))
    d_el = np.abs(np.diff(el))
    neighbour = (step < 0.5) & (d_el <= 0.5 * step + 0.02)
    if neighbour.mean() < cfg.min_ring_share:
        return None
    return np.arange(len(xyz)), np.r_[0, np.cumsum(~neighbour)]


def _elevation_rings(xyz: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """Rings as runs of occupied bins in the histogram of elevation angles (see :func:`ring_order`)."""
    bins = np.floor((el - el.min()) / cfg.ring_bin_deg).astype(np.int64)
    counts = np.bincount(bins)
    occupied = counts >= max(3, int(2e-4 * len(el)))
    label = np.cumsum(~occupied)  # constant along a run of occupied bins
    run_width = np.bincount(label[occupied], minlength=label.max() + 1) * cfg.ring_bin_deg
    keep = occupied[bins]
    n_rings = int((run_width > 0).sum())
    if run_width.max(initial=0.0) > cfg.max_ring_width_deg or n_rings > cfg.max_rings or \
            keep.mean() < cfg.min_ring_share:
        return None
    ring = label[bins]
    idx = np.flatnonzero(keep)
    order = idx[np.lexsort((az[idx], ring[idx]))]
    return order, ring[order]


def lidar_edges(points: np.ndarray, cfg: EdgeConfig = EdgeConfig()) -> LidarEdges:
    """Edge samples (see the module doc) of a sweep ``points (P, >=3)`` (x, y, z[, intensity]) in the LiDAR frame."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise BadInputError(f"lidar_edges needs points of shape (P, >=3), got {points.shape}")
    xyz = points[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ok = np.isfinite(r) & (r > 1e-6)  # rings are found on every return (a firing order needs them all) ...
    xyz, r = xyz[ok], r[ok]
    inten = points[ok, 3].astype(np.float64) if points.shape[1] > 3 else None
    empty = LidarEdges(np.zeros((0, 3)), np.zeros(0, np.uint8))
    if len(xyz) < 10:
        return empty
    ro = ring_order(xyz, cfg)
    if ro is None:
        return empty
    order, ring = ro
    far = r[order] > cfg.min_range_m  # ... edges only on the returns beyond min_range_m
    order, ring = order[far], ring[far]
    xyz, r = xyz[order], r[order]
    d = xyz / r[:, None]
    cos = np.einsum("ij,ij->i", d[:-1], d[1:]).clip(-1.0, 1.0)
    step = np.arccos(cos)
    same_ring = ring[:-1] == ring[1:]
    if not same_ring.any():
        return empty
    max_step = cfg.neighbour_steps * float(np.median(step[same_ring]))
    nb = same_ring & (step <= max_step)
    a, b = np.flatnonzero(nb), np.flatnonzero(nb) + 1
    ra, rb = r[a], r[b]
    out, kinds = [], []
    # range jumps: the near return is on the contour; the sample goes halfway to the far ray, at the near range
    a_near = rb - ra > np.maximum(cfg.jump_abs_m, cfg.jump_rel * ra)
    b_near = ra - rb > np.maximum(cfg.jump_abs_m, cfg.jump_rel * rb)
    for near, i, j, rn in ((a_near, a, b, ra), (b_near, b, a, rb)):
        m = d[i[near]] + d[j[near]]
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        out.append(m * rn[near, None])
        kinds.append(np.zeros(int(near.sum()), np.uint8))
    if inten is not None:
        inten = inten[order]
        li = np.log(np.maximum(inten, 0.0) + 1e-2 * max(float(np.percentile(inten, 99)), 1e-6))
        surface = np.abs(ra - rb) < cfg.same_surface_rel * np.minimum(ra, rb)
        tex = np.flatnonzero(surface & (np.abs(li[a] - li[b]) > math.log(cfg.intensity_ratio)))
        if len(tex) > cfg.max_intensity_samples:  # lane paint gives many; a strided subset keeps their spread
            tex = tex[np.linspace(0, len(tex) - 1, cfg.max_intensity_samples).round().astype(np.int64)]
        out.append(0.5 * (xyz[a[tex]] + xyz[b[tex]]))
        kinds.append(np.ones(len(tex), np.uint8))
    return LidarEdges(np.concatenate(out), np.concatenate(kinds))


# ----------------------------------------------------------------------------------------------------------------------
# Image edges
# ----------------------------------------------------------------------------------------------------------------------


def canny_edges(image: np.ndarray) -> np.ndarray:
    """Canny edges ``(H, W)`` uint8 of an RGB (or grey) uint8 image, thresholds from the median grey level."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    grey = cv2.GaussianBlur(grey, (3, 3), 0)
    v = float(np.median(grey))
    return cv2.Canny(grey, max(0.0, 0.66 * v), min(255.0, 1.33 * v) + 1)


@dataclass
class EdgeMap:
    """Distance to the nearest image edge, ``dist (H, W)`` float32 in pixels (Euclidean distance transform of the
    Canny edges)."""

    dist: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.dist.shape  # type: ignore[return-value]


def edge_map(image: np.ndarray) -> EdgeMap:
    edges = canny_edges(image)
    dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return EdgeMap(dist.astype(np.float32))


# ----------------------------------------------------------------------------------------------------------------------
# The solver
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class View:
    """One camera in one frame: ``c_T_a`` (4x4; the camera from the frame ``a`` whose pose is solved for), pinhole
    ``K`` (3x3) of the (undistorted) image, its edge map, and the frame's LiDAR edge samples."""

    c_T_a: np.ndarray
    K: np.ndarray
    edges: EdgeMap
    samples: LidarEdges
    camera_id: str = ""


class AlignConfig(ConfigModel):
    """How the edge objective is solved (a schedule of robust scales and what is solved for)."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    taus_px: tuple[float, ...] = Field((16.0, 8.0, 4.0, 2.0), min_length=1)  # Geman-McClure scale, coarse to fine
    iterations: int = Field(12, ge=1)  # LM iterations per scale (at most)
    rotation_only: bool = False  # solve the rotation alone (a single camera constrains translation poorly)
    rotation_first_px: float = Field(0.0, ge=0)  # scales at or above this solve the rotation alone (wider basin)
    focal: bool = False  # also solve a common scale of the views' focal lengths (a camera alone: wrong intrinsics)
    starts_deg: float = Field(0.0, ge=0)  # > 0: also start from rotations ±this about each axis; lowest cost wins
    min_depth_m: float = Field(0.5, gt=0)  # samples nearer to the camera than this are out of view
    step_tol: float = Field(1e-5, gt=0)  # stop a scale when the step is below this (rad / m)

    @field_validator("taus_px")
    @classmethod
    def _positive(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(t <= 0 for t in v):
            raise ValueError(f"every scale must be > 0 px, got {v}")
        return v


@dataclass
class AlignResult:
    a_T_lidar: np.ndarray  # 4x4
    cost_start: float  # mean robust cost at the start, at the finest scale (0 = every sample on an edge, 1 = none)
    cost: float  # the same at the solution
    samples: int  # samples in view at the solution
    inliers: int  # ... of which within the finest scale of an edge
    iterations: int
    focal_scale: float = 1.0  # the focal-length scale the solution needs (1 unless AlignConfig.focal)


class _Stack:
    """All views' samples concatenated for vectorised evaluation, sorted by rig pose ``c_T_a`` (views of one camera
    in different frames share it, so a frame set costs one transform per camera, not one per view)."""

    def __init__(self, views: Sequence[View]) -> None:
        if not views:
            raise BadInputError("edge alignment needs at least one view")
        self.views = list(views)
        poses: list[np.ndarray] = []
        group = []
        for v in views:
            for k, P in enumerate(poses):
                if np.array_equal(P, v.c_T_a):
                    group.append(k)
                    break
            else:
                poses.append(np.asarray(v.c_T_a, np.float64))
                group.append(len(poses) - 1)
        self.c_T_a = np.stack(poses)  # G, 4, 4
        view_group = np.array(group)
        p = np.concatenate([v.samples.xyz for v in views])
        view = np.concatenate([np.full(len(v.samples), k) for k, v in enumerate(views)]).astype(np.int64)
        order = np.argsort(view_group[view], kind="stable")
        self.all_p, self.all_view = p[order], view[order]
        self.view_group = view_group
        shapes = {v.edges.shape for v in views}
        self.size = np.array([[v.edges.shape[1], v.edges.shape[0]] for v in views], np.float64)  # W, H per view
        if len(shapes) == 1:
            self.dist = np.stack([v.edges.dist for v in views])
        else:  # maps of different sizes in one padded stack (a lookup never leaves a map's own size)
            H, W = max(s[0] for s in shapes), max(s[1] for s in shapes)
            self.dist = np.full((len(views), H, W), 1e3, np.float32)
            for k, v in enumerate(views):
                h, w = v.edges.shape
                self.dist[k, :h, :w] = v.edges.dist
        self.K = np.stack([v.K for v in views]).astype(np.float64)
        self.use: np.ndarray | None = None  # per view: take part in the solve (None: all)
        self.scale = 1.0  # common scale of the focal lengths (the solver's 7th unknown when it solves for it)
        self._set(np.ones(len(self.all_p), bool))

    def _set(self, keep: np.ndarray) -> None:
        self.p, self.view = self.all_p[keep], self.all_view[keep]
        self.n_out = int((~keep).sum())
        g = self.view_group[self.view]
        self.bounds = np.searchsorted(g, np.arange(len(self.c_T_a) + 1))  # group k = [bounds[k], bounds[k+1])
        self.fx, self.fy = self.K[self.view, 0, 0], self.K[self.view, 1, 1]
        self.cx, self.cy = self.K[self.view, 0, 2], self.K[self.view, 1, 2]
        self.wh = self.size[self.view]

    def restrict(self, a_T_lidar: np.ndarray, margin_px: float, min_depth: float) -> None:
        """Keep only the (sample, view) pairs that project within ``margin_px`` of their image at ``a_T_lidar``: the
        others cost 1 whatever a small step does (far fewer pairs to evaluate; each sample is in one or two views)."""
        used = np.ones(len(self.all_p), bool) if self.use is None else self.use[self.all_view]
        self._set(used)
        u, v, z = self._project(a_T_lidar)[:3]
        near = np.zeros(len(self.all_p), bool)
        near[used] = (z > min_depth) & (u >= -margin_px) & (v >= -margin_px) & (u <= self.wh[:, 0] + margin_px) & \
            (v <= self.wh[:, 1] + margin_px)
        self._set(near)
        self.n_out = int(used.sum()) - len(self.p)  # samples of the used views left out (each costs 1)

    def _project(self, a_T_lidar: np.ndarray) -> tuple[np.ndarray, ...]:
        c_T_l = self.c_T_a @ a_T_lidar  # G, 4, 4
        pc = np.empty_like(self.p)
        for k in range(len(c_T_l)):
            s = slice(self.bounds[k], self.bounds[k + 1])
            pc[s] = self.p[s] @ c_T_l[k, :3, :3].T + c_T_l[k, :3, 3]
        z = pc[:, 2]
        zs = np.maximum(z, 1e-3)
        u = self.scale * self.fx * pc[:, 0] / zs + self.cx
        v = self.scale * self.fy * pc[:, 1] / zs + self.cy
        return u, v, z, pc, c_T_l

    def evaluate(self, a_T_lidar: np.ndarray, tau: float, min_depth: float, jac: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Per sample: robust cost ρ (N,), distance d (N,), in-view mask (N,), and with ``jac`` the (N, 7) Jacobian of
        d with respect to ξ in ``a_T_lidar · exp(ξ)`` (ξ = rotation vector, translation) and to the log of the focal
        scale."""
        u, v, z, pc, c_T_l = self._project(a_T_lidar)
        inside = (z > min_depth) & (u >= 0) & (v >= 0) & (u <= self.wh[:, 0] - 1.001) & (v <= self.wh[:, 1] - 1.001)
        d = np.full(len(z), np.inf)
        rho = np.ones(len(z))
        J = np.zeros((len(z), 7)) if jac else None
        idx = np.flatnonzero(inside)
        if not len(idx):
            return rho, d, inside, J
        uu, vv, kk = u[idx], v[idx], self.view[idx]
        u0 = np.floor(uu).astype(np.int64)
        v0 = np.floor(vv).astype(np.int64)
        fu, fv = uu - u0, vv - v0
        # bilinear interpolation of the distance; its gradient is the exact one of the interpolant
        D = self.dist
        a00 = D[kk, v0, u0].astype(np.float64)
        a01 = D[kk, v0, u0 + 1].astype(np.float64)
        a10 = D[kk, v0 + 1, u0].astype(np.float64)
        a11 = D[kk, v0 + 1, u0 + 1].astype(np.float64)
        top = a00 + (a01 - a00) * fu
        bot = a10 + (a11 - a10) * fu
        di = top + (bot - top) * fv
        d[idx] = di
        rho[idx] = di * di / (di * di + tau * tau)
        if J is not None:
            gu = (a01 - a00) * (1 - fv) + (a11 - a10) * fv
            gv = bot - top
            X, Y, Z = pc[idx, 0], pc[idx, 1], z[idx]
            fx, fy = self.scale * self.fx[idx], self.scale * self.fy[idx]
            # d(u, v)/d(pc) = [[fx/Z, 0, -fx X/Z²], [0, fy/Z, -fy Y/Z²]]
            gp = np.stack([gu * fx / Z, gv * fy / Z, -(gu * fx * X + gv * fy * Y) / (Z * Z)], -1)  # n, 3
            # d(pc)/dξ = R [-[p]x | I]: translation rows gp R, rotation rows p x (gp R)
            gl = np.empty_like(gp)
            for k in range(len(c_T_l)):
                lo, hi = np.searchsorted(idx, self.bounds[k:k + 2])
                gl[lo:hi] = gp[lo:hi] @ c_T_l[k, :3, :3]
            J[idx, :3] = np.cross(self.p[idx], gl)
            J[idx, 3:6] = gl
            J[idx, 6] = gu * (uu - self.cx[idx]) + gv * (vv - self.cy[idx])  # d(u, v)/d log s = (u - cx, v - cy)
        return rho, d, inside, J


def _exp(xi: np.ndarray) -> np.ndarray:
    """4x4 of ξ = (rotation vector, translation); Rodrigues in numpy (the solver calls it hundreds of times, and the
    torch-backed geometry helpers cost a millisecond per call at this size)."""
    w = np.asarray(xi[:3], np.float64)
    th = float(np.linalg.norm(w))
    Kx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        R = np.eye(3) + Kx
    else:
        R = np.eye(3) + math.sin(th) / th * Kx + (1 - math.cos(th)) / (th * th) * (Kx @ Kx)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = xi[3:]
    return T


class EdgeProblem:
    """Views gathered once (their maps stacked), to be solved many times: from several starts, or over subsets of
    the views (:meth:`solve` with ``use``)."""

    def __init__(self, views: Sequence[View]) -> None:
        self._stack = _Stack(views)
        self.views = self._stack.views

    def solve(self, a_T_lidar: np.ndarray, cfg: AlignConfig = AlignConfig(),
              use: Sequence[bool] | np.ndarray | None = None) -> AlignResult:
        """:func:`align` over all views, or only those where ``use`` (one flag per view) is true."""
        st = self._stack
        st.use = None if use is None else np.asarray(use, bool)
        if st.use is not None and st.use.shape != (len(st.views),):
            raise BadInputError(f"use needs one flag per view ({len(st.views)}), got shape {st.use.shape}")
        return _solve(st, a_T_lidar, cfg)


    def view_costs(self, a_T_lidar: np.ndarray, reference: np.ndarray, tau: float = 3.0, min_depth: float = 0.5,
                   focal_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Mean robust cost per view ``(V,)`` at ``a_T_lidar`` (with the views' focal lengths scaled by
        ``focal_scale``), and the sample count per view ``(V,)``.

        Each view's samples are those in view at ``reference`` (the same set for every pose scored against that
        reference, so costs of different poses compare pairwise); a sample a pose moves out of view costs 1, the
        cost of a sample on no edge. Views with no sample in view at ``reference`` get cost 1 and count 0.
        """
        st = self._stack
        st.use = None
        st._set(np.ones(len(st.all_p), bool))
        st.scale = 1.0
        inside_ref = st.evaluate(np.asarray(reference, np.float64), tau, min_depth, False)[2]
        st.scale = float(focal_scale)
        try:
            rho = st.evaluate(np.asarray(a_T_lidar, np.float64), tau, min_depth, False)[0]
        finally:
            st.scale = 1.0
        n_views = len(st.views)
        counts = np.bincount(st.view, weights=inside_ref.astype(np.float64), minlength=n_views)
        sums = np.bincount(st.view, weights=np.where(inside_ref, rho, 0.0), minlength=n_views)
        costs = np.where(counts > 0, sums / np.maximum(counts, 1), 1.0)
        return costs, counts.astype(np.int64)


def align(views: Sequence[View], a_T_lidar: np.ndarray, cfg: AlignConfig = AlignConfig()) -> AlignResult:
    """Refine ``a_T_lidar`` (4x4) against ``views`` (see the module doc). At each scale a step is kept only when it
    lowers the robust cost. With ``cfg.starts_deg``, six more starts rotated about each axis of ``a``; the result is
    the one with the lowest cost at the finest scale."""
    return EdgeProblem(views).solve(a_T_lidar, cfg)


def _solve(st: _Stack, a_T_lidar: np.ndarray, cfg: AlignConfig) -> AlignResult:
    best = _align_from(st, np.asarray(a_T_lidar, np.float64), cfg)
    if cfg.starts_deg > 0:
        cost_start = best.cost_start
        for axis in range(3):
            for sign in (-1.0, 1.0):
                w = np.zeros(6)
                w[axis] = sign * math.radians(cfg.starts_deg)
                r = _align_from(st, np.asarray(a_T_lidar, np.float64) @ _exp(w), cfg)
                best = r if r.cost < best.cost else best
        best.cost_start = cost_start
    return best


def _mean_cost(st: _Stack, T: np.ndarray, tau: float, cfg: AlignConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Mean robust cost over every sample of the used views (those out of view cost 1), with d and the in-view mask
    of the samples in view."""
    st.restrict(T, margin_px=0.0, min_depth=cfg.min_depth_m)
    rho, d, inside, _ = st.evaluate(T, tau, cfg.min_depth_m, False)
    return (float(rho.sum()) + st.n_out) / max(len(rho) + st.n_out, 1), d, inside


def _align_from(st: _Stack, a_T_lidar: np.ndarray, cfg: AlignConfig) -> AlignResult:
    if len(st.all_p) == 0:
        raise BadInputError("edge alignment: no LiDAR edge samples in any view")
    T = np.asarray(a_T_lidar, np.float64).copy()
    st.scale = 1.0
    fine = cfg.taus_px[-1]
    cost_start = _mean_cost(st, T, fine, cfg)[0]
    iters = 0
    for tau in cfg.taus_px:
        lam = 1e-3
        st.restrict(T, margin_px=4 * tau + 16, min_depth=cfg.min_depth_m)
        rot_only = cfg.rotation_only or (cfg.rotation_first_px > 0 and tau >= cfg.rotation_first_px)
        dof = [0, 1, 2] if rot_only else [0, 1, 2, 3, 4, 5]
        if cfg.focal:
            dof.append(6)
        rho, d, inside, J = st.evaluate(T, tau, cfg.min_depth_m, True)
        cost = float(rho.sum())
        for _ in range(cfg.iterations):
            iters += 1
            assert J is not None
            di = np.where(inside, d, 0.0)
            w = np.where(inside, 2 * tau * tau / (di * di + tau * tau) ** 2, 0.0)  # IRLS weight ρ'(d)/d
            Jd = J[:, dof]
            Hd = (Jd * w[:, None]).T @ Jd
            g = (Jd * (w * di)[:, None]).sum(0)
            improved = False
            scale = st.scale
            for _try in range(6):
                A = Hd + lam * np.diag(np.diag(Hd) + 1e-9)
                try:
                    step = -np.linalg.solve(A, g)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                xi = np.zeros(7)
                xi[dof] = step
                T_new = T @ _exp(xi[:6])
                st.scale = scale * math.exp(xi[6])
                rho_n, d_n, inside_n, J_n = st.evaluate(T_new, tau, cfg.min_depth_m, True)
                if rho_n.sum() < cost:
                    T, rho, d, inside, J, cost = T_new, rho_n, d_n, inside_n, J_n, float(rho_n.sum())
                    lam = max(lam / 3, 1e-7)
                    improved = True
                    break
                st.scale = scale
                lam *= 4
            if not improved or np.abs(step).max() < cfg.step_tol:
                break
    cost_end, d, inside = _mean_cost(st, T, fine, cfg)
    focal_scale = st.scale
    st.scale = 1.0
    return AlignResult(a_T_lidar=T, cost_start=cost_start, cost=cost_end, samples=int(inside.sum()),
                       inliers=int((inside & (d < fine)).sum()), iterations=iters, focal_scale=focal_scale)
