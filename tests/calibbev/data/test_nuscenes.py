"""nuScenes reader: a small v1.0 tree in the real layout, built from the real sample in shared/data/real."""

from __future__ import annotations

import json
import re
import uuid
from pathlib import Path

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.nuscenes import (
    MINI_SPLITS,
    NUSCENES_CAMERAS,
    NUSCENES_LIDAR,
    NuScenesSource,
    load_split_file,
    nuscenes_splits,
)
from calibbev.errors import BadInputError, CorruptFileError, InsufficientDataError, NotFoundError
from calibbev.rig import Rig

VERSION = "v1.0-mini"
LIDAR_SHIFT = np.array([0.25, -0.1, 0.05])  # the second scene's LiDAR sits elsewhere (another log, another calib)


def _tok(*parts: str) -> str:
    return uuid.uuid5(uuid.NAMESPACE_URL, "/".join(parts)).hex


def _pose(T: np.ndarray) -> dict:
    q = g.matrix_to_quat(T[:3, :3])
    return {"translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in q]}


def _stamp_us(filename: str) -> int:
    return int(re.search(r"__(\d+)\.", filename).group(1))


def build_tree(root: Path, sample_dir: Path, scenes: tuple[str, ...] = ("scene-0061", "scene-0103")) -> dict:
    """Write a v1.0-mini tree with one keyframe per scene (the real files, symlinked); scene i > 0 gets a LiDAR
    calibration shifted by ``LIDAR_SHIFT`` and its own log. Returns the calib JSON used."""
    calib = json.loads((sample_dir / "calib_from_pkl.json").read_text())
    tables: dict[str, list] = {t: [] for t in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor",
                                               "ego_pose", "log")}
    channels = [NUSCENES_LIDAR, *calib["cameras"], "RADAR_FRONT"]
    for ch in channels:
        modality = "lidar" if ch.startswith("LIDAR") else "radar" if ch.startswith("RADAR") else "camera"
        tables["sensor"].append({"token": _tok("sensor", ch), "channel": ch, "modality": modality})
    files = {NUSCENES_LIDAR: calib["lidar_path"], **{c: v["img_path"] for c, v in calib["cameras"].items()}}
    for ch, name in files.items():
        (root / "samples" / ch).mkdir(parents=True, exist_ok=True)
        (root / "samples" / ch / name).symlink_to(sample_dir / name)
    for i, scene in enumerate(scenes):
        log_tok = _tok("log", scene)
        tables["log"].append({"token": log_tok, "logfile": f"n015-2018-07-24-11-22-45+0800-{i}", "vehicle": "n015",
                              "date_captured": "2018-07-24", "location": "singapore-onenorth"})
        sample_tok = calib["sample_token"] if i == 0 else _tok("sample", scene)
        scene_tok = _tok("scene", scene)
        tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": 1, "name": scene,
                                "first_sample_token": sample_tok, "last_sample_token": sample_tok,
                                "description": "built by test_nuscenes.py"})
        lidar_stamp = _stamp_us(calib["lidar_path"])
        tables["sample"].append({"token": sample_tok, "timestamp": lidar_stamp, "prev": "", "next": "",
                                 "scene_token": scene_tok})
        for ch in [NUSCENES_LIDAR, *calib["cameras"], "RADAR_FRONT"]:
            if ch == NUSCENES_LIDAR:
                T = np.array(calib["lidar2ego"])
                if i:
                    T[:3, 3] += LIDAR_SHIFT
                cs = {"camera_intrinsic": []}
            elif ch == "RADAR_FRONT":
                T = np.eye(4)
                cs = {"camera_intrinsic": []}
            else:
                T = np.array(calib["cameras"][ch]["cam2ego"])
                cs = {"camera_intrinsic": calib["cameras"][ch]["cam2img"]}
            cs_tok = _tok("calibrated_sensor", scene, ch)
            tables["calibrated_sensor"].append({"token": cs_tok, "sensor_token": _tok("sensor", ch), **_pose(T), **cs})
            ego_tok = _tok("ego_pose", scene, ch)
            stamp = _stamp_us(files[ch]) if ch in files else lidar_stamp
            tables["ego_pose"].append({"token": ego_tok, "timestamp": stamp, **_pose(np.array(calib["ego2global"]))})
            is_cam = ch in calib["cameras"]
            sd_tok = calib["cameras"][ch]["sample_data_token"] if is_cam and i == 0 else _tok("sd", scene, ch)
            tables["sample_data"].append({
                "token": sd_tok, "sample_token": sample_tok, "ego_pose_token": ego_tok,
                "calibrated_sensor_token": cs_tok, "timestamp": stamp,
                "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                "height": 900 if is_cam else 0, "width": 1600 if is_cam else 0,
                "filename": f"samples/{ch}/{files[ch]}" if ch in files else f"samples/{ch}/missing.pcd",
                "prev": "", "next": "",
            })
        # A non-keyframe LiDAR sweep (its file does not exist): the reader must ignore it.
        tables["sample_data"].append({
            "token": _tok("sweep", scene), "sample_token": sample_tok, "ego_pose_token": _tok("ego_pose", scene,
                                                                                              NUSCENES_LIDAR),
            "calibrated_sensor_token": _tok("calibrated_sensor", scene, NUSCENES_LIDAR), "timestamp": lidar_stamp + 50,
            "fileformat": "pcd", "is_key_frame": False, "height": 0, "width": 0,
            "filename": f"sweeps/{NUSCENES_LIDAR}/not_there.pcd.bin", "prev": "", "next": "",
        })
    (root / VERSION).mkdir(parents=True)
    for name, recs in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(recs, indent=1))
    return calib


