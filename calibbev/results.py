"""The calibration result: what a fleet engineer gets back (docs/RESULTS.md). Pydantic, JSON-serialisable.

Transforms follow the project's ``a_T_b`` rule: ``rig_T_lidar`` maps LiDAR points into the rig (base) frame,
``cam_T_lidar`` maps them into a camera's optical frame. Matrices are 4x4 nested lists (row-major); the same pose is
also given as a translation and a named-key quaternion.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from calibbev.geometry import matrix_to_quat

if TYPE_CHECKING:
    from calibbev.data.frame import Frame

CameraStatus = Literal["ok", "suspect", "inconclusive", "insufficient_data"]
Verdict = Literal["calibrated", "confirmed", "inconclusive"]
Matrix4 = list[list[float]]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Vec3(_Model):
    x: float
    y: float
    z: float


class Quat(_Model):
    qw: float
    qx: float
    qy: float
    qz: float


class RotTrans(_Model):
    """A rotation angle (degrees) and a translation distance (metres)."""

    rot_deg: float
    trans_m: float


class Interval(_Model):
    """A two-sided bootstrap interval of the aggregated estimate's deviation from itself (rot deg, trans m)."""

    level: float = Field(description="coverage of the interval, e.g. 0.95")
    rot_deg: float
    trans_m: float


class Uncertainty(_Model):
    rot_deg: float = Field(description="network estimate: spread of the per-frame rotations around the aggregate "
                                       "(median geodesic, deg); edge-aligned estimate: its jackknife standard error "
                                       "over groups of frames")
    trans_m: float = Field(description="the same for the translation (m)")
    bootstrap: Interval | None = Field(None, description="bootstrap interval of the network aggregate (None when the "
                                                         "result is the edge-aligned pose)")
    method: Literal["frame_spread", "jackknife", "evidence"] = "frame_spread"
    bound_rot_deg: float | None = Field(None, description="how far from the truth the result may be, as far as the "
                                                          "data can tell (deg): the jackknife spread, how much the "
                                                          "solution depends on its start, and how far the candidates "
                                                          "the held-out frames cannot tell apart lie (docs/RESULTS.md)")
    bound_trans_m: float | None = Field(None, description="the same for the translation (m)")
    profile_rot_deg: list[float | None] | None = Field(
        None, min_length=3, max_length=3,
        description="edge-aligned estimate: how far the result can turn about each of the LiDAR's own x, y, z axes "
                    "before the held-out frames say it got worse (deg; the bound holds their root sum of squares; "
                    "null for an axis kept from the prior)")
    profile_trans_m: list[float | None] | None = Field(
        None, min_length=3, max_length=3, description="the same along the LiDAR's x, y, z (m)")
    kept_from_prior: list[str] = Field(
        default_factory=list,
        description="a calibrated result that moved only the directions the data pin down: the directions it left "
                    "at the prior's values ('rotation about x', 'translation along z', ...: the LiDAR's axes); the "
                    "bound says nothing about them")
    weak_directions: list[str] = Field(
        default_factory=list,
        description="the directions the data do not pin down (an axis whose own reach exceeds the bound's limit), "
                    "widest first: 'rotation about x', 'translation along z', ... (the LiDAR's axes). A log that "
                    "leaves some unpinned needs frames that constrain them (other scenes, more cameras, turns)")


class CandidateScore(_Model):
    """One candidate pose and how it scored on held-out frames against the prior."""

    name: str = Field(description="prior, network, or an edge-alignment solution named by its start")
    rig_T_lidar: Matrix4
    from_prior: RotTrans = Field(description="its distance from the prior")
    held_out_cost: float = Field(description="sample-weighted mean robust edge cost on held-out views (0 = every "
                                             "sample on an image edge, 1 = none)")
    gain: float = Field(description="relative held-out improvement over the prior (0.05 = 5 % lower cost)")
    p_value: float = Field(description="one-sided sign-flip p-value over frames of 'better than the prior'")


class CameraEvidence(_Model):
    camera_id: str
    views: int = Field(description="frames in which this camera was scored")
    samples: int = Field(description="LiDAR edge samples in view, summed over those frames")
    prior_cost: float | None = Field(None, description="held-out cost of the prior in this camera")
    result_cost: float | None = Field(None, description="held-out cost of the result in this camera")


class Evidence(_Model):
    """What the verdict rests on (docs/RESULTS.md, "Decision by evidence")."""

    objective: Literal["edges"] = "edges"
    tau_px: float = Field(description="scale of the robust edge cost the candidates are scored with")
    unit: Literal["frame", "view"] = Field(
        "frame", description="the paired test's unit: frames, or views (one camera in one frame) when a log of "
                             "several cameras has fewer frames than the test needs")
    folds: int = Field(description="groups of units held out in turn")
    frames: int = Field(description="frames with at least one scored view")
    views: int = Field(description="(frame, camera) pairs scored")
    samples: int = Field(description="LiDAR edge samples in view at the prior, summed over the views")
    alpha: float = Field(description="p-value at or below which a candidate counts as better than the prior")
    min_gain: float = Field(description="relative improvement a candidate needs besides")
    prior_cost: float
    result_cost: float
    p_value: float | None = Field(None, description="the result's p-value against the prior (None: the prior)")
    candidates: list[CandidateScore] = Field(default_factory=list)
    cameras: list[CameraEvidence] = Field(default_factory=list)


