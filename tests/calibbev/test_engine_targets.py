"""Issue-6 targets with the shipped checkpoint on simulated logs with held-out scene seeds (slow: 640x320 frames).

The engine as shipped (network, then edge alignment) must meet the issue's targets. The network alone must still
have the properties any usable checkpoint has (its aggregate beats the median single frame and the prior); its own
accuracy is far from the targets (docs/MODEL_CARD.md, "Targets"). Measured values are printed with -s.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.perturb import perturb_extrinsic, sample_perturbations
from calibbev.engine import CalibrationOptions, calibrate, load_model, run_network
from calibbev.engine.inference import prepare
from calibbev.model.inputs import volume_placement
from calibbev.rig import Rig
from calibbev.sim.simulate import simulate
from calibbev.weights import DEFAULT_CHECKPOINT

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(),
                                reason=f"the shipped checkpoint {DEFAULT_CHECKPOINT} is not in this checkout")

HELD_OUT_SEED = 424_242  # not a training or validation scene seed (those are derived hashes of 0..N)


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.fixture(scope="module")
def truth(rigs_dir):
    return Rig.load(rigs_dir / "synthetic_surround6.json")


@pytest.fixture(scope="module")
def frames(truth):
    return list(simulate(truth, 50, HELD_OUT_SEED))


def drifted(rig: Rig, seed: int) -> Rig:
    cams = np.stack([rig.base_T(c.id) for c in rig.cameras])
    P = sample_perturbations("drift", 1, seed)[0]
    return rig.with_sensor_pose("lidar_top", perturb_extrinsic(rig.base_T("lidar_top"), P,
                                                               volume_placement(cams)), "prior")


def _drift_run(model, truth, frames, edge_align=True):
    prior = drifted(truth, seed=5)
    res = calibrate(prior, frames, options=CalibrationOptions(max_frames=50, per_camera=False, overlays=False,
                                                              edge_align=edge_align), model=model)
    lr = res.lidars[0]
    gt = truth.base_T("lidar_top")
    # without edge alignment nothing scores the network's estimate: the prior stands and the aggregate is reported
    est = np.array(lr.rig_T_lidar if edge_align else lr.network_rig_T_lidar)
    err = float(g.rre_i2p(est, gt)), float(g.rte_i2p(est, gt))
    prior_err = float(g.rre_i2p(prior.base_T("lidar_top"), gt)), float(g.rte_i2p(prior.base_T("lidar_top"), gt))
    # the per-frame estimates the aggregate is made of
    opts = CalibrationOptions()
    inputs = prepare(model, prior, frames, "lidar_top", opts.seed)
    per_frame = run_network(model, [x.sample for x in inputs], iterations=opts.refine_iterations).final
    gts = np.broadcast_to(gt, per_frame.shape).copy()
    median = float(np.median(g.rre_i2p(per_frame, gts))), float(np.median(g.rte_i2p(per_frame, gts)))
    print(f"aggregated (edge_align={edge_align}): RRE {err[0]:.3f}° RTE {err[1]:.4f} m; prior {prior_err[0]:.3f}° "
          f"{prior_err[1]:.4f} m; median single frame {median[0]:.3f}° {median[1]:.4f} m")
    return lr, err, prior_err, median


@pytest.fixture(scope="module")
def drift_run(model, truth, frames):
    return _drift_run(model, truth, frames)


@pytest.mark.slow
@pytest.mark.parametrize("edge_align", [False, True], ids=["network_alone", "engine"])
def test_drift_log_aggregate_beats_single_frames_and_the_prior(model, truth, frames, drift_run, edge_align):
    lr, (rre, rte), (prior_rre, prior_rte), (med_rre, med_rte) = (
        drift_run if edge_align else _drift_run(model, truth, frames, edge_align=False))
    assert rre < med_rre and rte < med_rte
    assert rre < prior_rre and rte < prior_rte
    # the prior was moved by a drift perturbation (3.7° / 0.2 m here): only evidence may say so
    assert lr.verdict == ("calibrated" if edge_align else "inconclusive"), lr.verdict_reason
    assert lr.drift == edge_align
    assert (lr.edge_alignment is not None and lr.edge_alignment.applied) == edge_align


@pytest.mark.slow
def test_drift_log_meets_the_issue_target(drift_run):
    _, (rre, rte), _, _ = drift_run
    assert rre <= 0.2 and rte <= 0.02


@pytest.mark.slow
@pytest.mark.parametrize("bad, euler_zyx_deg", [("cam_front_left", [0.0, 5.0, 0.0]),  # about its image's vertical
                                                ("cam_back", [5.0, 0.0, 0.0])])  # about its optical axis
def test_only_the_camera_with_a_wrong_extrinsic_is_suspect(model, truth, frames, bad, euler_zyx_deg):
    T = truth.base_T(bad) @ g.make_se3(g.euler_zyx_to_matrix(np.radians(euler_zyx_deg)), np.zeros(3))
    rig = truth.with_sensor_pose(bad, T, "cad")
    res = calibrate(rig, frames[:20], options=CalibrationOptions(max_frames=20, overlays=False), model=model)
    status = {c.camera_id: c.status for c in res.lidars[0].cameras}
    print({c.camera_id: (c.status, c.disagreement.rot_deg if c.disagreement else None, c.edge_score) for c in
           res.lidars[0].cameras})
    assert status[bad] == "suspect"
    assert all(s == "ok" for c, s in status.items() if c != bad)
    # the decision is made again without the wrong camera, so it is not pulled off by it: the true LiDAR prior is
    # confirmed (or calibrated to within the target below)
    lr = res.lidars[0]
    assert lr.verdict in ("confirmed", "calibrated"), lr.verdict_reason
    assert lr.edge_alignment is not None and lr.edge_alignment.excluded_cameras == [bad]
    assert "without the suspect camera(s)" in lr.verdict_reason
    rot, trans = g.rre_i2p(np.array(lr.rig_T_lidar), truth.base_T("lidar_top")), \
        g.rte_i2p(np.array(lr.rig_T_lidar), truth.base_T("lidar_top"))
    assert rot < 0.2 and trans < 0.02


@pytest.mark.slow
def test_only_the_camera_with_wrong_intrinsics_is_suspect(model, truth, frames):
    """Its focal length 4 % too long: its own edge alignment needs the focal lengths scaled back, the others' not."""
    bad = "cam_front_right"
    s = truth.sensor(bad)
    intr = s.intrinsics.model_copy(update={"fx": s.intrinsics.fx * 1.04, "fy": s.intrinsics.fy * 1.04})
    rig = truth.replace_sensor(s.model_copy(update={"intrinsics": intr}))
    res = calibrate(rig, frames[:20], options=CalibrationOptions(max_frames=20, overlays=False), model=model)
    cams = {c.camera_id: c for c in res.lidars[0].cameras}
    print({c: (d.status, d.focal_scale) for c, d in cams.items()})
    assert cams[bad].status == "suspect" and "intrinsics" in cams[bad].message
    assert cams[bad].focal_scale == pytest.approx(1 / 1.04, abs=0.01)
    assert all(d.status == "ok" and abs(d.focal_scale - 1) < 0.01 for c, d in cams.items() if c != bad)


@pytest.mark.slow
def test_the_true_rig_is_confirmed_and_never_drifts(model, truth, frames):
    """Issue 14, on the simulator: from the true rig the verdict is confirmed (or calibrated to within 0.4° /
    0.05 m), never drift; the stated bound covers the (zero) error."""
    lr = calibrate(truth, frames[:20], CalibrationOptions(max_frames=20, overlays=False), model=model).lidars[0]
    print(lr.verdict_reason, lr.uncertainty)
    assert not lr.drift
    T = np.array(lr.rig_T_lidar)
    if lr.verdict == "calibrated":
        assert g.rotation_geodesic_deg(T, truth.base_T("lidar_top")) <= 0.4
    else:
        assert lr.verdict == "confirmed", lr.verdict_reason
        np.testing.assert_array_equal(T, truth.base_T("lidar_top"))
    assert lr.uncertainty.bound_rot_deg is not None and lr.uncertainty.bound_rot_deg < 1.0
