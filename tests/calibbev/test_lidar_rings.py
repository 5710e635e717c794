"""LiDAR edges from any spinning LiDAR (calibbev.edge_align.find_rings / lidar_edges, issue 15 item 3).

- A simulated 64-beam unit with dense centre beams (0.167° apart between +2° and -5.9°, 1-6° apart elsewhere), a
  per-laser elevation smear that varies with azimuth, per-laser azimuth offsets, 10 % of the returns dropped and the
  points shuffled, in front of a box and a pole on a street: with and without its ring field, in the sensor's frame
  and in a frame whose origin is on the ground 1.5 m ahead of it, the rings found are the lasers and every range-jump
  sample lies on the box's or the pole's silhouette. A firing order with dropped returns (``index mod n`` broken)
  and four raster scanners merged in a vehicle frame (no rings at all: the range-image fallback) too.
- The simulator's rings are still the elevation histogram's.
- Every real cloud of ../shared/data/real (skipped when absent) yields a few hundred range-jump samples on the near
  side of a depth jump, and where the set has a calibration, more of them land on image edges at it than at the
  calibration turned by 2°.
- Broken ring fields are refused (LidarSweep, lidar_edges); the MCAP decoder drops the same points from the ring
  field as from the points.
"""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.mcap_decode import CloudLayout, PointField, unpack_points, unpack_points_and_ring
from calibbev.data.preprocess import undistort
from calibbev.edge_align import EdgeConfig, _exp, edge_map, estimate_origin, find_rings, lidar_edges
from calibbev.errors import BadInputError, ShapeError
from calibbev.geometry import project_points

# ----------------------------------------------------------------------------------------------------------------------
# A simulated ring LiDAR and its scene (sensor frame: x forward, z up, the sensor 1.8 m above a flat ground)
# ----------------------------------------------------------------------------------------------------------------------

ELEV_DEG = np.r_[15.0, 11.0, 8.0, 5.0, 3.0, 2.0 - 0.167 * np.arange(48), -7.0, -8.0, -9.0, -10.0, -11.0, -12.0,
                 -13.0, -14.0, -16.0, -19.0, -25.0]  # 64 beams, dense in the centre (Pandar64-like)
HEIGHT = 1.8
BOX_X, BOX_HALF_Y, BOX_TOP = 10.0, 1.0, 0.5  # the face of a box, x = 10, |y| <= 1, from the ground to z = 0.5
POLE_XY, POLE_R, POLE_TOP = np.array([8.0, -5.0]), 0.15, 2.0
WALLS = ((1, 8.0), (1, -12.0), (0, 40.0), (0, -30.0))  # planes (axis, value): a street between buildings
WALL_TOP = 6.0
#: the sensor's position in a vehicle-like frame whose origin is on the ground (the cloud shifted by this)
SENSOR = np.array([-1.5, 0.0, 1.8])
RIGS = Path(__file__).resolve().parents[2] / "rigs"


