"""Byte-level MCAP I/O of mavguard captures: a fast writer and a tolerant reader.

The ``mcap`` package's Writer costs ~15 us per message, too slow for the
capture-overhead target, so this module has its own spec-conformant writer
(:class:`_McapWriter`: chunking and compression, message indexes, chunk and
metadata indexes, statistics, summary offsets, footer and summary CRC) and a
sequential reader (:func:`read_capture`) that needs no summary and keeps going
up to the cut of a truncated file (crash, ``kill -9``, disk full). The rare
records (header, schema, channel, metadata, indexes, footer) are serialized
and parsed with the ``mcap`` package's own record classes.

Topics, channel/schema ids, record builders and the merge live in
:mod:`bridge.recorder`, which re-exports the public names of this module.
Times are integer nanoseconds (``log_ns``, ``pub_ns``).
"""

from __future__ import annotations

import array
import io
import itertools
import struct
import sys
import threading
import warnings
import zlib
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from agents.errors import MavguardError

__all__ = [
    "CaptureContents",
    "CaptureError",
    "CaptureTruncatedWarning",
    "CapturedMessage",
    "read_capture",
    "dispatch_selected",
    "read_selected",
    "warn_truncated",
]

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x07, 0x0C, 0x0F
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_MSG_RECORD_PEEK = struct.Struct("<BQH4xQ")  # opcode, length, channel id, log time
_CHUNK_HEAD = struct.Struct("<QQQII")
_RECORD_LIMIT = 1 << 30

_BIG_ENDIAN = sys.byteorder == "big"
if array.array("Q").itemsize != 8:  # pragma: no cover - every CPython platform we run on
    raise ImportError("bridge.mcap_io needs 8-byte array('Q') items")

_FREE_ID_BASE = 4096
"""Channel and schema ids from here up are allocated for foreign topics / schemas."""


class CaptureError(MavguardError, OSError):
    """A capture file could not be written or is not an MCAP capture at all."""


# --------------------------------------------------------------------------- writer


_COMPRESSIONS = ("zstd", "lz4", "none")
_MSG_RECORD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MSG_FIXED = 22
_CHUNK_FIXED = struct.Struct("<QQQI")


