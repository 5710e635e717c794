"""Per-camera diagnostics: for each camera, its own estimate against the fused one, points in view and coverage, a
learned feature-alignment score and an image-edge alignment score (:mod:`calibbev.diagnostics`), and a status
(``ok`` / ``suspect`` / ``insufficient_data``) with a message a person can act on.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from calibbev.aggregate import residuals
from calibbev.data.preprocess import undistort
from calibbev.diagnostics import edge_score, feature_score, projection_stats
from calibbev.edge_align import LidarEdges
from calibbev.engine.edges import CameraCall
from calibbev.engine.inference import FrameInput, LoadedModel
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import se3_inverse, transform_points
from calibbev.results import CameraDiagnostics, RotTrans
from calibbev.rig import Rig


def camera_diagnostics(lm: LoadedModel, rig: Rig, inputs: list[FrameInput], diag_idx: list[int],
                        feats: dict[int, tuple[torch.Tensor, torch.Tensor]], cid: str, lid: str, pose: np.ndarray,
                        own: np.ndarray | None, opts: CalibrationOptions, call: CameraCall | None,
                        lidar_edges_of: dict[int, LidarEdges]) -> CameraDiagnostics:
    """One camera's diagnostics. ``own`` is its own estimate (from ``call``, the edge stage's judgement, or from the
    network's per-camera passes); only the edge stage's held-out evidence can make a camera ``suspect``."""
    focal = call.focal_scale if call is not None else None
    cam = rig.sensor(cid)
    intr = cam.intrinsics
    assert intr is not None
    cam_T_lidar = se3_inverse(rig.base_T(cid)) @ pose
    n_pts, cov, edges, fscores, frames_with = [], [], [], [], 0
    for i in diag_idx:
        x = inputs[i]
        if cid not in x.frame.images:
            continue
        frames_with += 1
        xyz = x.frame.clouds[lid].xyz
        if len(xyz) > 30_000:
            xyz = xyz[:: math.ceil(len(xyz) / 30_000)]
        n, c = projection_stats(xyz, intr.K, cam_T_lidar, intr.width, intr.height)
        n_pts.append(n * len(x.frame.clouds[lid]) / max(len(xyz), 1))
        cov.append(c)
        img = x.frame.images[cid].image
        if intr.is_distorted:
            img = undistort(img, intr)
        e = edge_score(img, xyz, intr.K, cam_T_lidar, lidar_edges_of[i])
        if e is not None:
            edges.append(e)
        if i in feats and cid in x.pf.camera_ids:
            j = x.pf.camera_ids.index(cid)
            f_rgb, f_pts = feats[i]
            # points of the sample, in the LiDAR frame, and the preprocessed camera's K
            xyz_s = transform_points(se3_inverse(x.sample.rig_T_lidar_init), x.sample.points[:, :3].astype(np.float64))
            fs = feature_score(f_rgb[j], f_pts, xyz_s, x.pf.K[j], se3_inverse(x.pf.rig_T_cam[j]) @ pose,
                               lm.image_size, lm.model.image_encoder.stride)
            if fs is not None:
                fscores.append(fs)
    points = int(np.mean(n_pts)) if n_pts else 0
    coverage = float(np.mean(cov)) if cov else 0.0
    e_score = float(np.median(edges)) if edges else None
    f_score = float(np.mean(fscores)) if fscores else None
    disagreement = None
    if own is not None:
        r, tr = residuals(own[None], pose)
        disagreement = RotTrans(rot_deg=float(r[0]), trans_m=float(tr[0]))
    if frames_with == 0 or points < opts.min_camera_points:
        status, msg = "insufficient_data", (
            f"{points} LiDAR points in view per frame (need {opts.min_camera_points}); this camera cannot be checked"
            if frames_with else "no frame has an image from this camera")
    elif disagreement is None:
        status, msg = "ok", "no per-camera estimate was computed"
    elif call is not None and call.status != "ok":  # the edge stage's held-out evidence decided
        status, msg = call.status, call.message
    elif call is None and (disagreement.rot_deg > opts.suspect_rot_deg or disagreement.trans_m > opts.suspect_trans_m):
        status, msg = "inconclusive", (
            f"the network alone puts the LiDAR {disagreement.rot_deg:.2f}° / {disagreement.trans_m:.3f} m away from "
            "the result for this camera, but there is no image evidence to confirm it (no edge alignment): not "
            "flagged")
    else:
        status, msg = "ok", (f"agrees with the result within {disagreement.rot_deg:.2f}° / "
                             f"{disagreement.trans_m:.3f} m")
    return CameraDiagnostics(
        camera_id=cid, cam_T_lidar=cam_T_lidar.tolist(), status=status, message=msg, points_in_view=points,
        coverage=coverage, feature_score=f_score, edge_score=e_score, disagreement=disagreement,
        estimate_rig_T_lidar=own.tolist() if own is not None else None, focal_scale=focal,
        timing=call.timing if call is not None else None,
    )


def flag_relative(cams: list[CameraDiagnostics], opts: CalibrationOptions) -> None:
    """A camera whose image edges line up far worse than the others' under the same estimate is marked
    ``inconclusive`` (a score, not a held-out test: it is worth a look, not a verdict)."""
    scored = [c for c in cams if c.edge_score is not None and c.status == "ok"]
    if len(scored) < 3:
        return
    for c in scored:
        others = [o.edge_score for o in scored if o is not c]
        ref = float(np.median(others))  # type: ignore[arg-type]
        if ref > 1.2 and c.edge_score is not None and c.edge_score < 1.0 + 0.25 * (ref - 1.0):
            c.status = "inconclusive"
            c.message = (f"LiDAR depth edges line up with this camera's image edges far worse than with the others' "
                         f"(edge score {c.edge_score:.2f} vs {ref:.2f}) although its own estimate agrees: worth a "
                         "look at its image and intrinsics")