def cast(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Range along unit rays ``d (N, 3)`` from ``o (3,)`` (sensor frame) to the scene; inf where nothing is hit."""
    t = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (-HEIGHT - o[2]) / d[:, 2]
        t = np.where(tg > 0, tg, t)
        for ax, v in WALLS:
            tw = (v - o[ax]) / d[:, ax]
            t = np.where((tw > 0) & (o[2] + tw * d[:, 2] < WALL_TOP), np.minimum(t, tw), t)
        tb = (BOX_X - o[0]) / d[:, 0]
        yb, zb = o[1] + tb * d[:, 1], o[2] + tb * d[:, 2]
        box = (tb > 0) & (np.abs(yb) <= BOX_HALF_Y) & (zb >= -HEIGHT) & (zb <= BOX_TOP)
        t = np.where(box, np.minimum(t, tb), t)
        c = o[:2] - POLE_XY
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (d[:, 0] * c[0] + d[:, 1] * c[1])
        disc = b * b - 4 * a * (c @ c - POLE_R ** 2)
        tp = (-b - np.sqrt(disc)) / (2 * a)
        zp = o[2] + tp * d[:, 2]
        pole = (disc >= 0) & (tp > 0) & (zp >= -HEIGHT) & (zp <= POLE_TOP)
    return np.where(pole, np.minimum(t, tp), t)


def ring_lidar(seed: int = 0, order: str = "shuffled", drop: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """``(points (P, 4) float32, laser (P,))`` of one sweep: 64 beams x 0.2° columns. Each laser's elevation wanders
    with azimuth (0.06° at its own phase, plus 0.05° shared), its columns are offset by up to 0.1°, ``drop`` of the
    returns are lost and ranges have 1 cm noise. ``order``: ``shuffled`` or ``firing`` (column by column)."""
    rng = np.random.default_rng(seed)
    n = len(ELEV_DEG)
    az = np.radians(np.arange(-180.0, 180.0, 0.2))
    A = az[None, :] + np.radians(rng.uniform(-0.1, 0.1, n))[:, None]
    E = np.radians(ELEV_DEG[:, None] + 0.06 * np.sin(A + rng.uniform(0, 2 * np.pi, n)[:, None]) + 0.05 * np.sin(A))
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).transpose(1, 0, 2).reshape(-1, 3)
    laser = np.tile(np.arange(n), len(az))  # column by column: the firing order
    t = cast(np.zeros(3), d)
    ok = np.flatnonzero(np.isfinite(t) & (t < 100.0) & (rng.random(len(t)) >= drop))
    if order == "shuffled":
        ok = rng.permutation(ok)
    r = t[ok] + rng.normal(0.0, 0.01, len(ok))
    return np.c_[d[ok] * r[:, None], np.full(len(ok), 0.3)].astype(np.float32), laser[ok]


def merged_raster_scanners(seed: int = 0) -> np.ndarray:
    """Four raster scanners (120° each, 48 wavy scan lines) at the corners of a car roof, merged in the vehicle frame
    (origin on the ground, like DDAD's four Luminar-H2): no rings about any point."""
    rng = np.random.default_rng(seed)
    out = []
    for cx, cy, yaw in ((0.8, 0.7, 45.0), (0.8, -0.7, -45.0), (-0.8, 0.7, 135.0), (-0.8, -0.7, -135.0)):
        o = np.array([cx, cy, 0.0])
        az = np.radians(yaw + np.arange(-60.0, 60.0, 0.15))
        lines = np.linspace(-20.0, 4.0, 48)
        A, L = np.meshgrid(az, lines)
        E = np.radians(L + 1.5 * np.sin(3 * A + L))  # scan lines that wave: not rings
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        t = cast(o, d)
        ok = np.isfinite(t) & (t < 100.0) & (rng.random(len(t)) >= 0.05)
        out.append(o + d[ok] * (t[ok] + rng.normal(0.0, 0.01, ok.sum()))[:, None])
    xyz = np.concatenate(out)[rng.permutation(sum(len(x) for x in out))] + SENSOR
    return np.c_[xyz, np.full(len(xyz), 0.3)].astype(np.float32)


def purity(pred: np.ndarray, true: np.ndarray) -> float:
    """Share of the points whose label's most common true label is theirs."""
    _, inv = np.unique(pred, return_inverse=True)
    counts = np.zeros((inv.max() + 1, true.max() + 1), np.int64)
    np.add.at(counts, (inv, true), 1)
    return float(counts.max(1).sum() / len(pred))


def on_contours(xyz: np.ndarray, tol: float = 0.1, box_top: bool = False) -> np.ndarray:
    """Per point (sensor frame): on a vertical edge of the box face, on the pole's surface, or (``box_top``) on the
    top edge of the box face, within ``tol``."""
    on_face = np.abs(xyz[:, 0] - BOX_X) < tol
    edge = on_face & (np.abs(np.abs(xyz[:, 1]) - BOX_HALF_Y) < tol) & (xyz[:, 2] < BOX_TOP + tol)
    if box_top:
        edge |= on_face & (np.abs(xyz[:, 2] - BOX_TOP) < tol) & (np.abs(xyz[:, 1]) < BOX_HALF_Y + tol)
    pole = np.abs(np.hypot(xyz[:, 0] - POLE_XY[0], xyz[:, 1] - POLE_XY[1]) - POLE_R) < tol
    return edge | pole


@pytest.fixture(scope="module")
def shuffled():
    return ring_lidar(0, "shuffled")


@pytest.mark.parametrize("frame", ["sensor", "vehicle"])
@pytest.mark.parametrize("with_ring", [False, True])
def test_rings_are_the_lasers_and_jumps_lie_on_the_silhouettes(shuffled, frame, with_ring):
    pts, laser = shuffled
    shift = SENSOR if frame == "vehicle" else np.zeros(3)
    pts = pts.copy()
    pts[:, :3] += shift.astype(np.float32)
    ring = laser if with_ring else None
    scan = find_rings(pts[:, :3], ring=ring)
    assert scan is not None
    # no clean elevation histogram (the smear is wider than the dense beams' spacing), no scan order: clustering
    assert scan.method == ("ring_field" if with_ring else "sector_clusters")
    np.testing.assert_allclose(scan.origin, shift, atol=0.05)  # estimated for the vehicle frame (measured 0.7 cm)
    assert len(scan.order) >= 0.99 * len(pts)
    truth = laser[scan.order]
    assert purity(scan.ring, truth) >= 0.99  # each ring is one laser (measured 1.000)
    assert purity(truth, scan.ring) >= 0.95  # ... and each laser one ring (0.995: a few break at gaps)
    assert scan.rings == 64
    e = lidar_edges(pts, ring=ring)
    assert e.method == scan.method
    geo = e.xyz[e.kind == 0] - shift
    assert len(geo) >= 150  # 208 measured: both sides of the box for every ring that crosses it, the pole's sides
    assert on_contours(geo).all()
    z_at_box = BOX_X * np.tan(np.radians(ELEV_DEG))
    rings_on_box = int(np.sum((z_at_box >= -HEIGHT + 0.1) & (z_at_box <= BOX_TOP - 0.1)))  # clear of the smear
    for side in (-1, 1):
        hits = (np.abs(geo[:, 0] - BOX_X) < 0.1) & (np.abs(geo[:, 1] - side * BOX_HALF_Y) < 0.1)
        assert hits.sum() >= 0.8 * rings_on_box  # a dropped return next to the edge costs that ring's sample


def test_a_firing_order_with_dropped_returns_is_clustered():
    """Lasers firing in turn, stored column by column, with 10 % of the returns dropped: ``index mod n`` no longer
    gives the laser, elevations are too smeared for the histogram: the sector clusters find the lasers."""
    pts, laser = ring_lidar(1, "firing")
    scan = find_rings(pts[:, :3])
    assert scan is not None and scan.method == "sector_clusters"
    assert purity(scan.ring, laser[scan.order]) >= 0.99
    e = lidar_edges(pts)
    geo = e.xyz[e.kind == 0]
    assert len(geo) >= 150 and on_contours(geo).all()


def test_merged_raster_scanners_fall_back_to_a_range_image():
    """No rings about any point: a spherical range image about an estimated viewpoint still yields depth-jump
    samples, on the near side and on the silhouettes."""
    pts = merged_raster_scanners()
    assert find_rings(pts[:, :3]) is None
    e = lidar_edges(pts)
    assert e.method == "range_image" and e.rings == 0
    assert np.hypot(*(e.origin[:2] - SENSOR[:2])) < 3.0 and 0.5 < e.origin[2] < 4.5  # above the ground, near the car
    geo = e.xyz[e.kind == 0] - SENSOR
    assert len(geo) >= 100
    # 94 % measured: returns one scanner sees past the box's edge, inside the silhouette seen from the viewpoint,
    # partly survive where the other scanners' returns on the box are sparse
    assert on_contours(geo, tol=0.15, box_top=True).mean() >= 0.9
    assert near_side_share(pts[:, :3], e) >= 0.95


def test_a_cloud_about_its_sensor_is_not_moved():
    pts, _ = ring_lidar(2, "shuffled")
    assert np.array_equal(find_rings(pts[:, :3]).origin, np.zeros(3))
    assert estimate_origin(pts[:, :3].astype(np.float64)) is not None  # the search itself would agree ...
    np.testing.assert_allclose(estimate_origin(pts[:, :3].astype(np.float64)), np.zeros(3), atol=0.05)
    given = np.array([0.0, 0.0, 0.1])
    assert np.array_equal(lidar_edges(pts, origin=given).origin, given)  # ... and a given origin is used as given


def test_the_simulators_rings_are_still_the_elevation_histograms(rigs_dir):
    from calibbev.rig import Rig
    from calibbev.sim.simulate import simulate

    truth = Rig.load(rigs_dir / "synthetic_surround6.json")
    f = next(iter(simulate(truth, 1, 777)))
    e = lidar_edges(f.clouds["lidar_top"].points)
    assert e.method == "elevation_histogram" and e.rings == 32 and np.array_equal(e.origin, np.zeros(3))
    assert (e.kind == 0).sum() > 300


# ----------------------------------------------------------------------------------------------------------------------
# Broken inputs, and the decoder's ring field
# ----------------------------------------------------------------------------------------------------------------------


def test_broken_ring_fields_are_refused():
    pts, laser = ring_lidar(3, "shuffled")
    with pytest.raises(ShapeError, match="one index per point"):
        lidar_edges(pts, ring=laser[:-1])
    with pytest.raises(BadInputError, match=">= 0"):
        lidar_edges(pts, ring=laser - 1)
    with pytest.raises(BadInputError, match="whole numbers"):
        lidar_edges(pts, ring=laser + 0.5)
    with pytest.raises(BadInputError, match="origin"):
        lidar_edges(pts, origin=np.zeros(2))
    with pytest.raises(ShapeError, match="ring must be"):
        LidarSweep(pts, 0, ring=laser[:-1])
    with pytest.raises(ShapeError, match="integer"):
        LidarSweep(pts, 0, ring=laser.astype(np.float32))
    with pytest.raises(BadInputError, match=">= 0"):
        LidarSweep(pts, 0, ring=laser - 1)
    sweep = LidarSweep(pts, 0, ring=laser.astype(np.uint16))
    assert lidar_edges(sweep.points, ring=sweep.ring).method == "ring_field"


def test_a_ring_field_that_is_no_ring_index_is_not_used():
    pts, _ = ring_lidar(4, "shuffled")
    e = lidar_edges(pts, ring=np.zeros(len(pts), np.int64))  # a driver writing 0 for every point
    assert e.method == "sector_clusters"


def _packed(big_endian: bool = False) -> tuple[bytes, CloudLayout, np.ndarray]:
    """An organised 2 x 6 cloud with padding, a NaN point, two "no return" points at the origin and a u16 ring."""
    order = ">" if big_endian else "<"
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"], "formats": [order + "f4"] * 4 + [order + "u2"],
                   "offsets": [0, 4, 8, 16, 20], "itemsize": 24})
    rec = np.zeros(12, dt)
    rec["x"], rec["y"], rec["z"] = np.arange(12) + 1.0, 1.0, 2.0
    rec["intensity"] = 0.5
    rec["ring"] = np.arange(12) % 4 + 7
    rec["x"][3] = np.nan
    for i in (5, 8):
        rec["x"][i] = rec["y"][i] = rec["z"][i] = 0.0
    fields = tuple(PointField(n, dt.fields[n][1], "f4" if n != "ring" else "u2") for n in dt.names)
    layout = CloudLayout(fields, 24, width=6, height=2, row_step=6 * 24, big_endian=big_endian)
    keep = np.ones(12, bool)
    keep[[3, 5, 8]] = False
    return rec.tobytes(), layout, (np.arange(12) % 4 + 7)[keep]


