"""KITTI readers on the real object frames in shared/data/real, and an odometry tree built from them."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.frame import FrameSource
from calibbev.data.kitti import KITTI_ODOMETRY_SPLITS, KittiObjectSource, KittiOdometrySource
from calibbev.data.kitti_calib import read_calib_file
from calibbev.errors import BadInputError, CorruptFileError, NotFoundError

pytestmark = pytest.mark.realdata

SAMPLE = "kitti_object_openpcdet_pr653"
ODO_FRAMES = ["000001", "000002", "000003", "000004", "000005"]  # same calibration (2011_09_26)
TIMES = [0.0, 0.103662, 0.207344, 0.311005, 0.414686]


def _h(M: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[: M.shape[0], : M.shape[1]] = M
    return T


def _kitti_uv(calib: dict, key: str, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The KITTI devkit's own projection: P @ R0_rect @ Tr_velo_to_cam @ X (independent of the rig code)."""
    X = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
    uvw = (calib[key] @ _h(calib["R0_rect"]) @ _h(calib["Tr_velo_to_cam"]) @ X.T).T
    return uvw[:, :2] / uvw[:, 2:], uvw[:, 2]


def _inside(uv: np.ndarray, front: np.ndarray, w: int, h: int) -> np.ndarray:
    return front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


@pytest.fixture(scope="module")
def kitti(real_data) -> Path:
    return real_data / SAMPLE


def test_object_frames_load_with_their_own_calibration(kitti):
    src = KittiObjectSource(kitti, "training")
    assert isinstance(src, FrameSource)
    assert len(src) == 6 and src.frame_ids == [f"{i:06d}" for i in range(6)]
    assert src.rig.sensor_ids == ["velodyne", "image_2"]  # no image_3 folder in the sample
    frames = list(src)
    for f in frames:
        fid = f.meta["frame_id"]
        img = f.images["image_2"]
        assert (img.width, img.height) == ((1224, 370) if fid == "000000" else (1242, 375))
        assert 113_000 <= len(f.clouds["velodyne"]) <= 127_000
        raw = np.fromfile(kitti / "training" / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(f.clouds["velodyne"].points, raw)
        assert f.meta["nonfinite_dropped"] == {"velodyne": 0}
        cam = f.gt_rig.sensor("image_2")
        xyz = f.clouds["velodyne"].xyz.astype(np.float64)
        uv, _, front = g.project_points(cam.intrinsics.K, f.gt_rig.T("image_2", "velodyne"), xyz)
        inside = _inside(uv, front, img.width, img.height)
        assert 17_700 <= inside.sum() <= 20_500, (fid, inside.sum())  # SOURCE.md
        calib = read_calib_file(kitti / "training" / "calib" / f"{fid}.txt")
        uv_ref, _ = _kitti_uv(calib, "P2", xyz)
        # KITTI's printed matrices are orthonormal to ~1e-6 only, the rig stores an exact rotation: in the image
        # the two projections agree to a hundredth of a pixel.
        np.testing.assert_allclose(uv[inside], uv_ref[inside], atol=0.02)
    # 000000 is another recording day: its own rig; the others share one; the source's rig is the first frame's.
    assert frames[0].gt_rig == src.rig
    assert frames[0].gt_rig != frames[1].gt_rig
    assert all(f.gt_rig == frames[1].gt_rig for f in frames[2:])
    assert frames[0].gt_rig.sensor("image_2").intrinsics.fx == pytest.approx(707.0493)
    assert frames[1].gt_rig.sensor("image_2").intrinsics.fx == pytest.approx(721.5377)


def test_object_testing_split_and_frame_selection(kitti):
    src = KittiObjectSource(kitti, "testing", frame_ids=["000002", "000000"])
    assert [f.meta["frame_id"] for f in src] == ["000002", "000000"]
    assert [f.meta["split"] for f in src] == ["testing", "testing"]


def _odometry_tree(tmp_path: Path, kitti: Path, times: bool = True) -> Path:
    """sequences/00 from the real object frames 000001-000005 (one calibration); image_3 reuses the left image."""
    seq = tmp_path / "odometry" / "sequences" / "00"
    for d in ("image_2", "image_3", "velodyne"):
        (seq / d).mkdir(parents=True)
    for k, fid in enumerate(ODO_FRAMES):
        for d, ext in (("image_2", "png"), ("image_3", "png"), ("velodyne", "bin")):
            src_dir = "image_2" if d == "image_3" else d
            (seq / d / f"{k:06d}.{ext}").symlink_to(kitti / "training" / src_dir / f"{fid}.{ext}")
    calib = read_calib_file(kitti / "training" / "calib" / f"{ODO_FRAMES[0]}.txt")
    Tr = (_h(calib["R0_rect"]) @ _h(calib["Tr_velo_to_cam"]))[:3]  # the odometry calib is already rectified
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in calib[k].ravel()) for k in ("P0", "P1", "P2", "P3")]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in Tr.ravel()))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    if times:
        (seq / "times.txt").write_text("".join(f"{t:e}\n" for t in TIMES))
    return tmp_path / "odometry"


