"""OpenCalib (PJLab-ADG/SensorsCalibration) LiDAR-camera samples: the images, PCD sweeps and calibration files that
ship with the tool's ``lidar2camera`` programs.

Two layouts are read, anywhere under ``root`` (every ``*.pcd`` below it is one frame; frames are sorted by path)::

    manual_calib/data/                       (the manual tool, run_lidar2camera <img> <pcd> <intr.json> <extr.json>)
        <stem>.pcd  <stem>.png|jpg           a sweep and its image; every pair in the folder shares the two JSONs
        <camera>-intrinsic.json              {"<camera>-intrinsic": {"sensor_name", "param": {"cam_K": {"rows": 3,
                                             "cols": 3, "data": [[...], ...]}, "cam_dist": {"data": [[k1, k2, p1, p2
                                             (, k3)]]}, "img_dist_w", "img_dist_h"}}}
        <lidar>-to-<camera>-extrinsic.json   {"<lidar>-to-<camera>-extrinsic": {"sensor_name": <lidar>,
                                             "target_sensor_name": <camera>, "param": {"sensor_calib": {"rows": 4,
                                             "cols": 4, "data": [[...], ...]}, "time_lag"}}}
    auto_calib_v2.0/data/<set>/<n>/          (CalibAnything, run_lidar2camera <folder>)
        calib.pcd  calib.png|jpg
        calib.txt                            "K:" 9 values (3x3) or 12 (a 3x4 projection, KITTI-style), "D:" 0, 4, 5
                                             or 8 values (OpenCV k1 k2 p1 p2 [k3 [k4 k5 k6]]), "T:" 12 values (3x4)

**Extrinsic direction: LiDAR -> camera** (``camera_T_lidar``, maps LiDAR points into the camera's optical frame).
Both tools project a point as ``K @ (T @ [X; 1])`` (CalibAnything's ``ProjectOnImage``; the manual tool's file is
named ``<lidar>-to-<camera>``). Checked on the bundled samples (tests/calibbev/data/test_opencalib.py): with ``T``
as given 11-13 % of each sweep lands in the image, on the poles, cars and road markings; with its inverse 8-9 %,
at the wrong places.

**Distortion**: the images are the raw camera images. The tools undistort them with
``cv2.initUndistortRectifyMap(K, D, I, K)`` (the same K) before projecting, which is exactly an OpenCV
``plumb_bob`` camera with that K and D: the rig's intrinsics say so, and :func:`calibbev.data.preprocess.undistort`
yields the pinhole image the calibration describes. With a 3x4 ``K`` the tool applies no distortion; its fourth
column (a baseline) is folded into the camera pose as for KITTI.

The rig of a frame: the LiDAR is the base frame (sensor id ``lidar``, identity extrinsic), the camera (sensor id
``camera``) hangs off it with ``inv(camera_T_lidar)``. The ids are the same for every frame so that frames can be
compared; the tool's own sensor names (``top_center_lidar``, ``center_camera``) are in ``rig.metadata``. Every frame
carries its own ``gt_rig`` (the samples come from different vehicles and days); the source's ``rig`` is the first
frame's. The calibration is the tool's published result, not a certified ground truth.

Image size comes from the image itself: the bundled manual sample's intrinsic file declares 1920x1080
(``img_dist_w``/``img_dist_h``) for a 1920x1200 image, and its points line up with the 1200-row image. A declared
size that differs is kept in ``frame.meta["declared_image_size"]``.

Per-point fields: the PCD's ``ring`` (uint16) and per-point time (a field named ``timestamp``, ``time`` or ``t``,
float seconds) go to ``frame.meta["point_fields"]["lidar"] = {"ring": (P,), "time": (P,)}``, aligned with
``frame.clouds["lidar"].points`` after non-finite points are dropped; ``time`` is float64 seconds after the sweep's
earliest point (which is the frame's stamp when the times are absolute, below). A field the file lacks is absent
from the dict. The times also go to the sweep as ``LidarSweep.time_ns`` (ns from the frame's stamp), unless they
are broken (not one per point, non-finite, spread over more than 2 s): then the sweep has none and
``frame.meta["point_times_ignored"] = {"lidar": reason}``.

Timestamps: a sweep whose point times are absolute (Unix seconds, after 1973) is stamped with its earliest point
(the sweep start; the bundled sweeps span 0.1 s); the image has no time of its own and gets the same stamp. A frame
without point times gets a nominal stamp (its position in the source x 100 ms). ``frame.meta["timestamp_source"]``
is ``"pcd_point_time"`` or ``"nominal_10hz"``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from calibbev.data.files import IMAGE_EXTENSIONS, DecodeLimits, read_image, read_image_size, read_pcd_with_fields
from calibbev.data.frame import MAX_POINT_TIME_NS, CameraImage, Frame, LidarSweep
from calibbev.data.kitti_calib import split_projection
from calibbev.errors import (
    BadInputError,
    CalibBEVError,
    CorruptFileError,
    InsufficientDataError,
    LimitExceededError,
    NotFoundError,
)
from calibbev.geometry import se3_inverse
from calibbev.rig import Extrinsic, Intrinsics, Rig, Sensor

LIDAR_ID = "lidar"
CAMERA_ID = "camera"
AUTO_CALIB = "calib.txt"
NOMINAL_PERIOD_NS = 100_000_000
DATASET_LIMITS = DecodeLimits(max_bytes=1 << 30, max_points=20_000_000)
ORTHONORMAL_TOL = 1e-3
MAX_JSON_BYTES = 16 * 2**20
RING_FIELDS = ("ring",)
TIME_FIELDS = ("timestamp", "time", "t")
#: Point times above this (seconds) are absolute Unix times (after 1973), not offsets within the sweep.
ABSOLUTE_TIME_S = 1e8


@dataclass(frozen=True)
class OpenCalibCalibration:
    """One camera's calibration as the tool gives it: ``K (3, 3)``, ``D`` (OpenCV order), ``camera_T_lidar (4, 4)``
    (LiDAR -> camera), the declared image size (or None) and the tool's sensor names."""

    K: np.ndarray
    D: tuple[float, ...]
    camera_T_lidar: np.ndarray
    declared_size: tuple[int, int] | None
    lidar_name: str
    camera_name: str
    source: str  # the calibration file(s)


