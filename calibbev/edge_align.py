"""Edge alignment: refine a LiDAR-camera extrinsic so LiDAR edges land on image edges (the engine's last stage).

The network's estimate is coarse (docs/MODEL_CARD.md); this stage polishes it with a classical, targetless objective
in the spirit of Levinson & Thrun (RSS 2013), solved as a robust least-squares problem:

- **LiDAR edges** (:func:`lidar_edges`): the sweep is split into rings (:func:`find_rings`) and each ring is sorted by
  azimuth. Between azimuth neighbours, a range jump marks an occluding contour: the sample is put halfway between
  the two rays, at the near range, which is where the silhouette lies (unbiased to half a step). An intensity jump on
  a continuous surface (lane paint on asphalt) marks a texture edge: the sample is the midpoint of the two returns.
  Only neighbours within a ring are compared: rings are far apart in elevation, so vertical neighbours on the
  ground would give false "jumps" at every grazing return. Rings come, in this order of preference, from the
  cloud's own ring field (``ring``, ``laser_id``, ``channel``, ``line``; ``LidarSweep.ring`` of
  :mod:`calibbev.data.frame`), the histogram of elevation angles (clean rings), the stored order (scan rows,
  firing columns), or elevation clusters per azimuth sector tracked around the turn (non-uniform beam spacing,
  per-laser smear, any point order, dropped returns). Ring geometry is about the sensor's ``origin`` in the cloud's
  frame: given, or, for a cloud in another frame (a vehicle frame with its origin on the ground) whose rings do not
  form about its origin, estimated (:func:`estimate_origin`: the axis from the ground rings, the height that makes
  the returns most ring-like). A cloud that is no ring scan (merged raster scanners) falls back to a spherical range
  image about an estimated viewpoint, rows taking the place of rings. Samples are returned in the cloud's frame,
  with the method, the ring count and the origin used (:class:`LidarEdges`). docs/RESULTS.md, "LiDAR rings from any
  spinning LiDAR", has the measurements.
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import ConfigDict, Field, field_validator

from calibbev.config_model import ConfigModel
from calibbev.edge_kernels import kernel as edge_kernel
from calibbev.errors import BadInputError, ShapeError
from calibbev.image_edges import EdgeMap as EdgeMap  # re-exported: the objective's users build maps from here
from calibbev.image_edges import canny_edges as canny_edges
from calibbev.image_edges import edge_map as edge_map
from calibbev.image_edges import reduced_K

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
    texture_runs: bool = True  # ... and only a step between two even runs (no lone speckle of a noisy return)
    min_range_m: float = Field(1.0, ge=0)  # returns nearer than this are not used
    max_intensity_samples: int = Field(800, ge=0)  # at most this many intensity-edge samples per sweep (strided)
    # rings by elevation clustering per azimuth sector (_sector_rings)
    sector_points: int = Field(600, ge=50)  # about this many returns per azimuth sector
    max_plateau_slope: float = Field(0.25, gt=0)  # a ring scan: the count of elevation gaps above a threshold is
    #                                               this flat (log change over 0.4 decades of the threshold)
    track_tol: float = Field(0.35, gt=0, lt=0.5)  # a cluster continues a ring within this share of the ring spacing
    track_tol_max_deg: float = Field(1.0, gt=0)  # ... and within this
    # the sensor's origin when the cloud is not in the sensor's frame (estimate_origin)
    origin_search: bool = True  # estimate it when no ring forms about the cloud's origin
    origin_search_points: int = Field(12000, ge=1000)  # a strided subset of this many returns scores each candidate
    origin_box_m: float = Field(2.5, gt=0)  # search within this (x, y) of the ground rings' axis
    # the non-ring fallback: a spherical range image
    range_image_deg: float = Field(0.2, gt=0)  # its row height and z-buffer cell
    range_image_gap_deg: float = Field(1.0, gt=0)  # row neighbours at most this far apart in azimuth


@dataclass
class LidarEdges:
    """Edge samples of one sweep in the cloud's frame: ``xyz (N, 3)`` float64 and ``kind (N,)`` (0 = range jump,
    1 = intensity jump); how its neighbours were found (``method``: ``ring_field``, ``elevation_histogram``,
    ``sector_clusters``, ``scan_rows``, ``firing_columns``, ``range_image``; "" when the sweep was too small), the
    number of rings (0 for the range image) and the viewpoint the geometry was computed about (``origin (3,)``, the
    sensor's position in the cloud's frame: given, estimated, or the cloud's origin).

    Samples of a rolling sweep can carry, per sample, where the LiDAR measured it (``measured (N, 3)``, in the
    LiDAR's frame at the sample's own instant ``t_i``) and the rig's motion from that instant to the sweep's stamp
    (``motion (N, 4, 4)``, ``base(t_s)_T_base(t_i)``), ``xyz`` then being the sample moved to the stamp through an
    extrinsic: a solve moves each sample through the pose it is solving for instead (:class:`View`'s ``sample_T``;
    :func:`calibbev.engine.motion.timed_samples`)."""

    xyz: np.ndarray
    kind: np.ndarray
    method: str = ""
    rings: int = 0
    origin: np.ndarray | None = None
    measured: np.ndarray | None = None
    motion: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, keep: np.ndarray) -> LidarEdges:
        """The samples where ``keep (N,)`` is true (same method, rings and origin)."""
        return LidarEdges(self.xyz[keep], self.kind[keep], self.method, self.rings, self.origin,
                          None if self.measured is None else self.measured[keep],
                          None if self.motion is None else self.motion[keep])


@dataclass
class RingScan:
    """Rings of a sweep (:func:`find_rings`): ``order`` (indices of the points used, sorted by ring then azimuth),
    ``ring`` (each sorted point's ring label), the ``method`` that found them, the ``origin (3,)`` their geometry is
    about (in the cloud's frame) and ``rings`` (how many cross a direction, :func:`_count_rings`)."""

    order: np.ndarray
    ring: np.ndarray
    method: str
    origin: np.ndarray
    rings: int


#: methods whose rings come from clustering directions: two lasers can share a cluster where their beams' own origins
#: differ (KITTI's HDL-64E at near range), so a range jump counts only where the near surface continues.
_CLUSTERED = ("sector_clusters", "range_image")
# View.relinearise: the pose-dependent samples are derived again once the evaluated pose moves farther than this from
# where they were last derived, times the map's reduction (0.25° moves a sample 1.5 rows of a 320-row image at fy 350:
# a 30 ms readout's line instant by 0.14 ms, 1.4 mm at 10 m/s)
RELINEARISE_DEG = 0.25
RELINEARISE_M = 0.03
_METHOD_NAMES = {"_elevation_rings": "elevation_histogram", "_sector_rings": "sector_clusters",
                 "_scan_rows": "scan_rows", "_firing_columns": "firing_columns"}


def _angles(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elevation (deg) and azimuth (rad) of points relative to the viewpoint."""
    return np.degrees(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))), np.arctan2(rel[:, 1], rel[:, 0])


def ring_order(xyz: np.ndarray, cfg: EdgeConfig = EdgeConfig(), ring: np.ndarray | None = None,
               origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(order, ring)``: indices of the points sorted by ring then azimuth, and each sorted point's ring label; None
    when no ring is found (see :func:`find_rings`)."""
    scan = find_rings(np.asarray(xyz, np.float64), cfg, ring, origin)
    return None if scan is None else (scan.order, scan.ring)


def find_rings(xyz: np.ndarray, cfg: EdgeConfig = EdgeConfig(), ring: np.ndarray | None = None,
               origin: np.ndarray | None = None) -> RingScan | None:
    """The rings of a sweep ``xyz (P, 3)`` (cloud frame), in this order of preference:

    1. ``ring``, the per-point ring / laser index of the cloud (PointCloud2 ``ring``...), unless its rings are not
       rings (their azimuth neighbours are not mostly level: a field of zeros, a field of something else); when
       ``origin`` is not given and each ring's elevation varies along it by more than 0.3 of the ring spacing, about
       the origin of :func:`estimate_origin` if the rings are tighter about it;
    2. runs of occupied bins in the histogram of elevation angles (:func:`_elevation_rings`: clean rings, the
       stored order does not matter);
    3. the stored order as scan rows (:func:`_scan_rows`) or firing columns (:func:`_firing_columns`): when it
       passes their checks it gives each laser exactly (KITTI's rows, nuScenes' columns);
    4. elevation clusters per azimuth sector, tracked from sector to sector (:func:`_sector_rings`: non-uniform
       beam spacing, per-laser smear that varies with azimuth, tilted mounts, points in any order, dropped returns);
    5. when ``origin`` is not given and none of these hold about the cloud's origin: 2 and 4 again about the
       sensor's origin estimated by :func:`estimate_origin` (a cloud published in a vehicle frame).

    Elevations and azimuths are about ``origin (3,)`` (the sensor's position in the cloud's frame; the cloud's
    origin when None). None when no ring is found (a sweep that is no ring scan).
    """
    xyz = np.asarray(xyz, np.float64)
    ring = _check_ring(ring, len(xyz))
    o = np.zeros(3) if origin is None else np.asarray(origin, np.float64).reshape(3)
    rel = xyz - o
    el, az = _angles(rel)
    if ring is not None:
        found = _ring_field(rel, el, az, cfg, ring)
        if found is not None:
            if origin is None and cfg.origin_search and len(xyz) >= 1000:
                spread, spacing = _ring_spread(el[found[0]], az[found[0]], found[1])
                if spread > 0.3 * spacing:  # each ring's elevation varies: the cloud is not about its sensor
                    est = estimate_origin(xyz, cfg)
                    if est is not None:
                        rel_e = xyz - est
                        el_e, az_e = _angles(rel_e)
                        found_e = _ring_field(rel_e, el_e, az_e, cfg, ring)
                        if found_e is not None and \
                                _ring_spread(el_e[found_e[0]], az_e[found_e[0]], found_e[1])[0] < 0.5 * spread:
                            o, el, az, found = est, el_e, az_e, found_e
            return RingScan(*found, "ring_field", o, _count_rings(az[found[0]], found[1]))
    for method in _RING_METHODS:
        found = method(rel, el, az, cfg)
        if found is not None:
            return RingScan(*found, _METHOD_NAMES[method.__name__], o, _count_rings(az[found[0]], found[1]))
    if origin is None and cfg.origin_search and len(xyz) >= 1000:
        est = estimate_origin(xyz, cfg)
        if est is not None:
            rel = xyz - est
            el, az = _angles(rel)
            for method in (_elevation_rings, _sector_rings):
                found = method(rel, el, az, cfg)
                if found is not None:
                    return RingScan(*found, _METHOD_NAMES[method.__name__], est,
                                    _count_rings(az[found[0]], found[1]))
    return None


def _count_rings(az: np.ndarray, ring: np.ndarray) -> int:
    """Rings crossing a direction: the median, over 5° azimuth sectors, of the ring labels among their returns (the
    same count whichever method labelled them, however often a ring is broken into pieces)."""
    if not len(ring):
        return 0
    sec = np.floor((az + np.pi) / math.radians(5.0)).astype(np.int64)
    pairs = np.unique(sec * (int(ring.max()) + 1) + ring)
    return int(np.median(np.bincount(pairs // (int(ring.max()) + 1))[np.unique(sec)]))


def _ring_spread(el: np.ndarray, az: np.ndarray, ring: np.ndarray) -> tuple[float, float]:
    """``(spread, spacing)`` of labelled rings (deg): the 75th percentile over (ring, 10° of azimuth) groups of the
    10-90 % elevation range in the group, and the median spacing between the rings' median elevations. About the
    sensor's origin the spread is a small share of the spacing; about another point a ring's elevation varies with
    range."""
    step = max(1, len(el) // 20000)
    el, az, ring = el[::step], az[::step], ring[::step]
    group = ring * 36 + np.minimum(((az + np.pi) / (2 * np.pi) * 36).astype(np.int64), 35)
    srt = np.lexsort((el, group))
    e, g = el[srt], group[srt]
    _, first, cnt = np.unique(g, return_index=True, return_counts=True)
    big = cnt >= 5
    if not big.any():
        return 0.0, math.inf
    first, cnt = first[big], cnt[big]
    spread = e[first + (0.9 * (cnt - 1)).astype(np.int64)] - e[first + (0.1 * (cnt - 1)).astype(np.int64)]
    medians = np.sort([np.median(el[ring == k]) for k in np.unique(ring)])
    spacing = float(np.median(np.diff(medians))) if len(medians) > 1 else math.inf
    return float(np.percentile(spread, 75)), spacing


def _level_share(rel: np.ndarray, el: np.ndarray, ring: np.ndarray) -> float:
    """Share of consecutive same-ring points (in ring-then-azimuth order) whose step is mostly in azimuth."""
    same = ring[1:] == ring[:-1]
    if not same.any():
        return 0.0
    d = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    step = np.degrees(np.arccos(np.einsum("ij,ij->i", d[:-1], d[1:]).clip(-1.0, 1.0)))
    level = np.abs(np.diff(el)) <= 0.5 * step + 0.02
    return float(level[same].mean())


def _ring_field(rel: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig, ring: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """The cloud's own ring index, each ring sorted by azimuth (returns within ``min_range_m`` left out). Refused
    when fewer than half of the azimuth neighbours are level (not a ring index)."""
    idx = np.flatnonzero(np.linalg.norm(rel, axis=1) > cfg.min_range_m)
    if len(idx) < 10:
        return None
    order = idx[np.lexsort((az[idx], ring[idx]))]
    lab = ring[order].astype(np.int64)
    if len(np.unique(lab)) < 2 or _level_share(rel[order], el[order], lab) < 0.5:
        return None
    return order, lab


def _firing_columns(rel: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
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


def _scan_rows(rel: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The stored order as rows: consecutive points are neighbours when they are less than 0.5° apart and the step
    is mostly in azimuth; a row breaks elsewhere. Accepted when at least ``min_ring_share`` of the steps are
    neighbour steps."""
    d = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    step = np.degrees(np.arccos(np.einsum("ij,ij->i", d[:-1], d[1:]).clip(-1.0, 1.0)))
    d_el = np.abs(np.diff(el))
    neighbour = (step < 0.5) & (d_el <= 0.5 * step + 0.02)
    if neighbour.mean() < cfg.min_ring_share:
        return None
    return np.arange(len(rel)), np.r_[0, np.cumsum(~neighbour)]


def _elevation_rings(rel: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """Rings as runs of occupied bins in the histogram of elevation angles: accepted when no run is wider than
    ``max_ring_width_deg``, there are at most ``max_rings`` and they hold ``min_ring_share`` of the points."""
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


def _plateau_gap(gaps: np.ndarray, n_sectors: int, window: int = 4) -> tuple[float, float, float]:
    """``(threshold, slope, height)`` from the elevation gaps between consecutive returns of the azimuth sectors.

    In a ring scan, gaps within a ring are tiny and gaps between rings are a ring spacing (0.1°-6°), so the count of
    gaps larger than ``x`` per sector stays near ``rings - 1`` over a range of ``x``: a plateau. On a log grid of
    ``x`` (0.001°-6°) the flattest stretch of 0.4 decades (``slope``: the log ratio of the counts at its ends) where
    inter-ring gaps are the minority gives the threshold (its lower end: a ring split in two costs a neighbour
    pair, two rings merged give false jumps) and ``height`` (gaps per sector above it). A sweep with no such
    plateau (no ring scan) has a slope well above 0.3 everywhere."""
    x = 10.0 ** np.arange(-3.0, 0.81, 0.1)
    srt = np.sort(gaps)
    c = (len(srt) - np.searchsorted(srt, x, side="right")) / n_sectors
    lo, hi = c[:-window], c[window:]
    valid = (lo <= 0.5 * len(gaps) / n_sectors) & (hi >= 1.0)
    if not valid.any():
        return 0.0, math.inf, 0.0
    slope = np.where(valid, np.log(np.maximum(lo, 1e-9) / np.maximum(hi, 1e-9)), np.inf)
    k = int(np.argmin(slope))
    return float(x[k]), float(slope[k]), float(c[k])


def _sector_rings(rel: np.ndarray, el: np.ndarray, az: np.ndarray, cfg: EdgeConfig
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """Rings as elevation clusters per azimuth sector, tracked from sector to sector.

    Returns beyond ``min_range_m`` are split into azimuth sectors of about ``sector_points`` returns; in each, the
    sorted elevations break into clusters where a gap exceeds the threshold of :func:`_plateau_gap` (adapted to the
    sweep: 0.001° for exact rings, a few hundredths of a degree for KITTI's smeared ones). Clusters are linked into
    rings sector by sector, starting from the sector with the most clusters (:func:`_track`): a cluster continues
    the nearest ring seen in the last two sectors, else the nearest seen in the last eighth of a turn, when it is
    within ``track_tol`` of that ring's spacing to its neighbours (at most ``track_tol_max_deg``); else it starts a
    ring. A ring's elevation may thus drift along the turn (per-laser smear, a tilted mount, motion) by less than
    ``track_tol`` of the spacing per sector, and a ring split in a sector (two clusters close to it) stays one.
    Accepted when the plateau's slope is at most ``max_plateau_slope``, it has at most ``max_rings`` rings,
    ``min_ring_share`` of the returns are in rings and as many azimuth neighbours are level."""
    idx = np.flatnonzero(np.linalg.norm(rel, axis=1) > cfg.min_range_m)
    n = len(idx)
    if n < 200:
        return None
    n_sec = int(np.clip(n // cfg.sector_points, 36, 720))
    e_all, a_all = el[idx], az[idx]
    sec_all = np.minimum(((a_all + np.pi) / (2 * np.pi) * n_sec).astype(np.int64), n_sec - 1)
    srt = np.lexsort((e_all, sec_all))
    e, s = e_all[srt], sec_all[srt]
    same = s[1:] == s[:-1]
    gap = np.diff(e)
    tau, slope, height = _plateau_gap(gap[same], n_sec)
    if slope > cfg.max_plateau_slope or height + 1 > cfg.max_rings:
        return None
    brk = np.r_[True, ~same | (gap > tau)]
    cid = np.cumsum(brk) - 1  # cluster of each sorted return
    cnt = np.bincount(cid)
    cen = np.bincount(cid, weights=e) / cnt
    label = _track(cen, s[brk], cnt, n_sec, cfg)[cid]
    sizes = np.bincount(label)
    keep = sizes[label] >= 3
    if keep.mean() < cfg.min_ring_share:
        return None
    s0 = int(np.argmax(np.bincount(s[brk], minlength=n_sec)))  # rings start where tracking started
    a_rel = np.mod(a_all[srt] - (-np.pi + 2 * np.pi * s0 / n_sec), 2 * np.pi)
    k = np.flatnonzero(keep)
    o = k[np.lexsort((a_rel[k], label[k]))]
    order, ring = idx[srt[o]], label[o]
    if _level_share(rel[order], el[order], ring) < cfg.min_ring_share:
        return None
    return order, ring


def _track(cen: np.ndarray, csec: np.ndarray, cnt: np.ndarray, n_sec: int, cfg: EdgeConfig) -> np.ndarray:
    """Ring label of each cluster (centre elevation ``cen``, sector ``csec``, sorted by sector then elevation); see
    :func:`_sector_rings`."""
    start = np.searchsorted(csec, np.arange(n_sec + 1))
    s0 = int(np.argmax(np.diff(start)))
    label = np.full(len(cen), -1, np.int64)
    tr_el = np.zeros(0)
    tr_last = np.zeros(0, np.int64)
    stale = max(2, n_sec // 8)
    for step in range(n_sec):
        k = (s0 + step) % n_sec
        a, b = start[k], start[k + 1]
        if a == b:
            continue
        c = cen[a:b]
        lab = np.full(b - a, -1, np.int64)
        age = step - tr_last
        for live in (age <= 2, (age > 2) & (age <= stale)):  # rings seen just now first, then those seen a while ago
            free = lab < 0
            cand = np.flatnonzero(live & ~np.isin(np.arange(len(tr_el)), lab))
            if not free.any() or not len(cand):
                continue
            lab[free] = _nearest_ring(c[free], tr_el, cand, _spacing(c)[free], cfg)
        new = lab < 0
        if new.any():
            m = int(new.sum())
            lab[new] = np.arange(len(tr_el), len(tr_el) + m)
            tr_el = np.r_[tr_el, c[new]]
            tr_last = np.r_[tr_last, np.full(m, step)]
        w = cnt[a:b].astype(np.float64)
        ws = np.bincount(lab, weights=w, minlength=len(tr_el))
        hit = ws > 0
        tr_el[hit] = np.bincount(lab, weights=c * w, minlength=len(tr_el))[hit] / ws[hit]
        tr_last[hit] = step
        label[a:b] = lab
    return label


def _nearest_ring(c: np.ndarray, tr_el: np.ndarray, cand: np.ndarray, sp_c: np.ndarray, cfg: EdgeConfig
                  ) -> np.ndarray:
    """For clusters at elevations ``c`` (sorted), the ring of ``cand`` (indices into ``tr_el``) each continues, or
    -1: the nearest one, when nearer than ``track_tol`` of that ring's spacing to its neighbours among ``cand`` (of
    the clusters' own spacing ``sp_c`` for a lone ring), and than ``track_tol_max_deg``."""
    srt = np.argsort(tr_el[cand])
    act, ae = cand[srt], tr_el[cand][srt]
    sp_t = _spacing(ae)
    j = np.searchsorted(ae, c).clip(1, len(ae)) - 1
    j2 = np.minimum(j + 1, len(ae) - 1)
    near = np.where(np.abs(c - ae[j2]) < np.abs(c - ae[j]), j2, j)
    sp = np.where(np.isfinite(sp_t[near]), sp_t[near], sp_c)
    ok = np.abs(c - ae[near]) < np.minimum(cfg.track_tol * sp, cfg.track_tol_max_deg)
    return np.where(ok, act[near], -1)


def _spacing(v: np.ndarray) -> np.ndarray:
    """Distance of each value of a sorted array to its nearest neighbour (inf when alone)."""
    sp = np.full(len(v), np.inf)
    if len(v) > 1:
        d = np.diff(v)
        sp[:-1] = d
        sp[1:] = np.minimum(sp[1:], d)
    return sp


#: ring methods about a given viewpoint, in order of preference (see :func:`find_rings`)
_RING_METHODS = (_elevation_rings, _scan_rows, _firing_columns, _sector_rings)


# -- the sensor's origin -----------------------------------------------------------------------------------------------


def _ringness(xyz: np.ndarray, o: np.ndarray, n_sec: int = 18, share: float = 0.7) -> float:
    """How ring-like the elevations about ``o`` are: over azimuth sectors, the sum of the smallest ``share`` of the
    elevation gaps between consecutive returns over the sum of all (0 for exact rings; about a half for directions
    with no structure). Smallest at the sensor's origin: elsewhere a ring's elevation varies with range."""
    el, az = _angles(xyz - o)
    sec = np.minimum(((az + np.pi) / (2 * np.pi) * n_sec).astype(np.int64), n_sec - 1)
    srt = np.lexsort((el, sec))
    e, s = el[srt], sec[srt]
    g = np.diff(e)[s[1:] == s[:-1]]
    k = int(share * len(g))
    if k < 1 or g.sum() <= 0:
        return 1.0
    return float(np.partition(g, k)[:k].sum() / g.sum())


def _ground_axis(xyz: np.ndarray, reach: float = 25.0, cell: float = 0.25) -> np.ndarray | None:
    """``(x, y)`` of a spinning LiDAR's axis from its rings on the ground: rings are circles about the axis, so the
    tangent of each short ring arc (a 0.25 m cell of near-ground returns whose points lie on a line) is
    perpendicular to the direction of the axis. Pairs of arcs vote for the intersection of their normals (the mode
    of the votes), refined by iteratively reweighted least squares. None without enough arcs."""
    near = np.hypot(xyz[:, 0], xyz[:, 1]) < reach
    if near.sum() < 100:
        return None
    z = xyz[near, 2]
    zg = float(np.percentile(z, 20))
    g = xyz[near][np.abs(z - zg) < 0.3, :2]
    if len(g) < 100:
        return None
    ij = np.floor(g / cell).astype(np.int64)
    _, inv, cnt = np.unique(ij[:, 0] * 1_000_003 + ij[:, 1], return_inverse=True, return_counts=True)
    mx, my = np.bincount(inv, g[:, 0]) / cnt, np.bincount(inv, g[:, 1]) / cnt
    dx, dy = g[:, 0] - mx[inv], g[:, 1] - my[inv]
    cxx, cyy, cxy = (np.bincount(inv, v) / cnt for v in (dx * dx, dy * dy, dx * dy))
    half_tr, det = (cxx + cyy) / 2, cxx * cyy - cxy ** 2
    disc = np.sqrt(np.maximum(half_tr ** 2 - det, 0.0))
    l1, l2 = half_tr + disc, half_tr - disc
    line = (cnt >= 4) & (l1 > 8.0 * np.maximum(l2, 1e-12))
    tx, ty = np.where(np.abs(cxy) > 1e-12, cxy, l1 - cyy), np.where(np.abs(cxy) > 1e-12, l1 - cxx, cxy)
    norm = np.maximum(np.hypot(tx, ty), 1e-12)
    P, T = np.c_[mx, my][line], (np.c_[tx, ty] / norm[:, None])[line]
    if len(P) < 20:
        return None
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(P), 4000), rng.integers(0, len(P), 4000)
    det2 = T[i, 0] * T[j, 1] - T[i, 1] * T[j, 0]  # normal lines T·s = T·P
    ok = np.abs(det2) > math.sin(math.radians(20))
    bi, bj, det2 = (T[i] * P[i]).sum(1)[ok], (T[j] * P[j]).sum(1)[ok], det2[ok]
    i, j = i[ok], j[ok]
    sx = (bi * T[j, 1] - T[i, 1] * bj) / det2
    sy = (T[i, 0] * bj - bi * T[j, 0]) / det2
    H, xe, ye = np.histogram2d(sx, sy, bins=int(2 * reach / 0.5), range=[[-reach, reach], [-reach, reach]])
    if H.sum() < 20:
        return None
    a, b = np.unravel_index(int(np.argmax(cv2.GaussianBlur(H.astype(np.float32), (0, 0), 1.0))), H.shape)
    s = np.array([(xe[a] + xe[a + 1]) / 2, (ye[b] + ye[b + 1]) / 2])
    for _ in range(10):
        res = ((s - P) * T).sum(1)
        w = 1.0 / (1.0 + (res / 0.1) ** 2)
        M = np.einsum("ni,nj,n->ij", T, T, w) + 1e-9 * np.eye(2)
        s = np.linalg.solve(M, np.einsum("ni,n->i", T, (T * P).sum(1) * w))
    return s if np.all(np.isfinite(s)) else None


def _descend(f, o: np.ndarray, steps: Sequence[float], lo: np.ndarray, hi: np.ndarray, axes: Sequence[int]
             ) -> tuple[np.ndarray, float]:
    """Coordinate descent of ``f`` from ``o`` within the box ``[lo, hi]``, one step size after the other."""
    best = f(o)
    for step in steps:
        improved = True
        while improved:
            improved = False
            for ax in axes:
                for sign in (-1.0, 1.0):
                    c = o.copy()
                    c[ax] += sign * step
                    if np.any(c < lo) or np.any(c > hi):
                        continue
                    v = f(c)
                    if v < best - 1e-7:
                        o, best, improved = c, v, True
    return o, best


def estimate_origin(xyz: np.ndarray, cfg: EdgeConfig = EdgeConfig()) -> np.ndarray | None:
    """The position ``(3,)`` of a spinning LiDAR in the frame of its cloud ``xyz (P, 3)``, for a cloud published in
    another frame than the sensor's (a vehicle frame with its origin on the ground); None when the search finds no
    ring-like viewpoint. Whether rings do form about it is for the caller to check (:func:`find_rings` does).

    The axis ``(x, y)`` comes from the rings on the ground (:func:`_ground_axis`), refined by making the near-ground
    returns most ring-like (:func:`_ringness`, which for ground rings does not depend on the height); the height is
    then the most ring-like of 0.3-4 m above the ground (walls and objects at varying range tell it), and all three
    are polished together. The search stays within ``origin_box_m`` of the axis estimate. Its limits: it needs ground
    rings within 25 m (not a sensor in a tunnel, pointing at the sky, or indoors with no floor in view), a mount
    whose spin axis is about vertical in the cloud's frame (rotation is not estimated), and it costs about half a
    second per sweep (only sweeps whose rings do not form about their origin pay it).
    """
    xyz = np.asarray(xyz, np.float64)
    xyz = xyz[np.isfinite(xyz).all(1)]
    axis = _ground_axis(xyz)
    if axis is None:
        return None
    sub = xyz[:: max(1, len(xyz) // cfg.origin_search_points)]
    near = np.hypot(sub[:, 0] - axis[0], sub[:, 1] - axis[1]) < 25.0
    if near.sum() < 100:
        return None
    zg = float(np.percentile(sub[near, 2], 20))
    ground = sub[near & (np.abs(sub[:, 2] - zg) < 0.3)]
    if len(ground) < 100:
        return None
    box = cfg.origin_box_m
    o = np.array([axis[0], axis[1], zg + 1.5])
    o, _ = _descend(lambda c: _ringness(ground, c), o, (0.4, 0.2, 0.1, 0.05),
                    np.r_[axis - box, -np.inf], np.r_[axis + box, np.inf], (0, 1))
    heights = zg + np.arange(0.3, 4.01, 0.2)
    scores = [_ringness(sub, np.array([o[0], o[1], h])) for h in heights]
    o[2] = heights[int(np.argmin(scores))]
    o, best = _descend(lambda c: _ringness(sub, c), o, (0.1, 0.05, 0.025), o - 0.5, o + 0.5, (0, 1, 2))
    return o if best < 0.3 else None


def _hidden_share(xyz: np.ndarray, o: np.ndarray, cfg: EdgeConfig, cell_deg: float = 0.3) -> float:
    """Share of returns that lie behind a nearer return in the same direction (a cell of ``cell_deg``) as seen from
    ``o``: near zero from where the returns were measured, large from a viewpoint on the ground or off to a side."""
    rel = xyz - o
    r = np.linalg.norm(rel, axis=1)
    el, az = _angles(rel)
    key = np.floor((el + 90.0) / cell_deg).astype(np.int64) * 100_000 + np.floor(
        (np.degrees(az) + 180.0) / cell_deg).astype(np.int64)
    _, inv = np.unique(key, return_inverse=True)
    nearest = np.full(inv.max() + 1, np.inf)
    np.minimum.at(nearest, inv, r)
    return float(np.mean(r > nearest[inv] * (1 + cfg.jump_rel) + cfg.jump_abs_m))


def _viewpoint(xyz: np.ndarray, cfg: EdgeConfig) -> np.ndarray:
    """A viewpoint for a cloud that is no ring scan (merged scanners, a vehicle frame): over a few candidate
    ``(x, y)`` (the cloud's origin, the ground rings' axis) and heights of 0.5-4 m above the ground, the lowest
    height whose share of hidden returns (:func:`_hidden_share`) is at most twice the least at that ``(x, y)``
    (below the scanners, hiding falls steeply with height; above them, slowly: from high up everything is in
    view), at the ``(x, y)`` with the fewest hidden there. Where even from 0.5 m above the ground hardly a return
    (1 %) hides another, the scene tells no height and 1.8 m (a roof mount) is taken. The cloud's origin when there
    is no ground to stand on. A heuristic: merged scanners have no single viewpoint, and the samples are contours
    as seen from this one."""
    sub = xyz[:: max(1, len(xyz) // cfg.origin_search_points)]
    near = np.hypot(sub[:, 0], sub[:, 1]) < 25.0
    if near.sum() < 100:
        return np.zeros(3)
    zg = float(np.percentile(sub[near, 2], 20))
    seeds = [np.zeros(2)]
    axis = _ground_axis(sub)
    if axis is not None and np.hypot(*axis) < 25.0:
        seeds.append(axis)
    best = (math.inf, np.zeros(3))
    for xy in seeds:
        heights = zg + np.arange(0.5, 4.01, 0.25)
        h = np.array([_hidden_share(sub, np.array([xy[0], xy[1], z]), cfg) for z in heights])
        if h[0] < 0.01:  # hardly anything hides anything even from low down: no height to tell, a roof mount's
            z = zg + 1.8
        else:  # the knee: hiding falls steeply up to the scanners
            z = heights[int(np.flatnonzero(h <= max(2.0 * h.min(), h.min() + 0.005))[0])]
        score = _hidden_share(sub, np.array([xy[0], xy[1], z]), cfg)
        if score < best[0]:
            best = (score, np.array([xy[0], xy[1], z]))
    return best[1]


# -- edge samples ------------------------------------------------------------------------------------------------------


def _check_ring(ring: np.ndarray | None, n: int) -> np.ndarray | None:
    """A per-point ring index as ``(P,) int64``; ShapeError / BadInputError when it cannot be one."""
    if ring is None:
        return None
    ring = np.asarray(ring)
    if ring.ndim != 1 or len(ring) != n:
        raise ShapeError(f"ring must be one index per point, shape ({n},), got {ring.shape}")
    if ring.dtype.kind == "f":
        if not np.isfinite(ring).all() or np.any(ring != np.round(ring)):
            raise BadInputError("ring must hold whole numbers (a laser index per point)")
    elif ring.dtype.kind not in "iu":
        raise BadInputError(f"ring must be an integer array (a laser index per point), got dtype {ring.dtype}")
    if n and ring.min() < 0:
        raise BadInputError(f"ring indices must be >= 0, got {ring.min()}")
    return ring.astype(np.int64)


def lidar_edges(points: np.ndarray, cfg: EdgeConfig = EdgeConfig(), ring: np.ndarray | None = None,
                origin: np.ndarray | None = None) -> LidarEdges:
    """Edge samples (see the module doc) of a sweep ``points (P, >=3)`` (x, y, z[, intensity]), in the cloud's frame.

    ``ring (P,)``: the cloud's per-point ring / laser index, when it has one. ``origin (3,)``: the sensor's position
    in the cloud's frame when that is not the sensor's own (estimated when needed and not given, see
    :func:`find_rings`). Rings come from :func:`find_rings`; a sweep without rings (merged scanners, a raster
    scanner) falls back to a spherical range image about the viewpoint (:func:`_range_image_edges`).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise BadInputError(f"lidar_edges needs points of shape (P, >=3), got {points.shape}")
    ring = _check_ring(ring, len(points))
    if origin is not None:
        origin = np.asarray(origin, np.float64)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise BadInputError(f"origin must be a finite (3,) position, got {origin.tolist()}")
    xyz = points[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ok = np.isfinite(r) & (r > 1e-6)  # rings are found on every return (a firing order needs them all) ...
    if origin is not None:
        ok &= np.linalg.norm(xyz - origin, axis=1) > 1e-6
    xyz = xyz[ok]
    inten = points[ok, 3].astype(np.float64) if points.shape[1] > 3 else None
    ring = None if ring is None else ring[ok]
    o = np.zeros(3) if origin is None else origin
    empty = LidarEdges(np.zeros((0, 3)), np.zeros(0, np.uint8), origin=o)
    if len(xyz) < 10:
        return empty
    scan = find_rings(xyz, cfg, ring, origin)
    if scan is None:
        return _range_image_edges(xyz, inten, cfg, o if origin is not None else _viewpoint(xyz, cfg))
    o = scan.origin
    rel = xyz - o
    r = np.linalg.norm(rel, axis=1)
    order, lab = scan.order, scan.ring
    far = r[order] > cfg.min_range_m  # ... edges only on the returns beyond min_range_m
    order, lab = order[far], lab[far]
    out, kinds = _sequence_edges(rel[order], r[order], lab, None if inten is None else inten[order], cfg,
                                 continuity=scan.method in _CLUSTERED, plane=False)
    if not out:
        return LidarEdges(np.zeros((0, 3)), np.zeros(0, np.uint8), scan.method, scan.rings, o)
    xyz_e = np.concatenate(out)
    kind = np.concatenate(kinds)
    return LidarEdges(xyz_e + o, kind, scan.method, scan.rings, o)


def _sequence_edges(rel: np.ndarray, r: np.ndarray, ring: np.ndarray, inten: np.ndarray | None, cfg: EdgeConfig,
                    continuity: bool, plane: bool, both_sides: bool = False
                    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Range-jump and intensity-edge samples (relative to the viewpoint) between consecutive returns of one ring
    (``rel``, ``r``, ``ring`` in ring-then-azimuth order), as lists of arrays and their kinds (empty lists when no
    two returns share a ring).

    ``continuity``: a jump counts only where the near surface goes on (the near return's other neighbour is no jump
    away), which rejects interleaved rings and single stray returns; with ``both_sides`` the far surface must go on
    too. ``plane``: neighbours whose elevations differ
    (range-image rows) are no jump when the far return lies on the horizontal plane of the near one (the ground,
    seen at grazing angles)."""
    d = rel / r[:, None]
    cos = np.einsum("ij,ij->i", d[:-1], d[1:]).clip(-1.0, 1.0)
    step = np.arccos(cos)
    same_ring = ring[:-1] == ring[1:]
    if not same_ring.any():
        return [], []
    max_step = cfg.neighbour_steps * float(np.median(step[same_ring]))
    nb = same_ring & (step <= max_step)
    a, b = np.flatnonzero(nb), np.flatnonzero(nb) + 1
    ra, rb = r[a], r[b]
    out, kinds = [], []
    # range jumps: the near return is on the contour; the sample goes halfway to the far ray, at the near range
    a_near = rb - ra > np.maximum(cfg.jump_abs_m, cfg.jump_rel * ra)
    b_near = ra - rb > np.maximum(cfg.jump_abs_m, cfg.jump_rel * rb)
    if plane:  # the far return on the near one's horizontal plane (below the viewpoint): the ground, no contour
        za, zb = rel[a, 2], rel[b, 2]
        below = (za < 0) & (zb < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            a_flat = below & (np.abs(rb * (1 - za / zb)) <= np.maximum(cfg.jump_abs_m, cfg.jump_rel * ra))
            b_flat = below & (np.abs(ra * (1 - zb / za)) <= np.maximum(cfg.jump_abs_m, cfg.jump_rel * rb))
        a_near &= ~a_flat
        b_near &= ~b_flat
    if continuity:
        jump = np.zeros(len(r) - 1, bool)
        jump[a] = a_near | b_near
        smooth = np.r_[nb & ~jump, False]  # smooth[k]: k and k + 1 are neighbours on one surface
        before = np.r_[False, smooth]  # before[k]: k - 1 and k are
        a_near &= before[a]  # the near return a continues towards a - 1
        b_near &= smooth[b]  # the near return b continues towards b + 1
        if both_sides:  # and the far return goes on beyond it (no lone return seen through a gap)
            a_near &= smooth[b]
            b_near &= before[a]
    for near, i, j, rn in ((a_near, a, b, ra), (b_near, b, a, rb)):
        m = d[i[near]] + d[j[near]]
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        out.append(m * rn[near, None])
        kinds.append(np.zeros(int(near.sum()), np.uint8))
    if inten is not None:
        li = np.log(np.maximum(inten, 0.0) + 1e-2 * max(float(np.percentile(inten, 99)), 1e-6))
        surface = np.abs(ra - rb) < cfg.same_surface_rel * np.minimum(ra, rb)
        step_ = np.abs(li[a] - li[b]) > math.log(cfg.intensity_ratio)
        if cfg.texture_runs:  # a step between two even runs: each return's other neighbour is on its side's level
            half = 0.5 * math.log(cfg.intensity_ratio)
            n = len(r)
            prev_ok = np.zeros(len(a), bool)
            next_ok = np.zeros(len(a), bool)
            ap, bn = a - 1, b + 1
            hp = ap >= 0
            hn = bn < n
            prev_ok[hp] = (ring[ap[hp]] == ring[a[hp]]) & (np.abs(li[ap[hp]] - li[a[hp]]) < half) & \
                (np.abs(r[ap[hp]] - ra[hp]) < cfg.same_surface_rel * ra[hp])
            next_ok[hn] = (ring[bn[hn]] == ring[b[hn]]) & (np.abs(li[bn[hn]] - li[b[hn]]) < half) & \
                (np.abs(r[bn[hn]] - rb[hn]) < cfg.same_surface_rel * rb[hn])
            step_ &= prev_ok & next_ok
        tex = np.flatnonzero(surface & step_)
        if len(tex) > cfg.max_intensity_samples:  # lane paint gives many; a strided subset keeps their spread
            tex = tex[np.linspace(0, len(tex) - 1, cfg.max_intensity_samples).round().astype(np.int64)]
        out.append(0.5 * (rel[a[tex]] + rel[b[tex]]))
        kinds.append(np.ones(len(tex), np.uint8))
    return out, kinds


def _seen_through(row: np.ndarray, col: np.ndarray, r: np.ndarray, cfg: EdgeConfig, reach: int = 3) -> np.ndarray:
    """Per return (cell ``row``, ``col`` of the range image, range ``r``): whether it lies a range jump behind
    returns on both sides of it in its row (within ``reach`` cells left and right): seen through a gap from another
    viewpoint than the image's, not a surface the image's viewpoint sees. A far return beside a silhouette has the
    near surface on one side only and stays."""
    n_col = int(col.max()) + 1 + 2 * reach
    grid = np.full((int(row.max()) + 1, n_col), np.inf, np.float32)
    np.minimum.at(grid, (row, col + reach), r.astype(np.float32))
    grid[:, :reach], grid[:, -reach:] = grid[:, -2 * reach:-reach], grid[:, reach:2 * reach]  # azimuth wraps
    left = np.full(len(r), np.inf)
    right = np.full(len(r), np.inf)
    for k in range(1, reach + 1):
        left = np.minimum(left, grid[row, col + reach - k])
        right = np.minimum(right, grid[row, col + reach + k])

    def nearer(near: np.ndarray) -> np.ndarray:
        return (r - near > np.maximum(cfg.jump_abs_m, cfg.jump_rel * near)) & np.isfinite(near)

    return nearer(left) & nearer(right)


#: A range image whose row neighbours continue a surface less often than this is no scan of a scene (a real scene is
#: mostly surfaces: 0.86 of the neighbour pairs on the DGP clouds; directions and ranges drawn at random: 0.07)
_MIN_SMOOTH_SHARE = 0.4


def _smooth_share(r: np.ndarray, row: np.ndarray, az: np.ndarray, cfg: EdgeConfig) -> float:
    """Share of row neighbours (cells in azimuth order, at most ``range_image_gap_deg`` apart) whose ranges agree to
    ``same_surface_rel``."""
    if len(r) < 2:
        return 0.0
    nb = (row[1:] == row[:-1]) & (np.degrees(np.abs(np.diff(az))) <= cfg.range_image_gap_deg)
    if not nb.any():
        return 0.0
    agree = np.abs(np.diff(r)) < cfg.same_surface_rel * np.minimum(r[1:], r[:-1])
    return float(np.mean(agree[nb]))


def _range_image_edges(xyz: np.ndarray, inten: np.ndarray | None, cfg: EdgeConfig, o: np.ndarray) -> LidarEdges:
    """Edge samples of a sweep that is no ring scan, from a spherical range image about the viewpoint ``o``.

    Rows are bands of ``range_image_deg`` of elevation; in each, the nearest return per cell of the same width is
    kept (a z-buffer: returns hidden from ``o`` behind a nearer one go) and returns are sorted by azimuth, the rows
    taking the place of rings (neighbours at most ``range_image_gap_deg`` apart). Two grids, offset by half a row,
    catch the neighbours a row boundary separates (samples found in both count once). Within a row, elevations differ
    by up to a row: on the ground, seen at a grazing angle, that alone changes the range, so a far return on the near
    one's horizontal plane is no jump. Returns of scanners elsewhere than ``o`` (merged scanners) can lie behind a
    surface ``o`` sees: those with a nearer surface on both sides in their row are left out (:func:`_seen_through`),
    and a jump counts only where both the near and the far surface go on."""
    rel = xyz - o
    r = np.linalg.norm(rel, axis=1)
    far = r > cfg.min_range_m
    rel, r = rel[far], r[far]
    inten = None if inten is None else inten[far]
    empty = LidarEdges(np.zeros((0, 3)), np.zeros(0, np.uint8), "range_image", 0, o)
    if len(r) < 10:
        return empty
    el, az = _angles(rel)
    az_deg = np.degrees(az)
    cell = cfg.range_image_deg
    col = np.floor((az_deg + 180.0) / cell).astype(np.int64)
    seen = ~_seen_through(np.floor((el - el.min()) / cell).astype(np.int64), col, r, cfg)
    rel, r, el, az, col = rel[seen], r[seen], el[seen], az[seen], col[seen]
    inten = None if inten is None else inten[seen]
    out, kinds = [], []
    for shift in (0.0, 0.5):
        row = np.floor((el + 90.0) / cell + shift).astype(np.int64)
        key = row * (col.max() + 2) + col
        zb = np.lexsort((r, key))
        first = np.r_[True, key[zb][1:] != key[zb][:-1]]
        vis = zb[first]  # the nearest return of each cell
        order = vis[np.lexsort((az[vis], row[vis]))]
        if shift == 0.0 and _smooth_share(r[order], row[order], az[order], cfg) < _MIN_SMOOTH_SHARE:
            return empty  # neighbours rarely continue a surface: no scan of a scene (noise), no contours to trust
        o_i, k_i = _sequence_edges(rel[order], r[order], row[order], None if inten is None else inten[order], cfg,
                                   continuity=True, plane=True, both_sides=True)
        out += o_i
        kinds += k_i
    if not out:
        return empty
    xyz_e, kind = np.concatenate(out), np.concatenate(kinds)
    xyz_e, first = np.unique(xyz_e, axis=0, return_index=True)  # a pair both grids found, once
    kind = kind[first]
    geo = kind == 0
    tex = np.flatnonzero(~geo)
    if len(tex) > cfg.max_intensity_samples:
        tex = tex[np.linspace(0, len(tex) - 1, cfg.max_intensity_samples).round().astype(np.int64)]
    keep = np.r_[np.flatnonzero(geo), tex]
    return LidarEdges(xyz_e[keep] + o, kind[keep], "range_image", 0, o)


# ----------------------------------------------------------------------------------------------------------------------
# The solver
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class View:
    """One camera in one frame: ``c_T_a`` (4x4; the camera from the frame ``a`` whose pose is solved for), pinhole
    ``K`` (3x3) of the (undistorted) image, its edge map, and the frame's LiDAR edge samples.

    ``sample_T (N, 4, 4)``, when given: per sample, ``a(t)_T_a(t_i)``, the motion of the frame ``a`` from the
    instant the sample was measured at to the instant ``c_T_a`` refers to (a rolling sweep), so that sample ``i``
    projects through ``c_T_a · sample_T[i] · a_T_lidar``: the motion acts after the pose being solved, and the pose
    moves every sample the way it moves the LiDAR at that sample's instant.

    ``relinearise``, when given: the samples as seen from a pose, ``relinearise(a_T_lidar) -> (xyz (N, 3),
    sample_T (N, 4, 4) or None)``, for views whose samples' instants depend on where they land (a rolling shutter's
    lines, :mod:`calibbev.engine.shutter`). The solver calls it whenever the pose it evaluates has moved more than
    ``RELINEARISE_DEG`` / ``RELINEARISE_M`` from the one the samples were last derived at; ``xyz`` and ``sample_T``
    are those of the pose the view was built at."""

    c_T_a: np.ndarray
    K: np.ndarray
    edges: EdgeMap
    samples: LidarEdges
    camera_id: str = ""
    sample_T: np.ndarray | None = None
    relinearise: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]] | None = None

    def __post_init__(self) -> None:
        if self.sample_T is not None and np.shape(self.sample_T) != (len(self.samples), 4, 4):
            raise ShapeError(f"View.sample_T must be ({len(self.samples)}, 4, 4), one per sample, got "
                             f"{np.shape(self.sample_T)}")


class CoarseStage(ConfigModel):
    """One coarse stage of the solve, on the edge map of the image reduced by ``reduce``
    (:class:`calibbev.image_edges.EdgeMap` levels: the crossing edges of the reduced image)."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    reduce: int = Field(ge=2, le=64)  # image reduction (a level of the views' edge maps)
    tau_px: float = Field(gt=0)  # Geman-McClure scale, in full-resolution pixels
    rotation_only: bool = False  # this stage solves the rotation alone


class AlignConfig(ConfigModel):
    """How the edge objective is solved: optional coarse stages on reduced images (``pyramid``, coarse to fine), then
    a schedule of robust scales at full resolution (``taus_px``), and what is solved for."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    taus_px: tuple[float, ...] = Field((16.0, 8.0, 4.0, 2.0), min_length=1)  # Geman-McClure scale, coarse to fine
    pyramid: tuple[CoarseStage, ...] = ()  # stages on reduced images, run before taus_px (coarse to fine)
    iterations: int = Field(12, ge=1)  # LM iterations per scale (at most)
    rotation_only: bool = False  # solve the rotation alone (a single camera constrains translation poorly)
    rotation_first_px: float = Field(0.0, ge=0)  # scales at or above this solve the rotation alone (wider basin)
    focal: bool = False  # also solve a common scale of the views' focal lengths (a camera alone: wrong intrinsics)
    # components of ξ held at the start: 0-2 rotation about the LiDAR's own x, y, z, 3-5 translation along them (the
    # directions a log does not pin down keep the start's value; calibbev.engine.edges' partial update)
    fixed: tuple[int, ...] = ()
    starts_deg: float = Field(0.0, ge=0)  # > 0: also start from rotations ±this about each axis; lowest cost wins
    search_deg: float = Field(0.0, ge=0)  # > 0: first a grid of rotations within ±this of the start, on the coarsest
    search_step_deg: float = Field(1.0, gt=0)  # ... map, in steps of this; the lowest robust cost is the start
    search_m: float = Field(0.0, ge=0)  # > 0: the grid is of translations within ±this (m) instead, ...
    search_step_m: float = Field(0.1, gt=0)  # ... in steps of this
    search_samples: int = Field(6000, ge=100)  # ... scored on at most this many samples (an even subset)
    # ... on this map (1: the full-resolution map of every edge; None: the first stage's) at this scale (full-
    # resolution px; None: the first stage's), and the lowest ``search_keep`` local minima of the grid each start the
    # stages (the lowest final cost at the finest scale wins)
    search_reduce: int | None = Field(None, ge=1, le=64)
    search_tau_px: float | None = Field(None, gt=0)
    search_keep: int = Field(1, ge=1, le=16)
    max_step_deg: float = Field(1.0, gt=0)  # an LM step rotates at most this much ...
    max_step_m: float = Field(0.05, gt=0)  # ... and translates at most this much (longer steps are shortened)
    min_depth_m: float = Field(0.5, gt=0)  # samples nearer to the camera than this are out of view
    step_tol: float = Field(1e-5, gt=0)  # stop a scale when the step is below this (rad / m)

    @field_validator("taus_px")
    @classmethod
    def _positive(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(t <= 0 for t in v):
            raise ValueError(f"every scale must be > 0 px, got {v}")
        return v

    @field_validator("fixed")
    @classmethod
    def _axes(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(a not in range(6) for a in v):
            raise ValueError(f"fixed axes are 0-5 (rotation x, y, z, translation x, y, z), got {v}")
        return tuple(sorted(set(v)))

    def dof(self, rot_only: bool) -> list[int]:
        """The unknowns of a stage: ξ's free components (and 6, the focal scale, with ``focal``)."""
        out = [d for d in ((0, 1, 2) if rot_only else (0, 1, 2, 3, 4, 5)) if d not in self.fixed]
        return [*out, 6] if self.focal else out

    def stages(self) -> list[tuple[int, float, bool]]:
        """The whole schedule: (reduction, scale in full-resolution px, rotation only) per stage."""
        out = [(c.reduce, c.tau_px, self.rotation_only or c.rotation_only) for c in self.pyramid]
        out += [(1, t, self.rotation_only or (self.rotation_first_px > 0 and t >= self.rotation_first_px))
                for t in self.taus_px]
        return out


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

    def __init__(self, views: Sequence[View], reduce: int = 1, like: _Stack | None = None) -> None:
        """``like``: a stack whose views have the same edge maps, one for one (the same views moved: another camera
        delay), whose stacked maps are shared rather than copied again (read-only)."""
        if not views:
            raise BadInputError("edge alignment needs at least one view")
        self.views = list(views)
        self.reduce = reduce  # the level of the views' edge maps (1: full resolution)
        maps = [v.edges.level(reduce) for v in views]
        poses: list[np.ndarray] = []
        group = []
        # views with a motion per sample (View.sample_T): every sample has its own c_T_a · sample_T[i], applied after
        # one common group (the identity) in the evaluation (calibbev.edge_kernels) and in _project
        per_sample = any(v.sample_T is not None for v in views)
        seen: dict[bytes, int] = {}  # a pose's bytes -> its group (one lookup per view, not a scan of the groups)
        for v in views if not per_sample else ():
            P = np.ascontiguousarray(v.c_T_a, np.float64)
            k = seen.setdefault(P.tobytes(), len(poses))
            if k == len(poses):
                poses.append(P)
            group.append(k)
        if per_sample:
            poses, group = [np.eye(4)], [0] * len(views)
        self.c_T_a = np.stack(poses)  # G, 4, 4
        view_group = np.array(group)
        p = np.concatenate([v.samples.xyz for v in views])
        view = np.concatenate([np.full(len(v.samples), k) for k, v in enumerate(views)]).astype(np.int64)
        order = np.argsort(view_group[view], kind="stable")
        self.all_p, self.all_view = p[order], view[order]
        # per sample (N, 3, 3) and (N, 3): the camera from the solved frame at the sample's instant (None: by group)
        self._all_R: np.ndarray | None = None
        self._all_t: np.ndarray | None = None
        if per_sample:
            T = np.concatenate([np.broadcast_to(np.asarray(v.c_T_a, np.float64), (len(v.samples), 4, 4))
                                if v.sample_T is None else np.asarray(v.c_T_a, np.float64) @ v.sample_T
                                for v in views])[order]
            self._all_R, self._all_t = np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3])
        # views whose samples are derived again as the pose moves (View.relinearise), with their samples' positions
        self._relin = [(k, v, np.flatnonzero(self.all_view == k)) for k, v in enumerate(views)
                       if v.relinearise is not None]
        self._lin_pose: np.ndarray | None = None  # the pose those samples were last derived at (None: as built)
        self.frozen = False  # no derivation while set (a grid search: every pose far from the last, none kept)
        self.view_group = view_group
        shapes = {m.shape for m in maps}
        self.size = np.array([[m.shape[1], m.shape[0]] for m in maps], np.float64)  # W, H per view
        if like is not None and like.reduce == reduce and len(like.views) == len(views) and \
                all(a.edges is b.edges for a, b in zip(like.views, views, strict=True)):
            self.dist = like.dist
        elif len(shapes) == 1:
            self.dist = np.stack(maps)
        else:  # maps of different sizes in one padded stack (a lookup never leaves a map's own size)
            H, W = max(s[0] for s in shapes), max(s[1] for s in shapes)
            self.dist = np.full((len(views), H, W), 1e3, np.float32)
            for k, m in enumerate(maps):
                h, w = m.shape
                self.dist[k, :h, :w] = m
        self.K = np.stack([v.K if reduce == 1 else reduced_K(v.K, reduce) for v in views]).astype(np.float64)
        self.use: np.ndarray | None = None  # per view: take part in the solve (None: all)
        self.scale = 1.0  # common scale of the focal lengths (the solver's 7th unknown when it solves for it)
        # per sample, once (rows: fx, fy, cx, cy, width, height): _set takes the kept columns in one gather
        per_view = np.stack([self.K[:, 0, 0], self.K[:, 1, 1], self.K[:, 0, 2], self.K[:, 1, 2], self.size[:, 0],
                             self.size[:, 1]])  # 6, V
        self._all_attr = np.ascontiguousarray(per_view[:, self.all_view])  # 6, N
        self._all_group = view_group[self.all_view]
        H, W = self.dist.shape[1:]
        self._dist_flat = self.dist.reshape(-1)  # the maps as one flat array: a bilinear lookup is four 1-D takes
        self._all_flat0 = self.all_view * (H * W)  # each sample's map offset in it
        self._set(np.ones(len(self.all_p), bool))

    def _relinearise(self, a_T_lidar: np.ndarray) -> None:
        """Derive the samples of the views that depend on the pose (:attr:`View.relinearise`) at ``a_T_lidar`` when
        it has moved more than ``RELINEARISE_DEG`` / ``RELINEARISE_M`` from where they were last derived."""
        if not self._relin or self.frozen:
            return
        if self._lin_pose is not None:  # (the tolerance grows with the map's reduction: its pixels are coarser)
            d = _inverse(self._lin_pose) @ a_T_lidar
            angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(d[:3, :3])) - 1.0) / 2.0))))
            near = angle <= RELINEARISE_DEG * self.reduce
            if near and float(np.linalg.norm(d[:3, 3])) <= RELINEARISE_M * self.reduce:
                return
        for _, v, pos in self._relin:
            assert v.relinearise is not None
            xyz, sample_T = v.relinearise(a_T_lidar)
            self.all_p[pos] = xyz
            if sample_T is not None:
                assert self._all_R is not None and self._all_t is not None
                T = np.asarray(v.c_T_a, np.float64) @ sample_T
                self._all_R[pos], self._all_t[pos] = T[:, :3, :3], T[:, :3, 3]
        self._lin_pose = np.array(a_T_lidar, np.float64)
        self._set(self._keep)

    def _set(self, keep: np.ndarray) -> None:
        """Solve over the samples where ``keep`` (a boolean mask over all samples)."""
        self._keep = keep
        if keep.all():  # every sample: the arrays themselves (never written to)
            self.p, self.view, group, attr, self.flat0 = (self.all_p, self.all_view, self._all_group, self._all_attr,
                                                          self._all_flat0)
            self.R, self.t = self._all_R, self._all_t
        else:  # (integer takes: several times faster than boolean masks over these sizes)
            i = np.flatnonzero(keep)
            self.p, self.view, group = self.all_p.take(i, 0), self.all_view.take(i), self._all_group.take(i)
            attr, self.flat0 = self._all_attr.take(i, 1), self._all_flat0.take(i)
            self.R = None if self._all_R is None else self._all_R.take(i, 0)
            self.t = None if self._all_t is None else self._all_t.take(i, 0)
        self.n_out = len(keep) - len(self.p)
        self.bounds = np.searchsorted(group, np.arange(len(self.c_T_a) + 1))  # group k = [bounds[k], bounds[k+1])
        self.fx, self.fy, self.cx, self.cy = attr[0], attr[1], attr[2], attr[3]
        self.wh = attr[4:6].T
        self.wmax, self.hmax = attr[4] - 1.001, attr[5] - 1.001  # the last pixel a bilinear lookup can start at

    def restrict(self, a_T_lidar: np.ndarray, margin_px: float, min_depth: float, max_samples: int | None = None
                 ) -> None:
        """Keep only the (sample, view) pairs that project within ``margin_px`` of their image at ``a_T_lidar``: the
        others cost 1 whatever a small step does (far fewer pairs to evaluate; each sample is in one or two views).
        With ``max_samples``, an even subset of at most that many of them."""
        used = np.ones(len(self.all_p), bool) if self.use is None else self.use[self.all_view]
        self._set(used)
        u, v, z = self._project(a_T_lidar)[:3]
        near = np.zeros(len(self.all_p), bool)
        near[used] = (z > min_depth) & (u >= -margin_px) & (v >= -margin_px) & (u <= self.wh[:, 0] + margin_px) & \
            (v <= self.wh[:, 1] + margin_px)
        if max_samples is not None and near.sum() > max_samples:
            idx = np.flatnonzero(near)
            near[:] = False
            near[idx[np.linspace(0, len(idx) - 1, max_samples).round().astype(np.int64)]] = True
        self._set(near)
        self.n_out = int(used.sum()) - len(self.p)  # samples of the used views left out (each costs 1)

    def _project(self, a_T_lidar: np.ndarray) -> tuple[np.ndarray, ...]:
        self._relinearise(a_T_lidar)
        c_T_l = self.c_T_a @ a_T_lidar  # G, 4, 4
        pc = np.empty_like(self.p)
        for k in range(len(c_T_l)):
            s = slice(self.bounds[k], self.bounds[k + 1])
            pc[s] = self.p[s] @ c_T_l[k, :3, :3].T + c_T_l[k, :3, 3]
        if self.R is not None:  # each sample's own motion and camera, after the pose (View.sample_T)
            pc = np.einsum("nij,nj->ni", self.R, pc) + self.t
        z = pc[:, 2]
        zs = np.maximum(z, 1e-3)
        u = self.scale * self.fx * pc[:, 0] / zs + self.cx
        v = self.scale * self.fy * pc[:, 1] / zs + self.cy
        return u, v, z, pc, c_T_l

    def evaluate(self, a_T_lidar: np.ndarray, tau: float, min_depth: float, jac: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Per sample: robust cost ρ (N,), distance d (N,), in-image mask (N,), and with ``jac`` the (N, 7) Jacobian
        of d with respect to ξ in ``a_T_lidar · exp(ξ)`` (ξ = rotation vector, translation) and to the log of the
        focal scale.

        A sample in front of the camera but outside its image is at the distance of the nearest image point plus
        that point's distance to an edge (an upper bound of its distance to an edge of the image, continuous across
        the border): a sample leaving the image costs more gradually, not in one jump to 1, and the gradient brings
        it back. Samples behind ``min_depth`` cost 1."""
        e = self.value(a_T_lidar, tau, min_depth)
        return e.rho, e.d, e.inside, (self.jacobian(e) if jac else None)

    def value(self, a_T_lidar: np.ndarray, tau: float, min_depth: float) -> _Eval:
        """:meth:`evaluate`'s cost, keeping what :meth:`jacobian` needs (a trial step that is refused then costs no
        Jacobian). One compiled pass over the samples (:mod:`calibbev.edge_kernels`)."""
        self._relinearise(a_T_lidar)
        c_T_l = np.ascontiguousarray(self.c_T_a @ a_T_lidar)  # G, 4, 4
        n = len(self.p)
        rho, d, inside = np.empty(n), np.empty(n), np.empty(n, bool)
        edge_kernel()(*self._kernel_args(c_T_l), float(self.scale), float(tau), float(min_depth), rho, d, inside,
                      _NO_JACOBIAN, False)
        return _Eval(rho, d, inside, c_T_l, self.scale, float(tau), float(min_depth))

    def jacobian(self, e: _Eval) -> np.ndarray:
        """The (N, 7) Jacobian of :meth:`value`'s distances (see :meth:`evaluate`), at the pose and focal scale of
        ``e``."""
        n = len(e.rho)
        J = np.empty((n, 7))
        edge_kernel()(*self._kernel_args(e.c_T_l), e.scale, e.tau, e.min_depth, np.empty(n), np.empty(n),
                      np.empty(n, bool), J, True)
        return J

    def _kernel_args(self, c_T_l: np.ndarray) -> tuple:
        """The arguments of :func:`calibbev.edge_kernels.kernel` before the focal scale, for the samples kept."""
        R, t = (self.R, self.t) if self.R is not None else (_NO_MOTION_R, _NO_MOTION_T)
        return (self.bounds, c_T_l, self.p, R, t, self.fx, self.fy, self.cx, self.cy, self.wmax, self.hmax,
                self.flat0, int(self.dist.shape[2]), self._dist_flat)


_NO_MOTION_R = np.empty((0, 3, 3))
_NO_MOTION_T = np.empty((0, 3))
_NO_JACOBIAN = np.empty((0, 7))


@dataclass(slots=True)
class _Eval:
    """One :meth:`_Stack.value`: the cost per sample, and the pose and focal scale its Jacobian is taken at."""

    rho: np.ndarray  # N, robust cost (1 behind the minimum depth)
    d: np.ndarray  # N, distance to an edge (inf behind the minimum depth)
    inside: np.ndarray  # N, in the image
    c_T_l: np.ndarray  # G, 4, 4
    scale: float
    tau: float
    min_depth: float


def _inverse(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 (numpy, as :func:`_exp`)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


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

    def __init__(self, views: Sequence[View], like: EdgeProblem | None = None) -> None:
        """``like``: a problem of the same views moved (each with the same edge map: another camera delay), whose
        stacked maps are shared instead of stacked again."""
        self._like = like
        self._stack = _Stack(views, like=like._stack if like is not None else None)
        self.views = self._stack.views
        self._inside_cache: dict[tuple, np.ndarray] = {}  # view_costs: the samples in view at a reference
        self._levels: dict[int, _Stack] = {1: self._stack}

    def _at(self, reduce: int) -> _Stack:
        """The stack of the views' maps at reduction ``reduce`` (built on first use)."""
        if reduce not in self._levels:
            like = self._like._levels.get(reduce) if self._like is not None else None
            self._levels[reduce] = _Stack(self.views, reduce, like=like)
        return self._levels[reduce]

    def solve(self, a_T_lidar: np.ndarray, cfg: AlignConfig = AlignConfig(),
              use: Sequence[bool] | np.ndarray | None = None) -> AlignResult:
        """:func:`align` over all views, or only those where ``use`` (one flag per view) is true."""
        flags = None if use is None else np.asarray(use, bool)
        if flags is not None and flags.shape != (len(self.views),):
            raise BadInputError(f"use needs one flag per view ({len(self.views)}), got shape {flags.shape}")
        for f, _, _ in cfg.stages():
            self._at(f)
        if cfg.search_reduce is not None:
            self._at(cfg.search_reduce)
        for st in self._levels.values():
            st.use = flags
        return _solve(self, a_T_lidar, cfg)


    def view_costs(self, a_T_lidar: np.ndarray, reference: np.ndarray, tau: float = 3.0, min_depth: float = 0.5,
                   focal_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Mean robust cost per view ``(V,)`` at ``a_T_lidar`` (with the views' focal lengths scaled by
        ``focal_scale``), and the sample count per view ``(V,)``.

        Each view's samples are those in view at ``reference`` (the same set for every pose scored against that
        reference, so costs of different poses compare pairwise); a sample a pose moves out of view costs what the
        robust cost gives it there (up to 1, the cost of a sample on no edge). ``reference`` may be several poses
        ``(K, 4, 4)``: the samples in view at every one of them, so that no pose among them is charged for the
        samples another one moves out of the image (a short image: 5° of pitch moves a sixth of a KITTI frame's rows).
        Views with no sample in view at ``reference`` get cost 1 and count 0.
        """
        st = self._stack
        st.use = None
        st._set(np.ones(len(st.all_p), bool))
        st.scale = 1.0
        refs = np.asarray(reference, np.float64).reshape(-1, 4, 4)
        key = (refs.tobytes(), float(tau), float(min_depth))
        inside_ref = self._inside_cache.get(key)
        if inside_ref is None:  # the same reference scores every candidate and every step of a profile
            inside_ref = st.evaluate(refs[0], tau, min_depth, False)[2].copy()
            for R in refs[1:]:
                inside_ref &= st.evaluate(R, tau, min_depth, False)[2]
            if len(self._inside_cache) >= 8:
                self._inside_cache.clear()
            self._inside_cache[key] = inside_ref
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


def _solve(problem: EdgeProblem, a_T_lidar: np.ndarray, cfg: AlignConfig) -> AlignResult:
    best = _align_from(problem, np.asarray(a_T_lidar, np.float64), cfg)
    if cfg.starts_deg > 0:
        cost_start = best.cost_start
        for axis in range(3):
            for sign in (-1.0, 1.0):
                w = np.zeros(6)
                w[axis] = sign * math.radians(cfg.starts_deg)
                r = _align_from(problem, np.asarray(a_T_lidar, np.float64) @ _exp(w), cfg.replace(search_deg=0.0))
                best = r if r.cost < best.cost else best
        best.cost_start = cost_start
    return best


def _mean_cost(st: _Stack, T: np.ndarray, tau: float, cfg: AlignConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Mean robust cost over every sample of the used views (those out of view cost 1), with d and the in-view mask
    of the samples in view."""
    st.restrict(T, margin_px=0.0, min_depth=cfg.min_depth_m)
    rho, d, inside, _ = st.evaluate(T, tau, cfg.min_depth_m, False)
    return (float(rho.sum()) + st.n_out) / max(len(rho) + st.n_out, 1), d, inside


def _search(st: _Stack, T: np.ndarray, tau: float, cfg: AlignConfig) -> list[np.ndarray]:
    """The rotations of a grid within ±``cfg.search_deg`` of ``T`` (steps of ``search_step_deg`` about each axis of
    the solved frame), or with ``cfg.search_m`` its translations within ±that (steps of ``search_step_m`` along each
    axis, the rotation kept), that are local minima of the robust cost at scale ``tau`` (the map's pixels) on an even
    subset of the samples in view at ``T`` (lower than their 26 grid neighbours or equal), the ``cfg.search_keep``
    lowest first, only those lower than ``T`` itself; ``[T]`` when none is."""
    st.restrict(T, margin_px=0.0, min_depth=cfg.min_depth_m, max_samples=cfg.search_samples)
    if cfg.search_m > 0:
        steps, at = np.arange(-cfg.search_m, cfg.search_m + 1e-9, cfg.search_step_m), 3
    else:
        steps, at = np.radians(np.arange(-cfg.search_deg, cfg.search_deg + 1e-9, cfg.search_step_deg)), 0
    n = len(steps)
    start_cost = float(st.evaluate(T, tau, cfg.min_depth_m, False)[0].sum())
    cost = np.empty((n, n, n))
    st.frozen = True  # (pose-dependent samples stay as derived at T: a coarse grid, its minima refined after)
    try:
        for i, a in enumerate(steps):
            for j, b in enumerate(steps):
                for k, c in enumerate(steps):
                    xi = np.zeros(6)
                    xi[at:at + 3] = a, b, c
                    cost[i, j, k] = float(st.evaluate(T @ _exp(xi), tau, cfg.min_depth_m, False)[0].sum())
    finally:
        st.frozen = False
    # local minima: no lower grid neighbour (the grid's border padded with +inf)
    padded = np.pad(cost, 1, constant_values=np.inf)
    lowest = np.full_like(cost, np.inf)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if di or dj or dk:
                    lowest = np.minimum(lowest, padded[1 + di:n + 1 + di, 1 + dj:n + 1 + dj, 1 + dk:n + 1 + dk])
    minima = np.argwhere((cost <= lowest) & (cost < start_cost))
    minima = sorted(minima.tolist(), key=lambda m: cost[tuple(m)])[: cfg.search_keep]
    if not minima:
        return [T]
    out = []
    for i, j, k in minima:
        xi = np.zeros(6)
        xi[at:at + 3] = steps[i], steps[j], steps[k]
        out.append(T @ _exp(xi))
    return out


def _bounded(step: np.ndarray, dof: list[int], cfg: AlignConfig) -> np.ndarray:
    """``step`` (over ``dof``) shortened so that it rotates at most ``max_step_deg`` and translates at most
    ``max_step_m`` (the direction is kept)."""
    xi = np.zeros(7)
    xi[dof] = step
    k = min(1.0, math.radians(cfg.max_step_deg) / max(float(np.linalg.norm(xi[:3])), 1e-12),
            cfg.max_step_m / max(float(np.linalg.norm(xi[3:6])), 1e-12))
    return step * k


def _lm(st: _Stack, T: np.ndarray, tau: float, dof: list[int], cfg: AlignConfig) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt on the IRLS steps of one scale ``tau`` (the map's pixels) over ``dof``, from ``T``; a step
    is kept only when it lowers the robust cost, and is at most ``max_step_deg`` / ``max_step_m`` long. Updates
    ``st.scale`` (the focal scale) in place; returns the pose and the iterations taken."""
    lam = 1e-3
    iters = 0
    if not dof:  # nothing free at this stage
        return T, 0
    # the samples in the image at the start of a scale are the scale's set: one that leaves costs more gradually
    # (evaluate), one that enters is not counted (were it counted, poses that bring more of the cloud into a
    # small image would look better whatever their fit)
    st.restrict(T, margin_px=0.0, min_depth=cfg.min_depth_m)
    rho, d, _, J = st.evaluate(T, tau, cfg.min_depth_m, True)
    cost = float(rho.sum())
    for _ in range(cfg.iterations):
        iters += 1
        assert J is not None
        front = np.isfinite(d)
        di = np.where(front, d, 0.0)
        w = np.where(front, 2 * tau * tau / (di * di + tau * tau) ** 2, 0.0)  # IRLS weight ρ'(d)/d
        Jd = J[:, dof]
        Hd = (Jd * w[:, None]).T @ Jd
        g = (Jd * (w * di)[:, None]).sum(0)
        improved = False
        scale = st.scale
        step = np.zeros(len(dof))
        for _try in range(6):
            A = Hd + lam * np.diag(np.diag(Hd) + 1e-9)
            try:
                step = _bounded(-np.linalg.solve(A, g), dof, cfg)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            xi = np.zeros(7)
            xi[dof] = step
            T_new = T @ _exp(xi[:6])
            st.scale = scale * math.exp(xi[6])
            e = st.value(T_new, tau, cfg.min_depth_m)
            if e.rho.sum() < cost:
                T, rho, d, J, cost = T_new, e.rho, e.d, st.jacobian(e), float(e.rho.sum())
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            st.scale = scale
            lam *= 4
        if not improved or np.abs(step).max() < cfg.step_tol:
            break
    return T, iters


def _align_from(problem: EdgeProblem, a_T_lidar: np.ndarray, cfg: AlignConfig) -> AlignResult:
    full = problem._at(1)
    if len(full.all_p) == 0:
        raise BadInputError("edge alignment: no LiDAR edge samples in any view")
    T = np.asarray(a_T_lidar, np.float64).copy()
    fine = cfg.taus_px[-1]
    full.scale = 1.0
    cost_start = _mean_cost(full, T, fine, cfg)[0]
    stages = cfg.stages()
    outputs = [(T, 1.0)]  # the start, the search's starts and each stage's result, with its focal scale
    seeds = [T]
    grid = (3, 4, 5) if cfg.search_m > 0 else (0, 1, 2) if cfg.search_deg > 0 else ()
    if grid and not set(grid) & set(cfg.fixed):  # (the grid moves along each of its three axes)
        f0, tau0, _ = stages[0]
        f = cfg.search_reduce if cfg.search_reduce is not None else f0
        tau = cfg.search_tau_px if cfg.search_tau_px is not None else tau0
        seeds = _search(problem._at(f), T, tau / f, cfg)
        outputs += [(S, 1.0) for S in seeds]
    iters = 0
    for seed in seeds:
        T, scale = seed, 1.0
        for f, tau, rot_only in stages:
            st = problem._at(f)
            st.scale = scale
            T, k = _lm(st, T, tau / f, cfg.dof(rot_only), cfg)
            iters += k
            scale, st.scale = st.scale, 1.0
            outputs.append((T, scale))
    # never worse than where it started: each stage lowers its own scale's cost, but a coarse map can mislead (few
    # samples, a small image); the result is the stage output of the lowest cost at the finest scale, on the samples
    # in view at the start
    def best_output() -> int:
        full.restrict(outputs[0][0], margin_px=0.0, min_depth=cfg.min_depth_m)
        costs = []
        for T_k, s_k in outputs:
            full.scale = s_k
            costs.append(float(full.evaluate(T_k, fine, cfg.min_depth_m, False)[0].sum()))
        return min(range(len(costs)), key=lambda k: (costs[k], -k))  # ties: the later, finer stage

    k_best = best_output()
    if k_best == 0 and len(stages) > len(cfg.taus_px):  # the coarse stages led astray: the fine ones alone, locally
        T, scale = outputs[0]
        for _, tau, rot_only in stages[len(stages) - len(cfg.taus_px):]:
            full.scale = scale
            T, k = _lm(full, T, tau, cfg.dof(rot_only), cfg)
            iters += k
            scale = full.scale
        outputs.append((T, scale))
        k_best = best_output()
    T, scale = outputs[k_best]
    full.scale = scale
    cost_end, d, inside = _mean_cost(full, T, fine, cfg)
    full.scale = 1.0
    return AlignResult(a_T_lidar=T, cost_start=cost_start, cost=cost_end, samples=int(inside.sum()),
                       inliers=int((inside & (d < fine)).sum()), iterations=iters, focal_scale=scale)
