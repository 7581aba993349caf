"""The MCAP writer of mavguard captures: fast, spec-conformant, crash-tolerant output.

The ``mcap`` package's Writer costs ~15 us per message, too slow for the
capture-overhead target, so :class:`McapWriter` is our own (chunking and compression,
message indexes, chunk and metadata indexes, statistics, summary offsets, footer and
summary CRC). The rare records (header, schema, channel, metadata, indexes, footer)
are serialized with the ``mcap`` package's own record classes. Its user is
:class:`bridge.recorder.Recorder`; times are integer nanoseconds (``log_ns``, ``pub_ns``).
"""

from __future__ import annotations

import array
import itertools
import struct
import sys
import zlib
from collections.abc import Iterable, Mapping, Sequence
from typing import IO, Any

from mcap.data_stream import RecordBuilder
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

from bridge.mcap_format import (
    COMPRESSIONS,
    MAGIC,
    MSG_FIXED,
    MSG_RECORD,
    RECORD_HEAD,
    CaptureError,
)

__all__ = ["McapWriter"]

_BIG_ENDIAN = sys.byteorder == "big"
if array.array("Q").itemsize != 8:  # pragma: no cover - every CPython platform we run on
    raise ImportError("bridge.mcap_writer needs 8-byte array('Q') items")

_FREE_ID_BASE = 4096
"""Channel and schema ids from here up are allocated for foreign topics / schemas."""
_CHUNK_FIXED = struct.Struct("<QQQI")


def _record_bytes(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    data: bytes = builder.end()
    return data


class McapWriter:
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
        if compression not in COMPRESSIONS:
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
        self._write(MAGIC + _record_bytes(Header(profile="", library=library)))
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
        parts += MSG_RECORD.pack(0x05, MSG_FIXED + len(data), channel_id, seq, log_ns, pub_ns)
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
            RECORD_HEAD.pack(0x06, body_len),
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
                    RECORD_HEAD.pack(0x07, 2 + 4 + len(entries)),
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
        self._write(bytes(summary) + footer + MAGIC)
