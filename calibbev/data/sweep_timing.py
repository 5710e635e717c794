"""Sweep timing of a surround rig: the LiDAR's sweep period, the span a sweep covers around its stamp, and where in
that span each camera (or other LiDAR) fires.

A spinning LiDAR's sweep lasts one period ``P``. Its stamp marks the start, the end or the middle of the sweep,
depending on the driver; cameras fire at a fixed phase of the sweep (hardware-triggered as the LiDAR passes their
azimuth, or at the stamp), so ``image stamp - sweep stamp`` is, modulo ``P``, a constant per camera plus jitter.

Pairing each image with the *nearest* sweep stamp is wrong for such rigs: a camera firing 80 ms before the stamp of
a 100 ms sweep is nearer to the previous sweep's stamp (20 ms after it) than to its own. Instead:

1. ``P`` is the median spacing of the reference LiDAR's stamps (sweeps dropped in between are folded back).
2. Each sensor's *phase* is the circular mean of its stamps relative to the sweep stamps, modulo ``P``
   (:func:`sensor_phase`), with its circular spread.
3. The sweep's span ``[stamp + span_start, stamp + span_start + P]`` is fixed by the stamp convention
   (:data:`SPAN_START`): from per-point times when the cloud carries them; else from log times (a driver cannot
   publish a sweep before it ends, so a sweep logged at least a period after its stamp was stamped at its start);
   else the cameras are paired nearest the stamp when they all fire within half a period of it (as a group), and
   otherwise the stamp is assumed to mark the sweep's end, the convention of most ROS drivers whose clouds carry
   no per-point times (Velodyne and Hesai drivers; Ouster and Livox clouds carry times). Which rule decided is
   reported (``stamp_marks_source``); ``SyncOptions.sweep_stamp`` overrides it.
4. The cameras' phases are placed *as a group* (:func:`place_group`): the arc they cover on the circle (cut at its
   widest gap) is shifted by whole periods to lie in the span, so cameras that fire across the whole sweep all pair
   with the sweep that covers them, and cameras that fire together at the stamp stay with that stamp's sweep even
   when jitter puts some of them a millisecond past it.

The expected offset of each sensor is then tracked while the log is read (:class:`SweepTiming.observe`), so a camera
whose clock drifts slowly against the LiDAR keeps its pairing instead of flipping to a neighbour sweep.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

StampConvention = Literal["auto", "start", "end", "middle"]

#: Where a sweep begins relative to its stamp, in periods, per stamp convention.
SPAN_START = {"start": 0.0, "end": -1.0, "middle": -0.5}

#: Sensors within this share of a period of the stamp count as firing at the stamp (:func:`place_group`).
_AT_STAMP = 0.1

#: Tracking gain of the expected offsets (per matched message).
_TRACK_GAIN = 0.2


def estimate_period(stamps_ns: Sequence[int]) -> int | None:
    """Median spacing of distinct, sorted stamps, with gaps of several periods (dropped sweeps) folded back;
    None with fewer than two distinct stamps."""
    s = np.unique(np.asarray(stamps_ns, np.int64))
    if s.size < 2:
        return None
    d = np.diff(s).astype(np.float64)
    p0 = float(np.median(d))
    k = np.maximum(np.rint(d / p0), 1.0)  # a gap of two periods counts as two spacings of one
    return round(float(np.median(d / k)))


def wrap(dt_ns: np.ndarray | float, period_ns: int) -> np.ndarray:
    """Offsets folded into ``[-P/2, P/2)``."""
    dt = np.asarray(dt_ns, np.float64)
    return np.mod(dt + period_ns / 2.0, period_ns) - period_ns / 2.0


def sensor_phase(stamps_ns: Sequence[int], sweep_stamps_ns: Sequence[int], period_ns: int
                 ) -> tuple[float, float] | None:
    """``(phase, spread)`` of a sensor's stamps against the sweep stamps, modulo ``period_ns``: the circular mean in
    ``[-P/2, P/2)`` and the circular standard deviation (ns). None without stamps."""
    if not len(stamps_ns) or not len(sweep_stamps_ns):
        return None
    sweeps = np.sort(np.asarray(sweep_stamps_ns, np.int64))
    t = np.asarray(stamps_ns, np.int64)
    j = np.clip(np.searchsorted(sweeps, t), 1, sweeps.size - 1) if sweeps.size > 1 else np.zeros(t.size, int)
    near = sweeps[j] if sweeps.size == 1 else np.where(np.abs(t - sweeps[j - 1]) <= np.abs(t - sweeps[j]),
                                                       sweeps[j - 1], sweeps[j])
    ang = 2.0 * np.pi * wrap(t - near, period_ns) / period_ns
    c, s = float(np.mean(np.cos(ang))), float(np.mean(np.sin(ang)))
    r = min(max(math.hypot(c, s), 1e-12), 1.0)
    phase = float(wrap(math.atan2(s, c) / (2.0 * np.pi) * period_ns, period_ns))
    spread = math.sqrt(max(-2.0 * math.log(r), 0.0)) / (2.0 * np.pi) * period_ns
    return phase, spread


def arc_width(phases: Iterable[float], period_ns: int) -> float:
    """Width of the narrowest arc of the circle (circumference ``period_ns``) that holds every phase."""
    v = np.sort(np.mod(np.asarray(list(phases), np.float64), period_ns))
    if v.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([v, v[:1] + period_ns]))
    return float(period_ns - gaps.max())


def place_group(phases: Mapping[str, float], span_start_ns: float, period_ns: int) -> dict[str, float]:
    """:func:`fit_group`'s offsets."""
    return fit_group(phases, span_start_ns, period_ns)[0]


