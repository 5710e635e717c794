"""Spinning LiDAR by ray casting.

One ray per (beam, column) of a :class:`calibbev.sim.config.BeamPattern`, all from the LiDAR's origin and cast at one
instant (no motion during the sweep). Rays are laid out as a ``(beams sorted by elevation, columns)`` grid so that a
primitive is only tested against the rays in its azimuth interval (exact, from its bounding-box corners) and its
elevation interval (conservative, from its bounding sphere).

Per return:

* range noise: ``r + N(0, range_noise_m)``; returns outside ``[min_range_m, max_range_m]`` are dropped;
* dropout: each return is lost with probability ``dropout``;
* self hits: returns whose hit point lies inside the ego box (rig frame) are dropped;
* intensity = ``clip(reflectivity * |cos(incidence)| / (1 + (r / falloff)²), 0, 1) * intensity_scale``, where the
  reflectivity comes from the material and its texture (lane paint and signs bright, glass and tyres dark).

Points are returned in the LiDAR frame in firing order: column by column (azimuth from -180°), and within a column by
increasing elevation (``LidarCast.ring`` gives each point's index in the pattern's elevation table).
"""

from __future__ import annotations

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


@dataclass
class LidarCast:
    points: np.ndarray  # P, 4 float32: x, y, z (LiDAR frame), intensity
    ring: np.ndarray  # P int16: beam index in the pattern's table
    column: np.ndarray  # P int16: azimuth column
    ids: np.ndarray  # P int32: primitive index into `prims`, or GROUND (-1)
    true_range: np.ndarray  # P float32: noise-free range (m)
    prims: Primitives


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


def lidar_rects(prims: Primitives, lidar_T_world: np.ndarray, pattern: BeamPattern) -> np.ndarray:
    """``(M, 5)`` int rows ``(prim, b0, b1, c0, c1)`` of the ray grid (sorted beams x columns) each primitive can hit.
    A primitive whose azimuth interval wraps through ±180° gets two rows."""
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
    # Azimuth: exact from the corners when the origin is outside the bounding circle of the footprint.
    corners = prims.subset(keep).corners() @ R.T + t  # n, 8, 3
    az_c = np.arctan2(cen[:, 1], cen[:, 0])
    rel = np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi
    full_az = dh <= rad
    k_lo = np.ceil((az_c + rel.min(axis=1) + np.pi) / res - 1e-6)
    k_hi = np.floor((az_c + rel.max(axis=1) + np.pi) / res + 1e-6)
    full_az |= (k_hi - k_lo + 1) >= nc
    k_lo = np.where(full_az, 0, k_lo).astype(np.int64)
    k_hi = np.where(full_az, nc - 1, k_hi).astype(np.int64)
    # Elevation: the bounding sphere's cone.
    full_el = dist <= rad
    with np.errstate(invalid="ignore"):
        th = np.arctan2(cen[:, 2], dh)
        half = np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0, 1))
    b0 = np.where(full_el, 0, np.searchsorted(elev, th - half - 1e-6, side="left"))
    b1 = np.where(full_el, nb, np.searchsorted(elev, th + half + 1e-6, side="right"))
    rows = []
    for i in np.flatnonzero(b1 > b0):
        lo, hi = int(k_lo[i]), int(k_hi[i])
        if hi < lo:
            continue
        lo_m, hi_m = lo % nc, hi % nc
        if lo_m <= hi_m and hi - lo < nc:
            rows.append((keep[i], b0[i], b1[i], lo_m, hi_m + 1))
        else:  # wraps through column 0
            rows.append((keep[i], b0[i], b1[i], lo_m, nc))
            rows.append((keep[i], b0[i], b1[i], 0, hi_m + 1))
    return np.array(rows, dtype=np.int64).reshape(-1, 5)


