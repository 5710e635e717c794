"""DGP scene reader: the real DDAD-style test scenes in shared/data/real (frame conventions checked three ways), and
scenes built in tmp_path, broken in every way the reader must name."""

from __future__ import annotations

import datetime as dt
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from calibbev.data.dgp import DgpDatasetSource, DgpSceneSource, dgp_scene_files, parse_dgp_timestamp
from calibbev.data.files import DecodeLimits, read_npz_array
from calibbev.data.frame import FrameSource
from calibbev.data.specs import open_frames
from calibbev.errors import (
    BadInputError,
    CorruptFileError,
    InsufficientDataError,
    LimitExceededError,
    NotFoundError,
    UnsupportedFormatError,
)
from calibbev.geometry import make_se3, matrix_to_quat, quat_to_matrix
from tests.calibbev.data.readers_testlib import in_image, truncate, write_image

SCENES = "dgp_ddad_test_scene"
SIX = ["CAMERA_01", "CAMERA_05", "CAMERA_06", "CAMERA_07", "CAMERA_08", "CAMERA_09"]


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _T(pose: dict) -> np.ndarray:
    q, t = pose["rotation"], pose["translation"]
    return make_se3(quat_to_matrix(np.array([q["qw"], q["qx"], q["qy"], q["qz"]])),
                    np.array([t["x"], t["y"], t["z"]]))


# ----------------------------------------------------------------------------------------------------------------------
# The real scenes
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene02(real_data) -> DgpSceneSource:
    return DgpSceneSource(real_data / SCENES / "scene_02")


@pytest.mark.realdata
def test_real_scene_counts_sizes_and_stamps(scene02, real_data):
    src = scene02
    assert isinstance(src, FrameSource) and len(src) == 3
    assert src.cameras == tuple(SIX) and src.lidars == ("LIDAR",)
    frames = list(src)
    # Read as 100 ns ticks (the µs reading is year 2464, beyond int64 ns): 2019-06-27 and 10 Hz, DDAD's rate.
    assert src.timestamp_source == "dgp_100ns_ticks"
    stamps = [f.timestamp_ns for f in frames]
    assert stamps == [1_561_645_825_002_790_000, 1_561_645_825_101_835_800, 1_561_645_825_202_882_800]
    assert all(90e6 < b - a < 110e6 for a, b in itertools.pairwise(stamps))
    for k, f in enumerate(frames):
        assert f.index == k and f.meta["sample_index"] == k and f.gt_rig is src.rig
        assert sorted(f.images) == SIX and f.meta["missing_cameras"] == []
        for cam, img in f.images.items():
            assert img.image.shape == (1216, 1936, 3)
            # each image keeps its own datum's stamp (here 8-10 ms before the sweep's); the file name is the same
            # number, in the datum's units
            assert -12e6 < img.stamp_ns - f.timestamp_ns < -7e6
            assert img.stamp_ns == int(Path(f.meta["files"][cam]).stem) * 100
        sweep = f.clouds["LIDAR"]
        assert 45_000 < len(sweep) < 52_000 and sweep.stamp_ns == f.timestamp_ns
        raw = np.load(src.scene_dir / f.meta["files"]["LIDAR"], allow_pickle=False)["data"]
        np.testing.assert_array_equal(sweep.points, raw.astype(np.float32))
        assert f.meta["nonfinite_dropped"] == {"LIDAR": 0}
        assert f.meta["dgp_timestamps"]["LIDAR"].startswith("2464-11-12T01:04:")
    s1 = DgpSceneSource(real_data / SCENES / "scene_01")
    assert len(s1) == 3 and s1.cameras == ("CAMERA_01", "CAMERA_05", "CAMERA_06")
    assert s1.rig.sensor_ids == ["LIDAR", "CAMERA_01", "CAMERA_05", "CAMERA_06"]


