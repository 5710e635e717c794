"""Spinning LiDAR by ray casting.

One ray per (beam, column) of a :class:`calibbev.sim.config.BeamPattern`, all from the LiDAR's origin and cast at one
instant (no motion during the sweep). Rays are laid out as a ``(beams sorted by elevation, columns)`` grid so that a
primitive is only tested against the rays in its azimuth interval (exact, from its bounding-box corners) and its
elevation interval (conservative, from its bounding sphere).

Per return:

* range noise: ``r + N(0, range_noise_m)``; returns outside ``[min_range_m, max_range_m]`` are dropped;
* dropout: each return is lost with probability ``dropout``;
* self hits: returns whose hit point lies inside the ego box (rig frame) are dropped;
* intensity = ``clip(reflectivity * |cos(incidence)| / (1 + (r / falloff)²) * gain[beam], 0, 1) * intensity_scale``,
  where the reflectivity comes from the material and its texture (lane paint and signs bright, glass and tyres dark)
  and ``gain`` is the optional per-beam gain (:func:`beam_gains`, 1 by default);
* optional realism dropouts (:class:`Realism`, all off by default), drawn after everything above so that the returns
  that survive are exactly those of the same cast without them: a return on glass is lost with probability
  ``glass_dropout`` (it passes through the pane, as real LiDARs' often do), one at range ``r`` with
  ``range_dropout * (r / max_range_m)²`` (weak far echoes) and one at incidence ``θ`` with
  ``grazing_dropout * clip((θ - 60°) / 30°, 0, 1)²`` (grazing echoes); independent, so a return survives with the
  product of the three survival probabilities.

Points are returned in the LiDAR frame in firing order: column by column (azimuth from -180°), and within a column by
increasing elevation (``LidarCast.ring`` gives each point's index in the pattern's elevation table).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from calibbev.errors import BadInputError
from calibbev.geometry import se3_inverse
from calibbev.sim.config import BeamPattern
from calibbev.sim.primitives import Primitives, cast_rects, intersect_ground
from calibbev.sim.scene import Scene
from calibbev.sim.textures import surface

GROUND = -1
GRAZING_ONSET_DEG = 60.0  # grazing dropout starts at this incidence angle and reaches its full value at 90°
#: A rolling sweep places the scene's moving primitives (traffic) at this many instants of the sweep, each sector at
#: the nearest: a car is then off by its speed times at most period / (2 * MOVING_INSTANTS) (4 cm at 14 m/s and
#: 10 Hz); the static world is cast from each sector's own pose (:func:`rolling_sectors`)
MOVING_INSTANTS = 16


@dataclass
class LidarCast:
    points: np.ndarray  # P, 4 float32: x, y, z (LiDAR frame), intensity
    ring: np.ndarray  # P int16: beam index in the pattern's table
    column: np.ndarray  # P int16: azimuth column
    ids: np.ndarray  # P int32: primitive index into `prims`, or GROUND (-1)
    true_range: np.ndarray  # P float32: noise-free range (m)
    prims: Primitives
    # P int64: each point's instant minus the sweep's stamp (ns) for a rolling sweep (cast_lidar_rolling), else None
    time_ns: np.ndarray | None = None
    # P int64: the instant each point was cast from (its sector's middle) minus the stamp, for a rolling sweep
    cast_time_ns: np.ndarray | None = None
    glass: np.ndarray | None = None  # P bool: the return is from glass (a window, a car's glass)


@dataclass(frozen=True)
class Realism:
    """The optional LiDAR effects of :class:`calibbev.sim.config.SimConfig` (module docstring); the default is off."""

    glass_dropout: float = 0.0  # probability that a return on glass is lost
    range_dropout: float = 0.0  # probability that a return at the pattern's max range is lost, ∝ (r / max)²
    grazing_dropout: float = 0.0  # probability that a grazing return (90°) is lost, rising above GRAZING_ONSET_DEG
    beam_gain: np.ndarray | None = None  # (B,) float32 per-beam intensity gain by table index, or None (all 1)

    @property
    def drops(self) -> bool:
        return self.glass_dropout > 0 or self.range_dropout > 0 or self.grazing_dropout > 0


NO_REALISM = Realism()


def beam_gains(lidar_id: str, n_beams: int, sigma: float, seed: int = 0) -> np.ndarray | None:
    """``(n_beams,) float32`` per-beam intensity gains ``exp(N(0, sigma))``, a fixed function of ``(lidar_id, seed)``
    (a real unit's lasers differ in power and receiver gain until calibrated, and the difference stays with the
    laser), or None when ``sigma`` is 0. The id is hashed with CRC-32, which, unlike ``hash()``, is the same in every
    process."""
    if sigma < 0:
        raise BadInputError(f"beam gain sigma must be >= 0, got {sigma}")
    if sigma == 0:
        return None
    rng = np.random.default_rng([zlib.crc32(lidar_id.encode("utf-8")), int(seed), 4242])
    return np.exp(rng.normal(0.0, sigma, int(n_beams))).astype(np.float32)


@lru_cache(maxsize=16)
def _beam_grid(pattern: BeamPattern) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions ``(3, B, C)`` float32 in the LiDAR frame with beams sorted by elevation, the sorted elevations
    ``(B,)`` (rad) and the original beam index of each sorted row ``(B,)``."""
    elev = np.radians(np.asarray(pattern.elevations_deg, dtype=np.float64))
    order = np.argsort(elev, kind="stable")
    elev_sorted = elev[order]
    az = column_azimuths(pattern)
    ce, se = np.cos(elev_sorted)[:, None], np.sin(elev_sorted)[:, None]
    d = np.empty((3, len(elev), len(az)), np.float32)
    d[0] = ce * np.cos(az)[None, :]
    d[1] = ce * np.sin(az)[None, :]
    d[2] = se
    for a in (d, elev_sorted, order):
        a.setflags(write=False)
    return d, elev_sorted, order


