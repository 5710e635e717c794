"""Streaming time synchronisation of LiDAR sweeps and camera images, with bounded buffers and a skip report.

The algorithm (one pass, messages in file order, stamps per message):

* Every sweep of the *reference* LiDAR opens a pending frame. Images (and sweeps of the other LiDARs) go into a
  per-sensor buffer sorted by stamp.
* A pending sweep at stamp ``t`` completes when every camera and every other LiDAR has delivered a message stamped
  after its matching window (below: nothing nearer can come any more, assuming per-topic stamps increase), or the
  sensor is known to have ended, or the stream ends. Two safety valves bound the wait whatever the clocks do: more than
  ``max_pending_sweeps`` pending, or the sweep's log time more than ``max_latency_ns`` behind the newest log time read.
* Pairing follows the rig's sweep timing (:mod:`calibbev.data.sweep_timing`). By default (``tolerance_ns=None``)
  the first ``warmup_sweeps`` sweeps are held until the LiDAR's period and every sensor's phase are known; each sweep
  then takes, per sensor, the message nearest to ``t + expected offset`` within half a period (so a camera firing
  anywhere in the sweep, up to a period before or after its stamp, pairs with the sweep that covers it, and each
  message can pair with one sweep only). With an explicit ``tolerance_ns`` it takes the message nearest to ``t``
  within that tolerance, as a plain nearest-stamp match. Ties go to the earlier message.
* A frame lacking a camera keeps the others (counted per camera in ``missing`` and in ``skipped['cameras']``), unless
  the camera is required (``required_cameras``, or every camera with ``allow_partial=False``): then the sweep is
  skipped (``no_image:<cam>``).
* Buffers are pruned below ``min(oldest pending stamp, newest reference stamp)`` plus the sensor's expected offset
  minus the window: no future sweep can use
  those messages. Each pruned message that no frame used is counted as ``not_nearest:<id>`` (it was within tolerance
  of a sweep, but another message was nearer) or ``outside_window:<id>`` (no sweep within tolerance). A buffer also
  holds at most ``max_buffered`` messages (``buffer_overflow:<id>``), e.g. while the reference LiDAR has not started.
  The nearest message of a sweep that was skipped (another camera lacked) is counted as ``sweep_skipped:<id>``.

Memory is therefore bounded by ``max_pending_sweeps`` sweeps plus ``max_buffered`` messages per sensor.
"""

from __future__ import annotations

import bisect
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from calibbev.config_model import ConfigModel
from calibbev.data.sweep_timing import StampConvention, SweepTiming, estimate_timing, fixed_timing
from calibbev.errors import BadInputError

#: Window of a nearest-stamp match when no sweep period can be estimated (a log with a single sweep).
DEFAULT_TOLERANCE_NS = 50_000_000


