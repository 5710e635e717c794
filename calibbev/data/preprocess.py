"""The paper's image crops and resizes, with the intrinsics updated to match, and seeded point sampling.

Pixel convention (the one :func:`calibbev.geometry.project_points` and ``image[row, col]`` indexing use): pixel
``(u, v) = (col, row)`` and pixel **centres** sit at integer coordinates, so pixel ``(0, 0)`` covers
``[-0.5, 0.5) x [-0.5, 0.5)``.

One image goes through three steps (:class:`CropSpec`):

1. drop the top ``top`` rows (sky):                 ``v' = v - top``
2. resize by ``scale`` (OpenCV ``INTER_AREA`` when shrinking). The output size is ``round(W * scale)`` x
   ``round((H - top) * scale)``, so the actual per-axis factors are ``sx = W' / W`` and ``sy = H' / (H - top)``.
   ``cv2.resize`` maps destination pixel ``x`` to source ``(x + 0.5) / s - 0.5``, i.e. ``u' = (u + 0.5) sx - 0.5``.
3. crop an ``out_h x out_w`` window at ``(x0, y0)`` of the resized image: ``u' = u - x0``, ``v' = v - y0``. Centre
   crop (inference) takes ``x0 = floor((W' - out_w) / 2)``; random crop (training) draws ``x0`` uniformly from the
   integers ``0 .. W' - out_w`` with a seeded generator (same for ``y0``). When the resized image is smaller than the
   window in a dimension, the offset is negative and the missing pixels are zero (reported in :class:`CropInfo`),
   instead of failing.

As one matrix on homogeneous pixels, ``K_out = A @ K`` with
``A = [[sx, 0, 0.5 sx - 0.5 - x0], [0, sy, (0.5 - top) sy - 0.5 - y0], [0, 0, 1]]``
(:func:`crop_matrix`), i.e. ``fx' = fx sx``, ``cx' = (cx + 0.5) sx - 0.5 - x0``,
``cy' = (cy - top + 0.5) sy - 0.5 - y0``.

Distorted cameras (``plumb_bob`` / ``equidistant`` with non-zero ``D``) are undistorted to the same ``K`` first
(:func:`undistort`), so everything after it is pinhole.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from calibbev.data.frame import Frame
from calibbev.errors import BadInputError, InsufficientDataError, NotFoundError, ShapeError
from calibbev.rig import Intrinsics, Rig

CropMode = Literal["center", "random"]


@dataclass(frozen=True)
class CropSpec:
    """Drop ``top`` rows, resize by ``scale``, crop ``out_h x out_w`` (see the module docstring)."""

    top: int  # rows dropped from the top of the original image
    scale: float  # resize factor applied after dropping the rows
    out_h: int  # output height (pixels)
    out_w: int  # output width (pixels)

    def __post_init__(self) -> None:
        if self.top < 0 or not (math.isfinite(self.scale) and self.scale > 0) or self.out_h < 1 or self.out_w < 1:
            raise BadInputError(f"invalid CropSpec {self}: need top >= 0, scale > 0, out_h, out_w >= 1")


#: The paper's settings (KITTI 160x512, nuScenes 160x320) and the synthetic rig's (640x320 images -> 320x160).
CROP_PRESETS: dict[str, CropSpec] = {
    "kitti": CropSpec(top=50, scale=0.5, out_h=160, out_w=512),
    "nuscenes": CropSpec(top=100, scale=0.2, out_h=160, out_w=320),
    "synthetic": CropSpec(top=0, scale=0.5, out_h=160, out_w=320),
}


def get_crop_spec(spec: CropSpec | str) -> CropSpec:
    """A :class:`CropSpec` or the name of a preset in :data:`CROP_PRESETS`."""
    if isinstance(spec, CropSpec):
        return spec
    try:
        return CROP_PRESETS[spec]
    except KeyError:
        raise BadInputError(f"unknown crop preset {spec!r}; expected one of {', '.join(CROP_PRESETS)}") from None


def spec_for_size(width: int, height: int, out: tuple[int, int] = (160, 320), top_fraction: float = 0.11) -> CropSpec:
    """A crop spec for an arbitrary ``width x height`` camera and output ``out = (out_h, out_w)``.

    Drops ``top = round(top_fraction * height)`` rows (nuScenes' 100 of 900 is 0.11, KITTI's 50 of 375 is 0.13), then
    picks the smallest scale at which the remaining image covers the output in both dimensions,
    ``scale = max(out_h / (height - top), out_w / width)``, so the crop never needs padding and discards as little as
    possible (the longer dimension is cropped). For nuScenes' 1600x900 and (160, 320) this gives the paper's preset
    exactly (top 100, scale 0.2).
    """
    out_h, out_w = out
    if width < 1 or height < 1 or out_h < 1 or out_w < 1:
        raise BadInputError(f"spec_for_size: sizes must be positive, got {width}x{height} -> {out}")
    if not 0.0 <= top_fraction < 1.0:
        raise BadInputError(f"top_fraction must be in [0, 1), got {top_fraction}")
    top = min(_round(top_fraction * height), height - 1)
    scale = max(out_h / (height - top), out_w / width)
    return CropSpec(top=top, scale=scale, out_h=out_h, out_w=out_w)


def crop_for_image(preset: str | None, out: tuple[int, int], width: int, height: int) -> CropSpec:
    """The crop a network trained with crop preset ``preset`` (None: none) and input ``out = (out_h, out_w)`` uses
    on a ``width x height`` image: the preset when its output is ``out`` and the image covers it, else
    :func:`spec_for_size`. Training and inference both take this, so a frame is cropped alike in both."""
    p = CROP_PRESETS.get(preset or "")
    if p is not None and (p.out_h, p.out_w) == tuple(out):
        if round(width * p.scale) >= out[1] and round((height - p.top) * p.scale) >= out[0]:
            return p
    return spec_for_size(width, height, out=out)


@dataclass(frozen=True)
class CropInfo:
    """What :func:`preprocess_image` did: rows dropped, actual scales, resized size, crop offset and padding."""

    top: int
    scale_x: float  # resized width / original width
    scale_y: float  # resized height / (original height - top)
    scaled_w: int
    scaled_h: int
    x0: int  # left column of the crop window in the resized image (negative: zero padding on the left)
    y0: int  # top row of the crop window in the resized image (negative: zero padding on top)
    pad: tuple[int, int, int, int]  # zero pixels added (left, top, right, bottom)

    @property
    def padded(self) -> bool:
        return any(self.pad)


def crop_matrix(info: CropInfo) -> np.ndarray:
    """``A (3, 3)``: maps homogeneous pixel coordinates of the original image to those of the output
    (``K_out = A @ K``)."""
    sx, sy = info.scale_x, info.scale_y
    return np.array([
        [sx, 0.0, 0.5 * sx - 0.5 - info.x0],
        [0.0, sy, (0.5 - info.top) * sy - 0.5 - info.y0],
        [0.0, 0.0, 1.0],
    ])


def _round(x: float) -> int:
    return math.floor(x + 0.5)


def _offset(size: int, out: int, mode: CropMode, rng: np.random.Generator | None) -> int:
    slack = size - out
    if mode == "center":
        return slack // 2  # floor, also for negative slack (then the padding is split, one more on the left/top)
    assert rng is not None
    return int(rng.integers(min(0, slack), max(0, slack) + 1))


def _check_image(image: np.ndarray, name: str = "image") -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        got = f"{image.shape} {image.dtype}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ShapeError(f"{name} must be an (H, W, 3) uint8 array, got {got}")


def preprocess_image(
    image: np.ndarray,
    K: np.ndarray,
    spec: CropSpec | str,
    mode: CropMode = "center",
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, CropInfo]:
    """Drop rows, resize and crop one image, and move its intrinsics along.

    Args:
        image: ``(H, W, 3) uint8``.
        K: ``(3, 3)`` intrinsics of ``image`` (pinhole; undistort first).
        spec: a :class:`CropSpec` or preset name.
        mode: ``"center"`` (inference) or ``"random"`` (training; needs ``rng``).
        rng: a ``numpy.random.Generator`` for the random crop offset.

    Returns:
        ``image_out (out_h, out_w, 3) uint8``, ``K_out (3, 3) float64`` and a :class:`CropInfo`.
    """
    _check_image(image)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ShapeError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    spec = get_crop_spec(spec)
    if mode not in ("center", "random"):
        raise BadInputError(f"mode must be 'center' or 'random', got {mode!r}")
    if mode == "random" and rng is None:
        raise BadInputError("mode='random' needs a seeded numpy Generator (rng)")
    H, W = image.shape[:2]
    if spec.top >= H:
        raise BadInputError(f"crop drops {spec.top} top rows but the image has only {H}")
    img = image[spec.top :]
    h0 = H - spec.top
    new_w, new_h = max(1, _round(W * spec.scale)), max(1, _round(h0 * spec.scale))
    if (new_w, new_h) != (W, h0):
        interp = cv2.INTER_AREA if new_w < W and new_h < h0 else cv2.INTER_LINEAR
        img = cv2.resize(img, (new_w, new_h), interpolation=interp)
    sx, sy = new_w / W, new_h / h0
    x0 = _offset(new_w, spec.out_w, mode, rng)
    y0 = _offset(new_h, spec.out_h, mode, rng)
    out = np.zeros((spec.out_h, spec.out_w, 3), dtype=np.uint8)
    xs, xe = max(x0, 0), min(x0 + spec.out_w, new_w)
    ys, ye = max(y0, 0), min(y0 + spec.out_h, new_h)
    out[ys - y0 : ye - y0, xs - x0 : xe - x0] = img[ys:ye, xs:xe]
    pad = (max(0, -x0), max(0, -y0), max(0, x0 + spec.out_w - new_w), max(0, y0 + spec.out_h - new_h))
    info = CropInfo(top=spec.top, scale_x=sx, scale_y=sy, scaled_w=new_w, scaled_h=new_h, x0=x0, y0=y0, pad=pad)
    return out, crop_matrix(info) @ K, info


# ----------------------------------------------------------------------------------------------------------------------
# Undistortion
# ----------------------------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def _undistort_maps(intrinsics_json: str) -> tuple[np.ndarray, np.ndarray]:
    intr = Intrinsics.model_validate_json(intrinsics_json)
    K = intr.K
    D = np.asarray(intr.D, dtype=np.float64)
    size = (intr.width, intr.height)
    if intr.distortion_model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), K, size, cv2.CV_16SC2)
    return cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_16SC2)


def undistort(image: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Undistort ``image (H, W, 3) uint8`` to the pinhole camera with the same ``K`` (OpenCV ``plumb_bob`` =
    radial-tangential, ``equidistant`` = fisheye model). Returns the image itself when there is no distortion.
    Pixels that map outside the source are black. The remap tables are cached per intrinsics."""
    _check_image(image)
    if not intrinsics.is_distorted:
        return image
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ShapeError(f"image is {image.shape[1]}x{image.shape[0]}, the intrinsics say "
                         f"{intrinsics.width}x{intrinsics.height}")
    m1, m2 = _undistort_maps(intrinsics.model_dump_json())
    return cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@functools.lru_cache(maxsize=32)
