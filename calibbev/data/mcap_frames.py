"""Synchronised frames from an MCAP log: the frame pass (sensor matching, the streaming synchroniser of
:mod:`calibbev.data.mcap_sync`, materialisation into :class:`~calibbev.data.frame.Frame`) and
:class:`McapFrameSource`.

    log = open_log("drive.mcap")
    for frame in iter_frames(log, rig):  # one streaming pass, frames yielded as they complete
        ...
    log.sync_report                      # what was synced, skipped and why (also returned by ``sync(log, rig)``)

    source = McapFrameSource("drive.mcap")  # a FrameSource: .rig (embedded, else drafted) plus an iterator of Frames

Reading, limits and damage handling are :class:`~calibbev.data.mcap_log.McapLog`'s; rig drafting is
:func:`calibbev.data.mcap_rig.draft_rig_from_log`.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibbev.data.ego_motion import (
    LIDAR_MOTION_KEY,
    META_KEY,
    PREVIOUS_SWEEP_KEY,
    READOUT_MOTION_KEY,
    SWEEP_MOTION_KEY,
    LazySweep,
    TfBuffer,
    base_motion,
    readout_step,
    sweep_motion_entry,
    sweep_step,
)
from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.image_scale import reduced_size
from calibbev.data.mcap_decode import (
    CloudMessage,
    Decoded,
    ImageMessage,
    McapLimits,
    MessageDecodeError,
    MessageDecoder,
    TransformsMessage,
    is_static_tf_topic,
    is_video_schema,
    kind_of,
    message_stamp,
    point_time_span,
)
from calibbev.data.mcap_log import McapLog, _parse_rig_metadata, _PassState, open_log
from calibbev.data.mcap_rig import draft_rig_from_log
from calibbev.data.mcap_sync import Entry, StreamSynchronizer, SyncedSet, SyncOptions, SyncReport
from calibbev.data.mcap_write import RIG_METADATA_NAME
from calibbev.errors import BadInputError, CalibBEVError, CorruptFileError, UnsupportedFormatError
from calibbev.rig import Rig

_AT_STAMP_NS = 1_000_000  # a LiDAR stamped this close to the reference sweep needs no motion of its own
_CONTEXT_NS = 2_000_000_000  # read-ahead around a log-time window when the sync tolerance is not fixed
_TIME_ISSUES = {  # calibbev.data.mcap_decode.unpack_sweep's reasons, in words
    "unreadable": "the field does not fit the point record or has no numeric type",
    "nonfinite": "some are NaN or infinite",
    "implausible": "they spread over more than 2 s or lie farther than that from the sweep's stamp: another clock "
                   "or unit",
}

# ----------------------------------------------------------------------------------------------------------------------
# The frame pass: sensor matching + synchroniser + materialisation
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class _Binding:
    sensor: str
    kind: str  # 'camera' | 'lidar'
    by: str  # 'topic' | 'frame_id'
    messages: int = 0


class _FramePass:
    def __init__(self, log: McapLog, rig: Rig, opt: SyncOptions, materialize: bool,
                 image_reduce: Mapping[str, int] | None = None, defer_images: bool = False) -> None:
        if not rig.lidars:
            raise BadInputError(f"rig {rig.name!r} has no LiDAR: frames are synchronised on a LiDAR sweep")
        ref = opt.reference_lidar or rig.lidars[0].id
        if ref not in {s.id for s in rig.lidars}:
            raise BadInputError(f"reference_lidar {ref!r} is not a LiDAR of rig {rig.name!r} "
                                f"(LiDARs: {', '.join(s.id for s in rig.lidars)})")
        self.log, self.rig, self.opt, self.materialize = log, rig, opt, materialize
        self.ref = ref
        self.reduce = dict(image_reduce or {})  # camera id -> decode reduction (calibbev.data.image_scale)
        self.defer_images = defer_images  # pictures decoded on first use (CameraImage.deferred), not at the frame
        self.report = SyncReport(reference_lidar=ref, tolerance_ns=opt.tolerance_ns)
        log.sync_report = self.report
        self.decoder = MessageDecoder(log.limits, decode_video=materialize)  # a dry run reads stamps only
        self.sensor_kind = {s.id: ("camera" if s.type == "camera" else "lidar") for s in rig.sensors}
        self.by_topic: dict[str, str] = {}
        for s in rig.sensors:
            if s.topic:
                if s.topic in self.by_topic:
                    raise BadInputError(f"rig {rig.name!r}: sensors {self.by_topic[s.topic]!r} and {s.id!r} share "
                                        f"topic {s.topic}")
                self.by_topic[s.topic] = s.id
        self.by_frame = {s.frame_id: s.id for s in rig.sensors}
        self.bindings: dict[int, _Binding | None] = {}  # channel id -> binding (None = ignored)
        self.tf_channels: set[int] = set()  # dynamic transform channels: odometry (calibbev.data.ego_motion)
        self.rig_frames = {rig.base_frame, *(s.frame_id for s in rig.sensors), *(f.frame_id for f in rig.frames)}
        # fixed_T_base from /tf (and /tf_static above the base), while materialising
        self.track = TfBuffer(rig.base_frame, fixed_frame=opt.odometry_frame, exclude=frozenset(self.rig_frames))
        self.bound: dict[str, str] = {}  # sensor id -> topic
        self.pending_frame_check: set[int] = set()  # channels waiting for a first message to compare frame ids
        self.topic_issue: dict[str, str] = {}
        self.unreadable: set[str] = set()
        self.gt_rig: Rig | None = None
        self.sync = StreamSynchronizer([s.id for s in rig.cameras], ref, [s.id for s in rig.lidars], opt,
                                       self.report)
        self.frames = 0
        # the latest reference sweeps by stamp (bounded), so a frame can carry the sweep before it: the engine
        # registers the two when the log has no odometry (calibbev/engine/motion.py)
        self.recent_sweeps: dict[int, CloudMessage] = {}
        self.time_warned: set[str] = set()  # topics whose broken per-point times were reported

    # -- sensor matching -----------------------------------------------------------------------------------------------

    def _bind_channel(self, schema: Any, ch: Any) -> None:
        """Bind a channel whose topic is a sensor's ``topic`` (a topic match replaces an earlier frame_id match);
        image/cloud channels of other topics wait for their first message's frame_id."""
        kind = kind_of(schema.name) if schema is not None else None
        if kind == "tf" and self.materialize:
            self.tf_channels.add(ch.id)
            self.bindings[ch.id] = None
            return
        sid = self.by_topic.get(ch.topic)
        if sid is not None:
            want = "image" if self.sensor_kind[sid] == "camera" else "cloud"
            if kind != want:
                self.topic_issue[sid] = (f"topic {ch.topic} carries {schema.name if schema else 'schemaless'} "
                                         f"messages, not {'images' if want == 'image' else 'point clouds'}")
                self.bindings[ch.id] = None
                return
            self.decoder.supports(schema, ch)  # raises UnsupportedFormatError for an unreadable encoding
            old = [cid for cid, b in self.bindings.items() if b is not None and b.sensor == sid]
            if any(self.bindings[cid].by == "topic" for cid in old):  # type: ignore[union-attr]
                self.bindings[ch.id] = _Binding(sid, self.sensor_kind[sid], "topic")  # same topic, another channel
                return
            for cid in old:  # a frame_id match made before this channel was seen
                self.bindings[cid] = None
            self.bindings[ch.id] = _Binding(sid, self.sensor_kind[sid], "topic")
            self.bound[sid] = ch.topic
            self.topic_issue.pop(sid, None)
            return
        self.bindings[ch.id] = None
        if kind in ("image", "cloud"):
            self.pending_frame_check.add(ch.id)

    def _bind_by_frame(self, schema: Any, ch: Any, d: Decoded) -> _Binding | None:
        """Bind an unmatched image/cloud channel to the sensor whose frame_id its first message carries."""
        self.pending_frame_check.discard(ch.id)
        sid = self.by_frame.get(d.frame_id)
        if sid is None or sid in self.bound:
            return None
        want = "image" if self.sensor_kind[sid] == "camera" else "cloud"
        if kind_of(schema.name) != want:
            return None
        self.decoder.supports(schema, ch)
        b = _Binding(sid, self.sensor_kind[sid], "frame_id")
        self.bindings[ch.id] = b
        self.bound[sid] = ch.topic
        return b

    def _prime_from_summary(self) -> None:
        """With a summary, bind topic matches up front and mark sensors that cannot deliver anything as ended."""
        s = self.log.summary
        if s is None:
            return
        for ch in s.channels.values():
            self._bind_channel(s.schemas.get(ch.schema_id), ch)
        counts = s.statistics.channel_message_counts if s.statistics is not None else None
        candidates = bool(self.pending_frame_check)
        for sensor in self.rig.sensors:
            chans = [cid for cid, b in self.bindings.items() if b is not None and b.sensor == sensor.id]
            if chans and counts is not None and all(counts.get(c, 0) == 0 for c in chans):
                self.sync.mark_ended(sensor.id)
            elif not chans and not candidates:
                self.sync.mark_ended(sensor.id)

    # -- pass ----------------------------------------------------------------------------------------------------------

    def _wanted_topics(self) -> set[str] | None:
        s = self.log.summary
        if s is None:
            return None
        return {ch.topic for cid, ch in s.channels.items()
                if self.bindings.get(cid) is not None or cid in self.pending_frame_check or cid in self.tf_channels}

    def run(self) -> Iterator[Frame | None]:
        opt = self.opt
        self._prime_from_summary()
        self._gt_checked = not opt.attach_gt_rig
        if self.log.summary is not None and opt.attach_gt_rig:
            self._load_gt(self.log.metadata().get(RIG_METADATA_NAME))
        state = _PassState()
        try:
            if opt.max_frames != 0:
                yield from self._frames(state)
        finally:  # also when the consumer stops early: the report then still names the matched sensors
            self._finalize(state)

    def _frames(self, state: _PassState) -> Iterator[Frame | None]:
        opt, rep = self.opt, self.report
        # context read around a window's edges: the tolerance, or (timing estimated from the log) a margin that holds
        # a sensor firing a period away plus the matching window for LiDARs down to about 1 Hz
        tol = opt.tolerance_ns if opt.tolerance_ns is not None else _CONTEXT_NS
        start = None if opt.start_ns is None else opt.start_ns - tol
        end = None if opt.end_ns is None else opt.end_ns + tol
        wanted = self._wanted_topics()
        read_from = start
        if start is not None and self.materialize and self._may_hold_video(wanted):
            read_from = min(start, opt.start_ns - opt.video_preroll_ns)
        for schema, ch, msg in self.log._iter_records(state, wanted, read_from, end, opt.strict):
            rep.messages_read = state.messages
            if ch.id not in self.bindings:  # bind every channel seen so far, topic matches before frame ids
                for cid, c in list(state.channels.items()):
                    if cid not in self.bindings:
                        self._bind_channel(state.schemas.get(c.schema_id), c)
            b = self.bindings[ch.id]
            if ch.id in self.tf_channels:
                self._odometry(schema, ch, msg)
                continue
            if b is None and ch.id not in self.pending_frame_check:
                continue
            if start is not None and msg.log_time < start:  # video preroll: feed the stream, use nothing
                if b is not None and schema is not None and is_video_schema(schema.name):
                    with contextlib.suppress(MessageDecodeError, UnsupportedFormatError):  # (the window's own
                        self.decoder.decode(schema, ch, msg)  # packets report them)
                continue
            try:
                d = self.decoder.decode(schema, ch, msg)
            except UnsupportedFormatError as exc:
                if b is not None:  # a rig sensor's own topic: the user must know
                    raise
                self.pending_frame_check.discard(ch.id)  # an unrelated topic we cannot read: ignore it
                if ch.topic not in self.unreadable:
                    self.unreadable.add(ch.topic)
                    rep.warnings.append(f"ignored {ch.topic}: {exc.message}")
                continue
            except MessageDecodeError as exc:
                rep.note_error(ch.topic, exc.message)
                if b is not None:
                    target = rep.skipped_images if b.kind == "camera" else rep.skipped_sweeps
                    target[f"decode_error:{ch.topic}"] += 1
                continue
            if d is None:
                continue
            if b is None:
                b = self._bind_by_frame(schema, ch, d)
                if b is None:
                    continue
            if not self._gt_checked and state.metadata.get(RIG_METADATA_NAME):
                self._load_gt(state.metadata[RIG_METADATA_NAME])
            b.messages += 1
            for synced in self._push(b, d, msg.log_time):
                frame = self._emit(synced)
                if frame is not False:
                    yield frame
                    if opt.max_frames is not None and self.frames >= opt.max_frames:
                        rep.stopped = "max_frames"
                        return
        self.log._finish_pass(state, "frames", rep.warnings)
        if state.damage:
            rep.complete = False
            rep.stopped = "corruption"
        for synced in self.sync.finish():
            if opt.max_frames is not None and self.frames >= opt.max_frames:
                rep.stopped = "max_frames"
                return
            frame = self._emit(synced)
            if frame is not False:
                yield frame

    def _may_hold_video(self, wanted: set[str] | None) -> bool:
        """Whether a wanted channel is a video stream (True when the log has no summary to tell)."""
        s = self.log.summary
        if s is None:
            return True
        return any(is_video_schema(getattr(s.schemas.get(ch.schema_id), "name", None))
                   for ch in s.channels.values() if wanted is None or ch.topic in wanted)

    def _odometry(self, schema: Any, ch: Any, msg: Any) -> None:
        """Feed a transform message to the tf buffer that gives ``fixed_T_base`` (see
        :class:`~calibbev.data.ego_motion.TfBuffer`: chains of any length above the rig's base frame)."""
        try:
            d = self.decoder.decode(schema, ch, msg)
        except (UnsupportedFormatError, MessageDecodeError) as exc:
            self.report.note_error(ch.topic, exc.message)
            return
        if not isinstance(d, TransformsMessage):
            return
        static = is_static_tf_topic(ch.topic)
        for tf in d.transforms:
            if (self.track.add(tf.parent, tf.child, tf.stamp_ns or d.stamp_ns or msg.log_time, tf.parent_T_child,
                               static=static)
                    and not static and any(child == tf.child for child, _, _ in self.track.chain())):
                self.report.odometry_samples += 1

    def _load_gt(self, md: dict[str, str] | None) -> None:
        """Attach the embedded rig as ground truth; a broken one is reported, not fatal (the caller has a rig)."""
        if md is None:
            return
        self._gt_checked = True
        try:
            self.gt_rig = _parse_rig_metadata(md, self.log.path)
        except CorruptFileError as exc:
            self.report.warnings.append(f"Frame.gt_rig left unset: {exc.message}")

    def _push(self, b: _Binding, d: Decoded, log_time: int) -> list[SyncedSet]:
        opt, rep = self.opt, self.report
        if (b.kind == "lidar" and not isinstance(d, CloudMessage)) or (
                b.kind == "camera" and not isinstance(d, ImageMessage)):
            return []
        before = opt.start_ns is not None and log_time < opt.start_ns
        after = opt.end_ns is not None and log_time >= opt.end_ns
        if b.sensor == self.ref and (before or after):
            if before:  # the sweep before the window's first: what that frame's sweep is registered to
                self._keep_sweep(message_stamp(d, log_time, opt.stamp_source)[0], d)
            return []  # read only as context for the window's edge
        if b.kind == "camera":
            intr = self.rig.sensor(b.sensor).intrinsics
            assert intr is not None and isinstance(d, ImageMessage)
            if d.width and d.height and (d.width, d.height) != (intr.width, intr.height):
                rep.skipped_images[f"size_mismatch:{b.sensor}"] += 1
                if len(rep.errors) < 20:
                    rep.errors.append(f"{d.topic}: image is {d.width}x{d.height}, rig {b.sensor!r} says "
                                      f"{intr.width}x{intr.height}")
                return []
        stamp, source = message_stamp(d, log_time, opt.stamp_source)
        rep.stamp_sources[source] += 1
        entry = Entry(stamp, log_time, d)
        if b.sensor == self.ref:
            self._keep_sweep(stamp, d)
        if b.sensor == self.ref and self.sync.timing is None and isinstance(d, CloudMessage):
            span = point_time_span(d.data, d.layout, stamp)  # where the sweep begins, for the timing model
            entry.span_start_ns = None if span is None else span[0]
        return self.sync.add(b.sensor, entry)

    def _keep_sweep(self, stamp: int, d: Decoded) -> None:
        """Remember a reference sweep (the latest few) for :meth:`_previous_sweep`."""
        if self.materialize and isinstance(d, CloudMessage):
            self.recent_sweeps[stamp] = d
            while len(self.recent_sweeps) > self.opt.max_pending_sweeps + 4:
                del self.recent_sweeps[min(self.recent_sweeps)]

    def _emit(self, synced: SyncedSet) -> Frame | bool | None:
        """Frame for a completed set (None in dry-run mode), or False when the set had to be skipped."""
        rep = self.report
        sweep: CloudMessage = synced.sweep.payload
        if not self.materialize:
            rep.frames_synced += 1
            self.frames += 1
            self._offsets(synced)
            for m in synced.missing:
                rep.missing[m] += 1
            return None
        clouds: dict[str, LidarSweep] = {}
        images: dict[str, CameraImage] = {}
        missing = list(synced.missing)
        try:
            pts, ring, times = sweep.points_ring_time(self.opt.drop_origin_points)
        except MessageDecodeError as exc:
            return self._skip(f"decode_error:{sweep.topic}", exc)
        self._count_points(sweep)
        if pts.shape[0] == 0:
            return self._skip(f"empty_cloud:{self.ref}", None)
        # ring / time_ns: the cloud's ring and per-point time fields, or None
        clouds[self.ref] = LidarSweep(pts, synced.sweep.stamp_ns, ring, times)
        for lid, e in synced.clouds.items():
            try:
                p, ring, times = e.payload.points_ring_time(self.opt.drop_origin_points)
            except MessageDecodeError as exc:
                rep.note_error(e.payload.topic, exc.message)
                missing.append(lid)
                continue
            self._count_points(e.payload)
            if p.shape[0]:
                clouds[lid] = LidarSweep(p, e.stamp_ns, ring, times)
            else:
                missing.append(lid)
        required = self.sync.required
        for cam, e in synced.images.items():
            r = self.reduce.get(cam, 1)
            intr = self.rig.sensor(cam).intrinsics
            assert intr is not None
            size = reduced_size(intr.width, intr.height, r)
            msg: ImageMessage = e.payload
            # deferred: a picture whose size the rig gives, of a camera the frame can do without (a required one's
            # decode error drops the frame, as it must be known now), and no video (whose picture is decoded already)
            if self.defer_images and cam not in required and not msg.is_video:
                if msg.width and msg.height and not msg.compressed and (msg.width, msg.height) != (intr.width,
                                                                                                    intr.height):
                    missing.append(cam)  # (a raw image's size is known now)
                    continue
                images[cam] = CameraImage.deferred(_DeferredPicture(msg, self.log.limits, r, self.report), e.stamp_ns,
                                                   *size)
                continue
            try:
                rgb = e.payload.to_rgb(self.log.limits, reduce=r)
            except MessageDecodeError as exc:
                if cam in required:
                    return self._skip(f"decode_error:{e.payload.topic}", exc)
                rep.note_error(e.payload.topic, exc.message)
                missing.append(cam)
                continue
            if (rgb.shape[1], rgb.shape[0]) != size:
                if cam in required:
                    return self._skip(f"size_mismatch:{cam}", None)
                missing.append(cam)
                continue
            images[cam] = CameraImage(rgb, e.stamp_ns)
        if self.rig.cameras and not images:
            return self._skip("no_images", None)
        t_s = synced.sweep.stamp_ns
        motion = base_motion(self.track, t_s, {c: im.stamp_ns for c, im in images.items()})
        if motion:
            rep.frames_with_motion += 1
        # other LiDARs stamped away from the reference sweep: the rig's motion to their instants
        off_sweep = base_motion(self.track, t_s, {lid: c.stamp_ns for lid, c in clouds.items()
                                                  if abs(c.stamp_ns - t_s) > _AT_STAMP_NS})
        over_sweep = {}  # the rig's motion over each sweep that has per-point times, from the odometry
        for lid, c in clouds.items():
            got = None if c.time_ns is None else sweep_step(self.track, c.stamp_ns, c.time_ns)
            if got is not None:
                over_sweep[lid] = sweep_motion_entry(got[0], got[1], "odometry")
        if over_sweep:
            rep.frames_with_sweep_motion += 1
        over_readout = {}  # the rig's motion over each rolling-shutter camera's readout, from the odometry
        for cam, im in images.items():
            shutter = self.rig.sensor(cam).rolling_shutter
            if shutter is not None and (got := readout_step(self.track, im.stamp_ns, shutter)) is not None:
                over_readout[cam] = sweep_motion_entry(got[0], got[1], "odometry")
        self.track.prune_before(synced.sweep.stamp_ns - 2_000_000_000)
        for m in missing:
            rep.missing[m] += 1
        self._offsets(synced)
        previous = self._previous_sweep(synced.sweep.stamp_ns)
        frame = Frame(
            timestamp_ns=synced.sweep.stamp_ns, images=images, clouds=clouds, gt_rig=self.gt_rig, index=self.frames,
            meta={"source": str(self.log.path), "log_time_ns": synced.sweep.log_time_ns,
                  "offsets_ns": {c: e.stamp_ns - synced.sweep.stamp_ns for c, e in synced.images.items()
                                 if c in images},
                  "topics": {s: self.bound.get(s) for s in [*clouds, *images]},
                  **({META_KEY: {c: m.tolist() for c, m in motion.items()}} if motion else {}),
                  **({LIDAR_MOTION_KEY: {lid: m.tolist() for lid, m in off_sweep.items()}} if off_sweep else {}),
                  **({SWEEP_MOTION_KEY: over_sweep} if over_sweep else {}),
                  **({READOUT_MOTION_KEY: over_readout} if over_readout else {}),
                  **({PREVIOUS_SWEEP_KEY: previous} if previous is not None else {})},
        )
        rep.frames_synced += 1
        self.frames += 1
        return frame

    def _previous_sweep(self, stamp: int) -> LazySweep | None:
        """The reference sweep just before ``stamp`` when it is at most 1.5 sweep periods earlier (decoded when first
        used; None when there is none or it is farther)."""
        earlier = [s for s in self.recent_sweeps if s < stamp]
        period = self.sync.timing.period_ns if self.sync.timing is not None else None
        if not earlier or period is None or stamp - max(earlier) > 1.5 * period:
            return None
        s = max(earlier)
        msg, drop = self.recent_sweeps[s], self.opt.drop_origin_points
        return LazySweep(s, lambda: msg.points(drop), lidar_id=self.sync.reference)

    def _offsets(self, synced: SyncedSet) -> None:
        for sid, e in [*synced.images.items(), *synced.clouds.items()]:
            self.report.add_offset(sid, e.stamp_ns - synced.sweep.stamp_ns)

    def _count_points(self, c: CloudMessage) -> None:
        if c.n_nonfinite:
            self.report.points_dropped["nonfinite"] += c.n_nonfinite
        if c.n_origin:
            self.report.points_dropped["origin"] += c.n_origin
        if c.time_issue is not None:  # a broken per-point time field: the sweep is used without its times
            self.report.point_times_ignored[c.time_issue] += 1
            if c.topic not in self.time_warned:
                self.time_warned.add(c.topic)
                self.report.warnings.append(
                    f"{c.topic}: per-point times ignored ({_TIME_ISSUES[c.time_issue]}); its sweeps are used "
                    "without them (not deskewed); counted in point_times_ignored")

    def _skip(self, reason: str, exc: CalibBEVError | None) -> bool:
        rep = self.report
        rep.sweeps_skipped += 1
        rep.skipped_sweeps[reason] += 1
        if exc is not None:
            rep.note_error(reason.split(":", 1)[-1], exc.message)
        return False

    def _finalize(self, state: _PassState) -> None:
        rep = self.report
        rep.messages_read = state.messages
        rep.odometry_chain, rep.transforms_refused = self.track.describe(), self.track.refused
        if self.opt.odometry_frame is not None and rep.odometry_chain is None and self.track.dynamic:
            rep.warnings.append(
                f"no odometry: the log's transforms do not chain odometry_frame {self.opt.odometry_frame!r} to the "
                f"base frame {self.rig.base_frame!r} (dynamic transforms for: "
                f"{', '.join(f'{p} -> {c}' for c, (p, _) in sorted(self.track.dynamic.items())[:8])})")
        for sid, b in self._bindings_by_sensor().items():
            rep.sensors_matched[sid] = {"topic": self.bound[sid], "by": b.by, "messages": b.messages}
        for s in self.rig.sensors:
            if s.id in rep.sensors_matched:
                if rep.sensors_matched[s.id]["messages"] == 0:
                    rep.sensors_unmatched[s.id] = f"topic {self.bound[s.id]} has no messages in the read window"
                continue
            if s.id in self.topic_issue:
                rep.sensors_unmatched[s.id] = self.topic_issue[s.id]
            elif s.topic:
                rep.sensors_unmatched[s.id] = (f"topic {s.topic} is not in the log, and no "
                                               f"{'image' if s.type == 'camera' else 'point cloud'} topic has "
                                               f"frame_id {s.frame_id!r}")
            else:
                rep.sensors_unmatched[s.id] = (f"no topic in the rig, and no "
                                               f"{'image' if s.type == 'camera' else 'point cloud'} topic has "
                                               f"frame_id {s.frame_id!r}")

    def _bindings_by_sensor(self) -> dict[str, _Binding]:
        """One summary binding per sensor (messages summed over its channels); the bindings are not modified."""
        out: dict[str, _Binding] = {}
        for b in self.bindings.values():
            if b is None:
                continue
            if b.sensor not in out:
                out[b.sensor] = _Binding(b.sensor, b.kind, b.by, b.messages)
            else:
                out[b.sensor].messages += b.messages
        return out


