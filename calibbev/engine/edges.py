"""The edge-alignment stage: LiDAR edges on image edges (:mod:`calibbev.edge_align`), after the network.

:func:`edge_stage` polishes the network's aggregate with all cameras and the edge frames at once, from two starts (the
network's estimate and the prior, or the network's estimate moved by 3° / 0.15 m), and trusts the objective only when
both land on the same solution and that solution is within ``edge_max_change_deg`` / ``_m`` of the network's. Then
each camera alone is solved for its rotation and a focal-length scale, started from the fused solution; suspects are
left out of a final fused solve, and a delete-a-group jackknife over frames gives the uncertainty. docs/RESULTS.md
("Edge alignment") has the rules and their measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from calibbev.aggregate import residuals
from calibbev.data.preprocess import undistort
from calibbev.edge_align import AlignConfig, AlignResult, EdgeMap, EdgeProblem, LidarEdges, View, edge_map, lidar_edges
from calibbev.engine.inference import FrameInput
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import euler_zyx_to_matrix, make_se3, matrix_to_axis_angle, se3_inverse
from calibbev.results import EdgeAlignment, RotTrans, Uncertainty
from calibbev.rig import Rig

# The fused solve: coarse to fine, rotation first at the coarse scales (its basin reaches ~6° / 0.3 m on the simulator,
# docs/RESULTS.md). A camera alone: rotation only (one camera pins the translation down weakly) and a common scale of
# its focal lengths (wrong intrinsics), a shorter schedule, and, when its local solution moved, six more starts ±5°
# (a wrong camera is usually farther off than the basin).
_FUSED = AlignConfig(taus_px=(48.0, 24.0, 12.0, 6.0, 3.0, 1.5), rotation_first_px=24.0)
_REFIT = AlignConfig(taus_px=(6.0, 3.0, 1.5))
_JACKKNIFE = AlignConfig(taus_px=(1.5,), iterations=6)
_CAMERA = AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, focal=True)
_CAMERA_SEARCH = _CAMERA.replace(starts_deg=5.0)
_SEARCH_GATE_DEG = 0.3  # a camera whose local solution moved more than this gets the multi-start search


@dataclass
class EdgeFrame:
    samples: LidarEdges
    maps: dict[str, EdgeMap]  # camera id -> its image's edge map (undistorted image, so the rig's K applies)


@dataclass
class EdgeOutcome:
    pose: np.ndarray  # the rig_T_lidar the result reports
    report: EdgeAlignment
    own: dict[str, np.ndarray]  # camera id -> rig_T_lidar from that camera alone
    uncertainty: Uncertainty | None  # jackknife, when applied
    focal: dict[str, float] = field(default_factory=dict)  # camera id -> focal-length scale its own solution needs


def edge_frames(rig: Rig, inputs: list[FrameInput], idx: list[int], lid: str) -> list[EdgeFrame]:
    out = []
    for i in idx:
        f = inputs[i].frame
        maps = {}
        for cid, im in f.images.items():
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            maps[cid] = edge_map(undistort(im.image, intr) if intr.is_distorted else im.image)
        out.append(EdgeFrame(lidar_edges(f.clouds[lid].points), maps))
    return out


def _views(rig: Rig, frames: list[EdgeFrame], cams: list[str], alone: bool = False) -> tuple[list[View], list[int]]:
    """Fused views (``c_T_a = cam_T_rig``; the rig pose of the LiDAR is solved for) or, with ``alone``, one camera's
    views with ``c_T_a = I`` (its cam_T_lidar is solved for); with each view's frame index."""
    out, frame_of = [], []
    for k, ef in enumerate(frames):
        for cid in cams:
            if cid in ef.maps and len(ef.samples):
                intr = rig.sensor(cid).intrinsics
                assert intr is not None
                c_T_a = np.eye(4) if alone else se3_inverse(rig.base_T(cid))
                out.append(View(c_T_a, intr.K, ef.maps[cid], ef.samples, cid))
                frame_of.append(k)
    return out, frame_of


def _jackknife(problem: EdgeProblem, frame_of: list[int], use: np.ndarray, pose: np.ndarray, groups: int = 5
               ) -> Uncertainty | None:
    """Standard error of the fused solution by the delete-a-group jackknife over frames (rotation deg, m)."""
    n_frames = len(set(frame_of))
    g = min(groups, n_frames)
    if g < 3:
        return None
    fr = np.asarray(frame_of)
    dev = []
    for k in range(g):
        r = problem.solve(pose, _JACKKNIFE, use=use & (fr % g != k))
        rel = se3_inverse(pose) @ r.a_T_lidar
        dev.append(np.r_[np.degrees(matrix_to_axis_angle(rel[:3, :3])), r.a_T_lidar[:3, 3] - pose[:3, 3]])
    d = np.array(dev)
    var = (g - 1) / g * ((d - d.mean(0)) ** 2).sum(0)
    return Uncertainty(rot_deg=float(np.sqrt(var[:3].sum())), trans_m=float(np.sqrt(var[3:].sum())),
                       bootstrap=None, method="jackknife")


