"""Whole-file verification of an uploaded MCAP log, before it becomes ``ready``.

The summary section alone says little: a log with a zeroed region in the middle, or with junk (another log) appended
after its closing magic, can keep a perfectly readable summary. :func:`verify_mcap` reads every byte once, in file
order, with mcap's record classes (``mcap.records``) and checks:

* the opening magic, then every record's framing (opcode, length within the file and the record limit; opcode 0 and
  the reserved opcodes 0x10-0x7F are damage, user opcodes 0x80-0xFF are skipped as the spec says);
* every record parses within its own length (a field that runs past it is damage);
* chunks: compressed size, decompression, uncompressed size and the uncompressed CRC; the records inside parse and
  are schemas, channels or messages only; each message's log time lies in its chunk's time range;
* the message indexes after each chunk (outside every CRC): each entry names a message of its channel at that offset
  and log time in that chunk, none twice;
* a message's channel and a channel's schema are defined before use; attachment CRCs;
* the data-section CRC (``DataEnd``) and the summary CRC (``Footer``) when the writer stored them;
* the summary agrees with the data: every chunk index and metadata index points at the record it names, and the
  statistics' message counts are the counts found;
* the footer is followed by the closing magic and then by nothing: no trailing bytes, no second log.

The first problem raises :class:`CorruptFileError` whose message says what and where (byte offset), with
``detail={"offset": ..., "problem": ...}``. Reading is sequential, one record in memory at a time (a chunk is at most
``McapLimits.max_record_bytes``).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from calibbev.errors import CorruptFileError, LimitExceededError

MAGIC = b"\x89MCAP0\r\n"
_BLOCK = 1 << 20
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


@dataclass
class VerifyReport:
    """What a verified log holds (for the log and the tests)."""

    bytes: int = 0
    records: int = 0
    chunks: int = 0
    messages: int = 0
    channel_messages: Counter = field(default_factory=Counter)
    summary_checked: bool = False


class _Exact(io.BytesIO):
    """A record body: a read that runs past its end is damage, not a short read."""

    def read(self, n: int | None = -1) -> bytes:  # type: ignore[override]
        data = super().read(n)
        if n is not None and n >= 0 and len(data) != n:
            raise _Short(f"a field needs {n} bytes, {len(data)} remain in the record")
        return data


class _Short(Exception):
    pass


def _damage(offset: int, problem: str, text: str) -> CorruptFileError:
    return CorruptFileError(f"the MCAP log is damaged at byte {offset}: {text}",
                            detail={"offset": offset, "problem": problem})


def _parse(cls: Any, body: bytes, offset: int, what: str, *extra: Any) -> tuple[Any, int]:
    """``cls.read`` over exactly ``body``; returns the record and the bytes it used."""
    from mcap.data_stream import ReadDataStream

    buf = _Exact(body)
    try:
        rec = cls.read(ReadDataStream(buf), *extra)
    except (_Short, struct.error, UnicodeDecodeError, ValueError, OverflowError) as exc:
        raise _damage(offset, "bad-record", f"the {what} record does not parse ({exc})") from None
    except Exception as exc:  # mcap's EndOfFile and friends
        raise _damage(offset, "bad-record", f"the {what} record does not parse ({type(exc).__name__})") from None
    return rec, buf.tell()


class _Reader:
    """Sequential reads with a running CRC-32 and the offset of every byte."""

    def __init__(self, f: BinaryIO, size: int) -> None:
        self.f, self.size, self.pos, self.crc = f, size, 0, 0

    def read(self, n: int) -> bytes:
        data = self.f.read(n)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)
        return data


def verify_mcap(path: str | Path, max_record_bytes: int) -> VerifyReport:
    """Check the whole file (see the module doc); raises :class:`CorruptFileError` at the first problem and
    :class:`LimitExceededError` for a record over ``max_record_bytes``."""
    from mcap import records as R

    path = Path(path)
    size = path.stat().st_size
    rep = VerifyReport(bytes=size)
    schemas: set[int] = set()
    channels: set[int] = set()
    chunk_at: dict[int, tuple[int, int]] = {}  # offset -> (record length incl. the 9-byte prefix, compressed size)
    metadata_at: dict[int, tuple[int, str]] = {}  # offset -> (record length, name)
    chunk_indexes: list[Any] = []
    metadata_indexes: list[Any] = []
    statistics: Any = None
    summary_start_pos: int | None = None  # where the first record after DataEnd starts
    in_summary = False
    chunk_messages: dict[int, tuple[int, int]] | None = None  # the last chunk's messages (its message indexes follow)
    indexed: set[int] = set()  # ... and those its indexes named so far
    with open(path, "rb") as f:
        r = _Reader(f, size)
        head = r.read(len(MAGIC))
        if head != MAGIC:
            hint = " (it looks like a ROS 1 bag; convert it with `mcap convert`)" if head.startswith(b"#ROSBAG") else ""
            raise _damage(0, "bad-magic", f"the file does not start with the MCAP magic: it is not an MCAP log{hint}")
        while True:
            start = r.pos
            crc_before = r.crc
            head = r.read(9)
            if len(head) < 9:
                raise _damage(start, "truncated", "the file ends before its footer (truncated)")
            opcode, length = struct.unpack("<BQ", head)
            if length > size - r.pos:
                raise _damage(start, "truncated" if opcode in _KNOWN else "bad-record",
                              f"a record (opcode {opcode:#04x}) claims {length} bytes but only {size - r.pos} "
                              "remain (truncated, or damaged framing)")
            if length > max_record_bytes:
                raise LimitExceededError(f"a record of {length} bytes at byte {start} is over the limit of "
                                         f"{max_record_bytes} (McapLimits.max_record_bytes)")
            if opcode not in _KNOWN and opcode < 0x80:
                raise _damage(start, "bad-record", f"no MCAP record has opcode {opcode:#04x} (zeroed or overwritten "
                              "bytes?)")
            body = r.read(length)
            rep.records += 1
            if opcode >= 0x80:
                continue  # a user-defined record: skipped, as the spec says
            if in_summary and summary_start_pos is None and opcode != R.Opcode.FOOTER:
                summary_start_pos = start
            if opcode not in (R.Opcode.CHUNK, R.Opcode.MESSAGE_INDEX):
                chunk_messages = None  # message indexes follow their chunk directly
            if opcode == R.Opcode.HEADER:
                if rep.records != 1:
                    raise _damage(start, "bad-record", "a second header record in the middle of the log (two logs "
                                  "joined together?)")
                _parse(R.Header, body, start, "header")
            elif rep.records == 1:
                raise _damage(start, "bad-record", "the first record is not the header")
            elif opcode == R.Opcode.SCHEMA:
                rec, _ = _parse(R.Schema, body, start, "schema")
                schemas.add(rec.id)
            elif opcode == R.Opcode.CHANNEL:
                rec, _ = _parse(R.Channel, body, start, "channel")
                _check_channel(rec, schemas, start)
                channels.add(rec.id)
            elif opcode == R.Opcode.MESSAGE:
                rec, _ = _parse(R.Message, body, start, "message", length)
                _count_message(rep, rec, channels, start)
            elif opcode == R.Opcode.CHUNK:
                if in_summary:
                    raise _damage(start, "bad-record", "a chunk after the data section ended")
                chunk, used = _parse(R.Chunk, body, start, "chunk")
                chunk_messages = _verify_chunk(chunk, start, rep, schemas, channels, max_record_bytes)
                indexed = set()
                chunk_at[start] = (9 + length, len(chunk.data))
                rep.chunks += 1
            elif opcode == R.Opcode.ATTACHMENT:
                _, used = _parse(R.Attachment, body, start, "attachment")
                stored = struct.unpack("<I", body[used - 4:used])[0]
                if stored != 0 and zlib.crc32(body[:used - 4]) != stored:
                    raise _damage(start, "crc", "the attachment fails its CRC check")
            elif opcode == R.Opcode.METADATA:
                rec, _ = _parse(R.Metadata, body, start, "metadata")
                metadata_at[start] = (9 + length, rec.name)
            elif opcode == R.Opcode.DATA_END:
                rec, _ = _parse(R.DataEnd, body, start, "data end")
                if rec.data_section_crc not in (0, crc_before):
                    raise _damage(start, "crc", f"the data section fails its CRC check (stored "
                                  f"{rec.data_section_crc:#010x}, computed {crc_before:#010x}): bytes before this "
                                  "point were changed")
                in_summary = True
            elif opcode == R.Opcode.CHUNK_INDEX:
                chunk_indexes.append(_parse(R.ChunkIndex, body, start, "chunk index")[0])
            elif opcode == R.Opcode.METADATA_INDEX:
                metadata_indexes.append(_parse(R.MetadataIndex, body, start, "metadata index")[0])
            elif opcode == R.Opcode.STATISTICS:
                statistics = _parse(R.Statistics, body, start, "statistics")[0]
            elif opcode == R.Opcode.MESSAGE_INDEX:
                _check_message_index(_parse(R.MessageIndex, body, start, "message index")[0], chunk_messages,
                                     indexed, start)
            elif opcode in (R.Opcode.ATTACHMENT_INDEX, R.Opcode.SUMMARY_OFFSET):
                cls = {R.Opcode.ATTACHMENT_INDEX: R.AttachmentIndex, R.Opcode.SUMMARY_OFFSET: R.SummaryOffset}[opcode]
                _parse(cls, body, start, cls.__name__)
            elif opcode == R.Opcode.FOOTER:
                footer, _ = _parse(R.Footer, body, start, "footer")
                _check_footer(f, footer, start, summary_start_pos, size)
                break
        end_magic = r.read(len(MAGIC))
        if end_magic != MAGIC:
            raise _damage(r.pos - len(end_magic), "truncated" if len(end_magic) < len(MAGIC) else "bad-magic",
                          "the footer is not followed by the closing MCAP magic")
        if r.pos != size:
            extra = size - r.pos
            more = f.read(len(MAGIC))
            kind = "another MCAP log appended after it" if more == MAGIC else "junk appended after it"
            raise _damage(r.pos, "trailing-data", f"{extra} bytes follow the end of the log ({kind}); upload one "
                          "complete log per file")
    _check_summary(rep, chunk_at, metadata_at, chunk_indexes, metadata_indexes, statistics)
    return rep


_KNOWN = set(range(0x01, 0x10))


def _check_channel(rec: Any, schemas: set[int], start: int) -> None:
    if rec.schema_id != 0 and rec.schema_id not in schemas:
        raise _damage(start, "bad-reference", f"channel {rec.id} ({rec.topic!r}) names schema {rec.schema_id}, which "
                      "no earlier record defines")


def _count_message(rep: VerifyReport, rec: Any, channels: set[int], start: int) -> None:
    if rec.channel_id not in channels:
        raise _damage(start, "bad-reference", f"a message on channel {rec.channel_id}, which no earlier record "
                      "defines")
    rep.messages += 1
    rep.channel_messages[rec.channel_id] += 1


def _verify_chunk(chunk: Any, start: int, rep: VerifyReport, schemas: set[int], channels: set[int],
                  max_record_bytes: int) -> dict[int, tuple[int, int]]:
    """Check one chunk (see the module doc); returns its messages, ``{offset in the chunk: (channel, log time)}``,
    which the message indexes after it must name exactly."""
    from mcap import records as R

    if chunk.uncompressed_size > max_record_bytes:
        raise LimitExceededError(f"the chunk at byte {start} claims {chunk.uncompressed_size} uncompressed bytes, "
                                 f"over the limit of {max_record_bytes} (McapLimits.max_record_bytes)")
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _damage(start, "bad-record", f"the chunk is compressed with {chunk.compression!r}, which MCAP "
                          "does not define")
    except CorruptFileError:
        raise
    except Exception as exc:  # zstd / lz4 errors
        raise _damage(start, "bad-chunk", f"the chunk does not decompress ({chunk.compression}: {exc})") from None
    if len(data) != chunk.uncompressed_size:
        raise _damage(start, "bad-chunk", f"the chunk decompresses to {len(data)} bytes, its header says "
                      f"{chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _damage(start, "crc", f"the chunk fails its CRC check (stored {chunk.uncompressed_crc:#010x}, "
                          f"computed {crc:#010x})")
    pos, n = 0, len(data)
    messages: dict[int, tuple[int, int]] = {}
    while pos < n:
        if n - pos < 9:
            raise _damage(start, "bad-chunk", f"the chunk ends inside a record header (at {pos} of {n} bytes)")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if length > n - pos - 9:
            raise _damage(start, "bad-chunk", f"a record inside the chunk claims {length} bytes, {n - pos - 9} "
                          "remain")
        if opcode == R.Opcode.MESSAGE:  # the hot path: the fixed fields only, the payload is not copied
            if length < _MESSAGE_HEAD.size:
                raise _damage(start, "bad-record", f"a message record inside the chunk has {length} bytes, fewer "
                              f"than its {_MESSAGE_HEAD.size} fixed ones")
            channel_id, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(data, pos + 9)
            if channel_id not in channels:
                raise _damage(start, "bad-reference", f"a message on channel {channel_id}, which no earlier record "
                              "defines")
            rep.messages += 1
            rep.channel_messages[channel_id] += 1
            if not chunk.message_start_time <= log_time <= chunk.message_end_time:
                raise _damage(start, "bad-chunk", f"a message logged at {log_time} ns lies outside its chunk's "
                              f"time range [{chunk.message_start_time}, {chunk.message_end_time}]")
            messages[pos] = (channel_id, log_time)
            pos += 9 + length
            continue
        body = bytes(data[pos + 9:pos + 9 + length])
        if opcode == R.Opcode.SCHEMA:
            schemas.add(_parse(R.Schema, body, start, "schema (in a chunk)")[0].id)
        elif opcode == R.Opcode.CHANNEL:
            rec = _parse(R.Channel, body, start, "channel (in a chunk)")[0]
            _check_channel(rec, schemas, start)
            channels.add(rec.id)
        elif opcode < 0x80:
            raise _damage(start, "bad-chunk", f"a record with opcode {opcode:#04x} inside a chunk (only schemas, "
                          "channels and messages belong there)")
        pos += 9 + length
    return messages


def _check_message_index(rec: Any, chunk_messages: dict[int, tuple[int, int]] | None, indexed: set[int],
                         start: int) -> None:
    """A message index names messages of the chunk just before it: every entry must be a message of that channel at
    that offset and log time (the index is outside every CRC, and readers seek and filter by it), and no message
    may be indexed twice."""
    if chunk_messages is None:
        raise _damage(start, "bad-index", "a message index that follows no chunk")
    for log_time, offset in rec.records:
        got = chunk_messages.get(offset)
        if got is None or got[0] != rec.channel_id or got[1] != log_time or offset in indexed:
            what = ("names no message" if got is None else
                    f"names a message of channel {got[0]} logged at {got[1]} ns" if offset not in indexed else
                    "names a message already indexed")
            raise _damage(start, "bad-index", f"the message index of channel {rec.channel_id} says a message logged "
                          f"at {log_time} ns lies at offset {offset} of the chunk before it, but that offset "
                          f"{what}")
        indexed.add(offset)


def _check_footer(f: BinaryIO, footer: Any, start: int, summary_start_pos: int | None, size: int) -> None:
    if footer.summary_start:
        if summary_start_pos is None or footer.summary_start != summary_start_pos:
            raise _damage(start, "bad-summary", f"the footer says the summary starts at byte {footer.summary_start}, "
                          f"it starts at {summary_start_pos}")
        if footer.summary_crc:
            here = f.tell()
            f.seek(footer.summary_start)
            crc = 0
            left = start + 9 + 16 - footer.summary_start  # through the footer's summary_offset_start field
            while left > 0:
                block = f.read(min(left, _BLOCK))
                if not block:
                    break
                crc = zlib.crc32(block, crc)
                left -= len(block)
            f.seek(here)
            if crc != footer.summary_crc:
                raise _damage(footer.summary_start, "crc", f"the summary fails its CRC check (stored "
                              f"{footer.summary_crc:#010x}, computed {crc:#010x})")


def _check_summary(rep: VerifyReport, chunk_at: dict[int, tuple[int, int]], metadata_at: dict[int, tuple[int, str]],
                   chunk_indexes: list[Any], metadata_indexes: list[Any], statistics: Any) -> None:
    for ci in chunk_indexes:
        got = chunk_at.get(ci.chunk_start_offset)
        if got is None or got[0] != ci.chunk_length or got[1] != ci.compressed_size:
            raise _damage(ci.chunk_start_offset, "bad-summary", f"the summary's chunk index names a chunk of "
                          f"{ci.chunk_length} bytes at byte {ci.chunk_start_offset}, which is not there")
    for mi in metadata_indexes:
        got = metadata_at.get(mi.offset)
        if got is None or got[0] != mi.length or got[1] != mi.name:
            raise _damage(mi.offset, "bad-summary", f"the summary's metadata index names a record {mi.name!r} at "
                          f"byte {mi.offset}, which is not there")
    if statistics is not None:
        if statistics.message_count != rep.messages:
            raise _damage(0, "bad-summary", f"the summary counts {statistics.message_count} messages, the data "
                          f"holds {rep.messages}")
        for ch, count in statistics.channel_message_counts.items():
            if rep.channel_messages.get(ch, 0) != count:
                raise _damage(0, "bad-summary", f"the summary counts {count} messages on channel {ch}, the data "
                              f"holds {rep.channel_messages.get(ch, 0)}")
    rep.summary_checked = bool(chunk_indexes or metadata_indexes or statistics is not None)
