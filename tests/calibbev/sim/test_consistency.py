"""The key property: cameras and LiDARs see the same 3D structure.

LiDAR points projected through the ground-truth rig into each camera of rigs/synthetic_surround6.json land on pixels
whose rendered z-depth equals the point's depth in that camera. Points the camera cannot see (occluded from its
viewpoint, e.g. behind a parked car the roof-mounted LiDAR looks over) have a *nearer* rendered depth; a rendered
depth *farther* than the point would mean the camera sees through a surface the LiDAR hit, and must (almost) never
happen. Tolerance: max(0.1 m, 3 %) — the nearest pixel's ray is up to half a pixel off the point's ray.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.geometry import project_points, transform_points
from calibbev.rig import Rig
from calibbev.sim.config import SceneConfig, SimConfig
from calibbev.sim.simulate import simulate

CAMERAS = ["cam_front", "cam_front_left", "cam_front_right", "cam_back", "cam_back_left", "cam_back_right"]
NO_CARS = SceneConfig(traffic_density=0.0, lead_car_prob=0.0, parked_car_prob=0.0)


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    r = Rig.load(rigs_dir / "synthetic_surround6.json")
    assert [c.id for c in r.cameras] == CAMERAS
    return r


@pytest.fixture(scope="module")
def car_free(rig):
    cfg = SimConfig(keep_depth=True, scene=NO_CARS).noiseless()
    return [next(simulate(rig, 1, s, cfg)) for s in (0, 5)]


@pytest.fixture(scope="module")
def street(rig):
    cfg = SimConfig(keep_depth=True).noiseless()
    return [next(simulate(rig, 1, s, cfg)) for s in (1, 4)]


def compare(frame, rig: Rig, cam_id: str) -> tuple[int, float, float]:
    """(points in view, fraction matching the depth map, fraction seen 'through' by the camera)."""
    cam = rig.sensor(cam_id)
    intr = cam.intrinsics
    xyz = frame.clouds["lidar_top"].xyz.astype(np.float64)
    uv, z, front = project_points(intr.K, rig.T(cam_id, "lidar_top"), xyz)
    c, r = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = front & (c >= 0) & (c < intr.width) & (r >= 0) & (r < intr.height)
    d = frame.meta["depth"][cam_id][r[ok], c[ok]]
    z = z[ok]
    tol = np.maximum(0.1, 0.03 * z)
    return int(ok.sum()), float(np.mean(np.abs(d - z) < tol)), float(np.mean(d > z + tol))


@pytest.mark.slow
@pytest.mark.parametrize("cam_id", CAMERAS)
def test_lidar_points_land_on_matching_depth(car_free, rig, cam_id):
    for f in car_free:
        n, match, through = compare(f, rig, cam_id)
        assert n > 2000, f"seed {f.meta['scene_seed']}: only {n} LiDAR points in {cam_id}"
        assert match > 0.9, f"seed {f.meta['scene_seed']} {cam_id}: {match:.3f} of points match the depth map"
        assert through < 0.03, f"seed {f.meta['scene_seed']} {cam_id}: {through:.3f} seen through"


@pytest.mark.slow
@pytest.mark.parametrize("cam_id", CAMERAS)
def test_consistency_with_traffic_and_parked_cars(street, rig, cam_id):
    # Cars occlude differently from the camera (1.5 m) and the LiDAR (1.84 m) viewpoints, so fewer points match;
    # still nothing is seen through.
    for f in street:
        n, match, through = compare(f, rig, cam_id)
        assert n > 2000
        assert match > 0.6
        assert through < 0.03


@pytest.mark.slow
def test_consistency_overall_fraction(street, car_free, rig):
    tot = hit = 0
    for f in [*street, *car_free]:
        for cam_id in CAMERAS:
            n, match, _ = compare(f, rig, cam_id)
            tot += n
            hit += match * n
    assert hit / tot > 0.92


@pytest.mark.slow
def test_structure_all_around_the_rig(street, car_free, rig):
    """Vertical structure at 3..25 m in every 45° sector around the vehicle, at varied distances, so the alignment is
    observable in every direction."""
    for f in [*street, *car_free]:
        xyz = transform_points(rig.base_T("lidar_top"), f.clouds["lidar_top"].xyz.astype(np.float64))
        rng_h = np.hypot(xyz[:, 0], xyz[:, 1])
        tall = (xyz[:, 2] > 0.5) & (rng_h > 3) & (rng_h < 25)
        az = np.degrees(np.arctan2(xyz[tall, 1], xyz[tall, 0]))
        counts, _ = np.histogram(az, bins=8, range=(-180, 180))
        assert counts.min() > 50 and counts.sum() > 4000, f"seed {f.meta['scene_seed']}: sector counts {counts}"
        r = rng_h[tall]
        assert np.percentile(r, 90) - np.percentile(r, 10) > 5.0
        # The ground carries texture the LiDAR sees too: bright returns from lane paint.
        ground = (np.abs(xyz[:, 2]) < 0.05) & (rng_h < 20)
        inten = f.clouds["lidar_top"].points[ground, 3]
        assert (inten > 0.3).sum() > 20 and np.median(inten) < 0.15


@pytest.mark.slow
def test_noisy_measurements_still_consistent(rig):
    cfg = SimConfig(keep_depth=True, scene=NO_CARS)  # default noise: 2 cm range noise, 3 % dropout
    f = next(simulate(rig, 1, 0, cfg))
    for cam_id in ("cam_front", "cam_back_left"):
        _n, match, through = compare(f, rig, cam_id)
        assert match > 0.85 and through < 0.05
