"""Edge alignment's LiDAR edges on the real nuScenes keyframe (HDL-32E stored in firing order, 6 cameras): the edges
are found, and at the dataset's calibration they sit closer to image edges than the sweep's points do. Then the
engine on it: the network (trained on simulation only) starts far off, so the two starts of the edge stage disagree
and it must decline rather than apply a solution."""

from __future__ import annotations

import glob

import cv2
import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.diagnostics import edge_score
from calibbev.edge_align import lidar_edges
from calibbev.rig import Rig
from calibbev.weights import DEFAULT_CHECKPOINT

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def nusc(real_data, rigs_dir):
    d = real_data / "nuscenes_mmdet3d_demo"
    rig = Rig.load(rigs_dir / "nuscenes_n015.json")
    lid = rig.lidars[0].id
    pts = np.fromfile(glob.glob(str(d / "*__LIDAR_TOP__*.pcd.bin"))[0], np.float32).reshape(-1, 5)[:, :4].copy()
    images = {c.id: cv2.cvtColor(cv2.imread(glob.glob(str(d / f"*__{c.id}__*.jpg"))[0]), cv2.COLOR_BGR2RGB)
              for c in rig.cameras}
    return rig, lid, pts, images


def test_lidar_edges_are_found_and_line_up_with_the_images_at_the_true_calibration(nusc):
    rig, lid, pts, images = nusc
    e = lidar_edges(pts)
    assert (e.kind == 0).sum() > 500  # the elevation histogram fails on this sweep; the firing order does not
    scores = [edge_score(images[c.id], pts[:, :3], c.intrinsics.K, rig.T(c.id, lid), e) for c in rig.cameras]
    assert all(s is not None and s > 1.0 for s in scores), scores
    assert float(np.mean(scores)) > 1.5, scores  # 1.02-2.50, mean 1.81 measured


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason=f"the shipped checkpoint {DEFAULT_CHECKPOINT} is absent")
def test_one_keyframe_is_too_little_evidence_and_keeps_the_prior(nusc):
    """One sweep cannot tell a better pose from the prior (the paired test needs frames): inconclusive, the prior
    returned unchanged, no drift, whatever the network says (25-48° off here: it was trained on simulation only)."""
    from calibbev.engine import CalibrationOptions, calibrate

    rig, lid, pts, images = nusc
    frame = Frame(timestamp_ns=0, images={k: CameraImage(v, 0) for k, v in images.items()},
                  clouds={lid: LidarSweep(pts, 0)}, index=0)
    lr = calibrate(rig, [frame], options=CalibrationOptions(overlays=False, min_points_in_view=10)).lidars[0]
    net = np.array(lr.network_rig_T_lidar)
    print(f"nuScenes: network {g.rotation_geodesic_deg(net, rig.base_T(lid)):.1f}° off; {lr.verdict_reason}")
    assert lr.verdict == "inconclusive" and "1 frame (6 views) with" in lr.verdict_reason and not lr.drift
    np.testing.assert_array_equal(np.array(lr.rig_T_lidar), rig.base_T(lid))
    assert all(c.status != "suspect" for c in lr.cameras)
