"""Camera renderer: the pixel convention against project_points, z-depth, shading inputs, errors."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.geometry import project_points
from calibbev.rig import Intrinsics
from calibbev.sim.camera import GROUND, SKY, pixel_rays, render_camera
from calibbev.sim.primitives import BOX, PrimitiveBuilder
from calibbev.sim.scene import StaticScene
from calibbev.sim.textures import Material

INTR = Intrinsics(width=200, height=120, fx=150.0, fy=140.0, cx=97.3, cy=61.8)


def cam_pose(height: float = 1.5) -> np.ndarray:
    """world_T_cam of a camera at (0, 0, height) looking along world +x (optical z = world x, y = -z)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[:3, 3] = (0, 0, height)
    return T


def plate_scene(u0: float, u1: float, v0: float, v1: float, depth: float) -> StaticScene:
    """A thin fronto-parallel plate whose front face projects exactly onto [u0, u1] x [v0, v1]."""
    x0, x1 = (u0 - INTR.cx) * depth / INTR.fx, (u1 - INTR.cx) * depth / INTR.fx
    y0, y1 = (v0 - INTR.cy) * depth / INTR.fy, (v1 - INTR.cy) * depth / INTR.fy
    th = 0.01
    # Optical (x, y, z) -> world (z, -x, 1.5 - y); the front face is at optical z = depth.
    b = PrimitiveBuilder()
    b.add(BOX, (depth + th, -(x0 + x1) / 2, 1.5 - (y0 + y1) / 2), (th, (x1 - x0) / 2, (y1 - y0) / 2),
          Material.PLAIN, (0.9, 0.2, 0.2))
    return StaticScene(b.build())


def test_pixel_centres_are_at_integer_coordinates():
    u0, u1, v0, v1 = 40.3, 71.6, 20.45, 33.5
    out = render_camera(plate_scene(u0, u1, v0, v1, 12.0), INTR, cam_pose())
    rows, cols = np.nonzero(out.ids == 0)
    assert cols.min() == 41 and cols.max() == 71
    assert rows.min() == 21 and rows.max() == 33
    # Every pixel of the rectangle, nothing else.
    assert len(rows) == (71 - 41 + 1) * (33 - 21 + 1)


def test_depth_is_z_depth_not_range():
    out = render_camera(plate_scene(5.0, 190.0, 5.0, 50.0, 9.0), INTR, cam_pose())
    on = out.ids == 0
    assert on.sum() > 5000
    np.testing.assert_allclose(out.depth[on], 9.0, rtol=1e-5)  # the same z-depth far off-axis too


def test_ray_of_a_pixel_projects_back_to_it():
    rays = pixel_rays(INTR)  # 3, H, W with z = 1
    r, c = np.array([0, 7, 119, 60]), np.array([0, 150, 199, 97])
    xyz = rays[:, r, c].T.astype(np.float64) * np.array([[2.0], [5.5], [30.0], [1.0]])
    uv, depth, _front = project_points(INTR.K, np.eye(4), xyz)
    np.testing.assert_allclose(uv, np.stack([c, r], 1), atol=1e-4)
    np.testing.assert_allclose(depth, [2.0, 5.5, 30.0, 1.0], rtol=1e-6)


def test_ground_depth_closed_form_and_sky():
    out = render_camera(StaticScene(PrimitiveBuilder().build()), INTR, cam_pose(2.0))
    H, W = out.depth.shape
    rows = np.arange(H)
    below = rows > INTR.cy
    # Ground z = 0 seen from 2 m: pixel row v sees it at z-depth 2 * fy / (v - cy).
    expect = 2.0 * INTR.fy / (rows[below] - INTR.cy)
    np.testing.assert_allclose(out.depth[below, 50], expect, rtol=1e-4)
    assert (out.ids[below] == GROUND).all()
    assert (out.ids[rows < INTR.cy] == SKY).all() and np.isinf(out.depth[rows < INTR.cy]).all()
    assert out.image.dtype == np.uint8 and out.image.shape == (H, W, 3)


def test_lit_face_brighter_than_shadowed_face_and_exposure():
    b = PrimitiveBuilder()
    b.add(BOX, (8, 0, 1), (1, 1, 1), Material.PLAIN, (0.6, 0.6, 0.6), yaw=0.6)
    scene = StaticScene(b.build())
    out = render_camera(scene, INTR, cam_pose())
    dark = render_camera(scene, INTR, cam_pose(), exposure=0.5)
    on = out.ids == 0
    assert dark.image[on].mean() == pytest.approx(out.image[on].mean() * 0.5, rel=0.03)
    # The two visible faces get different light (Lambert), so the box is not flat-coloured.
    vals = out.image[on].mean(axis=1)
    assert vals.max() - vals.min() > 15