def _record_bytes(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    data: bytes = builder.end()
    return data


class _McapWriter:
    """A small MCAP writer for the hot path of recording (spec-conformant output).

    The ``mcap`` package's Writer builds every message through a stream of small
    writes (~15 us per message); here a message is one ``struct.pack`` into the
    open chunk. Chunks (with their schemas and channels), message indexes,
    chunk/metadata indexes, statistics, summary offsets and the footer are
    written as the MCAP spec says; the rare records are serialized with the
    ``mcap`` package's own record classes. The output reads back with
    ``mcap.reader`` (seeking and non-seeking, CRCs validated) — see tests.
    """

    def __init__(
        self,
        stream: IO[bytes],
        *,
        compression: str,
        chunk_size: int,
        library: str,
        background: bool = False,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise CaptureError(f"compression must be zstd, lz4 or none, not {compression!r}")
        self._stream = stream
        self.write_error = ""
        """Why the file could not be written on (empty while it can): :meth:`_write`."""
        self.on_write_error: Any = None
        """Called once with :attr:`write_error` when a write first fails."""
        self._compression = "" if compression == "none" else compression
        self._compress: Any = None
        if compression == "zstd":
            import zstandard

            # level 1: ~30 % less CPU per chunk than the default 3 for ~2 % more bytes
            self._compress = zstandard.ZstdCompressor(level=1).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        self._chunk_size = chunk_size
        self._pos = 0
        self._pool: Any = None
        """``background``: one worker thread compressing the last finished chunk (the merge:
        the caller goes on reading its inputs meanwhile). Not for onboard logs: a chunk is
        then written only when the next one is finished (the crash guarantee needs it now)."""
        self._pending: Any = None
        if background:
            self.compress_in_background()
        self._write(_MAGIC + _record_bytes(Header(profile="", library=library)))
        self.parts = bytearray()
        """The open chunk's records, appended in place (cleared in place when the chunk is
        written): each record's bytes are copied once, and nothing is kept alive."""
        self.size = 0
        """Bytes in ``parts`` (the offset of the next record in the open chunk)."""
        self._groups: list[tuple[int, int, Sequence[int]]] = []
        """Copied groups of the open chunk not yet indexed: (log_ns, offset, entries)."""
        self._bulk: list[tuple[Any, Any, Any]] = []
        """Index entries of the open chunk's settled groups: numpy (channel ids, log times,
        offsets), one triple per :meth:`settle`."""
        self.slots: dict[int, list[Any]] = {}
        """Per channel id ``[channel_id, next_sequence, flat_index]``: the sequence counts
        every message of the channel so far; ``flat_index`` is ``[log_ns, offset, ...]`` of
        the open chunk's messages (the chunk's message index)."""
        self._schemas: list[Schema] = []
        self._schema_ids: set[int] = set()
        self._channels: list[Channel] = []
        self._message_count = 0
        self._start = 0
        self._end = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self.chunks = 0
        self._metadata_indexes: list[MetadataIndex] = []

    def compress_in_background(self) -> None:
        """From now on compress (and CRC) each finished chunk on a worker thread (created
        here, so it runs at the caller's priority) while the caller goes on."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-compress")

    def _write(self, data: bytes) -> None:
        """Hand ``data`` to the stream completely (an unbuffered file may write part).

        A write the system refuses (a full disk, ``RLIMIT_FSIZE``: EFBIG) never raises:
        the file ends where the last whole write ended (it reads back as a log cut
        there), :attr:`write_error` says why, ``on_write_error`` hears of it once, and
        what follows is dropped. An agent keeps flying without its log."""
        if self.write_error:
            return
        view = memoryview(data)
        try:
            while view:
                n = self._stream.write(view)
                if n is None:  # a non-blocking raw stream that could not take it: not a file
                    raise CaptureError("capture stream refused a write")
                view = view[n:]
        except OSError as exc:
            self.write_error = f"{exc.strerror or exc} after {self._pos} bytes"
            if self.on_write_error is not None:
                self.on_write_error(self.write_error)
            return
        self._pos += len(data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record in the data section (outside any chunk)."""
        self._finish_chunk()
        self._drain()
        record = _record_bytes(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._pos, length=len(record), name=name)
        )
        self._write(record)

    def register_schema(
        self, name: str, encoding: str, data: bytes, schema_id: int | None = None
    ) -> int:
        """Register a schema (id: given, or the next free one from 4096)."""
        sid = schema_id if schema_id is not None else self._free_id(self._schema_ids)
        if sid in self._schema_ids:
            raise CaptureError(f"schema id {sid} registered twice")
        schema = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._schema_ids.add(sid)
        self._append_record(_record_bytes(schema))
        return sid

    def register_channel(
        self,
        topic: str,
        encoding: str,
        schema_id: int,
        metadata: Mapping[str, str],
        channel_id: int | None = None,
    ) -> int:
        """Register a channel (id: given, or the next free one from 4096)."""
        cid = channel_id if channel_id is not None else self._free_id(self.slots)
        if cid in self.slots:
            raise CaptureError(f"channel id {cid} registered twice")
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding=encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(channel)
        self.slots[cid] = [cid, 0, []]
        self._append_record(_record_bytes(channel))
        return cid

    def _append_record(self, record: bytes) -> None:
        self.parts += record
        self.size += len(record)

    @staticmethod
    def _free_id(used: Iterable[int]) -> int:
        return max([_FREE_ID_BASE - 1, *used]) + 1

    def add_group(self, log_ns: int, blob: bytes, entries: Sequence[int]) -> None:
        """Append complete message records (same log time) copied from another file.

        ``entries`` is ``[channel_id, offset_in_blob, ...]`` for the message index; the
        records keep their own sequence numbers. The index entries are kept per group and
        sorted into the channels once per chunk (:meth:`settle`), not one by one.
        """
        base = self.size
        self._groups.append((log_ns, base, entries))
        self.parts += blob
        self.size = base + len(blob)
        if self.size >= self._chunk_size:
            self._finish_chunk()

    def settle(self) -> None:
        """Count the copied groups' messages into their channels and index them (numpy:
        one pass per chunk instead of a Python step per message)."""
        groups = self._groups
        if not groups:
            return
        import numpy as np

        n = len(groups)
        counts = np.fromiter((len(g[2]) >> 1 for g in groups), np.int64, n)
        pairs = np.fromiter(
            itertools.chain.from_iterable(g[2] for g in groups), np.uint64, 2 * int(counts.sum())
        ).reshape(-1, 2)
        logs = np.repeat(np.fromiter((g[0] for g in groups), np.uint64, n), counts)
        offsets = pairs[:, 1] + np.repeat(np.fromiter((g[1] for g in groups), np.uint64, n), counts)
        cids = pairs[:, 0]
        channels, sizes = np.unique(cids, return_counts=True)
        slots = self.slots
        for cid, size in zip(channels.tolist(), sizes.tolist(), strict=True):
            slots[cid][1] += size
        self._bulk.append((cids, logs, offsets))
        groups.clear()

    def _bulk_indexes(self) -> tuple[list[tuple[int, bytes]], int, int, int]:
        """The open chunk's message indexes when groups were copied into it: ``([(channel
        id, entries), ...] by channel id, first log time, last log time, messages)``, all
        channels in one sort (entries per channel in record order)."""
        import numpy as np

        cids = [b[0] for b in self._bulk]
        logs = [b[1] for b in self._bulk]
        offs = [b[2] for b in self._bulk]
        for slot in self.slots.values():  # messages added one by one into the same chunk
            if slot[2]:
                flat = np.asarray(slot[2], np.uint64).reshape(-1, 2)
                cids.append(np.full(len(flat), slot[0], np.uint64))
                logs.append(flat[:, 0])
                offs.append(flat[:, 1])
                slot[2].clear()
        self._bulk.clear()
        cid = np.concatenate(cids)
        log = np.concatenate(logs)
        off = np.concatenate(offs)
        order = np.lexsort((off, cid))
        pairs = np.empty((len(order), 2), "<u8")
        pairs[:, 0] = log[order]
        pairs[:, 1] = off[order]
        entries = pairs.tobytes()
        channels, firsts, sizes = np.unique(cid[order], return_index=True, return_counts=True)
        spans = zip(channels.tolist(), firsts.tolist(), sizes.tolist(), strict=True)
        indexes = [(c, entries[16 * f : 16 * (f + n)]) for c, f, n in spans]
        return indexes, int(log.min()), int(log.max()), len(order)

    def add_message(self, channel_id: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        """Append one message to the open chunk (sequence = per-channel count).

        :class:`bridge.recorder.Recorder` inlines this (``parts``, ``size``, ``slots``) on
        its hot path.
        """
        if self._groups:
            self.settle()
        slot = self.slots[channel_id]
        seq = slot[1]
        slot[1] = seq + 1
        at = self.size
        slot[2] += (log_ns, at)
        parts = self.parts
        parts += _MSG_RECORD.pack(0x05, _MSG_FIXED + len(data), channel_id, seq, log_ns, pub_ns)
        parts += data
        self.size = at + 31 + len(data)
        if self.size >= self._chunk_size:
            self._finish_chunk()

    def finish_chunk(self) -> None:
        """Close the open chunk now (no-op when it is empty)."""
        self._finish_chunk()

    def _finish_chunk(self) -> None:
        if not self.parts:
            return
        if self._groups:
            self.settle()
        raw = bytes(self.parts)
        self.parts.clear()
        self.size = 0
        if self._bulk:  # copied groups (the merge)
            indexes, start, end, n_messages = self._bulk_indexes()
        else:  # messages added one by one (an onboard log)
            slots = [slot for slot in self.slots.values() if slot[2]]
            start = min((min(slot[2][0::2]) for slot in slots), default=0)
            end = max((max(slot[2][0::2]) for slot in slots), default=0)
            indexes = []
            n_messages = 0
            for slot in slots:
                flat = slot[2]
                n_messages += len(flat) >> 1
                packed_index = array.array("Q", flat)  # uint64 (checked at import), LE
                if _BIG_ENDIAN:
                    packed_index.byteswap()
                indexes.append((slot[0], packed_index.tobytes()))
                flat.clear()
        self.chunks += 1
        if self._pool is None:
            self._emit(start, end, raw, indexes, n_messages, self._pack(raw))
            return
        # background: compress (and CRC) this chunk in the worker while the caller builds
        # the next one; the previous chunk is written first (the file stays in order)
        self._drain()
        self._pending = (start, end, raw, indexes, n_messages, self._pool.submit(self._pack, raw))

    def _pack(self, raw: bytes) -> tuple[bytes, int]:
        """(compressed bytes, CRC of ``raw``); both release the GIL on large buffers."""
        packed = self._compress(raw) if self._compress is not None else raw
        return packed, zlib.crc32(raw)

    def _drain(self) -> None:
        """Write the chunk the background worker is compressing, if any."""
        pending, self._pending = self._pending, None
        if pending is not None:
            start, end, raw, indexes, n_messages, future = pending
            self._emit(start, end, raw, indexes, n_messages, future.result())

    def _emit(
        self,
        start: int,
        end: int,
        raw: bytes,
        indexes: list[tuple[int, bytes]],
        n_messages: int,
        packed_crc: tuple[bytes, int],
    ) -> None:
        """Write one chunk record and its message indexes (one write) and index it."""
        packed, crc = packed_crc
        comp = self._compression.encode()
        head = _CHUNK_FIXED.pack(start, end, len(raw), crc)
        body_len = len(head) + 4 + len(comp) + 8 + len(packed)
        chunk_offset = self._pos
        parts = [
            _RECORD_HEAD.pack(0x06, body_len),
            head,
            struct.pack("<I", len(comp)),
            comp,
            struct.pack("<Q", len(packed)),
            packed,
        ]
        chunk_length = 9 + body_len
        index_start = at = chunk_offset + chunk_length
        offsets: dict[int, int] = {}
        for cid, entries in indexes:
            record = b"".join(
                (
                    _RECORD_HEAD.pack(0x07, 2 + 4 + len(entries)),
                    struct.pack("<HI", cid, len(entries)),
                    entries,
                )
            )
            offsets[cid] = at
            at += len(record)
            parts.append(record)
        self._write(b"".join(parts))  # chunk and its message indexes: one write
        if n_messages:
            if self._message_count == 0:
                self._start, self._end = start, end
            else:
                self._start = min(self._start, start)
                self._end = max(self._end, end)
            self._message_count += n_messages
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - index_start,
                compression=self._compression,
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )

    def close_pool(self) -> None:
        """Stop the background worker (after :meth:`finish`, or on an error)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def finish(self) -> None:
        """Last chunk, DataEnd, the summary section, the footer and the closing magic (none
        of them once a write failed: the file stays a log cut where that happened)."""
        self._finish_chunk()
        self._drain()
        if self.write_error:
            return
        self._write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        groups: list[tuple[int, list[Any]]] = [
            (Opcode.SCHEMA, list(self._schemas)),
            (Opcode.CHANNEL, list(self._channels)),
            (
                Opcode.STATISTICS,
                [
                    Statistics(
                        message_count=self._message_count,
                        schema_count=len(self._schemas),
                        channel_count=len(self._channels),
                        attachment_count=0,
                        metadata_count=len(self._metadata_indexes),
                        chunk_count=len(self._chunk_indexes),
                        message_start_time=self._start,
                        message_end_time=self._end,
                        channel_message_counts={c: slot[1] for c, slot in self.slots.items()},
                    )
                ],
            ),
            (Opcode.CHUNK_INDEX, list(self._chunk_indexes)),
            (Opcode.METADATA_INDEX, list(self._metadata_indexes)),
        ]
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            if not records:
                continue
            start = len(summary)
            for record in records:
                summary += _record_bytes(record)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=len(summary) - start,
                )
            )
        offset_start = summary_start + len(summary)
        for off in offsets:
            summary += _record_bytes(off)
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
        footer = _record_bytes(
            Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)
        )
        self._write(bytes(summary) + footer + _MAGIC)


# --------------------------------------------------------------------------- reader


@dataclass
class CaptureContents:
    """What :func:`read_capture` found so far (filled while iterating).

    ``complete`` is True only once the footer was reached; ``error`` names the
    reason the reading stopped early (truncation), else it is empty.
    """

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    complete: bool = False
    error: str = ""
    messages: int = 0
    counts: dict[int, int] = field(default_factory=dict)
    """Messages per channel id (filled by :func:`read_selected` only)."""


class CapturedMessage(NamedTuple):
    """One message of a capture: topic, channel, times in ns and the payload."""

    topic: str
    channel: Channel
    schema: Schema | None
    log_time_ns: int
    publish_time_ns: int
    data: bytes


def read_capture(
    path: str | Path,
    contents: CaptureContents | None = None,
    *,
    topics: Iterable[str] | None = None,
) -> Generator[CapturedMessage, None, None]:
    """Messages of a capture in file order, tolerant of a truncated file.

    Reads sequentially (no summary needed). Metadata, channels and schemas are
    stored into ``contents`` as they are met. On a cut (``EndOfFile``,
    ``struct.error``, a broken chunk) the iteration ends normally with
    ``contents.complete = False`` and ``contents.error`` set; the caller warns.

    Raises
    ------
    CaptureError
        When the file cannot be opened or is not an MCAP file at all.
    """
    info = contents if contents is not None else CaptureContents(Path(path))
    wanted = None if topics is None else frozenset(topics)
    yield from tolerant_records(path, info, wanted)


RecordReader = Callable[[bytes, CaptureContents, frozenset[str] | None], Iterator[Any]]
"""Parses one chunk's (or loose records') bytes into records; see :func:`_records`."""
IndexedReader = Callable[
    [bytes, CaptureContents, frozenset[str] | None, "list[bytes] | None"], Iterator[Any]
]
"""A chunk reader also given the bodies of the message index records that follow the chunk
(None when the file was cut before the next record); see :func:`_records`."""


def tolerant_records(
    path: str | Path,
    info: CaptureContents,
    wanted: frozenset[str] | None,
    chunk_reader: RecordReader | None = None,
    loose: RecordReader | None = None,
    indexed: IndexedReader | None = None,
    opener: Callable[[Path], IO[bytes]] | None = None,
) -> Iterator[Any]:
    """:func:`_records` of the file at ``path``, ending normally at a cut.

    A truncated or corrupt tail sets ``info.error`` (``info.complete`` is then False);
    a file that cannot be opened, or holds nothing readable, raises :class:`CaptureError`.
    Shared by :func:`read_capture`, :func:`read_selected` and the merge. ``opener``
    opens the file instead of a buffered ``open`` (:class:`GrowingFile`: one another
    process is still writing).
    """
    try:
        stream = (opener(Path(path)) if opener is not None  # noqa: SIM115
                  else open(path, "rb", buffering=1 << 20))
    except OSError as exc:
        raise CaptureError(f"cannot open capture {path}: {exc}") from exc
    with stream:
        try:
            yield from _records(stream, info, wanted, chunk_reader, loose, indexed)
        except (EndOfFile, struct.error) as exc:
            info.error = f"truncated after {info.messages} messages ({exc or type(exc).__name__})"
        except (McapError, ValueError, OSError) as exc:
            if info.messages == 0 and not info.channels and not info.metadata:
                raise CaptureError(f"{path} is not a readable MCAP capture: {exc}") from exc
            info.error = f"corrupt after {info.messages} messages ({type(exc).__name__}: {exc})"


class GrowingFile(io.RawIOBase):
    """A file another process is still appending to, read as if it were complete.

    A read that finds fewer bytes than asked for waits (``poll_s`` at a time) for the
    writer to append more, until ``ended`` is set (the writer is gone: exited, or
    killed); it then looks once more and returns what there is, so a file that was
    cut reads as cut. Appended bytes below the file's size are final (a writer that
    only appends, such as :class:`bridge.recorder.Recorder`), so nothing is read twice.
    """

    READ_SIZE = 1 << 18

    def __init__(self, path: str | Path, ended: threading.Event, poll_s: float = 0.02) -> None:
        super().__init__()
        self._raw = open(path, "rb", buffering=0)  # noqa: SIM115
        self._ended = ended
        self._poll_s = poll_s
        self._buf = bytearray()
        self._last_look = False

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        if size < 0:
            raise ValueError("GrowingFile reads a given number of bytes")
        buf = self._buf
        while len(buf) < size:
            more = self._raw.read(max(size - len(buf), self.READ_SIZE))
            if more:
                buf += more
            elif self._last_look:
                break
            elif self._ended.wait(self._poll_s):
                self._last_look = True  # the writer is gone: what is there now is all
        out = bytes(buf[:size])
        del buf[:size]
        return out

    def close(self) -> None:
        self._raw.close()
        super().close()


Handler = Callable[[int, bytes], None]
"""Called ``(log_ns, data)`` for each message of one channel (:func:`dispatch_selected`)."""


def read_selected(
    path: str | Path,
    contents: CaptureContents,
    select: Callable[[Channel], bool],
) -> Generator[tuple[int, int, bytes], None, None]:
    """``(channel_id, log_ns, data)`` of the messages on selected channels, in file order.

    ``select(channel)`` is asked once per channel (when its record is met) and only
    the messages of selected channels are sliced out and yielded; the others are
    skipped by their header. Every message (selected or not) counts in
    ``contents.messages`` and ``contents.counts`` (per channel id). Tolerant of a cut
    exactly like :func:`read_capture` (``contents.complete`` / ``error``).
    :func:`dispatch_selected` is the same walk with a handler per channel (no
    generator step per message).

    Raises
    ------
    CaptureError
        When the file cannot be opened or is not an MCAP file at all.
    """
    pending: list[tuple[int, int, bytes]] = []

    def handler(channel: Channel) -> Handler | None:
        if not select(channel):
            return None
        cid = channel.id
        append = pending.append
        return lambda log_ns, data: append((cid, log_ns, data))

    for _ in _dispatch(path, contents, handler):  # once per chunk or loose message
        yield from pending
        pending.clear()
    yield from pending


ChunkHandler = Callable[[bytes, Any, Any, Any, Any], None]
"""Called ``(chunk, channel ids, log times, data starts, data stops)`` with the selected
messages of one chunk located through its indexes (:func:`dispatch_selected`)."""


def dispatch_selected(
    path: str | Path,
    contents: CaptureContents,
    select: Callable[[Channel], Handler | None],
    on_chunk: ChunkHandler | None = None,
) -> None:
    """Call a handler for every message on a selected channel, in file order.

    The fast path of replay: ``select(channel)`` is asked once per channel (when its
    record is met) and returns the channel's handler, or None to skip its messages
    (by their header, nothing is sliced); ``handler(log_ns, data)`` is then called
    for each of its messages. Counting (``contents.messages``, ``contents.counts``)
    and tolerance of a cut are those of :func:`read_selected`.

    With ``on_chunk``, the selected messages of a chunk located through its message
    indexes (every complete chunk of a mavguard capture) go to one call of
    ``on_chunk(chunk, channel_ids, log_times, starts, stops)`` instead of the handlers:
    numpy arrays in file order, message ``i`` being ``chunk[starts[i]:stops[i]]``
    (channel ids, starts and stops int64, log times uint64), the channel definitions of
    that chunk already met; the handlers still take the messages of chunks walked
    record by record (a cut index, a foreign writer's chunk).

    Raises
    ------
    CaptureError
        When the file cannot be opened or is not an MCAP file at all.
    """
    try:
        for _ in _dispatch(path, contents, select, on_chunk):
            pass
    except _CallbackFailed as exc:  # the caller's own error, never the capture's
        raise exc.error from None


class _CallbackFailed(Exception):
    """An exception raised by a caller's callback (``select``, a handler, ``on_chunk``)
    while :func:`_dispatch` walks the file: carried past :func:`tolerant_records`, which
    would take a ``ValueError`` or ``OSError`` (a ConfigError, a TransportError) for a
    corrupt capture."""

    def __init__(self, error: BaseException) -> None:
        super().__init__(repr(error))
        self.error = error


def _dispatch(
    path: str | Path,
    contents: CaptureContents,
    select: Callable[[Channel], Handler | None],
    on_chunk: ChunkHandler | None = None,
) -> Iterator[None]:
    """The walk of :func:`dispatch_selected`; yields after each chunk (and loose record)."""
    handlers: dict[int, Handler] = {}
    seen: set[int] = set()  # channel ids select() was asked about
    counts = contents.counts

    def ask(ch: Channel) -> None:
        seen.add(ch.id)
        try:
            fn = select(ch)
        except Exception as exc:  # noqa: BLE001 - the caller's: carried past the reader
            raise _CallbackFailed(exc) from exc
        if fn is not None:
            handlers[ch.id] = fn

    def walk(buf: bytes, info: CaptureContents) -> Iterator[None]:
        end = len(buf)
        off = 0
        head = _RECORD_HEAD.unpack_from
        peek = _MSG_RECORD_PEEK.unpack_from
        peek_limit = end - _MSG_RECORD_PEEK.size  # a record from here on is no message
        channels = info.channels
        get = handlers.get
        n_messages = 0
        try:
            while off < end:
                if off <= peek_limit:  # opcode, length and, for a message, channel and time
                    opcode, length, channel_id, log_ns = peek(buf, off)
                else:
                    opcode, length = head(buf, off)
                    if opcode == _OP_MESSAGE:
                        raise McapError("message record shorter than its header")
                body = off + 9
                off = body + length
                if off > end:
                    raise McapError("chunk record runs past the end of its chunk")
                if opcode == _OP_MESSAGE:
                    n_messages += 1
                    try:
                        counts[channel_id] += 1
                    except KeyError:
                        if channel_id not in channels:
                            raise McapError(f"message on unknown channel {channel_id}") from None
                        counts[channel_id] = 1
                    fn = get(channel_id)
                    if fn is not None:
                        try:
                            fn(log_ns, buf[body + 22 : off])
                        except Exception as exc:  # noqa: BLE001 - the handler's own
                            raise _CallbackFailed(exc) from exc
                elif opcode == _OP_CHANNEL:
                    ch = Channel.read(ReadDataStream(io.BytesIO(buf[body:off])))
                    channels[ch.id] = ch
                    ask(ch)
                elif opcode == _OP_SCHEMA:
                    sc = Schema.read(ReadDataStream(io.BytesIO(buf[body:off])))
                    info.schemas[sc.id] = sc
        finally:
            info.messages += n_messages
        yield None

    def top_channels() -> None:  # channels defined outside chunks (foreign writers)
        for cid, ch in contents.channels.items():
            if cid not in seen:
                ask(ch)

    def loose(
        record: bytes, info: CaptureContents, _wanted: frozenset[str] | None
    ) -> Iterator[None]:
        top_channels()
        return walk(record, info)

    def chunk(
        record: bytes, info: CaptureContents, _wanted: frozenset[str] | None
    ) -> Iterator[None]:
        if len(seen) != len(info.channels):
            top_channels()
        return walk(_chunk_data(record), info)

    def indexed_chunk(
        record: bytes, info: CaptureContents, _wanted: frozenset[str] | None,
        indexes: list[bytes] | None,
    ) -> Iterator[None]:
        if len(seen) != len(info.channels):
            top_channels()
        buf = _chunk_data(record)
        plan = _index_plan(buf, indexes) if indexes else None
        if plan is None:  # no or odd indexes, other records in the chunk: the record walk
            return walk(buf, info)
        per_channel, cids, logs, starts, stops, definitions = plan
        channels = info.channels
        try:  # the definitions, read without effect until the chunk is known good
            records = [
                (opcode, (Channel if opcode == _OP_CHANNEL else Schema).read(
                    ReadDataStream(io.BytesIO(buf[body:end]))), off)
                for off, opcode, body, end in definitions
            ]
        except Exception:  # noqa: BLE001 - a bad record: the walk fails where it is
            return walk(buf, info)
        defined: dict[int, int] = {}  # channel id -> offset of its first definition here
        for opcode, rec, off in records:
            if opcode == _OP_CHANNEL:
                defined.setdefault(rec.id, off)
        for cid, (_, first) in per_channel.items():
            if cid not in channels and not (cid in defined and defined[cid] < first):
                return walk(buf, info)  # a message before its channel: as the walk says
        for opcode, rec, _ in records:  # in file order, as the walk meets them
            if opcode == _OP_CHANNEL:
                channels[rec.id] = rec
                ask(rec)
            else:
                info.schemas[rec.id] = rec
        for cid, (n, _) in per_channel.items():
            counts[cid] = counts.get(cid, 0) + n
        info.messages += len(cids)
        if not handlers:
            return iter((None,))
        import numpy as np

        wanted = np.isin(cids, np.fromiter(handlers, np.int64, len(handlers)))
        try:
            if on_chunk is not None:
                on_chunk(buf, cids[wanted], logs[wanted], starts[wanted], stops[wanted])
                return iter((None,))
            get = handlers.__getitem__
            for cid, log_ns, start, stop in zip(cids[wanted].tolist(), logs[wanted].tolist(),
                                                starts[wanted].tolist(),
                                                stops[wanted].tolist(), strict=True):
                get(cid)(log_ns, buf[start:stop])
        except Exception as exc:  # noqa: BLE001 - the caller's own: carried past the reader
            raise _CallbackFailed(exc) from exc
        return iter((None,))

    yield from tolerant_records(path, contents, None, chunk, loose, indexed_chunk)


def _index_plan(
    buf: bytes, indexes: list[bytes]
) -> tuple[dict[int, tuple[int, int]], Any, Any, Any, Any, list[tuple[int, int, int, int]]] | None:
    """The messages of an uncompressed chunk located with its message index records.

    ``({channel id: (count, offset of its first message)}, channel ids, log times,
    data starts, data stops, definitions)``, the four numpy arrays in file order (log
    times uint64, the others int64),
    ``definitions`` the ``(offset, opcode, body start, end)`` of the schema and channel
    records between the messages. None unless the message records are exactly where the
    indexes say and every other byte of the chunk is a schema or channel record (anything
    else: the caller walks the records). Log times are read from the records themselves,
    not from the indexes; channel ids are not checked against the known channels here.
    """
    import numpy as np

    bodies = []
    channel_ids = []
    sizes = []
    head_of = _INDEX_HEAD.unpack_from
    for rec in indexes:
        n = len(rec)
        if n < 6:
            return None
        cid, size = head_of(rec)
        if size % 16 or 6 + size != n:
            return None
        if size:
            bodies.append(rec[6:])
            channel_ids.append(cid)
            sizes.append(size >> 4)
    if not bodies:
        return None
    pairs = np.frombuffer(b"".join(bodies), "<u8").reshape(-1, 2)
    offs = pairs[:, 1].astype(np.int64)
    cids = np.repeat(np.array(channel_ids, np.int64), sizes)
    order = np.argsort(offs, kind="stable")
    offs, cids = offs[order], cids[order]
    end = len(buf)
    if offs[0] < 0 or offs[-1] > end - _MSG_RECORD_PEEK.size:
        return None
    u8 = np.frombuffer(buf, np.uint8)
    if not (u8[offs] == _OP_MESSAGE).all():
        return None
    # length (8 bytes from +1), channel id (2 from +9), log time (8 from +15) of each record
    fields = u8[offs[:, None] + np.array(_FIELD_COLUMNS, np.int64)]
    lens = fields[:, 0:8].view("<u8").ravel().astype(np.int64)
    stops = offs + 9 + lens
    if (lens < 22).any() or stops[-1] > end or (stops[:-1] > offs[1:]).any():
        return None
    if (fields[:, 8:10].view("<u2").ravel() != cids).any():
        return None
    definitions: list[tuple[int, int, int, int]] = []
    gaps = np.flatnonzero(stops[:-1] != offs[1:])
    spans = [(stops[g], offs[g + 1]) for g in gaps.tolist()]
    if offs[0] != 0:
        spans.insert(0, (0, int(offs[0])))
    if stops[-1] != end:
        spans.append((int(stops[-1]), end))
    head = _RECORD_HEAD.unpack_from
    for lo, hi in spans:
        lo, hi = int(lo), int(hi)
        while lo < hi:
            if hi - lo < _RECORD_HEAD.size:
                return None
            opcode, length = head(buf, lo)
            stop = lo + _RECORD_HEAD.size + length
            if opcode not in (_OP_CHANNEL, _OP_SCHEMA) or stop > hi:
                return None
            definitions.append((lo, opcode, lo + _RECORD_HEAD.size, stop))
            lo = stop
    per_channel: dict[int, tuple[int, int]] = {}
    firsts = np.minimum.reduceat(pairs[:, 1], np.cumsum([0, *sizes[:-1]])).tolist()
    for cid, n, first in zip(channel_ids, sizes, firsts, strict=True):
        held = per_channel.get(cid)
        per_channel[cid] = (n, first) if held is None else (held[0] + n, min(held[1], first))
    logs = fields[:, 10:18].view("<u8").ravel()
    return per_channel, cids, logs, offs + _MSG_RECORD.size, stops, definitions


_INDEX_HEAD = struct.Struct("<HI")
_FIELD_COLUMNS = (*range(1, 11), *range(15, 23))
"""Bytes of a message record :func:`_index_plan` reads: length, channel id, log time."""


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise EndOfFile(f"cut inside a record ({len(data)} of {n} bytes)")
    return data


def _records(
    stream: IO[bytes],
    info: CaptureContents,
    wanted: frozenset[str] | None,
    chunk_reader: RecordReader | None = None,
    loose: RecordReader | None = None,
    indexed: IndexedReader | None = None,
) -> Iterator[Any]:
    """Top-level record loop: chunks parsed fast, indexes skipped, footer checked.

    ``chunk_reader(chunk_record_body, ...)`` parses a chunk (default: messages as
    :class:`CapturedMessage`); ``loose(record_bytes, ...)`` takes a message record
    outside any chunk (default: parsed here; with a ``chunk_reader`` and no ``loose``
    such a record raises ``_NotCopyable``). ``indexed(chunk_record_body, ..., indexes)``,
    when given, parses chunks instead, with the message index records after each chunk.
    """
    read_chunk = chunk_reader or _chunk_messages
    magic = stream.read(len(_MAGIC))
    if magic != _MAGIC:
        raise McapError(f"not an MCAP file (magic {magic[:8]!r})")
    data_end = False
    pending: bytes | None = None  # ``indexed``: a chunk waiting for its message indexes
    indexes: list[bytes] = []
    try:
        while True:
            head = stream.read(9)
            if len(head) < 9:
                if not head and data_end:
                    break
                raise EndOfFile("cut inside a record head" if head else "cut between two records")
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > _RECORD_LIMIT:
                raise McapError(f"record of {length} bytes (opcode {opcode:#x}): corrupt")
            body = _read_exact(stream, length)
            if pending is not None and indexed is not None:
                if opcode == _OP_MESSAGE_INDEX:
                    indexes.append(body)
                    continue
                chunk, pending = pending, None
                yield from indexed(chunk, info, wanted, indexes)
                indexes = []
            if opcode == _OP_FOOTER:
                info.complete = True
                return
            if data_end:
                continue  # summary section: the data section already told us everything
            if opcode == _OP_CHUNK:
                if indexed is not None:
                    pending = body
                else:
                    yield from read_chunk(body, info, wanted)
            else:
                yield from _loose_record(opcode, head, body, info, wanted, chunk_reader, loose)
                if opcode == _OP_DATA_END:
                    data_end = True
    except (EndOfFile, struct.error):
        if pending is not None and indexed is not None:  # complete, its indexes cut off
            yield from indexed(pending, info, wanted, None)
        raise
    info.error = "no footer"


def _loose_record(
    opcode: int,
    head: bytes,
    body: bytes,
    info: CaptureContents,
    wanted: frozenset[str] | None,
    chunk_reader: RecordReader | None,
    loose: RecordReader | None,
) -> Iterator[Any]:
    """A record of the data section outside any chunk (see :func:`_records`)."""
    if opcode == _OP_MESSAGE:
        if loose is not None:
            yield from loose(head + body, info, wanted)
            return
        if chunk_reader is not None:
            raise _NotCopyable("a message outside any chunk")
        channel_id, _seq, log_ns, pub_ns = _MESSAGE_HEAD.unpack_from(body)
        msg = _captured(info, channel_id, log_ns, pub_ns, body[22:], wanted)
        if msg is not None:
            yield msg
    elif opcode == _OP_CHANNEL:
        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
        info.channels[ch.id] = ch
    elif opcode == _OP_SCHEMA:
        sc = Schema.read(ReadDataStream(io.BytesIO(body)))
        info.schemas[sc.id] = sc
    elif opcode == _OP_METADATA:
        md = Metadata.read(ReadDataStream(io.BytesIO(body)))
        info.metadata[md.name] = dict(md.metadata)


def _captured(
    info: CaptureContents,
    channel_id: int,
    log_ns: int,
    pub_ns: int,
    data: bytes,
    wanted: frozenset[str] | None,
) -> CapturedMessage | None:
    channel = info.channels.get(channel_id)
    if channel is None:
        raise McapError(f"message on unknown channel {channel_id}")
    if wanted is not None and channel.topic not in wanted:
        return None
    info.messages += 1
    return CapturedMessage(
        channel.topic, channel, info.schemas.get(channel.schema_id), log_ns, pub_ns, data
    )


_THREAD = threading.local()
"""Per-thread reusable state of the reader (a zstd decompression context)."""


def _chunk_data(record: bytes) -> bytes:
    """The uncompressed records of a chunk record."""
    _start, _end, usize, _crc, clen = _CHUNK_HEAD.unpack_from(record)
    pos = _CHUNK_HEAD.size
    compression = record[pos : pos + clen].decode()
    pos += clen
    (dlen,) = struct.unpack_from("<Q", record, pos)
    data = record[pos + 8 : pos + 8 + dlen]
    if compression == "zstd":
        zstd = getattr(_THREAD, "zstd", None)
        if zstd is None:  # one decompression context per thread (~20 us to make)
            import zstandard

            zstd = _THREAD.zstd = zstandard.ZstdDecompressor()
        buf = zstd.decompress(data, max_output_size=usize)
    elif compression == "lz4":
        import lz4.frame

        buf = lz4.frame.decompress(data)
    elif compression == "":
        buf = data
    else:
        raise McapError(f"unsupported chunk compression {compression!r}")
    return buf


def _chunk_messages(
    record: bytes, info: CaptureContents, wanted: frozenset[str] | None
) -> Iterator[CapturedMessage]:
    """Messages of one chunk record, parsed with ``struct`` (the mcap reader's
    per-field stream reads would dominate replay time)."""
    buf = _chunk_data(record)
    end = len(buf)
    off = 0
    head = _RECORD_HEAD.unpack_from
    mhead = _MESSAGE_HEAD.unpack_from
    channels = info.channels
    while off < end:
        opcode, length = head(buf, off)
        body = off + 9
        off = body + length
        if off > end:
            raise McapError("chunk record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
            channel_id, _seq, log_ns, pub_ns = mhead(buf, body)
            channel = channels.get(channel_id)
            if channel is None:
                raise McapError(f"message on unknown channel {channel_id}")
            if wanted is not None and channel.topic not in wanted:
                continue
            info.messages += 1
            yield CapturedMessage(
                channel.topic,
                channel,
                info.schemas.get(channel.schema_id),
                log_ns,
                pub_ns,
                buf[body + 22 : off],
            )
        elif opcode == _OP_CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(buf[body:off])))
            channels[ch.id] = ch
        elif opcode == _OP_SCHEMA:
            sc = Schema.read(ReadDataStream(io.BytesIO(buf[body:off])))
            info.schemas[sc.id] = sc


class _NotCopyable(Exception):
    """An input cannot be merged by copying records (foreign ids or layout)."""


class CaptureTruncatedWarning(UserWarning):
    """The capture has no summary/footer: it was cut short (crash, kill -9, disk full)."""


def warn_truncated(info: CaptureContents) -> None:
    """Issue the standard warning for an incomplete capture."""
    warnings.warn(
        f"capture {info.path} is incomplete ({info.error}); "
        f"using the {info.messages} messages before the cut",
        CaptureTruncatedWarning,
        stacklevel=2,
    )
