"""Rolling-shutter cameras: each LiDAR sample is seen at the instant of the image line it falls on.

A rolling-shutter camera (:class:`calibbev.rig.RollingShutter`) reads its lines out one after another over its
readout time. On a moving rig every line sees the scene from where the rig was at that line's instant: at 10 m/s a
30 ms readout puts the first and the last line 0.3 m apart, and a camera taken as captured at one instant is then
misaligned by a shear no extrinsic can undo (the edge solve would bend the extrinsic toward the middle of it).

A sample projecting onto a line read ``δ`` after the image's stamp ``t_c`` is seen through
``c_T_base · base(t_c + δ)_T_base(t_c) · base(t_c)_T_base(t_s) · base_T_lidar · p``: the line's motion acts after the
camera's own motion (:mod:`calibbev.engine.motion`), at constant velocity over the readout
(``frame.meta["readout_motion"]``, :mod:`calibbev.data.ego_motion`). The line is found where the sample projects at
the pose the decision starts from, in the raw image (the readout runs over the sensor's lines, before undistortion);
within the refinement's basin (a few degrees) a sample moves a few dozen lines at most, a small part of a readout.
"""

from __future__ import annotations

import numpy as np

from calibbev.data.preprocess import distort_points
from calibbev.engine.motion import scaled_motion
from calibbev.rig import Intrinsics, RollingShutter


def line_offsets_s(shutter: RollingShutter, intr: Intrinsics, c_T_l: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Per point ``xyz (N, 3)`` (LiDAR frame, camera pose ``c_T_l`` 4x4): the instant of the raw image's line it
    projects onto, seconds from the image's stamp ``(N,)``. Points behind the camera take the middle line's (they
    are out of view: any instant serves)."""
    xyz = np.asarray(xyz, np.float64)
    pc = xyz @ np.asarray(c_T_l, np.float64)[:3, :3].T + np.asarray(c_T_l, np.float64)[:3, 3]
    front = pc[:, 2] > 1e-3
    xy = np.zeros((len(pc), 2))
    xy[front] = pc[front, :2] / pc[front, 2:3]
    uv, _ = distort_points(xy, intr)
    uv[~front] = (intr.width / 2 - 0.5, intr.height / 2 - 0.5)
    return shutter.line_offset_s(uv[:, 0], uv[:, 1], intr.width, intr.height)


def line_motion(step: np.ndarray, d_ns: int, offsets_s: np.ndarray) -> np.ndarray:
    """``X(t_c + δ_i)_T_X(t_c) (N, 4, 4)``, the motion to each line's instant ``δ_i = offsets_s (N,)`` at constant
    velocity, from the motion ``step = X(t_c + d)_T_X(t_c)`` over ``d_ns`` (the readout motion, in the frame ``X``
    the camera's motion is known in: the rig's, or the LiDAR's own)."""
    return scaled_motion(step, np.asarray(offsets_s, np.float64) * 1e9 / float(d_ns))


__all__ = ["line_motion", "line_offsets_s"]
