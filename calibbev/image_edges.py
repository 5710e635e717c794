"""Image edges for the edge objective (:mod:`calibbev.edge_align`): Canny edges, their distance transform, and a
pyramid of distance maps of the edges that cross the LiDAR's scan lines.

On a real image the Canny edges are dense (foliage, texture, reflections): the distance to the nearest edge is a few
pixels everywhere, so its gradient only pulls a LiDAR sample to whichever edge is beside it and the objective's basin
is as narrow as the edge spacing, whatever the robust scale (measured on the KITTI raw sequence: from 2° / 0.1 m the
full-resolution solve stays 1.9° / 0.16 m off, docs/RESULTS.md "Edge objective on real images"). Two things widen it:

- **A pyramid.** Edges found on the image reduced by 2, 4 and 8 are the scene's large structures; their distance
  maps (in the reduced image's pixels) pull samples from far away. The solver runs coarse to fine over them.
- **Orientation.** A LiDAR depth edge is a range jump between neighbours *along a ring*: it marks a contour the scan
  line crosses. Its image counterpart is an edge whose intensity gradient runs along the projected scan line. Edges
  parallel to the scan line (horizon, roof lines, road texture) cannot match such a sample and only make false
  minima, so the pyramid keeps the edges whose gradient lies within 45° of the scan line through their pixel. That
  direction comes from the LiDAR's spin axis in the camera frame (:func:`scan_tangent`): for a point ``X`` on the
  ring through a pixel, the ring's tangent is ``axis × X``, projected into the image. Any camera orientation works;
  where the axis points along the ray (a camera looking straight up or down) the direction is undefined and every
  edge is kept.

The full-resolution map keeps every edge: the fine scales need the horizontal structures too (they fix the pitch,
which crossing edges alone pin down poorly).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

#: Image reductions of the pyramid (the full-resolution map is level 1)
PYRAMID = (2, 4, 8)


def grey_of(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 grey level of an RGB (or grey) uint8 image."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def median_u8(grey: np.ndarray) -> float:
    """``np.median`` of a uint8 array, from its histogram (a partition of an HD image costs ten times more)."""
    c = np.cumsum(np.bincount(np.asarray(grey, np.uint8).ravel(), minlength=256))
    n = int(c[-1])
    if n == 0:
        return float("nan")
    lo = int(np.searchsorted(c, (n - 1) // 2 + 1))  # the ((n-1)//2)-th and (n//2)-th smallest (0-based)
    hi = int(np.searchsorted(c, n // 2 + 1))
    return (lo + hi) / 2


def canny_edges(image: np.ndarray) -> np.ndarray:
    """Canny edges ``(H, W)`` uint8 of an RGB (or grey) uint8 image, thresholds from the median grey level."""
    grey = cv2.GaussianBlur(grey_of(image), (3, 3), 0)
    v = median_u8(grey)
    return cv2.Canny(grey, max(0.0, 0.66 * v), min(255.0, 1.33 * v) + 1)


def distance_to(edges: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(H, W)`` float32 in pixels from each pixel to the nearest nonzero pixel of ``edges``."""
    return cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float32)


def reduced_K(K: np.ndarray, f: int) -> np.ndarray:
    """Pinhole ``K (3, 3)`` of the image reduced by ``f`` (pixel centres: ``u' = (u + 0.5) / f - 0.5``)."""
    Kf = np.array(K, np.float64, copy=True)
    Kf[:2, :2] /= f
    Kf[:2, 2] = (Kf[:2, 2] + 0.5) / f - 0.5
    return Kf


def scan_tangent(K: np.ndarray, shape: tuple[int, int], axis: np.ndarray) -> np.ndarray:
    """:func:`_scan_tangent`, cached: a camera's frames share it (read-only; a few entries, each ``H x W x 2``
    float32)."""
    Kc = np.asarray(K, np.float64)
    a = np.asarray(axis, np.float64)
    return _scan_tangent_cached((float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2])),
                                (int(shape[0]), int(shape[1])), (float(a[0]), float(a[1]), float(a[2])))


@functools.lru_cache(maxsize=48)
def _scan_tangent_cached(f_c: tuple[float, float, float, float], shape: tuple[int, int],
                         axis: tuple[float, float, float]) -> np.ndarray:
    fx, fy, cx, cy = f_c
    out = _scan_tangent(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), shape, np.array(axis))
    out.setflags(write=False)
    return out


