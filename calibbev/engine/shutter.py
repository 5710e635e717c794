"""Rolling-shutter cameras: each LiDAR sample is seen at the instant of the image line it falls on.

A rolling-shutter camera (:class:`calibbev.rig.RollingShutter`) reads its lines out one after another over its
readout time. On a moving rig every line sees the scene from where the rig was at that line's instant: at 10 m/s a
30 ms readout puts the first and the last line 0.3 m apart, and a camera taken as captured at one instant is then
misaligned by a shear no extrinsic can undo (the edge solve would bend the extrinsic toward the middle of it).

A sample projecting onto a line read ``δ`` after the image's stamp ``t_c`` is seen through
``c_T_base · base(t_c + δ)_T_base(t_c) · base(t_c)_T_base(t_s) · base_T_lidar · p``: the line's motion acts after the
camera's own motion (:mod:`calibbev.engine.motion`), at constant velocity over the readout
(``frame.meta["readout_motion"]``, :mod:`calibbev.data.ego_motion`). The line is where the sample lands in the raw
image (the readout runs over the sensor's lines, before undistortion) at the pose the decision starts from. The line
and its instant depend on each other (the rig moves while the lines are read: a point 4 m away at 15 m/s moves a
tenth of the image over a 40 ms readout), so the instant is found by a few fixed-point steps, line -> instant ->
pose -> line (:data:`LINE_ITERATIONS`). It is then held fixed through the solve: within the refinement's basin (a
few degrees) a sample moves a few dozen lines at most, a small part of a readout.
"""

from __future__ import annotations

import numpy as np

from calibbev.data.preprocess import distort_points
from calibbev.engine.motion import scaled_motion
from calibbev.rig import Intrinsics, RollingShutter

#: fixed-point steps line -> instant -> pose -> line (the first from the image's stamp): each shrinks the instant's
#: error by the share of the image a point moves over the readout (a tenth for a point 4 m away at 15 m/s over 40 ms)
LINE_ITERATIONS = 3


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


def line_instants(shutter: RollingShutter, intr: Intrinsics, c_T_x: np.ndarray, x_T_l: np.ndarray, xyz: np.ndarray,
                  step: np.ndarray, d_ns: int, rotvec: np.ndarray, iterations: int | None = None,
                  start: np.ndarray | None = None) -> np.ndarray:
    """The instants ``δ (N,)`` (s from the image's stamp) of the lines the points ``xyz (N, 3)`` (LiDAR frame) land
    on when seen through ``c_T_x · X(t_c + δ)_T_X(t_c) · x_T_l``: ``X`` is the frame the readout's motion ``step``
    over ``d_ns`` is in (the rig's: ``c_T_x = cam_T_base``, ``x_T_l`` the camera's motion and the LiDAR's pose; or
    the LiDAR's own: ``c_T_x = cam_T_lidar``, ``x_T_l = I``), ``rotvec`` the step's rotation vector. Found by
    fixed-point steps line -> instant -> pose -> line: from the image's stamp (:data:`LINE_ITERATIONS` steps when
    ``iterations`` is None), or ``iterations`` more (1 when None) from the instants ``start (N,)`` found at a nearby
    pose. :func:`line_motion` turns them into each point's motion."""
    q = np.asarray(xyz, np.float64) @ np.asarray(x_T_l, np.float64)[:3, :3].T + np.asarray(x_T_l, np.float64)[:3, 3]
    if start is None:
        offsets = line_offsets_s(shutter, intr, c_T_x, q)
        n = (LINE_ITERATIONS if iterations is None else iterations) - 1
    else:
        offsets, n = np.asarray(start, np.float64), (1 if iterations is None else iterations)
    for _ in range(n):
        L = line_motion(step, d_ns, offsets, rotvec)
        moved = np.einsum("nij,nj->ni", L[:, :3, :3], q) + L[:, :3, 3]
        offsets = line_offsets_s(shutter, intr, c_T_x, moved)
    return offsets


def line_motion(step: np.ndarray, d_ns: int, offsets_s: np.ndarray, rotvec: np.ndarray | None = None) -> np.ndarray:
    """``X(t_c + δ_i)_T_X(t_c) (N, 4, 4)``, the motion to each line's instant ``δ_i = offsets_s (N,)`` at constant
    velocity, from the motion ``step = X(t_c + d)_T_X(t_c)`` over ``d_ns`` (the readout motion, in the frame ``X``
    the camera's motion is known in: the rig's, or the LiDAR's own; ``rotvec``: its rotation vector, if known)."""
    return scaled_motion(step, np.asarray(offsets_s, np.float64) * 1e9 / float(d_ns), rotvec)


__all__ = ["LINE_ITERATIONS", "line_instants", "line_motion", "line_offsets_s"]