# ----------------------------------------------------------------------------------------------------------------------
# Calibration files
# ----------------------------------------------------------------------------------------------------------------------


def _check_pose(T: np.ndarray, where: str) -> np.ndarray:
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CorruptFileError(f"{where}: the extrinsic must be a finite 3x4 or 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise CorruptFileError(f"{where}: the extrinsic's last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=ORTHONORMAL_TOL) or np.linalg.det(R) <= 0:
        raise CorruptFileError(f"{where}: the extrinsic's rotation is not orthonormal with det +1 "
                               f"(det {np.linalg.det(R):.6g})")
    return T


def read_auto_calib(path: str | Path) -> OpenCalibCalibration:
    """CalibAnything's ``calib.txt``: ``K:`` (9 or 12 values), ``D:`` (0, 4, 5 or 8), ``T:`` (12 or 16)."""
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"OpenCalib calibration file not found: {p}")
    vals: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or key not in ("K", "D", "T"):
            raise CorruptFileError(f"{p}:{lineno}: expected 'K:', 'D:' or 'T:' followed by numbers, got "
                                   f"{line[:60]!r}")
        try:
            arr = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise CorruptFileError(f"{p}:{lineno}: non-numeric value in {key}") from None
        if not np.all(np.isfinite(arr)):
            raise CorruptFileError(f"{p}:{lineno}: {key} has non-finite values")
        if key in vals:
            raise CorruptFileError(f"{p}:{lineno}: {key} is given twice")
        vals[key] = arr
    for key in ("K", "T"):
        if key not in vals:
            raise CorruptFileError(f"{p}: missing {key}:")
    K, D, T = vals["K"], vals.get("D", np.zeros(0)), vals["T"]
    if K.size not in (9, 12):
        raise CorruptFileError(f"{p}: K has {K.size} values, expected 9 (3x3) or 12 (3x4)")
    if D.size not in (0, 4, 5, 8):
        raise CorruptFileError(f"{p}: D has {D.size} values, expected 0, 4, 5 or 8")
    if T.size not in (12, 16):
        raise CorruptFileError(f"{p}: T has {T.size} values, expected 12 (3x4) or 16 (4x4)")
    cam_T_lidar = _check_pose(T.reshape(-1, 4), str(p))
    Kmat = K.reshape(3, -1)
    if Kmat.shape == (3, 4):  # a projection matrix: K [I | b]; the tool applies no distortion then
        K3, camk_T_cam0 = split_projection(Kmat)
        cam_T_lidar = camk_T_cam0 @ cam_T_lidar
        D = np.zeros(0)
    else:
        K3 = Kmat
    return OpenCalibCalibration(K=K3, D=tuple(float(d) for d in D), camera_T_lidar=cam_T_lidar, declared_size=None,
                                lidar_name="lidar", camera_name="camera", source=p.name)


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise NotFoundError(f"OpenCalib calibration file not found: {path}")
    if path.stat().st_size > MAX_JSON_BYTES:
        raise LimitExceededError(f"{path}: over {MAX_JSON_BYTES} bytes, the limit for a calibration file")
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{path}: not valid JSON ({exc})") from None