@pytest.mark.realdata
def test_real_rig_uses_the_vehicle_frame_and_optical_cameras(scene02):
    rig = scene02.rig
    assert rig.base_frame == "base_link" and rig.sensor_ids == ["LIDAR", *SIX]
    assert np.allclose(rig.base_T("LIDAR"), np.eye(4))  # the LiDAR's cloud is in the vehicle frame
    # vehicle_T_camera as given: each optical z axis points where the camera looks, y points down.
    looks = {"CAMERA_01": (1, 0), "CAMERA_05": (0.5, 0.87), "CAMERA_06": (0.5, -0.87),
             "CAMERA_07": (-0.5, 0.87), "CAMERA_08": (-0.5, -0.87), "CAMERA_09": (-1, 0)}
    for cam, (x, y) in looks.items():
        R = rig.base_T(cam)[:3, :3]
        assert R[:, 2] @ [x, y, 0] > 0.95, (cam, R[:, 2])
        assert R[:, 1] @ [0, 0, -1] > 0.99, (cam, R[:, 1])
        i = rig.sensor(cam).intrinsics
        assert (i.width, i.height) == (1936, 1216) and i.distortion_model == "none"
    assert rig.sensor("CAMERA_01").intrinsics.fx == pytest.approx(2181.530254382263)  # the long-focus front camera


@pytest.mark.realdata
def test_real_world_poses_agree_with_the_extrinsics(scene02):
    # Each datum's world pose is world_T_sensor at its own stamp: a camera's equals the LiDAR's (the vehicle's) times
    # vehicle_T_camera, up to ~9 ms of driving. Were the extrinsic camera_T_vehicle, the rotations would differ by
    # tens of degrees.
    for f in scene02:
        w = f.meta["world_T_sensor"]
        for cam in SIX:
            pred = np.asarray(w["LIDAR"]) @ f.gt_rig.base_T(cam)
            got = np.asarray(w[cam])
            assert _rot_deg(pred[:3, :3].T @ got[:3, :3]) < 0.1
            assert np.linalg.norm(pred[:3, 3] - got[:3, 3]) < 0.2


@pytest.mark.realdata
def test_real_projection_lands_in_every_camera_at_plausible_depth(real_data):
    for f in DgpDatasetSource(real_data / SCENES):
        rig = f.gt_rig
        xyz = f.clouds["LIDAR"].xyz.astype(np.float64)
        for cam in rig.cameras:
            i = cam.intrinsics
            T = rig.T(cam.id, "LIDAR")
            uv, inside = in_image(i.K, T, xyz, i.width, i.height)
            # measured 0.108-0.120 (front, long focus) and 0.198-0.267 (the 60° side and rear cameras)
            lo, hi = (0.09, 0.14) if cam.id == "CAMERA_01" else (0.17, 0.30)
            assert lo < inside.mean() < hi, (f.meta["scene_file"], cam.id, inside.mean())
            depth = (xyz @ T[:3, :3].T + T[:3, 3])[:, 2]
            assert 5 < np.median(depth[inside]) < 40
            # The road (vehicle z < 0.3 m: the origin is on the ground) lands below the horizon row, what stands
            # higher than 3 m above it. A wrong direction or axis order breaks both.
            road = inside & (xyz[:, 2] < 0.3) & (depth < 40)
            high = inside & (xyz[:, 2] > 3)
            assert road.sum() > 300 and (uv[road, 1] > i.cy).mean() > 0.99
            assert high.sum() > 300 and (uv[high, 1] < i.cy).mean() > 0.95


@pytest.mark.realdata
def test_real_dataset_through_the_data_spec(real_data):
    files = dgp_scene_files(real_data / SCENES / "scene_dataset_v1.0.json")
    assert [f.parent.name for f in files] == ["scene_01", "scene_02"]  # listed in both splits, read once
    for spec in (f"dgp:{real_data / SCENES}", f"dgp:{real_data / SCENES / 'scene_dataset_v1.0.json'}"):
        ds = open_frames(spec, "test")
        assert len(ds) == 6 and len(open_frames(spec, "train")) == 6
        assert ds[0].meta["scene_file"] != ds[5].meta["scene_file"]
        assert len(ds[5].images) == 6 and len(ds[0].images) == 3
    ds = open_frames(f"dgp:{real_data / SCENES / 'scene_02'}", "val")
    assert len(ds) == 3 and ds[2].gt_rig.sensor_ids == ["LIDAR", *SIX]


