"""Per-point times of a sweep (LidarSweep.time_ns): validation, decoding from packed clouds in every unit
convention, the MCAP writer -> reader round trip, and broken time fields (ignored, counted, the sweep still used)."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data import mcap_write
from calibbev.data.frame import MAX_POINT_TIME_NS, Frame, LidarSweep
from calibbev.data.mcap_decode import CloudLayout, PointField, point_time_span, point_times, unpack_sweep
from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_write import ENCODINGS, write_log
from calibbev.errors import BadInputError, ShapeError
from tests.calibbev.data.mcap_testlib import T0, make_frames, small_rig

PTS = np.ones((5, 4), np.float32)


def test_lidar_sweep_time_ns_is_validated():
    t = np.array([-100_000_000, -50_000_000, -1, 0, 3], np.int64)
    assert np.array_equal(LidarSweep(PTS, T0, time_ns=t).time_ns, t)
    assert LidarSweep(PTS, T0).time_ns is None
    LidarSweep(PTS, T0, time_ns=t.astype(np.int32))  # any integer type
    with pytest.raises(ShapeError, match=r"time_ns must be a \(5,\) array"):
        LidarSweep(PTS, T0, time_ns=t[:4])
    with pytest.raises(ShapeError, match=r"time_ns must be a \(5,\) array"):
        LidarSweep(PTS, T0, time_ns=list(t))  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="integer array"):
        LidarSweep(PTS, T0, time_ns=t * 1e-9)
    with pytest.raises(BadInputError, match="absolute times must be made relative"):
        LidarSweep(PTS, T0, time_ns=t + T0)
    with pytest.raises(BadInputError, match="within ±2 s"):
        LidarSweep(PTS, T0, time_ns=np.full(5, MAX_POINT_TIME_NS + 1, np.int64))


def _cloud(dtype: str, values: np.ndarray, xyz: np.ndarray | None = None, name: str = "t"):
    n = len(values)
    step = 12 + np.dtype(dtype).itemsize
    rec = np.zeros(n, np.dtype({"names": ["x", "y", "z", name], "formats": ["f4", "f4", "f4", dtype],
                                "offsets": [0, 4, 8, 12], "itemsize": step}))
    if xyz is None:
        xyz = np.random.default_rng(0).normal(0, 10, (n, 3))
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec[name] = values
    lay = CloudLayout(fields=(PointField("x", 0, "f4"), PointField("y", 4, "f4"), PointField("z", 8, "f4"),
                              PointField(name, 12, dtype)), point_step=step, width=n)
    return rec.tobytes(), lay


WANT = np.linspace(-99_000_000, 0, 40).round().astype(np.int64)  # ns from the stamp: an end-stamped 10 Hz sweep


@pytest.mark.parametrize("dtype,values,tol_ns,name", [
    ("f4", WANT / 1e9, 8, "time"),  # Velodyne: float seconds from the stamp
    ("f8", T0 / 1e9 + WANT / 1e9, 500, "timestamp"),  # Hesai: absolute epoch seconds (float64 holds ~0.2 µs)
    ("i4", WANT, 0, "t"),  # ns from the stamp (the project's writer)
    ("u4", WANT - WANT.min(), 0, "t"),  # Ouster: ns from the scan start (the sweep then starts at the stamp)
    ("u4", (WANT - WANT.min()) // 1000, 0, "offset_time"),  # µs
    ("u8", T0 + WANT, 0, "timestamp"),  # absolute ns
])
def test_every_time_convention_decodes_to_ns_from_the_stamp(dtype, values, tol_ns, name):
    data, lay = _cloud(dtype, values, name=name)
    want = WANT - WANT.min() if dtype == "u4" else WANT
    if name == "offset_time":
        want = (WANT - WANT.min()) // 1000 * 1000
    t, why = point_times(data, lay, T0)
    assert why is None and t.dtype == np.int64
    np.testing.assert_allclose(t, want, atol=tol_ns, rtol=0)
    lo, hi = point_time_span(data, lay, T0)
    assert (lo, hi) == pytest.approx((want.min(), want.max()), abs=tol_ns + 1)


def test_times_stay_with_their_points_when_points_are_dropped():
    xyz = np.random.default_rng(1).normal(0, 10, (40, 3))
    xyz[3] = np.nan  # a non-finite point
    xyz[7] = 0.0  # a "no return" at the origin
    values = WANT.astype(np.float64) / 1e9
    values[3] = np.nan  # the dropped point's time may be broken too
    data, lay = _cloud("f8", values, xyz, name="time")
    pts, ring, t, why = unpack_sweep(data, lay, T0)
    assert why is None and ring is None and len(pts) == len(t) == 38
    np.testing.assert_allclose(t, np.delete(WANT, [3, 7]), atol=1, rtol=0)
    np.testing.assert_allclose(pts[:, :3], np.delete(xyz, [3, 7], axis=0), rtol=1e-6)


@pytest.mark.parametrize("values,why", [
    (np.where(np.arange(40) == 5, np.nan, WANT / 1e9), "nonfinite"),  # a kept point without a time
    (np.linspace(-5.0, 0.0, 40), "implausible"),  # a 5 s sweep: another unit (or a broken clock)
    (T0 / 1e9 + 3600.0 + WANT / 1e9, "implausible"),  # absolute times an hour from the stamp: another clock
])
def test_broken_time_fields_are_ignored_with_their_reason(values, why):
    data, lay = _cloud("f8", values, name="time")
    pts, _, t, got = unpack_sweep(data, lay, T0)
    assert t is None and got == why and len(pts) == 40  # the points are still decoded
    assert point_times(data, lay, T0) == (None, why)


def test_a_time_field_that_does_not_fit_is_unreadable_and_a_cloud_without_one_has_none():
    data, lay = _cloud("f4", WANT / 1e9, name="time")
    bad = CloudLayout(fields=(*lay.fields[:3], PointField("time", lay.point_step - 2, "f4")),
                      point_step=lay.point_step, width=lay.width)
    pts, _, t, why = unpack_sweep(data, bad, T0)
    assert t is None and why == "unreadable" and len(pts) == 40
    plain = CloudLayout(fields=lay.fields[:3], point_step=lay.point_step, width=lay.width)
    assert unpack_sweep(data, plain, T0)[2:] == (None, None)
    assert point_times(data, plain, T0) == (None, None)


@pytest.fixture(scope="module")
def rig(rigs_dir):
    return small_rig(rigs_dir, n_cameras=2)


def _timed(rig, n: int = 3, ring: bool = False) -> list[Frame]:
    """Frames whose sweeps carry per-point times (the second one without), optionally rings too."""
    frames = make_frames(rig, n, seed=5)
    out = []
    for k, f in enumerate(frames):
        s = f.clouds["lidar_top"]
        p = len(s.points)
        t = None if k == 1 else np.linspace(-99_999_999, -k, p).round().astype(np.int64)
        r = (np.arange(p) % 16).astype(np.uint16) if ring else None
        out.append(Frame(f.timestamp_ns, f.images, {"lidar_top": LidarSweep(s.points, s.stamp_ns, r, t)}, index=k))
    return out


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("ring", [False, True])
def test_point_times_round_trip_through_the_writer(tmp_path, rig, encoding, ring):
    frames = _timed(rig, ring=ring)
    log = open_log(write_log(tmp_path / f"t_{encoding}.mcap", rig, frames, encoding=encoding))
    got = list(iter_frames(log, rig))
    assert len(got) == 3 and dict(log.sync_report.point_times_ignored) == {}
    for g, f in zip(got, frames, strict=True):
        a, b = g.clouds["lidar_top"], f.clouds["lidar_top"]
        np.testing.assert_array_equal(a.points, b.points)
        assert (a.ring is None) == (not ring)
        if b.time_ns is None:
            assert a.time_ns is None
        else:
            assert a.time_ns.dtype == np.int64
            np.testing.assert_array_equal(a.time_ns, b.time_ns)


def test_broken_time_fields_in_a_log_are_counted_and_the_sweeps_still_used(tmp_path, rig, monkeypatch):
    """A writer that stores float32 seconds in a ``time`` field: one sweep with a NaN, one in ms (a 100 s
    sweep): those two sweeps come without times, counted per reason with one warning for the topic; the good
    one decodes to within float32's resolution."""
    frames = _timed(rig, 4)
    broken = {0: "nan", 2: "ms"}
    stamps = {f.timestamp_ns: k for k, f in enumerate(frames)}

    def layout(ring, time_ns):
        step, fields = 16, [(name, off, "f4") for name, off in mcap_write._XYZI_FIELDS]
        return (step, fields) if time_ns is None else (step + 4, [*fields, ("time", 16, "f4")])

    current = {}

    def cloud_bytes(points, ring=None, time_ns=None):
        if time_ns is None:
            return np.ascontiguousarray(points, "<f4").tobytes()
        sec = time_ns.astype(np.float64) / 1e9
        how = broken.get(current["k"])
        if how == "nan":
            sec[3] = np.nan
        elif how == "ms":
            sec = sec * 1e3
        rec = np.zeros(len(points), np.dtype([("p", "<f4", 4), ("time", "<f4")]))
        rec["p"], rec["time"] = points, sec
        return rec.tobytes()

    real_write = mcap_write.McapLogWriter.write_frame

    def write_frame(self, frame):
        current["k"] = stamps[frame.timestamp_ns]
        real_write(self, frame)

    monkeypatch.setattr(mcap_write, "_cloud_layout", layout)
    monkeypatch.setattr(mcap_write, "_cloud_bytes", cloud_bytes)
    monkeypatch.setattr(mcap_write.McapLogWriter, "write_frame", write_frame)
    path = write_log(tmp_path / "broken.mcap", rig, frames)
    monkeypatch.undo()
    log = open_log(path)
    got = list(iter_frames(log, rig))
    rep = log.sync_report
    assert len(got) == 4  # every sweep is used
    assert dict(rep.point_times_ignored) == {"nonfinite": 1, "implausible": 1}
    assert rep.to_dict()["point_times_ignored"] == {"implausible": 1, "nonfinite": 1}
    notes = [w for w in rep.warnings if "per-point times ignored" in w]
    assert len(notes) == 1 and "/lidar_top/points" in notes[0]
    assert got[0].clouds["lidar_top"].time_ns is None and got[2].clouds["lidar_top"].time_ns is None
    assert got[1].clouds["lidar_top"].time_ns is None  # written without times
    np.testing.assert_allclose(got[3].clouds["lidar_top"].time_ns, frames[3].clouds["lidar_top"].time_ns, atol=8,
                               rtol=0)
