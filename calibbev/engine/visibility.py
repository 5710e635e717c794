"""What a camera can see of a sweep, and what in its image is the ego vehicle (the edge objective's masks).

- **Occlusion** (:func:`hidden`): the LiDAR and the camera sit apart, so the LiDAR sees contours the camera does not
  (over a car beside a roof-mounted LiDAR, behind a pole the camera is right behind). Such a sample projects onto a
  nearer surface in the image and can only vote for a wrong pose. A depth buffer of the whole sweep as the camera
  sees it (the nearest return per cell of ``cell_deg``) finds them: a sample farther than its cell's nearest return
  by a margin is hidden.
- **Near field** (:func:`near`): samples nearer to the camera than ``near_m`` — the ego vehicle's own body, a
  mounting bracket, a wall beside a parked car — are where the timing between the sensors, the rolling sweep and the
  parallax matter most, and any pixel error is an angle error many times over.
- **Ego vehicle in the image** (:func:`persistent_edges`): the hood, the camera housing, a bracket or lens dirt stay
  at the same pixels while the scene moves past. Edges found at the same place in most frames of a moving log are
  the ego vehicle's; left in the edge map they attract samples at every pose. They are removed before the distance
  transform. Only persistent edges connected to the image's border count (the far field and the focus of expansion
  also stay put in a forward drive), and a log where more than a few percent of the edges persist gets no mask at
  all (a slow or straight drive: nothing tells the vehicle from the scene). Errs towards no mask.
- **The rig's image mask** (:func:`image_mask`): what the persistence test cannot tell from lane lines, the rig can
  say: a camera's ``image_mask`` polygons mark pixels that are not the scene. Their edges are removed like the
  persistent ones, and a sample that projects into them at the prior does not vote for that camera.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import cv2
import numpy as np

from calibbev.image_edges import canny_edges
from calibbev.rig import Sensor

OCCLUSION_CELL_DEG = 0.6  # depth-buffer cell, about twice a 64-beam LiDAR's ring spacing
OCCLUSION_REL = 0.1  # a sample is hidden when it lies this share of the nearest return's range behind it ...
OCCLUSION_ABS_M = 0.3  # ... and at least this much
NEAR_FIELD_M = 1.5  # samples nearer to the camera than this do not vote
PERSISTENT_SHARE = 0.8  # an edge pixel found (within 1 px) in this share of the frames is the ego vehicle's ...
PERSISTENT_MIN_FRAMES = 4  # ... given at least this many frames ...
PERSISTENT_MAX_SHARE = 0.08  # ... unless this share of all edges persists (a scene that barely moves, or the far
# field and the lane lines of a straight drive: KITTI raw's slow traffic keeps 12 % of its edges; no mask then)
MAX_CLOUD_POINTS = 150_000  # returns of a sweep the depth buffer is built from (an even subset beyond)


def camera_points(c_T_l: np.ndarray, K: np.ndarray, xyz: np.ndarray, min_depth: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points ``xyz (N, 3)`` in the LiDAR frame seen from a pinhole camera: pixel ``u``, ``v``, depth ``z`` (N,) and
    the mask of those in front of it (``z > min_depth``)."""
    pc = xyz @ c_T_l[:3, :3].T + c_T_l[:3, 3]
    z = pc[:, 2]
    front = z > min_depth
    zs = np.where(front, z, 1.0)
    return K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2], z, front


