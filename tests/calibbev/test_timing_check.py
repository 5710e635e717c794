"""The timing check and the camera-delay profile: on a moving rig, camera stamps that are off by a delay shift every
view along the drive, which a LiDAR moved along the drive mimics. A move that such a delay explains as well, with the
prior kept, is demoted; a real extrinsic error that no delay explains is not; on a drive of constant speed the
translation along the drive keeps the prior's value rather than take up the delay; on a drive that changes speed the
stamps are checked by the log itself."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_write import write_log
from calibbev.engine.edges import _camera_calls, _decide, _timing_check, _views, edge_frames, edge_stage
from calibbev.engine.motion import fill_motion
from calibbev.engine.options import CalibrationOptions
from calibbev.geometry import axis_angle_to_matrix
from calibbev.rig import Rig
from calibbev.sim.config import SimConfig
from calibbev.sim.simulate import simulate, trigger_offsets_ns

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from decision import delay_images  # (the benchmark's own way of stamping images late)

LID = "lidar_top"


def _drive(tmp_path: Path, delay_ms: float | dict[str, float], frames: int = 8, rate_hz: float = 10.0
           ) -> tuple[Rig, list]:
    """Edge frames of a drive at a steady 12 m/s whose images are stamped ``delay_ms`` after their capture (a dict:
    per camera)."""
    rig = Rig.load("rigs/synthetic_surround6.json")
    cfg = SimConfig(camera_trigger="azimuth", speed_mps=(12.0, 12.0), frame_rate_hz=rate_hz)
    frames = list(simulate(rig, frames, 3501, cfg))
    if delay_ms:
        delay_images(frames, {c: round(ms * 1e6) for c, ms in delay_ms.items()} if isinstance(delay_ms, dict)
                     else round(delay_ms * 1e6), 3501, cfg)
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


def _errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    rel = np.linalg.inv(truth) @ T
    cos = np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))


def _calibrate(rig: Rig, efs: list, prior: np.ndarray, **opts) -> tuple:
    """The edge stage from ``prior`` (also the network's estimate), and its errors against the true rig."""
    out = edge_stage(rig, efs, prior, prior, CalibrationOptions(**opts))
    return out, _errors(out.pose, rig.base_T(LID))


def _drifted(truth: np.ndarray) -> np.ndarray:
    prior = truth.copy()
    prior[:3, :3] = axis_angle_to_matrix(np.radians([1.2, -1.0, 1.0])) @ prior[:3, :3]
    prior[:3, 3] += [0.05, -0.06, 0.04]
    return prior


@pytest.mark.slow
def test_late_stamps_on_a_drifted_rig_keep_the_translation_along_the_drive(tmp_path):
    # constant speed, 20 ms late stamps, a prior off in rotation and translation: before the delay profile the
    # engine fixed the rotation and put the delay (0.24 m at 12 m/s) into the translation along the drive
    rig, efs = _drive(tmp_path, 20.0)
    truth = rig.base_T(LID)
    prior = _drifted(truth)
    out, (r, t) = _calibrate(rig, efs, prior)
    r0, t0 = _errors(prior, truth)
    assert out.verdict == "calibrated"
    assert r < 0.1 < r0  # the rotation, which no delay explains, is fixed
    assert t < t0  # the translation is no worse than the prior's (it was 0.2 m with the delay in it)
    timing = out.report.timing
    assert timing is not None and timing.basis == "least_move"
    assert timing.plausible_s[0] <= -0.02 <= timing.plausible_s[1]  # the true delay is among the plausible ones
    # the drive is the LiDAR's axis the rig moves along, kept at the prior's value
    base_T_lidar = truth
    drive = base_T_lidar[:3, :3].T @ np.array([1.0, 0.0, 0.0])
    assert timing.drive_axis == "xyz"[int(np.argmax(np.abs(drive)))]
    along = f"translation along {timing.drive_axis}"
    assert along in out.uncertainty.kept_from_prior
    rel = np.linalg.inv(prior) @ out.pose
    assert abs(rel["xyz".index(timing.drive_axis), 3]) < 0.02  # kept (to the interpolation between grid delays)
    assert "cannot tell a camera delay" in out.reason
    # a rig that declares its stamps exposure instants is taken at its word (camera_stamps "auto"): no profile, and
    # these late stamps then go into the translation
    declared = Rig.model_validate({**rig.model_dump(), "sensors": [
        {**s.model_dump(), "stamp_source": "exposure"} if s.type == "camera" else s.model_dump()
        for s in rig.sensors]})
    trusted, (_, t_trusted) = _calibrate(declared, efs, prior)
    assert trusted.report.timing is None and t_trusted > t0


def _two_speeds(tmp_path: Path, delay_ms: float) -> tuple[Rig, list]:
    """Edge frames of two drives of 8 frames each, at 5 and at 15 m/s: a log whose speed changes, where a camera
    delay moves the views of the fast frames three times as far as the slow ones' (a translation moves all alike)."""
    rig = Rig.load("rigs/synthetic_surround6.json")
    efs = []
    for k, v in enumerate((5.0, 15.0)):
        cfg = SimConfig(camera_trigger="azimuth", speed_mps=(v, v))
        frames = list(simulate(rig, 8, 3600 + k, cfg))
        if delay_ms:
            delay_images(frames, round(delay_ms * 1e6), 3600 + k, cfg)
        got = list(iter_frames(open_log(write_log(tmp_path / f"drive{k}.mcap", rig, frames, odometry_frame="odom")),
                               rig))
        fill_motion(got, LID, rig.base_T(LID))
        efs += edge_frames(rig, got, LID)
    return rig, efs


@pytest.fixture(scope="module")
def late_two_speeds(tmp_path_factory):
    return _two_speeds(tmp_path_factory.mktemp("late"), 20.0)


@pytest.mark.slow
def test_late_stamps_on_a_drive_that_changes_speed_are_estimated(late_two_speeds):
    rig, efs = late_two_speeds
    truth = rig.base_T(LID)
    # the true rig: without the profile its first decision is inconclusive (no pose fits both speeds' frames)
    out = edge_stage(rig, efs, truth, truth, CalibrationOptions())
    timing = out.report.timing
    assert timing is not None and timing.basis == "estimated"
    assert timing.delay_s == pytest.approx(-0.02, abs=0.003)
    assert out.verdict == "confirmed" and np.array_equal(out.pose, truth)
    assert "-20 ms from its stamp" in out.reason and "rules out images captured at their stamps" in out.reason
    # a drifted prior on the same log: calibrated with the delay, to the truth
    prior = _drifted(truth)
    out, (r, t) = _calibrate(rig, efs, prior)
    assert out.verdict == "calibrated" and r < 0.05 and t < 0.02
    assert out.report.timing.basis == "estimated"
    assert out.report.timing.delay_s == pytest.approx(-0.02, abs=0.003)
    assert out.uncertainty.bound_trans_m >= out.report.timing.reach.trans_m  # the estimate's spread is in the bound
    # the same with the stamps trusted: the delay goes into the translation
    trusted, (_, t_trusted) = _calibrate(rig, efs, prior, camera_stamps="trusted")
    assert trusted.report.timing is None
    assert trusted.verdict != "calibrated" or t_trusted > 2 * t


@pytest.mark.slow
def test_right_stamps_on_a_drive_that_changes_speed_are_ruled_in(tmp_path):
    rig, efs = _two_speeds(tmp_path, 0.0)
    truth = rig.base_T(LID)
    out, (r, t) = _calibrate(rig, efs, _drifted(truth))
    assert out.verdict == "calibrated" and r < 0.05 and t < 0.01  # the whole move, the translation along the drive too
    timing = out.report.timing
    assert timing is not None and timing.basis == "stamps" and timing.delay_s == 0.0
    assert timing.plausible_s[0] <= 0.0 <= timing.plausible_s[1]
    assert timing.plausible_s[1] - timing.plausible_s[0] <= 0.02  # the log rules the other delays out
    assert timing.reach.trans_m <= CalibrationOptions().max_bound_m


@pytest.fixture(scope="module")
def one_late_camera(tmp_path_factory):
    """A steady drive whose cam_front_left images are stamped 30 ms after their capture; the others are right."""
    return _drive(tmp_path_factory.mktemp("one_late"), {"cam_front_left": 30.0})


@pytest.mark.slow
def test_a_camera_stamped_late_against_the_others_is_named(one_late_camera):
    rig, efs = one_late_camera
    truth = rig.base_T(LID)
    calls = _camera_calls(rig, efs, truth, CalibrationOptions())
    late = calls["cam_front_left"]
    assert late.status == "suspect" and late.timing is not None and late.timing.off
    assert late.timing.delay_s == pytest.approx(-0.03, abs=0.004)  # captured 30 ms before its stamp
    assert late.timing.plausible_s[0] <= -0.03 <= late.timing.plausible_s[1] < 0.0
    assert "check this camera's stamps" in late.message and "-30 ms" in late.message
    for cid, call in calls.items():  # the others: on time, and not blamed
        if cid != "cam_front_left":
            assert call.timing is not None and not call.timing.off, cid
            assert abs(call.timing.delay_s) <= 0.004, cid
            assert call.timing.others_s == pytest.approx(0.0, abs=0.004)
    # a camera turned 2° in the rig (its extrinsic wrong, its stamps right) is an extrinsic suspect: its views against
    # the result prefer some delay too, but turning it explains them better
    turned = rig.base_T("cam_back_left").copy()
    turned[:3, :3] = turned[:3, :3] @ axis_angle_to_matrix(np.radians([0.0, 2.0, 0.0]))
    bad = rig.with_sensor_pose("cam_back_left", turned, "prior")
    calls = _camera_calls(bad, efs, truth, CalibrationOptions())
    assert calls["cam_back_left"].status == "suspect" and calls["cam_back_left"].timing is None
    assert "check its extrinsic" in calls["cam_back_left"].message
    assert calls["cam_front_left"].timing.off
    # stamps trusted (a synchronised rig): each camera is still checked against the others, and the one whose stamps
    # disagree is named the same way, with what the trust was based on
    trusted = _camera_calls(rig, efs, truth, CalibrationOptions(camera_stamps="trusted"))
    named = trusted["cam_front_left"]
    assert named.status == "suspect" and named.timing.off
    assert named.timing.delay_s == pytest.approx(late.timing.delay_s, abs=1e-9)  # the same check, relative
    assert "check this camera's stamps" in named.message and "declared exact" in named.message
    assert not any(c.timing.off for cid, c in trusted.items() if cid != "cam_front_left")
    assert "declared exact" not in late.message


@pytest.mark.slow
def test_the_fused_decision_brings_the_late_camera_back_at_its_delay(one_late_camera):
    """By default the late camera's views count again, taken as captured at its own delay from the others'; with
    late_cameras="left_out" it is left out. Either way it is reported suspect for its stamps."""
    rig, efs = one_late_camera
    truth = rig.base_T(LID)
    out = edge_stage(rig, efs, truth, truth, CalibrationOptions())
    assert out.verdict == "confirmed" and np.array_equal(out.pose, truth)
    assert out.report.excluded_cameras == []
    late = out.cameras["cam_front_left"]
    assert late.status == "suspect" and late.timing.off
    assert "the decision uses its images as captured -3" in late.message  # -30 ms, to the grid's refinement
    assert "cam_front_left taken as captured -3" in out.reason
    out = edge_stage(rig, efs, truth, truth, CalibrationOptions(late_cameras="left_out"))
    assert out.verdict == "confirmed" and out.report.excluded_cameras == ["cam_front_left"]
    assert out.cameras["cam_front_left"].timing.off and "the decision uses" not in out.cameras["cam_front_left"].message


@pytest.mark.slow
def test_a_camera_a_frame_late_is_found_past_the_common_grid(one_late_camera):
    """The late camera moved on by 80 ms more (its images now look captured 110 ms before their instants, as a
    driver that stamps one frame late at 9 Hz makes them): past the common profile's ±80 ms grid, its own delay is
    still found, with the others' unchanged."""
    from calibbev.engine.edges import _delayed

    rig, efs = one_late_camera
    truth = rig.base_T(LID)
    calls = _camera_calls(rig, _delayed(efs, {"cam_front_left": 0.08}), truth, CalibrationOptions())
    late = calls["cam_front_left"].timing
    assert calls["cam_front_left"].status == "suspect" and late.off
    assert late.delay_s - late.others_s == pytest.approx(-0.11, abs=0.008)
    assert f"captured {round(1e3 * late.delay_s):+d} ms from their stamps" in calls["cam_front_left"].message
    for cid, call in calls.items():
        if cid != "cam_front_left":
            assert not call.timing.off and abs(call.timing.delay_s) <= 0.004, cid


@pytest.mark.slow
def test_one_cameras_own_delay_moves_its_views_alone(one_late_camera):
    """_delayed with a camera -> delay mapping: that camera's views are those of every camera delayed by its delay,
    the others' are as they were; at its true delay (-30 ms) the late camera's edges line up with the true pose
    better than at its stamps."""
    from calibbev.edge_align import EdgeProblem
    from calibbev.engine.edges import _delayed

    rig, efs = one_late_camera
    truth = rig.base_T(LID)
    cams = [c.id for c in rig.cameras]
    one = _delayed(efs, {"cam_front_left": -0.03})
    for cid in cams:
        want = _views(rig, _delayed(efs, -0.03) if cid == "cam_front_left" else efs, [cid], truth)[0]
        got = _views(rig, one, [cid], truth)[0]
        assert len(got) == len(want) > 0
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.c_T_a, b.c_T_a)
            np.testing.assert_array_equal(a.samples.xyz, b.samples.xyz)
    at = {name: EdgeProblem(_views(rig, fr, ["cam_front_left"], truth)[0]).view_costs(truth, truth, 3.0)
          for name, fr in (("stamps", efs), ("delay", one))}
    counts = at["stamps"][1]
    assert np.sum(at["delay"][0] * counts) < 0.97 * np.sum(at["stamps"][0] * counts)