@pytest.mark.parametrize("big_endian", [False, True])
def test_the_decoder_drops_the_same_points_from_the_ring_field(big_endian):
    data, layout, ring_kept = _packed(big_endian)
    pts, ring, n_nonfinite, n_origin = unpack_points_and_ring(data, layout)
    ref, _, _ = unpack_points(data, layout)
    np.testing.assert_array_equal(pts, ref)
    assert (n_nonfinite, n_origin) == (1, 2)
    assert ring is not None and ring.dtype == np.int32
    np.testing.assert_array_equal(ring, ring_kept)
    LidarSweep(pts, 0, ring=ring)  # a valid sweep
    keep_origin, ring_all, _, _ = unpack_points_and_ring(data, layout, drop_origin=False)
    assert len(ring_all) == len(keep_origin) == 11


def test_the_decoder_ignores_a_ring_field_that_is_no_ring_index():
    data, layout, _ = _packed()
    signed = tuple(PointField(f.name, f.offset, "i2") if f.name == "ring" else f for f in layout.fields)
    neg = bytearray(data)
    neg[20:22] = np.int16(-1).tobytes()
    pts, ring, _, _ = unpack_points_and_ring(bytes(neg), CloudLayout(signed, 24, 6, 2, 6 * 24))
    assert ring is None and len(pts) == 9
    no_ring = tuple(f for f in layout.fields if f.name != "ring")
    assert unpack_points_and_ring(data, CloudLayout(no_ring, 24, 6, 2, 6 * 24))[1] is None