def column_azimuths(pattern: BeamPattern) -> np.ndarray:
    """``(C,)`` azimuth of each column (rad): ``-π + k * res``."""
    return -np.pi + np.arange(pattern.n_columns) * np.radians(pattern.azimuth_res_deg)


def _column_interval(prims: Primitives, R: np.ndarray, t: np.ndarray, cen: np.ndarray, rad: np.ndarray,
                     dh: np.ndarray, nc: int, res: float, margin: np.ndarray | float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive column ranges ``(k_lo, k_hi)`` (n,) int64 (``k_lo`` may be negative and ``k_hi`` >= ``nc``: they
    wrap; ``0, nc - 1`` for every column) each primitive spans in azimuth, widened by ``margin`` (rad) each side:
    exact from its bounding-box corners when the origin is outside the bounding circle of its footprint. ``cen``,
    ``dh``: centres (n, 3) in the LiDAR frame (``R``, ``t``: lidar_T_world) and their horizontal distances."""
    corners = prims.corners() @ R.T + t  # n, 8, 3
    az_c = np.arctan2(cen[:, 1], cen[:, 0])
    rel = np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi
    full_az = dh <= rad
    k_lo = np.ceil((az_c + rel.min(axis=1) - margin + np.pi) / res - 1e-6)
    k_hi = np.floor((az_c + rel.max(axis=1) + margin + np.pi) / res + 1e-6)
    full_az |= (k_hi - k_lo + 1) >= nc
    return np.where(full_az, 0, k_lo).astype(np.int64), np.where(full_az, nc - 1, k_hi).astype(np.int64)


def _sector_candidates(prims: Primitives, lidar_T_world: np.ndarray, pattern: BeamPattern, shift_m: float,
                       turn_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The primitives any ray of a column range can hit from a pose within ``shift_m`` / ``turn_rad`` of
    ``lidar_T_world``: ``(index, k_lo, k_hi)`` of those within reach, with their (wrapping, inclusive) column ranges
    at ``lidar_T_world`` widened to hold every such pose: the parallax of a shifted origin (``arcsin(shift / d)`` at
    horizontal distance ``d``; every column when the primitive is that close) plus three times the turn (a rotation
    about a tilted axis moves a direction's azimuth by more than its angle at high elevations) plus a column."""
    nc = pattern.n_columns
    res = np.radians(pattern.azimuth_res_deg)
    R, t = lidar_T_world[:3, :3], lidar_T_world[:3, 3]
    cen = prims.center @ R.T + t
    rad = prims.bounding_radius()
    dist = np.linalg.norm(cen, axis=1)
    keep = np.flatnonzero((dist - rad < pattern.max_range_m + shift_m) & (dist - rad < prims.max_dist + shift_m))
    cen, rad = cen[keep], rad[keep]
    dh = np.hypot(cen[:, 0], cen[:, 1])
    near = dh - rad
    with np.errstate(divide="ignore", invalid="ignore"):
        parallax = np.where(near > 1.5 * shift_m, np.arcsin(np.clip(1.5 * shift_m / near, 0.0, 1.0)), np.pi)
    margin = parallax + 3.0 * turn_rad + res
    k_lo, k_hi = _column_interval(prims.subset(keep), R, t, cen, rad, np.where(near > 1.5 * shift_m, dh, 0.0), nc,
                                  res, margin)
    return keep, k_lo, k_hi


def lidar_rects(prims: Primitives, lidar_T_world: np.ndarray, pattern: BeamPattern,
                columns: tuple[int, int] | None = None) -> np.ndarray:
    """``(M, 5)`` int rows ``(prim, b0, b1, c0, c1)`` of the ray grid (sorted beams x columns) each primitive can hit.
    A primitive whose azimuth interval wraps through ±180° gets two rows.

    ``columns = (s0, s1)``: only the half-open range of columns ``[s0, s1)`` (a sector of a rolling sweep): rows are
    clipped to it and given relative to ``s0`` (for a grid of ``s1 - s0`` columns); rows outside it are dropped."""
    if not len(prims):
        return np.zeros((0, 5), np.int64)
    _, elev, _ = _beam_grid(pattern)
    nb, nc = pattern.n_beams, pattern.n_columns
    res = np.radians(pattern.azimuth_res_deg)
    R, t = lidar_T_world[:3, :3], lidar_T_world[:3, 3]
    cen = prims.center @ R.T + t
    rad = prims.bounding_radius()
    dist = np.linalg.norm(cen, axis=1)
    keep = np.flatnonzero((dist - rad < pattern.max_range_m) & (dist - rad < prims.max_dist))
    if not keep.size:
        return np.zeros((0, 5), np.int64)
    cen, rad, dist = cen[keep], rad[keep], dist[keep]
    dh = np.hypot(cen[:, 0], cen[:, 1])
    k_lo, k_hi = _column_interval(prims.subset(keep), R, t, cen, rad, dh, nc, res)
    # Elevation: the bounding sphere's cone.
    full_el = dist <= rad
    with np.errstate(invalid="ignore"):
        th = np.arctan2(cen[:, 2], dh)
        half = np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0, 1))
    b0 = np.where(full_el, 0, np.searchsorted(elev, th - half - 1e-6, side="left"))
    b1 = np.where(full_el, nb, np.searchsorted(elev, th + half + 1e-6, side="right"))
    i = np.flatnonzero((b1 > b0) & (k_hi >= k_lo))
    lo, hi = k_lo[i], k_hi[i]
    lo_m, hi_m = lo % nc, hi % nc
    single = (lo_m <= hi_m) & (hi - lo < nc)
    # one row per primitive, or two where its interval wraps through column 0 (the first row first, as cast_rects
    # keeps the first of equally near hits)
    first = np.stack([keep[i], b0[i], b1[i], lo_m, np.where(single, hi_m + 1, nc)], axis=1)
    w = np.flatnonzero(~single)
    second = np.stack([keep[i[w]], b0[i[w]], b1[i[w]], np.zeros(len(w), np.int64), hi_m[w] + 1], axis=1)
    rows = np.concatenate([first, second]).astype(np.int64).reshape(-1, 5)
    rows = rows[np.argsort(np.concatenate([2 * np.arange(len(i)), 2 * w + 1]), kind="stable")]
    if columns is not None:
        s0, s1 = columns
        rows[:, 3] = np.maximum(rows[:, 3], s0) - s0
        rows[:, 4] = np.minimum(rows[:, 4], s1) - s0
        rows = rows[rows[:, 4] > rows[:, 3]]
    return rows


