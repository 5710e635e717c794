"""jitter_rig: a valid rig, perturbed within the bounds, deterministic per generator."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.errors import BadInputError
from calibbev.geometry import rotation_geodesic_deg
from calibbev.rig import Rig
from calibbev.sim.jitter import jitter_rig


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return Rig.load(rigs_dir / "synthetic_surround6.json")


def test_within_bounds_and_valid(rig):
    for seed in range(20):
        j = jitter_rig(rig, np.random.default_rng(seed), placement_m=0.1, angle_deg=2.0, focal_frac=0.05,
                       principal_frac=0.03)
        assert Rig.parse(j.to_dict()) == j  # round-trips through validation
        assert j.sensor_ids == rig.sensor_ids
        for s in rig.sensors:
            a, b = s.extrinsic.parent_T_sensor, j.sensor(s.id).extrinsic.parent_T_sensor
            assert np.abs(b[:3, 3] - a[:3, 3]).max() <= 0.1 + 1e-9
            assert float(rotation_geodesic_deg(a[:3, :3], b[:3, :3])) <= 2.0 + 1e-6
            assert j.sensor(s.id).extrinsic.parent == s.extrinsic.parent
            if s.intrinsics:
                i0, i1 = s.intrinsics, j.sensor(s.id).intrinsics
                f = i1.fx / i0.fx
                assert abs(f - 1) <= 0.05 + 1e-12 and i1.fy / i0.fy == pytest.approx(f)
                assert abs(i1.cx - i0.cx) <= 0.03 * i0.width + 1e-9
                assert abs(i1.cy - i0.cy) <= 0.03 * i0.height + 1e-9
                assert (i1.width, i1.height) == (i0.width, i0.height)
        assert j.metadata["jitter"]["angle_deg"] == 2.0


def test_actually_moves_and_is_seeded(rig):
    a = jitter_rig(rig, np.random.default_rng(1))
    b = jitter_rig(rig, np.random.default_rng(1))
    c = jitter_rig(rig, np.random.default_rng(2))
    assert a == b and a != c
    moved = [np.abs(a.base_T(s.id) - rig.base_T(s.id)).max() for s in rig.sensors]
    assert min(moved) > 1e-4


def test_lidars_can_stay_put(rig):
    j = jitter_rig(rig, np.random.default_rng(3), jitter_lidars=False)
    np.testing.assert_array_equal(j.base_T("lidar_top"), rig.base_T("lidar_top"))
    assert not np.array_equal(j.base_T("cam_front"), rig.base_T("cam_front"))


def test_zero_jitter_is_identity(rig):
    j = jitter_rig(rig, np.random.default_rng(0), placement_m=0, angle_deg=0, focal_frac=0, principal_frac=0)
    for s in rig.sensors:
        np.testing.assert_allclose(j.base_T(s.id), rig.base_T(s.id), atol=1e-12)


@pytest.mark.parametrize("kw", [dict(placement_m=-1), dict(angle_deg=float("nan")), dict(focal_frac=0.6),
                                dict(principal_frac=0.3)])
def test_bad_bounds(rig, kw):
    with pytest.raises(BadInputError):
        jitter_rig(rig, np.random.default_rng(0), **kw)