@pytest.mark.slow
def test_right_stamps_blame_no_camera(tmp_path):
    rig, efs = _drive(tmp_path, 0.0)
    calls = _camera_calls(rig, efs, rig.base_T(LID), CalibrationOptions())
    assert calls and all(c.timing is not None and not c.timing.off and abs(c.timing.delay_s) <= 0.004
                         for c in calls.values())
    # fewer frames than a decision needs (7): no camera's delay is reported (its profile would be noise)
    few = _camera_calls(rig, efs[:5], rig.base_T(LID), CalibrationOptions())
    assert few and all(c.timing is None for c in few.values())


@pytest.mark.slow
def test_images_restamped_at_the_sweep_show_each_cameras_capture_offset(tmp_path):
    """A surround rig whose cameras fire as the beam passes them (-50 to +50 ms from the sweep), written by a driver
    that stamps every image with the sweep's time, and no odometry: every camera looks captured at the sweep, so the
    engine computes no camera motion. Registered for their velocity, the frames still let each camera's delay be
    measured against the others', and it is the capture offset the stamps hid (the simulator's trigger schedule)."""
    rig = Rig.load("rigs/synthetic_surround6.json")
    cfg = SimConfig(camera_trigger="azimuth", camera_offset_ns=50_000_000, speed_mps=(12.0, 12.0))
    offsets = trigger_offsets_ns(rig, cfg)
    assert max(offsets.values()) - min(offsets.values()) > 60e6  # the cameras really fire apart
    frames = list(simulate(rig, 8, 3501, cfg))
    delay_images(frames, {c: -o for c, o in offsets.items()}, 3501, cfg)  # each stamped at the sweep
    assert all(im.stamp_ns == f.timestamp_ns for f in frames for im in f.images.values())
    got = list(iter_frames(open_log(write_log(tmp_path / "restamped.mcap", rig, frames)), rig))
    truth = rig.base_T(LID)
    fill_motion(got, LID, truth)
    assert all(c.timing is None for c in _camera_calls(rig, edge_frames(rig, got, LID), truth,
                                                       CalibrationOptions()).values())  # before: nothing to test
    fill_motion(got, LID, truth, velocity=True)
    efs = edge_frames(rig, got, LID)
    assert sum(ef.registered_velocity is not None for ef in efs) == 7  # (the first has no sweep before it)
    calls = _camera_calls(rig, efs, truth, CalibrationOptions())
    timed = {cid: call for cid, call in calls.items() if call.timing is not None}
    # (a camera whose own solution takes the offset up as a turn or a focal scale disagrees with the result: no delay)
    assert len(timed) >= 4
    for cid, call in timed.items():
        assert call.timing.delay_s == pytest.approx(offsets[cid] * 1e-9, abs=0.005), cid  # captured o after its stamp
        if abs(call.timing.delay_s - call.timing.others_s) >= 0.02:  # 0.24 m at 12 m/s from the others' median
            assert call.status == "suspect" and call.timing.off and "check this camera's stamps" in call.message, cid
    assert sum(c.timing.off for c in timed.values()) >= 2
    # cameras whose stamps are off put every camera's in doubt: the decision is profiled over a common delay too,
    # and the move the hidden offsets bias the fused solution into (0.2 m, without that profile) is not made; most
    # cameras disagree, and the reason points at the stamps
    out = edge_stage(rig, efs, truth, truth, CalibrationOptions())
    assert out.verdict == "inconclusive" and np.array_equal(out.pose, truth)
    assert "for their stamps" in out.reason and "the sweep's time" in out.reason