@dataclass(frozen=True)
class _Sector:
    """Columns ``[c0, c1)`` of one sweep cast from one pose at one instant."""

    world_T_lidar: np.ndarray  # 4, 4
    time_s: float  # scene time (moving primitives)
    c0: int
    c1: int
    rig_T_world: np.ndarray | None  # 4, 4: for the self-hit box
    prims: Primitives | None = None  # the candidate primitives (None: the scene's primitives near the origin)


def _check_cast_args(rng: np.random.Generator | None, range_noise_m: float, dropout: float,
                     ego_box_m: tuple | None, rig_given: bool, realism: Realism = NO_REALISM,
                     pattern: BeamPattern | None = None) -> None:
    if (range_noise_m > 0 or dropout > 0 or realism.drops) and rng is None:
        raise BadInputError("cast_lidar: range noise or dropout needs an rng")
    for name in ("glass_dropout", "range_dropout", "grazing_dropout"):
        if not 0.0 <= getattr(realism, name) <= 1.0:
            raise BadInputError(f"cast_lidar: {name} must be in [0, 1], got {getattr(realism, name)}")
    if realism.beam_gain is not None and pattern is not None and np.shape(realism.beam_gain) != (pattern.n_beams,):
        raise BadInputError(f"cast_lidar: beam_gain must have one gain per beam ({pattern.n_beams}), got shape "
                            f"{np.shape(realism.beam_gain)}")
    if (ego_box_m is None) != (not rig_given):
        raise BadInputError("cast_lidar: pass both ego_box_m and rig_T_world, or neither")


