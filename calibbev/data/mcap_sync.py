"""Streaming time synchronisation of LiDAR sweeps and camera images, with bounded buffers and a skip report.

The algorithm (one pass, messages in file order, stamps per message):

* Every sweep of the *reference* LiDAR opens a pending frame. Images (and sweeps of the other LiDARs) go into a
  per-sensor buffer sorted by stamp.
* A pending sweep at stamp ``t`` completes when every camera and every other LiDAR has delivered a message stamped
  after ``t + tolerance`` (nothing nearer can come any more, assuming per-topic stamps increase), or the sensor is
  known to have ended, or the stream ends. Two safety valves bound the wait whatever the clocks do: more than
  ``max_pending_sweeps`` pending, or the sweep's log time more than ``max_latency_ns`` behind the newest log time read.
* On completion each sensor contributes the buffered message nearest to ``t`` with ``|dt| <= tolerance`` (ties: the
  earlier one). A sweep lacking a required camera is skipped (``no_image:<cam>``); optional cameras are counted as
  missing.
* Buffers are pruned below ``min(oldest pending stamp, newest reference stamp) - tolerance``: no future sweep can use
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

from pydantic import Field, ValidationInfo, field_validator

from calibbev.config_model import ConfigModel
from calibbev.errors import BadInputError

DEFAULT_TOLERANCE_NS = 50_000_000


class SyncOptions(ConfigModel):
    """Options of :func:`calibbev.data.mcap_frames.iter_frames` (and ``sync``, ``McapFrameSource``)."""

    tolerance_ns: int = Field(DEFAULT_TOLERANCE_NS, ge=0)  # max |image stamp - sweep stamp| (and other LiDARs' sweeps)
    reference_lidar: str | None = None  # sensor id; default: the rig's first LiDAR
    required_cameras: tuple[str, ...] | None = None  # default: all cameras (or none when allow_partial)
    allow_partial: bool = False  # emit frames lacking cameras that are not required (counted in `missing`)
    start_ns: int | None = None  # window on MCAP log time, inclusive (reference sweeps logged before are ignored)
    end_ns: int | None = None  # window on MCAP log time, exclusive; not before start_ns
    max_frames: int | None = Field(None, ge=0)  # stop after this many frames
    stamp_source: Literal["header", "log_time"] = "header"  # header stamp when non-zero, else log time
    max_pending_sweeps: int = Field(16, ge=1)  # reference sweeps waiting for their images
    max_buffered: int = Field(64, ge=1)  # messages buffered per sensor
    max_latency_ns: int = 2_000_000_000  # log-time wait after which a pending sweep completes regardless
    attach_gt_rig: bool = True  # put the log's embedded rig (calibbev.rig metadata) in Frame.gt_rig
    strict: bool = False  # raise CorruptFileError on any damage instead of salvaging what can be read
    drop_origin_points: bool = True  # drop points at exactly (0, 0, 0) ("no return" in organised clouds)

    @field_validator("start_ns", "end_ns")
    @classmethod
    def _window_in_order(cls, value: int | None, info: ValidationInfo) -> int | None:
        # a field validator (not a model validator) so that a refused assignment leaves the old value
        start = value if info.field_name == "start_ns" else info.data.get("start_ns")
        end = value if info.field_name == "end_ns" else info.data.get("end_ns")
        if start is not None and end is not None and end < start:
            raise ValueError(f"end_ns {end} is before start_ns {start}")
        return value


@dataclass
class SyncReport:
    """What a synchronisation pass did. ``skipped['sweeps']`` / ``skipped['images']`` count reasons such as
    ``no_image:<cam>``, ``decode_error:<topic>``, ``not_nearest:<id>``, ``outside_window:<id>``."""

    reference_lidar: str | None = None
    tolerance_ns: int = DEFAULT_TOLERANCE_NS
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
    offsets: dict[str, list[float]] = field(default_factory=dict)  # sensor -> [n, sum |dt| ns, max |dt| ns]
    warnings: list[str] = field(default_factory=list)
    complete: bool = True  # False when the log was damaged and only part of it could be read
    stopped: str = "end"  # 'end', 'max_frames' or 'corruption'

    def note_error(self, topic: str, message: str) -> None:
        self.decode_errors[topic] += 1
        if len(self.errors) < 20:
            self.errors.append(message)

    def add_offset(self, sensor: str, dt_ns: int) -> None:
        o = self.offsets.setdefault(sensor, [0, 0.0, 0.0])
        o[0] += 1
        o[1] += abs(dt_ns)
        o[2] = max(o[2], abs(dt_ns))

    @property
    def skipped(self) -> dict[str, dict[str, int]]:
        return {"sweeps": dict(sorted(self.skipped_sweeps.items())),
                "images": dict(sorted(self.skipped_images.items()))}

    def to_dict(self) -> dict[str, Any]:
        return {
            "reference_lidar": self.reference_lidar,
            "tolerance_ns": self.tolerance_ns,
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
            "offsets_ms": {k: {"mean": round(v[1] / v[0] / 1e6, 3), "max": round(v[2] / 1e6, 3)}
                           for k, v in sorted(self.offsets.items()) if v[0]},
            "warnings": list(self.warnings),
            "complete": self.complete,
            "stopped": self.stopped,
        }


@dataclass
class Entry:
    """One buffered message: its sync stamp, MCAP log time and whatever the caller attached."""

    stamp_ns: int
    log_time_ns: int
    payload: Any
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
        self.tol = int(options.tolerance_ns)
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

    def _ready(self, stamp: int, sensor: str) -> bool:
        return sensor in self.ended or self.latest.get(sensor, -(2**62)) > stamp + self.tol

    def _drain(self, final: bool) -> list[SyncedSet]:
        out: list[SyncedSet] = []
        while self.pending:
            stamp, _, entry = self.pending[0]
            force = (final or len(self.pending) > self.opt.max_pending_sweeps
                     or self.now - entry.log_time_ns > self.opt.max_latency_ns)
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
        best_dt = self.tol + 1
        for e in self.buffers[sensor]:
            dt = abs(e.stamp_ns - stamp)
            if dt <= self.tol:
                e.candidate = True
                if dt < best_dt:
                    best, best_dt = e, dt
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
        if self.last_ref is None:
            return
        horizon = min(self.pending[0][0], self.last_ref) if self.pending else self.last_ref
        horizon -= self.tol
        for sensor, buf in self.buffers.items():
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
