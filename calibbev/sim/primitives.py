"""Analytic scene primitives and vectorised ray casting against them.

A scene is a structure of arrays (:class:`Primitives`): every primitive has a centre ``c``, an orientation
``world_R_local`` and three size parameters, interpreted per kind in the primitive's local frame:

=========  ===========================================================================================
kind       local shape
=========  ===========================================================================================
BOX        ``|x| <= sx, |y| <= sy, |z| <= sz`` (half extents)
CYLINDER   ``x² + y² <= sx², |z| <= sz`` (radius in ``sx``; ``sy == sx``; axis = local z; capped)
ELLIPSOID  ``(x/sx)² + (y/sy)² + (z/sz)² <= 1`` (semi-axes)
=========  ===========================================================================================

The ground is the plane ``z = 0`` of the world frame and is intersected analytically by the renderers.

Ray casting works on a 2D grid of rays that share one origin (a camera centre or a LiDAR centre): directions are
stored as ``(3, H, W)`` float32 arrays, and each primitive is only tested against the rays inside a rectangle of that
grid (``cast_rects``), which the camera and LiDAR modules compute conservatively from the primitive's bounding box.
The ray parameter ``t`` is in units of the direction vectors: the camera passes directions with ``z_cam = 1`` so that
``t`` is the z-depth, the LiDAR passes unit directions so that ``t`` is the range.

All kernels are hand-written slab / quadratic tests because no maintained library casts rays against a few hundred
analytic primitives on a shared-origin grid faster than plain numpy (embree-style BVH libraries work on triangle
meshes and would need tessellated cylinders and ellipsoids).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from calibbev.errors import BadInputError, ShapeError

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
KIND_NAMES = {BOX: "box", CYLINDER: "cylinder", ELLIPSOID: "ellipsoid"}
#: Hits closer than this (in ray-parameter units) are ignored, so a ray never hits the surface it starts on.
T_EPS = 1e-4

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)  # 8, 3
#: The 12 edges of a box as pairs of corner indices into ``_SIGNS``.
BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if np.abs(_SIGNS[i] - _SIGNS[j]).sum() == 2])


@dataclass
class Primitives:
    """N primitives as a structure of arrays (all arrays have N rows). Colours are linear albedo in 0..1."""

    kind: np.ndarray  # N int8: BOX / CYLINDER / ELLIPSOID
    center: np.ndarray  # N, 3 float64, world
    rot: np.ndarray  # N, 3, 3 float64, world_R_local
    size: np.ndarray  # N, 3 float64, see module docstring
    material: np.ndarray  # N int16, a calibbev.sim.textures.Material
    color: np.ndarray  # N, 3 float32, primary albedo
    color2: np.ndarray  # N, 3 float32, secondary albedo (windows, kerb, pillars...)
    param: np.ndarray  # N, 4 float32, material-specific texture parameters
    reflectivity: np.ndarray  # N float32, LiDAR reflectivity in 0..1 (before texture modulation)
    max_dist: np.ndarray  # N float32, level of detail: not drawn beyond this distance from the sensor (m)

    def __post_init__(self) -> None:
        self._f32: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        n = len(self.kind)
        want = {"center": (n, 3), "rot": (n, 3, 3), "size": (n, 3), "material": (n,), "color": (n, 3),
                "color2": (n, 3), "param": (n, 4), "reflectivity": (n,), "max_dist": (n,)}
        for name, shape in want.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ShapeError(f"Primitives.{name} must have shape {shape}, got {got}")

    def __len__(self) -> int:
        return len(self.kind)

    def f32(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached float32 copies ``(center (N, 3), rot (N, 3, 3), size (N, 3))`` for per-hit gathers. The arrays of a
        Primitives object are treated as immutable once it is built."""
        if self._f32 is None:
            self._f32 = (self.center.astype(np.float32), self.rot.astype(np.float32), self.size.astype(np.float32))
        return self._f32

    @classmethod
    def empty(cls) -> Primitives:
        return cls(
            kind=np.zeros(0, np.int8), center=np.zeros((0, 3)), rot=np.zeros((0, 3, 3)), size=np.zeros((0, 3)),
            material=np.zeros(0, np.int16), color=np.zeros((0, 3), np.float32), color2=np.zeros((0, 3), np.float32),
            param=np.zeros((0, 4), np.float32), reflectivity=np.zeros(0, np.float32),
            max_dist=np.zeros(0, np.float32),
        )

    @classmethod
    def concat(cls, parts: list[Primitives]) -> Primitives:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def subset(self, idx: np.ndarray) -> Primitives:
        return Primitives(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def transformed(self, world_T_local: np.ndarray) -> Primitives:
        """The same primitives moved by a rigid transform (4x4): used to place a car template in the world."""
        R, t = world_T_local[:3, :3], world_T_local[:3, 3]
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["center"] = self.center @ R.T + t
        out["rot"] = R @ self.rot
        return Primitives(**out)

    def bounding_radius(self) -> np.ndarray:
        """``(N,)`` radius of a sphere about ``center`` that contains each primitive."""
        s = self.size
        r = np.linalg.norm(s, axis=1)
        cyl = self.kind == CYLINDER
        r[cyl] = np.hypot(s[cyl, 0], s[cyl, 2])
        ell = self.kind == ELLIPSOID
        r[ell] = s[ell].max(axis=1)
        return r

    def corners(self) -> np.ndarray:
        """``(N, 8, 3)`` world corners of each primitive's oriented bounding box (exact for boxes)."""
        local = _SIGNS[None] * self.size[:, None, :]  # N, 8, 3
        return np.einsum("nij,nkj->nki", self.rot, local) + self.center[:, None, :]


class PrimitiveBuilder:
    """Accumulates primitives one by one (scene generation is not the hot path) and freezes them into arrays."""

    def __init__(self) -> None:
        self._rows: list[tuple] = []

    def add(
        self, kind: int, center: tuple[float, float, float] | np.ndarray, size: tuple[float, float, float],
        material: int, color: tuple[float, float, float] | np.ndarray, *, yaw: float = 0.0,
        rot: np.ndarray | None = None, color2: tuple[float, float, float] | np.ndarray | None = None,
        param: tuple[float, ...] = (), reflectivity: float = 0.3, max_dist: float = 1e9,
    ) -> None:
        R = rot_z(yaw) if rot is None else np.asarray(rot, dtype=np.float64)
        if min(size) <= 0:
            raise BadInputError(f"primitive size must be positive, got {size}")
        p = np.zeros(4, np.float32)
        p[: len(param)] = param
        c2 = color if color2 is None else color2
        self._rows.append((kind, np.asarray(center, np.float64), R, np.asarray(size, np.float64), material,
                           np.asarray(color, np.float32), np.asarray(c2, np.float32), p, reflectivity, max_dist))

    def build(self) -> Primitives:
        if not self._rows:
            return Primitives.empty()
        cols = list(zip(*self._rows, strict=True))
        return Primitives(
            kind=np.array(cols[0], np.int8), center=np.stack(cols[1]), rot=np.stack(cols[2]), size=np.stack(cols[3]),
            material=np.array(cols[4], np.int16), color=np.clip(np.stack(cols[5]), 0, 1),
            color2=np.clip(np.stack(cols[6]), 0, 1), param=np.stack(cols[7]),
            reflectivity=np.array(cols[8], np.float32), max_dist=np.array(cols[9], np.float32),
        )


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# ----------------------------------------------------------------------------------------------------------------------
# Kernels in the primitive's local frame. o: (3, ...) or (3,) origins, d: (3, ...) directions (broadcast together).
# Return t (...) float with +inf where the ray misses. A ray that starts inside returns its exit distance.
# ----------------------------------------------------------------------------------------------------------------------


def _entry_exit(t_in: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    hit = (t_in <= t_out) & (t_out > T_EPS)
    t = np.where(t_in > T_EPS, t_in, t_out)
    return np.where(hit, t, np.inf)


def intersect_box_local(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Slab test against the axis-aligned box ``|p_i| <= half_i``. ``o (3, ...)``, ``d (3, ...)``, ``half (3,)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_in = t_out = None
        for i in range(3):
            inv = 1.0 / d[i]
            a = (-half[i] - o[i]) * inv
            b = (half[i] - o[i]) * inv
            lo, hi = np.fmin(a, b), np.fmax(a, b)
            t_in = lo if t_in is None else np.fmax(t_in, lo)
            t_out = hi if t_out is None else np.fmin(t_out, hi)
        return _entry_exit(t_in, t_out)


def intersect_cylinder_local(o: np.ndarray, d: np.ndarray, radius: float, half_h: float) -> np.ndarray:
    """Capped cylinder ``x² + y² <= radius², |z| <= half_h``. ``o (3, ...)``, ``d (3, ...)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = d[0] * d[0] + d[1] * d[1]
        b = o[0] * d[0] + o[1] * d[1]
        c = o[0] * o[0] + o[1] * o[1] - radius * radius
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        inv_a = 1.0 / a
        t_in = np.where(disc >= 0, (-b - sq) * inv_a, np.inf)
        t_out = np.where(disc >= 0, (-b + sq) * inv_a, -np.inf)
        inv = 1.0 / d[2]
        za = (-half_h - o[2]) * inv
        zb = (half_h - o[2]) * inv
        t_in = np.fmax(t_in, np.fmin(za, zb))
        t_out = np.fmin(t_out, np.fmax(za, zb))
        return _entry_exit(t_in, t_out)


def intersect_ellipsoid_local(o: np.ndarray, d: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Ellipsoid with semi-axes ``radii (3,)`` centred at the local origin."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r = 1.0 / np.asarray(radii)
        os_ = [o[i] * inv_r[i] for i in range(3)]
        ds_ = [d[i] * inv_r[i] for i in range(3)]
        a = ds_[0] * ds_[0] + ds_[1] * ds_[1] + ds_[2] * ds_[2]
        b = os_[0] * ds_[0] + os_[1] * ds_[1] + os_[2] * ds_[2]
        c = os_[0] * os_[0] + os_[1] * os_[1] + os_[2] * os_[2] - 1.0
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t_in = np.where(disc >= 0, (-b - sq) / a, np.inf)
        t_out = np.where(disc >= 0, (-b + sq) / a, -np.inf)
        return _entry_exit(t_in, t_out)


def intersect_ground(origin: np.ndarray, d: np.ndarray, z: float = 0.0) -> np.ndarray:
    """Plane ``z = z`` (world). ``origin (3,)`` or ``(3, ...)``, ``d (3, ...)`` -> ``t (...)``, inf for misses."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / d[2]
    return np.where((t > T_EPS) & np.isfinite(t), t, np.inf)


def _to_local(R: np.ndarray, c: np.ndarray, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ray(s) -> the primitive frame: ``o_l = Rᵀ (o - c)``, ``d_l = Rᵀ d``. ``origin (3,)`` or ``(3, ...)``."""
    Rt = R.T.astype(d.dtype)
    if origin.ndim == 1:
        o_l = (R.T @ (origin - c)).astype(d.dtype)
    else:
        o_l = np.tensordot(Rt, (origin - c.reshape(3, *([1] * (origin.ndim - 1)))).astype(d.dtype), axes=1)
    d_l = np.tensordot(Rt, d, axes=1)
    return o_l, d_l


def intersect_local(kind: int, o_l: np.ndarray, d_l: np.ndarray, size: np.ndarray) -> np.ndarray:
    if kind == BOX:
        return intersect_box_local(o_l, d_l, size)
    if kind == CYLINDER:
        return intersect_cylinder_local(o_l, d_l, float(size[0]), float(size[2]))
    if kind == ELLIPSOID:
        return intersect_ellipsoid_local(o_l, d_l, size)
    raise BadInputError(f"unknown primitive kind {kind}")


def intersect(prims: Primitives, i: int, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit of rays ``origin + t d`` with primitive ``i`` (inf where they miss).

    Args:
        origin: ``(3,)`` shared origin or ``(3, ...)`` one per ray, world frame.
        d: ``(3, ...)`` directions (any length; ``t`` is in their units), world frame.
    """
    origin = np.asarray(origin, dtype=np.float64)
    d = np.asarray(d)
    if d.shape[0] != 3 or origin.shape[0] != 3:
        raise ShapeError(f"origin and d must have 3 rows (x, y, z), got {origin.shape} and {d.shape}")
    o_l, d_l = _to_local(prims.rot[i], prims.center[i], origin, d)
    return intersect_local(int(prims.kind[i]), o_l, d_l, prims.size[i].astype(d.dtype))


def cast_rects(
    origin: np.ndarray, dirs: np.ndarray, prims: Primitives, rects: np.ndarray, t: np.ndarray, ids: np.ndarray
) -> None:
    """Cast a grid of rays with one shared origin against primitives, each restricted to a rectangle of the grid.

    Updates ``t`` and ``ids`` in place wherever a primitive is hit closer than what they hold (a z-buffer).

    Args:
        origin: ``(3,)`` float64 world ray origin.
        dirs: ``(3, H, W)`` float32 world directions.
        prims: the candidate primitives.
        rects: ``(M, 5)`` int rows ``(prim index, r0, r1, c0, c1)``, half-open ranges of grid rows and columns.
        t: ``(H, W)`` float32 current nearest ray parameter (inf where nothing was hit).
        ids: ``(H, W)`` int32 index of the nearest primitive (negative codes for ground / sky are kept as given).
    """
    if dirs.ndim != 3 or dirs.shape[0] != 3 or t.shape != dirs.shape[1:] or ids.shape != t.shape:
        raise ShapeError(f"dirs must be (3, H, W) with t and ids (H, W); got {dirs.shape}, {t.shape}, {ids.shape}")
    origin = np.asarray(origin, dtype=np.float64)
    rel = origin[None, :] - prims.center  # N, 3 (float64, so far-away scenes keep their precision)
    o_local = np.einsum("nji,nj->ni", prims.rot, rel).astype(np.float32)  # N, 3 = Rᵀ (o - c)
    rot_t = np.ascontiguousarray(prims.rot.transpose(0, 2, 1)).astype(np.float32)  # N, 3, 3 = Rᵀ
    size32 = prims.size.astype(np.float32)
    kinds = prims.kind
    for k, r0, r1, c0, c1 in rects.tolist():
        d = dirs[:, r0:r1, c0:c1]
        Rt = rot_t[k]
        d_l = (Rt @ d.reshape(3, -1)).reshape(3, r1 - r0, c1 - c0)
        kind = kinds[k]
        if kind == BOX:
            tk = intersect_box_local(o_local[k], d_l, size32[k])
        elif kind == CYLINDER:
            tk = intersect_cylinder_local(o_local[k], d_l, size32[k, 0], size32[k, 2])
        else:
            tk = intersect_ellipsoid_local(o_local[k], d_l, size32[k])
        tsub = t[r0:r1, c0:c1]
        closer = tk < tsub
        np.copyto(tsub, tk, where=closer)
        np.copyto(ids[r0:r1, c0:c1], k, where=closer)


def local_hits(prims: Primitives, ids: np.ndarray, p_world: np.ndarray,
               rot: np.ndarray | None = None) -> np.ndarray:
    """``(n, 3)`` float32 hit points in the local frame of the primitive each hit belongs to.

    ``ids (n,)``, ``p_world (n, 3)``; ``rot (n, 3, 3)``: the already gathered rotations, if the caller has them.
    """
    c32, r32, _ = prims.f32()
    rel = p_world.astype(np.float32, copy=False) - c32[ids]
    R = r32[ids] if rot is None else rot  # n, 3, 3
    # p_local_j = sum_i R_ij rel_i, written out: einsum over tiny axes is slower than three fused lines.
    return np.stack([R[:, 0, j] * rel[:, 0] + R[:, 1, j] * rel[:, 1] + R[:, 2, j] * rel[:, 2] for j in range(3)],
                    axis=1)


def local_normals(prims: Primitives, ids: np.ndarray, p_local: np.ndarray) -> np.ndarray:
    """Outward unit normals ``(n, 3)`` in the local frame at local hit points ``(n, 3)``."""
    size = prims.f32()[2][ids]
    kind = prims.kind[ids]
    n = np.zeros_like(p_local)
    # Boxes: the face whose plane the point is nearest to (relative to the half extent).
    q = np.abs(p_local) / size
    axis = np.argmax(q, axis=1)
    rows = np.arange(len(ids))
    n[rows, axis] = np.sign(p_local[rows, axis])
    cyl = np.flatnonzero(kind == CYLINDER)
    if cyl.size:
        pc = p_local[cyl]
        rad = np.hypot(pc[:, 0], pc[:, 1])
        side = rad / size[cyl, 0] >= np.abs(pc[:, 2]) / size[cyl, 2]
        nc = np.zeros_like(pc)
        safe = np.maximum(rad, 1e-9)
        nc[:, 0] = np.where(side, pc[:, 0] / safe, 0)
        nc[:, 1] = np.where(side, pc[:, 1] / safe, 0)
        nc[:, 2] = np.where(side, 0, np.sign(pc[:, 2]))
        n[cyl] = nc
    ell = np.flatnonzero(kind == ELLIPSOID)
    if ell.size:
        g = p_local[ell] / size[ell] ** 2
        n[ell] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return n


def to_world_normals(prims: Primitives, ids: np.ndarray, n_local: np.ndarray,
                     rot: np.ndarray | None = None) -> np.ndarray:
    """World normals ``(n, 3)`` float32 from local ones; ``rot (n, 3, 3)`` optionally pre-gathered."""
    R = prims.f32()[1][ids] if rot is None else rot
    return np.stack([R[:, i, 0] * n_local[:, 0] + R[:, i, 1] * n_local[:, 1] + R[:, i, 2] * n_local[:, 2]
                     for i in range(3)], axis=1)