# ----------------------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------------------


def iter_frames(log: McapLog, rig: Rig, options: SyncOptions | None = None,
                image_reduce: Mapping[str, int] | None = None, defer_images: bool = False) -> Iterator[Frame]:
    """Frames of ``rig`` synchronised on its reference LiDAR, yielded as they complete (see
    :mod:`calibbev.data.mcap_sync`). ``log.sync_report`` holds the report (updated while iterating).

    ``image_reduce`` (camera id -> 1, 2, 4 or 8) decodes those cameras' images at that reduction
    (:mod:`calibbev.data.image_scale`): the frames then match the rig reduced by
    :func:`calibbev.data.image_scale.working_rig`. ``defer_images``: the pictures of cameras that are not required
    are decoded when first used (:meth:`CameraImage.deferred`; video pictures are decoded in stream order anyway): a
    consumer that keeps few of the frames pays for few pictures, and meets a corrupt one as the
    :class:`MessageDecodeError` its first use raises (also counted in the report) instead of a frame left out."""
    for frame in _FramePass(log, rig, options or SyncOptions(), materialize=True, image_reduce=image_reduce,
                            defer_images=defer_images).run():
        assert frame is not None
        yield frame


def sync(log: McapLog, rig: Rig, options: SyncOptions | None = None) -> SyncReport:
    """Run the synchronisation without converting pixels or points (stamps, frame ids and sizes only) and return
    the report (also left in ``log.sync_report``). Fast; used by ``calibbev inspect``."""
    frame_pass = _FramePass(log, rig, options or SyncOptions(), materialize=False)
    for _ in frame_pass.run():
        pass
    return frame_pass.report


