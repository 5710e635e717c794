"""Preview contact sheet and the `calibbev simulate` command (MCAP round trip per encoding, shards, errors)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibbev.cli import main
from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.geometry import project_points
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SimConfig
from calibbev.sim.preview import make_preview, write_preview
from calibbev.sim.shards import ShardDataset
from calibbev.sim.simulate import simulate
from calibbev.viz import camera_layout, overlay_points
from tests.calibbev.sim.test_simulate import small_rig


@pytest.fixture(scope="module")
def full_rig(rigs_dir) -> Rig:
    return Rig.load(rigs_dir / "synthetic_surround6.json")


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory, full_rig):
    p = tmp_path_factory.mktemp("rig") / "small.json"
    small_rig(full_rig, 0.25).save(p)
    return p


def test_layout_matches_a_surround_sheet(full_rig):
    rows = camera_layout(full_rig, [c.id for c in full_rig.cameras])
    assert rows == [["cam_front_left", "cam_front", "cam_front_right"], ["cam_back_left", "cam_back", "cam_back_right"]]


def test_overlay_draws_every_point_in_view(full_rig):
    cam = full_rig.sensor("cam_front")
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-30, -30, -2], [30, 30, 3], size=(3000, 3))
    T = full_rig.T("cam_front", "lidar_top")
    img = np.zeros((320, 640, 3), np.uint8)
    out, n = overlay_points(img, cam.intrinsics.K, T, xyz, max_depth_m=40.0, radius=0)  # single pixels
    uv, z, front = project_points(cam.intrinsics.K, T, xyz)
    c, r = np.round(uv[:, 0]), np.round(uv[:, 1])
    inside = front & (c >= 0) & (c < 640) & (r >= 0) & (r < 320)
    assert n == inside.sum() > 100
    # The nearest point's pixel carries the turbo colour of its depth (near = dark blue/purple end).
    k = np.flatnonzero(inside)[np.argmin(z[inside])]
    px = out[int(r[k]), int(c[k])]
    want = cv2.applyColorMap(np.array([[np.uint8(min(255, z[k] / 40 * 255))]]), cv2.COLORMAP_TURBO)[0, 0, ::-1]
    np.testing.assert_array_equal(px, want)
    assert (out.sum(axis=2) > 0).sum() <= n
    # by default a dot's radius follows the image (1 px at 640x320: a 5 px plus), the nearest point on top
    big, n2 = overlay_points(img, cam.intrinsics.K, T, xyz, max_depth_m=40.0)
    assert n2 == n and n < (big.sum(axis=2) > 0).sum() <= 5 * n
    np.testing.assert_array_equal(big[int(r[k]), int(c[k])], want)


def test_preview_png(tmp_path, full_rig):
    f = next(simulate(full_rig, 1, 3, SimConfig(lidar=BeamPattern.uniform(16, -30, 10, 0.4))))
    sheet = make_preview(f, full_rig)
    assert sheet.dtype == np.uint8 and sheet.shape[0] == 2 * 320 + 28 and sheet.shape[1] > 3 * 640
    p = write_preview(f, full_rig, tmp_path / "p.png")
    back = cv2.imread(str(p))
    assert back.shape == sheet.shape


@pytest.mark.parametrize("encoding", ["ros2", "foxglove-protobuf", "foxglove-json"])
def test_simulate_to_mcap_round_trip(tmp_path, rig_file, encoding):
    out = tmp_path / "drive.mcap"
    gt = tmp_path / "gt.json"
    rc = main(["simulate", "--rig", str(rig_file), "--frames", "2", "--seed", "3", "--out", str(out),
               "--encoding", encoding, "--image-format", "raw", "--gt-rig-out", str(gt), "--beams", "8"])
    assert rc == 0
    rig = Rig.load(rig_file)
    assert Rig.load(gt) == rig
    log = open_log(out)
    assert log.embedded_rig() == rig
    want = list(simulate(rig, 2, 3, SimConfig(lidar=BeamPattern.uniform(8))))
    got = list(iter_frames(log, rig))
    assert len(got) == 2
    for g, w in zip(got, want, strict=True):
        assert g.timestamp_ns == w.timestamp_ns
        for k in w.images:
            np.testing.assert_array_equal(g.images[k].image, w.images[k].image)
        np.testing.assert_array_equal(g.clouds["lidar_top"].points, w.clouds["lidar_top"].points)


def test_simulate_shards_and_preview(tmp_path, rig_file):
    rc = main(["simulate", "--rig", str(rig_file), "--frames", "3", "--seed", "1", "--shards", str(tmp_path / "sh"),
               "--frames-per-shard", "2", "--jitter", "--beams", "8", "--preview", str(tmp_path / "p.png")])
    assert rc == 0
    ds = ShardDataset(tmp_path / "sh")
    assert len(ds) == 3 and ds.manifest["jitter"] is not None
    assert cv2.imread(str(tmp_path / "p.png")) is not None
    assert json.loads((tmp_path / "sh" / "manifest.json").read_text())["frames_per_shard"] == 2


def test_simulate_lidar_preset_and_domain_randomisation(tmp_path, rig_file):
    out = tmp_path / "drive.mcap"
    assert main(["simulate", "--rig", str(rig_file), "--frames", "1", "--seed", "4", "--out", str(out),
                 "--image-format", "raw", "--lidar-preset", "vlp16"]) == 0
    rig = Rig.load(rig_file)
    want = next(simulate(rig, 1, 4, SimConfig(lidar=BeamPattern.vlp16())))
    got = next(iter_frames(open_log(out), rig))
    np.testing.assert_array_equal(got.clouds["lidar_top"].points, want.clouds["lidar_top"].points)
    # dataset mode: each drive has its own measurement model, listed in the manifest
    assert main(["simulate", "--rig", str(rig_file), "--frames", "4", "--seed", "1", "--shards", str(tmp_path / "sh"),
                 "--frames-per-scene", "2", "--domain-randomisation"]) == 0
    manifest = json.loads((tmp_path / "sh" / "manifest.json").read_text())
    assert manifest["domain_randomisation"] is True and len(manifest["sequence_configs"]) == 2
    assert manifest["sequence_configs"][0] != manifest["sequence_configs"][1]


@pytest.mark.parametrize("args, msg", [
    ([], "nothing to do"),
    (["--lidar-preset", "hdl99", "--preview", "p.png"], "hdl99"),
    (["--lidar-preset", "vlp16", "--beams", "8", "--preview", "p.png"], "not both"),
    (["--domain-randomisation", "--preview", "p.png"], "needs --shards"),
    (["--out", "x.bag"], "only MCAP"),
    (["--frames", "0", "--preview", "p.png"], "--frames"),
    (["--beams", "0", "--preview", "p.png"], "--beams"),
])
def test_simulate_errors(tmp_path, rig_file, capsys, args, msg):
    rc = main(["simulate", "--rig", str(rig_file), *args])
    assert rc == 2
    assert msg in capsys.readouterr().err


def test_simulate_missing_rig(tmp_path, capsys):
    assert main(["simulate", "--rig", str(tmp_path / "none.json"), "--preview", "p.png"]) == 2
    assert "not found" in capsys.readouterr().err