@pytest.mark.slow
def test_calibrate_tests_the_stamps_of_images_taken_at_the_sweep(tmp_path, tiny_checkpoint):
    """calibrate() on a log whose cameras all fire at the sweep and that has no odometry: its frames are registered
    for their velocity (the ego-motion line says so), and every camera's delay is measured and found right."""
    from calibbev.engine import McapSource, calibrate, load_model

    rig = Rig.load("rigs/synthetic_surround6.json")
    source = McapSource(path=write_log(tmp_path / "at_sweep.mcap", rig,
                                       simulate(rig, 8, 3502, SimConfig(speed_mps=(12.0, 12.0)))))
    opts = CalibrationOptions(max_frames=8, per_camera_frames=2, bootstrap=10, overlays=False)
    (lr,) = calibrate(rig, source, opts, model=load_model(tiny_checkpoint)).lidars
    line = next(w for w in lr.warnings if w.startswith("ego-motion"))
    assert "velocity of the frames captured at the sweep (for the per-camera delay check): registration 8" in line
    timed = [c for c in lr.cameras if c.timing is not None]
    assert len(timed) >= 4  # (a camera whose own solution disagrees with the result reports none)
    assert all(abs(c.timing.delay_s) <= 0.004 and not c.timing.off for c in timed)
    assert lr.edge_alignment.timing is None  # no common profile: no camera's stamps were found off


