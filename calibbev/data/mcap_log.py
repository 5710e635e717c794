"""MCAP logs: inventory, bounded streaming reads, synchronised frames, and the rig a log carries.

    log = open_log("drive.mcap")
    log.inventory()                      # topics, schemas, encodings, counts, time range (summary section only)
    for frame in log.iter_frames(rig):   # one streaming pass, frames yielded as they complete
        ...
    log.sync_report                      # what was synced, skipped and why

Reading is one pass in file order, never a whole-file sort (mcap's ``log_time_order=True`` would sort in memory).
With a summary section the pass walks the chunk index (``make_reader(...).get_summary()``), skipping chunks outside
the time window or without a wanted topic, exactly as ``iter_messages(log_time_order=False)`` does; the loop is our
own (on mcap's ``Chunk``/``breakup_chunk`` records) so that every chunk's sizes are checked against
:class:`McapLimits` *before* it is read, and a corrupt chunk is skipped and counted instead of ending the read.
Without a summary (or with an unreadable one, e.g. a truncated file) the pass is mcap's ``StreamReader`` over the
records, which stops at the first damage.

Damage: an empty file, a wrong magic or a file with nothing readable raises :class:`CorruptFileError`. When messages
could be read before (or around) the damage they are used, and a :class:`McapSalvageWarning` plus the report's
``warnings`` say how many (``strict=True`` raises instead).
"""

from __future__ import annotations

import io
import re
import struct
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.mcap_decode import (
    DEFAULT_LIMITS,
    CloudMessage,
    Decoded,
    ImageMessage,
    McapLimits,
    MessageDecodeError,
    MessageDecoder,
    kind_of,
    message_stamp,
)
from calibbev.data.mcap_sync import Entry, StreamSynchronizer, SyncedSet, SyncOptions, SyncReport
from calibbev.data.mcap_write import RIG_METADATA_NAME
from calibbev.errors import (
    BadInputError,
    CalibBEVError,
    CorruptFileError,
    LimitExceededError,
    NotFoundError,
    RigValidationError,
    UnsupportedFormatError,
)
from calibbev.rig import Rig

MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapSalvageWarning(UserWarning):
    """A damaged log was read as far as possible; the message says how many messages were recovered."""


# ----------------------------------------------------------------------------------------------------------------------
# Inventory
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class TopicInfo:
    name: str
    schema: str  # schema name ("" for schemaless channels)
    schema_encoding: str
    message_encoding: str
    count: int
    kind: str | None = None  # 'cloud', 'image', 'camera_info', 'tf' or None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "schema": self.schema, "encoding": self.message_encoding,
                "schema_encoding": self.schema_encoding, "count": self.count, "kind": self.kind}


@dataclass
class Inventory:
    """What a log holds. From the summary section alone when there is one (``summary_present``), else from one
    streaming pass over the records."""

    path: str
    size_bytes: int
    profile: str
    library: str
    summary_present: bool
    topics: list[TopicInfo]
    start_ns: int | None
    end_ns: int | None
    message_count: int
    chunk_count: int
    compression: list[str]
    metadata: list[str]  # names of the metadata records
    warnings: list[str] = field(default_factory=list)
    complete: bool = True  # False when the file is damaged and counts are what could be read

    def topic(self, name: str) -> TopicInfo:
        for t in self.topics:
            if t.name == name:
                return t
        raise NotFoundError(f"{self.path}: no topic {name!r} (topics: {', '.join(t.name for t in self.topics)})")

    def topics_of_kind(self, kind: str) -> list[TopicInfo]:
        return [t for t in self.topics if t.kind == kind]

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "size_bytes": self.size_bytes, "profile": self.profile, "library": self.library,
                "summary_present": self.summary_present, "topics": [t.to_dict() for t in self.topics],
                "start_ns": self.start_ns, "end_ns": self.end_ns, "duration_s": round(self.duration_s, 6),
                "message_count": self.message_count, "chunk_count": self.chunk_count,
                "compression": self.compression, "metadata": self.metadata, "warnings": list(self.warnings),
                "complete": self.complete}


