"""KITTI raw reader: one synced and rectified drive (``<date>/<date>_drive_NNNN_sync/``).

Layout (``root`` = the drive folder; the two calibration files are looked for in ``root`` first, then in its
parent, the date folder, where the official download puts them)::

    calib_cam_to_cam.txt            calib_time, then per camera k = 00..03: S_k K_k D_k R_k T_k (raw) and
                                    S_rect_k (w h) R_rect_k (3x3) P_rect_k (3x4, rectified projection)
    calib_velo_to_cam.txt           calib_time, R (3x3) and T (3): Velodyne -> cam0 (unrectified), delta_f, delta_c
    image_02/data/NNNNNNNNNN.png    rectified colour left camera (image_03: right; image_00/01: grey, read as RGB)
    image_02/timestamps.txt         one "YYYY-MM-DD HH:MM:SS.fffffffff" line per frame (optional here)
    velodyne_points/data/NNNNNNNNNN.bin   float32 x, y, z, reflectance (Velodyne frame)
    velodyne_points/timestamps.txt  as above (optional here)

A Velodyne point X reaches camera k's rectified pixels as ``P_rect_0k @ R_rect_00 @ [R|T] @ X`` (the raw devkit's
convention: every rectified camera shares cam0's rectified frame, and ``P_rect_0k``'s fourth column holds the
cam0 -> camk baseline). That is exactly the object layout's ``P2 @ R0_rect @ Tr_velo_to_cam``, so the rig is built
by :func:`calibbev.data.kitti_calib.rig_from_kitti_calib`: the Velodyne is the base frame (sensor id ``velodyne``,
identity extrinsic), each camera's extrinsic is the inverse of its rectified pose, its intrinsics the K of
``P_rect_0k`` with the image size of its PNGs. Camera sensor ids are the folder names (``image_02``...).

Timestamps: real drives have ``<sensor>/timestamps.txt`` (local wall-clock time without a zone; read as if UTC, so
differences are exact and absolute values are the drive's clock). Each sensor uses its own file when present; a
sensor without one takes the Velodyne's stamps (or the first camera's); with no file at all, frames get nominal
10 Hz stamps (frame number x 100 ms). ``frame.meta["timestamp_source"]`` says which, per sensor
(``"timestamps.txt"``, ``"velodyne"``/camera id when borrowed, ``"nominal_10hz"``). The frame's ``timestamp_ns``
is the sweep's.

Frames are the ``velodyne_points/data/*.bin`` files (numeric names), read lazily; a listed frame whose image is
missing raises :class:`NotFoundError` naming the path when it is read. Non-finite points are dropped and counted in
``frame.meta["nonfinite_dropped"]``. Unrectified (``_extract``) images, whose size is ``S_0k`` rather than
``S_rect_0k``, are refused: the rig describes rectified cameras.
"""

from __future__ import annotations

import calendar
import datetime as _dt
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from calibbev.data.files import DecodeLimits, read_cloud, read_image, read_image_size
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.kitti_calib import read_calib_file, rig_from_kitti_calib
from calibbev.errors import (
    BadInputError,
    CorruptFileError,
    InsufficientDataError,
    NotFoundError,
    UnsupportedFormatError,
)
from calibbev.rig import Rig

LIDAR_ID = "velodyne"
LIDAR_FOLDER = "velodyne_points"
#: camera folder (= sensor id) -> (calib suffix, ROS topic as kitti2bag names it)
RAW_CAMERAS: dict[str, tuple[str, str]] = {
    "image_00": ("00", "/kitti/camera_gray_left/image_raw"),
    "image_01": ("01", "/kitti/camera_gray_right/image_raw"),
    "image_02": ("02", "/kitti/camera_color_left/image_raw"),
    "image_03": ("03", "/kitti/camera_color_right/image_raw"),
}
CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
#: KITTI's Velodyne and cameras run at 10 Hz; used for stamps when a drive has no timestamps.txt.
NOMINAL_PERIOD_NS = 100_000_000
DATASET_LIMITS = DecodeLimits(max_bytes=1 << 30, max_points=20_000_000)
#: A printed rotation must be orthonormal to this (KITTI prints 7 digits: about 1e-6).
ORTHONORMAL_TOL = 1e-3