def _get(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict):
        raise CorruptFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if key not in obj:
        raise CorruptFileError(f"{where}: missing {key!r}")
    return obj[key]


def _record(path: Path) -> tuple[str, dict[str, Any]]:
    """The one top-level entry of an OpenCalib parameter file: ``(name, record)``."""
    doc = _load_json(path)
    if not isinstance(doc, dict) or len(doc) != 1 or not isinstance(next(iter(doc.values())), dict):
        raise CorruptFileError(f"{path}: expected one top-level entry {{\"<name>\": {{...}}}}")
    return next(iter(doc.items()))


def _matrix(obj: Any, shape: tuple[int, int] | None, where: str) -> np.ndarray:
    data = _get(obj, "data", where)
    try:
        M = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise CorruptFileError(f"{where}: 'data' must be a list of rows of numbers") from None
    if M.ndim != 2:
        raise CorruptFileError(f"{where}: 'data' must be a list of rows, got {M.ndim} dimension(s)")
    rows, cols = obj.get("rows"), obj.get("cols")
    if isinstance(rows, int) and isinstance(cols, int) and M.shape != (rows, cols):
        raise CorruptFileError(f"{where}: 'data' is {M.shape[0]}x{M.shape[1]} but rows/cols say {rows}x{cols}")
    if shape is not None and M.shape != shape:
        raise CorruptFileError(f"{where}: expected a {shape[0]}x{shape[1]} matrix, got {M.shape[0]}x{M.shape[1]}")
    if not np.all(np.isfinite(M)):
        raise CorruptFileError(f"{where}: non-finite values")
    return M


def read_manual_calib(intrinsic: str | Path, extrinsic: str | Path) -> OpenCalibCalibration:
    """The manual tool's ``<camera>-intrinsic.json`` and ``<lidar>-to-<camera>-extrinsic.json``."""
    ip, ep = Path(intrinsic), Path(extrinsic)
    iname, irec = _record(ip)
    ename, erec = _record(ep)
    iparam = _get(irec, "param", f"{ip}: {iname}")
    K = _matrix(_get(iparam, "cam_K", f"{ip}: {iname}.param"), (3, 3), f"{ip}: {iname}.param.cam_K")
    dist = iparam.get("cam_dist")
    D = _matrix(dist, None, f"{ip}: {iname}.param.cam_dist").ravel() if dist is not None else np.zeros(0)
    if D.size not in (0, 4, 5, 8):
        raise CorruptFileError(f"{ip}: cam_dist has {D.size} values, expected 0, 4, 5 or 8")
    w, h = iparam.get("img_dist_w"), iparam.get("img_dist_h")
    declared = (int(w), int(h)) if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0 else None
    camera = str(irec.get("sensor_name") or iname.removesuffix("-intrinsic"))
    eparam = _get(erec, "param", f"{ep}: {ename}")
    T = _check_pose(_matrix(_get(eparam, "sensor_calib", f"{ep}: {ename}.param"), None,
                            f"{ep}: {ename}.param.sensor_calib"), f"{ep}: {ename}.param.sensor_calib")
    target = erec.get("target_sensor_name")
    if target is not None and target != camera:
        raise CorruptFileError(f"{ep}: the extrinsic maps into {target!r}, but {ip.name} is for {camera!r}")
    lidar = str(erec.get("sensor_name") or ename.split("-to-")[0])
    return OpenCalibCalibration(K=K, D=tuple(float(d) for d in D), camera_T_lidar=T, declared_size=declared,
                                lidar_name=lidar, camera_name=camera, source=f"{ip.name}, {ep.name}")


