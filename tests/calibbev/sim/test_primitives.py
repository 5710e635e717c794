"""Ray-primitive intersections against closed forms, and the culled z-buffer against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibbev.rig import Intrinsics
from calibbev.sim.camera import camera_rects, pixel_rays
from calibbev.sim.config import BeamPattern
from calibbev.sim.lidar import _beam_grid, lidar_rects
from calibbev.sim.primitives import (
    BOX,
    CYLINDER,
    ELLIPSOID,
    PrimitiveBuilder,
    Primitives,
    cast_rects,
    intersect,
    intersect_ground,
    local_hits,
    local_normals,
    rot_x,
    rot_z,
    to_world_normals,
)
from calibbev.sim.textures import Material


def one(kind: int, center, size, rot=None, yaw: float = 0.0) -> Primitives:
    b = PrimitiveBuilder()
    b.add(kind, center, size, Material.PLAIN, (0.5, 0.5, 0.5), rot=rot, yaw=yaw)
    return b.build()


def ray(o, d):
    return np.asarray(o, float), np.asarray(d, float).reshape(3, 1)


def test_box_axis_aligned_hit_distance():
    p = one(BOX, (10, 0, 1), (1, 2, 1))
    o, d = ray((0, 0, 1), (1, 0, 0))
    assert intersect(p, 0, o, d)[0] == pytest.approx(9.0)
    # Oblique ray: enters the face x = 9 at y = 9 * tan(a) (inside the 2 m half width for a = 10°).
    a = math.radians(10)
    o, d = ray((0, 0, 1), (math.cos(a), math.sin(a), 0))
    assert intersect(p, 0, o, d)[0] == pytest.approx(9.0 / math.cos(a), rel=1e-6)


def test_box_rotated_yaw_closed_form():
    # A box rotated by 30° about z, hit along the direction of its local x axis from outside.
    yaw = math.radians(30)
    c = np.array([5.0, 3.0, 0.5])
    p = one(BOX, c, (2.0, 1.0, 0.5), yaw=yaw)
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    o = c - 7.0 * u
    assert intersect(p, 0, o, u.reshape(3, 1))[0] == pytest.approx(5.0, rel=1e-9)


def test_box_miss_inside_and_behind():
    p = one(BOX, (10, 0, 1), (1, 1, 1))
    o, d = ray((0, 5, 1), (1, 0, 0))
    assert np.isinf(intersect(p, 0, o, d)[0])  # passes beside it
    o, d = ray((0, 0, 1), (-1, 0, 0))
    assert np.isinf(intersect(p, 0, o, d)[0])  # box is behind the origin
    o, d = ray((10, 0, 1), (1, 0, 0))
    assert intersect(p, 0, o, d)[0] == pytest.approx(1.0)  # from inside: the exit


def test_ray_length_scales_the_parameter():
    p = one(BOX, (10, 0, 1), (1, 1, 1))
    o, d = ray((0, 0, 1), (2, 0, 0))
    assert intersect(p, 0, o, d)[0] == pytest.approx(4.5)


def test_sphere_closed_form_random_rays():
    rng = np.random.default_rng(0)
    c = np.array([3.0, -2.0, 4.0])
    r = 1.5
    p = one(ELLIPSOID, c, (r, r, r))
    o = rng.uniform(-10, 10, size=(3, 200))
    target = c[:, None] + rng.normal(size=(3, 200)) * 0.8
    d = target - o
    d /= np.linalg.norm(d, axis=0)
    t = intersect(p, 0, o, d)
    # Closed form: |o + t d - c|² = r² for unit d -> t = -b - sqrt(b² - (|o-c|² - r²)).
    oc = o - c[:, None]
    b = (oc * d).sum(0)
    disc = b * b - ((oc * oc).sum(0) - r * r)
    outside = (oc * oc).sum(0) > r * r
    expect = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    expect = np.where(outside & (expect > 0), expect, np.where(outside, np.inf, -b + np.sqrt(np.maximum(disc, 0))))
    np.testing.assert_allclose(t, expect, rtol=1e-9)
    assert np.isfinite(t).sum() > 50


def test_ellipsoid_axes():
    p = one(ELLIPSOID, (0, 0, 0), (3.0, 1.0, 2.0), yaw=math.pi / 2)  # local x now points along world y
    assert intersect(p, 0, np.array([0, 10.0, 0]), np.array([[0], [-1.0], [0]]))[0] == pytest.approx(7.0)
    assert intersect(p, 0, np.array([10.0, 0, 0]), np.array([[-1.0], [0], [0]]))[0] == pytest.approx(9.0)
    assert intersect(p, 0, np.array([0, 0, 10.0]), np.array([[0], [0], [-1.0]]))[0] == pytest.approx(8.0)


def test_cylinder_side_cap_and_oblique():
    p = one(CYLINDER, (0, 0, 2), (0.5, 0.5, 2))  # radius 0.5, z in [0, 4]
    assert intersect(p, 0, np.array([5.0, 0, 1]), np.array([[-1.0], [0], [0]]))[0] == pytest.approx(4.5)
    assert intersect(p, 0, np.array([0.2, 0.1, 10.0]), np.array([[0], [0], [-1.0]]))[0] == pytest.approx(6.0)
    assert np.isinf(intersect(p, 0, np.array([5.0, 0, 5]), np.array([[-1.0], [0], [0]]))[0])  # above the top
    # Off-axis horizontal ray at lateral offset y0: t = 5 - sqrt(r² - y0²).
    y0 = 0.3
    assert intersect(p, 0, np.array([5.0, y0, 1]), np.array([[-1.0], [0], [0]]))[0] == pytest.approx(
        5 - math.sqrt(0.25 - y0 * y0))
    # Oblique ray onto the top cap: from (3, 0, 7) towards (0, 0, 4). It crosses x = 0.5 (the side) at z = 4.5, above
    # the cylinder, so it enters through the cap z = 4, at x = 0, after sqrt(18).
    d = np.array([-3.0, 0, -3.0]) / math.sqrt(18)
    assert intersect(p, 0, np.array([3.0, 0, 7]), d.reshape(3, 1))[0] == pytest.approx(math.sqrt(18))


def test_horizontal_cylinder_wheel():
    p = one(CYLINDER, (0, 0, 0.3), (0.3, 0.3, 0.1), rot=rot_x(math.pi / 2))  # axis along world y
    # Looking along -y at the cap: hits at y = 0.1.
    assert intersect(p, 0, np.array([0, 5.0, 0.3]), np.array([[0], [-1.0], [0]]))[0] == pytest.approx(4.9)
    # Looking along -x at the tread: hits at x = 0.3.
    assert intersect(p, 0, np.array([5.0, 0, 0.3]), np.array([[-1.0], [0], [0]]))[0] == pytest.approx(4.7)


def test_ground_plane():
    o = np.array([0.0, 0.0, 2.0])
    d = np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-0.5, 0.5, -1.0]])
    t = intersect_ground(o, d)
    assert t[0] == pytest.approx(4.0)
    assert np.isinf(t[1])
    assert t[2] == pytest.approx(2.0)


def test_normals_point_outward():
    b = PrimitiveBuilder()
    b.add(BOX, (0, 0, 0), (1, 2, 3), Material.PLAIN, (1, 1, 1), yaw=0.4)
    b.add(CYLINDER, (5, 0, 0), (1, 1, 2), Material.PLAIN, (1, 1, 1))
    b.add(ELLIPSOID, (10, 0, 0), (1, 2, 3), Material.PLAIN, (1, 1, 1), yaw=-0.3)
    prims = b.build()
    rng = np.random.default_rng(1)
    for i in range(3):
        d = rng.normal(size=(3, 100))
        # Cast from far outside towards the centre.
        o = prims.center[i][:, None] - 20 * d / np.linalg.norm(d, axis=0)
        t = intersect(prims, i, o, d / np.linalg.norm(d, axis=0))
        hit = np.isfinite(t)
        p = (o + t * d / np.linalg.norm(d, axis=0))[:, hit].T
        ids = np.full(len(p), i)
        n = to_world_normals(prims, ids, local_normals(prims, ids, local_hits(prims, ids, p)))
        dn = (d / np.linalg.norm(d, axis=0))[:, hit].T
        assert (np.einsum("ij,ij->i", n, dn) < 0).all()  # facing the incoming ray
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def random_prims(rng: np.random.Generator, n: int, spread: float = 15.0) -> Primitives:
    b = PrimitiveBuilder()
    for _ in range(n):
        kind = int(rng.integers(0, 3))
        c = (rng.uniform(-spread, spread), rng.uniform(-spread, spread), rng.uniform(0, 4))
        s = tuple(rng.uniform(0.2, 3.0, 3))
        if kind == CYLINDER:
            s = (s[0], s[0], s[2])
        R = rot_z(rng.uniform(0, 6.3)) @ rot_x(rng.uniform(-0.5, 0.5))
        b.add(kind, c, s, Material.PLAIN, (0.5, 0.5, 0.5), rot=R)
    return b.build()


def brute(origin, dirs, prims):
    H, W = dirs.shape[1:]
    t = np.full((H, W), np.inf, np.float32)
    ids = np.full((H, W), -1, np.int32)
    full = np.array([[k, 0, H, 0, W] for k in range(len(prims))], np.int64)
    cast_rects(origin, dirs, prims, full, t, ids)
    return t, ids


def test_camera_culling_matches_brute_force():
    rng = np.random.default_rng(3)
    prims = random_prims(rng, 40)
    intr = Intrinsics(width=160, height=120, fx=90.0, fy=90.0, cx=80.0, cy=60.0)
    for yaw in np.linspace(0, 2 * np.pi, 5, endpoint=False):
        # Optical frame looking along world (cos yaw, sin yaw, 0), from inside the cluster (some prims straddle).
        f = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        world_T_cam = np.eye(4)
        world_T_cam[:3, :3] = np.stack([right, [0, 0, -1.0], f], axis=1)
        world_T_cam[:3, 3] = (1.0, -2.0, 1.5)
        dirs = (world_T_cam[:3, :3].astype(np.float32) @ pixel_rays(intr).reshape(3, -1)).reshape(3, 120, 160)
        t0, id0 = brute(world_T_cam[:3, 3], dirs, prims)
        t1 = np.full_like(t0, np.inf)
        id1 = np.full_like(id0, -1)
        rects = camera_rects(prims, np.linalg.inv(world_T_cam), intr, far_m=1e6)
        assert len(rects) < len(prims)  # something was culled ...
        cast_rects(world_T_cam[:3, 3], dirs, prims, rects, t1, id1)
        np.testing.assert_array_equal(t1, t0)  # ... and nothing that could be hit
        np.testing.assert_array_equal(id1, id0)
        assert np.isfinite(t0).mean() > 0.2


def test_lidar_culling_matches_brute_force():
    rng = np.random.default_rng(4)
    prims = random_prims(rng, 40)
    pattern = BeamPattern.uniform(16, -30, 10, 1.0)
    dirs_l, _, _ = _beam_grid(pattern)
    for yaw in (0.0, 1.0, 3.1):
        world_T_lidar = np.eye(4)
        world_T_lidar[:3, :3] = rot_z(yaw) @ rot_x(0.05)
        world_T_lidar[:3, 3] = (0.5, 1.0, 1.8)
        dirs = (world_T_lidar[:3, :3].astype(np.float32) @ dirs_l.reshape(3, -1)).reshape(dirs_l.shape)
        t0, id0 = brute(world_T_lidar[:3, 3], dirs, prims)
        t1 = np.full_like(t0, np.inf)
        id1 = np.full_like(id0, -1)
        rects = lidar_rects(prims, np.linalg.inv(world_T_lidar), pattern)
        area = ((rects[:, 2] - rects[:, 1]) * (rects[:, 4] - rects[:, 3])).sum()
        assert area < 0.5 * len(prims) * t0.size
        cast_rects(world_T_lidar[:3, 3], dirs, prims, rects, t1, id1)
        np.testing.assert_array_equal(t1, t0)
        np.testing.assert_array_equal(id1, id0)