_SHAPES: dict[str, tuple[int, ...]] = {"R": (3, 3), "T": (3,), "delta_f": (2,), "delta_c": (2,)}
for _k in ("00", "01", "02", "03"):
    _SHAPES.update({f"S_{_k}": (2,), f"K_{_k}": (3, 3), f"D_{_k}": (5,), f"R_{_k}": (3, 3), f"T_{_k}": (3,),
                    f"S_rect_{_k}": (2,), f"R_rect_{_k}": (3, 3), f"P_rect_{_k}": (3, 4)})
_TEXT_KEYS = ("calib_time",)
_STAMP = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")


# ----------------------------------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------------------------------


def read_raw_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI raw calibration file (``KEY: v v v`` lines) into float64 arrays of the known shapes.

    ``calib_time`` (text) is skipped; unknown numeric keys are kept flat. A missing file is a
    :class:`NotFoundError`; a malformed line, a non-numeric or non-finite value, or a known key with the wrong
    number of values a :class:`CorruptFileError` naming ``file:line``.
    """
    return read_calib_file(path, _SHAPES, text_keys=_TEXT_KEYS, what="KITTI raw calibration file")


def _require(calib: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in calib:
        raise CorruptFileError(f"{path}: missing {key}")
    return calib[key]


def _check_rotation(R: np.ndarray, what: str, path: Path) -> None:
    if not np.allclose(R @ R.T, np.eye(3), atol=ORTHONORMAL_TOL) or np.linalg.det(R) <= 0:
        raise CorruptFileError(f"{path}: {what} is not a rotation (not orthonormal with det +1: det "
                               f"{np.linalg.det(R):.6g})")


def parse_kitti_stamp(text: str, where: str) -> int:
    """``"2011-09-26 13:02:25.964389445"`` -> integer nanoseconds since the epoch, read as UTC (exact)."""
    m = _STAMP.match(text.strip())
    if not m:
        raise CorruptFileError(f"{where}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {text.strip()[:40]!r}")
    y, mo, d, hh, mm, ss = (int(g) for g in m.groups()[:6])
    try:
        _dt.datetime(y, mo, d, hh, mm, min(ss, 59))  # range check (a leap second 60 is allowed below)
    except ValueError as exc:
        raise CorruptFileError(f"{where}: invalid time {text.strip()!r} ({exc})") from None
    if ss > 60:
        raise CorruptFileError(f"{where}: invalid seconds in {text.strip()!r}")
    frac = (m.group(7) or "").ljust(9, "0")
    return calendar.timegm((y, mo, d, hh, mm, ss, 0, 0, 0)) * 1_000_000_000 + int(frac)


def read_timestamps(path: str | Path) -> list[int]:
    """The stamps of a KITTI raw ``timestamps.txt`` (one line per frame), in ns; blank lines are not allowed."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"KITTI raw timestamps file not found: {p}")
    lines = p.read_text(encoding="utf-8", errors="replace").splitlines()
    while lines and not lines[-1].strip():  # a trailing newline or two
        lines.pop()
    return [parse_kitti_stamp(line, f"{p}:{k}") for k, line in enumerate(lines, start=1)]