# ----------------------------------------------------------------------------------------------------------------------
# Real clouds (../shared/data/real)
# ----------------------------------------------------------------------------------------------------------------------


def near_side_share(xyz: np.ndarray, e, max_deg: float = 1.0, at_most: int = 2000) -> float:
    """Share of the range-jump samples (``at_most`` of them, strided) on the near side of a depth jump: among the
    returns within ``max_deg`` of the sample's direction (about the viewpoint ``e.origin``), one is at the sample's
    range and one is a jump farther."""
    cfg = EdgeConfig()
    rel = np.asarray(xyz, np.float64) - e.origin
    r = np.linalg.norm(rel, axis=1)
    rel, r = rel[r > cfg.min_range_m], r[r > cfg.min_range_m]
    s = e.xyz[e.kind == 0] - e.origin
    s = s[:: max(1, len(s) // at_most)]
    rs = np.linalg.norm(s, axis=1)
    tree = cKDTree(rel / r[:, None])
    ok = 0
    for k, nb in enumerate(tree.query_ball_point(s / rs[:, None], 2 * np.sin(np.radians(max_deg) / 2))):
        rn = r[nb]
        near = np.any(np.abs(rn - rs[k]) <= 0.02 * rs[k] + 0.05)
        far = np.any(rn - rs[k] > max(cfg.jump_abs_m, cfg.jump_rel * rs[k]) - 0.05)
        ok += bool(near and far)
    return ok / max(len(s), 1)


def _kitti_raw(real):
    from calibbev.data.kitti_raw import KittiRawSource

    src = KittiRawSource(real / "kitti_raw_2011_09_26_seq")
    return [(f, None) for f in (src[i] for i in (0, 13, 26, 39))]


def _kitti_object(real):
    from calibbev.data.kitti import KittiObjectSource

    return [(f, None) for f in KittiObjectSource(real / "kitti_object_openpcdet_pr653", "training")]


def _nuscenes(real):
    from calibbev.rig import Rig

    d = real / "nuscenes_mmdet3d_demo"
    rig = Rig.load(RIGS / "nuscenes_n015.json")
    raw = np.fromfile(glob.glob(str(d / "*__LIDAR_TOP__*.pcd.bin"))[0], np.float32).reshape(-1, 5)
    images = {c.id: CameraImage(cv2.cvtColor(cv2.imread(glob.glob(str(d / f"*__{c.id}__*.jpg"))[0]),
                                             cv2.COLOR_BGR2RGB), 0) for c in rig.cameras}
    frame = Frame(0, images, {rig.lidars[0].id: LidarSweep(raw[:, :4].copy(), 0)}, gt_rig=rig)
    return [(frame, None), (frame, raw[:, 4].astype(np.int64))]  # stored order (firing columns), its ring column


def _dgp(scene):
    def load(real):
        from calibbev.data.dgp import DgpSceneSource

        return [(f, None) for f in DgpSceneSource(real / "dgp_ddad_test_scene" / scene)]
    return load


def _opencalib(real):
    from calibbev.data.opencalib import OpenCalibSource

    frames = list(OpenCalibSource(real / "opencalib_samples"))
    return [(f, None) for f in frames] + [(f, f.meta["point_fields"]["lidar"]["ring"]) for f in frames
                                          if "ring" in f.meta["point_fields"]["lidar"]]


def _ouster(real):
    from calibbev.data.mcap_frames import McapFrameSource

    p = real / "ouster_os1_mcap_pointcloudset" / "test.mcap"
    if not p.exists():
        pytest.skip(f"{p} is absent")
    frames = list(McapFrameSource(p))  # a LiDAR-only rig drafted from the log
    for f in frames:  # the MCAP frame pass fills the sweep's ring from the PointCloud2 ``ring`` field
        sweep = f.clouds["os1_cloud_node"]
        assert sweep.ring is not None and len(sweep.ring) == len(sweep) and sweep.ring.max() == 63
    return [(f, f.clouds["os1_cloud_node"].ring) for f in frames] + [(f, None) for f in frames]


REAL_SETS = {"kitti_raw": _kitti_raw, "kitti_object": _kitti_object, "nuscenes": _nuscenes,
             "dgp_scene_01": _dgp("scene_01"), "dgp_scene_02": _dgp("scene_02"), "opencalib": _opencalib,
             "ouster_mcap": _ouster}
#: 2° turns about each axis of the LiDAR, both ways
TURNS = [_exp(np.r_[np.eye(3)[a] * s * np.radians(2.0), 0.0, 0.0, 0.0]) for a in range(3) for s in (-1.0, 1.0)]


def _share_on_edges(frames_edges: list, T_offsets: list[np.ndarray], px: float = 1.5) -> np.ndarray:
    """For each offset ``T`` (applied to the LiDAR points before the calibration): the share of the range-jump
    samples in view that land within ``px`` of a Canny edge, over every frame and camera. Cameras whose edge map has
    edges on less than 1 % of its pixels are left out (two OpenCalib images: the median-based thresholds find almost
    none there, and no alignment shows on them)."""
    hit, tot = np.zeros(len(T_offsets)), np.zeros(len(T_offsets))
    for f, e in frames_edges:
        lid = f.gt_rig.lidars[0].id
        geo = e.xyz[e.kind == 0]
        for c in f.gt_rig.cameras:
            if c.id not in f.images:
                continue
            im = f.images[c.id].image
            m = edge_map(undistort(im, c.intrinsics) if c.intrinsics.is_distorted else im)
            if (m.dist == 0).mean() < 0.01:
                continue
            H, W = m.shape
            for k, dT in enumerate(T_offsets):
                uv, depth, front = project_points(c.intrinsics.K, f.gt_rig.T(c.id, lid) @ dT, geo)
                ok = front & (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= W - 1) & \
                    (uv[:, 1] <= H - 1)
                u, v = np.round(uv[ok]).astype(int).T
                hit[k] += (m.dist[v, u] <= px).sum()
                tot[k] += ok.sum()
    return hit / np.maximum(tot, 1)


@pytest.mark.realdata
@pytest.mark.parametrize("name", list(REAL_SETS))
def test_every_real_cloud_yields_near_side_contour_samples(real_data, name):
    loaded = REAL_SETS[name](real_data)
    frames_edges = []
    for f, ring in loaded:
        lid = f.gt_rig.lidars[0].id if f.gt_rig is not None else next(iter(f.clouds))
        pts = f.clouds[lid].points
        e = lidar_edges(pts, ring=ring)
        n = int((e.kind == 0).sum())
        near = near_side_share(pts[:, :3], e)
        print(f"{name}: {len(pts)} points, {e.method}, {e.rings} rings, {n} range-jump samples ({near:.3f} on the "
              f"near side), origin {np.round(e.origin, 2).tolist()}")
        assert n >= 300, (e.method, n)
        assert e.method == "ring_field" if ring is not None else e.method != "ring_field"
        assert near >= 0.95
        if ring is None:
            frames_edges.append((f, e))
    if loaded[0][0].gt_rig is not None and loaded[0][0].gt_rig.cameras:
        share = _share_on_edges(frames_edges, [np.eye(4), *TURNS])
        print(f"{name}: on image edges at the calibration {share[0]:.3f}, turned by 2° {np.round(share[1:], 3)}")
        assert share[0] > share[1:].mean(), share  # the samples are contours the images see


@pytest.mark.realdata
def test_a_shuffled_real_cloud_still_yields_its_contours(real_data):
    """KITTI's HDL-64E rows, shuffled: no stored order to use, smeared rings: the sector clusters (with the
    continuity check against lasers whose beams cross at near range) still give contours the image sees."""
    loaded = _kitti_raw(real_data)
    frames_edges = []
    for f, _ in loaded:
        pts = f.clouds["velodyne"].points
        pts = pts[np.random.default_rng(0).permutation(len(pts))]
        e = lidar_edges(pts)
        assert e.method == "sector_clusters" and (e.kind == 0).sum() >= 300
        assert near_side_share(pts[:, :3], e) >= 0.95
        frames_edges.append((f, e))
    share = _share_on_edges(frames_edges, [np.eye(4), *TURNS])
    assert share[0] > share[1:].max(), share