def rig_from_opencalib(calib: OpenCalibCalibration, width: int, height: int, name: str = "opencalib") -> Rig:
    """The rig of one frame: ``lidar`` at the base, ``camera`` at ``inv(camera_T_lidar)`` with the tool's K and D
    (``plumb_bob`` when D is non-zero) for a ``width x height`` image."""
    D = [float(d) for d in calib.D]
    distorted = any(d != 0 for d in D)
    try:
        intr = Intrinsics.from_K(calib.K, width=width, height=height,
                                 distortion_model="plumb_bob" if distorted else "none", D=D if distorted else [])
        base_T_cam = se3_inverse(calib.camera_T_lidar)
        sensors = [
            Sensor(id=LIDAR_ID, type="lidar", frame_id=LIDAR_ID, topic=f"/{calib.lidar_name}",
                   extrinsic=Extrinsic.from_matrix("base_link", np.eye(4), source="calibrated")),
            Sensor(id=CAMERA_ID, type="camera", frame_id=f"{CAMERA_ID}_optical", topic=f"/{calib.camera_name}",
                   intrinsics=intr, extrinsic=Extrinsic.from_matrix("base_link", base_T_cam, source="calibrated")),
        ]
    except (ValidationError, BadInputError) as exc:
        msg = exc.message if isinstance(exc, CalibBEVError) else "; ".join(e["msg"] for e in exc.errors())
        raise CorruptFileError(f"{calib.source}: {msg}") from None
    return Rig(name=name, base_frame="base_link", sensors=sensors,
               metadata={"source": "opencalib", "calibration": calib.source,
                         "sensor_names": {LIDAR_ID: calib.lidar_name, CAMERA_ID: calib.camera_name}})


# ----------------------------------------------------------------------------------------------------------------------
# Source
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _FrameFiles:
    frame_id: str  # path of the sweep relative to the root, without .pcd
    layout: str  # "auto_calib" or "manual_calib"
    pcd: Path
    image: Path
    calib: tuple[Path, ...]  # (calib.txt,) or (intrinsic.json, extrinsic.json)


def _image_for(pcd: Path) -> Path:
    found = [pcd.with_suffix(ext) for ext in IMAGE_EXTENSIONS if pcd.with_suffix(ext).is_file()]
    if not found:
        names = ", ".join(pcd.with_suffix(e).name for e in IMAGE_EXTENSIONS)
        raise NotFoundError(f"OpenCalib frame {pcd}: no image beside it (expected one of {names})")
    if len(found) > 1:
        raise BadInputError(f"OpenCalib frame {pcd}: several images beside it ({', '.join(f.name for f in found)})")
    return found[0]


def _one(folder: Path, pattern: str, what: str) -> Path:
    found = sorted(folder.glob(pattern))
    if not found:
        raise NotFoundError(f"OpenCalib {what} file ({pattern}) not found in {folder}")
    if len(found) > 1:
        raise BadInputError(f"{folder}: several {what} files ({', '.join(f.name for f in found)}); expected one")
    return found[0]


def discover_frames(root: Path) -> list[_FrameFiles]:
    """Every ``*.pcd`` under ``root`` with its image and calibration (see the module docstring), sorted by path."""
    out = []
    pcds = [root] if root.is_file() else sorted(root.rglob("*.pcd"))
    for pcd in pcds:
        if pcd.suffix.lower() != ".pcd":
            raise BadInputError(f"{pcd}: expected a .pcd sweep or a folder holding some")
        image = _image_for(pcd)
        folder = pcd.parent
        rel = pcd.relative_to(root.parent if root.is_file() else root).with_suffix("").as_posix()
        if pcd.name == "calib.pcd":
            calib = folder / AUTO_CALIB
            if not calib.is_file():
                raise NotFoundError(f"OpenCalib calibration file not found: {calib} (for {pcd.name})")
            out.append(_FrameFiles(rel, "auto_calib", pcd, image, (calib,)))
        else:
            intr = _one(folder, "*-intrinsic.json", "intrinsic")
            extr = _one(folder, "*-extrinsic.json", "extrinsic")
            out.append(_FrameFiles(rel, "manual_calib", pcd, image, (intr, extr)))
    return out


