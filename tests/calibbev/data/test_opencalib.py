"""OpenCalib reader: the tool's real samples in shared/data/real (extrinsic direction and distortion checked by
projection), the PCD field decoding it relies on, and broken sample folders built in tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibbev.data.files import DecodeLimits, decode_pcd_bytes, decode_pcd_fields, decode_pcd_with_fields
from calibbev.data.frame import FrameSource
from calibbev.data.opencalib import OpenCalibSource, read_auto_calib
from calibbev.data.specs import open_frames
from calibbev.errors import BadInputError, CorruptFileError, LimitExceededError, NotFoundError
from tests.calibbev.data.readers_testlib import optical_T_forward, pcd_bytes, ring_cloud, truncate, write_image

SAMPLES = "opencalib_samples"


def _project(rig, xyz: np.ndarray, T: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tool's projection: ``T @ X`` into the camera, then OpenCV's distorted pinhole (K, D) onto the raw image.
    Returns ``(uv of the points in front, the in-front mask, inside mask over those)``."""
    cam = rig.sensor("camera")
    i = cam.intrinsics
    T = rig.T("camera", "lidar") if T is None else T
    pc = xyz @ T[:3, :3].T + T[:3, 3]
    front = pc[:, 2] > 0.5
    uv, _ = cv2.projectPoints(pc[front], np.zeros(3), np.zeros(3), i.K, np.asarray(i.D, dtype=np.float64))
    uv = uv[:, 0]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < i.width) & (uv[:, 1] >= 0) & (uv[:, 1] < i.height)
    return uv, front, inside


# ----------------------------------------------------------------------------------------------------------------------
# The real samples
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def samples(real_data) -> OpenCalibSource:
    return OpenCalibSource(real_data / SAMPLES)


