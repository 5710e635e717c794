from __future__ import annotations

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.perturb import PROTOCOLS, correction_in_rig, perturb_extrinsic, sample_perturbations
from calibbev.errors import BadInputError


@pytest.mark.parametrize("name", list(PROTOCOLS))
def test_samples_are_rigid_seeded_and_within_range(name):
    P = sample_perturbations(name, 2000, seed=1)
    assert P.shape == (2000, 4, 4)
    np.testing.assert_allclose(P[:, :3, :3] @ P[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (2000, 1, 1)),
                               atol=1e-12)
    np.testing.assert_array_equal(P, sample_perturbations(name, 2000, seed=1))
    assert not np.array_equal(P, sample_perturbations(name, 2000, seed=2))
    proto = PROTOCOLS[name]
    ang = np.degrees(g.matrix_to_euler_zyx(P[:, :3, :3]))
    for axis in range(3):
        lim_t, lim_r = proto.trans_max_m[axis], proto.rot_max_deg[axis]
        assert np.all(np.abs(P[:, axis, 3]) <= lim_t)
        if lim_t > 0:  # uniform: the sample fills the range (max close to the limit, mean close to zero)
            assert np.abs(P[:, axis, 3]).max() > 0.97 * lim_t
            assert abs(P[:, axis, 3].mean()) < 0.05 * lim_t
        if max(proto.rot_max_deg) < 90:  # Euler angles are recoverable inside the principal range
            assert np.all(np.abs(ang[:, axis]) <= lim_r + 1e-9)
            if lim_r > 0:
                assert np.abs(ang[:, axis]).max() > 0.97 * lim_r
            else:
                np.testing.assert_allclose(ang[:, axis], 0, atol=1e-9)


def test_planar360_is_a_rotation_about_vertical_only():
    P = sample_perturbations("planar360", 500, seed=0)
    y_axis = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(P[:, :3, :3] @ y_axis, np.tile(y_axis, (500, 1)), atol=1e-12)
    yaw = np.degrees(np.arctan2(P[:, 0, 2], P[:, 0, 0]))
    assert yaw.min() < -170 and yaw.max() > 170  # the full circle is covered
    np.testing.assert_allclose(P[:, 1, 3], 0)


def test_mix_draws_from_every_protocol():
    P = sample_perturbations("mix", 3000, seed=0)
    big_t = np.abs(P[:, [0, 2], 3]).max(axis=1)
    assert (big_t > 1.5).mean() > 0.2  # planar360 share
    assert (big_t <= 0.2).mean() > 0.2  # drift share (and sixdof's rare small draws)


def test_perturb_and_correction_invert_each_other():
    rng = np.random.default_rng(0)
    rig_T_lidar = g.make_se3(g.euler_zyx_to_matrix(rng.normal(size=3)), rng.normal(size=3))
    vol_T_rig = g.vol_T_rig((0.0, 0.0, 1.8))
    P = sample_perturbations("sixdof", 10, seed=3)
    init = perturb_extrinsic(rig_T_lidar, P, vol_T_rig)
    np.testing.assert_allclose(correction_in_rig(P, vol_T_rig) @ init, np.tile(rig_T_lidar, (10, 1, 1)), atol=1e-10)
    # In the volume frame the perturbation acts directly on the LiDAR pose.
    np.testing.assert_allclose(vol_T_rig @ init, P @ vol_T_rig @ rig_T_lidar, atol=1e-10)


def test_unknown_protocol_is_a_clear_error():
    with pytest.raises(BadInputError, match="unknown perturbation protocol 'wobble'"):
        sample_perturbations("wobble", 3)


def test_mix_weights_select_protocols():
    P = sample_perturbations("mix", 2000, seed=0, mix_weights={"drift": 1.0, "sixdof": 0.0})
    assert np.abs(P[:, :3, 3]).max() <= 0.2  # drift only
    P = sample_perturbations("mix", 2000, seed=0, mix_weights={"sixdof": 1.0, "drift": 1.0})
    assert np.abs(P[:, :3, 3]).max() <= 1.5 and (np.abs(P[:, :3, 3]).max(axis=1) > 0.2).mean() > 0.3
    with pytest.raises(BadInputError):
        sample_perturbations("mix", 3, seed=0, mix_weights={"drift": 0.0})
    with pytest.raises(BadInputError, match="unknown perturbation protocol"):
        sample_perturbations("mix", 3, seed=0, mix_weights={"wobble": 1.0})


def test_offset_pose_has_exactly_the_asked_size_in_random_directions():
    from calibbev.data.perturb import offset_pose
    from calibbev.geometry import rotation_geodesic_deg

    rng = np.random.default_rng(0)
    offsets = [offset_pose(2.0, 0.1, rng) for _ in range(50)]
    for T in offsets:
        assert rotation_geodesic_deg(T, np.eye(4)) == pytest.approx(2.0, abs=1e-9)
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(0.1, abs=1e-12)
    directions = np.array([T[:3, 3] for T in offsets]) / 0.1
    assert np.linalg.norm(directions.mean(0)) < 0.4  # spread over the sphere, not one direction
    np.testing.assert_allclose(offset_pose(0.0, 0.0, rng), np.eye(4), atol=1e-12)