class SyncOptions(ConfigModel):
    """Options of :func:`calibbev.data.mcap_frames.iter_frames` (and ``sync``, ``McapFrameSource``)."""

    # None (default): pair by the sweep timing estimated from the log (period, stamp convention, per-camera phase);
    # a number: plain nearest-stamp match, max |image stamp - sweep stamp| (and other LiDARs' sweeps)
    tolerance_ns: int | None = Field(None, ge=0)
    # what a sweep's stamp marks, for the timing model: 'auto' = from per-point times, else log times, else 'end'
    sweep_stamp: StampConvention = "auto"
    warmup_sweeps: int = Field(5, ge=2)  # sweeps held to estimate the sweep period and each sensor's phase
    reference_lidar: str | None = None  # sensor id; default: the rig's first LiDAR
    required_cameras: tuple[str, ...] | None = None  # default: none (or all cameras when allow_partial is False)
    allow_partial: bool = True  # emit frames lacking cameras that are not required (counted in `missing`)
    start_ns: int | None = None  # window on MCAP log time, inclusive (reference sweeps logged before are ignored)
    end_ns: int | None = None  # window on MCAP log time, exclusive; not before start_ns
    max_frames: int | None = Field(None, ge=0)  # stop after this many frames
    # video topics are decoded from this far before a window's start (nothing from there is used): their stream must
    # reach a keyframe before the window, or its first pictures cannot be decoded (calibbev.data.video)
    video_preroll_ns: int = Field(4_000_000_000, ge=0)
    stamp_source: Literal["header", "log_time"] = "header"  # header stamp when non-zero, else log time
    max_pending_sweeps: int = Field(16, ge=1)  # reference sweeps waiting for their images
    max_buffered: int = Field(64, ge=1)  # messages buffered per sensor
    max_latency_ns: int = 2_000_000_000  # log-time wait after which a pending sweep completes regardless
    attach_gt_rig: bool = True  # put the log's embedded rig (calibbev.rig metadata) in Frame.gt_rig
    strict: bool = False  # raise CorruptFileError on any damage instead of salvaging what can be read
    drop_origin_points: bool = True  # drop points at exactly (0, 0, 0) ("no return" in organised clouds)
    # the fixed frame the odometry is taken in (tf2's fixed frame: /tf, /tf_static and nav_msgs/Odometry are chained
    # from it down to the rig's base frame); None: the lowest of odom, map, earth, world above the base, else the root
    odometry_frame: str | None = Field(None, min_length=1, max_length=256)

    @field_validator("start_ns", "end_ns")
    @classmethod
    def _window_in_order(cls, value: int | None, info: ValidationInfo) -> int | None:
        # a field validator (not a model validator) so that a refused assignment leaves the old value
        start = value if info.field_name == "start_ns" else info.data.get("start_ns")
        end = value if info.field_name == "end_ns" else info.data.get("end_ns")
        if start is not None and end is not None and end < start:
            raise ValueError(f"end_ns {end} is before start_ns {start}")
        return value


_MAX_OFFSETS = 100_000  # offsets kept per sensor for the report's statistics


