"""Simulator realism options (issue 17, item 1): vignetting, blur, the ego hood, glass / range / grazing dropout,
per-beam gains, beam presets, domain randomisation, and that every option at its 'off' value changes nothing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibbev.data.specs import SyntheticOptions, _cache_key, asdict_jitter, synthetic_frames
from calibbev.errors import BadInputError
from calibbev.rig import Intrinsics, Rig
from calibbev.sim.camera import (
    EGO,
    EgoBody,
    intersect_ego_body,
    motion_kernel,
    pixel_rays,
    render_camera,
    vignetting_gain,
)
from calibbev.sim.config import PRESETS, BeamPattern, HoodConfig, SimConfig
from calibbev.sim.lidar import Realism, beam_gains, cast_lidar
from calibbev.sim.primitives import BOX, PrimitiveBuilder
from calibbev.sim.randomise import P_ON, RANGES, randomised
from calibbev.sim.scene import PlainGround, StaticScene, StreetScene
from calibbev.sim.shards import MANIFEST, write_shards
from calibbev.sim.simulate import ego_body, render_frame, simulate
from calibbev.sim.textures import Material
from tests.calibbev.sim.test_simulate import small_rig

LIDAR_H = 1.8


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return Rig.load(rigs_dir / "synthetic_surround6.json")


@pytest.fixture(scope="module")
def street() -> StreetScene:
    return StreetScene(3)


def cam_world(scene: StreetScene, rig: Rig, cam: str, t: float = 0.0) -> np.ndarray:
    return scene.trajectory.pose(t) @ rig.base_T(cam)


def intr_of(rig: Rig, cam: str) -> Intrinsics:
    it = rig.sensor(cam).intrinsics
    assert it is not None
    return it


def lidar_pose(height: float = LIDAR_H) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = height
    return T


# ----------------------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------------------


def test_vignetting_gain_closed_form():
    intr = Intrinsics(width=640, height=320, fx=500.0, fy=400.0, cx=320.0, cy=160.0)
    g = vignetting_gain(intr, 1.0)
    assert g[160, 320] == pytest.approx(1.0)  # the pixel on the optical axis
    x, y = (0 - 320.0) / 500.0, (0 - 160.0) / 400.0  # pixel (0, 0)
    cos4 = (1.0 / (1.0 + x * x + y * y)) ** 2
    assert g[0, 0] == pytest.approx(cos4, rel=1e-6)
    assert vignetting_gain(intr, 0.4)[0, 0] == pytest.approx(0.6 + 0.4 * cos4, rel=1e-6)
    assert (vignetting_gain(intr, 0.0) == 1.0).all()
    # monotonic away from the centre along the middle row
    row = g[160, 320:]
    assert (np.diff(row) < 0).all()


def test_vignetting_scales_the_rendered_frame_by_the_formula(rig, street):
    """Rendering with vignetting = the same frame times 1 - s + s cos⁴θ per pixel, up to 8-bit rounding."""
    cam = "cam_back"  # the wide one (fx 330): strong falloff at the corners
    intr = intr_of(rig, cam)
    pose = cam_world(street, rig, cam)
    plain = render_camera(street, intr, pose).image.astype(np.float64)
    vig = render_camera(street, intr, pose, vignetting=0.8).image.astype(np.float64)
    g = vignetting_gain(intr, 0.8).astype(np.float64)[:, :, None]
    ok = plain < 255  # where the unvignetted image did not clip
    assert np.abs(vig - g * plain)[ok].max() <= 1.0  # each is rounded once: |error| <= 0.5 + 0.5 g
    corner = (slice(0, 20), slice(0, 20))
    ratio = vig[corner].sum() / plain[corner].sum()
    assert ratio == pytest.approx(g[corner].mean(), rel=0.02)
    assert ratio < 0.75  # and the corner really is darker than the centre, where g ~ 1


def test_gaussian_blur_reduces_gradient_energy_and_keeps_mean(rig, street):
    cam = "cam_front"
    intr, pose = intr_of(rig, cam), cam_world(street, rig, cam)
    sharp = render_camera(street, intr, pose).image.astype(np.float64)
    soft = render_camera(street, intr, pose, blur_sigma_px=1.5).image.astype(np.float64)

    def energy(im: np.ndarray) -> tuple[float, float]:
        return float((np.diff(im, axis=1) ** 2).sum()), float((np.diff(im, axis=0) ** 2).sum())

    (h0, v0), (h1, v1) = energy(sharp), energy(soft)
    assert h1 < 0.5 * h0 and v1 < 0.5 * v0
    assert soft.mean() == pytest.approx(sharp.mean(), rel=0.01)  # blur moves light, it does not remove it


def test_motion_blur_is_horizontal(rig, street):
    cam = "cam_front"
    intr, pose = intr_of(rig, cam), cam_world(street, rig, cam)
    sharp = render_camera(street, intr, pose).image.astype(np.float64)
    smear = render_camera(street, intr, pose, motion_blur_px=6.0).image.astype(np.float64)
    h_ratio = (np.diff(smear, axis=1) ** 2).sum() / (np.diff(sharp, axis=1) ** 2).sum()
    v_ratio = (np.diff(smear, axis=0) ** 2).sum() / (np.diff(sharp, axis=0) ** 2).sum()
    assert h_ratio < 0.4
    assert v_ratio > 0.45  # horizontal edges are averaged with themselves along rows: much of it survives
    assert h_ratio < 0.6 * v_ratio


def test_motion_kernel_taps():
    np.testing.assert_allclose(motion_kernel(3.0), [[1 / 3, 1 / 3, 1 / 3]], rtol=1e-6)
    np.testing.assert_allclose(motion_kernel(2.0), [[0.25, 0.5, 0.25]], rtol=1e-6)
    np.testing.assert_allclose(motion_kernel(1.0), [[1.0]])
    k = motion_kernel(4.6)
    assert k.sum() == pytest.approx(1.0) and k.shape == (1, 5)
    np.testing.assert_allclose(k[0], k[0, ::-1])  # centred


def brute_force_hood(body: EgoBody, rig_T_cam: np.ndarray, rays: np.ndarray, t_max: float = 6.0,
                     step: float = 0.002) -> np.ndarray:
    """First sampled t with the point inside the body (inf if none), by marching: independent of the algebra."""
    R, o = rig_T_cam[:3, :3], rig_T_cam[:3, 3]
    d = R @ rays
    x0, y0, z0, x1, y1 = body.footprint_m
    y_mid, half = (y0 + y1) / 2, (y1 - y0) / 2
    ts = np.arange(step, t_max, step)
    out = np.full(rays.shape[1], np.inf)
    for i in range(0, rays.shape[1], 512):
        p = o[None, :, None] + d[None, :, i:i + 512] * ts[:, None, None]  # T, 3, n
        top = body.height_m + body.crown_m * (1 - ((p[:, 1] - y_mid) / half) ** 2)
        inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & (p[:, 2] >= z0) \
            & (p[:, 2] <= top)
        first = inside.argmax(axis=0)
        out[i:i + 512] = np.where(inside.any(axis=0), ts[first], np.inf)
    return out


def test_hood_pixels_are_where_the_ego_body_is(rig):
    cfg = SimConfig(hood=HoodConfig())
    body = ego_body(cfg)
    assert body is not None
    for cam in ("cam_front", "cam_back"):
        intr, T = intr_of(rig, cam), rig.base_T(cam)
        rays = pixel_rays(intr)[:, ::4, ::4].reshape(3, -1).astype(np.float64)
        t, _ = intersect_ego_body(body, T, rays)
        want = brute_force_hood(body, T, rays)
        hit, want_hit = np.isfinite(t), np.isfinite(want)
        assert want_hit.mean() > 0.02  # the front and rear cameras see some bonnet / boot
        assert (hit != want_hit).mean() < 0.003  # disagreements only on the outline, within a marching step
        both = hit & want_hit
        assert np.abs(t[both] - want[both]).max() < 0.01  # t is the z-depth (rays have z = 1); step 2 mm


def test_hood_in_the_image_curved_edge_depth_ids_and_lidar_untouched(rig, street):
    cfg = SimConfig(hood=HoodConfig()).noiseless()
    plain = render_frame(street, rig, street.trajectory.pose(0.0), config=SimConfig().noiseless())
    hooded = render_frame(street, rig, street.trajectory.pose(0.0), config=cfg.replace(keep_depth=True))
    body = ego_body(cfg)
    assert body is not None
    for cam in ("cam_front", "cam_back"):
        intr = intr_of(rig, cam)
        t, _ = intersect_ego_body(body, rig.base_T(cam), pixel_rays(intr).reshape(3, -1))
        mask = np.isfinite(t).reshape(intr.height, intr.width)
        changed = (hooded.images[cam].image != plain.images[cam].image).any(axis=2)
        assert np.array_equal(changed & ~mask, np.zeros_like(mask))  # nothing outside the body changed
        assert changed[mask].mean() > 0.95  # and the body's pixels did (dark paint over road and kerb)
        np.testing.assert_allclose(hooded.meta["depth"][cam][mask], t.reshape(mask.shape)[mask], rtol=1e-6)
        rows = np.flatnonzero(mask.any(axis=1))
        assert rows.min() > intr.height // 2 and rows.max() == intr.height - 1  # a band at the bottom
        top_edge = mask.argmax(axis=0)
        mid, side = intr.width // 2, 10
        assert top_edge[mid] < top_edge[side] and top_edge[mid] < top_edge[-side]  # curved: higher in the middle
        paint = hooded.images[cam].image[mask].astype(np.float64)
        assert paint.mean() < 90  # dark car paint
        assert np.ptp(paint.mean(axis=1)) > 5  # with a highlight that varies over it
    # the LiDAR does not see the body: its clouds are the same
    for lid in plain.clouds:
        np.testing.assert_array_equal(hooded.clouds[lid].points, plain.clouds[lid].points)
        p = hooded.clouds[lid].points[:, :3] @ rig.base_T(lid)[:3, :3].T + rig.base_T(lid)[:3, 3]
        lo, hi = np.asarray(cfg.ego_box_m[:3]), np.asarray(cfg.ego_box_m[3:])
        assert not np.all((p >= lo) & (p <= hi), axis=1).any()


def test_hood_ids_code_and_side_cameras(rig, street):
    cfg = SimConfig(hood=HoodConfig())
    body = ego_body(cfg)
    out = render_camera(street, intr_of(rig, "cam_front"), cam_world(street, rig, "cam_front"), ego_body=body,
                        rig_T_cam=rig.base_T("cam_front"))
    assert (out.ids == EGO).mean() > 0.02
    side = render_camera(street, intr_of(rig, "cam_front_left"), cam_world(street, rig, "cam_front_left"),
                         ego_body=body, rig_T_cam=rig.base_T("cam_front_left"))
    assert (side.ids == EGO).mean() < 0.02  # a side camera sees at most a sliver of the flank


def test_hood_errors(rig):
    with pytest.raises(BadInputError, match="HoodConfig: height_m"):
        HoodConfig(height_m=0.0)
    with pytest.raises(BadInputError, match="color"):
        HoodConfig(color=(1.5, 0.0, 0.0))
    with pytest.raises(BadInputError, match="cam_nope"):
        simulate(rig, 1, 0, SimConfig(hood=HoodConfig(cameras=("cam_front", "cam_nope"))))
    with pytest.raises(BadInputError, match="inside the ego body"):
        simulate(rig, 1, 0, SimConfig(hood=HoodConfig(cameras=("cam_front",), height_m=1.8)))
    with pytest.raises(BadInputError, match="z_min < height_m"):
        SimConfig(hood=HoodConfig(height_m=0.3), ego_box_m=(-1, -1, 0.5, 1, 1, 2))
    with pytest.raises(BadInputError, match="both ego_body and rig_T_cam"):
        render_camera(StaticScene(PrimitiveBuilder().build()), intr_of(rig, "cam_front"), np.eye(4),
                      ego_body=ego_body(SimConfig(hood=HoodConfig())))
    # unnamed: a camera the (simplified) body contains sees no hood rather than raising
    frames = list(simulate(small_rig(rig, 0.1), 1, 0, SimConfig(hood=HoodConfig(height_m=1.8),
                                                                 lidar=BeamPattern.uniform(4, -10, 0, 2.0))))
    assert len(frames) == 1


# ----------------------------------------------------------------------------------------------------------------------
# LiDAR
# ----------------------------------------------------------------------------------------------------------------------


def glass_scene() -> StaticScene:
    """A building front 12 m ahead with a window grid, and a car with glass, over plain ground."""
    b = PrimitiveBuilder()
    b.add(BOX, (12.5, 0.0, 6.0), (0.5, 20.0, 6.0), Material.FACADE, (0.6, 0.5, 0.4), color2=(0.1, 0.12, 0.15),
          param=(2.5, 3.0, 0.6, 0.45), reflectivity=0.4)
    b.add(BOX, (0.0, -6.0, 1.2), (2.0, 0.9, 0.35), Material.CAR_GLASS, (0.1, 0.1, 0.12), color2=(0.5, 0.1, 0.1),
          reflectivity=0.5)
    return StaticScene(b.build(), ground=PlainGround(reflectivity=0.2))


def test_glass_dropout_removes_glass_at_the_rate_and_keeps_the_rest():
    pat = BeamPattern.uniform(32, -20, 15, 0.2)
    scene = glass_scene()

    def cast(p: float):
        return cast_lidar(scene, lidar_pose(), pat, rng=np.random.default_rng(5), range_noise_m=0.02,
                          dropout=0.02, realism=Realism(glass_dropout=p))

    full, half, none = cast(0.0), cast(0.5), cast(1.0)
    assert full.glass is not None and half.glass is not None and none.glass is not None
    n_glass = int(full.glass.sum())
    assert n_glass > 1000 and (~full.glass).sum() > 1000
    assert none.glass.sum() == 0 and len(none.points) == (~full.glass).sum()
    kept = half.glass.sum() / n_glass
    assert abs(kept - 0.5) < 4 * math.sqrt(0.25 / n_glass)
    # the survivors are exactly the returns of the cast without glass dropout (the draw comes last)
    key = lambda c: c.column.astype(np.int64) * 1000 + c.ring  # noqa: E731
    pos = {k: i for i, k in enumerate(key(full).tolist())}
    idx = np.array([pos[k] for k in key(half).tolist()])
    np.testing.assert_array_equal(half.points, full.points[idx])
    assert np.array_equal(np.sort(key(none)), np.sort(key(full)[~full.glass]))


def test_glass_is_tagged_on_windows_and_car_glass_only():
    full = cast_lidar(glass_scene(), lidar_pose(), BeamPattern.uniform(32, -20, 15, 0.2))
    assert full.glass is not None
    facade, car = full.ids == 0, full.ids == 1
    assert 0.05 < full.glass[facade].mean() < 0.6  # windows between walls
    assert full.glass[car].mean() > 0.3  # the cabin is mostly glass, with pillars and a belt line
    assert not full.glass[full.ids == -1].any()  # not the ground
    # glass returns are the dark ones (reflectivity x 0.25 / 0.3)
    assert full.points[facade & full.glass, 3].mean() < 0.5 * full.points[facade & ~full.glass, 3].mean()


def per_ring_keep(realism: Realism, pat: BeamPattern) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scene = StaticScene(PrimitiveBuilder().build(), ground=PlainGround(reflectivity=0.3))
    base = cast_lidar(scene, lidar_pose(), pat)
    out = cast_lidar(scene, lidar_pose(), pat, rng=np.random.default_rng(1), realism=realism)
    n0 = np.bincount(base.ring, minlength=pat.n_beams)
    n1 = np.bincount(out.ring, minlength=pat.n_beams)
    return n0, n1, np.radians(np.asarray(pat.elevations_deg))


def test_range_dropout_rises_with_range_as_stated():
    pat = BeamPattern.uniform(12, -25, -2, 0.2, max_range_m=60.0)
    n0, n1, e = per_ring_keep(Realism(range_dropout=0.8), pat)
    r = LIDAR_H / np.sin(-e)  # flat ground: each ring at one range
    on = n0 > 0
    want = 1 - 0.8 * np.minimum(r / 60.0, 1) ** 2
    got = n1[on] / n0[on]
    assert np.all(np.abs(got - want[on]) < 4 * np.sqrt(want[on] * (1 - want[on]) / n0[on]) + 1e-9)
    assert got[np.argmax(r[on])] < got[np.argmin(r[on])] - 0.3


def test_grazing_dropout_rises_with_incidence_as_stated():
    pat = BeamPattern.uniform(12, -40, -3, 0.2, max_range_m=80.0)
    n0, n1, e = per_ring_keep(Realism(grazing_dropout=0.9), pat)
    inc = 90.0 - np.degrees(-e)  # incidence on flat ground
    want = 1 - 0.9 * np.clip((inc - 60.0) / 30.0, 0, 1) ** 2
    on = n0 > 0
    got = n1[on] / n0[on]
    assert np.all(np.abs(got - want[on]) < 4 * np.sqrt(want[on] * (1 - want[on]) / n0[on]) + 1e-9)
    steep = inc[on] < 60.0
    assert steep.any() and np.array_equal(n1[on][steep], n0[on][steep])  # under 60° nothing is lost


def test_per_beam_gains_scale_intensity_per_ring():
    pat = BeamPattern.uniform(8, -30, -5, 1.0, max_range_m=200.0)
    scene = StaticScene(PrimitiveBuilder().build(), ground=PlainGround(reflectivity=0.2))
    gain = beam_gains("lidar_top", pat.n_beams, 0.2, seed=3)
    assert gain is not None and gain.shape == (8,)
    plain = cast_lidar(scene, lidar_pose(), pat)
    lit = cast_lidar(scene, lidar_pose(), pat, realism=Realism(beam_gain=gain))
    np.testing.assert_allclose(lit.points[:, 3], plain.points[:, 3] * gain[plain.ring], rtol=1e-5)
    np.testing.assert_array_equal(lit.points[:, :3], plain.points[:, :3])
    # fixed per (id, seed), different across ids and seeds, none at sigma 0
    np.testing.assert_array_equal(gain, beam_gains("lidar_top", 8, 0.2, seed=3))
    assert not np.allclose(gain, beam_gains("lidar_rear", 8, 0.2, seed=3))
    assert not np.allclose(gain, beam_gains("lidar_top", 8, 0.2, seed=4))
    assert beam_gains("lidar_top", 8, 0.0) is None
    with pytest.raises(BadInputError, match="one gain per beam"):
        cast_lidar(scene, lidar_pose(), pat, realism=Realism(beam_gain=gain[:5]))
    with pytest.raises(BadInputError, match="needs an rng"):
        cast_lidar(scene, lidar_pose(), pat, realism=Realism(glass_dropout=0.5))


def test_frame_level_lidar_options(rig, street):
    """Through SimConfig: the survivors of glass / range / grazing dropout are rows of the plain cloud, in order."""
    pose = street.trajectory.pose(0.0)
    base = SimConfig(lidar=BeamPattern.uniform(16, -25, 5, 0.4))
    plain = render_frame(street, rig, pose, config=base).clouds["lidar_top"].points
    dropped = render_frame(street, rig, pose, config=base.replace(glass_dropout=1.0, range_dropout=0.5,
                                                                  grazing_dropout=0.5)).clouds["lidar_top"].points
    assert 0.3 * len(plain) < len(dropped) < 0.95 * len(plain)
    rows = {r.tobytes(): i for i, r in enumerate(plain)}
    idx = [rows[r.tobytes()] for r in dropped]
    assert (np.diff(idx) > 0).all()
    gained = render_frame(street, rig, pose, config=base.replace(beam_gain_jitter=0.3)).clouds["lidar_top"].points
    np.testing.assert_array_equal(gained[:, :3], plain[:, :3])
    assert not np.array_equal(gained[:, 3], plain[:, 3])


# ----------------------------------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "beams", "lo", "hi"), [
    ("hdl64", 64, -24.9, 2.0), ("hdl32", 32, -30.67, 10.67), ("vlp16", 16, -15.0, 15.0),
    ("os1_64", 64, -16.6, 16.6), ("pandar64", 64, -25.0, 15.0),
])
def test_presets_beams_and_ranges(name, beams, lo, hi):
    p = getattr(BeamPattern, name)()
    e = np.asarray(p.elevations_deg)
    assert p.n_beams == beams and len(np.unique(e)) == beams
    assert e.min() == pytest.approx(lo, abs=1e-3) and e.max() == pytest.approx(hi, abs=1e-3)
    assert (np.diff(e) > 0).all()
    assert name in PRESETS


def test_preset_spacings():
    np.testing.assert_allclose(np.diff(BeamPattern.hdl32().elevations_deg), 1.3335, atol=2e-3)
    np.testing.assert_allclose(np.diff(BeamPattern.vlp16().elevations_deg), 2.0, atol=1e-6)
    np.testing.assert_allclose(np.diff(BeamPattern.os1_64().elevations_deg), 33.2 / 63, atol=2e-3)
    d = np.diff(BeamPattern.hdl64().elevations_deg)  # ascending: the lower block first
    assert np.all(np.abs(d[:31] - 0.518) < 0.01) and np.all(np.abs(d[32:] - 0.333) < 0.01)  # upper block denser
    pe = np.asarray(BeamPattern.pandar64().elevations_deg)
    centre = pe[(pe >= -6.001) & (pe <= 2.001)]
    assert len(centre) == 49
    np.testing.assert_allclose(np.diff(centre), 1 / 6, atol=1e-3)
    wide = BeamPattern.os1_64(vertical_fov_deg=45.0).elevations_deg
    assert wide[0] == pytest.approx(-22.5) and wide[-1] == pytest.approx(22.5)
    assert BeamPattern.os1_64().n_columns == 2048
    assert BeamPattern.hdl64(max_range_m=80.0).max_range_m == 80.0
    with pytest.raises(BadInputError, match="vertical_fov_deg"):
        BeamPattern.os1_64(vertical_fov_deg=0.0)


# ----------------------------------------------------------------------------------------------------------------------
# Domain randomisation
# ----------------------------------------------------------------------------------------------------------------------


def test_randomised_is_deterministic_varied_valid_and_in_range():
    base = SimConfig(keep_depth=True, lidar_patterns={"lidar_rear": BeamPattern.vlp16()})
    a = randomised(base, np.random.default_rng(7))
    assert a == randomised(base, np.random.default_rng(7))
    draws = [randomised(base, np.random.default_rng(s)) for s in range(200)]
    assert len({json.dumps(d.to_dict(), sort_keys=True) for d in draws}) == 200
    presets = {d.lidar for d in draws}
    assert presets == {getattr(BeamPattern, n)() for n in PRESETS}
    hood_on = np.mean([d.hood is not None for d in draws])
    assert abs(hood_on - P_ON["hood"]) < 0.15
    for d in draws:
        assert SimConfig.from_dict(d.to_dict()) == d  # valid, and round-trips through the manifest form
        assert d.keep_depth and d.lidar_patterns == base.lidar_patterns and d.scene == base.scene
        assert d.ego_box_m == base.ego_box_m and d.start_time_ns == base.start_time_ns
        for f in ("exposure_jitter", "white_balance_jitter", "image_noise_std", "range_noise_m", "dropout",
                  "beam_gain_jitter", "intensity_falloff_m"):
            lo, hi = RANGES[f]
            assert lo <= getattr(d, f) <= hi, f
        for f in ("vignetting", "blur_sigma_px", "motion_blur_px", "glass_dropout", "range_dropout",
                  "grazing_dropout"):
            lo, hi = RANGES[f]
            assert getattr(d, f) == 0.0 or lo <= getattr(d, f) <= hi, f
        assert 0.7 <= d.intensity_scale <= 1.3
    for f in ("vignetting", "blur_sigma_px", "glass_dropout"):  # optional effects come out both on and off
        on = np.mean([getattr(d, f) > 0 for d in draws])
        assert abs(on - P_ON[f]) < 0.15, f
    azimuth = np.array([d.camera_trigger == "azimuth" for d in draws])
    rolling = np.array([d.rolling_sweep for d in draws])
    assert abs(azimuth.mean() - P_ON["azimuth_trigger"]) < 0.15 and abs(rolling.mean() - P_ON["rolling_sweep"]) < 0.15
    assert 0.1 < np.mean(azimuth & rolling) < 0.4  # drawn apart: every combination occurs
    with pytest.raises(BadInputError, match="numpy Generator"):
        randomised(base, 7)  # type: ignore[arg-type]


def test_randomised_configs_render(rig):
    """A few drawn configurations render a frame of a (small) rig without errors, each its own way."""
    r = small_rig(rig, 0.2)
    sizes = set()
    for s in range(3):
        cfg = randomised(SimConfig(), np.random.default_rng(s))
        f = next(iter(simulate(r, 1, 4, cfg)))
        sizes.add(len(f.clouds["lidar_top"].points))
        assert all(im.image.shape[2] == 3 for im in f.images.values())
    assert len(sizes) == 3


def test_write_shards_randomises_each_drive(tmp_path, rig):
    r = small_rig(rig, 0.1)
    cfg = SimConfig(lidar=BeamPattern.uniform(8, -20, 5, 2.0))
    write_shards(tmp_path / "dr", r, 2, 5, frames_per_scene=1, config=cfg, randomise=True)
    m = json.loads((tmp_path / "dr" / MANIFEST).read_text())
    assert m["domain_randomisation"] is True and len(m["sequence_configs"]) == 2
    c0, c1 = (SimConfig.from_dict(c) for c in m["sequence_configs"])
    assert c0 == randomised(cfg, np.random.default_rng([5, 0, 23]))
    assert c1 == randomised(cfg, np.random.default_rng([5, 1, 23])) and c0 != c1
    assert m["config"] == cfg.to_dict()
    write_shards(tmp_path / "plain", r, 2, 5, frames_per_scene=1, config=cfg)
    m2 = json.loads((tmp_path / "plain" / MANIFEST).read_text())
    assert "domain_randomisation" not in m2 and "sequence_configs" not in m2
    with pytest.raises(BadInputError, match="randomise"):
        write_shards(tmp_path / "bad", r, 1, 5, randomise=1)  # type: ignore[arg-type]


def test_synthetic_options_pass_randomisation_and_key_the_cache(tmp_path, rig, rigs_dir):
    r = small_rig(rig, 0.1)
    opts = SyntheticOptions(train_frames=2, frames_per_scene=1, domain_randomisation=True)
    assert SyntheticOptions().domain_randomisation is False
    ds = synthetic_frames(r, "train", opts, tmp_path)
    assert len(ds) == 2
    (d,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert json.loads((d / MANIFEST).read_text())["domain_randomisation"] is True
    plain_key = _cache_key(r, 2, 0, asdict_jitter(opts), {})  # the key a render without it has (and had before)
    assert d.name == f"train-{_cache_key(r, 2, 0, asdict_jitter(opts), {'domain_randomisation': True})}"
    assert d.name != f"train-{plain_key}"


# ----------------------------------------------------------------------------------------------------------------------
# Off means off; bad values
# ----------------------------------------------------------------------------------------------------------------------


def test_every_option_off_renders_the_default_bit_for_bit(rig):
    off = SimConfig(vignetting=0.0, blur_sigma_px=0.0, motion_blur_px=1.0, hood=None, glass_dropout=0.0,
                    range_dropout=0.0, grazing_dropout=0.0, beam_gain_jitter=0.0, beam_gain_seed=12345)
    (a,), (b,) = list(simulate(rig, 1, 3)), list(simulate(rig, 1, 3, off))
    for cam in a.images:
        np.testing.assert_array_equal(a.images[cam].image, b.images[cam].image)
    for lid in a.clouds:
        np.testing.assert_array_equal(a.clouds[lid].points, b.clouds[lid].points)
    assert SimConfig().noiseless() == SimConfig(image_noise_std=0.0, exposure_jitter=0.0, white_balance_jitter=0.0,
                                                range_noise_m=0.0, dropout=0.0)


@pytest.mark.parametrize(("field", "value"), [
    ("vignetting", -0.1), ("vignetting", 1.5), ("blur_sigma_px", -1.0), ("blur_sigma_px", 11.0),
    ("motion_blur_px", -2.0), ("motion_blur_px", 51.0), ("glass_dropout", 1.2), ("range_dropout", -0.1),
    ("grazing_dropout", 2.0), ("beam_gain_jitter", -0.5), ("beam_gain_jitter", 1.5), ("beam_gain_seed", -1),
    ("hood", {"height_m": -1.0}), ("hood", {"crown_m": 0.9}), ("hood", {"highlight": 2.0}),
])
def test_bad_values_raise_naming_the_field(field, value):
    with pytest.raises(BadInputError, match=field):
        SimConfig(**{field: value})


def test_hood_masks_cover_the_rendered_hood(rig, street):
    """with_hood_masks: each hooded camera's image_mask, rasterised as the engine does, covers every hood pixel of a
    rendered frame and only a thin margin more; cameras without hood pixels get no mask."""
    import cv2

    from calibbev.engine.visibility import image_mask
    from calibbev.sim.simulate import with_hood_masks

    cfg = SimConfig(hood=HoodConfig()).noiseless()
    masked = with_hood_masks(rig, cfg, margin_px=2)
    hooded = render_frame(street, rig, street.trajectory.pose(0.0), config=cfg)
    plain = render_frame(street, rig, street.trajectory.pose(0.0), config=cfg.replace(hood=None))
    seen = 0
    for cam in rig.cameras:
        hood = (hooded.images[cam.id].image != plain.images[cam.id].image).any(axis=2)
        m = image_mask(masked.sensor(cam.id))
        if m is None:
            assert hood.mean() < 0.002, cam.id  # no mask only where the hood is (almost) not seen
            continue
        seen += 1
        assert m[hood].all(), cam.id
        grown = cv2.dilate(hood.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert not (m & ~grown).any(), cam.id
    assert seen >= 2  # the front and the rear camera at least
    assert with_hood_masks(rig, cfg.replace(hood=None)) == rig
