"""The decision stage: candidate poses scored on held-out frames by the edge objective, a verdict per LiDAR, and each
camera's own estimate (docs/RESULTS.md, "Decision by evidence").

1. Edge alignment (:mod:`calibbev.edge_align`) solves for the LiDAR pose from several starts: the network's aggregate,
   the prior, and (when the two are close) the network's estimate moved by 3° / 0.15 m. Solutions that agree within
   ``edge_agree_deg`` / ``_m`` are one candidate.
2. The candidates (the prior, the network's aggregate, each distinct edge solution) are scored on held-out frames
   (:mod:`calibbev.engine.evidence`) and compared with the prior by a paired sign-flip test over frames.
3. The verdict: ``calibrated`` when the best candidate that moved is significantly better than the prior and no other
   candidate far from it is as good (the objective would then be multi-modal); ``confirmed`` when nothing beats the
   prior and the solution started at the prior stays at the prior (it is an optimum of the objective); otherwise
   ``inconclusive``, and the prior is returned unchanged with the reason.
4. Each camera alone is solved for its rotation and a focal-length scale from the result; a camera is ``suspect``
   only when its own solution is far from the result *and* better on its held-out frames, ``inconclusive`` when it
   is far but the evidence is not significant or too thin. With suspects, steps 1-3 run again without them.
5. The uncertainty: the delete-a-group jackknife over the held-out refits, plus how far the candidates the evidence
   cannot tell apart lie, as a bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibbev.aggregate import residuals
from calibbev.data.ego_motion import motion_of
from calibbev.data.preprocess import undistort
from calibbev.edge_align import (
    AlignConfig,
    AlignResult,
    EdgeMap,
    EdgeProblem,
    LidarEdges,
    View,
    edge_map,
    lidar_edges,
)
from calibbev.engine.evidence import (
    HOLDOUT_FIT_CAMERA,
    Candidate,
    compare,
    folds_of,
    jackknife,
    profile_bound,
    score_fitted,
    score_fixed,
)
from calibbev.engine.inference import FrameInput
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import euler_zyx_to_matrix, make_se3, se3_inverse
from calibbev.results import (
    CameraEvidence,
    CandidateScore,
    EdgeAlignment,
    Evidence,
    RotTrans,
    Uncertainty,
    Verdict,
)
from calibbev.rig import Rig

# The fused solve: coarse to fine, rotation first at the coarse scales (its basin reaches ~6° / 0.3 m on the simulator,
# docs/RESULTS.md). A camera alone: rotation only (one camera pins the translation down weakly) and a common scale of
# its focal lengths (wrong intrinsics), a shorter schedule, and, when its local solution moved, six more starts ±5°
# (a wrong camera is usually farther off than the basin).
_FUSED = AlignConfig(taus_px=(48.0, 24.0, 12.0, 6.0, 3.0, 1.5), rotation_first_px=24.0)
_CAMERA = AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, focal=True)
_CAMERA_SEARCH = _CAMERA.replace(starts_deg=5.0)
_SEARCH_GATE_DEG = 0.3  # a camera whose local solution moved more than this gets the multi-start search
_MIN_CAMERA_SAMPLES = 50  # fewer edge samples of a camera alone: its own estimate is not computed


@dataclass
class EdgeFrame:
    samples: LidarEdges
    maps: dict[str, EdgeMap]  # camera id -> its image's edge map (undistorted image, so the rig's K applies)
    # camera id -> base(t_c)_T_base(t_s), the rig's motion from the sweep to the camera's capture (odometry,
    # calibbev.data.ego_motion); cameras without it are taken as captured at the sweep
    motion: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class CameraCall:
    """A camera's own estimate and what its held-out evidence says about it."""

    rig_T_lidar: np.ndarray  # 4, 4 from this camera alone
    focal_scale: float
    status: str  # "ok" | "suspect" | "inconclusive"
    message: str


@dataclass
class EdgeOutcome:
    verdict: Verdict
    reason: str
    pose: np.ndarray  # the rig_T_lidar the result reports (the prior unless calibrated)
    uncertainty: Uncertainty | None
    evidence: Evidence | None
    report: EdgeAlignment | None
    cameras: dict[str, CameraCall] = field(default_factory=dict)

    @property
    def own(self) -> dict[str, np.ndarray]:
        return {c: k.rig_T_lidar for c, k in self.cameras.items()}

    @property
    def focal(self) -> dict[str, float]:
        return {c: k.focal_scale for c, k in self.cameras.items()}