class OpenCalibSource:
    """Frames of OpenCalib's ``lidar2camera`` samples under ``root`` (see the module docstring).

    Args:
        root: a folder (searched recursively for ``*.pcd``) or one ``.pcd`` file.
        limits: decode limits for each file.

    The files of every frame are located on construction (a missing image or calibration file is a
    :class:`NotFoundError` naming it); calibrations are parsed when their frame's rig is first needed, images and
    sweeps when a frame is produced. A small set of unrelated frames is one split.
    """

    def __init__(self, root: str | Path, limits: DecodeLimits = DATASET_LIMITS) -> None:
        self.root = Path(root)
        if not self.root.exists():
            raise NotFoundError(f"OpenCalib data not found: {self.root}")
        self.limits = limits
        self._frames = discover_frames(self.root)
        if not self._frames:
            raise InsufficientDataError(f"no .pcd sweeps under {self.root}")
        self._calibs: dict[tuple[Path, ...], OpenCalibCalibration] = {}
        self._rigs: dict[tuple[tuple[Path, ...], int, int], Rig] = {}
        self.rig: Rig = self.rig_for(0)

    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self._frames]

    def calibration(self, i: int) -> OpenCalibCalibration:
        """The tool's calibration of frame ``i`` (parsed once per calibration file)."""
        ff = self._frames[i]
        if ff.calib not in self._calibs:
            self._calibs[ff.calib] = (read_auto_calib(ff.calib[0]) if ff.layout == "auto_calib"
                                      else read_manual_calib(*ff.calib))
        return self._calibs[ff.calib]

    def rig_for(self, i: int, size: tuple[int, int] | None = None) -> Rig:
        """The rig of frame ``i`` for its image size (read from the image header unless given)."""
        ff = self._frames[i]
        w, h = size or read_image_size(ff.image)
        key = (ff.calib, w, h)
        if key not in self._rigs:
            self._rigs[key] = rig_from_opencalib(self.calibration(i), w, h, name=f"opencalib-{ff.layout}")
        return self._rigs[key]

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self._frames)):
            yield self[k]

    def __getitem__(self, i: int) -> Frame:
        n = len(self._frames)
        k = i + n if i < 0 else i
        if not 0 <= k < n:
            raise IndexError(f"frame {i} is out of range ({n} frames)")
        return self._load(k)

    def _load(self, k: int) -> Frame:
        ff = self._frames[k]
        img = read_image(ff.image, self.limits)
        rig = self.rig_for(k, (img.shape[1], img.shape[0]))
        cloud, fields = read_pcd_with_fields(ff.pcd, on_nonfinite="drop", limits=self.limits)
        extra: dict[str, np.ndarray] = {}
        ring = next((fields[f] for f in RING_FIELDS if f in fields), None)
        if ring is not None:
            extra["ring"] = ring
        t = next((fields[f] for f in TIME_FIELDS if f in fields and fields[f].dtype.kind == "f"), None)
        stamp, source = k * NOMINAL_PERIOD_NS, "nominal_10hz"
        if t is not None and t.ndim == 1:
            t = t.astype(np.float64)
            finite = t[np.isfinite(t)]
            if finite.size and float(finite.max()) > ABSOLUTE_TIME_S:
                t0 = float(finite.min())
                stamp, source = round(t0 * 1e9), "pcd_point_time"
                extra["time"] = t - stamp / 1e9
            elif finite.size:
                extra["time"] = t - float(finite.min())
        time_ns, issue = _sweep_times(extra.get("time"), len(cloud.points))
        calib = self.calibration(k)
        meta: dict[str, Any] = {
            "dataset": "opencalib", "layout": ff.layout, "frame_id": ff.frame_id,
            "files": {LIDAR_ID: ff.pcd.name, CAMERA_ID: ff.image.name, "calibration": [p.name for p in ff.calib]},
            "timestamp_source": source, "point_fields": {LIDAR_ID: extra},
            "nonfinite_dropped": {LIDAR_ID: cloud.n_nonfinite},
        }
        if issue is not None:
            meta["point_times_ignored"] = {LIDAR_ID: issue}
        if calib.declared_size is not None and calib.declared_size != (img.shape[1], img.shape[0]):
            meta["declared_image_size"] = list(calib.declared_size)
        frame = Frame(timestamp_ns=stamp, images={CAMERA_ID: CameraImage(img, stamp)},
                      clouds={LIDAR_ID: LidarSweep(cloud.points, stamp, time_ns=time_ns)}, gt_rig=rig, index=k,
                      meta=meta)
        frame.check_against(rig)
        return frame


def _sweep_times(t: np.ndarray | None, n: int) -> tuple[np.ndarray | None, str | None]:
    """``LidarSweep.time_ns`` from the per-point times (float seconds from the frame's stamp, aligned with the
    points), or ``(None, why)`` for a broken field, which is then ignored (the sweep is used without times; the
    reason is kept in ``frame.meta["point_times_ignored"]``): ``length`` (not one time per point), ``nonfinite``,
    ``implausible`` (spread over more than :data:`~calibbev.data.frame.MAX_POINT_TIME_NS`: another unit)."""
    if t is None:
        return None, None
    if t.ndim != 1 or len(t) != n:
        return None, "length"
    if not np.isfinite(t).all():
        return None, "nonfinite"
    ns = np.round(t * 1e9)
    if ns.size and (float(np.abs(ns).max()) > MAX_POINT_TIME_NS):
        return None, "implausible"
    return ns.astype(np.int64), None


__all__ = ["OpenCalibCalibration", "OpenCalibSource", "discover_frames", "read_auto_calib", "read_manual_calib",
           "rig_from_opencalib"]