@pytest.fixture()
def tree(tmp_path, real_data):
    root = tmp_path / "nuscenes"
    calib = build_tree(root, real_data / "nuscenes_mmdet3d_demo")
    return root, calib


def _rewrite(root: Path, table: str, fn) -> None:
    p = root / VERSION / f"{table}.json"
    p.write_text(json.dumps(fn(json.loads(p.read_text()))))


@pytest.mark.realdata
def test_rig_reproduces_the_static_lidar2cam_and_points_land_in_every_camera(tree):
    root, calib = tree
    src = NuScenesSource(root, VERSION, split="mini_train")
    assert len(src) == 1
    assert sorted(s.id for s in src.rig.cameras) == sorted(NUSCENES_CAMERAS)
    frame = next(iter(src))
    assert frame.gt_rig == src.rig
    raw = np.fromfile(real_path(calib, root, NUSCENES_LIDAR), dtype=np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(frame.clouds[NUSCENES_LIDAR].points, raw[:, :4])  # ring dropped, nothing else
    assert frame.timestamp_ns == _stamp_us(calib["lidar_path"]) * 1000
    for cam, c in calib["cameras"].items():
        np.testing.assert_allclose(src.rig.T(cam, NUSCENES_LIDAR), np.array(c["lidar2cam_static"]), atol=1e-6)
        np.testing.assert_allclose(src.rig.sensor(cam).intrinsics.K, np.array(c["cam2img"]), atol=1e-9)
        img = frame.images[cam]
        assert (img.width, img.height) == (1600, 900)
        assert img.stamp_ns == round(c["timestamp"] * 1e6) * 1000
        uv, _, front = g.project_points(src.rig.sensor(cam).intrinsics.K, src.rig.T(cam, NUSCENES_LIDAR),
                                        frame.clouds[NUSCENES_LIDAR].xyz.astype(np.float64))
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < 1600) & (uv[:, 1] >= 0) & (uv[:, 1] < 900)
        assert 2_850 <= inside.sum() <= 4_950, (cam, inside.sum())  # SOURCE.md: "2.9k-4.9k" (rounded) per camera
    # The ego poses are carried (not folded into the extrinsic).
    np.testing.assert_allclose(frame.meta["global_T_ego"][NUSCENES_LIDAR], calib["ego2global"], atol=1e-6)
    assert frame.meta["scene"] == "scene-0061" and frame.meta["missing_cameras"] == []