def _topic_infos(schemas: dict[int, Any], channels: dict[int, Any], counts: dict[int, int]) -> list[TopicInfo]:
    """One entry per topic (channels of the same topic merged, as in a rosbag with several publishers)."""
    by_topic: dict[str, TopicInfo] = {}
    for cid, ch in sorted(channels.items()):
        sch = schemas.get(ch.schema_id)
        name = sch.name if sch is not None else ""
        enc = sch.encoding if sch is not None else ""
        n = int(counts.get(cid, 0))
        if ch.topic in by_topic:
            by_topic[ch.topic].count += n
            continue
        by_topic[ch.topic] = TopicInfo(ch.topic, name, enc, ch.message_encoding, n, kind_of(name))
    return sorted(by_topic.values(), key=lambda t: t.name)


# ----------------------------------------------------------------------------------------------------------------------
# Low-level reading
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class _PassState:
    """Book-keeping of one read pass: messages read and damage met."""

    messages: int = 0
    damage: list[str] = field(default_factory=list)
    damage_count: int = 0
    chunks_failed: int = 0
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)
    start_ns: int | None = None
    end_ns: int | None = None
    chunk_count: int = 0
    compression: set[str] = field(default_factory=set)
    footer_seen: bool = False


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if type(exc).__name__ not in text else text


