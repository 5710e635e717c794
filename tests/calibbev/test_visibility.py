"""The edge objective's masks (calibbev.engine.visibility): samples hidden from the camera behind a nearer surface,
the near field, and the ego vehicle's persistent image edges."""

from __future__ import annotations

import cv2
import numpy as np

from calibbev.engine.visibility import hidden, near, persistent_edges

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
EYE = np.eye(4)  # the LiDAR frame is the camera frame here (z forward)


def _wall(z: float, x0: float, x1: float, y0: float = -2.0, y1: float = 2.0, step: float = 0.02) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], 1)


def test_a_sample_behind_a_nearer_surface_is_hidden():
    """A board at 5 m covering x in [-1, 1]; the wall behind it at 15 m. Samples on the wall behind the board are
    hidden, those on the wall beside it and on the board itself are not."""
    cloud = np.concatenate([_wall(5.0, -1.0, 1.0), _wall(15.0, -6.0, 6.0, step=0.05)])
    samples = np.array([[0.0, 0.0, 15.0],  # behind the board (its image lands on the board)
                        [4.5, 0.0, 15.0],  # beside it
                        [0.99, 0.0, 5.0],  # the board's own contour
                        [0.0, 0.0, 5.3]])  # just behind the board's surface: within the margin
    h = hidden(EYE, K, (640, 480), cloud, samples)
    assert h.tolist() == [True, False, False, False]


def test_samples_out_of_view_are_not_hidden():
    cloud = _wall(5.0, -1.0, 1.0)
    samples = np.array([[0.0, 0.0, -15.0], [40.0, 0.0, 15.0]])  # behind the camera; far outside the image
    assert not hidden(EYE, K, (640, 480), cloud, samples).any()


def test_hidden_follows_the_camera_pose():
    """The same board and sample seen from a camera moved 3 m sideways: the sample is no longer behind it."""
    cloud = np.concatenate([_wall(5.0, -1.0, 1.0), _wall(15.0, -6.0, 6.0, step=0.05)])
    sample = np.array([[0.0, 0.0, 15.0]])
    moved = np.eye(4)
    moved[0, 3] = -3.0  # camera at x = +3 in the LiDAR frame
    assert hidden(EYE, K, (640, 480), cloud, sample)[0]
    assert not hidden(moved, K, (640, 480), cloud, sample)[0]


def test_near_field():
    c_T_l = np.eye(4)
    c_T_l[2, 3] = 1.0  # the LiDAR 1 m behind the camera's centre... points at z_l = 0 are 1 m ahead
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 3.0]])
    assert near(c_T_l, pts, 1.5).tolist() == [True, False, False]


def _scene(rng: np.random.Generator, shift: int) -> np.ndarray:
    img = np.full((480, 640), 90, np.uint8)
    for _ in range(500):  # boxes that move with the scene (a real image has many more edges than its hood)
        x, y = rng.integers(0, 620), rng.integers(0, 380)
        cv2.rectangle(img, (int(x + shift) % 620, int(y)), (int(x + shift) % 620 + 8, int(y) + 10),
                      int(rng.integers(150, 255)), -1)
    return img


def test_the_hood_is_masked_and_the_scene_is_not():
    """A hood (a bright band across the bottom with a curved edge) in every frame of a moving scene: its edges are
    the mask; the scene's are not, nor those of a far object that stays put without touching the border. A still
    scene gets no mask."""
    frames = []
    for k in range(6):
        img = _scene(np.random.default_rng(k), 17 * k)  # a different scene per frame
        cv2.ellipse(img, (320, 520), (400, 120), 0, 180, 360, 230, -1)  # the hood, always there
        frames.append(img)
    m = persistent_edges(frames)
    assert m is not None
    hood_edge = np.zeros((480, 640), np.uint8)
    cv2.ellipse(hood_edge, (320, 520), (400, 120), 0, 180, 360, 1, 1)
    assert m[(hood_edge > 0) & (np.arange(480)[:, None] < 478)].mean() > 0.9
    assert m[:380].mean() < 0.02  # the scene above the hood is not masked ...
    assert not m[130:170, 300:340].any()  # ... nor what persists without reaching the border
    still = [frames[0]] * 6
    assert persistent_edges(still) is None
    assert persistent_edges(frames[:3]) is None  # too few frames to tell


def test_the_rigs_image_mask_removes_edges_and_votes(tiny_rig_path):
    """A camera's image_mask (here the bottom third of cam_front): its edges leave the edge map at every level, and
    the samples that project into it at the prior do not vote for that camera; the other cameras and samples are as
    without the mask."""
    from calibbev.engine.edges import _visible, edge_frames
    from calibbev.engine.visibility import camera_points
    from calibbev.geometry import se3_inverse
    from calibbev.rig import Rig
    from calibbev.sim.simulate import simulate

    plain = Rig.load(tiny_rig_path)
    frames = list(simulate(plain, 1, 5))
    intr = plain.sensor("cam_front").intrinsics
    w, h = intr.width, intr.height
    d = plain.to_dict()
    cam = next(s for s in d["sensors"] if s["id"] == "cam_front")
    top = 2 * h // 3 - 0.5
    cam["image_mask"] = [[[-0.5, top], [w - 0.5, top], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]]
    masked_rig = Rig.parse(d)
    (ef0,) = edge_frames(plain, frames, "lidar_top", use_motion=False)
    (ef1,) = edge_frames(masked_rig, frames, "lidar_top", use_motion=False)
    rows = slice(2 * h // 3, h)
    assert (ef0.maps["cam_front"].dist[rows] == 0).any()  # the scene has edges there ...
    assert (ef1.maps["cam_front"].dist[rows] > 0).all()  # ... that the mask removes
    for f, lv in ef1.maps["cam_front"].levels.items():
        assert (lv[-(h // 3) // f + 1:] > 0).all(), f
    np.testing.assert_array_equal(ef1.maps["cam_back"].dist, ef0.maps["cam_back"].dist)
    pose = plain.base_T("lidar_top")
    v0, v1 = _visible(plain, ef0, "cam_front", pose), _visible(masked_rig, ef1, "cam_front", pose)
    u, v, _, front = camera_points(se3_inverse(plain.base_T("cam_front")) @ pose, intr.K, ef0.samples.xyz, 0.0)
    inside = front & (np.round(u) >= 0) & (np.round(u) < w) & (np.round(v) >= 2 * h // 3) & (np.round(v) < h)
    assert (inside & v0).any()  # visible samples fall in the masked rows without the mask ...
    assert not (inside & v1).any()  # ... and none vote with it
    np.testing.assert_array_equal(v1[~inside], v0[~inside])
