"""The timing check: on a moving rig, camera stamps that are off by a delay shift every view along the drive, which a
LiDAR moved along the drive mimics. A move that such a delay explains as well, with the prior kept, is demoted; a
real extrinsic error that no delay explains is not."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_write import write_log
from calibbev.engine.edges import _decide, _timing_check, _views, edge_frames
from calibbev.engine.motion import fill_motion
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import axis_angle_to_matrix
from calibbev.rig import Rig
from calibbev.sim.config import SimConfig
from calibbev.sim.simulate import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from decision import delay_images  # (the benchmark's own way of stamping images late)

LID = "lidar_top"


def _drive(tmp_path: Path, delay_ms: float) -> tuple[Rig, list]:
    rig = Rig.load("rigs/synthetic_surround6.json")
    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(12.0, 12.0))
    frames = list(simulate(rig, 8, 3501, cfg))
    if delay_ms:
        delay_images(frames, round(delay_ms * 1e6), 3501, cfg)
    path = write_log(tmp_path / "drive.mcap", rig, frames, odometry_frame="odom")
    got = list(iter_frames(open_log(path), rig))
    fill_motion(got, LID, rig.base_T(LID))
    return rig, edge_frames(rig, got, LID)


@pytest.mark.slow
def test_a_move_that_late_camera_stamps_explain_is_demoted(tmp_path):
    rig, efs = _drive(tmp_path, 20.0)
    assert all(ef.velocity is not None for ef in efs)
    cams = [c.id for c in rig.cameras]
    prior = rig.base_T(LID)  # the true rig; every image stamped 20 ms after its capture
    opts = CalibrationOptions()
    first = _decide(rig, efs, cams, prior, prior, opts)
    assert first.verdict == "calibrated"  # what the engine did before the check: the delay read as a move
    assert np.linalg.norm(first.pose[:3, 3] - prior[:3, 3]) > 0.1
    checked = _timing_check(rig, efs, cams, first, prior, opts)
    assert checked.verdict == "inconclusive" and np.array_equal(checked.pose, prior)
    assert "-20 ms" in checked.reason and "camera timing" in checked.reason
    # the delay it names is the one that fits: shifting the cameras back 20 ms makes the prior fit best
    views_20, _ = _views(rig, efs, cams, prior, kinds=(0,), delay_s=-0.02)
    views_0, _ = _views(rig, efs, cams, prior, kinds=(0,))
    from calibbev.edge_align import EdgeProblem

    c20, n20 = EdgeProblem(views_20).view_costs(prior, prior)
    c0, n0 = EdgeProblem(views_0).view_costs(prior, prior)
    assert np.sum(c20 * n20) / n20.sum() < 0.9 * np.sum(c0 * n0) / n0.sum()


@pytest.mark.slow
def test_a_rotated_lidar_on_a_moving_rig_stays_calibrated(tmp_path):
    rig, efs = _drive(tmp_path, 0.0)
    cams = [c.id for c in rig.cameras]
    prior = rig.base_T(LID).copy()
    prior[:3, :3] = axis_angle_to_matrix(np.radians([1.2, -1.0, 1.0])) @ prior[:3, :3]
    opts = CalibrationOptions()
    first = _decide(rig, efs, cams, prior, prior, opts)
    assert first.verdict == "calibrated"
    checked = _timing_check(rig, efs, cams, first, prior, opts)
    assert checked is first  # no delay explains a turned LiDAR