def test_noise_needs_rng_and_is_seeded():
    scene = plate_scene(5.0, 190.0, 5.0, 110.0, 9.0)
    with pytest.raises(BadInputError, match="rng"):
        render_camera(scene, INTR, cam_pose(), noise_std=2.0)
    a = render_camera(scene, INTR, cam_pose(), noise_std=3.0, rng=np.random.default_rng(5)).image
    b = render_camera(scene, INTR, cam_pose(), noise_std=3.0, rng=np.random.default_rng(5)).image
    c = render_camera(scene, INTR, cam_pose()).image
    np.testing.assert_array_equal(a, b)
    assert np.std(a.astype(float) - c) == pytest.approx(3.0, rel=0.15)


def test_distorted_camera_is_refused():
    intr = Intrinsics(width=64, height=48, fx=50, fy=50, cx=32, cy=24, distortion_model="plumb_bob",
                      D=[0.1, 0, 0, 0, 0])
    with pytest.raises(UnsupportedFormatError, match="undistorted"):
        render_camera(StaticScene(PrimitiveBuilder().build()), intr, cam_pose())


def test_bad_pose_shape():
    with pytest.raises(BadInputError, match="4x4"):
        render_camera(StaticScene(PrimitiveBuilder().build()), INTR, np.eye(3))


def test_camera_far_culls():
    scene = plate_scene(90.0, 110.0, 40.0, 50.0, 60.0)
    assert (render_camera(scene, INTR, cam_pose(), far_m=100).ids == 0).any()
    assert not (render_camera(scene, INTR, cam_pose(), far_m=50).ids == 0).any()


def _moving(v: np.ndarray):
    """world_T_cam ``dt`` seconds after the stamp for a camera moving at velocity ``v`` (world, m/s)."""
    def at(dt: float) -> np.ndarray:
        T = cam_pose()
        T[:3, 3] += np.asarray(v) * dt
        return T
    return at


@pytest.mark.parametrize("direction", ["top_to_bottom", "left_to_right"])
def test_a_rolling_shutter_image_is_cast_band_by_band_from_each_bands_pose(direction):
    from calibbev.rig import RollingShutter
    from calibbev.sim.camera import SHUTTER_BANDS

    scene = plate_scene(40.0, 150.0, 20.0, 100.0, 6.0)
    rs = RollingShutter(readout_s=0.04, stamp_at=0.0, direction=direction)
    plain = render_camera(scene, INTR, cam_pose())
    still = render_camera(scene, INTR, cam_pose(), shutter=rs, world_T_cam_at=_moving(np.zeros(3)))
    np.testing.assert_array_equal(still.image, plain.image)  # a rig standing still: the global image exactly
    np.testing.assert_array_equal(still.depth, plain.depth)
    # moving sideways (world +y, the image's -u) at 20 m/s: each band is the global image from its own pose
    at = _moving(np.array([0.0, 20.0, 0.0]))
    rolled = render_camera(scene, INTR, cam_pose(), shutter=rs, world_T_cam_at=at)
    n = INTR.height if direction == "top_to_bottom" else INTR.width
    edges = np.linspace(0, n, min(SHUTTER_BANDS, n) + 1).round().astype(int)
    for k in (0, len(edges) // 2, len(edges) - 2):
        lo, hi = edges[k], edges[k + 1]
        mid = np.array([(lo + hi - 1) / 2.0])
        pose = at(float(rs.line_offset_s(mid, mid, INTR.width, INTR.height)[0]))
        ref = render_camera(scene, INTR, pose)
        band = (slice(lo, hi), slice(None)) if direction == "top_to_bottom" else (slice(None), slice(lo, hi))
        assert np.mean(rolled.ids[band] == ref.ids[band]) > 0.995
        np.testing.assert_allclose(rolled.depth[band][np.isfinite(ref.depth[band])],
                                   ref.depth[band][np.isfinite(ref.depth[band])], rtol=1e-4)
    # the plate's left edge leans: line 85 is read 18 ms after line 30, the camera 0.37 m farther along, 9 px at 6 m
    if direction == "top_to_bottom":
        early, late = (np.flatnonzero(rolled.ids[r] >= 0)[0] for r in (30, 85))
        assert late - early == pytest.approx(150.0 * 20.0 * 0.04 * 55 / INTR.height / 6.0, abs=1.5)  # (pixel steps)
    with pytest.raises(BadInputError, match="both shutter and world_T_cam_at"):
        render_camera(scene, INTR, cam_pose(), shutter=rs)
