"""Drawing shared by the simulator preview and the calibration overlays: LiDAR points coloured by depth or intensity
on images, labels and colour bars scaled with the image, tiles, and the surround camera layout.

Points are filled discs whose radius grows with the image (:func:`point_radius`: 1 px per 500 px of the shorter
side, at least 1), drawn with a z-buffer so that, where discs overlap, the nearest point is on top; an optional dark
outline (drawn under every disc) keeps them visible on bright and on dark backgrounds. Draw points at the size the
image is shown at (:func:`scale_intrinsics` for a resized image): shrinking an image with drawn points erases them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from calibbev.errors import BadInputError, ShapeError
from calibbev.rig import Rig, Sensor

COLOUR_BY: tuple[str, ...] = ("depth", "intensity")
#: Shorter image side (px) per pixel of dot radius.
PX_PER_RADIUS = 500
OUTLINE_RGB = (16, 16, 16)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _camera_azimuth(rig: Rig, cam: Sensor) -> float:
    """Azimuth (deg, in (-180, 180]) of the camera's optical axis in the rig frame."""
    z = rig.base_T(cam.id)[:3, 2]
    return math.degrees(math.atan2(z[1], z[0]))


def camera_layout(rig: Rig, cam_ids: list[str]) -> list[list[str]]:
    """Rows of camera ids: front-facing cameras left to right on top, rear-facing ones below (back-left first), the way
    surround-view sheets are usually drawn. Three or fewer cameras make one row."""
    cams = [rig.sensor(c) for c in cam_ids]
    az = {c.id: _camera_azimuth(rig, c) for c in cams}
    if len(cams) <= 3:
        return [sorted(az, key=lambda c: -az[c])]
    front = sorted((c for c in az if abs(az[c]) <= 90), key=lambda c: -az[c])
    back = sorted((c for c in az if abs(az[c]) > 90), key=lambda c: az[c] % 360)
    return [r for r in (front, back) if r]


# -- sizes ---------------------------------------------------------------------------------------------------------


def point_radius(height: int, width: int) -> int:
    """Dot radius (px) for an image of ``height x width``: ``round(min(height, width) / 500)``, at least 1
    (1 px up to 749 px, 2 px at 1080p, 4 px at 2160p)."""
    return max(1, round(min(height, width) / PX_PER_RADIUS))


def text_scale(height: int, width: int) -> float:
    """OpenCV font scale for labels on an image of ``height x width``: grows with the image's size (about 1.3 at
    1920x1080, the 0.5 minimum below about 600x300), so that labels stay legible when the image is shown whole."""
    return max(0.5, math.sqrt(height * width) / 1100.0)


def _thickness(scale: float) -> int:
    return max(1, round(scale * 1.6))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of the same camera after resizing its image by ``sx`` (width) and ``sy`` (height), pixel areas
    preserved (``u' = (u + 0.5) sx - 0.5``, as :func:`cv2.resize` maps pixels)."""
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def fit_height(img: np.ndarray, h: int) -> np.ndarray:
    w = max(1, round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < img.shape[0] else cv2.INTER_LINEAR)


def fit_width(img: np.ndarray, w: int) -> np.ndarray:
    h = max(1, round(img.shape[0] * w / img.shape[1]))
    if (h, w) == img.shape[:2]:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR)


# -- colours -------------------------------------------------------------------------------------------------------