def fit_group(phases: Mapping[str, float], span_start_ns: float, period_ns: int) -> tuple[dict[str, float], float]:
    """Expected offsets (image stamp - sweep stamp) for sensors with the given phases, placed together in the span
    ``[span_start, span_start + P]``: the arc the phases cover (the circle cut at one of its gaps, preferring arcs that
    fit, then the narrowest) is shifted by whole periods to lie in the span, widened by a tenth of a period on both
    sides of the stamp (sensors that fire at the stamp, with jitter either side of it, stay with that stamp's sweep);
    among shifts that fit, the one nearest the stamp wins. A sensor at a sweep's boundary may so pair with the
    neighbour sweep: both scanned its azimuth at about the time it fired. Returns the offsets and how far (ns) the
    placed arc still reaches outside the span."""
    if not phases:
        return {}, 0.0
    names = sorted(phases, key=lambda k: phases[k])
    vals = np.array([phases[k] for k in names], np.float64)  # sorted, in [-P/2, P/2)
    # the span, widened to hold sensors that fire at the stamp with jitter on either side of it
    near_stamp = _AT_STAMP * period_ns
    fit_lo, fit_hi = min(span_start_ns, -near_stamp), max(span_start_ns + period_ns, near_stamp)
    best: tuple[float, float, float, int, int] | None = None
    for cut in range(len(vals)):  # the arc that starts at phase `cut` and runs round the circle
        order = [*range(cut, len(vals)), *range(cut)]
        unrolled = vals[order].copy()
        unrolled[unrolled < unrolled[0]] += period_ns
        lo, hi = float(unrolled[0]), float(unrolled[-1])
        for k in range(-3, 4):
            a, b = lo + k * period_ns, hi + k * period_ns
            outside = max(0.0, fit_lo - a) + max(0.0, b - fit_hi)
            key = (outside, hi - lo, max(abs(a), abs(b)), cut, k)  # fits, then narrowest, then nearest the stamp
            if best is None or key < best:
                best = key
    assert best is not None
    cut, shift = best[3], best[4] * period_ns
    order = [*range(cut, len(vals)), *range(cut)]
    unrolled = vals[order].copy()
    unrolled[unrolled < unrolled[0]] += period_ns
    return {names[i]: float(unrolled[n] + shift) for n, i in enumerate(order)}, float(best[0])