class McapLog:
    """A handle on one MCAP file. Cheap to create; each read opens the file itself, so one handle can serve several
    passes (and :class:`McapFrameSource` can be iterated repeatedly). Not thread-safe."""

    def __init__(self, path: str | Path, limits: McapLimits | None = None, validate_crcs: bool = True) -> None:
        self.path = Path(path)
        self.limits = limits or DEFAULT_LIMITS
        self.validate_crcs = validate_crcs
        self._check_file()
        self._summary_loaded = False
        self._summary: Any = None
        self._summary_problem: str | None = None
        self._header: tuple[str, str] = ("", "")
        self._inventory: Inventory | None = None
        self._metadata: dict[str, dict[str, str]] | None = None
        self.sync_report: SyncReport | None = None

    # -- file checks ---------------------------------------------------------------------------------------------------

    def _check_file(self) -> None:
        p = self.path
        if not p.exists():
            raise NotFoundError(f"MCAP file not found: {p}")
        if p.is_dir():
            raise BadInputError(f"{p} is a directory, not an MCAP file")
        self.size = p.stat().st_size
        if self.size == 0:
            raise CorruptFileError(f"{p}: empty file (0 bytes), not an MCAP log")
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
                raise CorruptFileError(f"{p}: truncated: only {self.size} bytes, the MCAP magic is 8")
            hint = " (it looks like a ROS 1 bag; convert it with `mcap convert`)" if head.startswith(b"#ROSBAG") else ""
            raise CorruptFileError(f"{p}: not an MCAP file: starts with {head!r}, expected the MCAP magic "
                                   f"{MCAP_MAGIC!r}{hint}")

    def _load_summary(self) -> None:
        """Read header and summary with mcap's seeking reader; a broken summary is noted, not fatal."""
        if self._summary_loaded:
            return
        from mcap.reader import make_reader

        self._summary_loaded = True
        with open(self.path, "rb") as f:
            footer_problem = self._check_footer(f)
            try:
                reader = make_reader(f)
                hdr = reader.get_header()
                self._header = (hdr.profile, hdr.library)
            except Exception as exc:  # the header is the first record: nothing else can be trusted
                if type(exc).__name__ == "EndOfFile" or isinstance(exc, struct.error):
                    raise CorruptFileError(f"{self.path}: truncated: the file ends inside the MCAP header "
                                           f"({self.size} bytes)") from None
                raise CorruptFileError(f"{self.path}: cannot read the MCAP header: {_describe(exc)}") from None
            if footer_problem:
                self._summary_problem = footer_problem
                return
            try:
                summary = reader.get_summary()
            except Exception as exc:  # mcap raises assorted errors on truncated/corrupt footers
                self._summary_problem = (f"no readable footer/summary ({_describe(exc)}): the file is truncated or "
                                         "corrupt")
                return
        if summary is None:
            return
        for ci in summary.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length > self.size or ci.chunk_start_offset < len(MCAP_MAGIC):
                self._summary_problem = (f"summary indexes a chunk at offset {ci.chunk_start_offset} "
                                         f"(+{ci.chunk_length} bytes) beyond the end of the {self.size}-byte file")
                return
        self._check_counts(len(summary.channels), len(summary.schemas))
        self._summary = summary

    def _check_footer(self, f: Any) -> str | None:
        """Why the footer cannot be trusted (so mcap's summary reader is not pointed at garbage), or None."""
        tail = 1 + 8 + 20 + len(MCAP_MAGIC)  # footer record + closing magic
        if self.size < len(MCAP_MAGIC) + tail:
            return f"the file is only {self.size} bytes: no room for a footer (truncated)"
        f.seek(self.size - tail)
        raw = f.read(tail)
        f.seek(0)
        if raw[-len(MCAP_MAGIC):] != MCAP_MAGIC:
            return "the file does not end with the MCAP magic: it is truncated (or still being written)"
        opcode, length, summary_start, summary_offset_start, _ = struct.unpack("<BQQQI", raw[:29])
        if opcode != 0x02 or length != 20:
            return f"no footer record before the closing magic (opcode {opcode:#x}, length {length})"
        if summary_start >= self.size or summary_offset_start >= self.size:
            return f"the footer points past the end of the file (summary at {summary_start}, file {self.size} bytes)"
        return None

    def _check_counts(self, n_channels: int, n_schemas: int) -> None:
        if n_channels > self.limits.max_channels:
            raise LimitExceededError(f"{self.path}: {n_channels} channels, over the limit of "
                                     f"{self.limits.max_channels} (McapLimits.max_channels)")
        if n_schemas > self.limits.max_schemas:
            raise LimitExceededError(f"{self.path}: {n_schemas} schemas, over the limit of "
                                     f"{self.limits.max_schemas} (McapLimits.max_schemas)")

    @property
    def summary(self) -> Any:
        """mcap's ``Summary`` or None (no summary, or an unreadable one)."""
        self._load_summary()
        return self._summary

    # -- record passes -------------------------------------------------------------------------------------------------

    def _iter_records(self, state: _PassState, topics: set[str] | None = None, start_ns: int | None = None,
                      end_ns: int | None = None, strict: bool = False) -> Iterator[tuple[Any, Any, Any]]:
        """``(schema, channel, message)`` in file order, filtered by topic and log time ``[start_ns, end_ns)``.

        Damage is recorded in ``state.damage`` (and raised at once when ``strict``); :meth:`_finish_pass` turns it
        into an error or a warning.
        """
        self._load_summary()
        if self._summary is not None and self._summary.chunk_indexes:
            yield from self._iter_indexed(state, topics, start_ns, end_ns, strict)
        else:
            yield from self._iter_stream(state, topics, start_ns, end_ns, strict)

    def _damage(self, state: _PassState, text: str, strict: bool) -> None:
        state.damage_count += 1
        if len(state.damage) < 20:  # keep the first few; a lost channel record can make every later message fail
            state.damage.append(text)
        if strict:
            raise CorruptFileError(f"{self.path}: {text} (after {state.messages} messages)")

    def _check_message(self, channel: Any, msg: Any) -> None:
        if len(msg.data) > self.limits.max_message_bytes:
            raise LimitExceededError(
                f"{self.path}: message on {channel.topic} is {len(msg.data)} bytes, over the limit of "
                f"{self.limits.max_message_bytes} (McapLimits.max_message_bytes)",
                detail={"topic": channel.topic, "bytes": len(msg.data)})

    def _iter_indexed(self, state: _PassState, topics: set[str] | None, start_ns: int | None, end_ns: int | None,
                      strict: bool) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import breakup_chunk

        summary = self._summary
        state.schemas.update(summary.schemas)
        state.channels.update(summary.channels)
        lim = self.limits
        with open(self.path, "rb") as f:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if start_ns is not None and ci.message_end_time < start_ns:
                    continue
                if end_ns is not None and ci.message_start_time >= end_ns:
                    continue
                chunk_topics = {state.channels[c].topic for c in ci.message_index_offsets if c in state.channels}
                if topics is not None and ci.message_index_offsets and not (chunk_topics & topics):
                    continue
                if max(ci.chunk_length, ci.uncompressed_size) > lim.max_record_bytes:
                    raise LimitExceededError(
                        f"{self.path}: chunk at offset {ci.chunk_start_offset} is {ci.chunk_length} bytes "
                        f"({ci.uncompressed_size} uncompressed), over the limit of {lim.max_record_bytes} "
                        f"(McapLimits.max_record_bytes); topics in it: {', '.join(sorted(chunk_topics)) or '?'}",
                        detail={"topics": sorted(chunk_topics)})
                try:
                    f.seek(ci.chunk_start_offset)
                    opcode, length = struct.unpack("<BQ", f.read(9))
                    if opcode != Opcode.CHUNK or length > lim.max_record_bytes:
                        raise CorruptFileError(f"expected a chunk record, found opcode {opcode:#x} length {length}")
                    raw = f.read(length)
                    if len(raw) != length:
                        raise CorruptFileError(f"chunk has {len(raw)} of {length} bytes")
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(raw)))
                    if len(chunk.data) != ci.compressed_size:
                        raise CorruptFileError(f"chunk holds {len(chunk.data)} data bytes, its index says "
                                               f"{ci.compressed_size}")
                    if chunk.uncompressed_size > lim.max_record_bytes:
                        raise LimitExceededError(
                            f"{self.path}: chunk at offset {ci.chunk_start_offset} claims {chunk.uncompressed_size} "
                            f"uncompressed bytes, over the limit of {lim.max_record_bytes} "
                            "(McapLimits.max_record_bytes)")
                    records = breakup_chunk(chunk, validate_crc=self.validate_crcs)
                except LimitExceededError:
                    raise
                except Exception as exc:  # zstd/lz4/CRC/struct errors: this chunk is damaged, the next may be fine
                    state.chunks_failed += 1
                    self._damage(state, f"chunk at offset {ci.chunk_start_offset} is unreadable ({_describe(exc)})",
                                 strict)
                    continue
                state.chunk_count += 1
                state.compression.add(chunk.compression or "none")
                for rec in records:
                    if isinstance(rec, Message):
                        ch = state.channels.get(rec.channel_id)
                        if ch is None:
                            self._damage(state, f"message for unknown channel id {rec.channel_id}", strict)
                            continue
                        if topics is not None and ch.topic not in topics:
                            continue
                        if (start_ns is not None and rec.log_time < start_ns) or (
                                end_ns is not None and rec.log_time >= end_ns):
                            continue
                        self._check_message(ch, rec)
                        state.messages += 1
                        yield state.schemas.get(ch.schema_id), ch, rec
                    elif isinstance(rec, Channel):
                        state.channels[rec.id] = rec
                    elif isinstance(rec, Schema):
                        state.schemas[rec.id] = rec

    def _iter_stream(self, state: _PassState, topics: set[str] | None, start_ns: int | None, end_ns: int | None,
                     strict: bool) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.exceptions import RecordLengthLimitExceeded
        from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        lim = self.limits
        with open(self.path, "rb") as f:
            reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=self.validate_crcs,
                                  record_size_limit=lim.max_record_bytes)
            records = reader.records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except RecordLengthLimitExceeded as exc:
                    m = re.search(r"length (\d+)", str(exc))
                    length = int(m.group(1)) if m else 0
                    remaining = self.size - f.tell()
                    if 0 < length <= remaining:
                        raise LimitExceededError(
                            f"{self.path}: a record of {length} bytes at offset {f.tell() - 9}, over the limit of "
                            f"{lim.max_record_bytes} (McapLimits.max_record_bytes)") from None
                    self._damage(state, f"record at offset {f.tell() - 9} claims {length} bytes but only {remaining} "
                                 "remain: the file is truncated or corrupt", strict)
                    break
                except Exception as exc:  # EndOfFile, struct.error, CRC errors... : the stream cannot go on
                    where = f"at offset {f.tell()} of {self.size}"
                    if type(exc).__name__ == "EndOfFile" or isinstance(exc, struct.error):
                        self._damage(state, f"file ends unexpectedly {where} (truncated; no footer)", strict)
                    else:
                        self._damage(state, f"unreadable record {where} ({_describe(exc)})", strict)
                    break
                if isinstance(rec, Chunk):
                    if rec.uncompressed_size > lim.max_record_bytes:
                        raise LimitExceededError(
                            f"{self.path}: a chunk claims {rec.uncompressed_size} uncompressed bytes, over the limit "
                            f"of {lim.max_record_bytes} (McapLimits.max_record_bytes)")
                    if start_ns is not None and rec.message_end_time < start_ns:
                        continue
                    if end_ns is not None and rec.message_start_time >= end_ns:
                        continue
                    try:
                        inner = breakup_chunk(rec, validate_crc=self.validate_crcs)
                    except Exception as exc:  # the chunk's framing was fine: skip it and go on
                        state.chunks_failed += 1
                        self._damage(state, f"a chunk near offset {f.tell()} is unreadable ({_describe(exc)})",
                                     strict)
                        continue
                    state.chunk_count += 1
                    state.compression.add(rec.compression or "none")
                else:
                    inner = [rec]
                for r in inner:
                    if isinstance(r, Message):
                        ch = state.channels.get(r.channel_id)
                        if ch is None:
                            self._damage(state, f"message for unknown channel id {r.channel_id}", strict)
                            continue
                        if topics is not None and ch.topic not in topics:
                            continue
                        if (start_ns is not None and r.log_time < start_ns) or (
                                end_ns is not None and r.log_time >= end_ns):
                            continue
                        self._check_message(ch, r)
                        state.messages += 1
                        yield state.schemas.get(ch.schema_id), ch, r
                    elif isinstance(r, Channel):
                        state.channels[r.id] = r
                        self._check_counts(len(state.channels), len(state.schemas))
                    elif isinstance(r, Schema):
                        state.schemas[r.id] = r
                        self._check_counts(len(state.channels), len(state.schemas))
                    elif isinstance(r, Metadata):
                        self._store_metadata(state.metadata, r.name, r.metadata)
                    elif isinstance(r, (Footer, DataEnd)):
                        state.footer_seen = state.footer_seen or isinstance(r, Footer)

    def _store_metadata(self, into: dict[str, dict[str, str]], name: str, data: dict[str, str]) -> None:
        size = sum(len(k) + len(v) for k, v in data.items())
        if size > self.limits.max_metadata_bytes:
            raise LimitExceededError(f"{self.path}: metadata record {name!r} is {size} bytes, over the limit of "
                                     f"{self.limits.max_metadata_bytes} (McapLimits.max_metadata_bytes)")
        into[name] = dict(data)

    def _finish_pass(self, state: _PassState, what: str, notes: list[str] | None = None) -> None:
        """Raise when damage left nothing readable; warn (and note) when messages were salvaged."""
        if not state.damage:
            return
        first = state.damage[0]
        more = f" (and {state.damage_count - 1} more problems)" if state.damage_count > 1 else ""
        if state.messages == 0:
            raise CorruptFileError(f"{self.path}: {first}{more}; no message could be read")
        text = (f"{self.path} is damaged: {first}{more}; {what}: salvaged {state.messages} messages"
                + (f", skipped {state.chunks_failed} unreadable chunks" if state.chunks_failed else ""))
        warnings.warn(text, McapSalvageWarning, stacklevel=3)
        if notes is not None:
            notes.append(text)

    # -- inventory and metadata ----------------------------------------------------------------------------------------

    def inventory(self) -> Inventory:
        """Topics, schemas, encodings, counts and time range, from the summary section when the log has a usable one
        (statistics + channels), else from one streaming pass (cached)."""
        if self._inventory is not None:
            return self._inventory
        self._load_summary()
        s = self._summary
        notes: list[str] = []
        if self._summary_problem:
            notes.append(self._summary_problem)
        if s is not None and s.statistics is not None and (s.channels or s.statistics.channel_count == 0):
            st = s.statistics
            start = st.message_start_time if st.message_count else None
            end = st.message_end_time if st.message_count else None
            inv = Inventory(str(self.path), self.size, *self._header, True,
                            _topic_infos(s.schemas, s.channels, st.channel_message_counts), start, end,
                            st.message_count, st.chunk_count or len(s.chunk_indexes),
                            sorted({ci.compression or "none" for ci in s.chunk_indexes}),
                            sorted({m.name for m in s.metadata_indexes}), notes)
        else:
            if s is not None:
                notes.append("summary has no statistics or channels; counted in one streaming pass")
            state = _PassState()
            for _, _, msg in self._iter_stream(state, None, None, None, strict=False):
                state.counts[msg.channel_id] += 1
                t = msg.log_time
                state.start_ns = t if state.start_ns is None else min(state.start_ns, t)
                state.end_ns = t if state.end_ns is None else max(state.end_ns, t)
            self._finish_pass(state, "inventory", notes)
            self._metadata = dict(state.metadata)
            inv = Inventory(str(self.path), self.size, *self._header, False,
                            _topic_infos(state.schemas, state.channels, state.counts), state.start_ns, state.end_ns,
                            state.messages, state.chunk_count, sorted(state.compression), sorted(state.metadata),
                            notes, complete=not state.damage)
        self._inventory = inv
        return inv

    def metadata(self) -> dict[str, dict[str, str]]:
        """All metadata records, ``name -> {key: value}`` (a later record of the same name wins)."""
        if self._metadata is not None:
            return self._metadata
        self._load_summary()
        out: dict[str, dict[str, str]] = {}
        if self._summary is not None:
            from mcap.data_stream import ReadDataStream
            from mcap.records import Metadata

            with open(self.path, "rb") as f:
                for mi in self._summary.metadata_indexes:
                    if mi.length > self.limits.max_metadata_bytes + 64:
                        raise LimitExceededError(
                            f"{self.path}: metadata record {mi.name!r} is {mi.length} bytes, over the limit of "
                            f"{self.limits.max_metadata_bytes} (McapLimits.max_metadata_bytes)")
                    try:
                        f.seek(mi.offset)
                        raw = f.read(mi.length)
                        _, length = struct.unpack("<BQ", raw[:9])
                        rec = Metadata.read(ReadDataStream(io.BytesIO(raw[9:9 + length])))
                    except Exception as exc:
                        raise CorruptFileError(f"{self.path}: metadata record {mi.name!r} at offset {mi.offset} is "
                                               f"unreadable ({_describe(exc)})") from None
                    self._store_metadata(out, rec.name, rec.metadata)
        else:
            self.inventory()  # the streaming inventory pass collects metadata
            out = self._metadata or {}
        self._metadata = out
        return out

    def embedded_rig(self) -> Rig | None:
        """The rig stored in the ``calibbev.rig`` metadata record (e.g. a simulated log's ground truth), or None."""
        md = self.metadata().get(RIG_METADATA_NAME)
        return None if md is None else _parse_rig_metadata(md, self.path)

    def draft_rig(self, name: str | None = None) -> Rig:
        """A rig drafted from the log's camera infos and static transforms (see :func:`draft_rig_from_log`)."""
        from calibbev.data.mcap_rig import draft_rig_from_log

        return draft_rig_from_log(self, name=name)

    # -- decoded messages ----------------------------------------------------------------------------------------------

    def iter_decoded(self, topics: set[str] | None = None, start_ns: int | None = None, end_ns: int | None = None,
                     strict: bool = False, notes: list[str] | None = None,
                     on_error: Callable[[str, MessageDecodeError], None] | None = None,
                     ) -> Iterator[tuple[Any, Any, Any, Decoded]]:
        """``(schema, channel, message, decoded)`` for messages of the supported schemas, in file order.

        A message that fails to decode is passed to ``on_error(topic, exc)`` (default: re-raised). Damage is handled
        as in every pass: salvage with a warning (appended to ``notes``) or :class:`CorruptFileError`.
        """
        dec = MessageDecoder(self.limits)
        state = _PassState()
        for schema, ch, msg in self._iter_records(state, topics, start_ns, end_ns, strict):
            if schema is None or kind_of(schema.name) is None:
                continue
            try:
                d = dec.decode(schema, ch, msg)
            except MessageDecodeError as exc:
                if on_error is None:
                    raise
                on_error(ch.topic, exc)
                continue
            if d is not None:
                yield schema, ch, msg, d
        self._finish_pass(state, "decode", notes)

    # -- synchronised frames -------------------------------------------------------------------------------------------

    def iter_frames(self, rig: Rig, options: SyncOptions | None = None) -> Iterator[Frame]:
        """Frames of ``rig`` synchronised on its reference LiDAR, yielded as they complete (see
        :mod:`calibbev.data.mcap_sync`). ``self.sync_report`` holds the report (updated while iterating)."""
        for frame in _FramePass(self, rig, options or SyncOptions(), materialize=True).run():
            assert frame is not None
            yield frame

    def sync(self, rig: Rig, options: SyncOptions | None = None) -> SyncReport:
        """Run the synchronisation without converting pixels or points (stamps, frame ids and sizes only) and return
        the report. Fast; used by ``calibbev inspect``."""
        for _ in _FramePass(self, rig, options or SyncOptions(), materialize=False).run():
            pass
        assert self.sync_report is not None
        return self.sync_report