def cast_lidar(
    scene: Scene, world_T_lidar: np.ndarray, pattern: BeamPattern, *, time_s: float = 0.0,
    rng: np.random.Generator | None = None, range_noise_m: float = 0.0, dropout: float = 0.0,
    intensity_scale: float = 1.0, intensity_falloff_m: float = 60.0,
    ego_box_m: tuple[float, float, float, float, float, float] | None = None, rig_T_world: np.ndarray | None = None,
    realism: Realism = NO_REALISM,
) -> LidarCast:
    """Cast one sweep.

    Args:
        world_T_lidar: ``(4, 4)`` pose of the LiDAR frame in the world.
        pattern: the beam pattern (ranges included).
        rng: needed when ``range_noise_m > 0`` or ``dropout > 0``.
        ego_box_m, rig_T_world: self-hit box ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in the rig frame and the
            transform that takes world points into it; both or neither.
        realism: optional glass / range / grazing dropouts and per-beam gains (module docstring); the dropouts need
            an rng.

    Returns:
        :class:`LidarCast` with ``points (P, 4) float32`` in the LiDAR frame (see the module docstring).
    """
    world_T_lidar = np.asarray(world_T_lidar, dtype=np.float64)
    if world_T_lidar.shape != (4, 4):
        raise BadInputError(f"world_T_lidar must be 4x4, got {world_T_lidar.shape}")
    _check_cast_args(rng, range_noise_m, dropout, ego_box_m, rig_T_world is not None, realism, pattern)
    sector = _Sector(world_T_lidar, time_s, 0, pattern.n_columns, rig_T_world)
    return _cast(scene, pattern, [sector], rng=rng, range_noise_m=range_noise_m, dropout=dropout,
                 intensity_scale=intensity_scale, intensity_falloff_m=intensity_falloff_m, ego_box_m=ego_box_m,
                 realism=realism)


def sweep_fraction(azimuth_rig: np.ndarray | float) -> np.ndarray | float:
    """Share of a sweep done when the beam points at ``azimuth_rig`` (rad, in the rig frame): the beam starts behind
    the rig (azimuth ±180°) and turns counter-clockwise, as :func:`calibbev.sim.simulate.trigger_offsets_ns`
    assumes for the cameras."""
    return ((np.asarray(azimuth_rig, np.float64) - np.pi) % (2 * np.pi)) / (2 * np.pi)