@dataclass
class SweepTiming:
    """The timing model a synchroniser pairs with: ``offsets_ns[sensor]`` is where that sensor's message is expected
    relative to a sweep stamp, matched within ``window_ns`` of it."""

    period_ns: int | None
    window_ns: int
    convention: str  # 'start' | 'end' | 'middle' | 'fixed' (an explicit tolerance: nearest to the stamp)
    # 'point_times' | 'log_time' | 'option' | 'nearest' | 'assumed' | 'tolerance' | 'unknown_period'
    convention_source: str
    span_start_ns: float = 0.0
    offsets_ns: dict[str, float] = field(default_factory=dict)
    spread_ns: dict[str, float] = field(default_factory=dict)

    def expected(self, sensor: str) -> float:
        return self.offsets_ns.get(sensor, 0.0)

    def observe(self, sensor: str, dt_ns: int) -> None:
        """Track a sensor's offset from a matched message (only in the period-based mode)."""
        if self.period_ns is not None and sensor in self.offsets_ns:
            self.offsets_ns[sensor] += _TRACK_GAIN * (dt_ns - self.offsets_ns[sensor])

    def to_dict(self) -> dict:
        return {"period_ms": None if self.period_ns is None else round(self.period_ns / 1e6, 3),
                "window_ms": round(self.window_ns / 1e6, 3), "stamp_marks": self.convention,
                "stamp_marks_source": self.convention_source,
                "span_ms": None if self.period_ns is None else
                [round(self.span_start_ns / 1e6, 3), round((self.span_start_ns + self.period_ns) / 1e6, 3)],
                "expected_offsets_ms": {k: round(v / 1e6, 3) for k, v in sorted(self.offsets_ns.items())},
                "phase_spread_ms": {k: round(v / 1e6, 3) for k, v in sorted(self.spread_ns.items())}}


def fixed_timing(tolerance_ns: int, reason: str = "tolerance") -> SweepTiming:
    """Nearest message to the sweep stamp within ``tolerance_ns`` (an explicit tolerance, or no period known)."""
    return SweepTiming(period_ns=None, window_ns=int(tolerance_ns), convention="fixed", convention_source=reason)


def estimate_timing(sweep_stamps_ns: Sequence[int], sensor_stamps_ns: Mapping[str, Sequence[int]],
                    cameras: Iterable[str], *, convention: StampConvention = "auto",
                    point_span_ns: float | None = None, log_latency_ns: float | None = None,
                    fallback_tolerance_ns: int) -> SweepTiming:
    """The timing model from the first sweeps and messages of a log.

    ``point_span_ns``: where the sweep's points begin relative to its stamp (from per-point times), if known.
    ``log_latency_ns``: median ``log_time - stamp`` of the sweeps, if log times are independent of the stamps.
    Sensors that are not ``cameras`` (other LiDARs) are placed on their own, nearest to the stamp.
    """
    period = estimate_period(sweep_stamps_ns)
    if period is None or period <= 0:
        return fixed_timing(fallback_tolerance_ns, "unknown_period")
    if convention != "auto":
        conv, source = convention, "option"
        span_start = SPAN_START[conv] * period
    elif point_span_ns is not None:
        span_start = float(point_span_ns)
        conv = min(SPAN_START, key=lambda k: abs(SPAN_START[k] * period - span_start))
        source = "point_times"
    elif log_latency_ns is not None and log_latency_ns >= period:
        conv, source, span_start = "start", "log_time", 0.0
    else:
        conv, source, span_start = "middle", "nearest", -period / 2.0
    phases: dict[str, float] = {}
    spread: dict[str, float] = {}
    for sensor, stamps in sensor_stamps_ns.items():
        ph = sensor_phase(stamps, sweep_stamps_ns, period)
        if ph is not None:
            phases[sensor], spread[sensor] = ph
    cams = set(cameras)
    cam_phases = {k: v for k, v in phases.items() if k in cams}
    if source == "nearest" and arc_width(cam_phases.values(), period) > period / 2.0:
        # the cameras fire over more than half a sweep, so they cannot all be near the stamp: assume the stamp marks
        # the sweep's end (drivers whose clouds carry no per-point times mostly stamp the end)
        conv, source, span_start = "end", "assumed", -float(period)
    offsets, _ = fit_group(cam_phases, span_start, period)
    offsets.update({k: v for k, v in phases.items() if k not in cams})  # other LiDARs: nearest to the stamp
    return SweepTiming(period_ns=period, window_ns=period // 2, convention=conv, convention_source=source,
                       span_start_ns=span_start, offsets_ns=offsets, spread_ns=spread)


__all__ = ["SPAN_START", "StampConvention", "SweepTiming", "arc_width", "estimate_period", "estimate_timing",
           "fit_group", "fixed_timing", "place_group", "sensor_phase", "wrap"]
