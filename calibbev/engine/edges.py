"""The decision stage: candidate poses scored on held-out frames by the edge objective, a verdict per LiDAR, and each
camera's own estimate (docs/RESULTS.md, "Decision by evidence").

1. Edge alignment (:mod:`calibbev.edge_align`) solves for the LiDAR pose from several starts: the network's aggregate,
   the prior, (when the two are close) the network's estimate moved by 3° / 0.15 m, a rotation search around the
   prior and (when the network turns it by more than 2°) around the network's rotation at the prior's translation;
   where those disagree, a fine rotation search around the prior and a translation search around the lowest
   solution. Solutions that agree within ``edge_agree_deg`` / ``_m`` are one candidate.
2. The candidates (the prior, the network's aggregate, each distinct edge solution) are scored on held-out frames
   (:mod:`calibbev.engine.evidence`) and compared with the prior by a paired sign-flip test over frames.
3. The verdict: ``calibrated`` when the best candidate that moved is significantly better than the prior and no other
   candidate far from it is as good (the objective would then be multi-modal); ``confirmed`` when nothing beats the
   prior and the solution started at the prior stays at the prior (it is an optimum of the objective); otherwise
   ``inconclusive``, and the prior is returned unchanged with the reason.
4. Each camera alone is solved for its rotation and a focal-length scale from the result; a camera is ``suspect``
   only when its own solution is far from the result *and* better on its held-out frames, ``inconclusive`` when it
   is far but the evidence is not significant or too thin. With suspects, steps 1-3 run again without them; a
   camera suspect for its stamps alone (its delay differs from the others') is kept, at its own delay
   (``CalibrationOptions.late_cameras``).
5. The uncertainty: the delete-a-group jackknife over the held-out refits, plus how far the candidates the evidence
   cannot tell apart lie, as a bound.
6. On a moving rig, a calibrated or inconclusive decision is profiled over camera delays (:mod:`calibbev.engine.timing`,
   :func:`_timing`): stamps the log rules out are replaced by its estimate, and a translation along the drive that a
   delay mimics keeps the prior's value; either way steps 1-5 run again with every camera delayed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from calibbev.aggregate import residuals
from calibbev.data.ego_motion import MOTION_SOURCE_KEY, motion_of, readout_motion_of, sweep_motion_of
from calibbev.data.frame import Frame
from calibbev.data.preprocess import undistort
from calibbev.edge_align import (
    AlignConfig,
    AlignResult,
    CoarseStage,
    EdgeMap,
    EdgeProblem,
    LidarEdges,
    View,
    edge_map,
    lidar_edges,
)
from calibbev.edge_align import _exp as exp_se3
from calibbev.engine.evidence import (
    AXIS_NAMES,
    HOLDOUT_FIT_CAMERA,
    Candidate,
    Comparison,
    ProfileBound,
    compare,
    folds_of,
    jackknife,
    profile_bound,
    score_fitted,
    score_fixed,
    weak_directions,
)
from calibbev.engine.motion import (
    AT_SWEEP_NS,
    deskewed_sweep,
    frame_velocity,
    own_registration,
    registration_refused,
    scaled_motion,
    timed_samples,
    velocity_registration,
)
from calibbev.engine.options import CalibrationOptions
from calibbev.engine.shutter import line_instants, line_motion
from calibbev.engine.timing import (
    DELAY_GRID_S,
    DelayProfile,
    delay_profile,
    drive_direction,
    held_out_delay_costs,
    least_move_delay,
    refine_delay,
    stamps_checked,
)
from calibbev.engine.visibility import camera_points, hidden, image_mask, near, persistent_edges
from calibbev.geometry import euler_zyx_to_matrix, make_se3, matrix_to_axis_angle, se3_inverse
from calibbev.results import (
    CameraDelay,
    CameraEvidence,
    CameraTiming,
    CandidateScore,
    EdgeAlignment,
    Evidence,
    RotTrans,
    Uncertainty,
    Verdict,
)
from calibbev.rig import Intrinsics, Rig, RollingShutter

# The fused solve: coarse to fine, rotation first at the coarse scales (its basin reaches ~6° / 0.3 m on the simulator,
# docs/RESULTS.md). A camera alone: rotation only (one camera pins the translation down weakly) and a common scale of
# its focal lengths (wrong intrinsics), a shorter schedule, and, when its local solution moved, six more starts ±5°
# (a wrong camera is usually farther off than the basin).
_FUSED = AlignConfig(pyramid=(CoarseStage(reduce=8, tau_px=16.0, rotation_only=True),
                              CoarseStage(reduce=4, tau_px=8.0, rotation_only=True),
                              CoarseStage(reduce=4, tau_px=8.0), CoarseStage(reduce=2, tau_px=4.0)),
                     taus_px=(3.0, 1.5), iterations=30)
# a wider search around the prior: a grid of rotations within ±6° (1.5° steps, inside the pyramid's basin) on the
# coarsest map first (a prior a few degrees off on a real, textured scene lies outside the local basin:
# docs/RESULTS.md, "Edge objective on real images")
_SEARCH = _FUSED.replace(search_deg=6.0, search_step_deg=1.5)
# where those solutions disagree: a finer grid (±3°, 0.5° steps) on the full-resolution map of every edge at 3 px,
# whose four lowest local minima each go through the last pyramid stage and the fine scales. The crossing-edge
# pyramid has its basin on long sequences (KITTI raw) but can lead a few, sparse frames astray (the 9 KITTI object
# frames: every coarse grid minimum lies 5.7-7.9° from the dataset's calibration, where the full-resolution objective
# has its minimum; docs/RESULTS.md, "Edge objective on real images")
_FINE_SEARCH = AlignConfig(pyramid=(CoarseStage(reduce=2, tau_px=4.0),), taus_px=(3.0, 1.5), iterations=30,
                           search_deg=3.0, search_step_deg=0.5, search_reduce=1, search_tau_px=3.0, search_keep=4)
# where the network turns the prior by more than this, its rotation with the prior's translation is searched around
# too: on real logs its rotation is much better than its translation (KITTI raw from 10° / 0.5 m priors: 1.5-7.6° but
# 0.46-1.06 m off; docs/RESULTS.md, "Wider starts")
_NETWORK_ROTATION_DEG = 2.0
# where the solutions disagree, also a grid of translations within ±0.6 m (0.15 m steps) around the lowest one, on
# the coarsest map, its two lowest minima through the pyramid: a prior far off in translation stops the pyramid where
# a turn makes up for the translation
_TRANSLATION_SEARCH = _FUSED.replace(search_m=0.6, search_step_m=0.15, search_keep=2)
# texture (intensity-edge) samples take part only when they carry alignment information: at the depth-edge solution,
# rotating it by 0.5° about each axis raises their mean robust cost by at least this factor on average (the simulator's
# lane paint: 1.9; the KITTI HDL-64's intensity steps: 1.02, no better than chance)
_TEXTURE_GAIN = 1.05
_TEXTURE_PROBE_DEG = 0.5
_CAMERA = AlignConfig(taus_px=(24.0, 6.0, 1.5), rotation_only=True, focal=True)
_CAMERA_SEARCH = _CAMERA.replace(starts_deg=5.0)
# the candidates whose in-view samples bound the common scoring set (farther ones are scored on it too, but do not
# shrink it: a pose 180° off sees other samples altogether)
_SCORING_REACH = (10.0, 1.0)
_SEARCH_GATE_DEG = 0.3  # a camera whose local solution moved more than this gets the multi-start search
# the timing check (_timing_check): camera delays tried with the prior kept, and the share of a move's edge-cost
# improvement one of them must recover for the move to be put down to timing
_TIMING_DELAYS_S = (-0.08, -0.05, -0.03, -0.02, -0.01, 0.01, 0.02, 0.03, 0.05, 0.08)
_TIMING_SHARE = 0.5
_MIN_CAMERA_SAMPLES = 50  # fewer edge samples of a camera alone: its own estimate is not computed
# cameras profiled that the per-camera delay check needs (_camera_delays): with two that differ, which one is off?
MIN_TIMED_CAMERAS = 3
# each camera's own delay is scored on a wider grid than the common profile's (±80 ms, DELAY_GRID_S): a driver that
# stamps an image one frame late at 10 Hz is 100 ms off. Scoring a delay against the pose the other cameras fix needs
# no refit, so 8 more delays per camera cost little (docs/RESULTS.md, "Late cameras corrected")
_CAMERA_DELAY_GRID_S = tuple(sorted({*DELAY_GRID_S, *(s * r for r in (0.12, 0.16, 0.2, 0.25) for s in (-1, 1))}))


@dataclass
class EdgeFrame:
    samples: LidarEdges
    maps: dict[str, EdgeMap]  # camera id -> its image's edge map (undistorted image, so the rig's K applies)
    # camera id -> base(t_c)_T_base(t_s), the rig's motion from the sweep to the camera's capture (odometry,
    # calibbev.data.ego_motion); cameras without it are taken as captured at the sweep. With motion_frame "lidar":
    # lidar(t_c)_T_lidar(t_s), the motion in the LiDAR's own frame (registered from its own sweeps), which acts before
    # the LiDAR's pose, and the samples' xyz are then exact at the sweep's stamp
    motion: dict[str, np.ndarray] = field(default_factory=dict)
    motion_frame: Literal["base", "lidar"] = "base"
    # the sweep's returns (P, 3) float32, for the cameras' depth buffers (None: no occlusion test)
    cloud: np.ndarray | None = None
    # camera id -> per sample: visible to that camera at the rig's pose (not hidden, not in the near field); filled by
    # _views on first use
    visible: dict[str, np.ndarray] = field(default_factory=dict)
    # cameras of the frame left out: captured away from the sweep's instant with no motion known (edge_frames)
    unmoved: list[str] = field(default_factory=list)
    # rolling-shutter camera id -> (X(t_c + d)_T_X(t_c), d ns): the motion over its readout, in the frame the motion
    # is in (motion_frame); each sample is then seen at its image line's instant (calibbev.engine.shutter)
    readout: dict[str, tuple[np.ndarray, int]] = field(default_factory=dict)
    # (X(t + d)_T_X(t), d ns): the rig's motion over some span of the frame, its velocity (constant over a frame), in
    # the motion's frame; None when not known (no motion, or the rig stood still). The timing check shifts every
    # camera's instant by it (_timing_check)
    velocity: tuple[np.ndarray, int] | None = None
    # delay (s) -> the rig's motion over it at that velocity (_delayed_motion; every camera and profile of the frame
    # shares it, and frames copied by _delayed keep it: their velocity is the same)
    delay_motion: dict[float, np.ndarray] = field(default_factory=dict, repr=False)
    # (lidar(t + d)_T_lidar(t), d ns): a frame whose cameras all fire at the sweep, registered for its velocity alone
    # (calibbev.engine.motion.velocity_registration); the per-camera delay check uses it (_camera_calls), and the
    # common delay profile once a camera's stamps are found off or the stamps are explicitly "checked" (edge_stage)
    registered_velocity: tuple[np.ndarray, int] | None = None


@dataclass
class CameraCall:
    """A camera's own estimate and what its held-out evidence says about it."""

    rig_T_lidar: np.ndarray  # 4, 4 from this camera alone
    focal_scale: float
    status: str  # "ok" | "suspect" | "inconclusive"
    message: str
    timing: CameraDelay | None = None  # its delay against its stamps (_camera_delays; None: not profiled)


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


