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

Optional realism (all off by default; off gives bit-identical images): the ego vehicle's body (:class:`EgoBody`, the
bonnet or boot, intersected exactly with every ray and painted over the scene where it is nearer), then the optics,
in linear colour before the exposure: Gaussian blur, horizontal motion blur and vignetting (``1 - s + s cos⁴θ``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import se3_inverse
from calibbev.rig import Intrinsics, RollingShutter
from calibbev.sim.primitives import BOX_EDGES, Primitives, cast_rects, intersect_ground
from calibbev.sim.scene import Scene
from calibbev.sim.textures import SPECULAR, Material, surface

NEAR_M = 0.05  # near clipping plane for culling (m)
GROUND_FAR_M = 3000.0  # ground hits farther than this count as sky
SKY, GROUND, EGO = -2, -1, -3  # codes in the id buffer (EGO: the ego vehicle's body, with EgoBody only)
# a rolling-shutter image is cast in this many bands of lines, each from its own pose: a 30 ms readout is then off by
# at most 0.5 ms in any line (5 mm at 10 m/s)
SHUTTER_BANDS = 32


@dataclass
class CameraRender:
    image: np.ndarray  # H, W, 3 uint8 RGB
    depth: np.ndarray  # H, W float32 z-depth (m), inf where the pixel sees sky
    ids: np.ndarray  # H, W int32: index into `prims`, GROUND (-1), SKY (-2) or EGO (-3, the ego's body)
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


@dataclass(frozen=True)
class EgoBody:
    """The ego vehicle's body in the rig frame: the solid ``x0 <= x <= x1, y0 <= y <= y1, z0 <= z <= top(y)`` with
    ``top(y) = height_m + crown_m * (1 - ((y - (y0 + y1) / 2) / ((y1 - y0) / 2))²)`` (a top that rises towards the
    centreline; :class:`calibbev.sim.config.HoodConfig` documents the fields), and how it is painted."""

    footprint_m: tuple[float, float, float, float, float]  # x0, y0, z0, x1, y1 (rig frame, m)
    height_m: float
    crown_m: float
    color: tuple[float, float, float]  # linear RGB albedo
    highlight: float  # 0..1

    def _coefficients(self) -> tuple[float, float, float]:
        """``(y_mid, a, top_max)``: the top is ``z = top_max - a (y - y_mid)²``."""
        y0, y1 = self.footprint_m[1], self.footprint_m[4]
        half = (y1 - y0) / 2.0
        return (y0 + y1) / 2.0, self.crown_m / (half * half), self.height_m + self.crown_m

    def contains(self, p_rig: np.ndarray) -> bool:
        """Whether the rig-frame point ``p_rig (3,)`` is inside the solid (a camera there cannot see it)."""
        x0, y0, z0, x1, y1 = self.footprint_m
        y_mid, a, top = self._coefficients()
        x, y, z = (float(v) for v in p_rig)
        return x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= top - a * (y - y_mid) ** 2


def _slab(o: float, d: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The ray parameters ``(t_in, t_out)`` (n,) where ``o + t d`` is between the planes ``lo`` and ``hi``; for a ray
    parallel to them, all t or none."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    t_in, t_out = np.minimum(ta, tb), np.maximum(ta, tb)
    par = d == 0
    inside = lo <= o <= hi
    t_in = np.where(par, -np.inf if inside else np.inf, t_in)
    t_out = np.where(par, np.inf if inside else -np.inf, t_out)
    return t_in, t_out


def intersect_ego_body(body: EgoBody, rig_T_cam: np.ndarray, rays: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Where camera rays enter the ego body.

    Args:
        rig_T_cam: ``(4, 4)`` pose of the camera's optical frame in the rig frame.
        rays: ``(3, n)`` optical-frame ray directions with z = 1 (:func:`pixel_rays` flattened).

    Returns:
        ``t (n,) float64``: the entry parameter along each ray, which is the z-depth since the rays have z = 1 (inf
        where the ray misses the body), and ``normal (n, 3) float64``: the outward rig-frame normal there.

    The solid is the intersection of three slabs (x, y, z >= z0) and the region under the top, ``g(t) = z(t) +
    a (y(t) - y_mid)² - top_max <= 0``, a quadratic in t with a non-negative leading coefficient, so each ray meets
    every part in one interval and the body in their intersection; the entry is the largest of the interval starts
    and its normal that of the part it belongs to. The camera must be outside the solid (:meth:`EgoBody.contains`).
    """
    x0, y0, z0, x1, y1 = body.footprint_m
    y_mid, a, top = body._coefficients()
    R, o = np.asarray(rig_T_cam, np.float64)[:3, :3], np.asarray(rig_T_cam, np.float64)[:3, 3]
    d = R @ np.asarray(rays, np.float64)  # 3, n rig frame
    n = d.shape[1]
    tx = _slab(o[0], d[0], x0, x1)
    ty = _slab(o[1], d[1], y0, y1)
    tz = _slab(o[2], d[2], z0, np.inf)
    # under the top: A t² + B t + C <= 0
    Y = o[1] - y_mid
    A = a * d[1] * d[1]
    B = d[2] + 2.0 * a * Y * d[1]
    C = o[2] + a * Y * Y - top
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = B * B - 4.0 * A * C
        sq = np.sqrt(np.maximum(disc, 0.0))
        q = -0.5 * (B + np.where(B >= 0, sq, -sq))  # the stable form of the two roots, q / A and C / q
        r1, r2 = q / A, C / q
        quad_in, quad_out = np.minimum(r1, r2), np.maximum(r1, r2)
        lin = -C / B  # A == 0 (no crown, or a ray with no y component): B t + C <= 0
    is_lin = A < 1e-12
    none = (B == 0) & (C > 0)  # a ray parallel to the top, above it
    lin_in = np.where(B < 0, lin, np.where(none, np.inf, -np.inf))
    lin_out = np.where(B > 0, lin, np.where(none, -np.inf, np.inf))
    t_top = (np.where(is_lin, lin_in, np.where(disc >= 0, quad_in, np.inf)),
             np.where(is_lin, lin_out, np.where(disc >= 0, quad_out, -np.inf)))
    starts = np.stack([tx[0], ty[0], tz[0], t_top[0]])  # 4, n
    ends = np.stack([tx[1], ty[1], tz[1], t_top[1]])
    t_in = starts.max(axis=0)
    hit = (t_in <= ends.min(axis=0)) & (t_in > 0) & np.isfinite(t_in)
    which = starts.argmax(axis=0)
    normal = np.zeros((n, 3))
    for axis, part in ((0, 0), (1, 1)):  # the slab faces: the side the ray comes from
        m = which == part
        normal[m, axis] = -np.sign(d[axis, m])
    normal[which == 2, 2] = -1.0  # the bottom (z = z0), seen from below
    m = which == 3
    p = o[:, None] + d[:, m] * np.where(hit[m], t_in[m], 0.0)
    normal[m, 1] = 2.0 * a * (p[1] - y_mid)  # gradient of g
    normal[m, 2] = 1.0
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return np.where(hit, t_in, np.inf), normal


def shade_ego_body(scene: Scene, body: EgoBody, world_R_rig: np.ndarray, d_world: np.ndarray,
                   normal_rig: np.ndarray) -> np.ndarray:
    """Linear RGB ``(n, 3)`` float32 of the body's paint seen along world rays ``d_world (3, n)`` (any length) at
    rig-frame normals ``normal_rig (n, 3)``: the scene's sun and ambient light on the dark albedo, plus the soft
    highlight of car paint: the sky mirrored about the normal, weighted by Schlick's Fresnel term (strong at grazing
    view, which is how a bonnet looks from the driver's seat), and a broad sun lobe."""
    light = scene.lighting
    nw = normal_rig @ np.asarray(world_R_rig, np.float64).T  # n, 3 world
    v = (d_world / np.linalg.norm(d_world, axis=0, keepdims=True)).T  # n, 3 unit view rays
    sun = np.asarray(light.sun_dir, np.float64)
    sun_col = np.asarray(light.sun_color, np.float64)
    ndl = np.clip(nw @ sun, 0.0, None)
    base = np.asarray(body.color, np.float64) * (np.asarray(light.ambient) * (0.75 + 0.25 * nw[:, 2:3])
                                                  + ndl[:, None] * sun_col)
    cos_v = np.clip(-np.einsum("ij,ij->i", v, nw), 0.0, 1.0)
    refl = v + 2.0 * cos_v[:, None] * nw  # the view ray mirrored about the normal
    fresnel = 0.04 + 0.96 * (1.0 - cos_v) ** 5
    h = sun[None, :] - v
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-9)
    lobe = np.clip(np.einsum("ij,ij->i", nw, h), 0.0, 1.0) ** 12 * (ndl > 0)
    sky = light.sky(refl.astype(np.float32), scene.seed).astype(np.float64)
    glossy = body.highlight * (fresnel[:, None] * sky + 0.25 * lobe[:, None] * sun_col)
    return (base + glossy).astype(np.float32)


def vignetting_gain(intr: Intrinsics, strength: float) -> np.ndarray:
    """``(H, W) float32`` light falloff ``1 - s + s cos⁴θ``, θ the angle of each pixel's ray to the optical axis
    (``cos θ = 1 / |K⁻¹ [u, v, 1]|``): the cos⁴ law of a thin lens, scaled down by ``s`` as real, partly
    corrected lenses are."""
    if not 0.0 <= strength <= 1.0:
        raise BadInputError(f"vignetting strength must be in [0, 1], got {strength}")
    r = pixel_rays(intr)
    cos2 = 1.0 / (r[0] * r[0] + r[1] * r[1] + 1.0)
    return (1.0 - strength + strength * cos2 * cos2).astype(np.float32)


def motion_kernel(length_px: float) -> np.ndarray:
    """``(1, K) float32`` horizontal box kernel of ``length_px`` pixels (fractional ends: each tap is the overlap of
    its pixel with the centred box), summing to 1. A length up to 1 is the identity."""
    if length_px < 0:
        raise BadInputError(f"motion blur length must be >= 0 px, got {length_px}")
    L = max(float(length_px), 1.0)
    half = int(np.ceil((L - 1.0) / 2.0))
    x = np.arange(-half, half + 1, dtype=np.float64)
    w = np.clip(np.minimum(x + 0.5, L / 2) - np.maximum(x - 0.5, -L / 2), 0.0, None)
    return (w / w.sum()).astype(np.float32)[None, :]


def apply_optics(rgb: np.ndarray, intr: Intrinsics, *, vignetting: float = 0.0, blur_sigma_px: float = 0.0,
                 motion_blur_px: float = 0.0) -> np.ndarray:
    """Blur (Gaussian, then horizontal motion) and vignetting of a linear ``(H, W, 3)`` float32 image, in place where
    it can; borders reflect. Each step is skipped at its 'off' value."""
    if blur_sigma_px < 0:
        raise BadInputError(f"blur sigma must be >= 0 px, got {blur_sigma_px}")
    if blur_sigma_px > 0:
        rgb = cv2.GaussianBlur(rgb, (0, 0), sigmaX=blur_sigma_px, sigmaY=blur_sigma_px,
                               borderType=cv2.BORDER_REFLECT)
    if motion_blur_px > 1.0:
        rgb = cv2.filter2D(rgb, -1, motion_kernel(motion_blur_px), borderType=cv2.BORDER_REFLECT)
    if vignetting > 0:
        rgb *= vignetting_gain(intr, vignetting)[:, :, None]
    return rgb


def render_camera(
    scene: Scene, intr: Intrinsics, world_T_cam: np.ndarray, *, time_s: float = 0.0, far_m: float = 150.0,
    rng: np.random.Generator | None = None, noise_std: float = 0.0, exposure: float = 1.0,
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0), cam_id: str = "camera",
    vignetting: float = 0.0, blur_sigma_px: float = 0.0, motion_blur_px: float = 0.0,
    ego_body: EgoBody | None = None, rig_T_cam: np.ndarray | None = None,
    shutter: RollingShutter | None = None, world_T_cam_at: Callable[[float], np.ndarray] | None = None,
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
        vignetting, blur_sigma_px, motion_blur_px: optics (:func:`apply_optics`), 0 = off.
        ego_body, rig_T_cam: the ego vehicle's body and the camera's pose in the rig frame (both or neither): the
            body is painted, with its z-depth and the id EGO, where it is nearer than the scene.
        shutter, world_T_cam_at: a rolling shutter and the camera's pose ``δ`` seconds after the stamp (both or
            neither): the image is cast in ``SHUTTER_BANDS`` bands of lines, each from the camera's pose at its
            middle line's instant (:meth:`calibbev.rig.RollingShutter.line_offset_s`). The scene's moving objects
            are drawn at ``time_s`` in every band (one set of primitives, so ``ids`` index one list).

    Returns:
        :class:`CameraRender` with ``image (H, W, 3) uint8``, ``depth (H, W) float32`` and ``ids (H, W) int32``.
    """
    check_renderable(intr, cam_id)
    world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
    if world_T_cam.shape != (4, 4):
        raise BadInputError(f"world_T_cam must be 4x4, got {world_T_cam.shape}")
    if noise_std > 0 and rng is None:
        raise BadInputError("render_camera: noise_std > 0 needs an rng")
    if (ego_body is None) != (rig_T_cam is None):
        raise BadInputError("render_camera: pass both ego_body and rig_T_cam, or neither")
    if ego_body is not None and ego_body.contains(np.asarray(rig_T_cam, np.float64)[:3, 3]):
        raise BadInputError(f"{cam_id}: the camera is inside the ego body (hood top {ego_body.height_m} m + crown "
                            f"{ego_body.crown_m} m over the ego box's footprint); lower SimConfig.hood.height_m or "
                            f"leave this camera out of hood.cameras")
    if (shutter is None) != (world_T_cam_at is None):
        raise BadInputError("render_camera: pass both shutter and world_T_cam_at, or neither")
    R = world_T_cam[:3, :3]
    if shutter is None:
        prims = scene.primitives_near(world_T_cam[:3, 3][:2], far_m, time_s)
        rgb, t, ids = _cast(scene, prims, intr, world_T_cam, far_m)
    else:
        assert world_T_cam_at is not None
        rgb, t, ids, prims = _cast_rolling(scene, intr, world_T_cam, world_T_cam_at, shutter, time_s, far_m)
    if ego_body is not None:
        assert rig_T_cam is not None
        # Painted over the shaded scene rather than shaded with it: the body is not a scene primitive (the LiDARs
        # must not see it), and the pixels it hides cost one wasted shading, only with the option on.
        t_body, n_body = intersect_ego_body(ego_body, rig_T_cam, pixel_rays(intr).reshape(3, -1))
        near = np.flatnonzero(t_body < t.reshape(-1))
        if near.size:
            world_R_rig = R @ np.asarray(rig_T_cam, np.float64)[:3, :3].T
            # (shaded as seen from the stamp's pose: the body moves with the camera, only its lighting would turn)
            dirs = R.astype(np.float32) @ pixel_rays(intr).reshape(3, -1)[:, near]
            rgb.reshape(-1, 3)[near] = shade_ego_body(scene, ego_body, world_R_rig, dirs, n_body[near])
            t.reshape(-1)[near] = t_body[near]
            ids.reshape(-1)[near] = EGO
    if vignetting > 0 or blur_sigma_px > 0 or motion_blur_px > 1.0:
        rgb = apply_optics(rgb, intr, vignetting=vignetting, blur_sigma_px=blur_sigma_px,
                           motion_blur_px=motion_blur_px)
    rgb *= np.float32(exposure) * np.asarray(white_balance, np.float32)
    out = rgb * np.float32(255.0)
    if noise_std > 0:
        assert rng is not None
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise_std)
    image = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return CameraRender(image=image, depth=t, ids=ids, prims=prims)


def _cast(scene: Scene, prims: Primitives, intr: Intrinsics, world_T_cam: np.ndarray, far_m: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear RGB ``(H, W, 3)``, z-depth ``(H, W)`` and ids ``(H, W)`` of an image cast from one pose."""
    H, W = intr.height, intr.width
    origin = world_T_cam[:3, 3].copy()
    dirs = (world_T_cam[:3, :3].astype(np.float32) @ pixel_rays(intr).reshape(3, -1)).reshape(3, H, W)
    t = intersect_ground(origin, dirs).astype(np.float32)
    t[t > GROUND_FAR_M] = np.inf
    ids = np.where(np.isfinite(t), GROUND, SKY).astype(np.int32)
    rects = camera_rects(prims, se3_inverse(world_T_cam), intr, far_m)
    cast_rects(origin, dirs, prims, rects, t, ids)
    rgb = shade(scene, prims, origin, dirs.reshape(3, -1), t.reshape(-1), ids.reshape(-1)).reshape(H, W, 3)
    return rgb, t, ids


def _cast_rolling(scene: Scene, intr: Intrinsics, world_T_cam: np.ndarray,
                  world_T_cam_at: Callable[[float], np.ndarray], shutter: RollingShutter, time_s: float, far_m: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Primitives]:
    """:func:`_cast` of a rolling-shutter image: ``SHUTTER_BANDS`` bands of lines (rows, or columns for a readout
    along them), each cast as a crop of the image (the principal point moved) from the camera's pose at the
    instant of its middle line; also the primitives (one set, near enough for every band's pose)."""
    H, W = intr.height, intr.width
    rows = shutter.direction in ("top_to_bottom", "bottom_to_top")
    n = H if rows else W
    edges = np.linspace(0, n, min(SHUTTER_BANDS, n) + 1).round().astype(np.int64)
    poses = []
    for lo, hi in itertools.pairwise(edges):
        mid = np.array([(lo + hi - 1) / 2.0])
        dt = float(shutter.line_offset_s(mid, mid, W, H)[0])
        poses.append(np.asarray(world_T_cam_at(dt), np.float64))
    reach = max(float(np.linalg.norm(p[:3, 3] - world_T_cam[:3, 3])) for p in poses)
    prims = scene.primitives_near(world_T_cam[:3, 3][:2], far_m + reach, time_s)
    rgb = np.empty((H, W, 3), np.float32)
    t = np.empty((H, W), np.float32)
    ids = np.empty((H, W), np.int32)
    for (lo, hi), pose in zip(itertools.pairwise(edges), poses, strict=True):
        if rows:
            band = intr.model_copy(update={"height": int(hi - lo), "cy": intr.cy - lo})
            rgb[lo:hi], t[lo:hi], ids[lo:hi] = _cast(scene, prims, band, pose, far_m)
        else:
            band = intr.model_copy(update={"width": int(hi - lo), "cx": intr.cx - lo})
            rgb[:, lo:hi], t[:, lo:hi], ids[:, lo:hi] = _cast(scene, prims, band, pose, far_m)
    return rgb, t, ids, prims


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
