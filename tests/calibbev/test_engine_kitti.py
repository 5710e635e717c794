"""The real KITTI frames through `calibbev calibrate --frames` end to end with the shipped model.

Accuracy is reported (printed), not asserted: the shipped model has only seen simulated images.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.cli import main
from calibbev.rig import Rig
from calibbev.weights import DEFAULT_CHECKPOINT

pytestmark = [pytest.mark.realdata, pytest.mark.slow, pytest.mark.skipif(
    not DEFAULT_CHECKPOINT.is_file(), reason=f"the shipped checkpoint {DEFAULT_CHECKPOINT} is not in this checkout")]


def test_kitti_frames_calibrate_end_to_end(real_data, rigs_dir, tmp_path):
    src = real_data / "kitti_object_openpcdet_pr653" / "training"
    folder = tmp_path / "frames"
    folder.mkdir()
    for fid in ("000001", "000002", "000003", "000004", "000005"):  # the frames sharing the 2011_09_26 calib
        shutil.copy(src / "image_2" / f"{fid}.png", folder / f"image_2__{int(fid)}.png")
        shutil.copy(src / "velodyne" / f"{fid}.bin", folder / f"velodyne__{int(fid)}.bin")
    out = tmp_path / "out"
    rig_path = rigs_dir / "kitti_2011_09_26.json"
    assert main(["calibrate", "--rig", str(rig_path), "--frames", str(folder), "--out", str(out),
                 "--no-progress"]) == 0
    res = json.loads((out / "result.json").read_text())
    (lr,) = res["lidars"]
    assert lr["lidar_id"] == "velodyne" and lr["frames_used"] + lr["frames_rejected"] == 5
    cam = lr["cameras"][0]
    assert cam["camera_id"] == "image_2" and cam["points_in_view"] > 10_000
    assert (out / "overlays" / cam["overlay"]).stat().st_size > 10_000
    gt = Rig.load(rig_path).base_T("velodyne")
    est = np.array(lr["rig_T_lidar"])
    print(f"KITTI (real, 5 frames): {lr['verdict_reason']}; the network's estimate "
          f"{float(g.rre_i2p(np.array(lr['network_rig_T_lidar']), gt)):.2f}° off")
    # five frames are too few for the paired test (2^-5 > 0.01): the dataset's calibration is kept, and said so
    assert lr["verdict"] == "inconclusive" and "5 frames" in lr["verdict_reason"] and not lr["drift"]
    np.testing.assert_array_equal(est, gt)
