"""Synchronisation: nearest image within tolerance, jitter, drops, tolerance boundaries, partial frames, streaming
emission and bounded buffers; end to end through written logs."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.mcap_frames import iter_frames, sync
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_sync import Entry, StreamSynchronizer, SyncOptions, SyncReport
from calibbev.data.mcap_write import McapLogWriter
from calibbev.errors import BadInputError
from tests.calibbev.data.mcap_testlib import T0, make_frames, small_rig

MS = 1_000_000


def brute_force(sweeps, images, tol):
    """Reference: for every sweep, the nearest image of each camera within tol (ties -> earlier)."""
    out = []
    for t in sweeps:
        got = {}
        for cam, stamps in images.items():
            cands = [(abs(s - t), s) for s in stamps if abs(s - t) <= tol]
            if cands:
                got[cam] = min(cands)[1]
        out.append((t, got))
    return out


def run_sync(messages, cameras, opt, others=(), ended=()):
    """messages: (sensor, stamp, log_time) in file order -> (emitted [(sweep stamp, {cam: stamp})], report, max
    buffered)."""
    rep = SyncReport()
    s = StreamSynchronizer(cameras, "lidar", ["lidar", *others], opt, rep, ended=ended)
    out, peak = [], 0
    for sensor, stamp, log_time in messages:
        for done in s.add(sensor, Entry(stamp, log_time, None)):
            out.append((done.sweep.stamp_ns, {c: e.stamp_ns for c, e in {**done.images, **done.clouds}.items()}))
        peak = max(peak, max(len(b) for b in s.buffers.values()), len(s.pending))
    for done in s.finish():
        out.append((done.sweep.stamp_ns, {c: e.stamp_ns for c, e in {**done.images, **done.clouds}.items()}))
    return out, rep, peak


def interleave(sweeps, images):
    """Messages in log-time order (log time = stamp)."""
    msgs = [("lidar", t, t) for t in sweeps] + [(c, t, t) for c, ts in images.items() for t in ts]
    return sorted(msgs, key=lambda m: (m[2], m[0] != "lidar"))


@pytest.mark.parametrize("seed", range(6))
def test_matches_brute_force_with_jitter_and_drops(seed):
    rng = np.random.default_rng(seed)
    sweeps = [T0 + i * 100 * MS + int(rng.integers(-3, 4)) * MS for i in range(40)]
    images = {}
    for c, rate_ms in (("cam_a", 33), ("cam_b", 50), ("cam_c", 100)):
        ts = T0 + np.arange(0, 4000, rate_ms) * MS + rng.integers(-8, 9, len(range(0, 4000, rate_ms))) * MS
        keep = rng.random(len(ts)) > 0.15  # drop 15 % of images
        images[c] = sorted(int(t) for t in ts[keep])
    tol = 20 * MS
    opt = SyncOptions(tolerance_ns=tol, allow_partial=True)
    out, rep, peak = run_sync(interleave(sweeps, images), list(images), opt)
    want = [(t, m) for t, m in brute_force(sweeps, images, tol) if m]
    assert out == want
    assert rep.frames_synced == 0  # counted by the frame pass, not the synchroniser
    assert rep.sweeps_seen == len(sweeps)
    assert sum(rep.missing.values()) == 0  # missing is counted on materialisation
    assert peak <= 20  # buffers stay bounded (a few images per camera, one or two pending sweeps)
    # every image is either used or counted once with a reason
    used = {(c, s) for _, m in out for c, s in m.items()}
    counted = sum(rep.skipped_images.values())
    assert counted == sum(len(v) for v in images.values()) - len(used)
    assert set(rep.skipped_images) <= {f"{r}:{c}" for r in ("not_nearest", "outside_window") for c in images}
    assert rep.sweeps_skipped == 0


def test_required_cameras_skip_sweeps_and_name_the_camera():
    sweeps = [T0, T0 + 100 * MS, T0 + 200 * MS]
    images = {"cam_a": [T0 + 1 * MS, T0 + 101 * MS, T0 + 201 * MS], "cam_b": [T0 + 2 * MS, T0 + 202 * MS]}
    out, rep, _ = run_sync(interleave(sweeps, images), ["cam_a", "cam_b"], SyncOptions(allow_partial=False))
    assert [t for t, _ in out] == [T0, T0 + 200 * MS]
    assert rep.sweeps_skipped == 1 and rep.skipped_sweeps == {"no_image:cam_b": 1}
    assert rep.skipped_images == {"sweep_skipped:cam_a": 1}
    out, rep, _ = run_sync(interleave(sweeps, images), ["cam_a", "cam_b"], SyncOptions(required_cameras=["cam_a"]))
    assert [sorted(m) for _, m in out] == [["cam_a", "cam_b"], ["cam_a"], ["cam_a", "cam_b"]]
    with pytest.raises(BadInputError, match="cam_z"):
        run_sync([], ["cam_a"], SyncOptions(required_cameras=["cam_z"]))


@pytest.mark.parametrize("dt_ms,matched", [(49.999999, True), (50, True), (50.000001, False), (-50, True)])
def test_tolerance_boundary_is_inclusive(dt_ms, matched):
    dt = round(dt_ms * MS)
    # a single sweep: no period to estimate, so the default is a nearest-stamp match within 50 ms
    out, rep, _ = run_sync([("lidar", T0, T0), ("cam_a", T0 + dt, T0 + dt)], ["cam_a"],
                           SyncOptions(allow_partial=False))
    assert bool(out) == matched
    assert rep.timing is not None and rep.timing.convention_source == "unknown_period"
    if not matched:
        assert rep.skipped_sweeps == {"no_image:cam_a": 1} and rep.skipped_images == {"outside_window:cam_a": 1}


def test_tie_goes_to_the_earlier_image():
    out, _, _ = run_sync([("cam_a", T0 - 5 * MS, 0), ("lidar", T0, 1), ("cam_a", T0 + 5 * MS, 2)], ["cam_a"],
                         SyncOptions())
    assert out == [(T0, {"cam_a": T0 - 5 * MS})]


def test_frames_are_emitted_as_soon_as_every_camera_is_past_the_window():
    rep = SyncReport()
    s = StreamSynchronizer(["a", "b"], "lidar", ["lidar"], SyncOptions(tolerance_ns=10 * MS), rep)
    assert s.add("lidar", Entry(T0, T0, None)) == []
    assert s.add("a", Entry(T0 + 2 * MS, T0, None)) == []
    assert s.add("b", Entry(T0 - 1 * MS, T0, None)) == []
    assert s.add("a", Entry(T0 + 11 * MS, T0, None)) == []  # b may still send something nearer
    [done] = s.add("b", Entry(T0 + 10 * MS + 1, T0, None))  # now nothing nearer can come
    assert {c: e.stamp_ns for c, e in done.images.items()} == {"a": T0 + 2 * MS, "b": T0 - 1 * MS}


def test_silent_camera_is_bounded_by_pending_and_latency_limits():
    # cam_b never publishes: sweeps must not pile up without bound
    msgs = []
    for i in range(100):
        t = T0 + i * 100 * MS
        msgs += [("lidar", t, t), ("cam_a", t + MS, t + MS)]
    opt = SyncOptions(allow_partial=True, max_pending_sweeps=4, max_latency_ns=10**15)
    out, rep, peak = run_sync(msgs, ["cam_a", "cam_b"], opt)
    assert len(out) == 100 and peak <= 5
    assert all(set(m) == {"cam_a"} for _, m in out) and rep.sweeps_skipped == 0
    opt = SyncOptions(allow_partial=True, max_latency_ns=250 * MS)
    out, _, peak = run_sync(msgs, ["cam_a", "cam_b"], opt)
    assert len(out) == 100 and peak <= 6
    out, _, peak = run_sync(msgs, ["cam_a", "cam_b"], SyncOptions(allow_partial=True), ended=["cam_b"])
    assert len(out) == 100 and peak <= SyncOptions().warmup_sweeps + 1  # the timing model's warm-up holds 5 sweeps
    out, _, peak = run_sync(msgs, ["cam_a", "cam_b"], SyncOptions(tolerance_ns=50 * MS), ended=["cam_b"])
    assert len(out) == 100 and peak <= 3  # a fixed tolerance needs no warm-up


def test_buffers_bounded_before_the_reference_lidar_starts():
    msgs = [("cam_a", T0 + i * MS, T0 + i * MS) for i in range(500)] + [("lidar", T0 + 499 * MS, T0 + 499 * MS)]
    out, rep, peak = run_sync(msgs, ["cam_a"], SyncOptions(max_buffered=10))
    assert peak <= 11 and rep.skipped_images["buffer_overflow:cam_a"] == 490
    assert out == [(T0 + 499 * MS, {"cam_a": T0 + 499 * MS})]


def test_other_lidars_matched_to_nearest_sweep():
    msgs = [("lidar", T0, T0), ("lidar_b", T0 - 30 * MS, T0), ("lidar_b", T0 + 20 * MS, T0),
            ("lidar_b", T0 + 120 * MS, T0), ("lidar", T0 + 100 * MS, T0), ("cam_a", T0, T0),
            ("cam_a", T0 + 99 * MS, T0), ("cam_a", T0 + 300 * MS, T0), ("lidar_b", T0 + 300 * MS, T0)]
    out, rep, _ = run_sync(msgs, ["cam_a"], SyncOptions(), others=["lidar_b"])
    assert out == [(T0, {"cam_a": T0, "lidar_b": T0 + 20 * MS}),
                   (T0 + 100 * MS, {"cam_a": T0 + 99 * MS, "lidar_b": T0 + 120 * MS})]
    assert rep.skipped_sweeps["not_nearest:lidar_b"] == 1


# ----------------------------------------------------------------------------------------------------------------------
# End to end through logs
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig(rigs_dir):
    return small_rig(rigs_dir, n_cameras=3)


def test_log_with_jitter_and_dropped_images(tmp_path, rig):
    rng = np.random.default_rng(4)
    frames = make_frames(rig, 12, seed=5)
    cams = [c.id for c in rig.cameras]
    dropped = {(3, cams[1]), (7, cams[2]), (8, cams[2])}
    far = {(10, cams[0])}  # stamped outside the tolerance (45 ms; the next sweep is 55 ms away)
    expect_offsets = {}
    out_frames = []
    for i, f in enumerate(frames):
        imgs = {}
        for c, img in f.images.items():
            if (i, c) in dropped:
                continue
            off = int(rng.integers(-20, 21)) * MS if (i, c) not in far else 45 * MS
            imgs[c] = CameraImage(img.image, f.timestamp_ns + off)
            expect_offsets[(i, c)] = off
        out_frames.append(Frame(f.timestamp_ns, imgs, f.clouds, index=i))
    path = tmp_path / "j.mcap"
    with McapLogWriter(path, rig) as w:
        for f in out_frames:
            w.write_frame(f)
    log = open_log(path)
    got = list(iter_frames(log, rig, SyncOptions(tolerance_ns=40 * MS, allow_partial=False)))
    bad = {3, 7, 8, 10}
    assert [f.timestamp_ns for f in got] == [f.timestamp_ns for i, f in enumerate(frames) if i not in bad]
    for g in got:
        i = (g.timestamp_ns - T0) // (100 * MS)
        for c in cams:
            assert g.meta["offsets_ns"][c] == expect_offsets[(i, c)]
            np.testing.assert_array_equal(g.images[c].image, frames[i].images[c].image)
    rep = log.sync_report
    assert rep.skipped_sweeps == {f"no_image:{cams[1]}": 1, f"no_image:{cams[2]}": 2, f"no_image:{cams[0]}": 1}
    assert rep.sweeps_skipped == 4 and rep.frames_synced == 8
    orphans = {}  # images of the cameras that were there, in the sweeps that were skipped
    for i in bad:
        for c in cams:
            if (i, c) not in dropped and (i, c) not in far:
                orphans[f"sweep_skipped:{c}"] = orphans.get(f"sweep_skipped:{c}", 0) + 1
    assert rep.skipped_images == {f"outside_window:{cams[0]}": 1, **orphans}

    partial = list(iter_frames(log, rig, SyncOptions(tolerance_ns=40 * MS, allow_partial=True)))
    assert len(partial) == 12
    assert log.sync_report.missing == {cams[1]: 1, cams[2]: 2, cams[0]: 1}
    assert sorted(partial[3].images) == sorted(set(cams) - {cams[1]})

    dry = sync(log, rig, SyncOptions(tolerance_ns=40 * MS, allow_partial=False))
    assert dry.frames_synced == 8 and dry.skipped == rep.skipped
    assert log.sync_report is dry  # the dry run's report is also the log's latest


def test_stamp_source_log_time_vs_header(tmp_path, rig):
    """Header stamps drive the sync by default; with stamp_source='log_time' the MCAP log time does."""
    frames = make_frames(rig, 3, seed=1)
    path = tmp_path / "s.mcap"
    with McapLogWriter(path, rig) as w:
        for f in frames:
            w.write_frame(f)
    log = open_log(path)
    a = list(iter_frames(log, rig))
    assert log.sync_report.stamp_sources == {"header": 3 * (1 + len(rig.cameras))}
    b = list(iter_frames(log, rig, SyncOptions(stamp_source="log_time")))
    assert log.sync_report.stamp_sources == {"log_time": 3 * (1 + len(rig.cameras))}
    assert [f.timestamp_ns for f in a] == [f.timestamp_ns for f in b]  # the writer sets log time = stamp


def test_zero_header_stamp_falls_back_to_log_time(tmp_path, rig):
    from mcap_ros2.writer import Writer

    from calibbev.data.mcap_write import ROS2_MSGDEFS

    path = tmp_path / "z.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        img_s = w.register_msgdef("sensor_msgs/msg/Image", ROS2_MSGDEFS["sensor_msgs/msg/Image"])
        pc_s = w.register_msgdef("sensor_msgs/msg/PointCloud2", ROS2_MSGDEFS["sensor_msgs/msg/PointCloud2"])
        pts = np.array([[1, 2, 3, 4]], np.float32)
        hdr = {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "lidar_top"}
        fields = [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")]
        w.write_message("/lidar_top/points", pc_s, {"header": hdr, "height": 1, "width": 1, "fields": fields,
                                                    "is_bigendian": False, "point_step": 16, "row_step": 16,
                                                    "data": pts.tobytes(), "is_dense": True}, log_time=T0)
        for c in rig.cameras:
            w.write_message(c.topic, img_s, {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": c.frame_id},
                                             "height": 48, "width": 64, "encoding": "mono8", "is_bigendian": 0,
                                             "step": 64, "data": bytes(64 * 48)}, log_time=T0 + 3 * MS)
        w.finish()
    log = open_log(path)
    [f] = list(iter_frames(log, rig))
    assert f.timestamp_ns == T0 and all(im.stamp_ns == T0 + 3 * MS for im in f.images.values())
    assert log.sync_report.stamp_sources == {"log_time": 1 + len(rig.cameras)}
    np.testing.assert_array_equal(f.clouds["lidar_top"].points, [[1, 2, 3, 0]])  # no intensity field -> 0


def test_unmatched_and_mismatched_sensors_are_reported(tmp_path, rig, rigs_dir):
    frames = make_frames(rig, 2, seed=2)
    path = tmp_path / "u.mcap"
    with McapLogWriter(path, rig) as w:
        for f in frames:
            w.write_frame(f)
    d = rig.to_dict()
    d["sensors"][0] = {**d["sensors"][0], "topic": "/cam_front/camera_info", "frame_id": "nowhere"}
    d["sensors"][1] = {**d["sensors"][1], "topic": "/no/such/topic", "frame_id": "nowhere2"}
    from calibbev.rig import Rig

    other = Rig.parse(d)
    log = open_log(path)
    kept = list(iter_frames(log, other))  # by default a frame lacking cameras keeps the others
    unmatched = {d["sensors"][0]["id"], d["sensors"][1]["id"]}
    assert len(kept) == 2 and all(not unmatched & set(f.images) and len(f.images) == len(rig.cameras) - 2
                                  for f in kept)
    assert log.sync_report.skipped["cameras"] == {f"missing:{c}": 2 for c in sorted(unmatched)}
    assert list(iter_frames(log, other, SyncOptions(allow_partial=False))) == []
    rep = log.sync_report
    assert "carries sensor_msgs/msg/CameraInfo" in rep.sensors_unmatched[d["sensors"][0]["id"]]
    assert "/no/such/topic is not in the log" in rep.sensors_unmatched[d["sensors"][1]["id"]]
    assert rep.skipped_sweeps[f"no_image:{d['sensors'][0]['id']}"] == 2
    small = small_rig(rigs_dir, width=32, height=24, n_cameras=3)  # wrong image size
    assert list(iter_frames(log, small, SyncOptions(allow_partial=False))) == []
    assert log.sync_report.skipped_images[f"size_mismatch:{small.cameras[0].id}"] == 2


def test_empty_cloud_and_lidar_only_rig(tmp_path, rig):
    frames = make_frames(rig, 2, seed=3)
    frames[1].clouds["lidar_top"] = LidarSweep(np.zeros((5, 4), np.float32), frames[1].timestamp_ns)  # all at origin
    path = tmp_path / "e.mcap"
    with McapLogWriter(path, rig) as w:
        for f in frames:
            w.write_frame(f)
    log = open_log(path)
    assert len(list(iter_frames(log, rig))) == 1
    assert log.sync_report.skipped_sweeps == {"empty_cloud:lidar_top": 1}
    assert log.sync_report.points_dropped == {"origin": 5}
    from calibbev.rig import Rig

    d = rig.to_dict()
    d["sensors"] = [s for s in d["sensors"] if s["type"] == "lidar"]
    lidar_only = list(iter_frames(log, Rig.parse(d)))
    assert len(lidar_only) == 1 and lidar_only[0].images == {}
