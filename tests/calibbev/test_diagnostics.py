from __future__ import annotations

import numpy as np
import pytest
import torch

from calibbev import geometry as g
from calibbev.diagnostics import edge_score, feature_score, projection_stats
from calibbev.edge_align import lidar_edges
from calibbev.rig import Rig
from calibbev.sim.simulate import simulate


def test_projection_stats_closed_form():
    K = np.array([[100.0, 0, 50], [0, 100.0, 25], [0, 0, 1]])
    # four points, one per quadrant of a 100x50 image, one behind, one outside
    xyz = np.array([[-0.2, -0.1, 1], [0.2, -0.1, 1], [-0.2, 0.1, 1], [0.2, 0.1, 1], [0, 0, -1], [5, 0, 1]])
    n, cov = projection_stats(xyz, K, np.eye(4), 100, 50, cells=(2, 2))
    assert n == 4 and cov == 1.0
    n, cov = projection_stats(xyz[:1], K, np.eye(4), 100, 50, cells=(2, 2))
    assert n == 1 and cov == 0.25


@pytest.fixture(scope="module")
def frame_and_rig(tiny_rig_path):
    rig = Rig.load(tiny_rig_path)
    return next(iter(simulate(rig, 1, seed=11))), rig


def test_edge_score_drops_when_the_camera_is_misaligned(frame_and_rig):
    frame, rig = frame_and_rig
    xyz = frame.clouds["lidar_top"].xyz
    edges = lidar_edges(frame.clouds["lidar_top"].points)
    for cid in ("cam_front", "cam_back_left"):
        K = rig.sensor(cid).intrinsics.K
        T = rig.T(cid, "lidar_top")
        scores = []
        for deg in (0.0, 2.0, 5.0):
            P = g.make_se3(g.euler_zyx_to_matrix(np.radians([0, deg, 0])), np.zeros(3))
            scores.append(edge_score(frame.images[cid].image, xyz, K, P @ T, edges))
        assert scores[0] > 1.1, (cid, scores)
        assert scores[0] > scores[1] > scores[2], (cid, scores)


def test_feature_score_is_the_cosine_at_the_projections():
    K = np.array([[8.0, 0, 7.5], [0, 8.0, 3.5], [0, 0, 1]])  # 16 x 8 image, stride 8 -> 2 x 1 feature cells
    f_rgb = torch.zeros(3, 1, 2)
    f_rgb[:, 0, 0] = torch.tensor([1.0, 0, 0])
    f_rgb[:, 0, 1] = torch.tensor([0.0, 1, 0])
    xyz = np.array([[-0.9, 0, 1.0]] * 5 + [[0.9, 0, 1.0]] * 5)  # u ≈ 0 (cell 0) and u ≈ 15 (cell 1)
    f_pts = torch.tensor([[1.0, 0, 0]] * 5 + [[0.0, 1, 0]] * 5)
    assert feature_score(f_rgb, f_pts, xyz, K, np.eye(4), (8, 16)) == pytest.approx(1.0)
    assert feature_score(f_rgb, f_pts.flip(0), xyz, K, np.eye(4), (8, 16)) == pytest.approx(0.0)