def test_odometry_layout_projects_like_the_object_layout(tmp_path, kitti):
    root = _odometry_tree(tmp_path, kitti)
    src = KittiOdometrySource(root, sequences=["00"])
    assert len(src) == 5 and src.sequences == ["00"]
    assert src.rig.sensor_ids == ["velodyne", "image_2", "image_3"]
    obj = {f.meta["frame_id"]: f for f in KittiObjectSource(kitti, "training", frame_ids=ODO_FRAMES)}
    calib = read_calib_file(kitti / "training" / "calib" / f"{ODO_FRAMES[0]}.txt")
    for k, f in enumerate(src):
        assert f.timestamp_ns == round(TIMES[k] * 1e9) and f.meta["timestamp_source"] == "times.txt"
        assert f.gt_rig == src.rig and f.meta["sequence"] == "00"
        o = obj[ODO_FRAMES[k]]
        np.testing.assert_array_equal(f.images["image_2"].image, o.images["image_2"].image)
        np.testing.assert_array_equal(f.clouds["velodyne"].points, o.clouds["velodyne"].points)
        xyz = f.clouds["velodyne"].xyz.astype(np.float64)
        uv_odo, _, fr_odo = g.project_points(f.gt_rig.sensor("image_2").intrinsics.K,
                                             f.gt_rig.T("image_2", "velodyne"), xyz)
        uv_obj, _, fr_obj = g.project_points(o.gt_rig.sensor("image_2").intrinsics.K,
                                             o.gt_rig.T("image_2", "velodyne"), xyz)
        assert np.array_equal(fr_odo, fr_obj)
        np.testing.assert_allclose(uv_odo[fr_odo], uv_obj[fr_obj], atol=1e-4)
        # The right camera: KITTI's own P3 projection (baseline in P3's 4th column).
        uv3, _, fr3 = g.project_points(f.gt_rig.sensor("image_3").intrinsics.K, f.gt_rig.T("image_3", "velodyne"),
                                       xyz)
        uv3_ref, _ = _kitti_uv(calib, "P3", xyz)
        ok = _inside(uv3, fr3, 1242, 375)
        assert ok.sum() > 15_000
        np.testing.assert_allclose(uv3[ok], uv3_ref[ok], atol=0.02)
    baseline = src.rig.T("image_2", "image_3")[:3, 3]
    assert 0.5 < np.linalg.norm(baseline) < 0.6  # the KITTI stereo baseline is 0.54 m


def test_odometry_splits_and_missing_sequences(tmp_path, kitti):
    assert KITTI_ODOMETRY_SPLITS["train"] == tuple(f"{i:02d}" for i in range(9))
    assert KITTI_ODOMETRY_SPLITS["test"] == ("09", "10")
    root = _odometry_tree(tmp_path, kitti)
    assert len(KittiOdometrySource(root)) == 5  # every sequence found
    with pytest.raises(NotFoundError, match="sequences/01"):
        KittiOdometrySource(root, split="train")  # 00 is there, 01..08 are not
    with pytest.raises(BadInputError, match="split"):
        KittiOdometrySource(root, split="val")
    left = KittiOdometrySource(root, sequences=["00"], cameras=["P2"])
    assert list(next(iter(left)).images) == ["image_2"]