def real_path(calib: dict, root: Path, ch: str) -> Path:
    return root / "samples" / ch / calib["lidar_path"]


@pytest.mark.realdata
def test_the_reader_rig_matches_the_committed_nuscenes_rig(tree, rigs_dir):
    root, _ = tree
    rig = NuScenesSource(root, VERSION, scenes=["scene-0061"]).rig
    ref = Rig.load(rigs_dir / "nuscenes_n015.json")
    for s in ref.sensors:
        np.testing.assert_allclose(rig.base_T(s.id), ref.base_T(s.id), atol=1e-6)


@pytest.mark.realdata
def test_splits_scenes_and_per_scene_calibration(tree):
    root, _ = tree
    both = NuScenesSource(root, VERSION)
    assert len(both) == 2
    frames = list(both)
    assert [f.meta["scene"] for f in frames] == ["scene-0061", "scene-0103"]
    a, b = (f.gt_rig for f in frames)
    np.testing.assert_allclose(b.base_T(NUSCENES_LIDAR)[:3, 3] - a.base_T(NUSCENES_LIDAR)[:3, 3], LIDAR_SHIFT,
                               atol=1e-9)
    np.testing.assert_allclose(b.base_T("CAM_FRONT"), a.base_T("CAM_FRONT"), atol=1e-12)
    assert both.rig == a  # the source's rig is the first frame's
    val = NuScenesSource(root, VERSION, split="mini_val")
    assert [f.meta["scene"] for f in val] == ["scene-0103"]
    assert NuScenesSource(root, VERSION, scenes=["scene-0103", "scene-0061"]).sample_tokens == \
        [frames[1].meta["sample_token"], frames[0].meta["sample_token"]]
    with pytest.raises(InsufficientDataError, match="split 'test'"):
        NuScenesSource(root, VERSION, split="test")  # the mini scenes are in train/val, none in test
    with pytest.raises(BadInputError, match="unknown split"):
        NuScenesSource(root, VERSION, split="everything")
    with pytest.raises(NotFoundError, match="scene-9999"):
        NuScenesSource(root, VERSION, scenes=["scene-9999"])
    only_front = NuScenesSource(root, VERSION, scenes=["scene-0061"], cameras=["CAM_FRONT"])
    assert list(next(iter(only_front)).images) == ["CAM_FRONT"]


@pytest.mark.realdata
def test_user_split_file(tree, tmp_path):
    root, _ = tree
    f = tmp_path / "my_splits.json"
    f.write_text(json.dumps({"note": "x", "calib": ["scene-0103"]}))
    assert load_split_file(f) == {"calib": ("scene-0103",)}
    src = NuScenesSource(root, VERSION, split="calib", split_file=f)
    assert [fr.meta["scene"] for fr in src] == ["scene-0103"]
    f.write_text("[1, 2")
    with pytest.raises(CorruptFileError):
        load_split_file(f)


def test_official_splits_file():
    s = nuscenes_splits()
    assert {k: len(v) for k, v in s.items()} == {"train": 700, "val": 150, "test": 150, "mini_train": 8,
                                                 "mini_val": 2}
    full = set(s["train"]) | set(s["val"]) | set(s["test"])
    assert len(full) == 1000  # disjoint
    assert set(s["mini_train"]) | set(s["mini_val"]) <= set(s["train"]) | set(s["val"])
    assert s["mini_train"] == MINI_SPLITS["mini_train"] and s["mini_val"] == MINI_SPLITS["mini_val"]
    assert all(re.fullmatch(r"scene-\d{4}", n) for n in full)


@pytest.mark.realdata
def test_missing_table_and_folder(tree):
    root, _ = tree
    with pytest.raises(NotFoundError, match=r"v1\.0-trainval"):
        NuScenesSource(root, "v1.0-trainval")
    (root / VERSION / "ego_pose.json").unlink()
    with pytest.raises(NotFoundError, match=r"ego_pose\.json"):
        NuScenesSource(root, VERSION)