def _valid_radius(intrinsics_json: str) -> float:
    """How far from the axis (normalised radius ``sqrt(x² + y²)`` of ``x/z, y/z``) a ``plumb_bob`` camera's points
    can be mapped: up to where its radial factor stops growing (beyond, the polynomial folds points back towards
    the centre), and no farther than 1.25 times the reach of the image border (64 points along it, undistorted)."""
    intr = Intrinsics.model_validate_json(intrinsics_json)
    D = list(intr.D) + [0.0] * (8 - len(intr.D))
    k1, k2, _, _, k3, k4, k5, k6 = D
    r = np.linspace(1e-4, 20.0, 20_000)
    r2 = r * r
    g = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    falling = np.flatnonzero(np.diff(g) <= 0)
    turn = float(r[falling[0]]) if len(falling) else math.inf
    w, h = intr.width, intr.height
    t = np.linspace(0.0, 1.0, 16, endpoint=False)
    border = np.concatenate([np.c_[t * w, np.zeros_like(t)], np.c_[np.full_like(t, w), t * h],
                             np.c_[w - t * w, np.full_like(t, h)], np.c_[np.zeros_like(t), h - t * h]]) - 0.5
    xy = cv2.undistortPoints(border.reshape(-1, 1, 2), intr.K, np.asarray(intr.D, np.float64),
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)).reshape(-1, 2)
    return min(turn, 1.25 * float(np.linalg.norm(xy, axis=1).max()))


