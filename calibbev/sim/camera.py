"""Pinhole camera renderer by ray casting.

Pixel convention (the data layer's preprocessing relies on it): the image array element ``image[r, c]`` is the pixel
whose **centre** has pixel coordinates ``(u, v) = (c, r)``, and its ray is ``K⁻¹ [u, v, 1]ᵀ`` in the optical frame
(x right, y down, z forward). This is exactly the inverse of :func:`calibbev.geometry.project_points`: a 3D point that
projects to ``uv`` is seen by the pixel at ``(round(v), round(u))``, and a point on the ray of pixel ``(r, c)``
projects to exactly ``(c, r)``. (OpenCV uses the same convention.)

The depth map holds the z-depth along the optical axis (not the range along the ray), float32, ``inf`` for sky.

Rendering is a z-buffer over primitives: the ground plane is intersected analytically for all pixels, then every
primitive is tested only against the pixels inside the exact image-space bounding rectangle of its (near-plane
clipped) bounding box. Shading is deferred: one pass over the nearest hits computes normals, procedural albedo,
Lambertian sun + hemispheric ambient light, a sun highlight on paint and glass, a little contact darkening at the
foot of vertical surfaces, and aerial fog; then exposure, white balance, noise and 8-bit quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import se3_inverse
from calibbev.rig import Intrinsics
from calibbev.sim.primitives import BOX_EDGES, Primitives, cast_rects, intersect_ground
from calibbev.sim.scene import Scene
from calibbev.sim.textures import SPECULAR, Material, surface

NEAR_M = 0.05  # near clipping plane for culling (m)
GROUND_FAR_M = 3000.0  # ground hits farther than this count as sky
SKY, GROUND = -2, -1  # codes in the id buffer


@dataclass
class CameraRender:
    image: np.ndarray  # H, W, 3 uint8 RGB
    depth: np.ndarray  # H, W float32 z-depth (m), inf where the pixel sees sky
    ids: np.ndarray  # H, W int32: index into `prims`, GROUND (-1) or SKY (-2)
    prims: Primitives  # the primitives that were candidates for this image


@lru_cache(maxsize=16)
def _pixel_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``(3, H, W)`` float32 optical-frame ray directions with z = 1 through the pixel centres ``(u, v) = (c, r)``."""
    u = (np.arange(width, dtype=np.float64) - cx) / fx
    v = (np.arange(height, dtype=np.float64) - cy) / fy
    d = np.empty((3, height, width), np.float32)
    d[0] = u[None, :]
    d[1] = v[:, None]
    d[2] = 1.0
    d.setflags(write=False)
    return d


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """``(3, H, W)`` float32 optical-frame ray directions (z = 1) of every pixel; see the module's pixel convention."""
    return _pixel_rays(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)