@pytest.mark.slow
def test_checked_stamps_profile_a_log_stamped_at_the_sweep(tmp_path):
    """Images stamped at the sweep, no odometry, a drifted prior: by default (auto) the common delay is not profiled
    while no camera is off; with the stamps explicitly "checked" it is, with the velocity registered for it."""
    rig = Rig.load("rigs/synthetic_surround6.json")
    path = write_log(tmp_path / "at_sweep.mcap", rig, simulate(rig, 8, 3501, SimConfig(speed_mps=(12.0, 12.0))))
    got = list(iter_frames(open_log(path), rig))
    truth = rig.base_T(LID)
    fill_motion(got, LID, truth, velocity=True)
    efs = edge_frames(rig, got, LID)
    assert all(ef.velocity is None for ef in efs) and sum(ef.registered_velocity is not None for ef in efs) == 7
    prior = _drifted(truth)
    auto = edge_stage(rig, efs, prior, prior, CalibrationOptions())
    assert auto.verdict == "calibrated" and auto.report.timing is None
    checked = edge_stage(rig, efs, prior, prior, CalibrationOptions(camera_stamps="checked"))
    timing = checked.report.timing
    assert timing is not None and 11.0 < timing.speeds_mps[0] <= timing.speeds_mps[1] < 14.0  # the registered velocity