def cast_lidar(
    scene: Scene, world_T_lidar: np.ndarray, pattern: BeamPattern, *, time_s: float = 0.0,
    rng: np.random.Generator | None = None, range_noise_m: float = 0.0, dropout: float = 0.0,
    intensity_scale: float = 1.0, intensity_falloff_m: float = 60.0,
    ego_box_m: tuple[float, float, float, float, float, float] | None = None, rig_T_world: np.ndarray | None = None,
) -> LidarCast:
    """Cast one sweep.

    Args:
        world_T_lidar: ``(4, 4)`` pose of the LiDAR frame in the world.
        pattern: the beam pattern (ranges included).
        rng: needed when ``range_noise_m > 0`` or ``dropout > 0``.
        ego_box_m, rig_T_world: self-hit box ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in the rig frame and the
            transform that takes world points into it; both or neither.

    Returns:
        :class:`LidarCast` with ``points (P, 4) float32`` in the LiDAR frame (see the module docstring).
    """
    world_T_lidar = np.asarray(world_T_lidar, dtype=np.float64)
    if world_T_lidar.shape != (4, 4):
        raise BadInputError(f"world_T_lidar must be 4x4, got {world_T_lidar.shape}")
    if (range_noise_m > 0 or dropout > 0) and rng is None:
        raise BadInputError("cast_lidar: range noise or dropout needs an rng")
    if (ego_box_m is None) != (rig_T_world is None):
        raise BadInputError("cast_lidar: pass both ego_box_m and rig_T_world, or neither")
    dirs_l, _, order = _beam_grid(pattern)
    R = world_T_lidar[:3, :3]
    origin = world_T_lidar[:3, 3].copy()
    nb, nc = dirs_l.shape[1:]
    dirs = (R.astype(np.float32) @ dirs_l.reshape(3, -1)).reshape(3, nb, nc)
    t = intersect_ground(origin, dirs).astype(np.float32)
    ids = np.full((nb, nc), GROUND, np.int32)
    prims = scene.primitives_near(origin[:2], pattern.max_range_m, time_s)
    cast_rects(origin, dirs, prims, lidar_rects(prims, se3_inverse(world_T_lidar), pattern), t, ids)

    # Firing order: column-major.
    t = t.T.reshape(-1)
    ids = ids.T.reshape(-1)
    d_w = dirs.transpose(0, 2, 1).reshape(3, -1)
    d_l = dirs_l.transpose(0, 2, 1).reshape(3, -1)
    ring = np.tile(order.astype(np.int16), nc)
    column = np.repeat(np.arange(nc, dtype=np.int16), nb)
    valid = (t >= pattern.min_range_m) & (t <= pattern.max_range_m)
    if dropout > 0:
        assert rng is not None
        valid &= rng.random(t.shape[0]) >= dropout
    sel = np.flatnonzero(valid)
    tr = t[sel]
    p_w = (origin[:, None] + d_w[:, sel] * tr).T  # m, 3 float64
    if ego_box_m is not None and rig_T_world is not None:
        p_r = p_w @ rig_T_world[:3, :3].T + rig_T_world[:3, 3]
        lo, hi = np.asarray(ego_box_m[:3]), np.asarray(ego_box_m[3:])
        inside = np.all((p_r >= lo) & (p_r <= hi), axis=1)
        sel, tr, p_w = sel[~inside], tr[~inside], p_w[~inside]
    kid = ids[sel]
    p32 = p_w.astype(np.float32)
    refl = np.empty(len(sel), np.float32)
    normal = np.zeros((len(sel), 3), np.float32)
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
    cos_inc = np.abs(np.einsum("ij,ji->i", normal, d_w[:, sel]))
    intensity = np.clip(refl * cos_inc / (1.0 + (tr / np.float32(intensity_falloff_m)) ** 2), 0.0, 1.0)
    r_meas = tr
    if range_noise_m > 0:
        assert rng is not None
        r_meas = np.maximum(tr + rng.standard_normal(len(tr), dtype=np.float32) * np.float32(range_noise_m),
                            np.float32(pattern.min_range_m))
    pts = np.empty((len(sel), 4), np.float32)
    pts[:, :3] = (d_l[:, sel] * r_meas).T
    pts[:, 3] = intensity * np.float32(intensity_scale)
    return LidarCast(points=pts, ring=ring[sel], column=column[sel], ids=kid, true_range=tr.astype(np.float32),
                     prims=prims)