def distort_points(xy_norm: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``uv (N, 2)`` in the raw (distorted) image of normalised pinhole coordinates
    ``xy_norm (N, 2)`` (``x/z, y/z`` in the optical frame, points in front of the camera), through the camera's
    distortion: OpenCV ``plumb_bob`` (``cv2.projectPoints``) or ``equidistant`` (``cv2.fisheye.projectPoints``),
    the forward model of :func:`undistort`; ``K @ [x, y, 1]`` without distortion.

    Returns ``(uv, valid (N,) bool)``: ``plumb_bob`` points farther from the axis than the image reaches are not
    valid (the radial polynomial folds them back into the image); every point is valid otherwise."""
    xy = np.asarray(xy_norm, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ShapeError(f"xy_norm must have shape (N, 2), got {xy.shape}")
    K = intrinsics.K
    valid = np.ones(len(xy), dtype=bool)
    if not intrinsics.is_distorted or len(xy) == 0:
        return xy @ K[:2, :2].T + K[:2, 2], valid
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
    zero = np.zeros(3)
    D = np.asarray(intrinsics.D, dtype=np.float64)
    if intrinsics.distortion_model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(pts, zero, zero, K, D.reshape(4, 1))
    else:
        uv, _ = cv2.projectPoints(pts, zero, zero, K, D)
        valid = np.linalg.norm(xy, axis=1) <= _valid_radius(intrinsics.model_dump_json())
    return uv.reshape(-1, 2), valid


# ----------------------------------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------------------------------


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points of ``points (P, 4)``: without replacement when ``P >= n``; when ``P < n`` every point is
    kept once and ``n - P`` more are drawn with replacement (then shuffled).

    Returns ``(points_out (n, 4) float32, indices (n,) int64)`` with ``points_out = points[indices]``.
    :class:`InsufficientDataError` for an empty cloud.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ShapeError(f"points must have shape (P, 4), got {pts.shape}")
    if n < 1:
        raise BadInputError(f"n must be >= 1, got {n}")
    P = pts.shape[0]
    if P == 0:
        raise InsufficientDataError("cannot sample points from an empty cloud")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if P >= n:
        idx = gen.choice(P, size=n, replace=False)
    else:
        idx = gen.permutation(np.concatenate([np.arange(P), gen.integers(0, P, size=n - P)]))
    idx = idx.astype(np.int64)
    return pts[idx].astype(np.float32, copy=False), idx


# ----------------------------------------------------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class PreprocessedFrame:
    """One frame ready for the model (numpy; the model converts to tensors).

    Cameras are stacked in ``camera_ids`` order; LiDAR data is keyed by LiDAR id.
    """

    camera_ids: list[str]
    images: np.ndarray  # NC, h, w, 3 uint8 RGB
    K: np.ndarray  # NC, 3, 3 float64, intrinsics of the output images
    rig_T_cam: np.ndarray  # NC, 4, 4 float64, from rig.base_T
    crops: list[CropInfo]  # NC
    points: dict[str, np.ndarray]  # lidar id -> n, 4 float32 (x, y, z, intensity; LiDAR frame)
    point_indices: dict[str, np.ndarray]  # lidar id -> n int64, indices into the frame's sweep
    rig_T_lidar: dict[str, np.ndarray]  # lidar id -> 4, 4 float64 (the rig's value: the prior / initial guess)
    timestamp_ns: int = 0
    index: int = 0
    missing_cameras: list[str] = field(default_factory=list)  # cameras of the rig without an image in this frame


SpecArg = CropSpec | str | Mapping[str, CropSpec | str]


def preprocess_frame(
    frame: Frame,
    rig: Rig,
    spec: SpecArg,
    n_points: int,
    mode: CropMode = "center",
    rng: np.random.Generator | int | None = None,
    camera_ids: Sequence[str] | None = None,
    lidar_ids: Sequence[str] | None = None,
) -> PreprocessedFrame:
    """Undistort, crop and resize every camera image of ``frame`` and sample ``n_points`` of every sweep.

    Args:
        frame: the frame; its images must match ``rig``'s intrinsics (pass ``frame.gt_rig`` for dataset frames whose
            calibration varies).
        rig: provides intrinsics, ``rig_T_cam`` and ``rig_T_lidar``.
        spec: one :class:`CropSpec` / preset name for all cameras, or a mapping camera id -> spec. All specs must
            produce the same output size.
        n_points: points per sweep (:func:`sample_points`).
        mode: ``"center"`` or ``"random"`` crops.
        rng: Generator or int seed; required for ``"random"``. With ``"center"`` and ``None`` the point sampling
            uses seed 0 (deterministic inference).
        camera_ids: cameras to use, in this order (default: the rig's cameras that have an image in the frame).
        lidar_ids: LiDARs to use (default: the rig's LiDARs that have a sweep in the frame).
    """
    frame.check_against(rig)
    if mode == "random" and rng is None:
        raise BadInputError("mode='random' needs rng (a numpy Generator or an int seed)")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    rig_cams = [s.id for s in rig.cameras]
    if camera_ids is None:
        cams = [c for c in rig_cams if c in frame.images]
    else:
        cams = list(camera_ids)
        for c in cams:
            if c not in frame.images:
                raise NotFoundError(f"frame {frame.index}: no image for camera {c!r} "
                                    f"(has: {', '.join(frame.images) or 'none'})")
    if not cams:
        raise InsufficientDataError(f"frame {frame.index}: no camera images")
    missing = [c for c in rig_cams if c not in frame.images]

    images, Ks, poses, crops = [], [], [], []
    out_size: tuple[int, int] | None = None
    for c in cams:
        s = spec.get(c) if isinstance(spec, Mapping) else spec
        if s is None:
            raise BadInputError(f"no crop spec for camera {c!r}")
        cspec = get_crop_spec(s)
        if out_size is None:
            out_size = (cspec.out_h, cspec.out_w)
        elif out_size != (cspec.out_h, cspec.out_w):
            raise BadInputError(f"camera {c!r} crops to {cspec.out_h}x{cspec.out_w}, others to "
                                f"{out_size[0]}x{out_size[1]}; all cameras need one output size")
        intr = rig.sensor(c).intrinsics
        assert intr is not None
        img = undistort(frame.images[c].image, intr)
        im_out, K_out, info = preprocess_image(img, intr.K, cspec, mode, gen)
        images.append(im_out)
        Ks.append(K_out)
        poses.append(rig.base_T(c))
        crops.append(info)

    lids = [s.id for s in rig.lidars if s.id in frame.clouds] if lidar_ids is None else list(lidar_ids)
    if not lids:
        raise InsufficientDataError(f"frame {frame.index}: no LiDAR sweep")
    points, indices, rig_T_lidar = {}, {}, {}
    for lid in lids:
        if lid not in frame.clouds:
            raise NotFoundError(f"frame {frame.index}: no sweep for LiDAR {lid!r}")
        try:
            points[lid], indices[lid] = sample_points(frame.clouds[lid].points, n_points, gen)
        except InsufficientDataError:
            raise InsufficientDataError(f"frame {frame.index}: LiDAR {lid!r} has no points") from None
        rig_T_lidar[lid] = rig.base_T(lid)
    return PreprocessedFrame(
        camera_ids=cams,
        images=np.stack(images),
        K=np.stack(Ks),
        rig_T_cam=np.stack(poses),
        crops=crops,
        points=points,
        point_indices=indices,
        rig_T_lidar=rig_T_lidar,
        timestamp_ns=frame.timestamp_ns,
        index=frame.index,
        missing_cameras=missing,
    )