def _scan_tangent(K: np.ndarray, shape: tuple[int, int], axis: np.ndarray) -> np.ndarray:
    """Unit image direction ``(H, W, 2)`` (du, dv) of the LiDAR scan line through each pixel of a pinhole camera
    ``K (3, 3)`` of size ``shape`` (H, W), for a LiDAR whose spin axis is ``axis (3,)`` in the camera frame; zero
    where the direction is undefined (the axis along the pixel's ray).

    For the ray ``r = K⁻¹ (u, v, 1)`` the ring's tangent is ``t = axis × r`` (the LiDAR's offset from the camera is
    negligible against the range); its image direction is the projection's derivative along ``t``:
    ``(fx (t_x r_z - r_x t_z), fy (t_y r_z - r_y t_z)) / r_z²``.
    """
    h, w = shape
    a = np.asarray(axis, np.float64)
    a = a / max(float(np.linalg.norm(a)), 1e-12)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rx, ry = (u - cx) / fx, (v - cy) / fy  # r = (rx, ry, 1)
    tx = a[1] - a[2] * ry
    ty = a[2] * rx - a[0]
    tz = a[0] * ry - a[1] * rx
    du = fx * (tx - rx * tz)
    dv = fy * (ty - ry * tz)
    n = np.hypot(du, dv)
    # the tangent's size relative to the ray's: near 0 where the axis runs along the ray
    rel = np.sqrt(tx * tx + ty * ty + tz * tz) / np.sqrt(rx * rx + ry * ry + 1.0)
    ok = (rel > 0.05) & (n > 1e-12)
    out = np.zeros((h, w, 2), np.float32)
    out[..., 0] = np.where(ok, du / np.maximum(n, 1e-12), 0.0)
    out[..., 1] = np.where(ok, dv / np.maximum(n, 1e-12), 0.0)
    return out


def crossing_edges(image: np.ndarray, K: np.ndarray, axis: np.ndarray | None) -> np.ndarray:
    """Canny edges ``(H, W)`` uint8 of ``image`` whose intensity gradient lies within 45° of the scan line through
    their pixel (:func:`scan_tangent`; every edge where that is undefined, or with no ``axis``)."""
    edges = canny_edges(image)
    if axis is None:
        return edges
    g = cv2.GaussianBlur(grey_of(image), (3, 3), 0).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    t = scan_tangent(K, edges.shape, axis)
    along = np.abs(gx * t[..., 0] + gy * t[..., 1])
    across = np.abs(gx * t[..., 1] - gy * t[..., 0])
    undefined = (t[..., 0] == 0) & (t[..., 1] == 0)
    return np.where((edges > 0) & ((along >= across) | undefined), edges, 0).astype(np.uint8)


@dataclass
class EdgeMap:
    """Distance to the nearest image edge: ``dist (H, W)`` float32 in pixels (every Canny edge, full resolution),
    and ``levels``: reduction ``f`` -> ``(H / f, W / f)`` float32 distance, in the reduced image's pixels, to the
    edges of the reduced image that cross the scan lines (see the module doc)."""

    dist: np.ndarray
    levels: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.dist.shape  # type: ignore[return-value]

    def level(self, f: int) -> np.ndarray:
        """The distance map of reduction ``f`` (1: ``dist``). A map built without that level gets the full map
        reduced (area average, in the reduced pixels): a smooth stand-in without the orientation filter."""
        if f == 1:
            return self.dist
        if f not in self.levels:
            h, w = self.dist.shape
            small = cv2.resize(self.dist[: max(h // f, 1) * f, : max(w // f, 1) * f], (max(w // f, 1), max(h // f, 1)),
                               interpolation=cv2.INTER_AREA)
            self.levels[f] = (small / f).astype(np.float32)
        return self.levels[f]


def edge_map(image: np.ndarray, K: np.ndarray | None = None, axis: np.ndarray | None = None,
             reductions: tuple[int, ...] = PYRAMID, ignore: np.ndarray | None = None) -> EdgeMap:
    """The :class:`EdgeMap` of an (undistorted) RGB or grey uint8 ``image``. With the camera's ``K (3, 3)`` and the
    LiDAR's spin ``axis (3,)`` in the camera frame, the pyramid levels (``reductions``) hold the crossing edges
    only; without them, every edge of the reduced image. ``ignore (H, W)`` bool: pixels whose edges do not count
    (the ego vehicle, :func:`calibbev.engine.visibility.persistent_edges`); a reduced pixel is ignored when any of
    its pixels is."""
    edges = canny_edges(image)
    if ignore is not None:
        edges[ignore] = 0
    full = distance_to(edges)
    levels: dict[int, np.ndarray] = {}
    h, w = full.shape
    for f in reductions:
        if min(h // f, w // f) < 8:
            continue
        # cropped to a multiple of f so that the reduction is exactly f (reduced_K); at most f - 1 pixels go
        small = cv2.resize(image[: h // f * f, : w // f * f], (w // f, h // f), interpolation=cv2.INTER_AREA)
        Kf = None if K is None else reduced_K(K, f)
        e = crossing_edges(small, Kf, axis) if Kf is not None else canny_edges(small)
        if ignore is not None:
            cut = ignore[: h // f * f, : w // f * f].astype(np.float32)
            e[cv2.resize(cut, (w // f, h // f), interpolation=cv2.INTER_AREA) > 0] = 0
        levels[f] = distance_to(e)
    return EdgeMap(full, levels)
