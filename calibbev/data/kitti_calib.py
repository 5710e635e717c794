"""KITTI calibration files: the object layout (``calib/NNNNNN.txt``: P0..P3, R0_rect, Tr_velo_to_cam) and the odometry
layout (``sequences/NN/calib.txt``: P0..P3, Tr), and the rig they describe.

The rig's base frame is the Velodyne frame (x forward, y left, z up, as REP-103), so the LiDAR's extrinsic is the
identity and each colour camera's is the inverse of its rectified extrinsic. A Velodyne point reaches cam2's pixels as
``P2 @ R0_rect @ Tr_velo_to_cam``; ``P2 = K [I | b]`` with ``b = K⁻¹ P2[:, 3]`` the cam0→cam2 offset (≈6 cm), so the
rectified cam2 pose is ``cam2_T_velo = [I b] @ R0_rect @ Tr_velo_to_cam``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibbev.errors import CorruptFileError, NotFoundError
from calibbev.geometry import se3_inverse
from calibbev.rig import Extrinsic, Intrinsics, Rig, Sensor

_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3), "R_rect": (3, 3),
           "Tr_velo_to_cam": (3, 4), "Tr": (3, 4), "Tr_imu_to_velo": (3, 4)}


def read_calib_file(path: str | Path, shapes: dict[str, tuple[int, ...]] | None = None, *,
                    text_keys: tuple[str, ...] = (), what: str = "KITTI calib file") -> dict[str, np.ndarray]:
    """Parse ``KEY: v v v ...`` lines into float64 arrays of the known ``shapes`` (default: the object benchmark's
    matrices; unknown keys are kept flat; ``text_keys`` are skipped). A missing file is a :class:`NotFoundError`; a
    malformed line, a non-numeric or non-finite value, or a known key with the wrong number of values a
    :class:`CorruptFileError` naming ``file:line``."""
    shapes = _SHAPES if shapes is None else shapes
    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"{what} not found: {p}")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        key = key.strip()
        if not sep or not key:
            raise CorruptFileError(f"{p}:{lineno}: expected 'KEY: values', got {line[:60]!r}")
        if key in text_keys:
            continue
        try:
            arr = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise CorruptFileError(f"{p}:{lineno}: non-numeric value in {key!r}") from None
        shape = shapes.get(key)
        if shape is not None:
            if arr.size != int(np.prod(shape)):
                raise CorruptFileError(f"{p}:{lineno}: {key} has {arr.size} values, expected {int(np.prod(shape))}")
            arr = arr.reshape(shape)
        if not np.all(np.isfinite(arr)):
            raise CorruptFileError(f"{p}:{lineno}: {key} has non-finite values")
        out[key] = arr
    return out


def _homogeneous(M: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[: M.shape[0], : M.shape[1]] = M
    return T


def split_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``P = K [I | b]`` -> ``(K (3, 3), camk_T_cam0 (4, 4))`` for a rectified KITTI projection matrix."""
    K = P[:, :3].copy()
    b = np.linalg.solve(K, P[:, 3])
    T = np.eye(4)
    T[:3, 3] = b
    return K, T


def _require(calib: dict[str, np.ndarray], key: str, path: str) -> np.ndarray:
    if key not in calib:
        raise CorruptFileError(f"{path}: missing {key}")
    return calib[key]


def rig_from_kitti_calib(
    calib: dict[str, np.ndarray],
    image_sizes: dict[str, tuple[int, int]],
    name: str = "kitti",
    source_name: str = "calib",
) -> Rig:
    """A rig with the Velodyne at the base and the colour cameras of ``image_sizes`` (``{"P2": (w, h), ...}``).

    Works for the object layout (``Tr_velo_to_cam`` + ``R0_rect``) and the odometry layout (``Tr``, already
    rectified; no R0_rect).
    """
    if "Tr_velo_to_cam" in calib:
        cam0_T_velo = _homogeneous(_require(calib, "R0_rect", source_name)) @ _homogeneous(calib["Tr_velo_to_cam"])
    else:
        cam0_T_velo = _homogeneous(_require(calib, "Tr", source_name))
    identity = Extrinsic.from_matrix("base_link", np.eye(4), source="calibrated")
    sensors = [Sensor(id="velodyne", type="lidar", frame_id="velodyne", topic="/kitti/velo/pointcloud",
                      extrinsic=identity)]
    for key, (w, h) in image_sizes.items():
        K, camk_T_cam0 = split_projection(_require(calib, key, source_name))
        cam_id = {"P2": "image_2", "P3": "image_3"}.get(key, key.lower())
        velo_T_cam = se3_inverse(camk_T_cam0 @ cam0_T_velo)
        sensors.append(
            Sensor(
                id=cam_id, type="camera", frame_id=f"camera_{cam_id}_rect",
                topic=f"/kitti/camera_color_{'left' if key == 'P2' else 'right'}/image_raw",
                intrinsics=Intrinsics.from_K(K, width=w, height=h),
                # The base frame coincides with the Velodyne frame at calibration time, so base_T_cam = velo_T_cam;
                # the cameras hang off the base (not the LiDAR) so that re-calibrating the LiDAR moves only it.
                extrinsic=Extrinsic.from_matrix("base_link", velo_T_cam, source="calibrated"),
            )
        )
    return Rig(name=name, base_frame="base_link", sensors=sensors)