def frame_edges(frame: Frame, lid: str) -> LidarEdges:
    """The LiDAR edge samples of one frame's sweep of ``lid``."""
    cloud = frame.clouds[lid]
    return lidar_edges(cloud.points, ring=cloud.ring)


def samples_in_view(rig: Rig, samples: LidarEdges, lid: str, min_depth: float = 0.5) -> int:
    """How many depth-edge samples (kind 0) of one sweep project into at least one of the rig's camera images at the
    rig's pose of ``lid``."""
    xyz = samples.xyz[samples.kind == 0]
    seen = np.zeros(len(xyz), bool)
    for cam in rig.cameras:
        intr = cam.intrinsics
        assert intr is not None
        u, v, _, front = camera_points(se3_inverse(rig.base_T(cam.id)) @ rig.base_T(lid), intr.K, xyz, min_depth)
        seen |= front & (u >= 0) & (v >= 0) & (u < intr.width) & (v < intr.height)
    return int(seen.sum())


def edge_frames(rig: Rig, frames: Sequence[Frame], lid: str, use_motion: bool = True,
                samples: Sequence[LidarEdges | None] | None = None, deskew: bool = True,
                per_sample: bool = True) -> list[EdgeFrame]:
    """Edge frames of ``frames``: each sweep's edge samples (``samples``, where already computed) and returns, and
    each camera's edge map (undistorted image; the pyramid's crossing edges follow the LiDAR's spin axis at the
    rig's pose; the edges that persist at the same pixels through a moving log are the ego vehicle's and are left
    out, :mod:`calibbev.engine.visibility`), with the rig's motion to each camera's capture when ``use_motion`` and
    the frame carries it. With ``use_motion`` and ``deskew``, a sweep with per-point times whose frame carries the
    rig's motion over it is first moved to its stamp through the prior extrinsic
    (:func:`calibbev.engine.motion.deskewed_sweep`) for the cameras' depth test. Its edge samples are then, with
    ``per_sample`` (the default), those of the sweep as measured, each keeping its own instant, and the solve moves
    each through the pose being solved for (:func:`calibbev.engine.motion.timed_samples`); without, those of the
    deskewed sweep, moved through the prior once (exact only at the prior)."""
    out = []
    base_T_lidar = rig.base_T(lid)
    images: dict[str, list[np.ndarray]] = {}
    for f in frames:
        for cid, im in f.images.items():
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            images.setdefault(cid, []).append(undistort(im.image, intr) if intr.is_distorted else im.image)
    ego = {cid: _ignored(rig, cid, ims) for cid, ims in images.items()}
    seen = dict.fromkeys(images, 0)
    for k, f in enumerate(frames):
        maps = {}
        for cid in f.images:
            intr = rig.sensor(cid).intrinsics
            assert intr is not None
            axis = (se3_inverse(rig.base_T(cid)) @ base_T_lidar)[:3, 2]  # the LiDAR's spin axis in the camera
            im = images[cid][seen[cid]]
            seen[cid] += 1
            mask = ego[cid]
            maps[cid] = edge_map(im, intr.K, axis, ignore=mask if mask is not None and mask.shape == im.shape[:2]
                                 else None)
        known = None if samples is None else samples[k]
        # the motion registered from this LiDAR's own sweeps is known in its frame: exact for any pose
        own = own_registration(f, lid) if use_motion and per_sample else None
        over_sweep = own is not None and (sm := sweep_motion_of(f.meta, lid)) is not None and sm[2] == "registration"
        L, over = (np.eye(4), own) if over_sweep else (base_T_lidar, None)
        sweep = deskewed_sweep(f, lid, L, over) if use_motion and deskew else None
        if sweep is not None and per_sample:  # edges of the sweep as measured, each sample moved in the solve
            known = timed_samples(f, lid, known if known is not None else frame_edges(f, lid), L, over)
            if over_sweep:  # deskewed in the LiDAR's own frame: exact, nothing left to move per sample
                known = dataclasses.replace(known, measured=None, motion=None)
        elif sweep is not None:  # edges of the points at the sweep's stamp (those of the skewed sweep are not used)
            known = lidar_edges(sweep.points, ring=sweep.ring)
        cloud = (sweep if sweep is not None else f.clouds[lid]).points[:, :3].astype(np.float32)
        out.append(EdgeFrame(known if known is not None else frame_edges(f, lid), maps, cloud=cloud))
        if not use_motion:
            continue
        moved = {c: m for c in maps if (m := motion_of(f.meta, c, lid)) is not None}
        # where the registration that should have given the motion failed or was degenerate (the scene does not pin
        # the motion down), a camera that fired away from the sweep is left out: at speed its view is off by an
        # unknown amount that every such frame shares, a bias the held-out evidence cannot see (docs/RESULTS.md,
        # "Ego-motion and surround timing")
        t_l = int(f.clouds[lid].stamp_ns)
        out[-1].unmoved = [c for c in maps if c not in moved and abs(f.images[c].stamp_ns - t_l) > AT_SWEEP_NS] \
            if registration_refused(f) else []
        for c in out[-1].unmoved:
            del maps[c]
        rolling = [c for c in maps if rig.sensor(c).rolling_shutter is not None]
        if own is not None and (f.meta or {}).get(MOTION_SOURCE_KEY) == "registration" and \
                out[-1].samples.motion is None:  # (no sample left to move in the rig's frame)
            # the cameras' motion in the LiDAR's frame, from the same registration
            out[-1].motion = {c: scaled_motion(own[0], (f.images[c].stamp_ns - t_l) / own[1]) for c in moved}
            out[-1].motion_frame = "lidar"
            out[-1].readout = {c: own for c in rolling}  # (constant velocity: the same step over any span)
            out[-1].velocity = own
        else:
            out[-1].motion = moved
            out[-1].readout = {c: (got[0], got[1]) for c in rolling if (got := readout_motion_of(f.meta, c))}
            got = frame_velocity(f, lid)
            out[-1].velocity = None if got is None else (got[0], got[1])
            out[-1].registered_velocity = velocity_registration(f, lid) if got is None else None
    return out


def _ignored(rig: Rig, cid: str, images: Sequence[np.ndarray]) -> np.ndarray | None:
    """The pixels of camera ``cid`` whose edges do not count: the ego vehicle's persistent edges in its ``images``
    and the rig's ``image_mask`` (None: none)."""
    persistent = persistent_edges(images)
    masked = image_mask(rig.sensor(cid), (images[0].shape[1], images[0].shape[0]))
    if masked is None or persistent is None:
        return masked if persistent is None else persistent
    return masked | persistent