class _DeferredPicture:
    """The loader of a deferred picture (:meth:`CameraImage.deferred`): the message's pixels at the reduction; a
    decode error is counted in the pass's report (``skipped_images["decode_error:<topic>"]``) and raised."""

    __slots__ = ("limits", "msg", "reduce", "report")

    def __init__(self, msg: ImageMessage, limits: McapLimits, reduce: int, report: SyncReport) -> None:
        if not isinstance(msg.data, bytes):  # (a view into a buffer the reader may reuse: kept as its own copy)
            msg = dataclasses.replace(msg, data=bytes(msg.data))
        self.msg, self.limits, self.reduce, self.report = msg, limits, reduce, report

    def __call__(self) -> np.ndarray:
        try:
            return self.msg.to_rgb(self.limits, reduce=self.reduce)
        except MessageDecodeError as exc:
            self.report.note_error(self.msg.topic, exc.message)
            self.report.skipped_images[f"decode_error:{self.msg.topic}"] += 1
            raise


class McapFrameSource:
    """A :class:`~calibbev.data.frame.FrameSource` over an MCAP log: ``rig`` plus an iterator of synced frames.

    ``rig`` defaults to the rig embedded in the log (``calibbev.rig`` metadata), else one drafted from its camera infos
    and ``/tf_static``. Every iteration is a fresh streaming pass; ``sync_report`` is the latest pass's report.
    """

    def __init__(self, path: str | Path, rig: Rig | None = None, options: SyncOptions | None = None,
                 limits: McapLimits | None = None) -> None:
        self.log = open_log(path, limits)
        self.rig: Rig = rig or self.log.embedded_rig() or draft_rig_from_log(self.log)
        self.options = options or SyncOptions()
        self.image_reduce: dict[str, int] = {}  # camera id -> decode reduction (set by the engine)
        self.defer_images = False  # pictures decoded on first use (set by the engine, which keeps few frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter_frames(self.log, self.rig, self.options, self.image_reduce, self.defer_images)

    @property
    def sync_report(self) -> SyncReport | None:
        return self.log.sync_report


__all__ = ["McapFrameSource", "SyncOptions", "SyncReport", "iter_frames", "sync"]
