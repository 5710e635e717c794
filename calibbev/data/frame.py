"""One time-synchronised snapshot of a rig: N camera images and the LiDAR sweeps they were matched to.

Everything downstream (preprocessing, the model, the engine) eats :class:`Frame` objects; every reader (KITTI,
nuScenes, MCAP, uploaded files, the simulator) produces them. Arrays are validated on construction so that a bad
reader fails where the bug is, not three stages later.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from calibbev.errors import BadInputError, CorruptFileError, ShapeError
from calibbev.rig import Rig


class CameraImage:
    """An RGB image ``(H, W, 3) uint8`` with its capture stamp (ns).

    Made from its pixels, or :meth:`deferred`: from a loader and the size the pixels must have, decoded on the first
    use of :attr:`image`. A reader can then hand over frames whose pixels may never be needed: the engine keeps at
    most ``max_frames`` frames of a log of any length, and decodes only theirs (docs/DATA_MCAP.md, "Deferred
    decoding"). The loader's own error (a corrupt picture) is raised at that first use, as is a
    :class:`CorruptFileError` when the picture's size is not the one promised.
    """

    __slots__ = ("_image", "_load", "_size", "stamp_ns")

    def __init__(self, image: np.ndarray, stamp_ns: int) -> None:
        _check_image(image)
        self._image: np.ndarray | None = image
        self._load: Callable[[], np.ndarray] | None = None
        self._size = (int(image.shape[1]), int(image.shape[0]))  # width, height
        self.stamp_ns = stamp_ns

    @classmethod
    def deferred(cls, load: Callable[[], np.ndarray], stamp_ns: int, width: int, height: int) -> CameraImage:
        """An image decoded by ``load() -> (height, width, 3) uint8`` when first used."""
        if width <= 0 or height <= 0:
            raise ShapeError(f"a deferred image needs its size, got {width}x{height}")
        out = cls.__new__(cls)
        out._image, out._load, out._size, out.stamp_ns = None, load, (int(width), int(height)), stamp_ns
        return out

    @property
    def image(self) -> np.ndarray:
        """``(H, W, 3) uint8`` RGB (decoded now if it was deferred)."""
        if self._image is None:
            assert self._load is not None
            im = self._load()
            _check_image(im)
            if (im.shape[1], im.shape[0]) != self._size:
                raise CorruptFileError(f"a picture decoded to {im.shape[1]}x{im.shape[0]}, its message and the rig "
                                       f"say {self._size[0]}x{self._size[1]}")
            self._image, self._load = im, None
        return self._image

    @property
    def decoded(self) -> bool:
        """Whether the pixels are in memory (always, unless :meth:`deferred` and not used yet)."""
        return self._image is not None

    @property
    def height(self) -> int:
        return self._size[1]

    @property
    def width(self) -> int:
        return self._size[0]

    def __repr__(self) -> str:
        state = "" if self.decoded else ", deferred"
        return f"CameraImage({self._size[0]}x{self._size[1]}, stamp_ns={self.stamp_ns}{state})"


def _check_image(im: object) -> None:
    if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        got = f"{im.shape} {im.dtype}" if isinstance(im, np.ndarray) else type(im).__name__
        raise ShapeError(f"image must be an (H, W, 3) uint8 RGB array, got {got}")
    if im.shape[0] == 0 or im.shape[1] == 0:
        raise ShapeError(f"image is empty: {im.shape}")


#: The most a point's time may differ from its sweep's stamp (a 1 Hz LiDAR's sweep lasts 1 s; beyond this a "time"
#: is an absolute stamp or a clock in another unit, not an offset within the sweep).
MAX_POINT_TIME_NS = 2_000_000_000


def _check_per_point(name: str, a: object, n: int, each: str, what: str) -> None:
    """A per-point column of a sweep: a ``(n,)`` integer array, or a ShapeError naming ``name``."""
    if not isinstance(a, np.ndarray) or a.ndim != 1 or a.shape[0] != n:
        got = a.shape if isinstance(a, np.ndarray) else type(a).__name__
        raise ShapeError(f"{name} must be a ({n},) array, {each}, got {got}")
    if a.dtype.kind not in "iu":
        raise ShapeError(f"{name} must be an integer array ({what}), got dtype {a.dtype}")


@dataclass
class LidarSweep:
    """A point cloud ``(P, 4) float32`` = (x, y, z, intensity) in the LiDAR's own frame, with its stamp (ns), and,
    when the cloud has one, each point's ring (laser) index ``ring (P,)`` (PointCloud2 ``ring`` / ``laser_id`` ...;
    :func:`calibbev.edge_align.lidar_edges` uses it to find its rings), and, when the cloud has per-point times
    (``t`` / ``time`` / ``timestamp`` ...), each point's instant ``time_ns (P,) int64`` as an offset from ``stamp_ns``
    (negative for a sweep stamped at its end, as most are): a spinning LiDAR measures its points over one period
    while the vehicle moves, and reports each one in the sensor frame *at its own instant*; the engine moves them to
    the stamp before using them (:func:`calibbev.engine.motion.deskew`).

    Non-finite points are not allowed here; readers drop them (and count them) before building a sweep, and drop the
    same entries of ``ring`` and ``time_ns``.
    """

    points: np.ndarray  # P, 4 float32: x, y, z, intensity (LiDAR frame)
    stamp_ns: int
    ring: np.ndarray | None = None  # P int: ring / laser index per point, or None
    time_ns: np.ndarray | None = None  # P int64: each point's instant - stamp_ns (ns), or None

    def __post_init__(self) -> None:
        p = self.points
        if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 4 or p.dtype != np.float32:
            got = f"{p.shape} {p.dtype}" if isinstance(p, np.ndarray) else type(p).__name__
            raise ShapeError(f"points must be a (P, 4) float32 array (x, y, z, intensity), got {got}")
        if not np.isfinite(p).all():
            raise BadInputError("points contain NaN or infinite values")
        r = self.ring
        if r is not None:
            _check_per_point("ring", r, p.shape[0], "one index per point", "a laser index per point")
            if r.size and int(r.min()) < 0:
                raise BadInputError(f"ring indices must be >= 0, got {int(r.min())}")
        t = self.time_ns
        if t is not None:
            _check_per_point("time_ns", t, p.shape[0], "one time per point", "ns from the sweep's stamp")
            if t.size and max(abs(int(t.min())), abs(int(t.max()))) > MAX_POINT_TIME_NS:
                raise BadInputError(
                    f"time_ns must be offsets from the sweep's stamp within ±{MAX_POINT_TIME_NS / 1e9:g} s, got "
                    f"{int(t.min())}..{int(t.max())} ns (absolute times must be made relative to the stamp)")

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class Frame:
    """Images per camera id and sweeps per LiDAR id, synchronised to ``timestamp_ns`` (the reference sweep's stamp).

    ``gt_rig`` is the ground-truth rig when the source knows it (simulator, datasets); ``meta`` holds reader-specific
    provenance (file names, sequence ids, sync offsets).
    """

    timestamp_ns: int
    images: dict[str, CameraImage] = field(default_factory=dict)
    clouds: dict[str, LidarSweep] = field(default_factory=dict)
    gt_rig: Rig | None = None
    index: int = 0
    meta: dict[str, Any] = field(default_factory=dict)

    def check_against(self, rig: Rig) -> None:
        """Raise :class:`BadInputError` if the frame names sensors the rig lacks, of the wrong type, or images whose
        size differs from the camera's intrinsics."""
        cams = {s.id: s for s in rig.cameras}
        lidars = {s.id for s in rig.lidars}
        for cid, img in self.images.items():
            if cid not in cams:
                raise BadInputError(f"frame {self.index}: image for {cid!r}, which is not a camera of rig {rig.name!r}")
            intr = cams[cid].intrinsics
            assert intr is not None
            if (img.width, img.height) != (intr.width, intr.height):
                raise BadInputError(
                    f"frame {self.index}: image {cid!r} is {img.width}x{img.height}, the rig says "
                    f"{intr.width}x{intr.height}"
                )
        for lid in self.clouds:
            if lid not in lidars:
                raise BadInputError(f"frame {self.index}: cloud for {lid!r}, which is not a LiDAR of rig {rig.name!r}")


@runtime_checkable
class FrameSource(Protocol):
    """What every reader returns: the rig it describes and a lazy iterator of frames."""

    rig: Rig

    def __iter__(self) -> Iterator[Frame]: ...