class CameraTiming(_Model):
    """What the log says about the cameras' delay against their stamps (calibbev.engine.timing): the pose refitted
    with every camera taken as captured ``δ`` after its stamp, over a grid of delays, on a moving rig."""

    delay_s: float = Field(description="the camera delay the result was solved with: images taken as captured this "
                                       "long after their stamps (negative: before)")
    basis: Literal["stamps", "estimated", "least_move"] = Field(
        description="stamps: solved at the stamps (the log rules them in, or the delay does not matter); estimated: "
                    "the log rules out the stamps and delay_s is its estimate; least_move: the log cannot tell a "
                    "delay from a translation along the drive, and delay_s is the plausible delay at which that "
                    "translation stays at the prior's value")
    plausible_s: list[float] = Field(description="[lowest, highest] delay of the grid the log does not rule out (s)")
    best_s: float = Field(description="the delay of the lowest edge cost on the profile's grid (s)")
    speeds_mps: list[float] | None = Field(None, description="[lowest, highest] speed of the frames")
    reach: RotTrans = Field(description="how far the fitted pose moves over the plausible delays from its fit at the "
                                        "estimate (basis estimated; it is part of the result's bound) or at zero "
                                        "delay: what the timing leaves undetermined")
    drive_axis: str | None = Field(None, description="the LiDAR axis along the drive (translation along it is what a "
                                                     "delay mimics); None when the drive is oblique to every axis")


class EdgeAlignment(_Model):
    """The edge-alignment stage (docs/RESULTS.md): LiDAR edges against image edges, started from the network."""

    applied: bool = Field(description="the result's rig_T_lidar is the edge-aligned pose")
    reason: str = Field(description="why it was or was not applied")
    start: Literal["network", "prior"] = Field("network", description="the start whose solution had the lower cost")
    network_rig_T_lidar: Matrix4 = Field(description="the network's aggregate, before edge alignment")
    change_from_network: RotTrans
    frames: int
    samples: int = Field(description="LiDAR edge samples in view at the solution")
    inliers: int = Field(description="... of which within the finest scale (1.5 px) of an image edge")
    cost_start: float = Field(description="mean robust cost at the network estimate (0 = all on edges, 1 = none)")
    cost: float = Field(description="the same at the solution")
    excluded_cameras: list[str] = Field(default_factory=list, description="suspect cameras left out of the final solve")
    texture_edges: bool | None = Field(None, description="LiDAR intensity (texture) edges took part: they do only "
                                                         "where they carry alignment information (texture_gain)")
    texture_gain: float | None = Field(None, description="how much turning the depth-edge solution by 0.5° raises "
                                                         "the texture samples' mean cost (chance: 1; used from 1.05)")
    timing: CameraTiming | None = Field(None, description="the camera-delay profile of a move on a moving rig (None: "
                                                          "not profiled: no move, or no frame velocity)")


class CameraDelay(_Model):
    """One camera's delay against its stamps, as the log tells it on a moving rig (docs/RESULTS.md, "A camera whose
    stamps are off"): the result's pose, fixed by the cameras together, scored with this camera's images taken as
    captured ``δ`` after their stamps, over a grid of delays."""

    delay_s: float = Field(description="the delay at which this camera's images line up best with the result "
                                       "(s; negative: captured before the stamp), the result's own camera delay "
                                       "included")
    plausible_s: list[float] = Field(description="[lowest, highest] delay of the grid the log does not rule out for "
                                                 "this camera (s)")
    others_s: float | None = Field(None, description="the median of the cameras' delays (s), which a camera's own is "
                                                     "judged against; None with fewer than 3 cameras profiled")
    off: bool = Field(False, description="this camera's delay differs from the others' on held-out frames, and it "
                                         "explains the camera's disagreement better than moving or rescaling the "
                                         "camera does: its stamps, not its extrinsic, are wrong (status suspect)")


class CameraDiagnostics(_Model):
    camera_id: str
    cam_T_lidar: Matrix4
    status: CameraStatus
    message: str
    points_in_view: int = Field(description="mean number of LiDAR points projecting into the image per frame")
    coverage: float = Field(description="share of the image's grid cells that hold at least one projected point")
    feature_score: float | None = Field(None, description="learned pixel/point feature similarity at the projections")
    edge_score: float | None = Field(None, description="closeness to image edges at LiDAR occluding contours over "
                                                       "that at all projected points (1 = chance; aligned > 1)")
    disagreement: RotTrans | None = Field(None, description="this camera's own estimate vs the fused one")
    estimate_rig_T_lidar: Matrix4 | None = Field(None, description="the LiDAR pose estimated from this camera alone")
    focal_scale: float | None = Field(None, description="the focal-length scale this camera's own edge alignment "
                                                        "needs (1 = its intrinsics fit; None without edge alignment)")
    overlay: str | None = Field(None, description="artifact name of the before/after overlay PNG")
    timing: CameraDelay | None = Field(None, description="this camera's delay against its stamps; None when not "
                                                         "profiled (no moving frames, or fewer frames than "
                                                         "the decision needs; trusted stamps are checked "
                                                         "too, one camera against the others) or when its "
                                                         "own solution disagrees with the result (a delay against "
                                                         "a pose it disagrees with means nothing)")