@dataclass
class SyncReport:
    """What a synchronisation pass did. ``skipped['sweeps']`` / ``skipped['images']`` count reasons such as
    ``no_image:<cam>``, ``decode_error:<topic>``, ``not_nearest:<id>``, ``outside_window:<id>``."""

    reference_lidar: str | None = None
    tolerance_ns: int | None = None  # the option as given (None: from the sweep timing)
    timing: SweepTiming | None = None  # the model pairing used (period, stamp convention, expected offsets)
    frames_synced: int = 0
    sweeps_seen: int = 0
    sweeps_skipped: int = 0
    skipped_sweeps: Counter = field(default_factory=Counter)
    skipped_images: Counter = field(default_factory=Counter)
    missing: Counter = field(default_factory=Counter)  # sensor id -> frames emitted without it
    sensors_matched: dict[str, dict[str, Any]] = field(default_factory=dict)
    sensors_unmatched: dict[str, str] = field(default_factory=dict)
    messages_read: int = 0
    decode_errors: Counter = field(default_factory=Counter)  # topic -> count
    errors: list[str] = field(default_factory=list)  # first few error messages
    stamp_sources: Counter = field(default_factory=Counter)  # 'header' / 'log_time' -> messages
    points_dropped: Counter = field(default_factory=Counter)  # 'nonfinite' / 'origin' -> points
    offsets: dict[str, list[int]] = field(default_factory=dict)  # sensor -> matched stamp - sweep stamp (ns), capped
    warnings: list[str] = field(default_factory=list)
    odometry_samples: int = 0  # samples on the odometry chain's dynamic edges (calibbev.data.ego_motion.TfBuffer)
    odometry_chain: str | None = None  # "odom -> base_footprint -> base_link": how fixed_T_base was composed
    transforms_refused: int = 0  # transforms not used: a second parent for a frame, an unnamed frame, a broken matrix
    frames_with_motion: int = 0  # frames whose cameras got the rig's motion from the sweep to their capture
    frames_with_sweep_motion: int = 0  # frames with the rig's motion over a sweep that has per-point times
    point_times_ignored: Counter = field(default_factory=Counter)  # broken per-point time fields: reason -> sweeps
    complete: bool = True  # False when the log was damaged and only part of it could be read
    stopped: str = "end"  # 'end', 'max_frames' or 'corruption'

    def note_error(self, topic: str, message: str) -> None:
        self.decode_errors[topic] += 1
        if len(self.errors) < 20:
            self.errors.append(message)

    def add_offset(self, sensor: str, dt_ns: int) -> None:
        o = self.offsets.setdefault(sensor, [])
        if len(o) < _MAX_OFFSETS:
            o.append(int(dt_ns))

    def offset_stats(self) -> dict[str, dict[str, float]]:
        """Per sensor: median, spread (half the 16-84 % range), mean |dt| and max |dt| of matched offsets, in ms."""
        out = {}
        for k, v in sorted(self.offsets.items()):
            if v:
                a = np.asarray(v, np.float64) / 1e6
                lo, med, hi = np.percentile(a, [16, 50, 84])
                out[k] = {"median": round(float(med), 3), "spread": round(float(hi - lo) / 2, 3),
                          "mean": round(float(np.mean(np.abs(a))), 3), "max": round(float(np.max(np.abs(a))), 3),
                          "n": len(v)}
        return out

    @property
    def skipped(self) -> dict[str, dict[str, int]]:
        return {"sweeps": dict(sorted(self.skipped_sweeps.items())),
                "images": dict(sorted(self.skipped_images.items())),
                "cameras": {f"missing:{k}": n for k, n in sorted(self.missing.items())}}

    def to_dict(self) -> dict[str, Any]:
        return {
            "reference_lidar": self.reference_lidar,
            "tolerance_ns": self.tolerance_ns,
            "timing": None if self.timing is None else self.timing.to_dict(),
            "frames_synced": self.frames_synced,
            "sweeps_seen": self.sweeps_seen,
            "sweeps_skipped": self.sweeps_skipped,
            "skipped": self.skipped,
            "missing": dict(sorted(self.missing.items())),
            "sensors_matched": self.sensors_matched,
            "sensors_unmatched": self.sensors_unmatched,
            "messages_read": self.messages_read,
            "decode_errors": dict(sorted(self.decode_errors.items())),
            "errors": list(self.errors),
            "stamp_sources": dict(self.stamp_sources),
            "points_dropped": dict(self.points_dropped),
            "offsets_ms": self.offset_stats(),
            "warnings": list(self.warnings),
            "odometry_samples": self.odometry_samples,
            "odometry_chain": self.odometry_chain,
            "transforms_refused": self.transforms_refused,
            "frames_with_motion": self.frames_with_motion,
            "frames_with_sweep_motion": self.frames_with_sweep_motion,
            "point_times_ignored": dict(sorted(self.point_times_ignored.items())),
            "complete": self.complete,
            "stopped": self.stopped,
        }


@dataclass
class Entry:
    """One buffered message: its sync stamp, MCAP log time and whatever the caller attached."""

    stamp_ns: int
    log_time_ns: int
    payload: Any
    span_start_ns: float | None = None  # a sweep's first point time relative to its stamp, when the cloud has times
    used: bool = False
    candidate: bool = False
    nearest_of_skipped: bool = False  # the nearest message of a sweep that was skipped for lack of another sensor


@dataclass
class SyncedSet:
    """A completed reference sweep with the nearest message of each other sensor."""

    sweep: Entry
    images: dict[str, Entry]
    clouds: dict[str, Entry]  # other LiDARs
    missing: list[str]  # optional sensors without a message within tolerance