def column_times_ns(pattern: BeamPattern, rig_T_lidar: np.ndarray, period_ns: int) -> np.ndarray:
    """``(C,) int64`` instant of each column minus the sweep's stamp (ns), for a sweep that lasts ``period_ns`` and
    ends at its stamp: ``round(-period + fraction * period)`` with the fraction of the column's azimuth in the rig
    frame (:func:`sweep_fraction`; the formula of the cameras' trigger offsets)."""
    az = column_azimuths(pattern)
    d = np.asarray(rig_T_lidar, np.float64)[:3, :3] @ np.stack([np.cos(az), np.sin(az), np.zeros_like(az)])
    frac = sweep_fraction(np.arctan2(d[1], d[0]))
    return np.round(-period_ns + frac * period_ns).astype(np.int64)


def rolling_sectors(world_T_rig_at: Callable[[float], np.ndarray], stamp_s: float, period_s: float,
                    pattern: BeamPattern, residual_m: float) -> int:
    """How many sectors a rolling sweep is cast in so that no point is off by more than ``residual_m``: a point of a
    sector is cast from the pose at the sector's middle instant, at most half a sector (``period / 2K``) from its
    own; over the sweep the rig moves ``|Δt| + |Δθ| · max_range`` at most at a point's range (translation plus
    rotation angle times the pattern's maximum range), so ``K = ceil(that / (2 · residual_m))``, at least 1, at most
    one sector per column. (Assumes the motion is steady within the sweep; moving traffic is placed at the sector's
    instant and is off by its own speed times half a sector.)"""
    step = _inverse(np.asarray(world_T_rig_at(stamp_s - period_s), np.float64)) @ world_T_rig_at(stamp_s)
    angle = float(np.arccos(np.clip((np.trace(step[:3, :3]) - 1) / 2, -1.0, 1.0)))
    reach = float(np.linalg.norm(step[:3, 3])) + angle * pattern.max_range_m
    return int(min(max(math.ceil(reach / (2 * residual_m)), 1), pattern.n_columns))


