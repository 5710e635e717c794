"""Surround-rig sync: sweep period, stamp convention and per-camera phase, checked against the pairing a log was
generated with (each image belongs to a known sweep), in the stream and end to end through written MCAP logs."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data.frame import Frame
from calibbev.data.mcap_decode import CloudLayout, PointField, point_time_span
from calibbev.data.mcap_frames import iter_frames, sync
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_sync import Entry, StreamSynchronizer, SyncOptions, SyncReport
from calibbev.data.mcap_write import write_log
from calibbev.data.sweep_timing import estimate_period, place_group, sensor_phase
from tests.calibbev.data.mcap_testlib import T0, make_frames, small_rig

MS = 1_000_000
P = 100 * MS


def test_period_is_robust_to_jitter_and_dropped_sweeps():
    rng = np.random.default_rng(0)
    stamps = [T0 + i * P + int(rng.integers(-2, 3)) * MS for i in range(60) if i % 7 != 3]  # every 7th dropped
    assert abs(estimate_period(stamps) - P) <= 1 * MS
    assert estimate_period([T0]) is None and estimate_period([T0, T0]) is None


@pytest.mark.parametrize("phase_ms", [-49, -20, 0, 3, 37, 49])
def test_phase_is_the_circular_mean(phase_ms):
    rng = np.random.default_rng(phase_ms + 100)
    sweeps = [T0 + i * P for i in range(30)]
    imgs = [t + phase_ms * MS + int(rng.integers(-2, 3)) * MS for t in sweeps]
    ph, spread = sensor_phase(imgs, sweeps, P)
    d = (ph - phase_ms * MS + P / 2) % P - P / 2  # circular difference
    assert abs(d) <= 1.5 * MS and spread < 3 * MS


def test_group_placement_puts_the_cameras_in_the_sweep_that_covers_them():
    # end-stamped sweep, cameras triggered as the LiDAR passes them: 20 ... 100 ms before the stamp
    fire = {"c0": -100, "c1": -84, "c2": -68, "c3": -52, "c4": -36, "c5": -20}
    phases = {k: ((v * MS + P / 2) % P) - P / 2 for k, v in fire.items()}
    got = place_group(phases, -P, P)
    assert {k: round(v / MS) for k, v in got.items()} == fire
    # the same phases under a start-stamped sweep: 0 ... 80 ms after
    got = place_group(phases, 0, P)
    assert {k: round(v / MS) for k, v in got.items()} == {k: v + 100 for k, v in fire.items()}
    # cameras that fire at the stamp with jitter either side stay with that stamp's sweep
    at_stamp = {"a": -2 * MS, "b": 1 * MS, "c": 2 * MS}
    assert place_group(at_stamp, -P, P) == at_stamp and place_group(at_stamp, 0, P) == at_stamp


def _stream(fire_ms: dict[str, float], *, n: int = 40, seed: int = 0, log_latency_ms: float = 0.0,
            drop: float = 0.1, drift_ms_per_sweep: float = 0.0):
    """Messages (sensor, stamp, log_time) of ``n`` sweeps with cameras firing at ``fire_ms`` from their sweep's
    stamp, and the truth: sweep stamp -> {camera: image stamp}."""
    rng = np.random.default_rng(seed)
    msgs, truth = [], {}
    for i in range(n):
        t = T0 + i * P
        truth[t] = {}
        for c, f in fire_ms.items():
            if rng.random() < drop:
                continue
            s = t + int((f + drift_ms_per_sweep * i) * MS) + int(rng.integers(-2, 3)) * MS
            truth[t][c] = s
            msgs.append((c, s, s + int(rng.integers(1, 5)) * MS))
        msgs.append(("lidar", t, t + int(log_latency_ms * MS)))
    msgs.sort(key=lambda m: m[2])  # file order = log time
    return msgs, truth


def _run(msgs, cameras, opt):
    rep = SyncReport()
    s = StreamSynchronizer(cameras, "lidar", ["lidar"], opt, rep)
    out = {}
    for sensor, stamp, log_time in msgs:
        for d in s.add(sensor, Entry(stamp, log_time, None)):
            out[d.sweep.stamp_ns] = {c: e.stamp_ns for c, e in d.images.items()}
    for d in s.finish():
        out[d.sweep.stamp_ns] = {c: e.stamp_ns for c, e in d.images.items()}
    return out, rep


@pytest.fixture
def rig(rigs_dir):
    return small_rig(rigs_dir)


FIRE_BEFORE = {"c0": -100, "c1": -84, "c2": -68, "c3": -52, "c4": -36, "c5": -20}


def test_cameras_firing_up_to_a_period_before_the_stamp_pair_with_their_own_sweep():
    msgs, truth = _stream(FIRE_BEFORE)
    out, rep = _run(msgs, list(FIRE_BEFORE), SyncOptions())
    assert rep.timing.convention == "end" and rep.timing.convention_source == "assumed"
    assert abs(rep.timing.period_ns - P) <= MS
    # the nearest-stamp rule would pair c0..c2 with the previous sweep; every image must be with its own
    want = {t: m for t, m in truth.items() if m}
    assert out == want
    for c, f in FIRE_BEFORE.items():  # the tracked expected offsets
        assert abs(rep.timing.offsets_ns[c] / MS - f) <= 3.0 and rep.timing.spread_ns[c] <= 3 * MS


def test_start_stamped_sweeps_are_recognised_from_log_times():
    fire = {c: f + 100 for c, f in FIRE_BEFORE.items()}  # 0 ... 80 ms after a start stamp
    msgs, truth = _stream(fire, log_latency_ms=105)  # published after the sweep ended
    out, rep = _run(msgs, list(fire), SyncOptions())
    assert (rep.timing.convention, rep.timing.convention_source) == ("start", "log_time")
    assert out == {t: m for t, m in truth.items() if m}
    # told the wrong convention, the pairing shifts by one sweep: the option is honoured
    out, rep = _run(msgs, list(fire), SyncOptions(sweep_stamp="end"))
    assert rep.timing.convention_source == "option" and out != {t: m for t, m in truth.items() if m}


def test_a_slowly_drifting_camera_keeps_its_sweep():
    fire = {"a": -10, "b": -30}
    msgs, truth = _stream(fire, n=60, drop=0.0, drift_ms_per_sweep=-1.0)  # both drift 60 ms, past half a period
    out, _ = _run(msgs, list(fire), SyncOptions())
    assert out == truth


def test_an_explicit_tolerance_is_a_nearest_stamp_match():
    msgs, truth = _stream(FIRE_BEFORE, drop=0.0)
    out, rep = _run(msgs, list(FIRE_BEFORE), SyncOptions(tolerance_ns=50 * MS))
    assert rep.timing.convention == "fixed"
    for t, m in out.items():  # each image with its nearest sweep, not its own
        for s in m.values():
            assert abs(s - t) <= 50 * MS
    assert out != truth


def _log(tmp_path, rig, fire_ms, n=8):
    offs = {c.id: fire_ms[k % len(fire_ms)] * MS for k, c in enumerate(rig.cameras)}
    frames = make_frames(rig, n, seed=3, cam_offsets_ns=offs)
    return write_log(tmp_path / "surround.mcap", rig, frames), frames


def test_surround_log_syncs_every_frame_by_default(tmp_path, rig):
    path, frames = _log(tmp_path, rig, list(FIRE_BEFORE.values()))
    log = open_log(path)
    got = list(iter_frames(log, rig))
    assert [g.timestamp_ns for g in got] == [f.timestamp_ns for f in frames]
    for g, f in zip(got, frames, strict=True):
        assert sorted(g.images) == sorted(f.images)
        for c in f.images:  # the very image that was written for this sweep
            np.testing.assert_array_equal(g.images[c].image, f.images[c].image)
    d = log.sync_report.to_dict()
    assert d["timing"]["period_ms"] == pytest.approx(100.0, abs=0.5) and d["timing"]["stamp_marks"] == "end"
    assert d["skipped"]["cameras"] == {}
    for k, c in enumerate(rig.cameras):  # each camera's offset to its sweep, as written
        assert d["offsets_ms"][c.id]["median"] == pytest.approx(list(FIRE_BEFORE.values())[k % 6], abs=0.01)
    # the old default (a 50 ms nearest-stamp window) loses the cameras firing more than 50 ms early
    report = sync(open_log(path), rig, SyncOptions(tolerance_ns=50 * MS, allow_partial=False))
    assert report.frames_synced < len(frames)


def test_frame_lacking_a_camera_keeps_the_others(tmp_path, rig):
    offs = {c.id: -30 * MS for c in rig.cameras}
    frames = make_frames(rig, 8, seed=4, cam_offsets_ns=offs)
    lacking = rig.cameras[1].id
    frames[4] = Frame(frames[4].timestamp_ns, {c: im for c, im in frames[4].images.items() if c != lacking},
                      frames[4].clouds, index=4)
    log = open_log(write_log(tmp_path / "p.mcap", rig, frames))
    got = list(iter_frames(log, rig))
    assert len(got) == 8 and lacking not in got[4].images and len(got[4].images) == len(rig.cameras) - 1
    assert log.sync_report.skipped["cameras"] == {f"missing:{lacking}": 1}


def _layout(dtype: str, n: int, extra: int = 0) -> CloudLayout:
    return CloudLayout(fields=(PointField("x", 0, "f4"), PointField("y", 4, "f4"), PointField("z", 8, "f4"),
                               PointField("t", 12, dtype)), point_step=12 + np.dtype(dtype).itemsize + extra, width=n)


@pytest.mark.parametrize("dtype,values,stamp,want_ms", [
    ("u4", np.linspace(0, 99e6, 50), T0, (0, 99)),  # Ouster: ns from the scan start
    ("f4", np.linspace(-0.099, 0.0, 50), T0, (-99, 0)),  # relative seconds, end-stamped
    ("f8", (T0 / 1e9) + np.linspace(-0.1, -0.001, 50), T0, (-100, -1)),  # absolute epoch seconds
    ("u4", np.linspace(0, 99_000, 50), T0, (0, 99)),  # µs
    ("u8", T0 + np.linspace(0, 99e6, 50), T0, (0, 99)),  # absolute ns
])
def test_point_time_span_infers_units(dtype, values, stamp, want_ms):
    lay = _layout(dtype, len(values))
    rec = np.zeros(len(values), np.dtype({"names": ["x", "y", "z", "t"], "formats": ["f4", "f4", "f4", dtype],
                                          "offsets": [0, 4, 8, 12], "itemsize": lay.point_step}))
    rec["t"] = values
    lo, hi = point_time_span(rec.tobytes(), lay, stamp)
    assert (lo / MS, hi / MS) == pytest.approx(want_ms, abs=0.5 if dtype != "f8" else 1.0)


def test_point_time_span_of_broken_or_timeless_clouds_is_none():
    lay = _layout("u4", 10)
    assert point_time_span(b"\0" * (lay.point_step * 9), lay, T0) is None  # data shorter than the layout
    bad = CloudLayout(fields=(PointField("x", 0, "f4"), PointField("t", 14, "u4")), point_step=16, width=4)
    assert point_time_span(b"\0" * 64, bad, T0) is None  # field past the point
    none = CloudLayout(fields=(PointField("x", 0, "f4"),), point_step=4, width=4)
    assert point_time_span(b"\0" * 16, none, T0) is None


def test_point_times_fix_the_stamp_convention():
    fire = {"a": 10, "b": 60}
    msgs, truth = _stream(fire, drop=0.0)
    rep = SyncReport()
    s = StreamSynchronizer(list(fire), "lidar", ["lidar"], SyncOptions(), rep)
    out = {}
    for sensor, stamp, log_time in msgs:
        e = Entry(stamp, log_time, None)
        if sensor == "lidar":
            e.span_start_ns = 0.0  # the points say the sweep starts at its stamp
        for d in s.add(sensor, e):
            out[d.sweep.stamp_ns] = {c: x.stamp_ns for c, x in d.images.items()}
    for d in s.finish():
        out[d.sweep.stamp_ns] = {c: x.stamp_ns for c, x in d.images.items()}
    assert (rep.timing.convention, rep.timing.convention_source) == ("start", "point_times")
    assert out == truth


def test_cameras_within_half_a_period_pair_nearest_the_stamp():
    fire = {"a": 21, "b": 21, "c": -9}  # DDAD-like: cameras a little after or before the stamp
    msgs, truth = _stream(fire, drop=0.0)
    out, rep = _run(msgs, list(fire), SyncOptions())
    assert (rep.timing.convention, rep.timing.convention_source) == ("middle", "nearest")
    assert out == truth


def test_arc_width():
    from calibbev.data.sweep_timing import arc_width

    assert arc_width([], P) == 0.0 and arc_width([5 * MS], P) == 0.0
    assert arc_width([-45 * MS, 45 * MS], P) == pytest.approx(10 * MS)  # across the fold at ±P/2
    assert arc_width([v * MS for v in FIRE_BEFORE.values()], P) == pytest.approx(80 * MS)