def hidden(c_T_l: np.ndarray, K: np.ndarray, size: tuple[int, int], cloud: np.ndarray, samples: np.ndarray,
           cell_deg: float = OCCLUSION_CELL_DEG, rel: float = OCCLUSION_REL, abs_m: float = OCCLUSION_ABS_M,
           min_depth: float = 0.5) -> np.ndarray:
    """Per sample of ``samples (N, 3)`` (LiDAR frame): whether the camera (``c_T_l`` 4x4, ``K`` 3x3, image ``size``
    (W, H)) sees a return of ``cloud (P, 3)`` nearer than it in its depth-buffer cell (by ``rel`` of that range and
    at least ``abs_m``). Samples outside the image or behind the camera are not hidden (they are out of view)."""
    w, h = size
    cell = max(1.0, K[0, 0] * np.radians(cell_deg))
    nx, ny = int(np.ceil(w / cell)), int(np.ceil(h / cell))
    if len(cloud) > MAX_CLOUD_POINTS:
        cloud = cloud[np.linspace(0, len(cloud) - 1, MAX_CLOUD_POINTS).round().astype(np.int64)]
    u, v, z, front = camera_points(c_T_l, K, np.asarray(cloud, np.float64), min_depth)
    ok = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    zbuf = np.full(nx * ny, np.inf)
    key = (v[ok] // cell).astype(np.int64) * nx + (u[ok] // cell).astype(np.int64)
    np.minimum.at(zbuf, key, z[ok])
    su, sv, sz, sfront = camera_points(c_T_l, K, np.asarray(samples, np.float64), min_depth)
    sin = sfront & (su >= 0) & (sv >= 0) & (su < w) & (sv < h)
    out = np.zeros(len(samples), bool)
    if sin.any():
        near = zbuf[(sv[sin] // cell).astype(np.int64) * nx + (su[sin] // cell).astype(np.int64)]
        out[sin] = sz[sin] > near + np.maximum(abs_m, rel * near)
    return out


def near(c_T_l: np.ndarray, samples: np.ndarray, near_m: float = NEAR_FIELD_M) -> np.ndarray:
    """Per sample of ``samples (N, 3)`` (LiDAR frame): whether it lies within ``near_m`` of the camera (``c_T_l``)."""
    pc = np.asarray(samples, np.float64) @ c_T_l[:3, :3].T + c_T_l[:3, 3]
    return np.linalg.norm(pc, axis=1) < near_m


def persistent_edges(images: Sequence[np.ndarray], share: float = PERSISTENT_SHARE,
                     min_frames: int = PERSISTENT_MIN_FRAMES, max_share: float = PERSISTENT_MAX_SHARE
                     ) -> np.ndarray | None:
    """The ego vehicle's edges in one camera's images (same size, RGB or grey uint8): ``(H, W)`` bool of the pixels
    within 1 px of an edge in at least ``share`` of the frames, dilated by 2 px (the Canny response wanders by a
    pixel). None with fewer than ``min_frames`` images, when nothing persists, or when more than ``max_share`` of
    the edges persist (a scene that does not move)."""
    if len(images) < min_frames or len({im.shape[:2] for im in images}) != 1:
        return None
    count = np.zeros(images[0].shape[:2], np.int32)
    total = 0
    kernel = np.ones((3, 3), np.uint8)
    first = None
    for im in images:
        e = canny_edges(im)
        first = e > 0 if first is None else first
        total += int((e > 0).sum())
        count += cv2.dilate(e, kernel) > 0
    stay = count >= share * len(images)
    if not stay.any():
        return None
    mean_edges = total / len(images)
    if mean_edges == 0 or int((first & stay).sum()) > max_share * mean_edges:
        return None
    # the ego vehicle reaches the image's border; what persists inside it is the far field, not the vehicle
    grown = cv2.dilate(stay.astype(np.uint8), np.ones((5, 5), np.uint8))
    _, labels = cv2.connectedComponents(grown, connectivity=8)
    border = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    mask = np.isin(labels, border[border > 0])
    return mask if mask.any() else None


def image_mask(sensor: Sensor, size: tuple[int, int] | None = None) -> np.ndarray | None:
    """The camera's ``image_mask`` (rig polygons of pixels that are not the scene) as an ``(H, W)`` bool raster of
    its image, ``size = (W, H)`` (default: its intrinsics'); None when it has none. A pixel is masked when its centre
    lies inside a polygon or on its outline. Rasterised once per mask and size (the edge stage asks per frame and
    camera); the array is read-only."""
    if not sensor.image_mask or sensor.intrinsics is None:
        return None
    w, h = size or (sensor.intrinsics.width, sensor.intrinsics.height)
    polys = tuple(tuple(p) for p in sensor.image_mask)
    return _raster(polys, w / sensor.intrinsics.width, h / sensor.intrinsics.height, w, h)


@functools.lru_cache(maxsize=64)
def _raster(polys: tuple[tuple[tuple[float, float], ...], ...], sx: float, sy: float, w: int, h: int) -> np.ndarray:
    # fillPoly's fixed point (4 fractional bits) keeps sub-pixel vertices; pixel centres are at integers
    shift = 4
    pts = [np.round(np.asarray(p, np.float64) * [sx, sy] * (1 << shift)).astype(np.int32) for p in polys]
    raster = np.zeros((h, w), np.uint8)
    cv2.fillPoly(raster, pts, 1, lineType=cv2.LINE_8, shift=shift)
    out = raster.astype(bool)
    out.flags.writeable = False
    return out
