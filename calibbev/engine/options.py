"""What a calibration is asked to compute (:class:`CalibrationOptions`) and how the network runs
(:class:`InferenceSettings`).

The two are separate on purpose. ``CalibrationOptions`` is the job: which LiDARs, how many frames, which stages and
thresholds; the service stores it with the job (``service.schemas.jobs`` derives its request fields from it) and the
result is a function of it. ``InferenceSettings`` is the machine: device, arithmetic and batch size; it belongs to the
loaded model (:func:`calibbev.engine.load_model`), so a GPU worker and a CPU worker run the same job options.

The time window is neither: it is part of the frame source (:mod:`calibbev.engine.sources`), applied once, in log time.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field, field_validator

from calibbev.config_model import ConfigModel

Precision = Literal["auto", "fp32", "bf16"]


class CalibrationOptions(ConfigModel):
    """Every option of :func:`calibbev.engine.calibrate`, with its default (the service and the CLI use these)."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    lidar_ids: list[str] | None = Field(None, min_length=1, max_length=16,
                                        description="LiDARs to calibrate (default: every LiDAR of the rig)")
    max_frames: int = Field(50, ge=1, le=100_000, description="frames to use at most, spread evenly over the log")
    refine: bool = Field(True, description="run the fine (explicit) stage after the coarse one")
    # explicit steps; 1 = the two-stage network (docs/RESULTS.md has the measurement behind the default)
    refine_iterations: int = Field(1, ge=1, le=10)
    # frames each LiDAR's stages work on, spread over the selected frames (at least edge_frames and
    # per_camera_frames; None: all): the decision scores edge_frames frames, and the network's estimate over more
    # frames is only a candidate, so running it on every selected frame of a long HD log buys time, not accuracy
    work_frames: int | None = Field(16, ge=1)
    # cameras wider than this are decoded and processed at a power-of-two reduction (1/2, 1/4, 1/8) with exactly
    # scaled intrinsics (calibbev.data.image_scale); pixel quantities (evidence_tau_px, overlays) are at that size
    max_image_width: int | None = Field(1280, ge=64)
    # the rig's motion between a sweep and each camera's capture (calibbev/engine/motion.py): 'auto' = the log's
    # odometry, else registering each edge frame's sweep to the previous one; 'odometry' = only from odometry;
    # 'off' = cameras taken as captured at the sweep
    ego_motion: Literal["auto", "odometry", "off"] = "auto"
    # a sweep with per-point times (a rolling sweep) is moved to its stamp before its edges are used, with the rig's
    # motion over the sweep (from the same source as ego_motion; calibbev/engine/motion.py, deskew); off: its points
    # are used as measured
    deskew: bool = True
    # where the network sees the sweep's points: 'measured' = as the LiDAR gave them; 'at_cameras' = each at the
    # capture instant of the camera that sees it, through the ego-motion above (a rolling sweep moved to its stamp
    # first; calibbev/engine/motion.py, sweep_at_cameras). The shipped network was trained on cameras that fire at
    # the sweep's instant and is still better on the points as measured, on the simulator's azimuth-triggered logs,
    # rolling or not (docs/RESULTS.md, "The network's input points")
    network_points: Literal["measured", "at_cameras"] = "measured"
    min_points_in_view: int = Field(300, ge=0)  # a frame needs this many sweep points inside the cameras (prior)
    per_camera: bool = True  # estimate each camera alone (diagnostics)
    # a frame's network estimate whose correction of the prior lies beyond the checkpoint's training half-ranges
    # (its protocol, calibbev.data.perturb) by more than this fraction is not used (never a flip the network was not
    # trained to make); None: every estimate is used
    network_range_margin: float | None = Field(0.25, ge=0)
    # ... and whatever the checkpoint was trained on, an estimate that corrects the prior by more than this rotation
    # (geodesic, degrees) or translation (metres) is not used either: a fleet rig's specification is not 30° or 2 m
    # off, and a checkpoint trained for full turns (planar360, in the shipped 'mix') would otherwise offer a flip on
    # every real log it does not understand (docs/MODEL_CARD.md, "Real data"); None: no such cap
    network_max_correction_deg: float | None = Field(30.0, gt=0)
    network_max_correction_m: float | None = Field(2.0, gt=0)
    per_camera_frames: int = Field(8, ge=1)  # frames used for the per-camera estimates and image scores
    # Edge alignment (calibbev.edge_align) and the decision by evidence (calibbev.engine.edges, docs/RESULTS.md)
    edge_align: bool = True  # off: nothing scores the candidates, the prior is returned (inconclusive)
    edge_frames: int = Field(10, ge=1)  # frames spread over the selection that the edge alignment and evidence use
    # ... or more, up to edge_frames_max, until they hold about edge_samples depth-edge samples in view at the prior
    # (one narrow camera sees a tenth of what a surround rig sees: more frames pin the pose down as well)
    edge_samples: int = Field(6000, ge=0)
    edge_frames_max: int = Field(40, ge=1)
    edge_min_samples: int = Field(500, ge=0)  # fewer LiDAR edge samples in view: inconclusive
    edge_agree_deg: float = Field(0.25, ge=0)  # edge solutions closer than this are one candidate
    edge_agree_m: float = Field(0.03, ge=0)
    evidence_tau_px: float = Field(3.0, gt=0)  # scale of the robust edge cost the candidates are scored with
    evidence_folds: int = Field(5, ge=2, le=20)  # groups of frames held out in turn
    evidence_min_frames: int = Field(7, ge=2)  # fewer scored frames: inconclusive (2^-n is the smallest p-value)
    evidence_alpha: float = Field(0.01, gt=0, lt=1)  # a candidate beats the prior at or below this p-value ...
    evidence_min_gain: float = Field(0.02, ge=0)  # ... and with at least this relative held-out cost improvement
    max_bound_deg: float = Field(1.0, gt=0)  # a better candidate moves the rig only if the data pin it down to this
    max_bound_m: float = Field(0.10, gt=0)  # ... and this (its profile bound; docs/RESULTS.md)
    # when the best candidate is not pinned down in some directions, try moving only the others (those keep the
    # prior's values; the result's uncertainty lists them in kept_from_prior); off: such a log stays inconclusive
    partial_update: bool = True
    # the cameras' stamps on a moving rig (calibbev.engine.timing, docs/RESULTS.md "Camera stamps that are late"):
    # "checked": a move is profiled over camera delays, a delay the log rules the stamps out for is estimated, and a
    # translation along the drive the log cannot tell from a delay keeps the prior's value; "trusted": the stamps are
    # taken as the capture instants (cameras hardware-triggered or stamped by a synchronised clock at exposure), no
    # profile, no timing check, the whole move made; "auto": what the rig says (every camera's stamp_source
    # "exposure": trusted). Either way each camera's delay is checked against the other cameras' (relative: a camera
    # whose stamps disagree is a suspect, left out; docs/RESULTS.md "A camera whose stamps are off"). Frames whose
    # cameras all fire at the sweep get the common profile only with "checked" said explicitly, or once a camera's
    # stamps are found off ("Images stamped at the sweep")
    camera_stamps: Literal["auto", "checked", "trusted"] = Field(
        "auto", description="checked: on a moving rig, the camera stamps are tested against the log, and a "
                            "translation along the drive that a camera delay explains as well keeps the prior's "
                            "value; trusted: the cameras are hardware-triggered or stamped at exposure by a "
                            "synchronised clock, and the whole move is made; auto: trusted when every camera of the "
                            "rig declares stamp_source \"exposure\", else checked. Either way, on a moving rig each "
                            "camera's delay is checked against the other cameras', and one whose stamps disagree is "
                            "a suspect, left out")
    late_cameras: Literal["corrected", "left_out"] = Field(
        "corrected", description="a camera whose stamps alone disagree with the other cameras' (a suspect for its "
                                 "stamps, docs/RESULTS.md): corrected: the decision keeps its views, with its images "
                                 "taken as captured at its own delay from the others'; left_out: it is left out of "
                                 "the decision like a suspect for its extrinsic. Either way it is reported suspect, "
                                 "with its delay")
    same_pose_deg: float = Field(0.05, ge=0)  # a candidate this close to the prior is the prior
    same_pose_m: float = Field(0.005, ge=0)
    camera_alpha: float = Field(0.05, gt=0, lt=1)  # a camera is suspect at or below this p-value (and far)
    suspect_rot_deg: float = Field(1.5, gt=0)  # a camera whose own estimate is farther from the fused one: suspect
    suspect_trans_m: float = Field(0.25, gt=0)
    suspect_focal_frac: float = Field(0.02, gt=0)  # ... or whose own edge alignment scales its focal length more
    min_camera_points: int = Field(50, ge=0)  # fewer points in view than this: insufficient_data
    drift_rot_deg: float = Field(0.5, ge=0)  # change against the prior that counts as drift
    drift_trans_m: float = Field(0.05, ge=0)
    bootstrap: int = Field(200, ge=0, le=10_000)  # bootstrap resamples for the uncertainty interval (0 = none)
    overlays: bool = True  # write before/after overlay PNGs (when the caller gives an artifacts folder)
    seed: int = Field(0, ge=0)  # point sampling and bootstrap

    @field_validator("lidar_ids")
    @classmethod
    def _unique(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and len(set(v)) != len(v):
            raise ValueError(f"LiDAR ids repeat: {v}")
        return v


class InferenceSettings(ConfigModel):
    """How the network runs: a property of the loaded model, not of a job."""

    model_config = ConfigDict(**ConfigModel.model_config, frozen=True)

    device: str = Field("cpu", min_length=1)  # torch device: cpu, cuda, cuda:1, ...
    # "auto": bf16 autocast where the device has native bf16 units (calibbev.model.optimize.fast_bf16), else fp32
    precision: Precision = "auto"
    batch_size: int = Field(4, ge=1, le=256)  # frames per network pass
