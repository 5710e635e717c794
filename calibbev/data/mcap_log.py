"""MCAP logs: inventory, metadata, bounded streaming reads and the rig a log carries (low-level reading).

    log = open_log("drive.mcap")
    log.inventory()                      # topics, schemas, encodings, counts, time range (summary section only)
    log.embedded_rig()                   # the rig in the ``calibbev.rig`` metadata record, or None
    for schema, channel, message, decoded in log.iter_decoded({"/tf_static"}):
        ...

Synchronised frames are :mod:`calibbev.data.mcap_frames` (``iter_frames(log, rig)``, ``sync(log, rig)``,
``McapFrameSource``; the latest pass's report is left in ``log.sync_report``); a rig drafted from the log's camera
infos and static transforms is :func:`calibbev.data.mcap_rig.draft_rig_from_log`. This module imports neither.

Reading is one pass in file order, never a whole-file sort (mcap's ``log_time_order=True`` would sort in memory).
With a summary section the pass walks the chunk index (``make_reader(...).get_summary()``), skipping chunks outside
the time window or without a wanted topic, exactly as ``iter_messages(log_time_order=False)`` does; the loop is our
own (on mcap's ``Chunk``/``breakup_chunk`` records) so that every chunk's sizes are checked against
:class:`McapLimits` *before* it is read, and a corrupt chunk is skipped and counted instead of ending the read.
Without a summary (or with an unreadable one, e.g. a truncated file) the pass is mcap's ``StreamReader`` over the
records, which stops at the first damage. Both passes feed the same record loop (``McapLog._iter_messages``): it
collects channels and schemas (counted against ``McapLimits.max_channels`` / ``max_schemas``), stores metadata and
yields the wanted messages.

Damage: an empty file, a wrong magic or a file with nothing readable raises :class:`CorruptFileError`. When messages
could be read before (or around) the damage they are used, and a :class:`McapSalvageWarning` plus the report's
``warnings`` say how many (``strict=True`` raises instead).
"""

from __future__ import annotations

import hashlib
import io
import re
import struct
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibbev.data.mcap_decode import (
    DEFAULT_LIMITS,
    Decoded,
    McapLimits,
    MessageDecodeError,
    MessageDecoder,
    kind_of,
)
from calibbev.data.mcap_sync import SyncReport
from calibbev.data.mcap_write import RIG_METADATA_NAME
from calibbev.errors import BadInputError, CorruptFileError, LimitExceededError, NotFoundError, RigValidationError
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
    passes (and :class:`~calibbev.data.mcap_frames.McapFrameSource` can be iterated repeatedly). Not thread-safe."""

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
        self.sync_report: SyncReport | None = None  # the latest frame pass's report (set by calibbev.data.mcap_frames)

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
        """The pass over the summary's chunk index: channels and schemas from the summary, then the records of every
        wanted chunk through :meth:`_iter_messages`."""
        summary = self._summary
        state.schemas.update(summary.schemas)
        state.channels.update(summary.channels)
        with open(self.path, "rb") as f:
            yield from self._iter_messages(state, self._indexed_records(f, state, topics, start_ns, end_ns, strict),
                                           topics, start_ns, end_ns, strict)

    def _indexed_records(self, f: Any, state: _PassState, topics: set[str] | None, start_ns: int | None,
                         end_ns: int | None, strict: bool) -> Iterator[Any]:
        """The records of each chunk the index says may hold wanted messages, in file order; every chunk's sizes are
        checked against the limits before it is read, and an unreadable chunk is recorded as damage and skipped."""
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Chunk
        from mcap.stream_reader import breakup_chunk

        lim = self.limits
        for ci in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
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
            yield from records

    def _iter_stream(self, state: _PassState, topics: set[str] | None, start_ns: int | None, end_ns: int | None,
                     strict: bool) -> Iterator[tuple[Any, Any, Any]]:
        """The pass over the records in file order (no summary, or an unusable one), through :meth:`_iter_messages`."""
        with open(self.path, "rb") as f:
            yield from self._iter_messages(state, self._streamed_records(f, state, start_ns, end_ns, strict),
                                           topics, start_ns, end_ns, strict)

    def _streamed_records(self, f: Any, state: _PassState, start_ns: int | None, end_ns: int | None,
                          strict: bool) -> Iterator[Any]:
        """Every record of the file in order, with the records of each chunk in the time window in place of the
        chunk; the first damage that the stream cannot step over ends it (recorded as damage)."""
        from mcap.exceptions import RecordLengthLimitExceeded
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader, breakup_chunk

        lim = self.limits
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
            if not isinstance(rec, Chunk):
                yield rec
                continue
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
                self._damage(state, f"a chunk near offset {f.tell()} is unreadable ({_describe(exc)})", strict)
                continue
            state.chunk_count += 1
            state.compression.add(rec.compression or "none")
            yield from inner

    def _iter_messages(self, state: _PassState, records: Iterable[Any], topics: set[str] | None,
                       start_ns: int | None, end_ns: int | None, strict: bool) -> Iterator[tuple[Any, Any, Any]]:
        """The one loop over records, for both passes: ``(schema, channel, message)`` for each message of a wanted
        topic in ``[start_ns, end_ns)`` (checked against the message size limit); channels and schemas are collected
        (and counted against the limits), metadata stored, a footer noted."""
        from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema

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
                self._check_counts(len(state.channels), len(state.schemas))
            elif isinstance(rec, Schema):
                state.schemas[rec.id] = rec
                self._check_counts(len(state.channels), len(state.schemas))
            elif isinstance(rec, Metadata):
                self._store_metadata(state.metadata, rec.name, rec.metadata)
            elif isinstance(rec, (Footer, DataEnd)):
                state.footer_seen = state.footer_seen or isinstance(rec, Footer)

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


def _parse_rig_metadata(md: dict[str, str], path: Path) -> Rig:
    text = md.get("rig")
    if text is None:
        raise CorruptFileError(f"{path}: metadata {RIG_METADATA_NAME!r} has no 'rig' key (keys: {sorted(md)})")
    digest = md.get("sha256")  # (records written before the digest have none: taken as they are)
    if digest is not None and hashlib.sha256(text.encode()).hexdigest() != digest.strip().lower():
        raise CorruptFileError(f"{path}: the embedded rig ({RIG_METADATA_NAME!r} metadata) does not match its "
                               "sha256: the record was altered or damaged after it was written")
    try:
        return Rig.parse(text)
    except RigValidationError as exc:
        raise CorruptFileError(f"{path}: the embedded rig ({RIG_METADATA_NAME!r} metadata) is invalid: "
                               f"{exc.message}") from None


# ----------------------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------------------


def open_log(path: str | Path, limits: McapLimits | None = None, validate_crcs: bool = True) -> McapLog:
    """Open an MCAP log (checks that it exists and starts with the MCAP magic; reads nothing else yet)."""
    return McapLog(path, limits=limits, validate_crcs=validate_crcs)


def read_rig_metadata(path: str | Path, limits: McapLimits | None = None) -> Rig | None:
    """The rig embedded in a log's ``calibbev.rig`` metadata record, or None when it has none."""
    return open_log(path, limits).embedded_rig()


__all__ = ["Inventory", "McapLimits", "McapLog", "McapSalvageWarning", "TopicInfo", "open_log", "read_rig_metadata"]
