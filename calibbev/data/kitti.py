"""KITTI readers: the odometry layout (sequences, both colour cameras) and the 3D-object layout (per-frame calib).

Both return a :class:`~calibbev.data.frame.FrameSource`: a ``rig`` attribute, ``len()``, and a lazy iterator of
:class:`~calibbev.data.frame.Frame` (files are read when a frame is produced). The rig comes from
:func:`calibbev.data.kitti_calib.rig_from_kitti_calib`: the Velodyne is the base frame (sensor id ``velodyne``), the
colour cameras are ``image_2`` (left) and ``image_3`` (right) with their rectified intrinsics.

Odometry (``<root>/sequences/NN/``)::

    calib.txt             P0..P3 (rectified 3x4 projections) and Tr (velodyne -> rectified cam0, 3x4)
    times.txt             one time per frame, seconds since the sequence start
    image_2/NNNNNN.png    left colour camera
    image_3/NNNNNN.png    right colour camera
    velodyne/NNNNNN.bin   float32 x, y, z, reflectance

One rig per sequence (image sizes from the sequence's first images); frames carry it as ``gt_rig``; the source's
``rig`` is the first sequence's. Splits as in the paper: :data:`KITTI_ODOMETRY_SPLITS`.

Object (``<root>/training/`` or ``<root>/testing/``)::

    calib/NNNNNN.txt      P0..P3, R0_rect, Tr_velo_to_cam (, Tr_imu_to_velo)
    image_2/NNNNNN.png    left colour camera (image_3/ is used too when present)
    velodyne/NNNNNN.bin

The calibration is per frame (real datasets mix recording days: in the bundled sample ``training/000000`` differs
from the others, and its image is 1224x370 instead of 1242x375), so every frame carries its own ``gt_rig`` and the
source's ``rig`` is the first frame's.

Frames are listed from the ``velodyne`` folder (the LiDAR sweep is the frame's reference); a missing image or calib of
a listed frame raises :class:`NotFoundError` naming the path when that frame is read. Non-finite points are dropped
and counted in ``frame.meta["nonfinite_dropped"]``. The object layout has no timestamps (``timestamp_ns`` is 0).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from calibbev.data.files import DecodeLimits, read_cloud, read_image, read_image_size
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.kitti_calib import read_calib_file, rig_from_kitti_calib
from calibbev.errors import BadInputError, CorruptFileError, InsufficientDataError, NotFoundError
from calibbev.rig import Rig

#: Odometry sequences with ground-truth poses, split as in the paper: 00-08 for training, 09-10 for testing.
KITTI_ODOMETRY_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "08"),
    "test": ("09", "10"),
}
KITTI_OBJECT_SPLITS = ("training", "testing")
LIDAR_ID = "velodyne"
CAMERAS = {"P2": ("image_2", "image_2"), "P3": ("image_3", "image_3")}  # projection key -> (folder, sensor id)
#: KITTI's Velodyne and cameras run at 10 Hz; used for stamps when a sequence has no times.txt.
NOMINAL_PERIOD_NS = 100_000_000
DATASET_LIMITS = DecodeLimits(max_bytes=1 << 30, max_points=20_000_000)


def _require_dir(p: Path, what: str) -> Path:
    if not p.is_dir():
        raise NotFoundError(f"KITTI {what} folder not found: {p}")
    return p


def _frame_ids(velodyne_dir: Path) -> list[str]:
    ids = sorted(p.stem for p in velodyne_dir.glob("*.bin") if p.stem.isdigit())
    if not ids:
        raise InsufficientDataError(f"no NNNNNN.bin sweeps in {velodyne_dir}")
    return ids


def _read_sweep(path: Path, stamp_ns: int) -> tuple[LidarSweep, int]:
    dc = read_cloud(path, point_fields=4, on_nonfinite="drop", limits=DATASET_LIMITS)
    return LidarSweep(dc.points, stamp_ns), dc.n_nonfinite


@dataclass
class _Sequence:
    name: str
    path: Path
    rig: Rig
    frame_ids: list[str]
    stamps_ns: list[int]
    stamp_source: str
    cameras: list[tuple[str, str]]  # (folder, sensor id)


class KittiOdometrySource:
    """Frames of KITTI odometry sequences (``root`` holds ``sequences/``).

    Args:
        root: dataset root (the folder that contains ``sequences/``).
        sequences: sequence names (``"00"`` or ``0``...) to read, in this order; or
        split: ``"train"`` or ``"test"`` (:data:`KITTI_ODOMETRY_SPLITS`). Neither: every sequence found.
        cameras: projection keys of the cameras to include (default both colour cameras, ``("P2", "P3")``).
    """

    def __init__(
        self,
        root: str | Path,
        sequences: Iterable[str | int] | None = None,
        split: str | None = None,
        cameras: Iterable[str] = ("P2", "P3"),
    ) -> None:
        self.root = Path(root)
        seq_root = _require_dir(self.root / "sequences", "sequences")
        if sequences is not None and split is not None:
            raise BadInputError("pass either sequences or split, not both")
        if split is not None:
            if split not in KITTI_ODOMETRY_SPLITS:
                raise BadInputError(f"unknown KITTI odometry split {split!r}; expected one of "
                                    f"{', '.join(KITTI_ODOMETRY_SPLITS)}")
            names = list(KITTI_ODOMETRY_SPLITS[split])
        elif sequences is not None:
            names = [f"{s:02d}" if isinstance(s, int) else str(s) for s in sequences]
        else:
            names = sorted(p.name for p in seq_root.iterdir() if p.is_dir() and p.name.isdigit())
            if not names:
                raise InsufficientDataError(f"no sequences in {seq_root}")
        keys = list(cameras)
        for k in keys:
            if k not in CAMERAS:
                raise BadInputError(f"unknown KITTI camera {k!r}; expected P2 and/or P3")
        self._sequences = [self._open_sequence(seq_root, n, keys) for n in names]
        self.rig: Rig = self._sequences[0].rig

    @staticmethod
    def _open_sequence(seq_root: Path, name: str, keys: list[str]) -> _Sequence:
        path = _require_dir(seq_root / name, f"sequence {name}")
        ids = _frame_ids(_require_dir(path / "velodyne", f"sequence {name} velodyne"))
        calib_path = path / "calib.txt"
        calib = read_calib_file(calib_path)
        sizes: dict[str, tuple[int, int]] = {}
        cams = []
        for k in keys:
            folder, sid = CAMERAS[k]
            img_dir = _require_dir(path / folder, f"sequence {name} {folder}")
            sizes[k] = read_image_size(img_dir / f"{ids[0]}.png")
            cams.append((folder, sid))
        rig = rig_from_kitti_calib(calib, sizes, name=f"kitti-odometry-{name}", source_name=str(calib_path))
        times = path / "times.txt"
        if times.is_file():
            try:
                secs = [float(v) for v in times.read_text(encoding="utf-8").split()]
            except ValueError:
                raise CorruptFileError(f"{times}: non-numeric time") from None
            if len(secs) < int(ids[-1]) + 1:
                raise CorruptFileError(f"{times}: {len(secs)} times, but the sequence has frame {ids[-1]}")
            stamps = [round(secs[int(i)] * 1e9) for i in ids]
            source = "times.txt"
        else:
            stamps = [int(i) * NOMINAL_PERIOD_NS for i in ids]
            source = "nominal_10hz"
        return _Sequence(name, path, rig, ids, stamps, source, cams)

    @property
    def sequences(self) -> list[str]:
        return [s.name for s in self._sequences]

    def rig_for(self, sequence: str) -> Rig:
        for s in self._sequences:
            if s.name == sequence:
                return s.rig
        raise NotFoundError(f"sequence {sequence!r} is not in this source ({', '.join(self.sequences)})")

    def __len__(self) -> int:
        return sum(len(s.frame_ids) for s in self._sequences)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self)):
            yield self[k]

    def __getitem__(self, i: int) -> Frame:
        """Random access to frame ``i`` (counting through the sequences in order)."""
        n = len(self)
        k = i + n if i < 0 else i
        if not 0 <= k < n:
            raise IndexError(f"frame {i} is out of range ({n} frames)")
        for seq in self._sequences:
            if k < len(seq.frame_ids):
                return self._load(seq, seq.frame_ids[k], seq.stamps_ns[k], i % n)
            k -= len(seq.frame_ids)
        raise AssertionError("unreachable")

    def _load(self, seq: _Sequence, fid: str, stamp: int, index: int) -> Frame:
        images = {sid: CameraImage(read_image(seq.path / folder / f"{fid}.png", DATASET_LIMITS), stamp)
                  for folder, sid in seq.cameras}
        sweep, dropped = _read_sweep(seq.path / "velodyne" / f"{fid}.bin", stamp)
        frame = Frame(
            timestamp_ns=stamp, images=images, clouds={LIDAR_ID: sweep}, gt_rig=seq.rig, index=index,
            meta={"dataset": "kitti_odometry", "sequence": seq.name, "frame_id": fid,
                  "timestamp_source": seq.stamp_source, "nonfinite_dropped": {LIDAR_ID: dropped}},
        )
        frame.check_against(seq.rig)
        return frame


class KittiObjectSource:
    """Frames of the KITTI 3D-object layout (``root`` holds ``training/`` and/or ``testing/``).

    Args:
        root: dataset root.
        split: ``"training"`` or ``"testing"``.
        frame_ids: ``NNNNNN`` ids to read (default: every ``velodyne/*.bin``).
        right_camera: include ``image_3`` (default: when the ``image_3`` folder exists).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "training",
        frame_ids: Iterable[str] | None = None,
        right_camera: bool | None = None,
    ) -> None:
        if split not in KITTI_OBJECT_SPLITS:
            raise BadInputError(f"unknown KITTI object split {split!r}; expected training or testing")
        self.root = Path(root)
        self.split = split
        self.path = _require_dir(self.root / split, split)
        velo = _require_dir(self.path / "velodyne", f"{split} velodyne")
        _require_dir(self.path / "image_2", f"{split} image_2")
        _require_dir(self.path / "calib", f"{split} calib")
        if right_camera is None:
            right_camera = (self.path / "image_3").is_dir()
        self._cams = [("P2", *CAMERAS["P2"])] + ([("P3", *CAMERAS["P3"])] if right_camera else [])
        self.frame_ids = [str(f) for f in frame_ids] if frame_ids is not None else _frame_ids(velo)
        if not self.frame_ids:
            raise InsufficientDataError(f"no frames selected in {self.path}")
        self._rig_cache: dict[str, Rig] = {}
        self.rig: Rig = self.rig_for(self.frame_ids[0])

    def rig_for(self, frame_id: str, image_sizes: dict[str, tuple[int, int]] | None = None) -> Rig:
        """The rig of one frame (its calib file and image sizes; cached by their content)."""
        calib_path = self.path / "calib" / f"{frame_id}.txt"
        if not calib_path.is_file():
            raise NotFoundError(f"KITTI calib file not found: {calib_path}")
        if image_sizes is None:
            image_sizes = {k: read_image_size(self.path / folder / f"{frame_id}.png") for k, folder, _ in self._cams}
        key = hashlib.sha256(calib_path.read_bytes() + repr(sorted(image_sizes.items())).encode()).hexdigest()
        rig = self._rig_cache.get(key)
        if rig is None:
            calib = read_calib_file(calib_path)
            rig = rig_from_kitti_calib(calib, image_sizes, name="kitti-object", source_name=str(calib_path))
            if len(self._rig_cache) > 64:
                self._rig_cache.clear()
            self._rig_cache[key] = rig
        return rig

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __iter__(self) -> Iterator[Frame]:
        for k, fid in enumerate(self.frame_ids):
            yield self.load(fid, k)

    def __getitem__(self, i: int) -> Frame:
        return self.load(self.frame_ids[i], i % len(self.frame_ids))

    def load(self, frame_id: str, index: int = 0) -> Frame:
        """Read one frame by its ``NNNNNN`` id."""
        images = {sid: CameraImage(read_image(self.path / folder / f"{frame_id}.png", DATASET_LIMITS), 0)
                  for _, folder, sid in self._cams}
        sizes = {k: (images[sid].width, images[sid].height) for k, _, sid in self._cams}
        rig = self.rig_for(frame_id, sizes)
        sweep, dropped = _read_sweep(self.path / "velodyne" / f"{frame_id}.bin", 0)
        frame = Frame(
            timestamp_ns=0, images=images, clouds={LIDAR_ID: sweep}, gt_rig=rig, index=index,
            meta={"dataset": "kitti_object", "split": self.split, "frame_id": frame_id,
                  "nonfinite_dropped": {LIDAR_ID: dropped}},
        )
        frame.check_against(rig)
        return frame