def rig_from_kitti_raw(
    cam_to_cam: dict[str, np.ndarray],
    velo_to_cam: dict[str, np.ndarray],
    image_sizes: dict[str, tuple[int, int]],
    name: str = "kitti-raw",
    sources: tuple[Path, Path] = (Path(CAM_TO_CAM), Path(VELO_TO_CAM)),
) -> Rig:
    """The rig of a raw drive: the Velodyne at the base, the cameras of ``image_sizes`` (``{"image_02": (w, h)}``).

    ``cam0_T_velo`` (rectified) is ``R_rect_00 @ [R|T]``; each camera's pose and K come from its ``P_rect_0k``
    (via :func:`~calibbev.data.kitti_calib.rig_from_kitti_calib`, the object layout's math).
    """
    cam_path, velo_path = sources
    R = _require(velo_to_cam, "R", velo_path)
    T = _require(velo_to_cam, "T", velo_path)
    _check_rotation(R, "R (Velodyne -> cam0)", velo_path)
    R_rect = _require(cam_to_cam, "R_rect_00", cam_path)
    _check_rotation(R_rect, "R_rect_00", cam_path)
    calib = {"R0_rect": R_rect, "Tr_velo_to_cam": np.concatenate([R, T[:, None]], axis=1)}
    keys: dict[str, tuple[int, int]] = {}
    for cam, size in image_sizes.items():
        if cam not in RAW_CAMERAS:
            raise BadInputError(f"unknown KITTI raw camera {cam!r}; expected one of {', '.join(RAW_CAMERAS)}")
        suffix = RAW_CAMERAS[cam][0]
        calib[f"P{int(suffix)}"] = _require(cam_to_cam, f"P_rect_{suffix}", cam_path)
        keys[f"P{int(suffix)}"] = size
    base = rig_from_kitti_calib(calib, keys, name=name, source_name=str(cam_path))
    # rig_from_kitti_calib names the cameras after the object layout (image_2, p0...); rename them after the raw
    # folders, keeping their intrinsics and extrinsics untouched.
    sensors = [base.sensors[0]]
    for cam, s in zip(image_sizes, base.sensors[1:], strict=True):
        sensors.append(s.model_copy(update={"id": cam, "frame_id": f"camera_{cam}_rect", "topic": RAW_CAMERAS[cam][1]}))
    return Rig(name=name, base_frame=base.base_frame, sensors=sensors,
               metadata={"source": "kitti_raw", "calibration": [cam_path.name, velo_path.name]})


# ----------------------------------------------------------------------------------------------------------------------
# Source
# ----------------------------------------------------------------------------------------------------------------------


def _find_calib(root: Path, name: str) -> Path:
    for folder in (root, root.parent):
        if (folder / name).is_file():
            return folder / name
    raise NotFoundError(f"KITTI raw calibration file {name} not found in {root} or {root.parent}")


