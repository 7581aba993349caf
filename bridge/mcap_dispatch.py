"""Replay's reader: the messages of selected channels handed to a handler per channel.

:func:`dispatch_selected` walks a capture once, asks ``select`` once per channel and
calls the selected channels' handlers (or one ``on_chunk`` call per indexed chunk,
numpy arrays); unselected messages are skipped by their header. :func:`read_selected`
is the same walk as a generator. Both are tolerant of a cut exactly like
:func:`bridge.mcap_reader.read_capture`, whose record loop they use.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Schema

from bridge.mcap_format import MSG_RECORD_PEEK, OP_CHANNEL, OP_MESSAGE, OP_SCHEMA, RECORD_HEAD
from bridge.mcap_reader import CaptureContents, chunk_data, index_plan, tolerant_records

__all__ = ["ChunkHandler", "Handler", "dispatch_selected", "read_selected"]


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
        head = RECORD_HEAD.unpack_from
        peek = MSG_RECORD_PEEK.unpack_from
        peek_limit = end - MSG_RECORD_PEEK.size  # a record from here on is no message
        channels = info.channels
        get = handlers.get
        n_messages = 0
        try:
            while off < end:
                if off <= peek_limit:  # opcode, length and, for a message, channel and time
                    opcode, length, channel_id, log_ns = peek(buf, off)
                else:
                    opcode, length = head(buf, off)
                    if opcode == OP_MESSAGE:
                        raise McapError("message record shorter than its header")
                body = off + 9
                off = body + length
                if off > end:
                    raise McapError("chunk record runs past the end of its chunk")
                if opcode == OP_MESSAGE:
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
                elif opcode == OP_CHANNEL:
                    ch = Channel.read(ReadDataStream(io.BytesIO(buf[body:off])))
                    channels[ch.id] = ch
                    ask(ch)
                elif opcode == OP_SCHEMA:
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
        return walk(chunk_data(record), info)

    def indexed_chunk(
        record: bytes, info: CaptureContents, _wanted: frozenset[str] | None,
        indexes: list[bytes] | None,
    ) -> Iterator[None]:
        if len(seen) != len(info.channels):
            top_channels()
        buf = chunk_data(record)
        plan = index_plan(buf, indexes) if indexes else None
        if plan is None:  # no or odd indexes, other records in the chunk: the record walk
            return walk(buf, info)
        per_channel, cids, logs, starts, stops, definitions = plan
        channels = info.channels
        try:  # the definitions, read without effect until the chunk is known good
            records = [
                (opcode, (Channel if opcode == OP_CHANNEL else Schema).read(
                    ReadDataStream(io.BytesIO(buf[body:end]))), off)
                for off, opcode, body, end in definitions
            ]
        except Exception:  # noqa: BLE001 - a bad record: the walk fails where it is
            return walk(buf, info)
        defined: dict[int, int] = {}  # channel id -> offset of its first definition here
        for opcode, rec, off in records:
            if opcode == OP_CHANNEL:
                defined.setdefault(rec.id, off)
        for cid, (_, first) in per_channel.items():
            if cid not in channels and not (cid in defined and defined[cid] < first):
                return walk(buf, info)  # a message before its channel: as the walk says
        for opcode, rec, _ in records:  # in file order, as the walk meets them
            if opcode == OP_CHANNEL:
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