def no_evidence(prior: np.ndarray, why: str) -> EdgeOutcome:
    """Nothing to score: the prior stands, inconclusive."""
    return EdgeOutcome("inconclusive", why, prior, None, None, None)


def edge_frames(rig: Rig, inputs: list[FrameInput], idx: list[int], lid: str, use_motion: bool = True
                ) -> list[EdgeFrame]:
    out = []
    for i in idx:
        f = inputs[i].frame
        maps = {}
        for cid, im in f.images.items():
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            maps[cid] = edge_map(undistort(im.image, intr) if intr.is_distorted else im.image)
        out.append(EdgeFrame(lidar_edges(f.clouds[lid].points, ring=f.clouds[lid].ring), maps))
        if use_motion:
            out[-1].motion = {c: m for c in maps if (m := motion_of(f.meta, c)) is not None}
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
                c_T_base = se3_inverse(rig.base_T(cid))
                M = ef.motion.get(cid)  # points from the sweep's instant to the camera's (ego-motion)
                if alone:  # c_T_base M base_T_lidar = (c_T_base M base_T_c) c_T_lidar
                    c_T_a = np.eye(4) if M is None else c_T_base @ M @ rig.base_T(cid)
                else:
                    c_T_a = c_T_base if M is None else c_T_base @ M
                out.append(View(c_T_a, intr.K, ef.maps[cid], ef.samples, cid))
                frame_of.append(k)
    return out, frame_of


def _n(k: int, noun: str) -> str:
    return f"{k} {noun}" + ("" if k == 1 else "s")