class KittiRawSource:
    """Frames of one KITTI raw drive (synced and rectified).

    Args:
        root: the drive folder (holds ``velodyne_points/`` and ``image_0k/``).
        cameras: camera folders to read, also their sensor ids (default the colour left camera ``image_02``).
        frame_ids: ``NNNNNNNNNN`` ids to read (default every ``velodyne_points/data/*.bin``), in this order.
        limits: decode limits for each file.

    A small drive is one split: there is no train/test division inside one drive.
    """

    def __init__(
        self,
        root: str | Path,
        cameras: Iterable[str] = ("image_02",),
        frame_ids: Iterable[str] | None = None,
        limits: DecodeLimits = DATASET_LIMITS,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise NotFoundError(f"KITTI raw drive folder not found: {self.root}")
        self.limits = limits
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise BadInputError("KittiRawSource needs at least one camera")
        for cam in self.cameras:
            if cam not in RAW_CAMERAS:
                raise BadInputError(f"unknown KITTI raw camera {cam!r}; expected one of {', '.join(RAW_CAMERAS)}")
            if not (self.root / cam / "data").is_dir():
                raise NotFoundError(f"KITTI raw camera folder not found: {self.root / cam / 'data'}")
        velo = self.root / LIDAR_FOLDER / "data"
        if not velo.is_dir():
            raise NotFoundError(f"KITTI raw Velodyne folder not found: {velo}")
        if frame_ids is None:
            self.frame_ids = sorted(p.stem for p in velo.glob("*.bin") if p.stem.isdigit())
            if not self.frame_ids:
                raise InsufficientDataError(f"no NNNNNNNNNN.bin sweeps in {velo}")
        else:
            self.frame_ids = [str(f) for f in frame_ids]
            if not self.frame_ids:
                raise InsufficientDataError(f"no frames selected in {self.root}")
            bad = [f for f in self.frame_ids if not f.isdigit()]
            if bad:
                raise BadInputError(f"KITTI raw frame ids are numbers, got {', '.join(bad[:5])}")
        self.calib_paths = (_find_calib(self.root, CAM_TO_CAM), _find_calib(self.root, VELO_TO_CAM))
        cam_to_cam = read_raw_calib(self.calib_paths[0])
        velo_to_cam = read_raw_calib(self.calib_paths[1])
        sizes = {cam: self._image_size(cam, cam_to_cam) for cam in self.cameras}
        self.rig: Rig = rig_from_kitti_raw(cam_to_cam, velo_to_cam, sizes, name=f"kitti-raw-{self.root.name}",
                                           sources=self.calib_paths)
        self._stamps, self.timestamp_source = self._read_stamps()

    def _image_size(self, cam: str, cam_to_cam: dict[str, np.ndarray]) -> tuple[int, int]:
        path = self.root / cam / "data" / f"{self.frame_ids[0]}.png"
        w, h = read_image_size(path)
        suffix = RAW_CAMERAS[cam][0]
        rect = cam_to_cam.get(f"S_rect_{suffix}")
        if rect is not None and (w, h) != (round(rect[0]), round(rect[1])):
            raw = cam_to_cam.get(f"S_{suffix}")
            if raw is not None and (w, h) == (round(raw[0]), round(raw[1])):
                raise UnsupportedFormatError(
                    f"{path}: {w}x{h} is the unrectified size S_{suffix}; this reader needs the rectified (_sync) "
                    f"images of size S_rect_{suffix} = {round(rect[0])}x{round(rect[1])}")
            raise CorruptFileError(f"{path}: image is {w}x{h}, but {self.calib_paths[0]} says S_rect_{suffix} = "
                                   f"{round(rect[0])}x{round(rect[1])}")
        return w, h

    def _read_stamps(self) -> tuple[dict[str, list[int]], dict[str, str]]:
        """Per sensor: the stamp of each selected frame, and where it came from."""
        own: dict[str, list[int]] = {}
        for sensor, folder in [(LIDAR_ID, LIDAR_FOLDER), *((c, c) for c in self.cameras)]:
            path = self.root / folder / "timestamps.txt"
            if path.is_file():
                stamps = read_timestamps(path)
                need = max(int(f) for f in self.frame_ids) + 1
                if len(stamps) < need:
                    raise CorruptFileError(f"{path}: {len(stamps)} timestamps, but the drive has frame "
                                           f"{need - 1:010d}")
                own[sensor] = [stamps[int(f)] for f in self.frame_ids]
        stamps: dict[str, list[int]] = {}
        source: dict[str, str] = {}
        donor = LIDAR_ID if LIDAR_ID in own else next((c for c in self.cameras if c in own), None)
        for sensor in (LIDAR_ID, *self.cameras):
            if sensor in own:
                stamps[sensor], source[sensor] = own[sensor], "timestamps.txt"
            elif donor is not None:
                stamps[sensor], source[sensor] = own[donor], donor
            else:
                stamps[sensor] = [int(f) * NOMINAL_PERIOD_NS for f in self.frame_ids]
                source[sensor] = "nominal_10hz"
        return stamps, source

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self.frame_ids)):
            yield self[k]

    def __getitem__(self, i: int) -> Frame:
        """Random access to frame ``i`` (in ``frame_ids`` order)."""
        n = len(self.frame_ids)
        k = i + n if i < 0 else i
        if not 0 <= k < n:
            raise IndexError(f"frame {i} is out of range ({n} frames)")
        return self._load(k)

    def _load(self, k: int) -> Frame:
        fid = self.frame_ids[k]
        images = {cam: CameraImage(read_image(self.root / cam / "data" / f"{fid}.png", self.limits),
                                   self._stamps[cam][k])
                  for cam in self.cameras}
        path = self.root / LIDAR_FOLDER / "data" / f"{fid}.bin"
        dc = read_cloud(path, point_fields=4, on_nonfinite="drop", limits=self.limits)
        stamp = self._stamps[LIDAR_ID][k]
        frame = Frame(
            timestamp_ns=stamp, images=images, clouds={LIDAR_ID: LidarSweep(dc.points, stamp)}, gt_rig=self.rig,
            index=k,
            meta={"dataset": "kitti_raw", "drive": self.root.name, "frame_id": fid,
                  "timestamp_source": dict(self.timestamp_source),
                  "files": {LIDAR_ID: f"{LIDAR_FOLDER}/data/{fid}.bin",
                            **{cam: f"{cam}/data/{fid}.png" for cam in self.cameras}},
                  "nonfinite_dropped": {LIDAR_ID: dc.n_nonfinite}},
        )
        frame.check_against(self.rig)
        return frame


__all__ = ["KittiRawSource", "parse_kitti_stamp", "read_raw_calib", "read_timestamps", "rig_from_kitti_raw"]