def _turbo(v: np.ndarray) -> np.ndarray:
    """``(n, 3)`` uint8 RGB of ``v (n,)`` in [0, 1] on the turbo map."""
    u8 = np.clip(np.asarray(v, np.float64) * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(u8, cv2.COLORMAP_TURBO).reshape(-1, 3)[:, ::-1]


def depth_colours(depth: np.ndarray, max_depth_m: float, colour_map: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """``(n, 3)`` uint8 RGB colours of depths ``(n,)`` on an OpenCV colour map over 0..``max_depth_m`` (turbo: near
    = blue ... far = red)."""
    v = np.clip(depth / max_depth_m * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(v, colour_map).reshape(-1, 3)[:, ::-1]


def rank_equalise(values: np.ndarray) -> np.ndarray:
    """Each value's mid-rank in ``values (n,)`` as a fraction in [0, 1] (equal values share one), so that any scale
    (a vendor's 0-1, 0-255 or 0-65535 intensity, with any distribution) fills the colour map evenly."""
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        return np.zeros(0)
    if not np.isfinite(v).all():
        raise BadInputError("intensities contain NaN or infinite values")
    _, inv, cnt = np.unique(v, return_inverse=True, return_counts=True)
    mid = np.cumsum(cnt) - (cnt + 1) / 2.0  # mid-rank of each distinct value, 0 .. n-1
    return mid[inv.reshape(-1)] / max(1, v.size - 1)


def intensity_colours(intensity: np.ndarray) -> np.ndarray:
    """``(n, 3)`` uint8 RGB colours of intensities ``(n,)`` on the turbo map, equalised by rank (low = blue)."""
    return _turbo(rank_equalise(intensity))


# -- points --------------------------------------------------------------------------------------------------------


def _disc(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets of a filled disc of ``radius`` px: the pixels with ``dr² + dc² < r (r + 1)`` (0: one
    pixel, 1: a 5 px plus, 2: 21 px, 3: 37 px)."""
    d = np.arange(-radius, radius + 1)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    m = (dr**2 + dc**2 < radius * (radius + 1)) | ((dr == 0) & (dc == 0))
    return dr[m], dc[m]


def disc_area(radius: int) -> int:
    """Pixels in a dot of ``radius`` (:func:`draw_points`)."""
    return len(_disc(radius)[0])


#: ``outline=None`` draws outlines when the dots cover less than this share of the image (sparse clouds: they stand
#: out against the background); on dense clouds outlines would hide the image between the points.
AUTO_OUTLINE_COVER = 0.2


def draw_points(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, colours: np.ndarray,
                radius: int, outline: bool = False) -> None:
    """Draw discs of ``radius`` px centred at integer pixels ``(rows, cols)`` into ``image (H, W, 3)`` in place.

    Where discs overlap the nearest (smallest ``depth``) wins, the painter's algorithm of drawing far points first,
    done with a z-buffer. With ``outline`` every disc gets a 1 px dark ring that lies under all discs: it shows where
    points border the image, not between points."""
    if not (image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8 and image.flags.c_contiguous):
        raise ShapeError(f"image must be a contiguous (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    n = len(rows)
    if n == 0:
        return
    H, W = image.shape[:2]
    order = np.argsort(depth, kind="stable")  # rank 0 = nearest
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    fr, fc = _disc(radius)
    layers = [(fr, fc, 0)]
    if outline:
        orr, occ = _disc(radius + 1)
        ring = ~np.isin(orr * 10_000 + occ, fr * 10_000 + fc)
        layers.append((orr[ring], occ[ring], 1))
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    stride = 2 * n
    parts = []
    for dr, dc, layer in layers:
        rr = rows[None, :] + dr[:, None]
        cc = cols[None, :] + dc[:, None]
        ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
        key = np.broadcast_to(rank[None, :] + layer * n, rr.shape)
        parts.append((rr * W + cc)[ok] * stride + key[ok])
    comp = np.concatenate(parts)
    comp.sort()
    pix = comp // stride
    first = np.ones(len(comp), bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, key = pix[first], comp[first] % stride
    flat = image.reshape(-1, 3)
    fill = key < n
    flat[pix[fill]] = np.asarray(colours, np.uint8)[order[key[fill]]]
    flat[pix[~fill]] = OUTLINE_RGB


def project(K: np.ndarray, cam_T_lidar: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`calibbev.geometry.project_points` in numpy (float64; the torch round trip costs more than the maths
    for one image): ``xyz (N, 3)`` in the LiDAR frame through ``cam_T_lidar (4, 4)`` and ``K (3, 3)`` to
    ``uv (N, 2)``, ``depth (N,)`` and ``front (N,)`` (depth above 1 mm; mask ``uv`` with it)."""
    if K.shape != (3, 3) or cam_T_lidar.shape != (4, 4):
        raise ShapeError(f"K must be 3x3 and cam_T_lidar 4x4, got {K.shape} and {cam_T_lidar.shape}")
    cam = xyz.astype(np.float64) @ cam_T_lidar[:3, :3].T + cam_T_lidar[:3, 3]
    depth = cam[:, 2]
    front = depth > 1e-3
    uvw = cam @ K.T
    uv = uvw[:, :2] / np.where(front, depth, 1e-3)[:, None]
    return uv, depth, front


def in_image(uv: np.ndarray, front: np.ndarray, width: int, height: int) -> np.ndarray:
    """Indices of the points ``uv (N, 2)`` (pixel coordinates, pixel centres at integers) in front of the camera
    (``front (N,)``) whose nearest pixel lies in a ``width x height`` image: the one rule for "in view" of the
    overlays and the review log."""
    c = np.round(uv[:, 0])
    r = np.round(uv[:, 1])
    return np.flatnonzero(front & (c >= 0) & (c < width) & (r >= 0) & (r < height))


def overlay_points(image: np.ndarray, K: np.ndarray, cam_T_lidar: np.ndarray, xyz_lidar: np.ndarray,
                   max_depth_m: float = 40.0, radius: int | None = None, *, colour_by: str = "depth",
                   intensity: np.ndarray | None = None, outline: bool | None = False) -> tuple[np.ndarray, int]:
    """Draw points ``(P, 3)`` (LiDAR frame) into a copy of ``image (H, W, 3)``; return it and the number drawn (the
    points in front of the camera whose centre falls in the image).

    ``radius``: dot radius in px (0 = single pixels); ``None`` = :func:`point_radius` of the image. ``colour_by``:
    ``"depth"`` (turbo over 0..``max_depth_m``) or ``"intensity"`` (``intensity (P,)`` required; equalised by rank
    over all ``P`` points, so two calls with the same cloud colour a point alike). ``outline``: a dark 1 px outline;
    ``None``: when the dots cover less than :data:`AUTO_OUTLINE_COVER` of the image."""
    if colour_by not in COLOUR_BY:
        raise BadInputError(f"colour_by must be one of {', '.join(COLOUR_BY)}, got {colour_by!r}")
    xyz = np.asarray(xyz_lidar)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ShapeError(f"xyz_lidar must have shape (P, 3), got {xyz.shape}")
    if colour_by == "intensity":
        if intensity is None or np.asarray(intensity).shape != (len(xyz),):
            got = None if intensity is None else np.asarray(intensity).shape
            raise ShapeError(f"colour_by='intensity' needs intensity of shape ({len(xyz)},), got {got}")
    if max_depth_m <= 0:
        raise BadInputError(f"max_depth_m must be positive, got {max_depth_m}")
    out = np.ascontiguousarray(image).copy()
    H, W = image.shape[:2]
    r_px = point_radius(H, W) if radius is None else int(radius)
    if r_px < 0:
        raise BadInputError(f"radius must be >= 0, got {radius}")
    if len(xyz) == 0:
        return out, 0
    uv, depth, front = project(np.asarray(K, np.float64), np.asarray(cam_T_lidar, np.float64), xyz)
    c = np.round(uv[:, 0]).astype(np.int64)
    r = np.round(uv[:, 1]).astype(np.int64)
    ok = in_image(uv, front, W, H)
    if colour_by == "depth":
        col = depth_colours(depth[ok], max_depth_m)
    else:
        col = intensity_colours(np.asarray(intensity))[ok]
    if outline is None:
        outline = len(ok) * disc_area(r_px) < AUTO_OUTLINE_COVER * H * W
    draw_points(out, r[ok], c[ok], depth[ok], col, r_px, outline)
    return out, len(ok)


# -- text ----------------------------------------------------------------------------------------------------------


def _line_height(scale: float) -> int:
    (_, h), base = cv2.getTextSize("Ag", FONT, scale, _thickness(scale))
    return h + base + max(2, round(6 * scale))


def _pad(scale: float) -> int:
    return max(3, round(6 * scale))


def text_width(text: str, scale: float) -> int:
    """Width (px) of one line of ``text`` at ``scale``."""
    return cv2.getTextSize(text, FONT, scale, _thickness(scale))[0][0]


def text_height(scale: float, lines: int = 1) -> int:
    """The box height :func:`label` uses for ``lines`` lines at ``scale``."""
    return _line_height(scale) * lines + _pad(scale)


def label(img: np.ndarray, text: str, *, scale: float | None = None, origin: tuple[int, int] = (0, 0),
          fg: tuple[int, int, int] = (255, 255, 255), bg: tuple[int, int, int] | None = (0, 0, 0)) -> int:
    """Write ``text`` (lines split at ``\\n``) into ``img`` in place, from ``origin`` (x, y: top-left of the box) on
    a ``bg`` box (``None``: no box). ``scale`` defaults to :func:`text_scale` of the image, made smaller (down to
    0.3) where the longest line would not fit the width. Returns the box height."""
    lines = text.split("\n")
    x0, y0 = origin
    if scale is None:
        s = text_scale(*img.shape[:2])
        widest = max(text_width(t, s) for t in lines) + 2 * _pad(s)
        room = img.shape[1] - x0
        if widest > room:
            s = max(0.3, s * room / widest)
    else:
        s = scale
    th = _thickness(s)
    line_h, pad = _line_height(s), _pad(s)
    (_, cap), _ = cv2.getTextSize("Ag", FONT, s, th)
    box_w = max(text_width(t, s) for t in lines) + 2 * pad
    box_h = line_h * len(lines) + pad
    if bg is not None:
        cv2.rectangle(img, (x0, y0), (min(img.shape[1] - 1, x0 + box_w), min(img.shape[0] - 1, y0 + box_h)), bg, -1)
    for i, t in enumerate(lines):
        cv2.putText(img, t, (x0 + pad, y0 + pad + i * line_h + cap), FONT, s, fg, th, cv2.LINE_AA)
    return box_h


def wrap(parts: list[str], width: int, scale: float, sep: str = "  |  ") -> str:
    """``parts`` joined by ``sep`` into lines (``\\n``) no wider than ``width`` px at ``scale`` where possible."""
    lines: list[str] = []
    for p in parts:
        if lines and text_width(lines[-1] + sep + p, scale) + 2 * _pad(scale) <= width:
            lines[-1] += sep + p
        else:
            lines.append(p)
    return "\n".join(lines)


def colour_bar(width: int, colour_by: str = "depth", max_depth_m: float = 40.0, *, scale: float = 0.5) -> np.ndarray:
    """A dark ``(h, width, 3)`` strip: what the colours mean, the turbo ramp and its range (``0 m`` .. ``max_depth_m``
    for depth, ``low`` .. ``high`` rank for intensity)."""
    if colour_by not in COLOUR_BY:
        raise BadInputError(f"colour_by must be one of {', '.join(COLOUR_BY)}, got {colour_by!r}")
    th = _thickness(scale)
    h = text_height(scale)
    bar = np.full((h, width, 3), 24, np.uint8)
    if colour_by == "depth":
        title, lo, hi = "colour = depth", "0 m", f"{max_depth_m:g} m+"
    else:
        title, lo, hi = "colour = intensity (rank)", "low", "high"
    pad = max(4, round(8 * scale))
    (tw, tx_h), _ = cv2.getTextSize(title, FONT, scale, th)
    (lw, _), _ = cv2.getTextSize(lo, FONT, scale, th)
    (hw, _), _ = cv2.getTextSize(hi, FONT, scale, th)
    y = (h + tx_h) // 2
    x = pad
    cv2.putText(bar, title, (x, y), FONT, scale, (255, 255, 255), th, cv2.LINE_AA)
    x += tw + 2 * pad
    cv2.putText(bar, lo, (x, y), FONT, scale, (255, 255, 255), th, cv2.LINE_AA)
    x0 = x + lw + pad
    x1 = width - hw - 2 * pad
    if x1 - x0 >= 8:
        bar[h // 4:h - h // 4, x0:x1] = _turbo(np.linspace(0, 1, x1 - x0))[None]
        cv2.putText(bar, hi, (x1 + pad, y), FONT, scale, (255, 255, 255), th, cv2.LINE_AA)
    return bar