def _visible(rig: Rig, ef: EdgeFrame, cid: str, lid_pose: np.ndarray) -> np.ndarray:
    """Per sample of ``ef``: visible to camera ``cid`` at the LiDAR pose ``lid_pose`` (rig frame): not hidden behind
    a nearer return in the camera's depth buffer, not in its near field, not projected into the rig's image mask
    (cached per camera)."""
    if cid not in ef.visible:
        cam = rig.sensor(cid)
        intr = cam.intrinsics
        assert intr is not None
        c_T_l = se3_inverse(rig.base_T(cid)) @ lid_pose
        xyz = ef.samples.xyz
        bad = near(c_T_l, xyz)
        if ef.cloud is not None and len(xyz):
            bad |= hidden(c_T_l, intr.K, (intr.width, intr.height), ef.cloud, xyz)
        masked = image_mask(cam)
        if masked is not None and len(xyz):
            u, v, _, front = camera_points(c_T_l, intr.K, xyz, 0.0)
            ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
            inside = front & (ui >= 0) & (vi >= 0) & (ui < intr.width) & (vi < intr.height)
            bad[inside] |= masked[vi[inside], ui[inside]]
        ef.visible[cid] = ~bad
    return ef.visible[cid]


@dataclass
class _LineSamples:
    """A rolling-shutter camera's view samples at a pose (:attr:`calibbev.edge_align.View.relinearise`): each sample at
    the instant of its image line, found where it lands at that pose (:func:`calibbev.engine.shutter.line_instants`).

    In the LiDAR's frame (``frame == "lidar"``: the camera's motion known there and already in ``at_stamp``), the
    samples themselves move, ``L_i · p_i``; in the rig's, the line's motion acts after the camera's ``M`` and the
    rolling sweep's ``S_i``: ``sample_T = L_i · M · S_i`` on the samples as ``measured`` (``alone``: one camera's
    view, whose solved pose is its ``cam_T_lidar``: seen from the camera, ``c_T_base · L_i M S_i · base_T_c``)."""

    shutter: RollingShutter
    intr: Intrinsics
    step: np.ndarray  # X(t_c + d)_T_X(t_c), the motion over the readout, in the motion's frame X
    d_ns: int
    base_T_c: np.ndarray
    frame: Literal["base", "lidar"]
    at_stamp: np.ndarray  # (N, 3): the samples at the sweep's stamp (lidar frame: moved by the camera's motion)
    measured: np.ndarray  # (N, 3): the samples the solve moves (as measured, for a rolling sweep)
    M: np.ndarray | None
    S: np.ndarray | None  # (N, 4, 4) a rolling sweep's per-sample motion, or None
    alone: bool

    def __post_init__(self) -> None:
        self.c_T_base = se3_inverse(self.base_T_c)
        self.rotvec = np.asarray(matrix_to_axis_angle(self.step[:3, :3]), np.float64)
        M = np.eye(4) if self.M is None else self.M
        after = M if self.S is None else M @ self.S  # what acts before the line's motion: M · S_i
        self._after = after @ self.base_T_c if self.alone else after
        self._offsets: np.ndarray | None = None  # the line instants last found (the next pose starts from them)

    def __call__(self, a_T_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        lid_pose = self.base_T_c @ a_T_lidar if self.alone else a_T_lidar  # the LiDAR's rig pose
        if self.frame == "lidar":
            c_T_x, x_T_l = self.c_T_base @ lid_pose, np.eye(4)
        else:
            c_T_x, x_T_l = self.c_T_base, (self.M if self.M is not None else np.eye(4)) @ lid_pose
        self._offsets = line_instants(self.shutter, self.intr, c_T_x, x_T_l, self.at_stamp, self.step, self.d_ns,
                                      self.rotvec, start=self._offsets)
        lines = line_motion(self.step, self.d_ns, self._offsets, self.rotvec)
        if self.frame == "lidar":
            return np.einsum("nij,nj->ni", lines[:, :3, :3], self.at_stamp) + lines[:, :3, 3], None
        T = lines @ self._after
        return self.measured, (self.c_T_base @ T if self.alone else T)


def _views(rig: Rig, frames: list[EdgeFrame], cams: list[str], lid_pose: np.ndarray, alone: bool = False,
           kinds: tuple[int, ...] | None = None, delay_s: float = 0.0) -> tuple[list[View], list[int]]:
    """Fused views (``c_T_a = cam_T_rig``; the rig pose of the LiDAR is solved for) or, with ``alone``, one camera's
    views with ``c_T_a = I`` (its cam_T_lidar is solved for); with each view's frame index. Each view holds the
    samples its camera sees at ``lid_pose`` (the LiDAR's rig pose the decision starts from; :func:`_visible`).
    ``kinds``: only the samples of these kinds (0 depth edges, 1 texture edges; all when None). ``delay_s``: every
    camera taken as captured that long after its stamp (the frame's velocity, ``EdgeFrame.velocity``; frames
    without one unchanged): the timing check's hypothesis of wrong camera stamps."""
    out, frame_of = [], []
    for k, ef in enumerate(frames):
        kind_ok = np.ones(len(ef.samples), bool) if kinds is None else np.isin(ef.samples.kind, kinds)
        for cid in cams:
            if cid in ef.maps and kind_ok.any():
                intr = rig.sensor(cid).intrinsics
                assert intr is not None
                keep = kind_ok & _visible(rig, ef, cid, lid_pose)
                if not keep.any():
                    continue
                samples = ef.samples.subset(keep)
                c_T_base = se3_inverse(rig.base_T(cid))
                M = _delayed_motion(ef, ef.motion.get(cid), delay_s)  # the sweep's instant to the camera's
                if ef.motion_frame == "lidar":  # in the LiDAR's frame, before its pose: the samples themselves move
                    xyz = samples.xyz if M is None else samples.xyz @ M[:3, :3].T + M[:3, 3]
                    samples = LidarEdges(xyz, samples.kind, samples.method, samples.rings, samples.origin)
                    M = None
                at_stamp = samples  # (the samples at the sweep's stamp, where each one's image line is found)
                if alone:  # c_T_base M base_T_lidar = (c_T_base M base_T_c) c_T_lidar
                    c_T_a = np.eye(4) if M is None else c_T_base @ M @ rig.base_T(cid)
                else:
                    c_T_a = c_T_base if M is None else c_T_base @ M
                sample_T = S = None
                if samples.measured is not None and samples.motion is not None:
                    # each sample as measured, moved from its instant to the sweep's by the rig's motion after the
                    # solved pose (alone: that motion seen from the camera, c_T_base · S · base_T_c)
                    S = samples.motion
                    sample_T = S if not alone else c_T_base @ S @ rig.base_T(cid)
                    samples = LidarEdges(samples.measured, samples.kind, samples.method, samples.rings,
                                         samples.origin)
                relinearise = None
                shutter = rig.sensor(cid).rolling_shutter
                if shutter is not None and cid in ef.readout and len(samples):
                    # each sample at its image line's instant, derived again as the solved pose moves
                    relinearise = _LineSamples(shutter, intr, ef.readout[cid][0], ef.readout[cid][1],
                                               se3_inverse(c_T_base), ef.motion_frame, at_stamp.xyz, samples.xyz,
                                               M, S, alone)
                    xyz, sample_T = relinearise(c_T_base @ lid_pose if alone else lid_pose)
                    c_T_a = np.eye(4) if alone else c_T_base  # (the camera's motion is in the samples' now)
                    samples = LidarEdges(xyz, samples.kind, samples.method, samples.rings, samples.origin)
                out.append(View(c_T_a, intr.K, ef.maps[cid], samples, cid, sample_T, relinearise))
                frame_of.append(k)
    return out, frame_of


def _registered_velocity(frames: list[EdgeFrame]) -> list[EdgeFrame]:
    """The frames, those whose cameras all fire at the sweep with the velocity they were registered for
    (``registered_velocity``, in the LiDAR's frame: they have no camera motion to put it in another)."""
    return [dataclasses.replace(ef, velocity=ef.registered_velocity, motion_frame="lidar")
            if ef.velocity is None and ef.registered_velocity is not None else ef for ef in frames]


def _delayed_motion(ef: EdgeFrame, M: np.ndarray | None, delay_s: float) -> np.ndarray | None:
    """A camera's motion ``M`` (points from the sweep's instant to the camera's; None: none) with the camera taken as
    captured ``delay_s`` after its stamp: ``base(t_c + δ)_T_base(t_c) · M`` (or the LiDAR frame's), from the frame's
    velocity (unchanged without one)."""
    if not delay_s or ef.velocity is None:
        return M
    D = ef.delay_motion.get(delay_s)
    if D is None:
        D = ef.delay_motion[delay_s] = scaled_motion(ef.velocity[0], delay_s * 1e9 / ef.velocity[1])
    return D if M is None else D @ M


def _delayed(frames: list[EdgeFrame], delay_s: float | Mapping[str, float]) -> list[EdgeFrame]:
    """The frames with every camera taken as captured ``delay_s`` after its stamp, or each camera of a mapping
    (camera id -> s) its own delay, the others as they are (frames with a velocity; the visibility cache is shared:
    it does not depend on the motion)."""
    def of(cid: str) -> float:
        return delay_s.get(cid, 0.0) if isinstance(delay_s, Mapping) else delay_s

    return [dataclasses.replace(ef, motion={cid: M for cid in ef.maps
                                            if (M := _delayed_motion(ef, ef.motion.get(cid), of(cid))) is not None})
            if ef.velocity is not None else ef for ef in frames]


def _ms(seconds: float) -> str:
    """A delay in whole ms with its sign ("+0", never "-0")."""
    return f"{round(1e3 * seconds):+d}"


def _n(k: int, noun: str) -> str:
    return f"{k} {noun}" + ("" if k == 1 else "s")


def _dist(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    r, t = residuals(a[None], b)
    return float(r[0]), float(t[0])


def _far(a: np.ndarray, b: np.ndarray, deg: float, m: float) -> bool:
    r, t = _dist(a, b)
    return r > deg or t > m


def edge_stage(rig: Rig, frames: list[EdgeFrame], pose_net: np.ndarray, prior: np.ndarray,
               opts: CalibrationOptions, timing: CameraTiming | None = None) -> EdgeOutcome:
    """Candidates, their held-out evidence and the verdict (see the module docstring). When cameras turn out
    suspect against the first decision's pose, the decision is made again without them (at least two cameras
    must remain), those suspect for their stamps alone kept at their own delays. A move on a moving rig is then
    profiled over camera delays (:func:`_timing`); when the log rules the stamps out, everything is done again with
    the cameras delayed by the log's estimate (``timing``: the frames are already delayed, and not profiled
    again)."""
    cams = [c.id for c in rig.cameras]
    first = _decide(rig, frames, cams, pose_net, prior, opts)
    if isinstance(first, EdgeOutcome):
        return _with_timing(first, timing)
    calls = _camera_calls(rig, frames, first.pose, opts, timing)
    suspects = [cid for cid, k in calls.items() if k.status == "suspect"]
    if len(suspects) > len(calls) / 2:  # most cameras disagree: the fused estimate is in doubt, not the cameras
        for cid in suspects:
            calls[cid] = dataclasses.replace(
                calls[cid], status="inconclusive",
                message=calls[cid].message.replace(": check its extrinsic and intrinsics", "") +
                f", as do {len(suspects) - 1} of the other {len(calls) - 1} cameras: the fused estimate, not this "
                "camera, is in doubt")
        what = "the prior" if first.chosen is first.prior else first.chosen.name
        note = (f"{len(suspects)} of {len(calls)} cameras alone disagree with {what} on held-out frames: the fused "
                "estimate is in doubt")
        late = {cid: t.delay_s for cid in suspects if (t := calls[cid].timing) is not None and t.off}
        if late:  # cameras whose delays differ: the stamps, not the extrinsics, are the first thing to check
            spread = [t.delay_s for c in calls.values() if (t := c.timing) is not None]
            note += (f"; {len(late)} of them for their stamps (the cameras' delays span {_ms(min(spread))} to "
                     f"{_ms(max(spread))} ms: are the images stamped at their capture, or with the sweep's time?)")
        first = first.demoted(first.reason + f"; moreover {note}" if first.verdict == "inconclusive" else
                              f"inconclusive: {note}; the prior is kept", prior)
        return _with_timing(first.outcome(frames, pose_net, calls, []), timing)
    good = [c for c in cams if c not in suspects]
    if opts.camera_stamps == "checked" or any(k.timing is not None and k.timing.off for k in calls.values()):
        # images stamped at the sweep are registered for the per-camera check alone; once it finds a camera's
        # stamps off, the others' are in doubt too, and the decision is profiled over a common delay as well (as it
        # always is when the stamps are explicitly "checked")
        frames = _registered_velocity(frames)
    # a camera whose stamps alone are off is brought back with its own delay from the others' (the common delay is
    # the common profile's to find): its views count again, as captured when they were
    offsets = {cid: t.delay_s - t.others_s for cid in suspects if (t := calls[cid].timing) is not None and t.off
               and t.others_s is not None} if opts.late_cameras == "corrected" else {}
    used, seen = cams, frames
    decision, excluded, corrected = first, [], {}
    if suspects and len(good) >= 2:
        used = [c for c in cams if c in good or c in offsets]
        seen = _delayed(frames, offsets) if offsets else frames
        second = _decide(rig, seen, used, pose_net, prior, opts)
        if not isinstance(second, EdgeOutcome):
            decision, excluded, corrected = second, [c for c in suspects if c not in offsets], offsets
        else:
            used, seen = cams, frames
    if decision.verdict != "confirmed" and timing is None and stamps_checked(opts.camera_stamps, rig):
        decision, found = _timing(rig, seen, used, decision, prior, opts)
        if found is not None:  # everything again with the cameras delayed (the log's estimate, or the least move);
            # each camera's own delay is found again there
            return edge_stage(rig, _delayed(frames, found.delay_s), pose_net, prior, opts, timing=found)
    for cid, dt in corrected.items():
        calls[cid] = dataclasses.replace(calls[cid], message=calls[cid].message + (
            f"; the decision uses its images as captured {_ms(dt)} ms from the other cameras' instants"))
    return _with_timing(decision.outcome(seen, pose_net, calls, excluded, corrected), timing)


def _with_timing(outcome: EdgeOutcome, timing: CameraTiming | None) -> EdgeOutcome:
    """``outcome`` of frames delayed by ``timing.delay_s``, saying why; with the "least_move" delay the translation
    along the drive is what the prior says (``kept_from_prior``, ``weak_directions``)."""
    if timing is None:
        return outcome
    lo, hi = (f"{1e3 * x:+.0f}" for x in timing.plausible_s)
    with_delay = f"with every camera taken as captured {1e3 * timing.delay_s:+.0f} ms from its stamp"
    if timing.basis == "estimated":
        note = f"{with_delay}: the log rules out images captured at their stamps (plausible delays {lo} to {hi} ms)"
        if outcome.uncertainty is not None and outcome.verdict == "calibrated":  # the estimate's own spread
            u, reach = outcome.uncertainty, timing.reach
            outcome.uncertainty = u.model_copy(update={
                "bound_rot_deg": float(np.hypot(u.bound_rot_deg or 0.0, reach.rot_deg)),
                "bound_trans_m": None if u.bound_trans_m is None else float(np.hypot(u.bound_trans_m, reach.trans_m))})
    else:
        along = f"translation along {timing.drive_axis}" if timing.drive_axis else "translation along the drive"
        zero = "" if timing.plausible_s[0] <= 0.0 <= timing.plausible_s[1] else ", none of them 0 ms"
        note = (f"{with_delay}: this log cannot tell a camera delay from a {along} (the LiDAR's axes; plausible "
                f"delays {lo} to {hi} ms{zero}, over which the fit moves {timing.reach.trans_m:.3f} m), so the delay "
                f"at which the {along} stays at the prior's value is used; check the camera stamps or calibrate on a "
                "drive that changes speed")
        if outcome.uncertainty is not None:
            u = outcome.uncertainty
            outcome.uncertainty = u.model_copy(update={
                "kept_from_prior": [a for a in AXIS_NAMES if a in u.kept_from_prior or a == along],
                "weak_directions": [*u.weak_directions, f"{along} (camera timing)"]})
    outcome.reason = f"{outcome.reason} ({note})"
    if outcome.report is not None:
        outcome.report = outcome.report.model_copy(update={"timing": timing, "reason": outcome.reason})
    return outcome


def _camera_timing(profile: DelayProfile, basis: Literal["stamps", "estimated", "least_move"], delay_s: float,
                   axis: str | None = None) -> CameraTiming:
    # how far the fit moves over the plausible delays: from the estimate's (the grid's best) or from zero delay's
    r, t = profile.reach(profile.best if basis == "estimated" else 0.0)
    speeds = profile.speeds_mps
    return CameraTiming(delay_s=delay_s, basis=basis, plausible_s=[min(profile.plausible), max(profile.plausible)],
                        best_s=profile.best, speeds_mps=[min(speeds), max(speeds)] if speeds else None,
                        reach=RotTrans(rot_deg=r, trans_m=t), drive_axis=axis)


def _timing(rig: Rig, frames: list[EdgeFrame], cams: list[str], decision: _Decision, prior: np.ndarray,
            opts: CalibrationOptions) -> tuple[_Decision, CameraTiming | None]:
    """What camera stamps that are off would do to a ``calibrated`` or ``inconclusive`` decision on a moving rig
    (its frames carry a velocity), by the camera-delay profile (calibbev.engine.timing). Returns the decision and,
    when the caller must decide again with every camera delayed, the delay to use (an inconclusive decision: only
    the first case):

    - the log rules out images captured at their stamps and pins the delay down (the fitted pose moves over the
      plausible delays by no more than the result's limits): its estimate (``basis`` "estimated");
    - the stamps are plausible and the fitted pose moves over the plausible delays by no more than the result's
      limits: the timing does not matter, the decision stands (``basis`` "stamps");
    - otherwise the log cannot tell a camera delay from a translation along the drive. When the prior at some delay
      explains the move as well, the move is put down to timing (:func:`_timing_check`, inconclusive); else the
      plausible delay at which the fitted translation along the drive stays at the prior's value (``basis``
      "least_move"): the move keeps what the timing cannot explain (its rotation, the translation across the drive)
      and nothing of what it can.
    Frames without a velocity leave the decision as it is; a profile that cannot be built leaves it to
    :func:`_timing_check`."""
    moving = [(ef, ef.velocity) for ef in frames if ef.velocity is not None and ef.velocity[1] != 0]
    if not moving:
        return decision, None
    views, frame_of = _views(rig, frames, cams, prior, kinds=(0,))
    problem_at = _problems_at(rig, frames, cams, prior, {0.0: EdgeProblem(views) if views else None})
    speeds = [float(np.linalg.norm(v[0][:3, 3])) / abs(v[1] * 1e-9) for _, v in moving]
    # each frame's displacement in the LiDAR's own axes (the motion is in the rig's frame or the LiDAR's)
    shifts = [v[0][:3, 3] if ef.motion_frame == "lidar" else prior[:3, :3].T @ v[0][:3, 3] for ef, v in moving]
    profile = delay_profile(problem_at, decision.pose, np.stack([prior, decision.pose]), np.asarray(frame_of),
                            opts.evidence_tau_px, opts.evidence_alpha, speeds)
    if profile is None:
        return _timing_check(rig, frames, cams, decision, prior, opts, problem_at), None

    def within(reach: tuple[float, float]) -> bool:
        return reach[0] <= opts.max_bound_deg and reach[1] <= opts.max_bound_m

    if profile.stamps_off and within(profile.reach(profile.best)):  # (zero ruled out: the best is another delay)
        return decision, _camera_timing(profile, "estimated", refine_delay(profile))
    if decision.verdict != "calibrated":  # nothing moved: only stamps the log rules out change anything
        return decision.timed(_camera_timing(profile, "stamps", 0.0)), None
    if not profile.stamps_off and within(profile.reach()):
        return decision.timed(_camera_timing(profile, "stamps", 0.0)), None
    checked = _timing_check(rig, frames, cams, decision, prior, opts, problem_at, rotation_too=False)
    if checked is not decision:
        head, _, tail = checked.reason.rpartition("; the prior is kept")
        checked.reason = f"{head} ({profile.summary()}); the prior is kept{tail}" if head else checked.reason
        return checked.timed(_camera_timing(profile, "stamps", 0.0)), None
    try:
        u, axis = drive_direction(shifts, prior, "lidar")
    except ValueError:  # the frames turn without moving: no translation for a delay to mimic
        return decision.timed(_camera_timing(profile, "stamps", 0.0)), None
    delay = least_move_delay(profile, prior, u)
    return decision, _camera_timing(profile, "least_move", delay, None if axis is None else "xyz"[axis])


def _problems_at(rig: Rig, frames: list[EdgeFrame], cams: list[str], prior: np.ndarray,
                 built: dict[float, EdgeProblem | None] | None = None, alone: bool = False,
                 kinds: tuple[int, ...] | None = (0,)) -> Callable[[float], EdgeProblem | None]:
    """The views of ``cams`` at ``prior`` (``alone`` and ``kinds`` as :func:`_views` takes them; by default the fused
    depth-edge views) with every camera delayed by δ, as an edge problem per δ (built once each, ``built`` those
    already at hand; None: no views). The problems of other delays share the stacked maps of the one at zero."""
    problems: dict[float, EdgeProblem | None] = dict(built or {})

    def problem_at(delay: float) -> EdgeProblem | None:
        if delay not in problems:
            views, _ = _views(rig, frames, cams, prior, alone=alone, kinds=kinds, delay_s=delay)
            problems[delay] = EdgeProblem(views, like=problems.get(0.0)) if views else None
        return problems[delay]

    return problem_at


def _timing_check(rig: Rig, frames: list[EdgeFrame], cams: list[str], decision: _Decision, prior: np.ndarray,
                  opts: CalibrationOptions, problem_at: Callable[[float], EdgeProblem | None] | None = None,
                  rotation_too: bool = True) -> _Decision:
    """A move that wrong camera stamps explain as well is not evidence of a new extrinsic: on a moving rig, every
    camera taken as captured ``δ`` later (``_TIMING_DELAYS_S``) sees the scene from ``v·δ`` farther along, which an
    extrinsic moved along the drive mimics (exactly, at constant velocity). The mean edge cost of the moved pose at
    the stamps is compared with that of (1) the prior and (2) the move's rotation with the prior's translation, each
    with every camera delayed by each of ``_TIMING_DELAYS_S``: when some delay recovers at least ``_TIMING_SHARE`` of
    the improvement the move (or its translation) brings, the move is demoted (inconclusive, the prior kept) and the
    reason names the delay. A rig standing still, or frames without a known velocity, pass unchanged."""
    if not any(ef.velocity is not None for ef in frames):
        return decision
    pose = decision.pose
    ref = np.stack([prior, pose])
    tau = opts.evidence_tau_px
    problem_at = problem_at or _problems_at(rig, frames, cams, prior)

    def mean_cost(delay: float, at: np.ndarray) -> float:
        problem = problem_at(delay)
        if problem is None:
            return math.inf
        c, n = problem.view_costs(at, ref, tau)
        return float(np.sum(c * n) / max(float(np.sum(n)), 1.0))

    moved = mean_cost(0.0, pose)
    turned = pose.copy()
    turned[:3, 3] = prior[:3, 3]  # the move's rotation alone: is its translation what a delay would explain?
    for what, start in (("the move", prior), ("the move's translation", turned))[:2 if rotation_too else 1]:
        at_start = mean_cost(0.0, start)
        gain = at_start - moved
        if not gain > 0 or _dist(start, pose)[1] < opts.same_pose_m:
            continue
        costs = {d: mean_cost(d, start) for d in _TIMING_DELAYS_S}
        best = min(costs, key=lambda d: costs[d])
        share = (at_start - costs[best]) / gain
        if share >= _TIMING_SHARE:
            r, t = _dist(pose, prior)
            kept = "the prior" if start is prior else "the moved rotation with the prior's translation"
            return decision.demoted(
                f"inconclusive: {what} ({r:.2f}° / {t:.3f} m from the prior) is explained as well by the cameras' "
                f"images being captured {1e3 * best:+.0f} ms from their stamps, with {kept} (that delay recovers "
                f"{100 * share:.0f} % of the edge-cost improvement): a camera timing error and a move along the drive "
                "cannot be told apart here; check the camera stamps (driver latency, the rig's "
                "rolling_shutter.stamp_at) or calibrate on a drive that changes speed; the prior is kept", prior)
    return decision


@dataclass
class _Units:
    """The unit of the decision's paired test, per view: its frame, or the view itself (see :func:`_decide`)."""

    unit: Literal["frame", "view"]
    unit_of: np.ndarray  # V, the unit of each view
    frame_of: np.ndarray  # V, the frame of each view
    scored: int  # units with at least one sample in view
    views: int  # views with at least one sample in view

    @classmethod
    def of(cls, frame_of: np.ndarray, counts: np.ndarray, min_frames: int, several_cameras: bool) -> _Units:
        frames = len(set(frame_of[counts > 0].tolist()))
        views = int(np.sum(counts > 0))
        if frames >= min_frames or not several_cameras:
            return cls("frame", frame_of, frame_of, frames, views)
        return cls("view", np.arange(len(frame_of)), frame_of, views, views)

    def consistent(self, a: np.ndarray, b: np.ndarray, counts: np.ndarray) -> bool:
        """With views as the unit: ``b`` lowers the sample-weighted cost of every frame (a frame where it is worse
        would be hidden among many better views). Always true with frames as the unit."""
        return self.unit == "frame" or bool(compare(a, b, counts, self.frame_of).per_frame.min() > 0)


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
    texture: tuple[bool, float | None] = (True, None)  # texture samples used, and the check's factor
    timing: CameraTiming | None = None  # the camera-delay profile of the move (_timing)

    @property
    def pose(self) -> np.ndarray:
        return self.chosen.pose

    def timed(self, timing: CameraTiming) -> _Decision:
        return dataclasses.replace(self, timing=timing)

    def demoted(self, reason: str, prior: np.ndarray) -> _Decision:
        """The same evidence with the prior kept and the verdict inconclusive; the bound reaches the pose that was
        rejected."""
        r, t = _dist(self.chosen.pose, prior)
        u = self.uncertainty
        unc = u.model_copy(update={"bound_rot_deg": max(u.bound_rot_deg or 0.0, r),
                                   "bound_trans_m": max(u.bound_trans_m or 0.0, t)})
        ev = self.evidence.model_copy(update={"result_cost": self.evidence.prior_cost, "p_value": None})
        return _Decision("inconclusive", reason, self.prior, unc, ev, self.best, self.cost_start, self.prior,
                         self.texture, self.timing)

    def outcome(self, frames: list[EdgeFrame], pose_net: np.ndarray, calls: dict[str, CameraCall],
                excluded: list[str], corrected: Mapping[str, float] | None = None) -> EdgeOutcome:
        start, sol = self.best
        d = _dist(self.pose, pose_net)
        report = EdgeAlignment(
            applied=self.verdict == "calibrated" and self.chosen.fitted, reason=self.reason,
            start="prior" if "prior" in start else "network", network_rig_T_lidar=pose_net.tolist(),
            change_from_network=RotTrans(rot_deg=d[0], trans_m=d[1]), frames=len(frames), samples=sol.samples,
            inliers=sol.inliers, cost_start=self.cost_start, cost=float(sol.cost), excluded_cameras=excluded,
            texture_edges=self.texture[0], texture_gain=self.texture[1], timing=self.timing)
        reason = self.reason + (f" (without the suspect camera(s) {', '.join(excluded)})" if excluded else "")
        if corrected:
            reason += (" (with the images of " + ", ".join(f"{c} taken as captured {_ms(dt)} ms from the other "
                                                          "cameras'" for c, dt in corrected.items()) + ")")
        return EdgeOutcome(self.verdict, reason, self.pose, self.uncertainty, self.evidence, report, calls)


def _texture_check(rig: Rig, frames: list[EdgeFrame], cams: list[str], prior: np.ndarray, opts: CalibrationOptions
                   ) -> tuple[bool, float | None, AlignResult | None]:
    """Whether the texture (intensity-edge) samples carry alignment information here: at the depth-edge solution
    from the prior, turning the pose by ±0.5° about each axis must raise their mean robust cost by ``_TEXTURE_GAIN``
    on average. A LiDAR whose intensity steps are speckle, or whose intensity does not follow the image's texture,
    fails and its texture samples are left out (they would only bias the solve). Returns the decision, the measured
    factor (None when there was nothing to measure) and the depth-edge solution when it was left out (reused as the
    solve from the prior)."""
    tex, _ = _views(rig, frames, cams, prior, kinds=(1,))
    if not tex:
        return False, None, None
    depth, _ = _views(rig, frames, cams, prior, kinds=(0,))
    if not depth:
        return True, None, None
    solution = EdgeProblem(depth).solve(prior, _FUSED)
    T = solution.a_T_lidar
    problem = EdgeProblem(tex)
    tau = opts.evidence_tau_px
    c0, n0 = problem.view_costs(T, T, tau)
    w = n0.astype(np.float64)
    base = float(np.sum(c0 * w)) / max(float(w.sum()), 1.0)
    if w.sum() == 0 or base <= 0:
        return False, None, solution
    rises = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            xi = np.zeros(6)
            xi[axis] = sign * np.radians(_TEXTURE_PROBE_DEG)
            c = problem.view_costs(T @ exp_se3(xi), T, tau)[0]
            rises.append(float(np.sum(c * w)) / float(w.sum()) / base)
    gain = float(np.mean(rises))
    informative = gain >= _TEXTURE_GAIN
    return informative, gain, None if informative else solution


def _decide(rig: Rig, frames: list[EdgeFrame], cams: list[str], pose_net: np.ndarray, prior: np.ndarray,
            opts: CalibrationOptions) -> _Decision | EdgeOutcome:
    """The decision on the views of ``cams``, or an inconclusive outcome when there is too little to score."""
    texture, texture_gain, depth_solution = _texture_check(rig, frames, cams, prior, opts)
    views, frame_list = _views(rig, frames, cams, prior, kinds=None if texture else (0,))
    if not views:
        return no_evidence(prior, "inconclusive: no LiDAR edge sample projects into any image")
    frame_of = np.asarray(frame_list)
    problem = EdgeProblem(views)
    tau = opts.evidence_tau_px
    _, counts = problem.view_costs(prior, prior, tau)
    scored_frames = len({f for f, n in zip(frame_of, counts, strict=True) if n > 0})
    samples = int(counts.sum())
    # the unit of the paired test: frames (their cameras share the sweep's motion and timing), or, when a log has
    # fewer frames than the test needs and several cameras, views (one camera in one frame: a surround rig's cameras
    # see different parts of the scene); then no frame may say the candidate is worse (_Units.consistent)
    units = _Units.of(frame_of, counts, opts.evidence_min_frames, len(cams) > 1)
    if units.scored < opts.evidence_min_frames or samples < opts.edge_min_samples:
        return no_evidence(prior, f"inconclusive: {_n(scored_frames, 'frame')} ({_n(units.views, 'view')}) with "
                                  f"{samples} LiDAR edge samples in view (need {opts.evidence_min_frames} frames, or "
                                  f"as many views of several cameras, and {opts.edge_min_samples} samples): too little "
                                  "to tell a better pose from the prior")
    fold = folds_of(units.unit_of, min(opts.evidence_folds, units.scored))

    # 1. edge solutions from several starts; solutions that agree are one candidate (the lower cost kept)
    starts = [("the network", pose_net), ("the prior", prior)]
    if not _far(prior, pose_net, 0.5, 0.05):
        starts.append(("the network moved by 3° / 0.15 m",
                       pose_net @ make_se3(euler_zyx_to_matrix(np.radians([3.0, 0.0, 0.0])), np.array([0.15, 0, 0]))))
    sols = [(name, depth_solution if name == "the prior" and depth_solution is not None else
             problem.solve(start, _FUSED)) for name, start in starts]
    sols.append(("a search around the prior", problem.solve(prior, _SEARCH)))
    if _dist(prior, pose_net)[0] > _NETWORK_ROTATION_DEG:
        turned = pose_net.copy()
        turned[:3, 3] = prior[:3, 3]
        sols.append(("a search around the network's rotation", problem.solve(turned, _SEARCH)))
    if any(_far(a.a_T_lidar, b.a_T_lidar, opts.edge_agree_deg, opts.edge_agree_m) for _, a in sols for _, b in sols):
        sols.append(("a fine search around the prior", problem.solve(prior, _FINE_SEARCH)))
        name, lowest = min(sols, key=lambda x: x[1].cost)
        if _far(lowest.a_T_lidar, prior, opts.edge_agree_deg, opts.edge_agree_m):
            sols.append((f"a translation search from {name}", problem.solve(lowest.a_T_lidar, _TRANSLATION_SEARCH)))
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

    # 2. candidates scored on held-out frames, all on the samples in view at the prior and at every edge solution
    # within reach (_SCORING_REACH): a sample one pose moves out of the image would otherwise count against it and
    # not against the pose the set was chosen at, which favours the prior over a correct candidate a few degrees away.
    # The network's estimate does not shrink the set (each intersection costs samples, so power; a network estimate
    # worth having has an edge solution next to it)
    ref = np.stack([prior] + [T for T in [r.a_T_lidar for _, r in distinct] + [rot_only.a_T_lidar]
                              if not _far(T, prior, *_SCORING_REACH)])
    counts = problem.view_costs(prior, ref, tau)[1]
    scored_frames, samples = len({f for f, n in zip(frame_of, counts, strict=True) if n > 0}), int(counts.sum())
    cands: list[Candidate] = [score_fixed(problem, "prior", prior, ref, tau),
                              score_fixed(problem, "network", pose_net, ref, tau)]
    cands += [score_fitted(problem, f"edges from {name}", r.a_T_lidar, ref, tau, fold) for name, r in distinct]
    cands.append(score_fitted(problem, "edges from the prior, rotation only", rot_only.a_T_lidar, ref, tau, fold,
                              rotation_only=True))
    base = cands[0]
    unit_of = units.unit_of
    vs_prior = {c.name: compare(base.costs, c.costs, counts, unit_of) for c in cands[1:]}
    moved = {c.name: _far(c.pose, prior, opts.same_pose_deg, opts.same_pose_m) for c in cands[1:]}
    better = [c for c in cands[1:] if moved[c.name] and units.consistent(base.costs, c.costs, counts)
              and vs_prior[c.name].better(opts.evidence_alpha, opts.evidence_min_gain)]

    def not_beaten_by(winner: Candidate) -> list[Candidate]:
        """Candidates (other than ``winner``) that ``winner`` is not significantly better than."""
        return [c for c in cands if c is not winner and not compare(c.costs, winner.costs, counts, unit_of)
                .better(opts.evidence_alpha, opts.evidence_min_gain)]

    def profile(c: Candidate) -> ProfileBound:
        if c.bound is None:
            c.bound = profile_bound(problem, c.pose, c.costs, ref, counts, unit_of, tau, opts.evidence_alpha,
                                    opts.evidence_min_gain, translation=not c.rotation_only, fixed=c.fixed)
        return c.bound

    def determined(c: Candidate) -> bool:
        r, t = profile(c)
        return r <= opts.max_bound_deg and t <= opts.max_bound_m

    # 3. the verdict
    verdict: Verdict
    pinned = [c for c in better if determined(c)]
    source: Candidate | None = None  # the candidate a partial update was derived from
    if better and not pinned and opts.partial_update:
        # a degeneracy-aware update: the best candidate improves on the prior but some directions are not pinned
        # down (one camera's roll, the translation of a short log); solve again from the prior with those directions
        # kept at the prior's values, and let that candidate face the same held-out test and profile
        best = min(better, key=lambda c: float(np.sum(counts * c.costs)))
        keep = _unpinned(profile(best), best, opts)
        if 0 < len(keep) < 6:
            source = best
            sol = problem.solve(prior, _FUSED.replace(fixed=keep))
            part = score_fitted(problem, f"edges from the prior, {_axis_words(keep)} kept", sol.a_T_lidar, ref, tau,
                                fold, fixed=keep)
            cands.append(part)
            vs_prior[part.name] = compare(base.costs, part.costs, counts, unit_of)
            moved[part.name] = _far(part.pose, prior, opts.same_pose_deg, opts.same_pose_m)
            if moved[part.name] and units.consistent(base.costs, part.costs, counts) and \
                    vs_prior[part.name].better(opts.evidence_alpha, opts.evidence_min_gain):
                better.append(part)
                if determined(part):
                    pinned.append(part)
    if better and not pinned:
        best = min(better, key=lambda c: float(np.sum(counts * c.costs)))
        r, t = profile(best)
        verdict, chosen = "inconclusive", base
        weak = weak_directions(profile(best), opts.max_bound_deg, opts.max_bound_m)
        reason = (f"inconclusive: {best.name} beats the prior on held-out frames (edge cost "
                  f"{100 * vs_prior[best.name].gain:.1f} % lower), but the data pin it down only to {r:.2f}° / "
                  f"{t:.3f} m (limits {opts.max_bound_deg}° / {opts.max_bound_m} m)"
                  + (f"; not pinned down: {', '.join(weak)} (the LiDAR's axes)" if weak else "")
                  + ": not enough to move the rig; the prior is kept")
    elif better:
        best = min(pinned, key=lambda c: float(np.sum(counts * c.costs)))
        # a rival is another optimum: as good on held-out frames and farther from the best than the data pin the
        # best down (two solutions within its bound are one optimum seen twice)
        reach_r, reach_t = profile(best)
        rivals = [c for c in not_beaten_by(best) if c.name != "prior" and (c in pinned or not c.fitted)
                  and _far(c.pose, best.pose, max(opts.edge_agree_deg, reach_r), max(opts.edge_agree_m, reach_t))]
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
                      f"edge cost by {100 * c.gain:.1f} % (sign-flip p = {c.p_value:.4f} over "
                      f"{_n(c.frames, units.unit)}; threshold {opts.evidence_alpha})")
            if best.fixed:
                reason += (f"; the log does not pin down {_axis_words(best.fixed)} (the LiDAR's axes), which keep the "
                           "prior's values")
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
    unc = _uncertainty(verdict, chosen.pose, prior, fitted, not_beaten_by(chosen), gap, profile(chosen), opts,
                       chosen.kept if verdict == "calibrated" else ())
    if chosen.fixed and source is not None and verdict == "calibrated":
        # the held axes' wrong values bend the moved ones (a translation held off by centimetres tilts the rotation
        # that fits best): the bound reaches the candidate that moved every axis, which the data prefer no less
        # firmly, and adds how far the moved axes follow the held ones over the reach the data leave them
        d = _dist(chosen.pose, source.pose)
        c_r, c_t = held_axes_coupling(problem, chosen.pose, chosen.fixed, profile(source))
        unc = unc.model_copy(update={
            "bound_rot_deg": max(float(np.hypot(unc.bound_rot_deg or 0.0, c_r)), d[0]),
            "bound_trans_m": max(float(np.hypot(unc.bound_trans_m or 0.0, c_t)), d[1])})
    if chosen.rotation_only or {3, 4, 5} <= set(chosen.kept):  # it claims nothing about the translation
        unc = unc.model_copy(update={"bound_trans_m": None, "profile_trans_m": None})
    evidence = _evidence(cands, chosen, vs_prior, counts, views, prior, scored_frames, samples, fold, units.unit,
                         opts)
    return _Decision(verdict, reason, chosen, unc, evidence, distinct[0], float(sols[0][1].cost_start), base,
                     (texture, texture_gain))


def held_axes_coupling(problem: EdgeProblem, pose: np.ndarray, fixed: tuple[int, ...], reach: ProfileBound
                       ) -> tuple[float, float]:
    """How far a partial update's moved axes follow its held ones: for each held axis, the pose solved again with
    that axis moved both ways by the reach the data leave it (``reach``: the profile of the candidate that moved
    every axis; a rotation or translation along the LiDAR's own axes), the others held as before. Returns the root
    sum of squares over the held axes of the larger move of the free components, ``(deg, m)`` (the held components
    themselves are left out: they are the displacement, not its effect)."""
    free_r = [a for a in range(3) if a not in fixed]
    free_t = [a for a in range(3) if 3 + a not in fixed]
    sum_r = sum_t = 0.0
    for k in fixed:
        if k < 3:
            r = reach.rot_axes_deg[k]
            delta = math.radians(r) if r is not None else 0.0
        else:
            r = reach.trans_axes_m[k - 3] if reach.trans_axes_m is not None else None
            delta = r if r is not None else 0.0
        if delta <= 0:
            continue
        worst_r = worst_t = 0.0
        for sign in (1.0, -1.0):
            xi = np.zeros(6)
            xi[k] = sign * delta
            sol = problem.solve(pose @ exp_se3(xi), _FUSED.replace(fixed=fixed)).a_T_lidar
            rel = se3_inverse(pose) @ sol  # in the LiDAR's own axes
            w = np.degrees(np.asarray(matrix_to_axis_angle(np.ascontiguousarray(rel[:3, :3])), np.float64))
            worst_r = max(worst_r, float(np.linalg.norm(w[free_r])) if free_r else 0.0)
            worst_t = max(worst_t, float(np.linalg.norm(rel[:3, 3][free_t])) if free_t else 0.0)
        sum_r += worst_r**2
        sum_t += worst_t**2
    return math.sqrt(sum_r), math.sqrt(sum_t)


def _unpinned(bound: ProfileBound, c: Candidate, opts: CalibrationOptions) -> tuple[int, ...]:
    """The axes of ``c`` the data do not pin down: its own reach past the limits, and what it already kept."""
    rot = [a for a, r in enumerate(bound.rot_axes_deg) if r is not None and r > opts.max_bound_deg]
    trans = [3 + a for a, t in enumerate(bound.trans_axes_m or ()) if t is not None and t > opts.max_bound_m]
    return tuple(sorted(set(rot) | set(trans) | set(c.kept)))


def _axis_words(axes: tuple[int, ...]) -> str:
    """``(0, 3, 5)`` -> ``"rotation about x, translation along x and z"``."""
    rot = "".join("xyz"[a] for a in axes if a < 3)
    trans = "".join("xyz"[a - 3] for a in axes if a >= 3)
    parts = [f"{kind} {' and '.join(ax) if len(ax) < 3 else 'x, y and z'}" for kind, ax in
             (("rotation about", rot), ("translation along", trans)) if ax]
    return ", ".join(parts)


def _uncertainty(verdict: str, pose: np.ndarray, prior: np.ndarray, fitted: Candidate | None,
                 alternatives: list[Candidate], gap: tuple[float, float], profile: ProfileBound,
                 opts: CalibrationOptions, kept: tuple[int, ...] = ()) -> Uncertainty:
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
                       bound_rot_deg=max(float(np.hypot(2 * se_r, max(gap[0], alt_r))), profile.rot_deg),
                       bound_trans_m=max(float(np.hypot(2 * se_t, max(gap[1], alt_t))), profile.trans_m),
                       profile_rot_deg=list(profile.rot_axes_deg),
                       profile_trans_m=None if profile.trans_axes_m is None else list(profile.trans_axes_m),
                       weak_directions=weak_directions(profile, opts.max_bound_deg, opts.max_bound_m),
                       kept_from_prior=[AXIS_NAMES[a] for a in kept])