@pytest.mark.realdata
def test_real_samples_counts_sizes_fields_and_stamps(samples, real_data):
    src = samples
    assert isinstance(src, FrameSource) and len(src) == 4
    assert [i.split("/")[-2] for i in src.frame_ids] == ["1", "2", "3", "data"]
    frames = list(src)
    sizes = [len(f.clouds["lidar"]) for f in frames]
    assert sizes == [101_340, 98_805, 85_546, 78_238]
    for f in frames:
        assert f.images["camera"].image.shape == (1200, 1920, 3)  # all four, though SOURCE.md says 1080 for some
        assert f.gt_rig.sensor_ids == ["lidar", "camera"] and f.meta["nonfinite_dropped"] == {"lidar": 0}
        assert f.gt_rig.sensor("camera").intrinsics.distortion_model == "plumb_bob"
        assert np.array_equal(f.gt_rig.base_T("lidar"), np.eye(4))
    # The three CalibAnything sweeps carry ring and per-point time (absolute seconds): stamped by the sweep start.
    for f, t0 in zip(frames[:3], (1_678_066_887.7009459, 1_678_067_032.7996197, 1_605_333_546.7827358), strict=True):
        pf = f.meta["point_fields"]["lidar"]
        assert set(pf) == {"ring", "time"} and f.meta["timestamp_source"] == "pcd_point_time"
        assert pf["ring"].dtype == np.uint16 and pf["ring"].shape == (len(f.clouds["lidar"]),)
        assert set(np.unique(pf["ring"])) == set(range(64))
        assert abs(f.timestamp_ns / 1e9 - t0) < 1e-6 and f.images["camera"].stamp_ns == f.timestamp_ns
        assert -1e-6 < pf["time"].min() < 1e-6 and 0.098 < pf["time"].max() < 0.103  # one 10 Hz revolution
    raw = (real_data / SAMPLES / "lidar2camera/auto_calib_v2.0/data/ours/1/calib.pcd").read_bytes()
    fields = decode_pcd_fields(raw, "calib.pcd")
    np.testing.assert_array_equal(frames[0].meta["point_fields"]["lidar"]["ring"], fields["ring"])
    np.testing.assert_allclose(frames[0].meta["point_fields"]["lidar"]["time"] + frames[0].timestamp_ns / 1e9,
                               fields["timestamp"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(frames[0].clouds["lidar"].points, decode_pcd_bytes(raw, "calib.pcd").points)
    # The manual sample: x y z intensity only, so no point fields and a nominal stamp; its intrinsic file declares
    # 1920x1080 for the 1920x1200 image.
    m = frames[3]
    assert m.meta["layout"] == "manual_calib" and m.meta["point_fields"] == {"lidar": {}}
    assert m.meta["timestamp_source"] == "nominal_10hz" and m.timestamp_ns == 300_000_000
    assert m.meta["declared_image_size"] == [1920, 1080]
    assert m.gt_rig.metadata["sensor_names"] == {"lidar": "top_center_lidar", "camera": "center_camera"}
    assert frames[0].gt_rig == frames[1].gt_rig != frames[2].gt_rig  # frames 1 and 2 share a calib.txt


@pytest.mark.realdata
def test_real_extrinsic_is_lidar_to_camera(samples):
    for f in samples:
        rig = f.gt_rig
        xyz = f.clouds["lidar"].xyz.astype(np.float64)
        # The camera looks along the LiDAR's +x, with its y axis down.
        R = rig.base_T("camera")[:3, :3]
        assert R[:, 2] @ [1, 0, 0] > 0.99 and R[:, 1] @ [0, 0, -1] > 0.99
        uv, front, inside = _project(rig, xyz)
        # measured 0.112-0.127 of each sweep in the image with T, 0.078-0.092 with inv(T)
        assert 0.10 < inside.sum() / len(xyz) < 0.14, f.meta["frame_id"]
        _, _, inside_inv = _project(rig, xyz, np.linalg.inv(rig.T("camera", "lidar")))
        assert inside_inv.sum() < 0.8 * inside.sum()
        # The road ahead (5-30 m, within 3 m of the axis, at the lowest heights there) lands below the horizon row:
        # some 2,000 points with T, none at all with its inverse.
        box = (xyz[:, 0] > 5) & (xyz[:, 0] < 30) & (np.abs(xyz[:, 1]) < 3)
        z_ground = np.percentile(xyz[box, 2], 10)
        P = xyz[front][inside]
        road = (P[:, 0] > 5) & (P[:, 0] < 30) & (np.abs(P[:, 1]) < 3) & (P[:, 2] < z_ground + 0.2)
        assert road.sum() > 1000 and (uv[inside][road, 1] > rig.sensor("camera").intrinsics.cy).all()
        depth = (P @ rig.T("camera", "lidar")[:3, :3].T + rig.T("camera", "lidar")[:3, 3])[:, 2]
        assert 10 < np.median(depth) < 40


@pytest.mark.realdata
def test_real_samples_through_the_data_spec(real_data):
    ds = open_frames(f"opencalib:{real_data / SAMPLES}", "test")
    assert len(ds) == 4 == len(open_frames(f"opencalib:{real_data / SAMPLES}", "train"))
    assert ds[3].gt_rig is not None and "ring" in ds[0].meta["point_fields"]["lidar"]


# ----------------------------------------------------------------------------------------------------------------------
# PCD fields (files.py)
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_fields_are_decoded_aligned_with_the_cloud(mode):
    rec = ring_cloud(50)
    rec["x"][[4, 9]] = np.nan
    rec["intensity"][20] = np.inf
    data = pcd_bytes(rec, mode)
    fields = decode_pcd_fields(data, "c.pcd")
    assert list(fields) == ["x", "y", "z", "intensity", "ring", "timestamp"]
    assert fields["ring"].dtype == np.uint16 and fields["timestamp"].dtype == np.float64
    np.testing.assert_array_equal(fields["ring"], rec["ring"])
    np.testing.assert_array_equal(fields["timestamp"], rec["timestamp"])
    cloud, kept = decode_pcd_with_fields(data, "c.pcd", on_nonfinite="drop")
    ref = decode_pcd_bytes(data, "c.pcd", on_nonfinite="drop")
    np.testing.assert_array_equal(cloud.points, ref.points)
    assert cloud.n_nonfinite == ref.n_nonfinite == 3 and cloud.fmt == f"pcd-{mode}"
    keep = np.setdiff1d(np.arange(50), [4, 9, 20])
    np.testing.assert_array_equal(kept["ring"], rec["ring"][keep])
    np.testing.assert_array_equal(kept["timestamp"], rec["timestamp"][keep])
    with pytest.raises(BadInputError, match="3 of 50 points"):
        decode_pcd_with_fields(data, "c.pcd")
    with pytest.raises(LimitExceededError, match=r"c\.pcd: 50 points, the limit is 49"):
        decode_pcd_fields(data, "c.pcd", DecodeLimits(max_points=49))


def test_pcd_fields_of_broken_files():
    data = pcd_bytes(ring_cloud(30), "binary_compressed")
    with pytest.raises(CorruptFileError, match=r"c\.pcd: PCD binary_compressed data is truncated"):
        decode_pcd_fields(data[:-40], "c.pcd")
    data = pcd_bytes(ring_cloud(30), "binary")
    with pytest.raises(CorruptFileError, match=r"c.pcd: PCD header says 30 points"):
        decode_pcd_fields(data[:-5], "c.pcd")
    no_z = pcd_bytes(ring_cloud(5)[["x", "y", "intensity"]].copy(), "ascii")
    with pytest.raises(CorruptFileError, match="has no 'z' field"):
        decode_pcd_with_fields(no_z, "c.pcd")
    with pytest.raises(CorruptFileError, match="empty file"):
        decode_pcd_fields(b"", "c.pcd")


# ----------------------------------------------------------------------------------------------------------------------
# Synthetic sample folders
# ----------------------------------------------------------------------------------------------------------------------

W, H = 64, 48
K = [[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]


def _t_line(T: np.ndarray) -> str:
    return "T: " + " ".join(f"{v:.9g}" for v in T[:3].ravel()) + "\n"


def _auto_frame(folder: Path, seed: int = 0, T: np.ndarray | None = None, mode: str = "binary_compressed") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / "calib.png", W, H, seed)
    (folder / "calib.pcd").write_bytes(pcd_bytes(ring_cloud(200, seed), mode))
    T = optical_T_forward() if T is None else T
    (folder / "calib.txt").write_text("K: " + " ".join(str(v) for v in np.ravel(K)) + "\nD: -0.1 0.05 0.001 0.002\n"
                                      + _t_line(T))
    return folder


def _manual_frame(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / "0.jpg", W, H)
    rec = ring_cloud(100)[["x", "y", "z", "intensity"]].copy()
    (folder / "0.pcd").write_bytes(pcd_bytes(rec, "ascii"))
    (folder / "cam-intrinsic.json").write_text(json.dumps({"cam-intrinsic": {
        "sensor_name": "cam", "param": {"img_dist_w": W, "img_dist_h": H,
                                        "cam_K": {"rows": 3, "cols": 3, "data": K},
                                        "cam_dist": {"rows": 1, "cols": 4, "data": [[0.0, 0.0, 0.0, 0.0]]}}}}))
    (folder / "lid-to-cam-extrinsic.json").write_text(json.dumps({"lid-to-cam-extrinsic": {
        "sensor_name": "lid", "target_sensor_name": "cam",
        "param": {"sensor_calib": {"rows": 4, "cols": 4, "data": optical_T_forward().tolist()}}}}))
    return folder


def test_synthetic_layouts(tmp_path):
    T = optical_T_forward()
    T[:3, 3] = [0.1, -0.2, -0.5]
    _auto_frame(tmp_path / "auto" / "1", T=T)
    _manual_frame(tmp_path / "manual")
    src = OpenCalibSource(tmp_path)
    assert src.frame_ids == ["auto/1/calib", "manual/0"]
    a, m = list(src)
    np.testing.assert_allclose(a.gt_rig.T("camera", "lidar"), T, atol=1e-12)  # the file's T is camera_T_lidar
    i = a.gt_rig.sensor("camera").intrinsics
    assert i.distortion_model == "plumb_bob" and i.D == [-0.1, 0.05, 0.001, 0.002]
    assert m.gt_rig.sensor("camera").intrinsics.distortion_model == "none"  # all-zero cam_dist
    assert m.gt_rig.metadata["sensor_names"] == {"lidar": "lid", "camera": "cam"}
    assert a.meta["timestamp_source"] == "pcd_point_time" and m.meta["timestamp_source"] == "nominal_10hz"
    assert m.timestamp_ns == 100_000_000 and "declared_image_size" not in m.meta
    rec = ring_cloud(200, 0)
    assert a.timestamp_ns == round(rec["timestamp"].min() * 1e9)
    np.testing.assert_array_equal(a.meta["point_fields"]["lidar"]["ring"], rec["ring"])
    # A point on the LiDAR's x axis 10 m ahead: camera at -T's offset; projected with K (D is ~0 near the centre).
    uv, _, inside = _project(m.gt_rig, np.array([[10.0, 0, 0]]))
    np.testing.assert_allclose(uv, [[31.5, 23.5]], atol=1e-9)
    assert inside.all()


def test_a_3x4_projection_k_folds_its_baseline_into_the_pose(tmp_path):
    folder = _auto_frame(tmp_path / "kitti_style")
    P = np.array(K) @ np.array([[1.0, 0, 0, 0.06], [0, 1, 0, 0], [0, 0, 1, 0]])
    (folder / "calib.txt").write_text("K: " + " ".join(str(v) for v in P.ravel()) + "\n" + _t_line(optical_T_forward()))
    cal = read_auto_calib(folder / "calib.txt")
    np.testing.assert_allclose(cal.K, K)
    np.testing.assert_allclose(cal.camera_T_lidar[:3, 3], [0.06, 0, 0])
    X = np.array([3.0, 1.0, 0.5, 1.0])
    uvw = P @ optical_T_forward() @ X
    f = OpenCalibSource(folder)[0]
    uv, _, _ = _project(f.gt_rig, X[None, :3])
    np.testing.assert_allclose(uv[0], uvw[:2] / uvw[2], atol=1e-9)


def test_missing_calibration_files(tmp_path):
    folder = _auto_frame(tmp_path / "a")
    (folder / "calib.txt").unlink()
    with pytest.raises(NotFoundError, match=r"calibration file not found: .*a/calib\.txt"):
        OpenCalibSource(tmp_path / "a")
    folder = _manual_frame(tmp_path / "m")
    (folder / "lid-to-cam-extrinsic.json").unlink()
    with pytest.raises(NotFoundError, match=r"extrinsic file \(\*-extrinsic\.json\) not found in .*/m"):
        OpenCalibSource(folder)
    folder = _manual_frame(tmp_path / "m2")
    (folder / "0.jpg").unlink()
    with pytest.raises(NotFoundError, match=r"0\.pcd: no image beside it"):
        OpenCalibSource(folder)
    with pytest.raises(NotFoundError, match="OpenCalib data not found"):
        OpenCalibSource(tmp_path / "nothing")


def test_broken_calibration_files(tmp_path):
    folder = _auto_frame(tmp_path / "a")
    calib = folder / "calib.txt"
    good = calib.read_text()
    for text, match in [
        (good.replace("D: -0.1 0.05 0.001 0.002", "D: -0.1 0.05 0.001"), r"calib\.txt: D has 3 values"),
        (good.replace("K: ", "K: 1 "), r"calib\.txt: K has 10 values"),
        (good.split("T:")[0], r"calib\.txt: missing T:"),
        (good.replace("T: 0", "T: zero"), r"calib\.txt:3: non-numeric value in T"),
        (good + "R: 1 0 0\n", r"calib\.txt:4: expected 'K:', 'D:' or 'T:'"),
        (good.replace(_t_line(optical_T_forward()), _t_line(2 * optical_T_forward())),
         r"calib\.txt: the extrinsic's rotation is not orthonormal"),
    ]:
        calib.write_text(text)
        with pytest.raises(CorruptFileError, match=match):
            OpenCalibSource(folder)
    folder = _manual_frame(tmp_path / "m")
    intr, extr = folder / "cam-intrinsic.json", folder / "lid-to-cam-extrinsic.json"
    doc = json.loads(intr.read_text())
    del doc["cam-intrinsic"]["param"]["cam_K"]
    intr.write_text(json.dumps(doc))
    with pytest.raises(CorruptFileError, match=r"cam-intrinsic\.json: cam-intrinsic\.param: missing 'cam_K'"):
        OpenCalibSource(folder)
    _manual_frame(tmp_path / "m")
    doc = json.loads(extr.read_text())
    doc["lid-to-cam-extrinsic"]["param"]["sensor_calib"]["data"][3] = [0, 0, 1, 1]
    extr.write_text(json.dumps(doc))
    with pytest.raises(CorruptFileError, match=r"extrinsic\.json.*last row must be 0 0 0 1"):
        OpenCalibSource(folder)
    _manual_frame(tmp_path / "m")
    doc = json.loads(extr.read_text())
    doc["lid-to-cam-extrinsic"]["target_sensor_name"] = "other_cam"
    extr.write_text(json.dumps(doc))
    with pytest.raises(CorruptFileError, match=r"maps into 'other_cam', but cam-intrinsic\.json is for 'cam'"):
        OpenCalibSource(folder)
    extr.write_text("{not json")
    with pytest.raises(CorruptFileError, match=r"extrinsic\.json: not valid JSON"):
        OpenCalibSource(folder)
    _manual_frame(tmp_path / "m")
    (folder / "b-intrinsic.json").write_text(intr.read_text())
    with pytest.raises(BadInputError, match="several intrinsic files"):
        OpenCalibSource(folder)


def test_corrupt_pcd_and_image_are_refused_when_read(tmp_path):
    folder = _auto_frame(tmp_path / "a")
    src = OpenCalibSource(folder)
    pcd = folder / "calib.pcd"
    data = pcd.read_bytes()
    pcd.write_bytes(data[:-100])
    with pytest.raises(CorruptFileError, match=r"calib\.pcd: PCD binary_compressed data is truncated"):
        src[0]
    pcd.write_bytes(data.replace(b"POINTS 200", b"POINTS 201"))
    with pytest.raises(CorruptFileError, match=r"calib\.pcd: PCD header says POINTS 201"):
        src[0]
    pcd.write_bytes(data)
    truncate(folder / "calib.png")
    with pytest.raises(CorruptFileError, match=r"calib\.png: PNG is truncated"):
        src[0]
    (folder / "calib.png").write_bytes(b"GIF89a not an image")
    with pytest.raises(CorruptFileError, match=r"calib\.png: not a PNG or JPEG file"):
        OpenCalibSource(folder)


def test_non_finite_points_are_dropped_with_their_fields(tmp_path):
    folder = _auto_frame(tmp_path / "a", mode="binary")
    rec = ring_cloud(200, 0)
    rec["y"][[1, 50]] = np.nan
    (folder / "calib.pcd").write_bytes(pcd_bytes(rec, "binary"))
    f = OpenCalibSource(folder)[0]
    assert f.meta["nonfinite_dropped"] == {"lidar": 2}
    pf = f.meta["point_fields"]["lidar"]
    assert len(pf["ring"]) == len(pf["time"]) == len(f.clouds["lidar"]) == 198
    np.testing.assert_array_equal(pf["ring"], np.delete(rec["ring"], [1, 50]))


def test_point_times_go_to_the_sweep(tmp_path):
    """The PCD's per-point times become LidarSweep.time_ns (ns from the frame's stamp, which is the earliest point
    for absolute times), aligned with the points after non-finite ones are dropped."""
    folder = _auto_frame(tmp_path / "a", mode="binary")
    rec = ring_cloud(200, 0)
    rec["x"][7] = np.nan
    (folder / "calib.pcd").write_bytes(pcd_bytes(rec, "binary"))
    f = OpenCalibSource(folder)[0]
    t = f.clouds["lidar"].time_ns
    assert t is not None and t.dtype == np.int64 and len(t) == 199 and "point_times_ignored" not in f.meta
    want = (np.delete(rec["timestamp"], 7) - f.timestamp_ns / 1e9) * 1e9
    np.testing.assert_allclose(t, want, atol=1e3, rtol=0)  # float64 epoch seconds hold ~0.2 µs
    assert t.min() >= 0 and 0.09e9 < t.max() <= 0.1e9  # the sweep starts at the stamp and lasts 0.1 s


@pytest.mark.parametrize("damage,why", [("nan", "nonfinite"), ("ms", "implausible")])
def test_broken_point_times_are_ignored_and_noted(tmp_path, damage, why):
    folder = _auto_frame(tmp_path / "a", mode="binary")
    rec = ring_cloud(200, 0)
    if damage == "nan":
        rec["timestamp"][11] = np.nan  # a point with coordinates but no time
    else:
        rec["timestamp"] = rec["timestamp"][0] + (rec["timestamp"] - rec["timestamp"][0]) * 1e3  # a 100 s sweep
    (folder / "calib.pcd").write_bytes(pcd_bytes(rec, "binary"))
    f = OpenCalibSource(folder)[0]
    assert f.clouds["lidar"].time_ns is None and len(f.clouds["lidar"]) == 200  # the sweep is still used
    assert f.meta["point_times_ignored"] == {"lidar": why}
