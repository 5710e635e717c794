"""Procedural materials: albedo and LiDAR reflectivity as functions of the hit point and the primitive.

Every texture is a pure function of the hit position (world and primitive-local), the primitive's parameters and an
integer hash, so the camera and the LiDAR see the same surface (a lane marking is bright in both, a window is dark in
both) and re-rendering is bit-identical. Noise is hash-based value noise (no random state).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from calibbev.sim.primitives import Primitives


class Material(IntEnum):
    PLAIN = 1  # colour with mild noise (walls, bins, fences, clothing)
    FACADE = 2  # building: windows grid on vertical faces, roof on top. param = (spacing, floor_h, win_w, win_h)
    CAR_BODY = 3  # painted metal, specular
    CAR_GLASS = 4  # cabin: glass with pillars/roof in color2
    PAVEMENT = 5  # sidewalk slab: tiles on top (param[0] = tile size), kerb colour (color2) on the sides
    FOLIAGE = 6  # tree crowns, hedges
    BARK = 7  # tree trunks
    SIGN = 8  # sign plate: face in local +z. param[0] = style (0 no-entry, 1 blue ring, 2 diamond, 3 panel)
    METAL = 9  # poles, arms
    LAMP = 10  # emissive (lamp heads, car lights): not shaded
    TYRE = 11  # wheels: dark rubber, grey hub on the caps


# ----------------------------------------------------------------------------------------------------------------------
# Hash and value noise
# ----------------------------------------------------------------------------------------------------------------------

_M1, _M2, _M3, _M4 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F), np.uint32(0x5BD1E995)


def hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray | int = 0, seed: int = 0) -> np.ndarray:
    """Integer lattice coordinates (any int arrays, broadcast) -> float32 in [0, 1), a fixed pseudo-random function."""
    with np.errstate(over="ignore"):
        h = (_u32(ix) * _M1) ^ (_u32(iy) * _M2) ^ (_u32(iz) * _M3) ^ np.uint32(seed & 0xFFFFFFFF)
        h ^= h >> np.uint32(13)
        h *= _M4
        h ^= h >> np.uint32(15)
        h *= _M1
        h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _u32(a: np.ndarray | int) -> np.ndarray:
    """Two's-complement wrap of integers (or integral floats) to uint32."""
    a = np.asarray(a)
    if a.dtype != np.int64:
        a = a.astype(np.int64)
    return a.astype(np.uint32)


def _smooth(f: np.ndarray) -> np.ndarray:
    return f * f * (3.0 - 2.0 * f)