def camera_rects(prims: Primitives, cam_T_world: np.ndarray, intr: Intrinsics, far_m: float) -> np.ndarray:
    """``(M, 5)`` int rows ``(prim, r0, r1, c0, c1)``: the pixels whose rays can hit each primitive.

    The rectangle bounds the projection of the primitive's bounding box clipped to the near plane (the convex hull of
    the projected corners in front of the camera and the edge / near-plane crossings), so it is exact for boxes and
    conservative for cylinders and ellipsoids.
    """
    if not len(prims):
        return np.zeros((0, 5), np.int64)
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    cen = prims.center @ R.T + t
    dist = np.linalg.norm(cen, axis=1) - prims.bounding_radius()
    keep = np.flatnonzero((dist < far_m) & (dist < prims.max_dist))
    if not keep.size:
        return np.zeros((0, 5), np.int64)
    pc = prims.subset(keep).corners() @ R.T + t  # n, 8, 3 camera frame
    z = pc[..., 2]
    front = z > NEAR_M
    zi, zj = z[:, BOX_EDGES[:, 0]], z[:, BOX_EDGES[:, 1]]  # n, 12
    cross = (zi > NEAR_M) != (zj > NEAR_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(cross, (NEAR_M - zi) / (zj - zi), 0.0)
    pe = pc[:, BOX_EDGES[:, 0]] + a[..., None] * (pc[:, BOX_EDGES[:, 1]] - pc[:, BOX_EDGES[:, 0]])  # n, 12, 3
    pts = np.concatenate([pc, pe], axis=1)  # n, 20, 3
    ok = np.concatenate([front, cross], axis=1)  # n, 20
    zz = np.where(ok, np.maximum(pts[..., 2], NEAR_M), 1.0)
    u = intr.fx * pts[..., 0] / zz + intr.cx
    v = intr.fy * pts[..., 1] / zz + intr.cy
    umin = np.where(ok, u, np.inf).min(axis=1)
    umax = np.where(ok, u, -np.inf).max(axis=1)
    vmin = np.where(ok, v, np.inf).min(axis=1)
    vmax = np.where(ok, v, -np.inf).max(axis=1)
    visible = ok.any(axis=1)
    W, H = intr.width, intr.height
    with np.errstate(invalid="ignore"):
        c0 = np.clip(np.ceil(umin - 0.01), 0, W)
        c1 = np.clip(np.floor(umax + 0.01) + 1, 0, W)
        r0 = np.clip(np.ceil(vmin - 0.01), 0, H)
        r1 = np.clip(np.floor(vmax + 0.01) + 1, 0, H)
    sel = visible & (c1 > c0) & (r1 > r0)
    return np.stack([keep[sel], r0[sel], r1[sel], c0[sel], c1[sel]], axis=1).astype(np.int64)


def check_renderable(intr: Intrinsics, cam_id: str = "camera") -> None:
    if intr.is_distorted:
        raise UnsupportedFormatError(
            f"{cam_id}: the simulator renders undistorted pinhole cameras only; distortion_model is "
            f"{intr.distortion_model!r} with non-zero D {intr.D}"
        )


def render_camera(
    scene: Scene, intr: Intrinsics, world_T_cam: np.ndarray, *, time_s: float = 0.0, far_m: float = 150.0,
    rng: np.random.Generator | None = None, noise_std: float = 0.0, exposure: float = 1.0,
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0), cam_id: str = "camera",
) -> CameraRender:
    """Render one camera.

    Args:
        scene: any :class:`calibbev.sim.scene.Scene`.
        intr: pinhole intrinsics (distortion is refused with UnsupportedFormatError).
        world_T_cam: ``(4, 4)`` pose of the optical frame in the world.
        time_s: scene time (moving cars).
        far_m: primitives farther than this are not drawn.
        rng: source of the pixel noise (required when ``noise_std > 0``).
        noise_std: Gaussian pixel noise in 8-bit units.
        exposure, white_balance: gains applied to the linear colour before quantisation.

    Returns:
        :class:`CameraRender` with ``image (H, W, 3) uint8``, ``depth (H, W) float32`` and ``ids (H, W) int32``.
    """
    check_renderable(intr, cam_id)
    world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
    if world_T_cam.shape != (4, 4):
        raise BadInputError(f"world_T_cam must be 4x4, got {world_T_cam.shape}")
    if noise_std > 0 and rng is None:
        raise BadInputError("render_camera: noise_std > 0 needs an rng")
    H, W = intr.height, intr.width
    R = world_T_cam[:3, :3]
    origin = world_T_cam[:3, 3].copy()
    dirs = (R.astype(np.float32) @ pixel_rays(intr).reshape(3, -1)).reshape(3, H, W)

    t = intersect_ground(origin, dirs).astype(np.float32)
    t[t > GROUND_FAR_M] = np.inf
    ids = np.where(np.isfinite(t), GROUND, SKY).astype(np.int32)
    prims = scene.primitives_near(origin[:2], far_m, time_s)
    rects = camera_rects(prims, se3_inverse(world_T_cam), intr, far_m)
    cast_rects(origin, dirs, prims, rects, t, ids)

    rgb = shade(scene, prims, origin, dirs.reshape(3, -1), t.reshape(-1), ids.reshape(-1)).reshape(H, W, 3)
    rgb *= np.float32(exposure) * np.asarray(white_balance, np.float32)
    out = rgb * np.float32(255.0)
    if noise_std > 0:
        assert rng is not None
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise_std)
    image = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return CameraRender(image=image, depth=t, ids=ids, prims=prims)