class StreamSynchronizer:
    """Feed messages with :meth:`add` in file order; it returns the sets that completed. Call :meth:`finish` at the
    end of the stream for the rest. Counts go to ``report``."""

    def __init__(self, cameras: Sequence[str], reference: str, other_lidars: Sequence[str], options: SyncOptions,
                 report: SyncReport, ended: Sequence[str] = ()) -> None:
        self.cameras = list(cameras)
        self.reference = reference
        self.others = [x for x in other_lidars if x != reference]
        self.opt = options
        self.report = report
        if options.required_cameras is not None:
            unknown = sorted(set(options.required_cameras) - set(self.cameras))
            if unknown:
                raise BadInputError(f"required_cameras {unknown} are not cameras of the rig ({self.cameras})")
            self.required = set(options.required_cameras)
        else:
            self.required = set() if options.allow_partial else set(self.cameras)
        # the pairing model: fixed now for an explicit tolerance, estimated from the first sweeps otherwise
        self.timing: SweepTiming | None = (fixed_timing(options.tolerance_ns) if options.tolerance_ns is not None
                                           else None)
        report.timing = self.timing
        self.pending: list[tuple[int, int, Entry]] = []  # (stamp, seq, entry), sorted
        self._seq = 0
        self.buffers: dict[str, list[Entry]] = {s: [] for s in [*self.cameras, *self.others]}
        self.latest: dict[str, int] = {}
        self.ended: set[str] = set(ended)
        self.last_ref: int | None = None
        self.now = 0  # newest log time seen

    # -- input ---------------------------------------------------------------------------------------------------------

    def mark_ended(self, sensor: str) -> None:
        """``sensor`` will deliver nothing more (e.g. its topic has no messages)."""
        self.ended.add(sensor)

    def add(self, sensor: str, entry: Entry) -> list[SyncedSet]:
        self.now = max(self.now, entry.log_time_ns)
        if sensor == self.reference:
            self.report.sweeps_seen += 1
            bisect.insort(self.pending, (entry.stamp_ns, self._seq, entry))
            self._seq += 1
            self.last_ref = entry.stamp_ns if self.last_ref is None else max(self.last_ref, entry.stamp_ns)
        elif sensor in self.buffers:
            buf = self.buffers[sensor]
            keys = [e.stamp_ns for e in buf]
            buf.insert(bisect.bisect_right(keys, entry.stamp_ns), entry)
            self.latest[sensor] = max(self.latest.get(sensor, entry.stamp_ns), entry.stamp_ns)
            while len(buf) > self.opt.max_buffered:
                self._discard(sensor, buf.pop(0), overflow=True)
        else:
            raise BadInputError(f"sensor {sensor!r} is not part of this synchroniser")
        return self._drain(final=False)

    def finish(self) -> list[SyncedSet]:
        """Complete every pending sweep with what has been buffered, then count the unused messages."""
        out = self._drain(final=True)
        for sensor, buf in self.buffers.items():
            for e in buf:
                self._discard(sensor, e)
            buf.clear()
        return out

    # -- internals -----------------------------------------------------------------------------------------------------

    def _expected(self, sensor: str) -> int:
        # integer ns: stamps near 1.7e18 ns lose sub-microsecond precision as floats
        return round(self.timing.expected(sensor)) if self.timing is not None else 0

    def _window(self) -> int:
        return self.timing.window_ns if self.timing is not None else DEFAULT_TOLERANCE_NS

    def _ready(self, stamp: int, sensor: str) -> bool:
        return sensor in self.ended or (self.latest.get(sensor, -(2**62))
                                        > stamp + self._expected(sensor) + self._window())

    def _warm(self) -> bool:
        """Enough sweeps and messages to estimate the timing (each sensor has delivered past the held sweeps)."""
        if len(self.pending) < self.opt.warmup_sweeps:
            return False
        last = self.pending[-1][0]
        return all(s in self.ended or self.latest.get(s, -(2**62)) > last for s in self.buffers)

    def _estimate_timing(self) -> None:
        sweeps = [e for _, _, e in self.pending]
        stamps = [e.stamp_ns for e in sweeps]
        spans = [e.span_start_ns for e in sweeps if e.span_start_ns is not None]
        lat = np.array([e.log_time_ns - e.stamp_ns for e in sweeps], np.float64)
        latency = float(np.median(lat)) if lat.size and np.any(lat != 0) else None
        self.timing = estimate_timing(
            stamps, {s: [e.stamp_ns for e in buf] for s, buf in self.buffers.items() if buf}, self.cameras,
            convention=self.opt.sweep_stamp, point_span_ns=float(np.median(spans)) if spans else None,
            log_latency_ns=latency, fallback_tolerance_ns=DEFAULT_TOLERANCE_NS)
        self.report.timing = self.timing

    def _drain(self, final: bool) -> list[SyncedSet]:
        out: list[SyncedSet] = []
        while self.pending:
            stamp, _, entry = self.pending[0]
            force = (final or len(self.pending) > self.opt.max_pending_sweeps
                     or self.now - entry.log_time_ns > self.opt.max_latency_ns)
            if self.timing is None:
                if not force and not self._warm():
                    break
                self._estimate_timing()
            if not force and not all(self._ready(stamp, s) for s in self.buffers):
                break
            self.pending.pop(0)
            done = self._complete(entry)
            if done is not None:
                out.append(done)
        self._prune()
        return out

    def _nearest(self, sensor: str, stamp: int) -> Entry | None:
        best: Entry | None = None
        win = self._window()
        period_mode = self.timing is not None and self.timing.period_ns is not None
        target = stamp + self._expected(sensor)
        best_dt = win + 1
        for e in self.buffers[sensor]:
            if e.used and period_mode:  # with a timing model a message pairs with one sweep only
                continue
            dt = abs(e.stamp_ns - target)
            if dt <= win:
                e.candidate = True
                if dt < best_dt:
                    best, best_dt = e, dt
        if best is not None and self.timing is not None:
            self.timing.observe(sensor, best.stamp_ns - stamp)
        return best

    def _complete(self, sweep: Entry) -> SyncedSet | None:
        t = sweep.stamp_ns
        images = {c: e for c in self.cameras if (e := self._nearest(c, t)) is not None}
        clouds = {x: e for x in self.others if (e := self._nearest(x, t)) is not None}
        lacking = [c for c in self.cameras if c in self.required and c not in images]
        if lacking or (self.cameras and not images):
            self.report.sweeps_skipped += 1
            for c in lacking or ["no_images"]:
                self.report.skipped_sweeps[f"no_image:{c}" if lacking else c] += 1
            for e in (*images.values(), *clouds.values()):
                e.nearest_of_skipped = True
            return None
        missing = [c for c in self.cameras if c not in images] + [x for x in self.others if x not in clouds]
        for e in (*images.values(), *clouds.values()):
            e.used = True
        return SyncedSet(sweep, images, clouds, missing)

    def _prune(self) -> None:
        if self.last_ref is None or self.timing is None:
            return
        base = min(self.pending[0][0], self.last_ref) if self.pending else self.last_ref
        for sensor, buf in self.buffers.items():
            horizon = base + self._expected(sensor) - self._window()
            n = 0
            while n < len(buf) and buf[n].stamp_ns < horizon:
                self._discard(sensor, buf[n])
                n += 1
            if n:
                del buf[:n]

    def _discard(self, sensor: str, e: Entry, overflow: bool = False) -> None:
        if e.used:
            return
        target = self.report.skipped_images if sensor in self.cameras else self.report.skipped_sweeps
        if overflow:
            reason = "buffer_overflow"
        elif e.nearest_of_skipped:
            reason = "sweep_skipped"
        else:
            reason = "not_nearest" if e.candidate else "outside_window"
        target[f"{reason}:{sensor}"] += 1


__all__ = ["DEFAULT_TOLERANCE_NS", "Entry", "StreamSynchronizer", "SyncOptions", "SyncReport", "SyncedSet"]
