"""The rolling sweep (SimConfig.rolling_sweep, calibbev.sim.lidar.cast_lidar_rolling): sector casts equal the full
cast when the rig stands still, each point lies where a cast from its own column's pose puts it when the rig moves,
the columns' instants follow the cameras' trigger (one timing model), and the simulator's frames carry the times."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibbev.geometry import make_se3, se3_inverse
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SceneConfig, SimConfig
from calibbev.sim.lidar import (
    cast_lidar,
    cast_lidar_rolling,
    column_azimuths,
    column_times_ns,
    rolling_sectors,
)
from calibbev.sim.scene import StreetScene
from calibbev.sim.simulate import simulate, trigger_offsets_ns

PERIOD_NS = 100_000_000
SMALL = BeamPattern.uniform(16, -30, 10, 0.8)
STAMP_S = 0.9


@pytest.fixture(scope="module")
def rig():
    return Rig.load("rigs/synthetic_surround6.json")


@pytest.fixture(scope="module")
def quiet():
    """A street without moving traffic (so that only the rig's motion differs between instants)."""
    return StreetScene(4, SceneConfig(traffic_density=0.0, lead_car_prob=0.0), (10.0, 12.0))


def _by_ray(cast):
    """The cast's arrays ordered by (column, ring): the same rays side by side whatever the firing order."""
    o = np.lexsort((cast.ring, cast.column))
    return cast.points[o], cast.ring[o], cast.column[o]


@pytest.mark.parametrize("sectors", [1, 7, 60])
def test_a_rig_that_stands_still_gives_the_full_cast(rig, quiet, sectors):
    W = quiet.trajectory.pose(STAMP_S)
    yawed = rig.base_T("lidar_top")  # the surround rig's LiDAR is turned by 90° about z
    aligned = make_se3(np.eye(3), yawed[:3, 3])
    pat = SimConfig().lidar
    for B in (aligned, yawed):
        full = cast_lidar(quiet, W @ B, pat, time_s=STAMP_S)
        roll = cast_lidar_rolling(quiet, lambda t: W, B, pat, stamp_s=STAMP_S, period_ns=PERIOD_NS, sectors=sectors)
        assert len(np.unique(roll.cast_time_ns)) == sectors
        if B is aligned:  # the LiDAR's column 0 points behind the rig: the same firing order
            np.testing.assert_allclose(roll.points, full.points, atol=1e-5)  # (bit-identical on x86-64 here)
            assert np.array_equal(roll.ring, full.ring) and np.array_equal(roll.column, full.column)
        a, b = _by_ray(full), _by_ray(roll)
        np.testing.assert_allclose(b[0], a[0], atol=1e-5)
        assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
        # firing order: by instant, column by column, within a column by increasing elevation (the ring table)
        assert np.all(np.diff(roll.time_ns) >= 0)
        same = np.diff(roll.column.astype(int)) == 0
        elev = np.asarray(pat.elevations_deg)[roll.ring]
        assert np.all(np.diff(elev)[same] > 0)


class _PlainScene:
    """The same street behind only the Scene protocol (every sector then asks it for all its primitives)."""

    def __init__(self, scene: StreetScene) -> None:
        self.scene, self.seed, self.lighting = scene, scene.seed, scene.lighting

    def primitives_near(self, xy, radius, time_s):
        return self.scene.primitives_near(xy, radius, time_s)

    def ground_shade(self, p):
        return self.scene.ground_shade(p)


def test_each_sector_tests_only_its_own_primitives_and_misses_none(rig, quiet):
    """The static primitives are fetched once per sweep and split among the sectors by their azimuth, widened for
    the parallax and turn of the rig over the sweep: the sweep is the one cast against every primitive."""
    traj, B = quiet.trajectory, rig.base_T("lidar_top")
    for pat in (SMALL, SimConfig().lidar):
        fast = cast_lidar_rolling(quiet, traj.pose, B, pat, stamp_s=STAMP_S, period_ns=PERIOD_NS)
        plain = cast_lidar_rolling(_PlainScene(quiet), traj.pose, B, pat, stamp_s=STAMP_S, period_ns=PERIOD_NS)
        assert np.array_equal(fast.ring, plain.ring) and np.array_equal(fast.column, plain.column)
        np.testing.assert_allclose(fast.points, plain.points, atol=1e-5)
        assert (fast.ids >= 0).mean() > 0.2  # plenty of returns from primitives, not only the ground


def test_each_point_lies_where_a_cast_from_its_columns_pose_puts_it(rig, quiet):
    traj, B, pat = quiet.trajectory, rig.base_T("lidar_top"), SimConfig().lidar
    roll = cast_lidar_rolling(quiet, traj.pose, B, pat, stamp_s=STAMP_S, period_ns=PERIOD_NS)
    k = len(np.unique(roll.cast_time_ns))
    assert k == rolling_sectors(traj.pose, STAMP_S, PERIOD_NS * 1e-9, pat, 0.01) and 20 < k < 200
    # the pose each point was cast from is within the residual (1 cm) of its column's own pose, at any range
    pairs = np.unique(np.stack([roll.time_ns, roll.cast_time_ns], axis=1), axis=0)
    for t_col, t_cast in pairs:
        d = se3_inverse(traj.pose(STAMP_S + t_col * 1e-9) @ B) @ traj.pose(STAMP_S + t_cast * 1e-9) @ B
        angle = math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))
        assert np.linalg.norm(d[:3, 3]) + angle * pat.max_range_m <= 0.0101
    # ... and an independent full cast from that pose puts the column's points where the rolling sweep has them
    errs, moved, rays = [], [], [0, 0]
    at_stamp = cast_lidar(quiet, traj.pose(STAMP_S) @ B, pat, time_s=STAMP_S)
    for c in np.random.default_rng(0).choice(pat.n_columns, 16, replace=False):
        mine = np.flatnonzero(roll.column == c)
        t_col = int(roll.time_ns[mine][0])
        own = cast_lidar(quiet, traj.pose(STAMP_S + t_col * 1e-9) @ B, pat, time_s=STAMP_S)
        for other, out in ((own, errs), (at_stamp, moved)):
            theirs = np.flatnonzero(other.column == c)
            common, i, j = np.intersect1d(roll.ring[mine], other.ring[theirs], return_indices=True)
            if other is own:  # the same rays return (no dropout; a ray at the range limit may differ)
                rays[0] += len(common)
                rays[1] += max(len(mine), len(theirs))
            out.append(np.linalg.norm(other.points[theirs[j], :3] - roll.points[mine[i], :3], axis=1))
    assert rays[0] >= 0.97 * rays[1], rays
    errs, moved = np.concatenate(errs), np.concatenate(moved)
    assert np.median(errs) < 0.002 and np.percentile(errs, 99) < 0.01, np.percentile(errs, [50, 99, 100])
    assert np.percentile(moved, 90) > 0.1  # where the rig was at the stamp is far off: the sweep does roll