def _parse_rig_metadata(md: dict[str, str], path: Path) -> Rig:
    text = md.get("rig")
    if text is None:
        raise CorruptFileError(f"{path}: metadata {RIG_METADATA_NAME!r} has no 'rig' key (keys: {sorted(md)})")
    try:
        return Rig.parse(text)
    except RigValidationError as exc:
        raise CorruptFileError(f"{path}: the embedded rig ({RIG_METADATA_NAME!r} metadata) is invalid: "
                               f"{exc.message}") from None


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
    def __init__(self, log: McapLog, rig: Rig, opt: SyncOptions, materialize: bool) -> None:
        if not rig.lidars:
            raise BadInputError(f"rig {rig.name!r} has no LiDAR: frames are synchronised on a LiDAR sweep")
        ref = opt.reference_lidar or rig.lidars[0].id
        if ref not in {s.id for s in rig.lidars}:
            raise BadInputError(f"reference_lidar {ref!r} is not a LiDAR of rig {rig.name!r} "
                                f"(LiDARs: {', '.join(s.id for s in rig.lidars)})")
        self.log, self.rig, self.opt, self.materialize = log, rig, opt, materialize
        self.ref = ref
        self.report = SyncReport(reference_lidar=ref, tolerance_ns=opt.tolerance_ns)
        log.sync_report = self.report
        self.decoder = MessageDecoder(log.limits)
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
        self.bound: dict[str, str] = {}  # sensor id -> topic
        self.pending_frame_check: set[int] = set()  # channels waiting for a first message to compare frame ids
        self.topic_issue: dict[str, str] = {}
        self.unreadable: set[str] = set()
        self.gt_rig: Rig | None = None
        self.sync = StreamSynchronizer([s.id for s in rig.cameras], ref, [s.id for s in rig.lidars], opt,
                                       self.report)
        self.frames = 0

    # -- sensor matching -----------------------------------------------------------------------------------------------

    def _bind_channel(self, schema: Any, ch: Any) -> None:
        """Bind a channel whose topic is a sensor's ``topic`` (a topic match replaces an earlier frame_id match);
        image/cloud channels of other topics wait for their first message's frame_id."""
        kind = kind_of(schema.name) if schema is not None else None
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
                if self.bindings.get(cid) is not None or cid in self.pending_frame_check}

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
        tol = opt.tolerance_ns
        start = None if opt.start_ns is None else opt.start_ns - tol
        end = None if opt.end_ns is None else opt.end_ns + tol
        for schema, ch, msg in self.log._iter_records(state, self._wanted_topics(), start, end, opt.strict):
            rep.messages_read = state.messages
            if ch.id not in self.bindings:  # bind every channel seen so far, topic matches before frame ids
                for cid, c in list(state.channels.items()):
                    if cid not in self.bindings:
                        self._bind_channel(state.schemas.get(c.schema_id), c)
            b = self.bindings[ch.id]
            if b is None and ch.id not in self.pending_frame_check:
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
        return self.sync.add(b.sensor, Entry(stamp, log_time, d))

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
            pts = sweep.points(self.opt.drop_origin_points)
        except MessageDecodeError as exc:
            return self._skip(f"decode_error:{sweep.topic}", exc)
        self._count_points(sweep)
        if pts.shape[0] == 0:
            return self._skip(f"empty_cloud:{self.ref}", None)
        clouds[self.ref] = LidarSweep(pts, synced.sweep.stamp_ns)
        for lid, e in synced.clouds.items():
            try:
                p = e.payload.points(self.opt.drop_origin_points)
            except MessageDecodeError as exc:
                rep.note_error(e.payload.topic, exc.message)
                missing.append(lid)
                continue
            self._count_points(e.payload)
            if p.shape[0]:
                clouds[lid] = LidarSweep(p, e.stamp_ns)
            else:
                missing.append(lid)
        required = self.sync.required
        for cam, e in synced.images.items():
            try:
                rgb = e.payload.to_rgb(self.log.limits)
            except MessageDecodeError as exc:
                if cam in required:
                    return self._skip(f"decode_error:{e.payload.topic}", exc)
                rep.note_error(e.payload.topic, exc.message)
                missing.append(cam)
                continue
            intr = self.rig.sensor(cam).intrinsics
            assert intr is not None
            if (rgb.shape[1], rgb.shape[0]) != (intr.width, intr.height):
                if cam in required:
                    return self._skip(f"size_mismatch:{cam}", None)
                missing.append(cam)
                continue
            images[cam] = CameraImage(rgb, e.stamp_ns)
        if self.rig.cameras and not images:
            return self._skip("no_images", None)
        for m in missing:
            rep.missing[m] += 1
        self._offsets(synced)
        frame = Frame(
            timestamp_ns=synced.sweep.stamp_ns, images=images, clouds=clouds, gt_rig=self.gt_rig, index=self.frames,
            meta={"source": str(self.log.path), "log_time_ns": synced.sweep.log_time_ns,
                  "offsets_ns": {c: e.stamp_ns - synced.sweep.stamp_ns for c, e in synced.images.items()
                                 if c in images},
                  "topics": {s: self.bound.get(s) for s in [*clouds, *images]}},
        )
        rep.frames_synced += 1
        self.frames += 1
        return frame

    def _offsets(self, synced: SyncedSet) -> None:
        for sid, e in [*synced.images.items(), *synced.clouds.items()]:
            self.report.add_offset(sid, e.stamp_ns - synced.sweep.stamp_ns)

    def _count_points(self, c: CloudMessage) -> None:
        if c.n_nonfinite:
            self.report.points_dropped["nonfinite"] += c.n_nonfinite
        if c.n_origin:
            self.report.points_dropped["origin"] += c.n_origin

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