def value_noise2(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 2D value noise in [0, 1) with unit lattice spacing. ``x, y (n,)``."""
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    ux, uy = _smooth((x - fx).astype(np.float32)), _smooth((y - fy).astype(np.float32))
    a = hash01(ix, iy, 0, seed)
    b = hash01(ix + 1, iy, 0, seed)
    c = hash01(ix, iy + 1, 0, seed)
    d = hash01(ix + 1, iy + 1, 0, seed)
    return a + (b - a) * ux + (c - a) * uy + (a - b - c + d) * ux * uy


def value_noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 3D value noise in [0, 1) with unit lattice spacing."""
    fx, fy, fz = np.floor(x), np.floor(y), np.floor(z)
    ix, iy, iz = fx.astype(np.int64), fy.astype(np.int64), fz.astype(np.int64)
    ux, uy, uz = (_smooth((v - f).astype(np.float32)) for v, f in ((x, fx), (y, fy), (z, fz)))
    out = 0.0
    for dz in (0, 1):
        wz = uz if dz else 1 - uz
        for dy in (0, 1):
            wy = uy if dy else 1 - uy
            a = hash01(ix, iy + dy, iz + dz, seed)
            b = hash01(ix + 1, iy + dy, iz + dz, seed)
            out = out + (a + (b - a) * ux) * wy * wz
    return out


def fbm2(x: np.ndarray, y: np.ndarray, octaves: int = 2, seed: int = 0) -> np.ndarray:
    """Fractal sum of value noise, normalised to [0, 1)."""
    total, amp, norm = 0.0, 1.0, 0.0
    for o in range(octaves):
        f = float(1 << o)
        total = total + amp * value_noise2(x * f, y * f, seed + 101 * o)
        norm += amp
        amp *= 0.5
    return total / norm


# ----------------------------------------------------------------------------------------------------------------------
# Lighting
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lighting:
    """Sun + hemispheric ambient + sky model of one scene. Colours are linear RGB in 0..1."""

    sun_dir: tuple[float, float, float]  # unit vector towards the sun, world frame
    sun_color: tuple[float, float, float]  # sun radiance colour times intensity
    ambient: tuple[float, float, float]  # ambient (sky) light colour
    sky_zenith: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    fog_m: float  # distance at which 63 % of a surface's colour is replaced by the horizon colour
    clouds: float  # 0 = clear sky, 1 = overcast

    def sky(self, d: np.ndarray, seed: int = 0) -> np.ndarray:
        """Sky colour ``(n, 3)`` for world ray directions ``d (n, 3)`` (any length)."""
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        up = np.clip(dn[:, 2], 0.0, 1.0)
        w = np.sqrt(up)[:, None]
        col = np.asarray(self.sky_horizon, np.float32) * (1 - w) + np.asarray(self.sky_zenith, np.float32) * w
        if self.clouds > 0:
            # Clouds on a plane 1 km up, seen through the ray; fade out towards the horizon.
            h = 1.0 / np.maximum(dn[:, 2], 0.02)
            cx, cy = dn[:, 0] * h * 1.5, dn[:, 1] * h * 1.5
            n = fbm2(cx, cy, 3, seed + 7)
            cover = np.clip((n - (0.62 - 0.35 * self.clouds)) * 4.0, 0.0, 1.0) * np.clip(up * 6.0, 0.0, 1.0)
            cloud_col = np.float32(0.75 + 0.2 * (1 - self.clouds))
            col = col * (1 - cover[:, None]) + cloud_col * cover[:, None]
        sun = np.asarray(self.sun_dir, np.float32)
        glow = np.maximum(dn @ sun, 0.0) ** 64 * 0.6 * (1 - self.clouds)
        return col + glow[:, None] * np.asarray(self.sun_color, np.float32)


# ----------------------------------------------------------------------------------------------------------------------
# Materials
# ----------------------------------------------------------------------------------------------------------------------


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def shade_materials(
    prims: Primitives, ids: np.ndarray, p_world: np.ndarray, p_local: np.ndarray, n_local: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Albedo and reflectivity at hits on primitives.

    Args:
        ids: ``(n,)`` primitive index of each hit. Hits grouped by material (as :func:`surface` arranges them) are
            shaded without copying; any order is accepted.
        p_world, p_local, n_local: ``(n, 3)`` hit point in world / local frame and local outward normal.

    Returns:
        ``albedo (n, 3)`` float32, ``reflectivity (n,)`` float32 (LiDAR, 0..1), ``emissive (n,)`` bool and
        ``glass (n,)`` bool (windows of facades, the glass of car cabins: what ``SimConfig.glass_dropout`` acts on).
    """
    n = len(ids)
    albedo = np.empty((n, 3), np.float32)
    refl = prims.reflectivity[ids].astype(np.float32)
    emissive = np.zeros(n, bool)
    glass = np.zeros(n, bool)
    mats = prims.material[ids]
    cuts = np.flatnonzero(mats[1:] != mats[:-1]) + 1
    firsts = mats[np.r_[0, cuts]].tolist() if n else []
    if len(set(firsts)) == len(firsts):  # each material in one run: slices, no copies
        groups: list = [slice(a, b) for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), n], strict=True)]
    else:
        groups = [np.flatnonzero(mats == m) for m in sorted(set(firsts))]
    for sel in groups:
        k = ids[sel]
        mat = int(mats[sel][0])
        col, col2, par, size = prims.color[k], prims.color2[k], prims.param[k], prims.f32()[2][k]
        fn = _SHADERS.get(Material(mat), _plain)
        a, r, *g = fn(col, col2, par, size, p_world[sel], p_local[sel], n_local[sel], k)
        albedo[sel] = a
        if g:  # the shaders of materials with glass in them return its mask third
            glass[sel] = g[0]
        refl[sel] *= r
        if mat == Material.LAMP:
            emissive[sel] = True
    return albedo, refl, emissive, glass


@dataclass
class Surface:
    """Shading inputs at hits on primitives, in the order given by ``order`` (hits grouped by material)."""

    order: np.ndarray  # n: position of each row in the caller's arrays
    albedo: np.ndarray  # n, 3 float32
    reflectivity: np.ndarray  # n float32
    emissive: np.ndarray  # n bool
    normal: np.ndarray  # n, 3 float32, world frame
    material: np.ndarray  # n int16
    glass: np.ndarray  # n bool: the hit is on glass (a window, a car's glass)


def surface(prims: Primitives, ids: np.ndarray, p_world: np.ndarray, grouped: bool = False) -> Surface:
    """Normals, albedo and reflectivity at world hit points ``p_world (n, 3)`` on primitives ``ids (n,)``.

    ``grouped=True`` promises that the hits are already sorted by material (``order`` is then the identity and no
    copies are made)."""
    from calibbev.sim.primitives import local_hits, local_normals, to_world_normals

    mats = prims.material[ids]
    if grouped:
        order = np.arange(len(ids))
        k, p = ids, p_world.astype(np.float32, copy=False)
    else:
        order = np.argsort(mats, kind="stable")
        k = ids[order]
        p = p_world[order].astype(np.float32, copy=False)
    rot = prims.f32()[1][k]
    pl = local_hits(prims, k, p, rot)
    nl = local_normals(prims, k, pl)
    albedo, refl, em, glass = shade_materials(prims, k, p, pl, nl)
    return Surface(order=order, albedo=albedo, reflectivity=refl, emissive=em,
                   normal=to_world_normals(prims, k, nl, rot), material=mats if grouped else mats[order], glass=glass)


def _plain(col, col2, par, size, pw, pl, nl, k):
    v = 0.9 + 0.2 * value_noise2(pw[:, 0] * 3 + pw[:, 2] * 2, pw[:, 1] * 3 - pw[:, 2] * 2, 11)
    return col * v[:, None], np.ones(len(col), np.float32)


def _facade(col, col2, par, size, pw, pl, nl, k):
    spacing, floor_h, win_w, win_h = par[:, 0], par[:, 1], par[:, 2], par[:, 3]
    along_x = np.abs(nl[:, 1]) > 0.5  # faces whose normal is local ±y run along local x
    a = np.where(along_x, pl[:, 0] + size[:, 0], pl[:, 1] + size[:, 1])  # metres from the face's left corner
    fw = np.where(along_x, 2 * size[:, 0], 2 * size[:, 1])
    b = pl[:, 2] + size[:, 2]  # height above the building's base
    ncol = np.maximum(np.floor((fw - 1.0) / spacing), 1.0)
    margin = (fw - ncol * spacing) * 0.5
    ua = (a - margin) / spacing
    fu = _frac(ua)
    floor_idx = np.floor(b / floor_h)
    fv = _frac(b / floor_h)
    in_cols = (ua >= 0) & (ua < ncol)
    below_roof = b < 2 * size[:, 2] - 0.6
    ground_floor = floor_idx == 0
    upper_win = (np.abs(fu - 0.5) < win_w * 0.5) & (fv > 0.32) & (fv < 0.32 + win_h) & ~ground_floor
    shop_win = (np.abs(fu - 0.5) < 0.42) & (fv > 0.12) & (fv < 0.78) & ground_floor
    window = in_cols & below_roof & (upper_win | shop_win)
    sill = in_cols & below_roof & ~ground_floor & (np.abs(fu - 0.5) < win_w * 0.5 + 0.05) & (fv > 0.27) & (fv <= 0.32)
    wall_noise = 0.9 + 0.2 * value_noise2(a * 1.3, b * 1.3 + k * 7.0, 23)
    brick = 0.96 + 0.08 * hash01(np.floor(a / 0.25 + 0.5 * (np.floor(b / 0.08) % 2)), np.floor(b / 0.08), k, 5)
    out = col * (wall_noise * brick)[:, None]
    band = fv < 0.035
    out[band & ~ground_floor] *= 0.78
    out[sill] = np.minimum(col[sill] * 1.35 + 0.08, 1.0)
    lit = hash01(np.floor(ua), floor_idx, k, 9)
    glass = col2 * (0.55 + 0.6 * lit)[:, None] + 0.12 * (fv - 0.3)[:, None]
    out = np.where(window[:, None], glass, out)
    roof = nl[:, 2] > 0.5
    out[roof] = (0.28 + 0.08 * value_noise2(pw[roof, 0], pw[roof, 1], 3))[:, None] * np.array([1.0, 0.97, 0.93])
    refl = np.where(window, 0.25, 1.0).astype(np.float32)
    return out, refl, window


def _car_body(col, col2, par, size, pw, pl, nl, k):
    v = 0.95 + 0.05 * value_noise2(pw[:, 0] * 4, pw[:, 1] * 4 + pw[:, 2] * 4, 31)
    return col * v[:, None], np.ones(len(col), np.float32)


def _car_glass(col, col2, par, size, pw, pl, nl, k):
    along_x = np.abs(nl[:, 1]) > 0.5
    a = np.where(along_x, np.abs(pl[:, 0]) - size[:, 0], np.abs(pl[:, 1]) - size[:, 1])  # <= 0, 0 at the corners
    pillar = a > -0.12
    belt = pl[:, 2] < -size[:, 2] + 0.08
    roof = nl[:, 2] > 0.5
    body = pillar | belt | roof
    glass = col * (0.8 + 0.4 * np.clip(pl[:, 2] / np.maximum(size[:, 2], 1e-3), -1, 1))[:, None]
    out = np.where(body[:, None], col2, glass)
    return out, np.where(body, 1.0, 0.3).astype(np.float32), ~body


def _pavement(col, col2, par, size, pw, pl, nl, k):
    top = nl[:, 2] > 0.5
    ts = np.maximum(par[:, 0], 0.1)
    gx, gy = pl[:, 0] / ts, pl[:, 1] / ts
    grout = (_frac(gx) < 0.05) | (_frac(gy) < 0.05)
    tile = 0.92 + 0.16 * hash01(np.floor(gx), np.floor(gy), k, 13)
    stain = 0.85 + 0.3 * value_noise2(pw[:, 0] * 0.7, pw[:, 1] * 0.7, 17)
    v = np.where(grout, 0.7, tile) * stain
    kerb = col2 * (0.9 + 0.2 * value_noise2(pw[:, 0] * 2, pw[:, 2] * 8, 19))[:, None]
    out = np.where(top[:, None], col * v[:, None], kerb)
    return out, np.ones(len(col), np.float32)


def _foliage(col, col2, par, size, pw, pl, nl, k):
    n1 = value_noise3(pw[:, 0] * 2.5, pw[:, 1] * 2.5, pw[:, 2] * 2.5, 41)
    n2 = value_noise3(pw[:, 0] * 7.0, pw[:, 1] * 7.0, pw[:, 2] * 7.0, 43)
    v = 0.55 + 0.5 * n1 + 0.35 * n2
    mix = np.clip(value_noise3(pw[:, 0] * 0.8, pw[:, 1] * 0.8, pw[:, 2] * 0.8, 47) * 1.4 - 0.3, 0, 1)[:, None]
    out = (col * (1 - mix) + col2 * mix) * v[:, None]
    return out, (0.7 + 0.5 * n2).astype(np.float32)


def _bark(col, col2, par, size, pw, pl, nl, k):
    ang = np.arctan2(pl[:, 1], pl[:, 0])
    v = 0.7 + 0.5 * value_noise2(ang * 3.0, pw[:, 2] * 1.5 + k, 53)
    return col * v[:, None], np.ones(len(col), np.float32)


def _sign(col, col2, par, size, pw, pl, nl, k):
    style = par[:, 0].astype(np.int64)
    front = nl[:, 2] > 0.5
    r = np.hypot(pl[:, 0], pl[:, 1]) / np.maximum(size[:, 0], 1e-3)
    ax, ay = np.abs(pl[:, 0]) / size[:, 0], np.abs(pl[:, 1]) / size[:, 1]
    white = np.array([0.92, 0.92, 0.92], np.float32)
    out = col.copy()
    # 0: red disc with a white bar; 1: blue disc with a white ring; 2: yellow diamond with a black border;
    # 3: coloured panel with a white border and "text" blocks.
    s0 = (style == 0) & (ay < 0.18) & (ax < 0.65)
    s1 = (style == 1) & (r > 0.5) & (r < 0.68)
    s2 = (style == 2) & (np.maximum(ax, ay) > 0.84)
    txt = (hash01(np.floor(pl[:, 0] / 0.06), np.floor(pl[:, 1] / 0.09), k, 61) > 0.55) & (_frac(pl[:, 1] / 0.18) > 0.45)
    s3 = (style == 3) & ((np.maximum(ax, ay) > 0.9) | ((np.maximum(ax, ay) < 0.8) & txt))
    out[s0 | s1 | s3] = white
    out[s2] = 0.05
    back = ~front
    out[back] = col2[back]
    refl = np.where(front, 1.0, 0.35).astype(np.float32)
    return out, refl


def _metal(col, col2, par, size, pw, pl, nl, k):
    v = 0.85 + 0.2 * value_noise2(pw[:, 2] * 3.0, (pw[:, 0] + pw[:, 1]) * 3.0, 67)
    return col * v[:, None], np.ones(len(col), np.float32)


def _lamp(col, col2, par, size, pw, pl, nl, k):
    return col, np.ones(len(col), np.float32)


def _tyre(col, col2, par, size, pw, pl, nl, k):
    cap = np.abs(nl[:, 2]) > 0.5
    hub = cap & (np.hypot(pl[:, 0], pl[:, 1]) < 0.55 * size[:, 0])
    out = np.where(hub[:, None], col2, col)
    return out, np.ones(len(col), np.float32)


_SHADERS = {
    Material.PLAIN: _plain, Material.FACADE: _facade, Material.CAR_BODY: _car_body, Material.CAR_GLASS: _car_glass,
    Material.PAVEMENT: _pavement, Material.FOLIAGE: _foliage, Material.BARK: _bark, Material.SIGN: _sign,
    Material.METAL: _metal, Material.LAMP: _lamp, Material.TYRE: _tyre,
}

#: Materials that get a specular highlight from the sun (strength, exponent).
SPECULAR = {Material.CAR_BODY: (0.35, 40.0), Material.CAR_GLASS: (0.5, 80.0), Material.SIGN: (0.15, 20.0)}