def shade(scene: Scene, prims: Primitives, origin: np.ndarray, d: np.ndarray, t: np.ndarray,
          ids: np.ndarray) -> np.ndarray:
    """Linear RGB ``(n, 3)`` float32 of rays ``origin + t d`` (``d (3, n)``, ``t (n,)``, ``ids (n,)``).

    Pixels are first sorted into sky, ground and one run per material (a radix sort on a small int key), so every
    stage below works on contiguous slices; the colours are scattered back to pixel order once at the end.
    """
    light = scene.lighting
    n = t.shape[0]
    key_of = np.concatenate([[0, 1], prims.material.astype(np.int16) + 2]).astype(np.int16)  # SKY -> 0, GROUND -> 1
    key = key_of[ids + 2]
    perm = np.argsort(key, kind="stable")
    key = key[perm]
    bounds = np.searchsorted(key, np.arange(int(key_of.max(initial=1)) + 2))  # start of each key's run
    d = d[:, perm]
    t = t[perm]
    ids = ids[perm]
    col = np.empty((n, 3), np.float32)
    n_sky = int(bounds[1])
    if n_sky:
        col[:n_sky] = light.sky(d[:, :n_sky].T, scene.seed)
    if n_sky == n:
        return _unsort(col, perm)
    dh, th = d[:, n_sky:], t[n_sky:]  # 3, m and m: every ray that hit something
    p = (origin.astype(np.float32)[:, None] + dh * th).T  # m, 3 (a view of a 3, m array)
    m = n - n_sky
    g1 = int(bounds[2]) - n_sky  # rows [0, g1) hit the ground, [g1, m) primitives grouped by material
    albedo = np.empty((m, 3), np.float32)
    normal = np.zeros((m, 3), np.float32)
    if g1:
        albedo[:g1], _ = scene.ground_shade(p[:g1])
        normal[:g1, 2] = 1.0
    if g1 < m:
        surf = surface(prims, ids[n_sky + g1:], p[g1:], grouped=True)
        albedo[g1:] = surf.albedo
        normal[g1:] = surf.normal
    sun = np.asarray(light.sun_dir, np.float32)
    sun_col = np.asarray(light.sun_color, np.float32)
    ndl = np.clip(normal @ sun, 0.0, None)
    amb = np.asarray(light.ambient, np.float32)
    c = albedo * (amb * (0.75 + 0.25 * normal[:, 2:3]) + ndl[:, None] * sun_col)
    if g1 < m:
        # Contact darkening at the foot of vertical surfaces (a cheap stand-in for ambient occlusion).
        z = p[g1:, 2]
        ao = np.where(np.abs(normal[g1:, 2]) < 0.5, 1.0 - 0.3 * np.exp(-np.maximum(z, 0.0) / 0.35), 1.0)
        c[g1:] *= ao[:, None].astype(np.float32)

    def run(mat: int) -> slice:
        k = int(mat) + 2
        return slice(int(bounds[k]) - n_sky, int(bounds[k + 1]) - n_sky) if k + 1 < len(bounds) else slice(0, 0)

    for mat, (ks, ke) in SPECULAR.items():
        r = run(mat)
        if r.stop > r.start:
            ds = dh[:, r].T
            hv = sun[None, :] - ds / np.sqrt(np.einsum("ij,ij->i", ds, ds))[:, None]
            hv /= np.maximum(np.sqrt(np.einsum("ij,ij->i", hv, hv)), 1e-6)[:, None]
            ndh = np.clip(np.einsum("ij,ij->i", normal[r], hv), 0.0, None)
            c[r] += (ks * ndh ** ke * (ndl[r] > 0))[:, None] * sun_col
    lamp = run(Material.LAMP)
    c[lamp] = albedo[lamp] * 1.1  # emissive: not lit
    dist = th * np.sqrt(dh[0] * dh[0] + dh[1] * dh[1] + dh[2] * dh[2])
    f = np.exp(-dist / np.float32(light.fog_m))[:, None]
    col[n_sky:] = c * f + np.asarray(light.sky_horizon, np.float32) * (1 - f)
    return _unsort(col, perm)


def _unsort(col: np.ndarray, perm: np.ndarray) -> np.ndarray:
    out = np.empty_like(col)
    out[perm] = col
    return out