def _dist(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    r, t = residuals(a[None], b)
    return float(r[0]), float(t[0])


def _far(a: np.ndarray, b: np.ndarray, deg: float, m: float) -> bool:
    r, t = _dist(a, b)
    return r > deg or t > m


def edge_stage(rig: Rig, frames: list[EdgeFrame], pose_net: np.ndarray, prior: np.ndarray,
               opts: CalibrationOptions) -> EdgeOutcome:
    """Candidates, their held-out evidence and the verdict (see the module docstring). When cameras turn out
    suspect against the first decision's pose, the decision is made again without them (at least two cameras
    must remain)."""
    cams = [c.id for c in rig.cameras]
    first = _decide(rig, frames, cams, pose_net, prior, opts)
    if isinstance(first, EdgeOutcome):
        return first
    calls = _camera_calls(rig, frames, first.pose, opts)
    suspects = [cid for cid, k in calls.items() if k.status == "suspect"]
    if len(suspects) > len(calls) / 2:  # most cameras disagree: the fused estimate is in doubt, not the cameras
        for cid in suspects:
            calls[cid] = CameraCall(calls[cid].rig_T_lidar, calls[cid].focal_scale, "inconclusive",
                                    calls[cid].message.replace(": check its extrinsic and intrinsics", "") +
                                    f", as do {len(suspects) - 1} of the other {len(calls) - 1} cameras: the "
                                    "fused estimate, not this camera, is in doubt")
        what = "the prior" if first.chosen is first.prior else first.chosen.name
        note = (f"{len(suspects)} of {len(calls)} cameras alone disagree with {what} on held-out frames: the fused "
                "estimate is in doubt")
        first = first.demoted(first.reason + f"; moreover {note}" if first.verdict == "inconclusive" else
                              f"inconclusive: {note}; the prior is kept", prior)
        return first.outcome(frames, pose_net, calls, [])
    good = [c for c in cams if c not in suspects]
    decision, excluded = first, []
    if suspects and len(good) >= 2:
        second = _decide(rig, frames, good, pose_net, prior, opts)
        if not isinstance(second, EdgeOutcome):
            decision, excluded = second, suspects
    return decision.outcome(frames, pose_net, calls, excluded)


@dataclass
class _Decision:
    """One decision over a set of cameras' views (see :func:`_decide`)."""

    verdict: Verdict
    reason: str
    chosen: Candidate
    uncertainty: Uncertainty
    evidence: Evidence
    best: tuple[str, AlignResult]  # the lowest-cost edge solution and its start
    cost_start: float  # robust cost at the network's estimate
    prior: Candidate  # the prior as a candidate (its held-out costs)

    @property
    def pose(self) -> np.ndarray:
        return self.chosen.pose

    def demoted(self, reason: str, prior: np.ndarray) -> _Decision:
        """The same evidence with the prior kept and the verdict inconclusive; the bound reaches the pose that was
        rejected."""
        r, t = _dist(self.chosen.pose, prior)
        u = self.uncertainty
        unc = u.model_copy(update={"bound_rot_deg": max(u.bound_rot_deg or 0.0, r),
                                   "bound_trans_m": max(u.bound_trans_m or 0.0, t)})
        ev = self.evidence.model_copy(update={"result_cost": self.evidence.prior_cost, "p_value": None})
        return _Decision("inconclusive", reason, self.prior, unc, ev, self.best, self.cost_start, self.prior)

    def outcome(self, frames: list[EdgeFrame], pose_net: np.ndarray, calls: dict[str, CameraCall],
                excluded: list[str]) -> EdgeOutcome:
        start, sol = self.best
        d = _dist(self.pose, pose_net)
        report = EdgeAlignment(
            applied=self.verdict == "calibrated" and self.chosen.fitted, reason=self.reason,
            start="prior" if start == "the prior" else "network", network_rig_T_lidar=pose_net.tolist(),
            change_from_network=RotTrans(rot_deg=d[0], trans_m=d[1]), frames=len(frames), samples=sol.samples,
            inliers=sol.inliers, cost_start=self.cost_start, cost=float(sol.cost), excluded_cameras=excluded)
        reason = self.reason + (f" (without the suspect camera(s) {', '.join(excluded)})" if excluded else "")
        return EdgeOutcome(self.verdict, reason, self.pose, self.uncertainty, self.evidence, report, calls)


def _decide(rig: Rig, frames: list[EdgeFrame], cams: list[str], pose_net: np.ndarray, prior: np.ndarray,
            opts: CalibrationOptions) -> _Decision | EdgeOutcome:
    """The decision on the views of ``cams``, or an inconclusive outcome when there is too little to score."""
    views, frame_list = _views(rig, frames, cams)
    if not views:
        return no_evidence(prior, "inconclusive: no LiDAR edge sample projects into any image")
    frame_of = np.asarray(frame_list)
    problem = EdgeProblem(views)
    tau = opts.evidence_tau_px
    _, counts = problem.view_costs(prior, prior, tau)
    scored_frames = len({f for f, n in zip(frame_of, counts, strict=True) if n > 0})
    samples = int(counts.sum())
    if scored_frames < opts.evidence_min_frames or samples < opts.edge_min_samples:
        return no_evidence(prior, f"inconclusive: {_n(scored_frames, 'frame')} with {samples} LiDAR edge samples in "
                                  f"view (need {opts.evidence_min_frames} frames and {opts.edge_min_samples} samples): "
                                  "too little to tell a better pose from the prior")
    fold = folds_of(frame_of, min(opts.evidence_folds, scored_frames))

    # 1. edge solutions from several starts; solutions that agree are one candidate (the lower cost kept)
    starts = [("the network", pose_net), ("the prior", prior)]
    if not _far(prior, pose_net, 0.5, 0.05):
        starts.append(("the network moved by 3° / 0.15 m",
                       pose_net @ make_se3(euler_zyx_to_matrix(np.radians([3.0, 0.0, 0.0])), np.array([0.15, 0, 0]))))
    sols = [(name, problem.solve(start, _FUSED)) for name, start in starts]
    from_prior = next(r for name, r in sols if name == "the prior")
    # the rotation alone from the prior: where the views pin the translation down poorly (one camera, a narrow
    # field of view), a rotation can still be well determined
    rot_only = problem.solve(prior, _FUSED.replace(rotation_only=True))
    distinct: list[tuple[str, AlignResult]] = []
    for name, r in sorted(sols, key=lambda x: x[1].cost):
        if all(_far(r.a_T_lidar, o.a_T_lidar, opts.edge_agree_deg, opts.edge_agree_m) for _, o in distinct):
            distinct.append((name, r))
    gap = max((_dist(a.a_T_lidar, b.a_T_lidar) for _, a in sols for _, b in sols
               if not _far(a.a_T_lidar, b.a_T_lidar, opts.edge_agree_deg, opts.edge_agree_m)),
              default=(0.0, 0.0))

    # 2. candidates scored on held-out frames
    cands: list[Candidate] = [score_fixed(problem, "prior", prior, prior, tau),
                              score_fixed(problem, "network", pose_net, prior, tau)]
    cands += [score_fitted(problem, f"edges from {name}", r.a_T_lidar, prior, tau, fold) for name, r in distinct]
    cands.append(score_fitted(problem, "edges from the prior, rotation only", rot_only.a_T_lidar, prior, tau, fold,
                              rotation_only=True))
    base = cands[0]
    vs_prior = {c.name: compare(base.costs, c.costs, counts, frame_of) for c in cands[1:]}
    moved = {c.name: _far(c.pose, prior, opts.same_pose_deg, opts.same_pose_m) for c in cands[1:]}
    better = [c for c in cands[1:] if moved[c.name] and vs_prior[c.name].better(opts.evidence_alpha,
                                                                               opts.evidence_min_gain)]

    def not_beaten_by(winner: Candidate) -> list[Candidate]:
        """Candidates (other than ``winner``) that ``winner`` is not significantly better than."""
        return [c for c in cands if c is not winner and not compare(c.costs, winner.costs, counts, frame_of)
                .better(opts.evidence_alpha, opts.evidence_min_gain)]

    def profile(c: Candidate) -> tuple[float, float]:
        if c.bound is None:
            c.bound = profile_bound(problem, c.pose, c.costs, prior, counts, frame_of, tau, opts.evidence_alpha,
                                    opts.evidence_min_gain, translation=not c.rotation_only)
        return c.bound

    def determined(c: Candidate) -> bool:
        r, t = profile(c)
        return r <= opts.max_bound_deg and t <= opts.max_bound_m

    # 3. the verdict
    verdict: Verdict
    pinned = [c for c in better if determined(c)]
    if better and not pinned:
        best = min(better, key=lambda c: float(np.sum(counts * c.costs)))
        r, t = profile(best)
        verdict, chosen = "inconclusive", base
        reason = (f"inconclusive: {best.name} beats the prior on held-out frames (edge cost "
                  f"{100 * vs_prior[best.name].gain:.1f} % lower), but the data pin it down only to {r:.2f}° / "
                  f"{t:.3f} m (limits {opts.max_bound_deg}° / {opts.max_bound_m} m): not enough to move the rig; "
                  "the prior is kept")
    elif better:
        best = min(pinned, key=lambda c: float(np.sum(counts * c.costs)))
        rivals = [c for c in not_beaten_by(best) if c.name != "prior" and (c in pinned or not c.fitted)
                  and _far(c.pose, best.pose, opts.edge_agree_deg, opts.edge_agree_m)]
        if rivals:
            r = rivals[0]
            d = _dist(r.pose, best.pose)
            verdict, chosen = "inconclusive", base
            reason = (f"inconclusive: {best.name} and {r.name} both beat the prior on held-out frames but lie "
                      f"{d[0]:.2f}° / {d[1]:.3f} m apart and the frames cannot tell them apart (the objective has "
                      "more than one optimum here); the prior is kept")
        else:
            verdict, chosen = "calibrated", best
            c = vs_prior[best.name]
            d = _dist(best.pose, prior)
            reason = (f"calibrated: {best.name} is {d[0]:.2f}° / {d[1]:.3f} m from the prior and lowers the held-out "
                      f"edge cost by {100 * c.gain:.1f} % (sign-flip p = {c.p_value:.4f} over {c.frames} frames; "
                      f"threshold {opts.evidence_alpha})")
    elif not _far(from_prior.a_T_lidar, prior, opts.edge_agree_deg, opts.edge_agree_m) and not determined(base):
        verdict, chosen = "inconclusive", base
        r, t = profile(base)
        reason = (f"inconclusive: no candidate beats the prior on held-out frames and edge alignment stays at the "
                  f"prior, but the data pin the pose down only to {r:.2f}° / {t:.3f} m (limits "
                  f"{opts.max_bound_deg}° / {opts.max_bound_m} m): a prior that far off would look the same; the "
                  "prior is kept")
    elif not _far(from_prior.a_T_lidar, prior, opts.edge_agree_deg, opts.edge_agree_m):
        verdict, chosen = "confirmed", base
        d = _dist(from_prior.a_T_lidar, prior)
        r, t = profile(base)
        reason = (f"confirmed: no candidate beats the prior on held-out frames, edge alignment started at the prior "
                  f"stays within {d[0]:.2f}° / {d[1]:.3f} m of it, and the data pin the pose down to {r:.2f}° / "
                  f"{t:.3f} m ({scored_frames} frames, {samples} samples)")
    else:
        verdict, chosen = "inconclusive", base
        d = _dist(from_prior.a_T_lidar, prior)
        reason = (f"inconclusive: edge alignment started at the prior moves {d[0]:.2f}° / {d[1]:.3f} m, but no "
                  "candidate is significantly better than the prior on held-out frames: the objective is too flat "
                  "or too noisy here to decide; the prior is kept")

    fitted = chosen if chosen.fitted else next((c for c in cands if c.fitted and c.name == "edges from the prior"),
                                               None)
    unc = _uncertainty(verdict, chosen.pose, prior, fitted, not_beaten_by(chosen), gap, profile(chosen))
    if chosen.rotation_only:  # it claims nothing about the translation, which stays the prior's
        unc = unc.model_copy(update={"bound_trans_m": None})
    evidence = _evidence(cands, chosen, vs_prior, counts, frame_of, views, prior, scored_frames, samples, fold, opts)
    return _Decision(verdict, reason, chosen, unc, evidence, distinct[0], float(sols[0][1].cost_start), base)


def _uncertainty(verdict: str, pose: np.ndarray, prior: np.ndarray, fitted: Candidate | None,
                 alternatives: list[Candidate], gap: tuple[float, float], profile: tuple[float, float]
                 ) -> Uncertainty:
    """Jackknife s.e. of the fitted candidate; a bound that takes the largest of: twice the s.e. combined with how
    far the start-dependence (``gap``) and the candidates the evidence cannot exclude reach, and how far the result
    can move before the held-out evidence says it got worse (``profile``)."""
    se_r, se_t = jackknife(fitted.pose, fitted.fold_poses) if fitted is not None else (float("nan"), float("nan"))
    se_r, se_t = (0.0 if np.isnan(se_r) else se_r), (0.0 if np.isnan(se_t) else se_t)
    reach = [_dist(c.pose, pose) for c in alternatives]
    alt_r = max((r for r, _ in reach), default=0.0)
    alt_t = max((t for _, t in reach), default=0.0)
    if verdict == "confirmed" and fitted is not None:  # how far the optimum next to the prior lies
        alt_r, alt_t = max(alt_r, _dist(fitted.pose, prior)[0]), max(alt_t, _dist(fitted.pose, prior)[1])
    return Uncertainty(rot_deg=se_r, trans_m=se_t, bootstrap=None, method="evidence",
                       bound_rot_deg=max(float(np.hypot(2 * se_r, max(gap[0], alt_r))), profile[0]),
                       bound_trans_m=max(float(np.hypot(2 * se_t, max(gap[1], alt_t))), profile[1]))


def _evidence(cands: list[Candidate], chosen: Candidate, vs_prior: dict, counts: np.ndarray, frame_of: np.ndarray,
              views: list[View], prior: np.ndarray, frames: int, samples: int, fold: np.ndarray,
              opts: CalibrationOptions) -> Evidence:
    w = counts.astype(np.float64)

    def mean_cost(c: np.ndarray, sel: np.ndarray | None = None) -> float:
        m = w if sel is None else w * sel
        return float(np.sum(m * c) / max(np.sum(m), 1e-12))

    base = cands[0]
    scores = [CandidateScore(name=c.name, rig_T_lidar=c.pose.tolist(),
                             from_prior=RotTrans(rot_deg=_dist(c.pose, prior)[0], trans_m=_dist(c.pose, prior)[1]),
                             held_out_cost=mean_cost(c.costs),
                             gain=0.0 if c is base else vs_prior[c.name].gain,
                             p_value=1.0 if c is base else vs_prior[c.name].p_value) for c in cands]
    per_cam = []
    for cid in dict.fromkeys(v.camera_id for v in views):
        sel = np.array([v.camera_id == cid for v in views], np.float64)
        n = int(np.sum(counts * sel))
        per_cam.append(CameraEvidence(camera_id=cid, views=int(np.sum((counts > 0) & (sel > 0))), samples=n,
                                      prior_cost=mean_cost(base.costs, sel) if n else None,
                                      result_cost=mean_cost(chosen.costs, sel) if n else None))
    return Evidence(tau_px=opts.evidence_tau_px, folds=int(fold.max()) + 1, frames=frames,
                    views=int(np.sum(counts > 0)), samples=samples, alpha=opts.evidence_alpha,
                    min_gain=opts.evidence_min_gain, prior_cost=mean_cost(base.costs),
                    result_cost=mean_cost(chosen.costs),
                    p_value=None if chosen is base else vs_prior[chosen.name].p_value, candidates=scores,
                    cameras=per_cam)


def _camera_calls(rig: Rig, frames: list[EdgeFrame], pose: np.ndarray, opts: CalibrationOptions
                  ) -> dict[str, CameraCall]:
    """Each camera alone (rotation and focal scale, from ``pose``), judged on its own held-out frames."""
    out: dict[str, CameraCall] = {}
    for cid in (c.id for c in rig.cameras):
        mine, frame_list = _views(rig, frames, [cid], alone=True)
        if not mine:
            continue
        rig_T_cam = rig.base_T(cid)
        start = se3_inverse(rig_T_cam) @ pose
        problem = EdgeProblem(mine)
        r = problem.solve(start, _CAMERA)
        if r.samples < _MIN_CAMERA_SAMPLES:
            continue
        if _dist(rig_T_cam @ r.a_T_lidar, pose)[0] > _SEARCH_GATE_DEG:
            r2 = problem.solve(start, _CAMERA_SEARCH)
            r = r2 if r2.cost < r.cost else r
        own = rig_T_cam @ r.a_T_lidar
        d_rot, d_trans = _dist(own, pose)
        far = d_rot > opts.suspect_rot_deg or d_trans > opts.suspect_trans_m or \
            abs(r.focal_scale - 1.0) > opts.suspect_focal_frac
        if not far:
            out[cid] = CameraCall(own, r.focal_scale, "ok", "")
            continue
        frame_of = np.asarray(frame_list)
        _, counts = problem.view_costs(start, start, opts.evidence_tau_px)
        n_frames = len({f for f, n in zip(frame_of, counts, strict=True) if n > 0})
        what = (f"its focal length scaled by {r.focal_scale:.3f}" if abs(r.focal_scale - 1.0) > opts.suspect_focal_frac
                else f"the LiDAR {d_rot:.2f}° / {d_trans:.3f} m away from the result")
        if n_frames < opts.evidence_min_frames:
            out[cid] = CameraCall(own, r.focal_scale, "inconclusive",
                                  f"alone, this camera's edges prefer {what}, but {n_frames} frames are too few to "
                                  "tell whether it is wrong")
            continue
        fold = folds_of(frame_of, min(opts.evidence_folds, n_frames))
        ref = score_fixed(problem, "result", start, start, opts.evidence_tau_px)
        mine_c = _score_camera(problem, r.a_T_lidar, start, fold, opts)
        c = compare(ref.costs, mine_c.costs, counts, frame_of)
        if c.better(opts.camera_alpha, opts.evidence_min_gain):
            out[cid] = CameraCall(own, r.focal_scale, "suspect",
                                  f"alone, this camera's edges line up only with {what} (held-out edge cost "
                                  f"{100 * c.gain:.1f} % lower, p = {c.p_value:.3f} over {c.frames} frames): check "
                                  "its extrinsic and intrinsics")
        else:
            out[cid] = CameraCall(own, r.focal_scale, "inconclusive",
                                  f"alone, this camera's edges prefer {what}, but on held-out frames that is not "
                                  f"significantly better (gain {100 * c.gain:.1f} %, p = {c.p_value:.3f}); not "
                                  "flagged")
    return out


def _score_camera(problem: EdgeProblem, own: np.ndarray, reference: np.ndarray, fold: np.ndarray,
                  opts: CalibrationOptions) -> Candidate:
    """A camera's own solution (rotation and focal scale) scored on its held-out frames, with the focal scale each
    refit found applied to the held-out views."""
    return score_fitted(problem, "own", own, reference, opts.evidence_tau_px, fold, HOLDOUT_FIT_CAMERA)
