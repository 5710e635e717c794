"""Calibration overlays (calibbev.overlays, calibbev.viz): dots sized for the image and drawn where they project, near
over far, the prior | result image per camera, the contact sheet at a fixed tile width for 1920x1080 cameras,
intensity colouring on any scale, and clear errors (or documented skips) on broken input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import BadInputError, InsufficientDataError, NotFoundError, ShapeError
from calibbev.overlays import TILE_W, pose_change, render_overlays, write_overlays
from calibbev.rig import Rig
from calibbev.viz import (
    OUTLINE_RGB,
    depth_colours,
    disc_area,
    intensity_colours,
    overlay_points,
    point_radius,
    rank_equalise,
)
from tests.conftest import small_rig_dict

GREY = 128
LID = "lidar_top"


def _rig(width: int, height: int) -> Rig:
    return Rig.parse(small_rig_dict(width, height))


def _ring_cloud(intensity_scale: float = 1.0, seed: int = 0) -> np.ndarray:
    """A sparse cloud all around the LiDAR: 3 rings (8, 14, 25 m) of 5 heights, a point every 1.5°."""
    rng = np.random.default_rng(seed)
    az = np.radians(np.arange(0, 360, 1.5))
    pts = []
    for r in (8.0, 14.0, 25.0):
        for z in (-1.2, -0.4, 0.4, 1.2, 2.0):
            pts.append(np.stack([r * np.cos(az), r * np.sin(az), np.full_like(az, z)], 1))
    xyz = np.concatenate(pts)
    inten = rng.uniform(0, 1, len(xyz)) * intensity_scale
    return np.concatenate([xyz, inten[:, None]], 1).astype(np.float32)


def _frame(rig: Rig, pts: np.ndarray, skip: tuple[str, ...] = ()) -> Frame:
    images = {}
    for c in rig.cameras:
        if c.id not in skip:
            images[c.id] = CameraImage(np.full((c.intrinsics.height, c.intrinsics.width, 3), GREY, np.uint8), 0)
    return Frame(timestamp_ns=0, images=images, clouds={LID: LidarSweep(pts, 0)}, index=3)


def _moved(T: np.ndarray, deg: float = 2.0, trans: float = 0.1) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = cv2.Rodrigues(np.radians(deg) * np.array([[0.0], [0.0], [1.0]]))[0] @ out[:3, :3]
    out[:3, 3] += [trans, 0, 0]
    return out


def _coloured(img: np.ndarray) -> np.ndarray:
    """Mask of saturated pixels (the turbo colours of points; not grey, black, white or the outline)."""
    return (img.max(axis=2).astype(int) - img.min(axis=2)) > 30


# -- dots -----------------------------------------------------------------------------------------------------------


def test_dot_radius_grows_with_the_image():
    assert point_radius(128, 256) == point_radius(375, 1242) == 1
    assert point_radius(1080, 1920) == point_radius(900, 1600) == 2
    assert point_radius(2160, 3840) == 4
    sizes = [point_radius(h, int(h * 16 / 9)) for h in range(100, 4000, 50)]
    assert sizes == sorted(sizes) and sizes[0] == 1 and sizes[-1] > 6
    # a dot covers more pixels on a bigger image
    areas = []
    for H, W in ((128, 256), (1080, 1920), (2160, 3840)):
        K = np.array([[W / 2, 0, W / 2], [0, W / 2, H / 2], [0, 0, 1.0]])
        out, n = overlay_points(np.full((H, W, 3), GREY, np.uint8), K, np.eye(4), np.array([[0.0, 0.0, 10.0]]))
        areas.append(int((out != GREY).any(axis=2).sum()))
        assert n == 1 and areas[-1] == disc_area(point_radius(H, W))
    assert areas[0] < areas[1] < areas[2] and areas[0] >= 5


@pytest.mark.parametrize(("H", "W"), [(128, 256), (1080, 1920)])
def test_a_point_is_drawn_where_it_projects(H, W):
    K = np.array([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1.0]])
    u, v, z = W // 3, H // 4, 12.0
    xyz = np.array([[(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]])
    img = np.full((H, W, 3), GREY, np.uint8)
    for outline in (False, True):
        out, n = overlay_points(img, K, np.eye(4), xyz, max_depth_m=40.0, outline=outline)
        assert n == 1
        r = point_radius(H, W)
        want = depth_colours(np.array([z]), 40.0)[0]
        np.testing.assert_array_equal(out[v, u], want)
        np.testing.assert_array_equal(out[v, u + r], want)  # the disc reaches r px out
        np.testing.assert_array_equal(out[v + H // 2, u + W // 2], [GREY] * 3)  # far away: untouched
        ring = out[v, u + r + 1]
        np.testing.assert_array_equal(ring, OUTLINE_RGB if outline else [GREY] * 3)
        assert (out != GREY).any(axis=2).sum() == disc_area(r + 1 if outline else r)
        np.testing.assert_array_equal(img, GREY)  # the input is not drawn on


def test_near_points_are_drawn_over_far_ones():
    H, W = 1080, 1920
    K = np.array([[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]])
    near, far = 4.0, 35.0
    # along the same ray, and a far point 2 px to the right (its disc partly under the near one)
    xyz = np.array([[0.0, 0.0, far], [0.0, 0.0, near], [2 * far / 1000, 0.0, far]])
    c_near, c_far = depth_colours(np.array([near, far]), 40.0)
    assert not np.array_equal(c_near, c_far)
    for order in ([0, 1, 2], [1, 0, 2], [2, 1, 0]):
        for outline in (False, True):
            out, n = overlay_points(np.zeros((H, W, 3), np.uint8), K, np.eye(4), xyz[order], outline=outline)
            assert n == 3
            np.testing.assert_array_equal(out[540, 960], c_near)
            np.testing.assert_array_equal(out[540, 961], c_near)  # inside both discs: the near one wins
            np.testing.assert_array_equal(out[540, 964], c_far)  # only the far disc


# -- per camera: prior | result -------------------------------------------------------------------------------------


def test_side_by_side_has_both_halves_and_they_differ_when_the_poses_do():
    rig = _rig(1920, 1080)
    frame = _frame(rig, _ring_cloud())
    T = rig.base_T(LID)
    moved = render_overlays(rig, frame, LID, _moved(T), T, cameras=["cam_front"]).pairs["cam_front"]
    same = render_overlays(rig, frame, LID, T, T, cameras=["cam_front"]).pairs["cam_front"]
    H, W = 1080, 1920
    assert moved.shape == same.shape and moved.dtype == np.uint8
    gap = moved.shape[1] - 2 * W
    assert 0 < gap <= 16  # two halves and a white border
    rows = np.flatnonzero((moved[:, W:W + gap] == 255).all(axis=(1, 2)))
    assert len(rows) == H and rows[-1] - rows[0] == H - 1  # the image rows: a caption above, a colour bar below
    top = rows[0]
    assert 20 < top < 200 and 20 < moved.shape[0] - H - top < 120
    for img in (moved, same):
        left, right = img[top:top + H, :W], img[top:top + H, W + gap:]
        assert _coloured(left).sum() > 1000 and _coloured(right).sum() > 1000
    left, right = slice(0, W), slice(W + gap, 2 * W + gap)
    img_rows = slice(top, top + H)
    assert not np.array_equal(moved[img_rows, left], moved[img_rows, right])
    np.testing.assert_array_equal(same[img_rows, left], same[img_rows, right])
    # the result half is the same whatever the prior; the captions differ (the change from the prior)
    np.testing.assert_array_equal(moved[img_rows, right], same[img_rows, right])
    assert not np.array_equal(moved[:top, right], same[:top, right])


def test_write_overlays_names_and_files(tmp_path):
    rig = _rig(256, 128)
    frame = _frame(rig, _ring_cloud(), skip=("cam_back",))  # a camera without an image is skipped
    T = rig.base_T(LID)
    names = write_overlays(tmp_path, rig, frame, LID, _moved(T), T)
    assert set(names) == {c.id for c in rig.cameras} - {"cam_back"} | {"_sheet"}
    assert names["cam_front"] == "overlay_lidar_top_cam_front.png" and names["_sheet"] == "overlays_lidar_top.png"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names.values())
    img = cv2.imread(str(tmp_path / names["cam_front"]))
    assert 2 * 256 < img.shape[1] <= 2 * 256 + 16 and img.shape[0] > 128
    sheet = cv2.imread(str(tmp_path / names["_sheet"]))
    assert sheet.shape[1] == 3 * TILE_W + 4 * 6  # 5 cameras: 3 in front, 2 behind (centred)


# -- the contact sheet ----------------------------------------------------------------------------------------------


def test_contact_sheet_of_1080p_cameras_has_fixed_width_tiles_with_visible_points():
    rig = _rig(1920, 1080)
    frame = _frame(rig, _ring_cloud())
    T = rig.base_T(LID)
    drawn = render_overlays(rig, frame, LID, _moved(T), T)
    sheet, boxes = drawn.sheet, drawn.tiles
    gap, panel_h = 6, round(1080 * TILE_W / 1920)
    assert sheet.shape[1] == 3 * TILE_W + 4 * gap
    assert set(boxes) == {c.id for c in rig.cameras}
    # arranged by azimuth: front row left to right, back row below
    by_pos = sorted(boxes, key=lambda c: (boxes[c][1], boxes[c][0]))
    assert by_pos == ["cam_front_left", "cam_front", "cam_front_right", "cam_back_left", "cam_back", "cam_back_right"]
    head = min(y for _, y, _, _ in boxes.values()) - gap
    assert 10 < head < 120 and sheet.shape[0] - max(y + h for _, y, _, h in boxes.values()) > 10  # title, colour bar
    xyz = frame.clouds[LID].xyz.astype(np.float64)
    K = rig.sensor("cam_front").intrinsics.K
    for cid, (x, y, w, h) in boxes.items():
        assert (w, h) == (TILE_W, 2 * panel_h + 2), cid
        _, n = overlay_points(np.zeros((1080, 1920, 3), np.uint8), K, np.linalg.inv(rig.base_T(cid)) @ T, xyz,
                              radius=0)
        assert n > 100, cid
        tile = sheet[y:y + h, x:x + w]
        for panel in (tile[:panel_h], tile[panel_h + 2:]):
            # every point a visible dot: 5 px (1 px radius at the tile's size), some overlapping
            assert _coloured(panel).sum() > 2.5 * n, (cid, _coloured(panel).sum(), n)
    # Shrinking a full-size drawing instead (the old way) leaves far fewer coloured pixels
    full, n = overlay_points(np.full((1080, 1920, 3), GREY, np.uint8), K,
                             np.linalg.inv(rig.base_T("cam_front")) @ T, xyz, radius=0)
    shrunk = cv2.resize(full, (TILE_W, panel_h), interpolation=cv2.INTER_AREA)
    x, y, w, h = boxes["cam_front"]
    result = sheet[y + panel_h + 2:y + h, x:x + w]
    assert _coloured(result).sum() > 4 * _coloured(shrunk).sum()


def test_points_land_on_the_same_scene_spot_in_the_tile():
    """A point drawn at the tile's scale sits where the full-size projection says, scaled."""
    rig = _rig(1920, 1080)
    T = rig.base_T(LID)
    # a point 10 m ahead of cam_front on its optical axis: pixel (cx, cy) = (960, 540) at full size
    p_lidar = np.linalg.inv(T) @ rig.base_T("cam_front") @ np.array([0.0, 0.0, 10.0, 1.0])
    frame = _frame(rig, np.array([[*p_lidar[:3], 0.5]], np.float32))
    drawn = render_overlays(rig, frame, LID, T, T, cameras=["cam_front"], outline=False)
    want = depth_colours(np.array([10.0]), 40.0)[0]
    pair = drawn.pairs["cam_front"]
    top = np.flatnonzero((pair[:, 1920] == 255).all(axis=1))[0]  # the first row of the images (under the caption)
    np.testing.assert_array_equal(pair[top + 540, 960], want)
    np.testing.assert_array_equal(pair[top + 540, 960 + 1920 + (pair.shape[1] - 2 * 1920)], want)
    x, y, _, h = drawn.tiles["cam_front"]
    s = TILE_W / 1920
    u, v = round((960 + 0.5) * s - 0.5), round((540 + 0.5) * s - 0.5)
    tile = drawn.sheet[y:y + h, x:x + TILE_W]
    np.testing.assert_array_equal(tile[v, u], want)
    np.testing.assert_array_equal(tile[v + h // 2 + 1, u], want)  # the result, below the prior
    assert _coloured(tile).sum() == 2 * 5  # one 5 px dot in each panel, nothing else coloured


# -- intensity ------------------------------------------------------------------------------------------------------


def test_rank_equalisation():
    np.testing.assert_allclose(rank_equalise(np.array([0.1, 0.5, 0.2])), [0.0, 1.0, 0.5])
    np.testing.assert_allclose(rank_equalise(np.array([3.0, 3.0, 3.0])), [0.5, 0.5, 0.5])  # ties share a rank
    np.testing.assert_allclose(rank_equalise(np.array([0.0, 0.0, 7.0, 9.0])), [1 / 6, 1 / 6, 2 / 3, 1.0])
    assert rank_equalise(np.zeros(0)).shape == (0,)
    x = np.random.default_rng(1).exponential(size=1000) ** 3  # skewed: equalised, it fills the range evenly
    q = rank_equalise(x)
    assert q.min() == 0 and q.max() == 1 and abs(np.median(q) - 0.5) < 0.01
    with pytest.raises(BadInputError):
        rank_equalise(np.array([1.0, np.nan]))


def test_intensity_colouring_is_the_same_for_0_1_and_0_255_scales():
    rig = _rig(640, 360)
    T = rig.base_T(LID)
    unit, byte = _ring_cloud(1.0), _ring_cloud(255.0)
    a = render_overlays(rig, _frame(rig, unit), LID, _moved(T), T, colour_by="intensity")
    b = render_overlays(rig, _frame(rig, byte), LID, _moved(T), T, colour_by="intensity")
    d = render_overlays(rig, _frame(rig, unit), LID, _moved(T), T, colour_by="depth")
    for cid in a.pairs:
        np.testing.assert_array_equal(a.pairs[cid], b.pairs[cid])
        assert _coloured(a.pairs[cid]).sum() > 1000
        assert not np.array_equal(a.pairs[cid], d.pairs[cid])
    np.testing.assert_array_equal(a.sheet, b.sheet)
    np.testing.assert_array_equal(intensity_colours(unit[:, 3]), intensity_colours(byte[:, 3]))
    # low intensities blue, high ones red
    lo, hi = intensity_colours(np.array([0.0, 1.0]))
    assert lo[2] > lo[0] and hi[0] > hi[2]
    # the colour of a point depends on its rank in the whole sweep, so prior and result colour it alike
    K = rig.sensor("cam_front").intrinsics.K
    out, _ = overlay_points(np.zeros((360, 640, 3), np.uint8), K, np.eye(4), np.array([[0, 0, 5.0], [0, 0, 9.0]]),
                            colour_by="intensity", intensity=np.array([200.0, 3.0]), radius=0)
    np.testing.assert_array_equal(out[180, 320], intensity_colours(np.array([200.0, 3.0]))[0])


# -- broken input ---------------------------------------------------------------------------------------------------


def test_broken_input_gives_clear_errors_or_documented_skips(tmp_path):
    rig = _rig(256, 128)
    T = rig.base_T(LID)
    pts = _ring_cloud()
    with pytest.raises(NotFoundError, match=r"no sweep of LiDAR 'lidar_nope'.*lidar_top"):
        write_overlays(tmp_path, rig, _frame(rig, pts), "lidar_nope", T, T)
    with pytest.raises(InsufficientDataError, match="empty"):
        write_overlays(tmp_path, rig, _frame(rig, np.zeros((0, 4), np.float32)), LID, T, T)
    with pytest.raises(BadInputError, match="colour_by"):
        write_overlays(tmp_path, rig, _frame(rig, pts), LID, T, T, colour_by="height")
    with pytest.raises(ShapeError, match="4x4"):
        write_overlays(tmp_path, rig, _frame(rig, pts), LID, T[:3], T)
    with pytest.raises(BadInputError, match="NaN"):
        write_overlays(tmp_path, rig, _frame(rig, pts), LID, T, np.full((4, 4), np.nan))
    with pytest.raises(BadInputError, match="tile_width"):
        write_overlays(tmp_path, rig, _frame(rig, pts), LID, T, T, tile_width=10)
    with pytest.raises(NotFoundError, match="cam_nope"):
        render_overlays(rig, _frame(rig, pts), LID, T, T, cameras=["cam_nope"])
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    # a frame with none of the rig's cameras: nothing to draw, no files
    none = _frame(rig, pts, skip=tuple(c.id for c in rig.cameras))
    assert write_overlays(tmp_path, rig, none, LID, T, T) == {} and list(tmp_path.iterdir()) == []
    # no point in any camera's view: drawn with 0 points in view, no crash
    behind = write_overlays(tmp_path, rig, _frame(rig, np.array([[0, 0, 80.0, 1]], np.float32)), LID, T, T)
    assert "_sheet" in behind
    with pytest.raises(ShapeError):
        overlay_points(np.zeros((8, 8, 3), np.uint8), np.eye(3), np.eye(4), np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="intensity"):
        overlay_points(np.zeros((8, 8, 3), np.uint8), np.eye(3), np.eye(4), np.zeros((4, 3)), colour_by="intensity")


def test_pose_change():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    deg, m = pose_change(_moved(T, 2.0, 0.1), T)
    assert deg == pytest.approx(2.0) and m == pytest.approx(0.1)


def test_a_moving_rigs_points_are_drawn_where_each_camera_saw_them():
    """Cameras that fire as the beam passes them, at 12 m/s: with the frame's motion in each view, the sweep's points
    land where the renderer's depth agrees with theirs far more often than through the rig's static poses."""
    from calibbev.geometry import se3_inverse
    from calibbev.overlays import camera_views
    from calibbev.sim.config import SimConfig
    from calibbev.sim.simulate import simulate

    rig = _rig(256, 128)
    frame = next(iter(simulate(rig, 1, 11, SimConfig(camera_trigger="azimuth", speed_mps=(12.0, 12.0),
                                                     keep_depth=True))))
    pts = frame.clouds[LID].points[:, :3].astype(np.float64)
    agree = {}
    for name, views in (("moved", camera_views(rig, frame, LID)), ("static", camera_views(rig, frame))):
        hit = total = 0
        for v in views:
            T = v.cam_T_rig @ rig.base_T(LID)
            pc = pts @ T[:3, :3].T + T[:3, 3]
            front = pc[:, 2] > 1.0
            u = np.round(v.K[0, 0] * pc[front, 0] / pc[front, 2] + v.K[0, 2]).astype(int)
            w = np.round(v.K[1, 1] * pc[front, 1] / pc[front, 2] + v.K[1, 2]).astype(int)
            z = pc[front, 2]
            inside = (u >= 0) & (w >= 0) & (u < 256) & (w < 128)
            depth = frame.meta["depth"][v.camera_id][w[inside], u[inside]]
            hit += int(np.sum(np.abs(depth - z[inside]) < 0.05 * z[inside]))
            total += int(inside.sum())
        agree[name] = hit / total
    moved = {v.camera_id: v.cam_T_rig for v in camera_views(rig, frame, LID)}
    back = [c for c, T in moved.items() if not np.allclose(T, se3_inverse(rig.base_T(c)))]
    assert len(back) >= 4  # the cameras away from the sweep carry a motion
    assert agree["moved"] > 0.85 and agree["moved"] > agree["static"] + 0.1, agree  # (measured 0.91 against 0.74)