class LidarResult(_Model):
    lidar_id: str
    rig_T_lidar: Matrix4
    translation: Vec3
    rotation: Quat
    uncertainty: Uncertainty
    prior_rig_T_lidar: Matrix4
    delta_from_prior: RotTrans
    drift: bool
    frames_used: int
    frames_rejected: int
    frames_out_of_range: int = Field(0, description="frames whose network estimate corrected the prior by more than "
                                                    "the checkpoint was trained for, or by more than the options' "
                                                    "network_max_correction (30° / 2 m): not used")
    cameras: list[CameraDiagnostics]
    verdict: Verdict | None = Field(None, description="calibrated: moved, and the held-out evidence says the new pose "
                                                      "is better; confirmed: the prior is returned and the data "
                                                      "support it; inconclusive: the data cannot decide, the prior "
                                                      "is returned unchanged (None only in results written before "
                                                      "schema 2)")
    verdict_reason: str = Field("", description="the verdict in words, with what was missing when inconclusive")
    evidence: Evidence | None = Field(None, description="None when there was nothing to score (no edge samples)")
    network_rig_T_lidar: Matrix4 | None = Field(None, description="the network's aggregate (a candidate)")
    edge_alignment: EdgeAlignment | None = None
    warnings: list[str] = Field(default_factory=list)


class ModelInfo(_Model):
    id: str = Field(description="checkpoint id (first 12 hex digits of its SHA-256)")
    preset: str
    version: str = Field(description="calibbev version that produced the result")
    checkpoint_sha256: str
    precision: Literal["fp32", "bf16"] = Field("fp32", description="arithmetic of the network's layers for this run "
                                                                    "(geometry is float32 either way)")


class FrameRef(_Model):
    """One frame the engine used, as its source names it (so that a tool can find it again, e.g. the review log)."""

    index: int = Field(ge=0, description="the frame's index in its source (MCAP: the n-th synchronised frame of the "
                                         "pass; a frame folder: the frame number in the file names)")
    stamp_ns: int = Field(description="the frame's stamp: its reference sweep's (ns since the epoch)")
    log_time_ns: int | None = Field(None, description="the MCAP log time of that sweep (None for other sources)")

    @classmethod
    def of(cls, frame: Frame) -> FrameRef:
        """The reference of a frame (its ``meta["log_time_ns"]`` when its reader set one)."""
        lt = (frame.meta or {}).get("log_time_ns")
        return cls(index=int(frame.index), stamp_ns=int(frame.timestamp_ns),
                   log_time_ns=None if lt is None else int(lt))


class CalibrationResult(_Model):
    schema_version: Literal[1, 2] = 2
    rig_name: str
    lidars: list[LidarResult]
    model: ModelInfo
    timings_s: dict[str, float] = Field(default_factory=dict)
    frames_total: int = 0
    frames: list[FrameRef] = Field(default_factory=list, description="the frames the engine selected and used, in "
                                                                     "source order (empty in results written before "
                                                                     "the frames were listed)")
    warnings: list[str] = Field(default_factory=list)
    artifacts: list[str] = Field(default_factory=list, description="names of the files written next to the result")

    def lidar(self, lidar_id: str) -> LidarResult:
        for r in self.lidars:
            if r.lidar_id == lidar_id:
                return r
        raise KeyError(lidar_id)


def pose_fields(T: np.ndarray) -> tuple[Matrix4, Vec3, Quat]:
    """4x4 -> (nested list, translation, named quaternion)."""
    T = np.asarray(T, dtype=np.float64)
    w, x, y, z = (float(v) for v in matrix_to_quat(T[:3, :3]))
    t = T[:3, 3]
    return T.tolist(), Vec3(x=float(t[0]), y=float(t[1]), z=float(t[2])), Quat(qw=w, qx=x, qy=y, qz=z)


def result_json_schema() -> dict:
    """The JSON Schema of :class:`CalibrationResult` (committed as ``docs/schemas/calibration-result.schema.json``;
    ``python -m calibbev.results`` rewrites it, and a test fails when it is stale)."""
    schema = CalibrationResult.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "https://calibbev.dev/schemas/calibration-result.schema.json"
    return schema


if __name__ == "__main__":  # pragma: no cover - a maintenance command
    import json
    import sys
    from pathlib import Path

    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "docs" / "schemas" / \
        "calibration-result.schema.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result_json_schema(), indent=2) + "\n")
    print(out)