def edge_stage(rig: Rig, frames: list[EdgeFrame], pose_net: np.ndarray, prior: np.ndarray,
                opts: CalibrationOptions) -> EdgeOutcome | None:
    """Fused edge alignment from two starts (trusted only when they agree), each camera alone, suspects left out of
    a final solve, and the jackknife. None when there are too few edge samples in view."""
    cams = [c.id for c in rig.cameras]
    views, frame_of = _views(rig, frames, cams)
    if not views:
        return None
    problem = EdgeProblem(views)
    # Two starts: the network's estimate, and the prior (or, when the two are close, the network's estimate moved by
    # 3° / 0.15 m). The objective is trusted only when both land on the same solution: on the simulator they do from
    # anywhere inside the basin, while on an ambiguous scene (one camera, texture-rich images, motion) they do not.
    d_rot, d_trans = residuals(prior[None], pose_net)
    second: Literal["network", "prior"] = "prior"
    start_b = prior
    if d_rot[0] <= 0.5 and d_trans[0] <= 0.05:
        second, start_b = "network", pose_net @ make_se3(euler_zyx_to_matrix(np.radians([3.0, 0.0, 0.0])),
                                                         np.array([0.15, 0.0, 0.0]))
    sol_a = problem.solve(pose_net, _FUSED)
    sol_b = problem.solve(start_b, _FUSED)
    cost_at_network = sol_a.cost_start
    best, start = (sol_a, "network") if sol_a.cost <= sol_b.cost else (sol_b, second)
    gap_rot, gap_trans = residuals(sol_a.a_T_lidar[None], sol_b.a_T_lidar)
    agree = gap_rot[0] <= opts.edge_agree_deg and gap_trans[0] <= opts.edge_agree_m
    if best.samples < opts.edge_min_samples:
        return None

    def report(final_pose: np.ndarray, final: AlignResult, applied: bool, reason: str,
               excluded: list[str]) -> EdgeAlignment:
        rot_c, trans_c = residuals(final_pose[None], pose_net)
        return EdgeAlignment(
            applied=applied, reason=reason, start=start, network_rig_T_lidar=pose_net.tolist(),
            change_from_network=RotTrans(rot_deg=float(rot_c[0]), trans_m=float(trans_c[0])), frames=len(frames),
            samples=final.samples, inliers=final.inliers, cost_start=float(cost_at_network), cost=float(final.cost),
            excluded_cameras=excluded)

    if not agree:
        why = (f"not applied: the solutions from two starts are {gap_rot[0]:.2f}° / {gap_trans[0]:.3f} m apart "
               f"(limits {opts.edge_agree_deg}° / {opts.edge_agree_m} m): the edge objective has no single optimum "
               "here (too few cameras or frames, images whose edges are mostly texture, or motion)")
        return EdgeOutcome(pose_net, report(best.a_T_lidar, best, False, why, []), {}, None)
    pose = best.a_T_lidar

    # each camera alone: its own rotation and focal-length scale, started from the fused solution
    own: dict[str, np.ndarray] = {}
    focal: dict[str, float] = {}
    for cid in cams:
        mine = _views(rig, frames, [cid], alone=True)[0]
        if not mine:
            continue
        rig_T_cam = rig.base_T(cid)
        s = se3_inverse(rig_T_cam) @ pose
        cam_problem = EdgeProblem(mine)
        r = cam_problem.solve(s, _CAMERA)
        if r.samples < 50:
            continue
        if residuals((rig_T_cam @ r.a_T_lidar)[None], pose)[0][0] > _SEARCH_GATE_DEG:
            r2 = cam_problem.solve(s, _CAMERA_SEARCH)
            r = r2 if r2.cost < r.cost else r
        own[cid] = rig_T_cam @ r.a_T_lidar
        focal[cid] = r.focal_scale

    suspects = []
    for cid, T in own.items():
        rr, tt = residuals(T[None], pose)
        if rr[0] > opts.suspect_rot_deg or tt[0] > opts.suspect_trans_m or \
                abs(focal[cid] - 1.0) > opts.suspect_focal_frac:
            suspects.append(cid)
    good = [c for c in cams if c not in suspects]
    excluded = suspects if len(good) >= 2 else []
    use = np.ones(len(views), bool)
    final = best
    if excluded:
        use = np.array([v.camera_id in good for v in views])
        final = problem.solve(pose, _REFIT, use=use)
        pose = final.a_T_lidar
    rot_c, trans_c = residuals(pose[None], pose_net)
    if rot_c[0] > opts.edge_max_change_deg or trans_c[0] > opts.edge_max_change_m:
        why = (f"not applied: the edge solution is {rot_c[0]:.2f}° / {trans_c[0]:.3f} m from the network's "
               f"estimate (limits {opts.edge_max_change_deg}° / {opts.edge_max_change_m} m): too far for a polish")
        return EdgeOutcome(pose_net, report(pose, final, False, why, excluded), {}, None)
    why = (f"LiDAR edges on image edges: mean robust cost {cost_at_network:.3f} at the network's estimate, "
           f"{final.cost:.3f} after ({final.inliers} of {final.samples} samples within 1.5 px of an edge); "
           f"the two starts agree to {gap_rot[0]:.3f}° / {gap_trans[0]:.4f} m")
    return EdgeOutcome(pose, report(pose, final, True, why, excluded), own,
                        _jackknife(problem, frame_of, use, pose), focal)