def test_the_columns_fire_when_the_cameras_are_triggered(rig):
    """One timing model: a camera triggered as the beam passes its optical axis fires at its column's instant."""
    cfg = SimConfig(camera_trigger="azimuth")
    B = rig.base_T("lidar_top")
    col_ns = column_times_ns(cfg.lidar, B, PERIOD_NS)
    assert col_ns.min() >= -PERIOD_NS and col_ns.max() <= 0
    az_lidar = column_azimuths(cfg.lidar)
    d = B[:3, :3] @ np.stack([np.cos(az_lidar), np.sin(az_lidar), np.zeros_like(az_lidar)])
    az_rig = np.arctan2(d[1], d[0])
    step = PERIOD_NS / cfg.lidar.n_columns
    for cam, off in trigger_offsets_ns(rig, cfg).items():
        axis = rig.base_T(cam)[:3, 2]
        gap = np.abs((az_rig - math.atan2(axis[1], axis[0]) + np.pi) % (2 * np.pi) - np.pi)
        k = int(np.argmin(gap))
        if off > -PERIOD_NS + step:  # (the rear camera sits on the seam: the first or the last column)
            assert abs(int(col_ns[k]) - off) <= step, (cam, col_ns[k], off)


def test_the_simulator_renders_rolling_sweeps_with_their_times(rig):
    from tests.conftest import small_rig_dict

    small = Rig.parse(small_rig_dict(64, 32))
    base = SimConfig(lidar=SMALL, speed_mps=(10.0, 12.0))
    still = next(iter(simulate(small, 1, 3, base)))
    assert still.clouds["lidar_top"].time_ns is None and "sweep_start" not in still.meta
    a, b = (list(simulate(small, 2, 3, base.replace(rolling_sweep=True))) for _ in range(2))
    for fa, fb in zip(a, b, strict=True):  # seeded: bit-identical
        ca, cb = fa.clouds["lidar_top"], fb.clouds["lidar_top"]
        assert np.array_equal(ca.points, cb.points) and np.array_equal(ca.time_ns, cb.time_ns)
        assert ca.time_ns.dtype == np.int64 and -PERIOD_NS <= ca.time_ns.min() < ca.time_ns.max() <= 0
        start = fa.meta["sweep_start"]
        assert start["stamp_ns"] == fa.timestamp_ns - PERIOD_NS
        traj = StreetScene(3, base.scene, base.speed_mps).trajectory
        t = (fa.timestamp_ns - base.start_time_ns) * 1e-9
        np.testing.assert_allclose(np.array(start["world_T_rig"]), traj.pose(t - 0.1), atol=1e-12)
    moved = np.linalg.norm(np.array(a[1].meta["world_T_rig"])[:3, 3] - np.array(a[1].meta["sweep_start"][
        "world_T_rig"])[:3, 3])
    assert moved > 0.9  # 10-12 m/s over the 0.1 s sweep
