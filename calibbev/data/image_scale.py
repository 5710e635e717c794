"""Working resolution: images processed at a power-of-two reduction, with intrinsics that stay exact.

HD cameras (1920x1080 and up) carry far more pixels than the calibration needs: the network sees a few hundred
pixels per side, and the edge objective is as precise at half resolution (its cost scale is a few pixels). Decoding
and processing at ``1 / r`` (``r`` a power of two) is where the time goes back: JPEG decoders reduce during the
inverse DCT (``cv2.IMREAD_REDUCED_COLOR_r``), several times faster than a full decode, and raw images are
area-averaged.

Both reductions average ``r x r`` blocks, so pixel ``u'`` of the reduced image covers pixels ``r·u' ... r·u' + r - 1``
of the original, centred at ``r·u' + (r - 1) / 2``. With pixel centres at integer coordinates (OpenCV), the reduced
camera is ``fx' = fx / r``, ``cx' = (cx - (r - 1) / 2) / r`` (likewise y), and the distortion coefficients, which act on
normalised coordinates, are unchanged. The reduced size is ``ceil(w / r) x ceil(h / r)``, as libjpeg gives it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import numpy as np

from calibbev.errors import BadInputError
from calibbev.rig import Intrinsics, Rig

#: Reductions the JPEG decoder does natively.
_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def reduction_for(width: int, max_width: int | None) -> int:
    """The smallest power-of-two reduction (at most 8) that brings ``width`` to ``max_width`` or below; 1 when
    ``max_width`` is None or the image is already narrow enough."""
    if max_width is None or width <= max_width:
        return 1
    r = 1
    while r < 8 and math.ceil(width / r) > max_width:
        r *= 2
    return r


def reduced_size(width: int, height: int, r: int) -> tuple[int, int]:
    return math.ceil(width / r), math.ceil(height / r)


def scaled_intrinsics(intr: Intrinsics, r: int) -> Intrinsics:
    """The intrinsics of the image reduced by ``r`` (see the module doc)."""
    if r == 1:
        return intr
    w, h = reduced_size(intr.width, intr.height, r)
    half = (r - 1) / 2.0
    return intr.model_copy(update={"fx": intr.fx / r, "fy": intr.fy / r, "cx": (intr.cx - half) / r,
                                   "cy": (intr.cy - half) / r, "width": w, "height": h})


def working_rig(rig: Rig, reductions: Mapping[str, int]) -> Rig:
    """``rig`` with each camera's intrinsics (and image mask) at its reduction (extrinsics untouched)."""
    if all(r == 1 for r in reductions.values()):
        return rig
    d = rig.to_dict()
    for s in d["sensors"]:
        r = reductions.get(s["id"], 1)
        if s["type"] == "camera" and r > 1:
            intr = rig.sensor(s["id"]).intrinsics
            assert intr is not None
            s["intrinsics"] = scaled_intrinsics(intr, r).model_dump(mode="json", exclude_none=True)
            if s.get("image_mask"):  # the mask's vertices move with the pixel centres, as cx, cy do
                half = (r - 1) / 2.0
                s["image_mask"] = [[[(u - half) / r, (v - half) / r] for u, v in poly] for poly in s["image_mask"]]
    return Rig.parse(d)


def reductions_for(rig: Rig, max_width: int | None) -> dict[str, int]:
    """Each camera's reduction for a working width of ``max_width`` pixels."""
    out = {}
    for c in rig.cameras:
        assert c.intrinsics is not None
        out[c.id] = reduction_for(c.intrinsics.width, max_width)
    return out


def reduce_image(rgb: np.ndarray, r: int) -> np.ndarray:
    """``(H, W, 3)`` → ``(ceil(H/r), ceil(W/r), 3)`` by ``r x r`` block averages (the edge blocks of an image whose
    size is not a multiple of ``r`` average the pixels they have)."""
    if r == 1:
        return rgb
    if r not in _REDUCED_FLAGS:
        raise BadInputError(f"image reduction must be 1, 2, 4 or 8, got {r}")
    h, w = rgb.shape[:2]
    H, W = math.ceil(h / r), math.ceil(w / r)
    if (h, w) == (H * r, W * r):
        return cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    pad = cv2.copyMakeBorder(rgb, 0, H * r - h, 0, W * r - w, cv2.BORDER_REPLICATE)
    return cv2.resize(pad, (W, H), interpolation=cv2.INTER_AREA)


def decode_reduced(buf: np.ndarray, r: int) -> np.ndarray | None:
    """``cv2.imdecode`` at reduction ``r`` (BGR; None when it cannot decode). JPEG reduces while decoding; other
    formats decode whole and are then block-averaged."""
    if r == 1:
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if r not in _REDUCED_FLAGS:
        raise BadInputError(f"image reduction must be 1, 2, 4 or 8, got {r}")
    if buf[:2].tobytes() == b"\xff\xd8":  # JPEG
        return cv2.imdecode(buf, _REDUCED_FLAGS[r])
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return None if img is None else reduce_image(img, r)


__all__ = ["decode_reduced", "reduce_image", "reduced_size", "reduction_for", "reductions_for",
           "scaled_intrinsics", "working_rig"]