def test_odometry_times(tmp_path, kitti):
    root = _odometry_tree(tmp_path, kitti, times=False)
    src = KittiOdometrySource(root)
    assert [f.timestamp_ns for f in src] == [k * 100_000_000 for k in range(5)]
    assert next(iter(src)).meta["timestamp_source"] == "nominal_10hz"
    (root / "sequences" / "00" / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(CorruptFileError, match="times"):
        KittiOdometrySource(root)
    (root / "sequences" / "00" / "times.txt").write_text("0.0\nabc\n")
    with pytest.raises(CorruptFileError, match="non-numeric"):
        KittiOdometrySource(root)


def test_odometry_missing_folders(tmp_path, kitti):
    with pytest.raises(NotFoundError, match="sequences"):
        KittiOdometrySource(tmp_path)
    root = _odometry_tree(tmp_path, kitti)
    shutil.rmtree(root / "sequences" / "00" / "image_3")
    with pytest.raises(NotFoundError, match="image_3"):
        KittiOdometrySource(root)
    (root / "sequences" / "00" / "calib.txt").unlink()
    with pytest.raises(NotFoundError, match=r"calib\.txt"):
        KittiOdometrySource(root, cameras=["P2"])


# -- broken object-layout inputs ----------------------------------------------------------------------------------


@pytest.fixture()
def object_copy(tmp_path, kitti) -> Path:
    """A writable copy of training/000001 and 000002."""
    root = tmp_path / "object"
    for d, ext in (("image_2", "png"), ("velodyne", "bin"), ("calib", "txt")):
        (root / "training" / d).mkdir(parents=True)
        for fid in ("000001", "000002"):
            shutil.copy(kitti / "training" / d / f"{fid}.{ext}", root / "training" / d / f"{fid}.{ext}")
    return root


def test_truncated_velodyne_bin(object_copy):
    p = object_copy / "training" / "velodyne" / "000002.bin"
    p.write_bytes(p.read_bytes()[:-6])
    src = KittiObjectSource(object_copy)
    frames = iter(src)
    next(frames)  # 000001 is fine
    with pytest.raises(CorruptFileError, match=r"000002\.bin.*multiple of 16"):
        next(frames)


def test_non_finite_points_are_dropped_and_counted(object_copy):
    p = object_copy / "training" / "velodyne" / "000001.bin"
    pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)
    pts[[3, 10, 11], 0] = np.nan
    pts[20, 3] = np.inf
    pts.tofile(p)
    f = next(iter(KittiObjectSource(object_copy)))
    assert f.meta["nonfinite_dropped"] == {"velodyne": 4}
    np.testing.assert_array_equal(f.clouds["velodyne"].points, np.delete(pts, [3, 10, 11, 20], axis=0))


def test_png_that_is_not_an_image(object_copy):
    (object_copy / "training" / "image_2" / "000002.png").write_bytes(b"this is not a PNG at all" * 10)
    src = KittiObjectSource(object_copy)  # the rig comes from 000001
    with pytest.raises(CorruptFileError, match=r"000002\.png"):
        list(src)


def test_truncated_png(object_copy):
    p = object_copy / "training" / "image_2" / "000001.png"
    p.write_bytes(p.read_bytes()[: 200_000])
    src = KittiObjectSource(object_copy)  # the header (size) is intact
    with pytest.raises(CorruptFileError, match="truncated"):
        next(iter(src))


def test_calib_missing_key(object_copy):
    p = object_copy / "training" / "calib" / "000001.txt"
    p.write_text("".join(ln + "\n" for ln in p.read_text().splitlines() if not ln.startswith("P2")))
    with pytest.raises(CorruptFileError, match=r"000001\.txt.*missing P2"):
        KittiObjectSource(object_copy)


def test_calib_with_wrong_value_count(object_copy):
    p = object_copy / "training" / "calib" / "000002.txt"
    p.write_text(p.read_text().replace("R0_rect: ", "R0_rect: 1.0 "))
    src = KittiObjectSource(object_copy)
    with pytest.raises(CorruptFileError, match="R0_rect has 10 values"):
        list(src)


def test_missing_files_and_folders(object_copy):
    with pytest.raises(NotFoundError, match="testing"):
        KittiObjectSource(object_copy, "testing")
    with pytest.raises(BadInputError):
        KittiObjectSource(object_copy, "validation")
    (object_copy / "training" / "image_2" / "000002.png").unlink()
    src = KittiObjectSource(object_copy)
    with pytest.raises(NotFoundError, match=r"image_2/000002\.png"):
        list(src)
    (object_copy / "training" / "calib" / "000001.txt").unlink()
    with pytest.raises(NotFoundError, match=r"calib/000001\.txt"):
        KittiObjectSource(object_copy)
    shutil.rmtree(object_copy / "training" / "velodyne")
    with pytest.raises(NotFoundError, match="velodyne"):
        KittiObjectSource(object_copy)