@pytest.mark.realdata
def test_broken_json_table(tree):
    root, _ = tree
    (root / VERSION / "scene.json").write_text('[{"token": "abc", ')
    with pytest.raises(CorruptFileError, match=r"scene\.json"):
        NuScenesSource(root, VERSION)


@pytest.mark.realdata
def test_dangling_tokens(tree):
    root, _ = tree
    _rewrite(root, "calibrated_sensor", lambda recs: recs[1:])  # drops LIDAR_TOP's record of the first scene
    with pytest.raises(CorruptFileError, match="calibrated_sensor token"):
        NuScenesSource(root, VERSION)


@pytest.mark.realdata
def test_dangling_ego_pose_token_fails_when_the_frame_is_read(tree):
    root, _ = tree
    _rewrite(root, "ego_pose", lambda recs: recs[2:])
    src = NuScenesSource(root, VERSION)
    with pytest.raises(CorruptFileError, match="ego_pose token"):
        next(iter(src))


@pytest.mark.realdata
def test_dangling_first_sample_token(tree):
    root, _ = tree
    _rewrite(root, "scene", lambda recs: [{**recs[0], "first_sample_token": "deadbeef"}, *recs[1:]])
    with pytest.raises(CorruptFileError, match="deadbeef"):
        NuScenesSource(root, VERSION)


@pytest.mark.realdata
def test_wrong_pcd_bin_size(tree, tmp_path):
    root, calib = tree
    p = real_path(calib, root, NUSCENES_LIDAR)
    data = p.read_bytes()
    p.unlink()
    p.write_bytes(data[:-8])  # not a multiple of 20 bytes any more
    src = NuScenesSource(root, VERSION)
    with pytest.raises(CorruptFileError, match="multiple of 20"):
        next(iter(src))


@pytest.mark.realdata
def test_missing_image_file(tree):
    root, calib = tree
    (root / "samples" / "CAM_BACK" / calib["cameras"]["CAM_BACK"]["img_path"]).unlink()
    src = NuScenesSource(root, VERSION)
    with pytest.raises(NotFoundError, match="CAM_BACK"):
        next(iter(src))


@pytest.mark.realdata
def test_path_traversal_in_filename_is_refused(tree):
    root, _ = tree
    _rewrite(root, "sample_data", lambda recs: [{**r, "filename": "../../etc/passwd"} if r.get("fileformat") == "jpg"
                                                else r for r in recs])
    src = NuScenesSource(root, VERSION)
    with pytest.raises(CorruptFileError, match="relative path"):
        next(iter(src))


@pytest.mark.realdata
def test_each_camera_gets_the_rigs_motion_from_the_ego_poses(tree):
    """The ego pose at a camera's own stamp, 0.5 m ahead of the LiDAR's (the car drove on): the camera's motion from
    the sweep is the closed form ``inverse(ego(t_c)) · ego(t_l)``, a 0.5 m step back along the car's heading in
    its own frame; the cameras whose ego pose equals the LiDAR's get the identity."""
    from calibbev.data.ego_motion import motion_of

    root, calib = tree
    E = np.array(calib["ego2global"])
    moved = _tok("ego_pose", "scene-0061", "CAM_FRONT")

    def shift(recs):
        for r in recs:
            if r["token"] == moved:
                r["translation"] = (np.array(r["translation"]) + E[:3, :3] @ [0.5, 0.0, 0.0]).tolist()
        return recs

    _rewrite(root, "ego_pose", shift)
    frame = next(iter(NuScenesSource(root, VERSION, split="mini_train")))
    M = motion_of(frame.meta, "CAM_FRONT")
    np.testing.assert_allclose(M[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(M[:3, 3], [-0.5, 0.0, 0.0], atol=1e-6)
    for cam in calib["cameras"]:
        if cam != "CAM_FRONT":
            np.testing.assert_allclose(motion_of(frame.meta, cam), np.eye(4), atol=1e-9)
