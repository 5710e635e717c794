"""LiDAR ray caster: beam geometry, intensity model, noise, dropout, self-hit exclusion, patterns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibbev.errors import BadInputError
from calibbev.sim.config import BeamPattern
from calibbev.sim.lidar import _beam_grid, cast_lidar, column_azimuths
from calibbev.sim.primitives import BOX, PrimitiveBuilder
from calibbev.sim.scene import PlainGround, StaticScene
from calibbev.sim.textures import Material

H = 1.8


def pose(yaw: float = 0.0, height: float = H) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[2, 3] = height
    return T


def empty_scene(refl: float = 0.2) -> StaticScene:
    return StaticScene(PrimitiveBuilder().build(), ground=PlainGround(reflectivity=refl))


def test_flat_ground_ranges_elevations_and_intensity_closed_form():
    pat = BeamPattern.uniform(8, -30, 5, 1.0, max_range_m=200.0)
    cast = cast_lidar(empty_scene(0.2), pose(), pat, intensity_falloff_m=50.0)
    elev = np.radians(np.asarray(pat.elevations_deg))
    down = np.flatnonzero(elev < 0)
    assert len(cast.points) == len(down) * pat.n_columns  # every downward beam hits the ground, none upward
    e = elev[cast.ring]
    r = np.linalg.norm(cast.points[:, :3], axis=1)
    np.testing.assert_allclose(r, H / np.sin(-e), rtol=1e-5)
    np.testing.assert_allclose(cast.points[:, 2], -H, atol=1e-4)
    # intensity = refl * cos(incidence) / (1 + (r / falloff)²) with cos(incidence) = sin(-elevation) on flat ground.
    np.testing.assert_allclose(cast.points[:, 3], 0.2 * np.sin(-e) / (1 + (r / 50.0) ** 2), rtol=1e-4)


def test_azimuth_convention_and_firing_order():
    b = PrimitiveBuilder()
    b.add(BOX, (0.0, 10.0, 1.5), (1.0, 0.5, 1.5), Material.PLAIN, (0.5, 0.5, 0.5))  # 10 m to the left (+y)
    pat = BeamPattern.uniform(16, -15, 15, 0.5)
    cast = cast_lidar(StaticScene(b.build()), pose(yaw=0.3), pat)
    on_box = cast.ids == 0
    az = np.arctan2(cast.points[:, 1], cast.points[:, 0])
    np.testing.assert_allclose(az, column_azimuths(pat)[cast.column], atol=1e-5)
    # The LiDAR is yawed by +0.3 rad, so the box at world +90° is at 90° - 0.3 rad in its frame.
    assert np.degrees(np.median(az[on_box])) == pytest.approx(90 - np.degrees(0.3), abs=1.0)
    col = cast.column.astype(int)
    assert (np.diff(col) >= 0).all()
    same = np.diff(col) == 0
    el = np.asarray(pat.elevations_deg)[cast.ring]
    assert (np.diff(el)[same] > 0).all()


def test_material_reflectivity_drives_intensity():
    b = PrimitiveBuilder()
    b.add(BOX, (10.0, -3.0, 1.5), (0.2, 2.0, 1.5), Material.PLAIN, (0.5, 0.5, 0.5), reflectivity=0.9)
    b.add(BOX, (10.0, 3.0, 1.5), (0.2, 2.0, 1.5), Material.PLAIN, (0.5, 0.5, 0.5), reflectivity=0.1)
    cast = cast_lidar(StaticScene(b.build()), pose(), BeamPattern.uniform(16, -10, 10, 0.5), intensity_scale=255.0)
    bright = cast.points[cast.ids == 0, 3].mean()
    dark = cast.points[cast.ids == 1, 3].mean()
    assert bright > 5 * dark
    assert cast.points[:, 3].max() <= 255.0 and cast.points[:, 3].min() >= 0.0
    assert bright > 1.0  # on the 0..255 scale


def test_range_noise_and_dropout_statistics():
    pat = BeamPattern.uniform(16, -30, -5, 0.5)
    clean = cast_lidar(empty_scene(), pose(), pat)
    noisy = cast_lidar(empty_scene(), pose(), pat, rng=np.random.default_rng(0), range_noise_m=0.05, dropout=0.2)
    assert len(noisy.points) / len(clean.points) == pytest.approx(0.8, abs=0.01)
    err = np.linalg.norm(noisy.points[:, :3], axis=1) - noisy.true_range
    assert err.std() == pytest.approx(0.05, rel=0.05)
    assert abs(err.mean()) < 0.003
    with pytest.raises(BadInputError, match="rng"):
        cast_lidar(empty_scene(), pose(), pat, dropout=0.1)


def test_self_hits_inside_the_ego_box_are_dropped():
    b = PrimitiveBuilder()
    b.add(BOX, (1.5, 0.0, 1.0), (0.3, 0.3, 0.3), Material.PLAIN, (0.5, 0.5, 0.5))  # a "mirror" of the ego car
    scene = StaticScene(b.build())
    pat = BeamPattern.uniform(32, -60, 10, 0.5, min_range_m=0.1)
    kept = cast_lidar(scene, pose(), pat)
    assert (kept.ids == 0).sum() > 10
    box = (-2.0, -1.0, 0.0, 2.0, 1.0, 2.0)
    out = cast_lidar(scene, pose(), pat, ego_box_m=box, rig_T_world=np.eye(4))
    assert (out.ids == 0).sum() == 0
    assert len(out.points) > 0
    with pytest.raises(BadInputError, match="both"):
        cast_lidar(scene, pose(), pat, ego_box_m=box)


def test_beam_patterns():
    for n in (32, 64, 128):
        p = BeamPattern.uniform(n, -25, 15, 0.2)
        assert p.n_beams == n and p.n_columns == 1800
        assert p.elevations_deg[0] == -25 and p.elevations_deg[-1] == pytest.approx(15)
    dense = BeamPattern.dense_horizon(64, -25, 15)
    gaps = np.diff(np.asarray(dense.elevations_deg))
    assert gaps.min() < gaps.max() / 4  # denser near the horizon
    custom = BeamPattern(elevations_deg=(-2.0, -20.0, 3.0, -1.5), azimuth_res_deg=2.0)  # an unsorted table
    cast = cast_lidar(empty_scene(), pose(), custom)
    assert set(np.unique(cast.ring).tolist()) == {0, 1, 3}  # the downward beams, by table index
    r = np.linalg.norm(cast.points[:, :3], axis=1)
    np.testing.assert_allclose(r, H / np.sin(-np.radians(np.asarray(custom.elevations_deg)[cast.ring])), rtol=1e-5)
    for bad, field in ((dict(elevations_deg=()), "elevations_deg"), (dict(elevations_deg=(95.0,)), "elevations_deg"),
                       (dict(elevations_deg=(0.0, -90.0)), "elevations_deg"),
                       (dict(elevations_deg=(0.0,), azimuth_res_deg=0), "azimuth_res_deg"),
                       (dict(elevations_deg=(0.0,), azimuth_res_deg=10.5), "azimuth_res_deg"),
                       (dict(elevations_deg=(0.0,), min_range_m=-1.0), "min_range_m"),
                       (dict(elevations_deg=(0.0,), min_range_m=5.0, max_range_m=1.0), "min_range_m < max_range_m"),
                       (dict(elevations_deg=(0.0,), min_range_m=5.0, max_range_m=5.0), "min_range_m < max_range_m")):
        with pytest.raises(BadInputError, match=field):
            BeamPattern(**bad)
    with pytest.raises(BadInputError, match="beams"):
        BeamPattern.uniform(0)


def test_beam_patterns_are_frozen_hashable_cache_keys():
    a, b = BeamPattern.uniform(8, -20, 5, 2.0), BeamPattern.uniform(8, -20, 5, 2.0)
    assert a == b and a is not b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != a.replace(max_range_m=50.0)
    assert _beam_grid(a) is _beam_grid(b)  # equal patterns share the cached ray table
    with pytest.raises(BadInputError, match="frozen"):
        a.azimuth_res_deg = 1.0
    assert BeamPattern.from_dict(a.to_dict()) == a and isinstance(a.to_dict()["elevations_deg"], list)


def test_max_range():
    one_beam = BeamPattern(elevations_deg=(-1.0,), azimuth_res_deg=1.0)
    cast = cast_lidar(empty_scene(), pose(), one_beam.replace(max_range_m=50.0))
    assert len(cast.points) == 0  # the -1° beam meets the ground at 103 m
    cast = cast_lidar(empty_scene(), pose(), one_beam.replace(max_range_m=150.0))
    assert len(cast.points) == 360