def open_log(path: str | Path, limits: McapLimits | None = None, validate_crcs: bool = True) -> McapLog:
    """Open an MCAP log (checks that it exists and starts with the MCAP magic; reads nothing else yet)."""
    return McapLog(path, limits=limits, validate_crcs=validate_crcs)


def read_rig_metadata(path: str | Path, limits: McapLimits | None = None) -> Rig | None:
    """The rig embedded in a log's ``calibbev.rig`` metadata record, or None when it has none."""
    return open_log(path, limits).embedded_rig()


class McapFrameSource:
    """A :class:`~calibbev.data.frame.FrameSource` over an MCAP log: ``rig`` plus an iterator of synced frames.

    ``rig`` defaults to the rig embedded in the log (``calibbev.rig`` metadata), else one drafted from its camera infos
    and ``/tf_static``. Every iteration is a fresh streaming pass; ``sync_report`` is the latest pass's report.
    """

    def __init__(self, path: str | Path, rig: Rig | None = None, options: SyncOptions | None = None,
                 limits: McapLimits | None = None) -> None:
        self.log = open_log(path, limits)
        self.rig: Rig = rig or self.log.embedded_rig() or self.log.draft_rig()
        self.options = options or SyncOptions()

    def __iter__(self) -> Iterator[Frame]:
        return self.log.iter_frames(self.rig, self.options)

    @property
    def sync_report(self) -> SyncReport | None:
        return self.log.sync_report


def draft_rig_from_log(path: str | Path | McapLog, *, name: str | None = None,
                       limits: McapLimits | None = None) -> Rig:
    """See :func:`calibbev.data.mcap_rig.draft_rig_from_log`."""
    from calibbev.data.mcap_rig import draft_rig_from_log as _draft

    return _draft(path, name=name, limits=limits)


__all__ = ["Inventory", "McapFrameSource", "McapLimits", "McapLog", "McapSalvageWarning", "SyncOptions", "SyncReport",
           "TopicInfo", "draft_rig_from_log", "open_log", "read_rig_metadata"]