def cast_lidar_rolling(
    scene: Scene, world_T_rig_at: Callable[[float], np.ndarray], rig_T_lidar: np.ndarray, pattern: BeamPattern, *,
    stamp_s: float, period_ns: int, residual_m: float = 0.01, sectors: int | None = None,
    rng: np.random.Generator | None = None, range_noise_m: float = 0.0, dropout: float = 0.0,
    intensity_scale: float = 1.0, intensity_falloff_m: float = 60.0,
    ego_box_m: tuple[float, float, float, float, float, float] | None = None, realism: Realism = NO_REALISM,
) -> LidarCast:
    """Cast one sweep as a spinning LiDAR measures it on a moving rig: each column from the rig's pose at the instant
    the beam passes it (the sweep lasts ``period_ns`` and ends at ``stamp_s``; it starts behind the rig and turns
    counter-clockwise, :func:`column_times_ns`), each point reported in the LiDAR frame *at its own instant*
    (uncorrected, as a real sensor reports it), with ``time_ns`` = its column's instant minus the stamp.

    The columns are cast in ``sectors`` groups of consecutive firing (default :func:`rolling_sectors`: no point off
    by more than ``residual_m``), each a restricted cast (:func:`lidar_rects` clipped to its columns), so the whole
    sweep costs about one full cast. Points come in firing order (column by column from the sweep's start, within a
    column by increasing elevation) with their ring indices, as :func:`cast_lidar`'s do; with a rig that does not
    move the points equal :func:`cast_lidar`'s (to float rounding).

    Args:
        world_T_rig_at: the rig's pose ``world_T_rig (4, 4)`` at a time (s, scene time).
        rig_T_lidar: ``(4, 4)`` the LiDAR's extrinsic.
        ego_box_m: self-hit box in the rig frame at each sector's instant (or None).
    """
    rig_T_lidar = np.asarray(rig_T_lidar, dtype=np.float64)
    if rig_T_lidar.shape != (4, 4):
        raise BadInputError(f"rig_T_lidar must be 4x4, got {rig_T_lidar.shape}")
    if period_ns <= 0:
        raise BadInputError(f"period_ns must be > 0, got {period_ns}")
    _check_cast_args(rng, range_noise_m, dropout, ego_box_m, ego_box_m is not None, realism, pattern)
    nc = pattern.n_columns
    col_ns = column_times_ns(pattern, rig_T_lidar, period_ns)
    k = sectors if sectors is not None else rolling_sectors(world_T_rig_at, stamp_s, period_ns * 1e-9, pattern,
                                                            residual_m)
    if not 1 <= k <= nc:
        raise BadInputError(f"sectors must be in 1..{nc} (the pattern's columns), got {k}")
    fire = np.argsort(col_ns, kind="stable")  # columns in firing order
    groups = np.array_split(fire, k)
    times = [stamp_s + 0.5 * (int(col_ns[c].min()) + int(col_ns[c].max())) * 1e-9 for c in groups]
    rigs = [np.asarray(world_T_rig_at(t), np.float64) for t in times]
    poses = [W @ rig_T_lidar for W in rigs]
    pick = _static_candidates(scene, poses, pattern)
    moving: dict[int, Primitives] = {}
    period_s = period_ns * 1e-9
    parts: list[_Sector] = []
    for cols, t_mid, world_T_rig, pose in zip(groups, times, rigs, poses, strict=True):
        rig_T_world = _inverse(world_T_rig) if ego_box_m is not None else None
        if pick is not None:  # moving primitives at MOVING_INSTANTS instants of the sweep (see the constant)
            b = min(int((t_mid - stamp_s + period_s) / period_s * MOVING_INSTANTS), MOVING_INSTANTS - 1)
            if b not in moving:  # around this sector's origin, which is within a metre of the instant's
                t_b = stamp_s - period_s + (b + 0.5) * period_s / MOVING_INSTANTS
                moving[b] = scene.moving_near(pose[:2, 3], pattern.max_range_m + 2.0, t_b)  # type: ignore[attr-defined]
        srt = np.sort(cols)
        cut = np.flatnonzero(np.diff(srt) > 1) + 1  # contiguous runs of column indices (two where it wraps)
        for run in np.split(srt, cut):
            c0, c1 = int(run[0]), int(run[-1]) + 1
            prims = None if pick is None else Primitives.concat([pick(c0, c1), moving[b]])
            parts.append(_Sector(pose, t_mid, c0, c1, rig_T_world, prims))
    rank = np.empty(nc, np.int64)
    rank[fire] = np.arange(nc)
    out = _cast(scene, pattern, parts, rng=rng, range_noise_m=range_noise_m, dropout=dropout,
                intensity_scale=intensity_scale, intensity_falloff_m=intensity_falloff_m, ego_box_m=ego_box_m,
                column_rank=rank, realism=realism)
    col = out.column.astype(np.int64)
    out.time_ns = col_ns[col]
    cast_ns = np.empty(nc, np.int64)
    for cols, t_mid in zip(groups, times, strict=True):
        cast_ns[cols] = round((t_mid - stamp_s) * 1e9)
    out.cast_time_ns = cast_ns[col]
    return out


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _static_candidates(scene: Scene, poses: list[np.ndarray], pattern: BeamPattern
                       ) -> Callable[[int, int], Primitives] | None:
    """For a scene that tells its static primitives from its moving ones (``static_near`` / ``moving_near``): the
    static primitives fetched once for all the sweep's ``poses`` (world_T_lidar) and a function of a column range
    ``[c0, c1)`` that gives those the range's rays can hit from any of the poses (:func:`_sector_candidates`), so
    each sector's cast tests only its own primitives. None for other scenes (each sector then asks the scene)."""
    if not (hasattr(scene, "static_near") and hasattr(scene, "moving_near")):
        return None
    mid = poses[len(poses) // 2]
    shift = max(float(np.linalg.norm(P[:3, 3] - mid[:3, 3])) for P in poses)
    turn = max(float(np.arccos(np.clip((np.trace(mid[:3, :3].T @ P[:3, :3]) - 1) / 2, -1.0, 1.0))) for P in poses)
    static = scene.static_near(mid[:2, 3], pattern.max_range_m + shift)
    if not len(static):
        return lambda c0, c1: static
    keep, k_lo, k_hi = _sector_candidates(static, _inverse(mid), pattern, shift, turn)
    nc = pattern.n_columns

    def pick(c0: int, c1: int) -> Primitives:
        hit = np.zeros(len(keep), bool)
        for off in (-nc, 0, nc):  # the ranges may wrap through column 0
            hit |= (k_lo + off <= c1 - 1) & (k_hi + off >= c0)
        return static.subset(keep[hit])

    return pick


def _cast(scene: Scene, pattern: BeamPattern, sectors: list[_Sector], *, rng: np.random.Generator | None,
          range_noise_m: float, dropout: float, intensity_scale: float, intensity_falloff_m: float,
          ego_box_m: tuple[float, float, float, float, float, float] | None,
          column_rank: np.ndarray | None = None, realism: Realism = NO_REALISM) -> LidarCast:
    """The returns of the rays of ``sectors`` (each cast from its own pose and scene time), in firing order: the
    sectors' rays column by column, reordered by ``column_rank`` (C,) when given."""
    dirs_l, _, order = _beam_grid(pattern)
    nb, nc = dirs_l.shape[1:]
    ts, idss, dws, origins, cols, sec_of, prim_sets = [], [], [], [], [], [], []
    n_prims = 0
    for k, sec in enumerate(sectors):
        R = sec.world_T_lidar[:3, :3]
        origin = sec.world_T_lidar[:3, 3].copy()
        m = sec.c1 - sec.c0
        sub = dirs_l if m == nc else dirs_l[:, :, sec.c0:sec.c1]
        dirs = (R.astype(np.float32) @ sub.reshape(3, -1)).reshape(3, nb, m)
        t = intersect_ground(origin, dirs).astype(np.float32)
        ids = np.full((nb, m), GROUND, np.int32)
        prims = sec.prims if sec.prims is not None else scene.primitives_near(origin[:2], pattern.max_range_m,
                                                                               sec.time_s)
        lidar_T_world = se3_inverse(sec.world_T_lidar) if len(sectors) == 1 else _inverse(sec.world_T_lidar)
        rects = lidar_rects(prims, lidar_T_world, pattern, None if m == nc else (sec.c0, sec.c1))
        cast_rects(origin, dirs, prims, rects, t, ids)
        # firing order within the sector: column-major
        ts.append(t.T.reshape(-1))
        ids = ids.T.reshape(-1)
        idss.append(np.where(ids >= 0, ids + n_prims, ids))
        n_prims += len(prims)
        prim_sets.append(prims)
        dws.append(dirs.transpose(0, 2, 1).reshape(3, -1))
        origins.append(origin)
        cols.append(np.arange(sec.c0, sec.c1))
        sec_of.append(np.full(nb * m, k, np.int32))
    if len(sectors) == 1:
        t, ids, d_w, column = ts[0], idss[0], dws[0], cols[0]
        ray_sector = sec_of[0]
        prims = prim_sets[0]
    else:
        t, ids, d_w, column = np.concatenate(ts), np.concatenate(idss), np.concatenate(dws, axis=1), \
            np.concatenate(cols)
        ray_sector = np.concatenate(sec_of)
        prims = Primitives.concat(prim_sets)
    ring = np.tile(order.astype(np.int16), len(column))
    column = np.repeat(column.astype(np.int16), nb)
    d_l = dirs_l[:, :, column.astype(np.int64)[::nb]].transpose(0, 2, 1).reshape(3, -1)
    if column_rank is not None:  # the sectors' rays in firing order (stable: a column keeps its elevation order)
        perm = np.argsort(column_rank[column.astype(np.int64)], kind="stable")
        t, ids, d_w, d_l, ring, column, ray_sector = (t[perm], ids[perm], d_w[:, perm], d_l[:, perm], ring[perm],
                                                      column[perm], ray_sector[perm])
    origin_of = np.stack(origins)  # S, 3 float64
    valid = (t >= pattern.min_range_m) & (t <= pattern.max_range_m)
    if dropout > 0:
        assert rng is not None
        valid &= rng.random(t.shape[0]) >= dropout
    sel = np.flatnonzero(valid)
    tr = t[sel]
    if len(sectors) == 1:
        p_w = (origins[0][:, None] + d_w[:, sel] * tr).T  # m, 3 float64
    else:
        p_w = (origin_of[ray_sector[sel]].T + d_w[:, sel] * tr).T
    if ego_box_m is not None:
        lo, hi = np.asarray(ego_box_m[:3]), np.asarray(ego_box_m[3:])
        inside = np.zeros(len(sel), bool)
        sec_sel = ray_sector[sel]
        for k, sec in enumerate(sectors):
            assert sec.rig_T_world is not None
            rows = slice(None) if len(sectors) == 1 else np.flatnonzero(sec_sel == k)
            p_r = p_w[rows] @ sec.rig_T_world[:3, :3].T + sec.rig_T_world[:3, 3]
            inside[rows] = np.all((p_r >= lo) & (p_r <= hi), axis=1)
        sel, tr, p_w = sel[~inside], tr[~inside], p_w[~inside]
    kid = ids[sel]
    p32 = p_w.astype(np.float32)
    refl = np.empty(len(sel), np.float32)
    normal = np.zeros((len(sel), 3), np.float32)
    glass = np.zeros(len(sel), bool)
    g = np.flatnonzero(kid == GROUND)
    if g.size:
        _, refl[g] = scene.ground_shade(p32[g])
        normal[g, 2] = 1.0
    o = np.flatnonzero(kid >= 0)
    if o.size:
        surf = surface(prims, kid[o], p32[o])
        rows = o[surf.order]
        refl[rows] = surf.reflectivity
        normal[rows] = surf.normal
        glass[rows] = surf.glass
    cos_inc = np.abs(np.einsum("ij,ji->i", normal, d_w[:, sel]))
    lum = refl * cos_inc / (1.0 + (tr / np.float32(intensity_falloff_m)) ** 2)
    if realism.beam_gain is not None:  # before the clip: a hot laser saturates on bright targets, as real ones do
        lum = lum * np.asarray(realism.beam_gain, np.float32)[ring[sel].astype(np.int64)]
    intensity = np.clip(lum, 0.0, 1.0)
    r_meas = tr
    if range_noise_m > 0:
        assert rng is not None
        r_meas = np.maximum(tr + rng.standard_normal(len(tr), dtype=np.float32) * np.float32(range_noise_m),
                            np.float32(pattern.min_range_m))
    pts = np.empty((len(sel), 4), np.float32)
    pts[:, :3] = (d_l[:, sel] * r_meas).T  # the LiDAR frame at each point's own instant
    pts[:, 3] = intensity * np.float32(intensity_scale)
    ring_sel = ring[sel]
    column_sel = column[sel]
    if realism.drops:
        # Drawn last, from the same generator: the survivors are bit-identical to the same cast without these.
        assert rng is not None
        keep_p = np.ones(len(sel), np.float64)
        if realism.glass_dropout > 0:
            keep_p[glass] *= 1.0 - realism.glass_dropout
        if realism.range_dropout > 0:
            keep_p *= 1.0 - realism.range_dropout * np.minimum(tr / pattern.max_range_m, 1.0) ** 2
        if realism.grazing_dropout > 0:
            inc = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
            ramp = np.clip((inc - GRAZING_ONSET_DEG) / (90.0 - GRAZING_ONSET_DEG), 0.0, 1.0)
            keep_p *= 1.0 - realism.grazing_dropout * ramp ** 2
        k = rng.random(len(sel)) < keep_p
        pts, ring_sel, column_sel, kid, tr, glass = pts[k], ring_sel[k], column_sel[k], kid[k], tr[k], glass[k]
    return LidarCast(points=pts, ring=ring_sel, column=column_sel, ids=kid, true_range=tr.astype(np.float32),
                     prims=prims, glass=glass)