def _evidence(cands: list[Candidate], chosen: Candidate, vs_prior: dict, counts: np.ndarray, views: list[View],
              prior: np.ndarray, frames: int, samples: int, fold: np.ndarray, unit: str,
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
    return Evidence(tau_px=opts.evidence_tau_px, unit=unit, folds=int(fold.max()) + 1, frames=frames,
                    views=int(np.sum(counts > 0)), samples=samples, alpha=opts.evidence_alpha,
                    min_gain=opts.evidence_min_gain, prior_cost=mean_cost(base.costs),
                    result_cost=mean_cost(chosen.costs),
                    p_value=None if chosen is base else vs_prior[chosen.name].p_value, candidates=scores,
                    cameras=per_cam)


def _camera_calls(rig: Rig, frames: list[EdgeFrame], pose: np.ndarray, opts: CalibrationOptions,
                  timing: CameraTiming | None = None) -> dict[str, CameraCall]:
    """Each camera alone (rotation and focal scale, from ``pose``), judged on its own held-out frames; on a moving
    rig, also its delay against the other cameras' (:func:`_camera_delays`, whether the stamps are checked or
    trusted: the delay is relative; ``timing``: the
    common delay the frames were already shifted by, which the delays reported include)."""
    solved: dict[str, tuple[EdgeProblem, list[int], AlignResult, bool]] = {}
    for cid in (c.id for c in rig.cameras):  # each camera's own solution first
        mine, frame_list = _views(rig, frames, [cid], pose, alone=True)
        if not mine:
            continue
        start = se3_inverse(rig.base_T(cid)) @ pose
        problem = EdgeProblem(mine)
        r = problem.solve(start, _CAMERA)
        if r.samples < _MIN_CAMERA_SAMPLES:
            continue
        if _dist(rig.base_T(cid) @ r.a_T_lidar, pose)[0] > _SEARCH_GATE_DEG:
            r2 = problem.solve(start, _CAMERA_SEARCH)
            r = r2 if r2.cost < r.cost else r
        d_rot, d_trans = _dist(rig.base_T(cid) @ r.a_T_lidar, pose)
        far = d_rot > opts.suspect_rot_deg or d_trans > opts.suspect_trans_m or \
            abs(r.focal_scale - 1.0) > opts.suspect_focal_frac
        solved[cid] = (problem, frame_list, r, far)
    # the cameras that agree with the result set the delay the others are judged against (a turned camera's views
    # prefer some delay too). Trusted stamps are checked too: the check is relative (one camera against the others),
    # so it contradicts no common delay, and a synchronised rig whose one camera lost its clock or trigger is the
    # case it is for
    moving = _registered_velocity(frames)
    delays = _camera_delays(rig, moving, pose, opts,
                            {c: (problem, frame_list) for c, (problem, frame_list, *_) in solved.items()},
                            [c for c, (*_, far) in solved.items() if not far]) \
        if any(ef.velocity is not None for ef in moving) else None
    trusted = not stamps_checked(opts.camera_stamps, rig)
    base = timing.delay_s if timing is not None else 0.0
    out: dict[str, CameraCall] = {}
    for cid, (problem, frame_list, r, far) in solved.items():
        rig_T_cam = rig.base_T(cid)
        start = se3_inverse(rig_T_cam) @ pose
        own = rig_T_cam @ r.a_T_lidar
        d_rot, d_trans = _dist(own, pose)
        frame_of = np.asarray(frame_list)
        _, counts = problem.view_costs(start, start, opts.evidence_tau_px)
        n_frames = len({f for f, n in zip(frame_of, counts, strict=True) if n > 0})
        fold = folds_of(frame_of, max(1, min(opts.evidence_folds, n_frames)))
        timed, late = None, None
        # (a camera with fewer frames than the decision needs has no delay to report: its profile is noise)
        if delays is not None and cid in delays.profiles and n_frames >= opts.evidence_min_frames:
            profile = delays.profiles[cid]
            if cid in delays.at_others:
                late = _late_camera(problem, profile, delays.at_others[cid], r, start, fold, opts)
            lo, hi = min(profile.plausible), max(profile.plausible)
            timed = CameraDelay(delay_s=base + refine_delay(profile), plausible_s=[base + lo, base + hi],
                                others_s=None if delays.others is None else base + delays.others,
                                off=late is not None)
        if late is not None:
            assert timed is not None and timed.others_s is not None
            lo, hi = timed.plausible_s
            shift = abs(timed.delay_s - timed.others_s) * float(np.median(profile.speeds_mps))
            span = f"{_ms(lo)} to {_ms(hi)} ms" if hi > lo else f"{_ms(lo)} ms"
            out[cid] = CameraCall(own, r.focal_scale, "suspect",
                                  f"this camera's images line up with the result as captured {_ms(timed.delay_s)} ms "
                                  f"from their stamps (plausible: {span}), the other cameras' at "
                                  f"{_ms(timed.others_s)} ms: at its own delay its held-out edge cost is "
                                  f"{100 * late.gain:.1f} % lower than at theirs (p = {late.p_value:.3f} over "
                                  f"{late.frames} frames), and the delay explains its edges better than turning or "
                                  "rescaling it does: check this camera's stamps (its driver's latency, its trigger, "
                                  "its rolling_shutter.stamp_at) before its extrinsic (at a steady speed a shift of "
                                  f"this camera by {shift:.2f} m along the drive would look the same)"
                                  + ("; the stamps were declared exact (camera_stamps trusted, or stamp_source "
                                     "\"exposure\"), and this camera's do not agree with the others'"
                                     if trusted else ""), timed)
            continue
        if not far:
            out[cid] = CameraCall(own, r.focal_scale, "ok", "", timed)
            continue
        timed = None  # (its delay against a result it disagrees with means nothing)
        what = (f"its focal length scaled by {r.focal_scale:.3f}" if abs(r.focal_scale - 1.0) > opts.suspect_focal_frac
                else f"the LiDAR {d_rot:.2f}° / {d_trans:.3f} m away from the result")
        if n_frames < opts.evidence_min_frames:
            out[cid] = CameraCall(own, r.focal_scale, "inconclusive",
                                  f"alone, this camera's edges prefer {what}, but {n_frames} frames are too few to "
                                  "tell whether it is wrong")
            continue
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


@dataclass
class _CameraDelays:
    """Each camera's delay profile against the fused pose (:func:`_camera_delays`)."""

    profiles: dict[str, DelayProfile]  # camera id -> its profile (delays relative to the frames as they are)
    others: float | None  # the median of the cameras' refined delays (s); None with fewer than 3 cameras
    at_others: dict[str, np.ndarray]  # camera id -> (V,) its views' costs at that median delay


def _camera_delays(rig: Rig, frames: list[EdgeFrame], pose: np.ndarray, opts: CalibrationOptions,
                   solved: dict[str, tuple[EdgeProblem, list[int]]], agree: Sequence[str] = ()) -> _CameraDelays:
    """Each camera's delay profile with the fused ``pose`` held fixed (the cameras together set it), on its own views
    (every sample, as its own solve sees them), and its costs at the median of the cameras' delays: of those in
    ``agree`` (whose own solutions agree with the pose) when at least two of them are profiled, else of all. No
    median with fewer than 3 cameras profiled. ``solved``: the cameras with an own solution, each with its problem
    at zero delay and its views' frames; those with fewer than two moving frames, or whose profile cannot be built,
    are left out.

    A camera taken as captured ``δ`` after its stamp sees the scene from ``v·δ`` farther along the drive. With the
    other cameras fixing the pose, only its own delay moves its views, so a delay that differs from the others' is
    told apart from a translation of the LiDAR even at a steady speed (not from a shift of this camera alone along
    the drive then; :func:`_late_camera` weighs it against turning the camera)."""
    profiles: dict[str, DelayProfile] = {}
    problems: dict[str, Callable[[float], EdgeProblem | None]] = {}
    for cid, (zero, frame_of) in solved.items():
        moving = [ef.velocity for ef in frames if cid in ef.maps and ef.velocity is not None and ef.velocity[1] != 0]
        if len(moving) < 2:
            continue
        speeds = [float(np.linalg.norm(v[0][:3, 3])) / abs(v[1] * 1e-9) for v in moving]
        start = se3_inverse(rig.base_T(cid)) @ pose
        problem_at = _problems_at(rig, frames, [cid], pose, {0.0: zero}, alone=True, kinds=None)
        profile = delay_profile(problem_at, start, start[None], np.asarray(frame_of), opts.evidence_tau_px,
                                opts.camera_alpha, speeds, grid=_CAMERA_DELAY_GRID_S, fit=None)
        if profile is not None:  # again with the midpoints beside the best delay (scoring a delay is cheap)
            k = profile.delays.index(profile.best)
            finer = {round((profile.best + profile.delays[j]) / 2, 4) for j in (k - 1, k + 1)
                     if 0 <= j < len(profile.delays)}
            profile = delay_profile(problem_at, start, start[None], np.asarray(frame_of), opts.evidence_tau_px,
                                    opts.camera_alpha, speeds, grid=sorted({*profile.delays, *finer}),
                                    fit=None) or profile
        if profile is not None:
            profiles[cid], problems[cid] = profile, problem_at
    if len(profiles) < MIN_TIMED_CAMERAS:
        return _CameraDelays(profiles, None, {})
    judges = [c for c in agree if c in profiles]
    others = float(np.median([refine_delay(profiles[c]) for c in (judges if len(judges) >= 2 else profiles)]))
    at_others = {}
    for cid in profiles:
        problem = problems[cid](others)
        if problem is not None:
            start = se3_inverse(rig.base_T(cid)) @ pose
            at_others[cid] = problem.view_costs(start, start[None], opts.evidence_tau_px)[0]
    return _CameraDelays(profiles, others, at_others)


def _late_camera(problem: EdgeProblem, profile: DelayProfile, at_others: np.ndarray, own: AlignResult,
                 start: np.ndarray, fold: np.ndarray, opts: CalibrationOptions) -> Comparison | None:
    """Whether a camera's stamps are off against the other cameras': on held-out frames, its views at the delay
    fitted without them (:func:`calibbev.engine.timing.held_out_delay_costs`) must be significantly better than at
    the others' delay (``at_others`` (V,), its costs there), and better than its own solution (rotation and focal
    scale, ``own``, refitted without them) at its stamps: one delay explains it better than turning or rescaling
    the camera does. The comparison with the others' delay, or None."""
    counts, frame_of = profile.counts, profile.frame_of
    if len(at_others) != len(counts):
        return None
    timed = held_out_delay_costs(profile, fold)
    c = compare(at_others, timed, counts, frame_of)
    if not c.better(opts.camera_alpha, opts.evidence_min_gain):
        return None
    turned = _score_camera(problem, own.a_T_lidar, start, fold, opts).costs
    return c if float(np.sum(timed * counts)) < float(np.sum(turned * counts)) else None


def _score_camera(problem: EdgeProblem, own: np.ndarray, reference: np.ndarray, fold: np.ndarray,
                  opts: CalibrationOptions) -> Candidate:
    """A camera's own solution (rotation and focal scale) scored on its held-out frames, with the focal scale each
    refit found applied to the held-out views."""
    return score_fitted(problem, "own", own, reference, opts.evidence_tau_px, fold, HOLDOUT_FIT_CAMERA)
