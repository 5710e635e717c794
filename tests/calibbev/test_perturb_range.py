"""The trained range of a checkpoint (calibbev.data.perturb.trained_range / range_excess) and the engine's check of
each frame's network estimate against it (calibbev.engine.aggregation.in_trained_range)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.perturb import (
    PROTOCOLS,
    Protocol,
    correction_in_rig,
    get_protocol,
    perturb_extrinsic,
    range_excess,
    sample_perturbations,
    trained_range,
)
from calibbev.engine import CalibrationOptions
from calibbev.engine.aggregation import in_trained_range


@pytest.mark.parametrize("name", list(PROTOCOLS))
def test_every_draw_of_a_protocol_lies_inside_its_own_range(name):
    P = sample_perturbations(name, 300, seed=1)
    assert max(range_excess(get_protocol(name), p, margin=0.0) for p in P) <= 1.0 + 1e-9


def test_a_wider_protocol_lies_mostly_outside_a_narrow_one_and_the_excess_is_the_largest_ratio():
    drift = get_protocol("drift")
    P = sample_perturbations("sixdof", 300, seed=2)
    assert np.mean([range_excess(drift, p, margin=0.0) > 1.0 for p in P]) > 0.95
    # one axis at twice its half-range (θ = 6° against drift's 3°), the rest at zero: excess 2
    p = np.eye(4)
    p[:3, :3] = np.asarray(g.euler_zyx_to_matrix(np.radians([6.0, 0.0, 0.0])))
    assert range_excess(drift, p, margin=0.0) == pytest.approx(2.0)
    p = np.eye(4)
    p[1, 3] = 0.5  # 0.5 m on y against 0.2 m, widened by a quarter: 0.5 / 0.25
    assert range_excess(drift, p, margin=0.25) == pytest.approx(2.0)


def test_a_turn_beyond_90_degrees_about_the_vertical_is_inside_planar360_whichever_euler_form():
    p = np.eye(4)
    p[:3, :3] = np.asarray(g.euler_zyx_to_matrix(np.radians([0.0, 170.0, 0.0])))  # φ = 170°: its (θ, ψ) twin is 180°
    assert range_excess(get_protocol("planar360"), p, margin=0.0) <= 1.0
    assert range_excess(get_protocol("sixdof"), p, margin=0.0) > 1.0
    mix = trained_range("mix")
    assert mix.rot_max_deg == (20.0, 180.0, 20.0) and mix.trans_max_m == (10.0, 1.5, 10.0)


def test_the_engine_keeps_a_frame_only_when_its_correction_was_in_the_trained_range():
    """Frames whose prior was made by a known perturbation P and whose estimate is the exact correction: in range
    exactly when P is (computed from P directly, not through the estimate)."""
    rng = np.random.default_rng(3)
    v_T_r = g.vol_T_rig((0.3, -0.2, 1.5))
    truth = g.make_se3(np.asarray(g.euler_zyx_to_matrix(np.radians([1.0, 2.0, -3.0]))), np.array([0.5, 0.1, 1.8]))
    P = np.concatenate([sample_perturbations("drift", 20, seed=rng), sample_perturbations("sixdof", 20, seed=rng)])
    inputs, est = [], []
    for p in P:
        init = perturb_extrinsic(truth, p, v_T_r)
        inputs.append(SimpleNamespace(sample=SimpleNamespace(vol_T_rig=v_T_r, rig_T_lidar_init=init)))
        est.append(correction_in_rig(p, v_T_r) @ init)
    np.testing.assert_allclose(est[0], truth, atol=1e-9)
    drift = Protocol("drift", (3.0, 3.0, 3.0), (0.2, 0.2, 0.2))
    lm = SimpleNamespace(trained=drift)
    opts = CalibrationOptions(network_range_margin=1.0, network_max_correction_deg=None, network_max_correction_m=None)
    got = in_trained_range(lm, inputs, np.stack(est), opts)  # type: ignore[arg-type]
    want = np.array([range_excess(drift, p, margin=1.0) <= 1.0 for p in P])
    assert got.tolist() == want.tolist() and 0 < want.sum() < len(P)
    assert in_trained_range(lm, inputs, np.stack(est), opts.replace(network_range_margin=None)).all()  # type: ignore
    assert in_trained_range(SimpleNamespace(trained=None), inputs, np.stack(est), opts).all()  # type: ignore


def test_a_correction_beyond_the_cap_is_not_used_whatever_the_checkpoint_was_trained_for():
    """A checkpoint trained for full turns (the trained range allows a flip) and estimates that correct the prior by a
    known rotation or translation: the cap alone decides, by the geodesic angle and the translation distance."""
    init = g.make_se3(np.asarray(g.euler_zyx_to_matrix(np.radians([0.0, 0.0, 0.0]))), np.array([0.0, 0.0, 1.8]))
    v_T_r = g.vol_T_rig((0.0, 0.0, 1.5))
    inputs, est, want = [], [], []
    for yaw, dx in ((10.0, 0.0), (29.0, 1.9), (31.0, 0.0), (170.0, 0.0), (0.0, 2.1), (5.0, -2.5)):
        R = np.asarray(g.axis_angle_to_matrix(np.radians([0.0, 0.0, yaw])))  # about the rig's vertical
        est.append(g.make_se3(R, init[:3, 3] + [dx, 0.0, 0.0]))
        inputs.append(SimpleNamespace(sample=SimpleNamespace(vol_T_rig=v_T_r, rig_T_lidar_init=init)))
        want.append(yaw <= 30.0 and abs(dx) <= 2.0)
    lm = SimpleNamespace(trained=Protocol("full turns", (20.0, 180.0, 20.0), (10.0, 10.0, 10.0)))
    got = in_trained_range(lm, inputs, np.stack(est), CalibrationOptions())  # type: ignore[arg-type]
    assert got.tolist() == want == [True, True, False, False, False, False]
    # the flip is inside what the checkpoint was trained for: without the cap it is used
    off = CalibrationOptions(network_max_correction_deg=None, network_max_correction_m=None)
    assert in_trained_range(lm, inputs, np.stack(est), off).tolist() == [True, True, True, True, True, True]  # type: ignore
