"""Issue-6 targets with the shipped checkpoint on simulated logs with held-out scene seeds (slow: 640x320 frames).

The numbers these tests assert are the targets of docs/MODEL_CARD.md; the measured values are printed with -s.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.perturb import perturb_extrinsic, sample_perturbations
from calibbev.engine import CalibrationOptions, _estimate, _prepare, calibrate, load_model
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


@pytest.mark.slow
def test_drift_log_is_recovered_better_than_single_frames(model, truth, frames):
    prior = drifted(truth, seed=5)
    res = calibrate(prior, frames, options=CalibrationOptions(max_frames=50, per_camera=False, overlays=False),
                    model=model)
    lr = res.lidars[0]
    gt = truth.base_T("lidar_top")
    est = np.array(lr.rig_T_lidar)
    rre, rte = float(g.rre_i2p(est, gt)), float(g.rte_i2p(est, gt))
    print(f"aggregated: RRE {rre:.3f}° RTE {rte:.4f} m (prior: {float(g.rre_i2p(prior.base_T('lidar_top'), gt)):.3f}°)")
    # the per-frame estimates the aggregate is made of
    opts = CalibrationOptions()
    inputs = _prepare(model, prior, frames, "lidar_top", opts.seed)
    per_frame, _ = _estimate(model, [x.sample for x in inputs], opts, None, None, "inference")
    med_rre = float(np.median(g.rre_i2p(per_frame, np.broadcast_to(gt, per_frame.shape).copy())))
    med_rte = float(np.median(g.rte_i2p(per_frame, np.broadcast_to(gt, per_frame.shape).copy())))
    print(f"median single frame: RRE {med_rre:.3f}° RTE {med_rte:.4f} m")
    assert rre <= 0.2 and rte <= 0.02
    assert rre < med_rre and rte < med_rte
    assert lr.drift  # the prior was moved by a drift perturbation


@pytest.mark.slow
def test_only_the_camera_with_a_wrong_extrinsic_is_suspect(model, truth, frames):
    bad = "cam_front_left"
    T = truth.base_T(bad) @ g.make_se3(g.euler_zyx_to_matrix(np.radians([0.0, 5.0, 0.0])), np.zeros(3))
    rig = truth.with_sensor_pose(bad, T, "cad")
    res = calibrate(rig, frames[:20], options=CalibrationOptions(max_frames=20, overlays=False), model=model)
    status = {c.camera_id: c.status for c in res.lidars[0].cameras}
    print({c.camera_id: (c.status, c.disagreement.rot_deg if c.disagreement else None) for c in
           res.lidars[0].cameras})
    assert status[bad] == "suspect"
    assert all(s == "ok" for c, s in status.items() if c != bad)
