"""The tolerant sequential reader of mavguard captures.

:func:`read_capture` needs no summary and keeps going up to the cut of a truncated
file (crash, ``kill -9``, disk full); :func:`tolerant_records` is its record loop,
shared by the merge (:mod:`bridge.merge`) and the dispatching reader of replay
(:mod:`bridge.mcap_dispatch`), which also use :func:`chunk_data` (a chunk's records)
and :func:`index_plan` (a chunk's messages located through its message indexes).
:class:`GrowingFile` reads a file another process is still appending to. The record
layout is :mod:`bridge.mcap_format`'s. Times are integer nanoseconds.
"""

from __future__ import annotations

import io
import struct
import threading
import warnings
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Metadata, Schema

from bridge.mcap_format import (
    CHUNK_HEAD,
    MAGIC,
    MESSAGE_HEAD,
    MSG_RECORD,
    MSG_RECORD_PEEK,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    RECORD_HEAD,
    CaptureError,
    CaptureTruncatedWarning,
)

__all__ = [
    "CaptureContents",
    "CapturedMessage",
    "GrowingFile",
    "IndexedReader",
    "NotCopyable",
    "RecordReader",
    "chunk_data",
    "index_plan",
    "read_capture",
    "tolerant_records",
    "warn_truncated",
]

_RECORD_LIMIT = 1 << 30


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


def index_plan(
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
    if offs[0] < 0 or offs[-1] > end - MSG_RECORD_PEEK.size:
        return None
    u8 = np.frombuffer(buf, np.uint8)
    if not (u8[offs] == OP_MESSAGE).all():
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
    head = RECORD_HEAD.unpack_from
    for lo, hi in spans:
        lo, hi = int(lo), int(hi)
        while lo < hi:
            if hi - lo < RECORD_HEAD.size:
                return None
            opcode, length = head(buf, lo)
            stop = lo + RECORD_HEAD.size + length
            if opcode not in (OP_CHANNEL, OP_SCHEMA) or stop > hi:
                return None
            definitions.append((lo, opcode, lo + RECORD_HEAD.size, stop))
            lo = stop
    per_channel: dict[int, tuple[int, int]] = {}
    firsts = np.minimum.reduceat(pairs[:, 1], np.cumsum([0, *sizes[:-1]])).tolist()
    for cid, n, first in zip(channel_ids, sizes, firsts, strict=True):
        held = per_channel.get(cid)
        per_channel[cid] = (n, first) if held is None else (held[0] + n, min(held[1], first))
    logs = fields[:, 10:18].view("<u8").ravel()
    return per_channel, cids, logs, offs + MSG_RECORD.size, stops, definitions


_INDEX_HEAD = struct.Struct("<HI")
_FIELD_COLUMNS = (*range(1, 11), *range(15, 23))
"""Bytes of a message record :func:`index_plan` reads: length, channel id, log time."""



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
    such a record raises ``NotCopyable``). ``indexed(chunk_record_body, ..., indexes)``,
    when given, parses chunks instead, with the message index records after each chunk.
    """
    read_chunk = chunk_reader or _chunk_messages
    magic = stream.read(len(MAGIC))
    if magic != MAGIC:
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
            opcode, length = RECORD_HEAD.unpack(head)
            if length > _RECORD_LIMIT:
                raise McapError(f"record of {length} bytes (opcode {opcode:#x}): corrupt")
            body = _read_exact(stream, length)
            if pending is not None and indexed is not None:
                if opcode == OP_MESSAGE_INDEX:
                    indexes.append(body)
                    continue
                chunk, pending = pending, None
                yield from indexed(chunk, info, wanted, indexes)
                indexes = []
            if opcode == OP_FOOTER:
                info.complete = True
                return
            if data_end:
                continue  # summary section: the data section already told us everything
            if opcode == OP_CHUNK:
                if indexed is not None:
                    pending = body
                else:
                    yield from read_chunk(body, info, wanted)
            else:
                yield from _loose_record(opcode, head, body, info, wanted, chunk_reader, loose)
                if opcode == OP_DATA_END:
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
    if opcode == OP_MESSAGE:
        if loose is not None:
            yield from loose(head + body, info, wanted)
            return
        if chunk_reader is not None:
            raise NotCopyable("a message outside any chunk")
        channel_id, _seq, log_ns, pub_ns = MESSAGE_HEAD.unpack_from(body)
        msg = _captured(info, channel_id, log_ns, pub_ns, body[22:], wanted)
        if msg is not None:
            yield msg
    elif opcode == OP_CHANNEL:
        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
        info.channels[ch.id] = ch
    elif opcode == OP_SCHEMA:
        sc = Schema.read(ReadDataStream(io.BytesIO(body)))
        info.schemas[sc.id] = sc
    elif opcode == OP_METADATA:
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


def chunk_data(record: bytes) -> bytes:
    """The uncompressed records of a chunk record."""
    _start, _end, usize, _crc, clen = CHUNK_HEAD.unpack_from(record)
    pos = CHUNK_HEAD.size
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
    buf = chunk_data(record)
    end = len(buf)
    off = 0
    head = RECORD_HEAD.unpack_from
    mhead = MESSAGE_HEAD.unpack_from
    channels = info.channels
    while off < end:
        opcode, length = head(buf, off)
        body = off + 9
        off = body + length
        if off > end:
            raise McapError("chunk record runs past the end of its chunk")
        if opcode == OP_MESSAGE:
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
        elif opcode == OP_CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(buf[body:off])))
            channels[ch.id] = ch
        elif opcode == OP_SCHEMA:
            sc = Schema.read(ReadDataStream(io.BytesIO(buf[body:off])))
            info.schemas[sc.id] = sc


class NotCopyable(Exception):
    """An input cannot be merged by copying records (foreign ids or layout)."""



def warn_truncated(info: CaptureContents) -> None:
    """Issue the standard warning for an incomplete capture."""
    warnings.warn(
        f"capture {info.path} is incomplete ({info.error}); "
        f"using the {info.messages} messages before the cut",
        CaptureTruncatedWarning,
        stacklevel=2,
    )