# ----------------------------------------------------------------------------------------------------------------------
# Synthetic scenes
# ----------------------------------------------------------------------------------------------------------------------

W, H = 64, 48
CALIB_KEY = "abc123"
# camera -> (vehicle_T_camera rotation columns: optical x, y, z in the vehicle frame), translation
CAMS = {"CAMERA_01": (np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float).T, [1.5, 0.0, 1.5]),
        "CAMERA_05": (np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float).T, [1.0, 0.5, 1.5])}


def _stamp(us: int) -> str:
    s, frac = divmod(us, 1_000_000)
    return dt.datetime.fromtimestamp(s, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S") + f".{frac:06d}Z"


def _pose(R: np.ndarray, t) -> dict:
    w, x, y, z = (float(v) for v in matrix_to_quat(R))
    return {"rotation": {"qw": w, "qx": x, "qy": y, "qz": z}, "translation": dict(zip("xyz", map(float, t),
                                                                                       strict=True))}


def _make_scene(root: Path, n: int = 2, base_us: int = 1_561_645_825_002_790, points: np.ndarray | None = None
                ) -> Path:
    """A scene of ``n`` samples: LIDAR + two cameras, 10 Hz, cameras 9 ms / 12 ms before the sweep."""
    scene = root / "scene_a"
    (scene / "calibration").mkdir(parents=True)
    calib = {"names": ["LIDAR", *CAMS],
             "extrinsics": [_pose(np.eye(3), [0, 0, 0]), *(_pose(R, t) for R, t in CAMS.values())],
             "intrinsics": [{"fx": 0.0, "fy": 0.0, "cx": 0.0, "cy": 0.0, "skew": 0.0},
                            *({"fx": 40.0, "fy": 41.0, "cx": 31.5, "cy": 23.5, "skew": 0.0} for _ in CAMS)]}
    (scene / "calibration" / f"{CALIB_KEY}.json").write_text(json.dumps(calib))
    data, samples = [], []
    rng = np.random.default_rng(0)
    for k in range(n):
        keys = []
        us = base_us + k * 100_000
        pts = points if points is not None else np.column_stack([rng.uniform(5, 30, 300), rng.uniform(-3, 3, 300),
                                                                 rng.uniform(0, 3, 300), rng.uniform(0, 1, 300)])
        (scene / "point_cloud" / "LIDAR").mkdir(parents=True, exist_ok=True)
        np.savez_compressed(scene / "point_cloud" / "LIDAR" / f"{us}.npz", data=pts)
        world = _pose(np.eye(3), [10.0 + k, 0, 0])
        data.append({"key": f"l{k}", "id": {"name": "LIDAR", "timestamp": _stamp(us), "index": "0"},
                     "datum": {"point_cloud": {"filename": f"point_cloud/LIDAR/{us}.npz",
                                               "point_format": ["X", "Y", "Z", "INTENSITY"], "pose": world}}})
        keys.append(f"l{k}")
        for j, cam in enumerate(CAMS):
            cus = us - (9_000 if j == 0 else 12_000)
            write_image(scene / "rgb" / cam / f"{cus}.jpg", W, H, seed=k * 10 + j)
            data.append({"key": f"c{k}{j}", "id": {"name": cam, "timestamp": _stamp(cus)},
                         "datum": {"image": {"filename": f"rgb/{cam}/{cus}.jpg", "width": W, "height": H,
                                             "channels": 3, "pose": world}}})
            keys.append(f"c{k}{j}")
        samples.append({"calibration_key": CALIB_KEY, "datum_keys": keys, "id": {"timestamp": _stamp(us)}})
    (scene / "scene_0123.json").write_text(json.dumps({"name": "synthetic", "samples": samples, "data": data}))
    return scene


def _edit(path: Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def test_synthetic_scene_stamps_rig_and_projection(tmp_path):
    scene = _make_scene(tmp_path)
    src = DgpSceneSource(scene)
    assert len(src) == 2 and src.cameras == tuple(CAMS) and src.timestamp_source == "dgp_timestamp"
    f = src[1]
    us = 1_561_645_825_002_790 + 100_000
    assert f.timestamp_ns == us * 1000
    assert f.images["CAMERA_01"].stamp_ns == (us - 9_000) * 1000
    assert f.images["CAMERA_05"].stamp_ns == (us - 12_000) * 1000
    rig = f.gt_rig
    assert rig.sensor_ids == ["LIDAR", "CAMERA_01", "CAMERA_05"]
    for cam, (R, t) in CAMS.items():
        np.testing.assert_allclose(rig.base_T(cam), make_se3(R, np.array(t)), atol=1e-12)
    # A point 10 m ahead of CAMERA_01 on its axis lands on the principal point; 1 m to the left of it, left of it.
    K = rig.sensor("CAMERA_01").intrinsics.K
    uv, inside = in_image(K, rig.T("CAMERA_01", "LIDAR"), np.array([[11.5, 0, 1.5], [11.5, 1, 1.5]]), W, H)
    np.testing.assert_allclose(uv, [[31.5, 23.5], [31.5 - 4.0, 23.5]], atol=1e-9)
    assert inside.all()
    np.testing.assert_allclose(f.meta["world_T_sensor"]["CAMERA_05"], make_se3(np.eye(3), np.array([11.0, 0, 0])))
    assert f.meta["files"]["CAMERA_05"] == f"rgb/CAMERA_05/{us - 12_000}.jpg"
    assert parse_dgp_timestamp("1970-01-01T00:00:01.5Z", "x") == 1_500_000_000


def test_stamps_beyond_int64_are_read_as_100ns_ticks(tmp_path):
    scene = _make_scene(tmp_path, base_us=15_616_458_250_027_900)  # as the real scenes: year 2464 in µs
    src = DgpSceneSource(scene)
    assert src.timestamp_source == "dgp_100ns_ticks"
    f = src[1]
    assert f.timestamp_ns == (15_616_458_250_027_900 + 100_000) * 100
    assert f.meta["timestamp_source"] == "dgp_100ns_ticks"
    assert f.images["CAMERA_01"].stamp_ns - f.timestamp_ns == -900_000  # 9,000 ticks of 100 ns
    with pytest.raises(LimitExceededError, match="beyond int64"):
        DgpSceneSource(scene, timestamps="proto")
    assert DgpSceneSource(_make_scene(tmp_path / "b"), timestamps="ticks_100ns")[0].timestamp_ns == (
        1_561_645_825_002_790 * 100)


def test_missing_calibration_file(tmp_path):
    scene = _make_scene(tmp_path)
    (scene / "calibration" / f"{CALIB_KEY}.json").unlink()
    with pytest.raises(NotFoundError, match=rf"calibration/{CALIB_KEY}.json"):
        DgpSceneSource(scene)


def test_json_missing_a_key_names_the_file_and_key(tmp_path):
    scene = _make_scene(tmp_path)
    sj = scene / "scene_0123.json"
    _edit(sj, lambda d: d["data"][1]["datum"]["image"].pop("filename"))
    with pytest.raises(CorruptFileError, match=r"scene_0123.json: datum c00 \(CAMERA_01\): missing 'filename'"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "b")
    _edit(scene / "scene_0123.json", lambda d: d["samples"][0].pop("calibration_key"))
    with pytest.raises(CorruptFileError, match=r"scene_0123.json: samples\[0\]: missing 'calibration_key'"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "c")
    _edit(scene / "calibration" / f"{CALIB_KEY}.json", lambda d: d.pop("intrinsics"))
    with pytest.raises(CorruptFileError, match=rf"{CALIB_KEY}.json: missing 'intrinsics'"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "d")
    _edit(scene / "calibration" / f"{CALIB_KEY}.json", lambda d: d["extrinsics"][1]["translation"].pop("y"))
    with pytest.raises(CorruptFileError, match=r"extrinsics\[1\] \(CAMERA_01\).translation: missing 'y'"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "e")
    (scene / "scene_0123.json").write_text('{"samples": [')
    with pytest.raises(CorruptFileError, match=r"scene_0123\.json: not valid JSON"):
        DgpSceneSource(scene)


def test_quaternions_that_are_not_unit_are_refused(tmp_path):
    scene = _make_scene(tmp_path)
    _edit(scene / "calibration" / f"{CALIB_KEY}.json", lambda d: d["extrinsics"][2]["rotation"].update(qw=2.0))
    with pytest.raises(CorruptFileError, match=rf"{CALIB_KEY}.json: extrinsics\[2\] \(CAMERA_05\): bad pose "
                                               r"\(quaternion norm"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "b")
    _edit(scene / "scene_0123.json", lambda d: d["data"][0]["datum"]["point_cloud"]["pose"]["rotation"].update(
        qx=0.5))
    with pytest.raises(CorruptFileError, match=r"scene_0123.json: datum l0 \(LIDAR\).pose: bad pose"):
        DgpSceneSource(scene)


def test_scene_referencing_missing_things(tmp_path):
    scene = _make_scene(tmp_path)
    npz = next((scene / "point_cloud" / "LIDAR").glob("*.npz"))
    npz.unlink()
    src = DgpSceneSource(scene)  # files are read lazily ...
    with pytest.raises(NotFoundError, match=npz.name):  # ... and the missing one is named when its frame is read
        src[0]
    jpg = sorted((scene / "rgb" / "CAMERA_05").glob("*.jpg"))[1]  # sample 1's
    jpg.unlink()
    with pytest.raises(NotFoundError, match=jpg.name):
        src[1]
    scene = _make_scene(tmp_path / "b")
    _edit(scene / "scene_0123.json", lambda d: d["samples"][1]["datum_keys"].append("ghost"))
    with pytest.raises(CorruptFileError, match=r"samples\[1\] refers to datum 'ghost', which is not in 'data'"):
        DgpSceneSource(scene)
    scene = _make_scene(tmp_path / "c")
    _edit(scene / "scene_0123.json", lambda d: d["data"][0]["datum"]["point_cloud"].update(filename="../x.npz"))
    with pytest.raises(CorruptFileError, match="must be a relative path inside"):
        DgpSceneSource(scene)
    with pytest.raises(NotFoundError, match="no scene_"):
        DgpSceneSource(scene / "calibration")


def test_corrupt_npz_and_images(tmp_path):
    scene = _make_scene(tmp_path, n=1)
    npz = next((scene / "point_cloud" / "LIDAR").glob("*.npz"))
    good = npz.read_bytes()
    cases = [
        (b"PK\x03\x04 not really a zip", CorruptFileError, "not a valid .npz"),
        (good[: len(good) // 2], CorruptFileError, "not a valid .npz"),
    ]
    for data, exc, match in cases:
        npz.write_bytes(data)
        with pytest.raises(exc, match=rf"{npz.name}.*{match}"):
            DgpSceneSource(scene)[0]
    np.savez(npz, points=np.zeros((5, 4)))
    with pytest.raises(CorruptFileError, match=rf"{npz.name}: .npz has no array 'data' \(arrays: points\)"):
        DgpSceneSource(scene)[0]
    np.savez(npz, data=np.zeros((5, 3)))
    with pytest.raises(CorruptFileError, match=r"'data' has shape \(5, 3\), point_format \['X', 'Y', 'Z', "
                                                r"'INTENSITY'\] needs \(N, 4\)"):
        DgpSceneSource(scene)[0]
    np.savez(npz, data=np.array([[1, 2, 3, 4]], dtype=object))  # a pickled object array
    with pytest.raises(UnsupportedFormatError, match=r"\[data\]: arrays of dtype object are refused"):
        DgpSceneSource(scene)[0]
    pts = np.column_stack([np.linspace(5, 9, 6), np.zeros(6), np.ones(6), np.ones(6)])
    pts[2, 0] = np.nan
    pts[4, 3] = np.inf
    np.savez(npz, data=pts)
    f = DgpSceneSource(scene)[0]
    assert f.meta["nonfinite_dropped"] == {"LIDAR": 2}
    np.testing.assert_array_equal(f.clouds["LIDAR"].points, np.delete(pts, [2, 4], axis=0).astype(np.float32))
    jpg = next((scene / "rgb" / "CAMERA_01").glob("*.jpg"))
    truncate(jpg)
    with pytest.raises(CorruptFileError, match=rf"{jpg.name}: JPEG is truncated"):
        DgpSceneSource(scene)[0]


def test_npz_members_are_size_checked_before_inflating(tmp_path):
    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, data=np.zeros((100_000, 4)))  # 3.2 MB of zeros in a few kB
    assert path.stat().st_size < 50_000
    with pytest.raises(LimitExceededError, match=r"bomb\.npz: array 'data' is 3200128 bytes uncompressed"):
        read_npz_array(path, "data", DecodeLimits(max_bytes=100_000))
    assert read_npz_array(path, "data").shape == (100_000, 4)
    with pytest.raises(NotFoundError, match=r"nope\.npz"):
        read_npz_array(tmp_path / "nope.npz", "data")


def test_intrinsics_beyond_a_pinhole(tmp_path):
    scene = _make_scene(tmp_path, n=1)
    calib = scene / "calibration" / f"{CALIB_KEY}.json"
    _edit(calib, lambda d: d["intrinsics"][1].update(k1=-0.1, p2=0.001))
    i = DgpSceneSource(scene).rig.sensor("CAMERA_01").intrinsics
    assert i.distortion_model == "plumb_bob" and i.D == [-0.1, 0.0, 0.0, 0.001, 0.0]
    assert DgpSceneSource(scene).rig.sensor("CAMERA_05").intrinsics.distortion_model == "none"
    _edit(calib, lambda d: d["intrinsics"][1].update(fisheye=1))
    with pytest.raises(UnsupportedFormatError, match=r"intrinsics of CAMERA_01: distortion parameters fisheye"):
        DgpSceneSource(scene)
    _edit(calib, lambda d: d["intrinsics"][1].update(fisheye=0, skew=0.5))
    with pytest.raises(UnsupportedFormatError, match=r"skew 0\.5 is not supported"):
        DgpSceneSource(scene)
    _edit(calib, lambda d: d["intrinsics"][1].update(skew=0.0, fx=-3.0))
    with pytest.raises(CorruptFileError, match=r"intrinsics of CAMERA_01: bad intrinsics \(fx"):
        DgpSceneSource(scene)
    _edit(calib, lambda d: (d["intrinsics"][1].update(fx=40.0), d["names"].__setitem__(2, "CAMERA_99")))
    with pytest.raises(CorruptFileError, match="no calibration for sensor 'CAMERA_05'"):
        DgpSceneSource(scene)


def test_selection_datasets_and_arguments(tmp_path):
    scene = _make_scene(tmp_path, n=2)
    src = DgpSceneSource(scene / "scene_0123.json", cameras=["CAMERA_05"])
    f = src[0]
    assert list(f.images) == ["CAMERA_05"] and src.rig.sensor_ids == ["LIDAR", "CAMERA_05"]
    with pytest.raises(NotFoundError, match="no image datums of CAMERA_07"):
        DgpSceneSource(scene, cameras=["CAMERA_07"])
    with pytest.raises(BadInputError, match="timestamps must be"):
        DgpSceneSource(scene, timestamps="seconds")
    (tmp_path / "scene_dataset_v1.0.json").write_text(json.dumps(
        {"scene_splits": {"0": {"filenames": ["scene_a/scene_0123.json"]},
                          "1": {"filenames": ["scene_a/scene_0123.json"]}}}))
    ds = DgpDatasetSource(tmp_path)
    assert len(ds) == 2 and [f.index for f in ds] == [0, 1]
    assert len(open_frames(f"dgp:{tmp_path}", "train")) == 2
    (tmp_path / "scene_dataset_v1.0.json").write_text(json.dumps({"scene_splits": {"0": {"filenames": [
        "scene_a/scene_0123.json", "scene_b/scene_9.json"]}}}))
    with pytest.raises(NotFoundError, match="scene_b"):
        DgpDatasetSource(tmp_path)
    _edit(scene / "scene_0123.json", lambda d: [s.__setitem__("datum_keys", s["datum_keys"][1:])
                                                for s in d["samples"]])
    with pytest.raises(InsufficientDataError, match="no sample has a point cloud"):
        DgpSceneSource(scene)


@pytest.mark.realdata
def test_real_cameras_get_the_vehicles_motion_from_the_datum_poses(scene02):
    """Each camera of a DDAD sample fires ~9 ms before the LiDAR: its motion from the sweep, from the datums' own
    poses through the calibration, is a step along the vehicle's heading (+x: the camera saw the scene from behind
    where the LiDAR did), of 3-5 cm. That is less than half of the vehicle's speed between samples times 9 ms (the
    LiDAR poses of consecutive samples: 12.7 m/s), as measured on this scene (docs/DATA_MCAP.md, "Readers' own
    poses")."""
    from calibbev.data.ego_motion import POSE_KEY, motion_of

    frames = list(scene02)
    lidar_at = [np.asarray(f.meta["world_T_sensor"]["LIDAR"]) for f in frames]
    for k, f in enumerate(frames[:-1]):
        speed = np.linalg.norm(lidar_at[k + 1][:3, 3] - lidar_at[k][:3, 3]) / \
            ((frames[k + 1].timestamp_ns - f.timestamp_ns) * 1e-9)
        for cam in SIX:
            dt = (f.timestamp_ns - f.images[cam].stamp_ns) * 1e-9
            t = motion_of(f.meta, cam)[:3, 3]
            assert dt > 0.005 and 0.02 < t[0] < 0.5 * speed * dt and np.abs(t[1:]).max() < 0.002, (cam, t, speed)
    assert all(POSE_KEY in f.meta for f in frames)


def test_a_datum_without_a_pose_gives_no_motion(tmp_path):
    """The synthetic scene's datums carry poses: each camera's motion is the one they imply; a LiDAR datum without a
    pose leaves the frame without any, a camera without one leaves that camera without."""
    from calibbev.data.ego_motion import POSE_KEY, motion_of

    scene = _make_scene(tmp_path)
    f = DgpSceneSource(scene)[1]
    rig = f.gt_rig
    W = {k: np.asarray(v) for k, v in f.meta["world_T_sensor"].items()}
    for cam in CAMS:  # the vehicle's pose at the camera's stamp against the one at the sweep
        want = np.linalg.inv(W[cam] @ np.linalg.inv(rig.base_T(cam))) @ W["LIDAR"] @ np.linalg.inv(rig.base_T("LIDAR"))
        np.testing.assert_allclose(motion_of(f.meta, cam), want, atol=1e-9)
    path = next(scene.glob("scene_*.json"))
    doc = json.loads(path.read_text())
    for d in doc["data"]:
        if d["id"]["name"] in ("LIDAR", "CAMERA_05"):
            d["datum"][next(iter(d["datum"]))].pop("pose", None)
    path.write_text(json.dumps(doc))
    for g in DgpSceneSource(scene):
        assert POSE_KEY not in g.meta and motion_of(g.meta, "CAMERA_01") is None
