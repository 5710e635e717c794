"""KITTI raw reader: the real 40-frame drive in shared/data/real (projection checked against the devkit formula
computed here, independently of the rig code), and broken drives built in tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibbev.data.frame import FrameSource
from calibbev.data.kitti_raw import KittiRawSource, parse_kitti_stamp, read_raw_calib
from calibbev.data.specs import open_frames, parse_data_spec
from calibbev.errors import BadInputError, CorruptFileError, NotFoundError, UnsupportedFormatError
from tests.calibbev.data.readers_testlib import in_image, truncate, write_image

DRIVE = "kitti_raw_2011_09_26_seq"


def _devkit_matrices(path: Path) -> dict[str, np.ndarray]:
    """A second, minimal parser (the devkit's readCalibration: 'key: numbers', non-numeric lines skipped)."""
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            continue
    return out


def _devkit_uv(drive: Path, cam: str, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The KITTI raw devkit's projection ``P_rect_0k @ R_rect_00 @ [R|T] @ X`` (run_demoVelodyne.m)."""
    c2c = _devkit_matrices(drive / "calib_cam_to_cam.txt")
    v2c = _devkit_matrices(drive / "calib_velo_to_cam.txt")
    R_rect = np.eye(4)
    R_rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :3] = v2c["R"].reshape(3, 3)
    Tr[:3, 3] = v2c["T"]
    P = c2c[f"P_rect_{cam[-2:]}"].reshape(3, 4)
    X = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
    uvw = (P @ R_rect @ Tr @ X.T).T
    return uvw[:, :2] / uvw[:, 2:], uvw[:, 2]


# ----------------------------------------------------------------------------------------------------------------------
# The real drive
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drive(real_data) -> Path:
    return real_data / DRIVE


@pytest.mark.realdata
def test_real_drive_counts_sizes_stamps_and_rig(drive):
    src = KittiRawSource(drive)
    assert isinstance(src, FrameSource)
    assert len(src) == 40 and src.frame_ids == [f"{i:010d}" for i in range(40)]
    assert src.rig.sensor_ids == ["velodyne", "image_02"] and src.rig.base_frame == "base_link"
    assert np.array_equal(src.rig.base_T("velodyne"), np.eye(4))
    cam = src.rig.sensor("image_02")
    assert (cam.intrinsics.width, cam.intrinsics.height) == (1242, 375)
    assert cam.intrinsics.fx == pytest.approx(721.5377) and cam.intrinsics.distortion_model == "none"
    # The camera looks along the Velodyne's +x, about 27 cm ahead of it (KITTI's published mounting).
    base_T_cam = src.rig.base_T("image_02")
    assert base_T_cam[:3, 2] @ [1, 0, 0] > 0.99 and 0.2 < base_T_cam[0, 3] < 0.35
    # This copy has no timestamps.txt: nominal 10 Hz stamps, and the frames say so.
    assert src.timestamp_source == {"velodyne": "nominal_10hz", "image_02": "nominal_10hz"}
    for k in (0, 17, 39):
        f = src[k]
        assert f.index == k and f.gt_rig is src.rig and f.meta["frame_id"] == f"{k:010d}"
        assert f.timestamp_ns == k * 100_000_000 == f.images["image_02"].stamp_ns == f.clouds["velodyne"].stamp_ns
        assert f.meta["timestamp_source"]["velodyne"] == "nominal_10hz"
        assert f.images["image_02"].image.shape == (375, 1242, 3)
        raw = np.fromfile(drive / "velodyne_points" / "data" / f"{k:010d}.bin", np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(f.clouds["velodyne"].points, raw)
        assert 100_000 < len(raw) < 130_000 and f.meta["nonfinite_dropped"] == {"velodyne": 0}
    assert [f.meta["frame_id"] for f in src][:3] == ["0000000000", "0000000001", "0000000002"]
    assert src[-1].meta["frame_id"] == "0000000039"
    with pytest.raises(IndexError):
        src[40]


@pytest.mark.realdata
def test_real_projection_equals_the_devkit_formula(drive):
    src = KittiRawSource(drive, frame_ids=["0000000000"])
    f = src[0]
    cam = src.rig.sensor("image_02")
    xyz = f.clouds["velodyne"].xyz.astype(np.float64)
    uv, inside = in_image(cam.intrinsics.K, src.rig.T("image_02", "velodyne"), xyz, 1242, 375)
    uv_ref, depth_ref = _devkit_uv(drive, "image_02", xyz)
    inside_ref = (depth_ref > 1e-3) & (uv_ref[:, 0] >= 0) & (uv_ref[:, 0] < 1242) & (uv_ref[:, 1] >= 0) & (
        uv_ref[:, 1] < 375)
    # A full 360° HDL-64E scan: about one point in seven lands in the front camera (16,333 of 114,278 measured).
    assert 15_000 < inside.sum() < 20_000 and 0.12 < inside.mean() < 0.17
    assert abs(int(inside.sum()) - int(inside_ref.sum())) <= 5  # points on the border may fall either way
    both = inside & inside_ref
    # KITTI prints its matrices to 7 digits; the rig stores an exact rotation: the pixels agree to 0.01 px.
    np.testing.assert_allclose(uv[both], uv_ref[both], atol=0.01)


@pytest.mark.realdata
def test_real_drive_through_the_data_spec(drive):
    spec = f"kitti_raw:{drive}"
    assert parse_data_spec(spec).kind == "kitti_raw"
    test = open_frames(spec, "test")
    train = open_frames(spec, "train")
    assert len(test) == len(train) == 40  # one split: every split name opens the same frames
    f = test[5]
    assert f.gt_rig is not None and f.gt_rig.sensor_ids == ["velodyne", "image_02"]
    assert f.meta["frame_id"] == "0000000005" and test.rig == f.gt_rig


# ----------------------------------------------------------------------------------------------------------------------
# Synthetic drives: formats and broken files
# ----------------------------------------------------------------------------------------------------------------------

W, H = 64, 48
P2 = np.array([[50.0, 0, 32, 3.0], [0, 50.0, 24, 0.02], [0, 0, 1, 0.004]])
R_RECT = np.array([[0.9999, 0.0099, -0.0074], [-0.0099, 0.9999, -0.0043], [0.0074, 0.0044, 0.9999]])
R_VELO = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
T_VELO = np.array([-0.004, -0.076, -0.27])


def _line(key: str, M: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{v:.9e}" for v in np.ravel(M)) + "\n"


def _make_drive(root: Path, n: int = 3, rect_size: tuple[int, int] = (W, H), raw_size: tuple[int, int] = (80, 60)
                ) -> Path:
    drive = root / "2011_01_01" / "2011_01_01_drive_0001_sync"
    for k in range(n):
        write_image(drive / "image_02" / "data" / f"{k:010d}.png", W, H, seed=k)
        pts = np.random.default_rng(k).normal(size=(200, 4)).astype(np.float32)
        pts[:, 0] = np.abs(pts[:, 0]) * 10 + 3  # in front of the camera
        (drive / "velodyne_points" / "data").mkdir(parents=True, exist_ok=True)
        pts.tofile(drive / "velodyne_points" / "data" / f"{k:010d}.bin")
    # The official download keeps the calibration in the date folder, above the drive.
    (drive.parent / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n" + _line("S_02", raw_size)
        + _line("K_02", np.eye(3)) + _line("S_rect_02", rect_size) + _line("R_rect_00", R_RECT)
        + _line("P_rect_00", np.hstack([P2[:, :3], np.zeros((3, 1))])) + _line("P_rect_02", P2))
    (drive.parent / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n" + _line("R", R_VELO) + _line("T", T_VELO)
        + "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")
    return drive


def test_synthetic_drive_projects_like_the_devkit(tmp_path):
    drive = _make_drive(tmp_path)
    src = KittiRawSource(drive)
    assert len(src) == 3 and src.calib_paths[0].parent == drive.parent  # found in the date folder
    f = src[0]
    xyz = f.clouds["velodyne"].xyz.astype(np.float64)
    uv, inside = in_image(src.rig.sensor("image_02").intrinsics.K, src.rig.T("image_02", "velodyne"), xyz, W, H)
    c2c = read_raw_calib(drive.parent / "calib_cam_to_cam.txt")
    assert "calib_time" not in c2c and c2c["P_rect_02"].shape == (3, 4)
    Rt = np.eye(4)
    Rt[:3, :3], Rt[:3, 3] = R_VELO, T_VELO
    Rr = np.eye(4)
    Rr[:3, :3] = R_RECT
    X = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
    uvw = (P2 @ Rr @ Rt @ X.T).T
    assert inside.sum() > 20
    # R_RECT is printed to 4 digits (orthonormal to ~1e-4), so the exact rotation the rig keeps moves pixels a little.
    np.testing.assert_allclose(uv[inside], (uvw[:, :2] / uvw[:, 2:])[inside], atol=0.05)


def test_timestamps_are_read_when_present(tmp_path):
    drive = _make_drive(tmp_path)
    lines = ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.067629330", "2011-09-26 13:02:26.170838600"]
    (drive / "velodyne_points" / "timestamps.txt").write_text("\n".join(lines) + "\n")
    src = KittiRawSource(drive)
    assert src.timestamp_source == {"velodyne": "timestamps.txt", "image_02": "velodyne"}
    t0 = parse_kitti_stamp(lines[0], "x")
    assert t0 == 1_317_042_145_964_389_445  # 2011-09-26T13:02:25.964389445 read as UTC, to the nanosecond
    f = src[1]
    assert f.timestamp_ns == t0 + 103_239_885 == f.images["image_02"].stamp_ns
    cam_lines = ["2011-09-26 13:02:25.950000000", "2011-09-26 13:02:26.050000000", "2011-09-26 13:02:26.150000000"]
    (drive / "image_02" / "timestamps.txt").write_text("\n".join(cam_lines) + "\n")
    f = KittiRawSource(drive)[2]
    assert f.meta["timestamp_source"] == {"velodyne": "timestamps.txt", "image_02": "timestamps.txt"}
    assert f.images["image_02"].stamp_ns - f.timestamp_ns == parse_kitti_stamp(cam_lines[2], "x") - parse_kitti_stamp(
        lines[2], "x") == -20_838_600
    # Broken timestamp files name the file and line.
    (drive / "image_02" / "timestamps.txt").write_text("\n".join(cam_lines[:2]) + "\n")
    with pytest.raises(CorruptFileError, match=r"image_02/timestamps.txt: 2 timestamps.*0000000002"):
        KittiRawSource(drive)
    (drive / "image_02" / "timestamps.txt").write_text(cam_lines[0] + "\n13:02:26\n" + cam_lines[2] + "\n")
    with pytest.raises(CorruptFileError, match=r"timestamps.txt:2: expected"):
        KittiRawSource(drive)


def test_missing_calibration_files_are_named(tmp_path):
    drive = _make_drive(tmp_path)
    (drive.parent / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(NotFoundError, match=r"calib_velo_to_cam\.txt"):
        KittiRawSource(drive)
    drive = _make_drive(tmp_path / "b")
    (drive.parent / "calib_cam_to_cam.txt").unlink()
    with pytest.raises(NotFoundError, match=r"calib_cam_to_cam\.txt"):
        KittiRawSource(drive)


def test_broken_calibration_values(tmp_path):
    drive = _make_drive(tmp_path)
    c2c = drive.parent / "calib_cam_to_cam.txt"
    text = c2c.read_text()
    c2c.write_text(text.replace(_line("P_rect_02", P2), "P_rect_02: 1 2 3\n"))
    with pytest.raises(CorruptFileError, match=r"calib_cam_to_cam.txt:\d+: P_rect_02 has 3 values, expected 12"):
        KittiRawSource(drive)
    c2c.write_text(text.replace(_line("P_rect_02", P2), ""))
    with pytest.raises(CorruptFileError, match=r"calib_cam_to_cam\.txt: missing P_rect_02"):
        KittiRawSource(drive)
    c2c.write_text(text.replace("R_rect_00: ", "R_rect_00: x"))
    with pytest.raises(CorruptFileError, match="non-numeric value in 'R_rect_00'"):
        KittiRawSource(drive)
    c2c.write_text(text)
    v2c = drive.parent / "calib_velo_to_cam.txt"
    v2c.write_text(v2c.read_text().replace(_line("R", R_VELO), _line("R", 2 * R_VELO)))
    with pytest.raises(CorruptFileError, match=r"calib_velo_to_cam.txt: R \(Velodyne -> cam0\) is not a rotation"):
        KittiRawSource(drive)


def test_truncated_image_and_sweep_are_refused_when_read(tmp_path):
    drive = _make_drive(tmp_path)
    truncate(drive / "image_02" / "data" / "0000000001.png")
    src = KittiRawSource(drive)  # the header of frame 0 is all construction reads
    src[0]
    with pytest.raises(CorruptFileError, match=r"0000000001.png: PNG is truncated"):
        src[1]
    (drive / "velodyne_points" / "data" / "0000000002.bin").write_bytes(b"\0" * 30)
    with pytest.raises(CorruptFileError, match=r"0000000002.bin: 30 bytes is not a multiple of 16"):
        src[2]
    (drive / "image_02" / "data" / "0000000000.png").unlink()
    with pytest.raises(NotFoundError, match=r"0000000000\.png"):
        KittiRawSource(drive)


def test_non_finite_points_are_dropped_and_counted(tmp_path):
    drive = _make_drive(tmp_path)
    path = drive / "velodyne_points" / "data" / "0000000000.bin"
    pts = np.fromfile(path, np.float32).reshape(-1, 4)
    pts[[3, 7, 11], 1] = np.nan
    pts[5, 3] = np.inf
    pts.tofile(path)
    f = KittiRawSource(drive)[0]
    assert f.meta["nonfinite_dropped"] == {"velodyne": 4}
    np.testing.assert_array_equal(f.clouds["velodyne"].points, np.delete(pts, [3, 5, 7, 11], axis=0))


def test_unrectified_images_and_bad_arguments(tmp_path):
    drive = _make_drive(tmp_path, rect_size=(80, 60), raw_size=(W, H))
    with pytest.raises(UnsupportedFormatError, match="unrectified size S_02"):
        KittiRawSource(drive)
    drive = _make_drive(tmp_path / "b", rect_size=(70, 50))
    with pytest.raises(CorruptFileError, match="S_rect_02 = 70x50"):
        KittiRawSource(drive)
    drive = _make_drive(tmp_path / "c")
    with pytest.raises(BadInputError, match="unknown KITTI raw camera 'image_2'"):
        KittiRawSource(drive, cameras=["image_2"])
    with pytest.raises(NotFoundError, match="image_03/data"):
        KittiRawSource(drive, cameras=["image_02", "image_03"])
    with pytest.raises(NotFoundError, match="drive folder not found"):
        KittiRawSource(tmp_path / "nope")


def test_data_spec_opens_a_drive_as_one_split(tmp_path):
    drive = _make_drive(tmp_path)
    spec = f"kitti_raw:{drive}"
    assert parse_data_spec(spec) == parse_data_spec(f"kitti_raw:{drive}")
    assert (parse_data_spec(spec).kind, parse_data_spec(spec).path) == ("kitti_raw", str(drive))
    test = open_frames(spec, "test")
    assert len(test) == len(open_frames(spec, "train")) == len(open_frames(spec, "val")) == 3
    f = test[2]
    assert f.gt_rig == test.rig and f.meta["dataset"] == "kitti_raw" and list(f.images) == ["image_02"]
    with pytest.raises(BadInputError, match="needs a path"):
        parse_data_spec("kitti_raw")
    with pytest.raises(NotFoundError, match="kitti_raw data not found"):
        open_frames(f"kitti_raw:{tmp_path / 'nope'}", "test")
    with pytest.raises(BadInputError, match=r"expected one of .*kitti_raw, dgp, opencalib"):
        parse_data_spec("kitti_odometry:x")
    with pytest.raises(BadInputError, match="kitti_raw:DRIVE, dgp:PATH or opencalib:ROOT"):
        parse_data_spec("")
