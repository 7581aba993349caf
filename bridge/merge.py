"""The merge of the agents' onboard logs into ONE swarm capture ordered by log time.

:func:`merge` (the end of a run) and :class:`CopyMerge` (its steps, for the live merge
of :mod:`bridge.live_merge`) copy the message records of logs written by
:class:`bridge.recorder.Recorder` per tick group, without decoding them (the fixed
channel and schema ids of :mod:`bridge.recorder` make renumbering unneeded; with the
Foxglove scene, :class:`CopyMerge` hands the groups to a
:class:`bridge.scene_capture.SceneWriter`, which decodes the few topics the scene
reads); an input written by another writer is merged message by message. :func:`onboard_logs`,
:func:`present_inputs` and :func:`warn_inputs` find and vet the inputs.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import itertools
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Schema

from bridge.mcap_format import (
    MAGIC,
    MSG_RECORD,
    MSG_RECORD_PEEK,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    RECORD_HEAD,
    CaptureTruncatedWarning,
)
from bridge.mcap_reader import (
    CaptureContents,
    CapturedMessage,
    NotCopyable,
    chunk_data,
    index_plan,
    read_capture,
    tolerant_records,
    warn_truncated,
)
from bridge.recorder import Recorder, known_channel_id, known_schema_id

if TYPE_CHECKING:
    from bridge.scene_capture import SceneWriter

__all__ = ["CopyMerge", "MergeResult", "merge", "onboard_logs", "present_inputs", "warn_inputs"]


_RawGroup = tuple[int, list[Any], bytes, list[int]]
"""(log_ns, channel/schema records to define first, message records, [cid, offset, ...])."""



def _take_definition(opcode: int, body: bytes, info: CaptureContents, defs: list[Any]) -> None:
    """A channel or schema record of a chunk being copied: into ``info`` and ``defs``
    (its id must be the one the recorder gives that topic or schema); other records
    are ignored."""
    if opcode == OP_CHANNEL:
        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
        if known_channel_id(ch.topic) != ch.id:
            raise NotCopyable(f"channel {ch.topic} has id {ch.id}")
        info.channels[ch.id] = ch
        defs.append(ch)
    elif opcode == OP_SCHEMA:
        sc = Schema.read(ReadDataStream(io.BytesIO(body)))
        if known_schema_id(sc) != sc.id:
            raise NotCopyable(f"schema {sc.name} has id {sc.id}")
        info.schemas[sc.id] = sc
        defs.append(sc)


def _chunk_groups(
    record: bytes,
    info: CaptureContents,
    wanted: frozenset[str] | None,
    data: bytes | None = None,
) -> Iterator[_RawGroup]:
    """Runs of message records with one log time, as raw bytes, from one chunk (``data``:
    the chunk's records when already decompressed)."""
    buf = chunk_data(record) if data is None else data
    end = len(buf)
    head = RECORD_HEAD.unpack_from
    peek = MSG_RECORD_PEEK.unpack_from
    channels = info.channels
    defs: list[Any] = []
    start = off = 0
    current = -1
    entries: list[int] = []
    while off < end:
        rec_start = off
        if end - off >= MSG_RECORD_PEEK.size:  # opcode, length and (messages) channel, log time
            opcode, length, channel_id, log_ns = peek(buf, off)
        else:
            opcode, length = head(buf, off)
        body = off + 9
        off = body + length
        if off > end:
            raise McapError("chunk record runs past the end of its chunk")
        if opcode == OP_MESSAGE:
            if channel_id not in channels:
                raise McapError(f"message on unknown channel {channel_id}")
            if log_ns != current and entries:
                info.messages += len(entries) >> 1
                yield (current, defs, buf[start:rec_start], entries)
                defs, entries = [], []
            if not entries:
                start, current = rec_start, log_ns
            entries += (channel_id, rec_start - start)
            continue
        if entries:  # a definition ends the run of messages
            info.messages += len(entries) >> 1
            yield (current, defs, buf[start:rec_start], entries)
            defs, entries = [], []
        _take_definition(opcode, buf[body:off], info, defs)
    if entries or defs:
        info.messages += len(entries) >> 1
        yield (current, defs, buf[start:end] if entries else b"", entries)


def _indexed_groups(
    record: bytes, info: CaptureContents, wanted: frozenset[str] | None, indexes: list[bytes] | None
) -> Iterator[_RawGroup]:
    """:func:`_chunk_groups` from the chunk's message indexes (numpy, no Python step per
    message); the record walk when the indexes are missing or do not fit the chunk."""
    buf = chunk_data(record)
    groups = _groups_from_indexes(buf, info, indexes) if indexes else None
    if groups is None:
        yield from _chunk_groups(record, info, wanted, buf)
        return
    for group in groups:
        info.messages += len(group[3]) >> 1
        yield group


def _groups_from_indexes(
    buf: bytes, info: CaptureContents, indexes: list[bytes]
) -> list[_RawGroup] | None:
    """The groups of :func:`_chunk_groups`, the records located by
    :func:`bridge.mcap_reader.index_plan`; None when the indexes do not describe every
    message record of ``buf`` exactly."""
    import numpy as np

    plan = index_plan(buf, indexes)
    if plan is None:
        return None
    _per_channel, cids, logs, data_starts, ends, definitions = plan
    offs = data_starts - MSG_RECORD.size
    gap = np.empty(len(offs), bool)  # definition records before this message
    gap[0] = offs[0] != 0
    gap[1:] = ends[:-1] != offs[1:]
    first = gap.copy()
    first[1:] |= logs[1:] != logs[:-1]
    first[0] = True
    starts = np.flatnonzero(first)
    stops = np.append(starts[1:], len(offs))
    group_of = np.cumsum(first) - 1
    flat = np.empty(2 * len(offs), np.int64)
    flat[0::2] = cids
    flat[1::2] = offs - offs[starts][group_of]
    entries = flat.tolist()
    offs_l, ends_l, logs_l = offs.tolist(), ends.tolist(), logs.tolist()
    pending = iter(definitions)  # (offset, opcode, body start, end), in file order
    after = next(pending, None)
    out: list[_RawGroup] = []
    for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
        defs: list[Any] = []
        while after is not None and after[0] < offs_l[a]:
            _take_definition(after[1], buf[after[2] : after[3]], info, defs)
            after = next(pending, None)
        out.append((logs_l[a], defs, buf[offs_l[a] : ends_l[b - 1]], entries[2 * a : 2 * b]))
    tail: list[Any] = []
    while after is not None:
        _take_definition(after[1], buf[after[2] : after[3]], info, tail)
        after = next(pending, None)
    if tail:
        out.append((logs_l[-1], tail, b"", []))
    if not np.isin(cids, list(info.channels)).all():
        raise McapError("message on unknown channel")
    return out


def _raw_groups(
    idx: int, path: Path, info: CaptureContents,
    opener: Callable[[Path], IO[bytes]] | None = None,
) -> Iterator[tuple[int, int, int, list[Any], bytes, list[int]]]:
    """Numbered raw groups of one input for the heap merge (tolerant of a cut)."""
    for n, (log_ns, defs, blob, entries) in enumerate(
        tolerant_records(path, info, None, _chunk_groups, indexed=_indexed_groups, opener=opener)
    ):
        yield (log_ns, idx, n, defs, blob, entries)


class CopyMerge:
    """The merge of inputs written by :class:`Recorder`, copying message records per tick
    group, as steps: :meth:`copy` (all of it, or until asked to stop), then :meth:`finish`.

    Opening reads each input up to its first group (the metadata records come first).
    ``opener`` opens the inputs (:class:`bridge.mcap_reader.GrowingFile`: still being
    written); ``background``: compress the output's chunks on a worker thread.
    ``scene``: a :class:`bridge.scene_capture.SceneWriter` that writes the Foxglove scene
    channels into the output as the groups are copied (the output is then what
    :func:`bridge.scene_capture.add_scene_channels` makes of the merge alone); the
    result still counts the merged messages and channels only.
    """

    def __init__(self, paths: Sequence[Path], out: Path, metadata: Mapping[str, Mapping[str, str]],
                 compression: str, chunk_size: int, *,
                 opener: Callable[[Path], IO[bytes]] | None = None,
                 background: bool = True, scene: SceneWriter | None = None) -> None:
        self.out = out
        self.infos: list[CaptureContents] = []
        streams = []
        for idx, p in enumerate(paths):
            info = CaptureContents(p)
            it = _raw_groups(idx, p, info, opener)
            head = next(it, None)  # reads the metadata records at the start of the file
            self.infos.append(info)
            if head is not None:
                streams.append(itertools.chain((head,), it))
        self._groups = heapq.merge(*streams)
        self.rec = _merged_recorder(out, _merged_metadata(metadata, self.infos), compression,
                                    chunk_size, background)
        self.scene = scene
        self.count = self.out_of_order = 0
        self.start_ns = self.last = -1

    def copy(self, stop: Callable[[], bool] | None = None) -> bool:
        """Copy groups in log-time order until the inputs are used up (True) or ``stop()``
        says so between two groups (False)."""
        rec, scene = self.rec, self.scene
        for log_ns, _idx, _n, defs, blob, entries in self._groups:
            for d in defs:
                rec.define(d)
                if scene is not None:
                    scene.define(d)
            if entries:
                if log_ns < self.last:
                    self.out_of_order += len(entries) >> 1
                elif self.start_ns < 0:
                    self.start_ns = log_ns
                self.last = max(self.last, log_ns)
                if scene is None:
                    rec.add_group(log_ns, blob, entries)
                else:
                    scene.add_group(rec, log_ns, blob, entries)
                self.count += len(entries) >> 1
            if stop is not None and stop():
                return False
        return True

    def finish(self) -> MergeResult:
        """Close the output (summary and index) and say what was merged (call once
        :meth:`copy` has used the inputs up)."""
        scene_channels = 0
        if self.scene is not None:
            self.scene.close(self.rec)
            scene_channels = self.scene.channels
        self.rec.close()
        truncated = tuple(info.path for info in self.infos if not info.complete)
        return MergeResult(self.out, len(self.infos), self.count,
                           self.rec.channel_count - scene_channels,
                           max(self.start_ns, 0), max(self.last, 0), truncated,
                           self.out_of_order)

    def abandon(self) -> None:
        """Close the output after a failure (what was copied stays readable)."""
        with contextlib.suppress(Exception):
            self.rec.close()


def _merged_recorder(out: str | Path, metadata: Mapping[str, Mapping[str, str]],
                     compression: str, chunk_size: int, background: bool = True) -> Recorder:
    """The merged capture's writer (by default compressing on a worker thread while the
    inputs are read)."""
    return Recorder(out, metadata=metadata, compression=compression, chunk_size=chunk_size,
                    background_compression=background)


def _merged_metadata(
    metadata: Mapping[str, Mapping[str, str]] | None, infos: Sequence[CaptureContents]
) -> dict[str, dict[str, str]]:
    out_meta: dict[str, dict[str, str]] = {k: dict(v) for k, v in (metadata or {}).items()}
    for info in infos:
        for name, data in info.metadata.items():
            if name != "agent" and name not in out_meta:
                out_meta[name] = dict(data)
    return out_meta


@dataclass(frozen=True)
class MergeResult:
    """Outcome of :func:`merge`: message counts, log-time range (ns), truncated inputs."""

    out: Path
    inputs: int
    messages: int
    channels: int
    start_ns: int
    end_ns: int
    truncated: tuple[Path, ...]
    out_of_order: int


def merge(
    inputs: Sequence[str | Path],
    out: str | Path,
    *,
    metadata: Mapping[str, Mapping[str, str]] | None = None,
    compression: str = "zstd",
    chunk_size: int = 1 << 20,
) -> MergeResult:
    """Merge per-agent onboard logs into ONE capture ordered by log time.

    Inputs are streamed (each is expected in non-decreasing log time, as a
    :class:`Recorder` writes it); ties keep input order. A truncated input is
    used up to its cut with a :class:`CaptureTruncatedWarning`. A missing input
    is warned about and skipped.

    Parameters
    ----------
    metadata : records for the output; records of the inputs with other names
        (except the per-agent ``agent`` record) are carried over from the first
        input that has them.
    """
    paths, missing = present_inputs(inputs)
    copier = None
    try:
        copier = CopyMerge(paths, Path(out), metadata or {}, compression, chunk_size)
        copier.copy()
        result = copier.finish()
    except NotCopyable:
        if copier is not None:
            copier.abandon()  # a file not written by Recorder: merge message by message
    except BaseException:
        if copier is not None:
            copier.abandon()
        raise
    else:
        warn_inputs(missing, copier.infos)
        return result
    infos = []
    groups: list[Iterator[_Group]] = []
    for idx, p in enumerate(paths):
        info = CaptureContents(p)
        it = _tick_groups(idx, read_capture(p, info))
        head = next(it, None)  # reads the metadata records at the start of the file
        infos.append(info)
        if head is not None:
            groups.append(itertools.chain((head,), it))

    out_meta = _merged_metadata(metadata, infos)
    count = 0
    out_of_order = 0
    start_ns = 0
    last = -1
    with _merged_recorder(out, out_meta, compression, chunk_size) as rec:
        add = rec.add_raw
        # groups compare as (log_ns, input index, group number): never on the messages
        for log_ns, _idx, _n, msgs in heapq.merge(*groups):
            if log_ns < last:
                out_of_order += len(msgs)
            elif count == 0:
                start_ns = log_ns
            last = max(last, log_ns)
            for msg in msgs:
                ch = msg.channel
                add(
                    msg.topic,
                    ch.message_encoding,
                    msg.schema,
                    ch.metadata,
                    msg.data,
                    log_ns,
                    msg.publish_time_ns,
                )
            count += len(msgs)
        end_ns = max(last, 0)
        channels = rec.channel_count
    truncated = tuple(info.path for info in infos if not info.complete)
    warn_inputs(missing, infos)
    return MergeResult(
        Path(out), len(infos), count, channels, start_ns, end_ns, truncated, out_of_order
    )


def onboard_logs(run_dir: str | Path) -> list[Path]:
    """The onboard logs ``uav-N.mcap`` of a run directory, by agent number (any other
    ``uav-*.mcap`` last, by name)."""

    def number(path: Path) -> tuple[int, str]:
        tail = path.stem.split("-", 1)[1]
        return (int(tail), "") if tail.isdigit() else (1 << 30, tail)

    return sorted(Path(run_dir).glob("uav-*.mcap"), key=number)


def _starts_as_mcap(path: Path) -> bool:
    """``path`` exists and begins with the MCAP magic (an agent killed before its log's
    header was written leaves an empty file)."""
    try:
        with path.open("rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def present_inputs(inputs: Iterable[str | Path]) -> tuple[list[Path], list[Path]]:
    """The onboard logs of ``inputs`` that can be merged, and those that cannot (missing,
    empty, or not MCAP at all), in order."""
    paths = [Path(x) for x in inputs]
    found = {p: _starts_as_mcap(p) for p in paths}
    return [p for p in paths if found[p]], [p for p in paths if not found[p]]


def warn_inputs(missing: Iterable[Path], infos: Iterable[CaptureContents]) -> None:
    """The merge's warnings (:class:`CaptureTruncatedWarning`): each onboard log missing
    or skipped, each one read up to a cut."""
    for p in missing:
        why = "missing" if not p.exists() else "empty or not an MCAP file: skipped"
        warnings.warn(f"merge: onboard log {p} is {why}", CaptureTruncatedWarning,
                      stacklevel=3)
    for info in infos:
        if not info.complete:
            warn_truncated(info)


_Group = tuple[int, int, int, list[CapturedMessage]]


def _tick_groups(idx: int, messages: Iterator[CapturedMessage]) -> Iterator[_Group]:
    """Runs of consecutive messages with the same log time, as ``(log_ns, idx, n, msgs)``."""
    n = 0
    group: list[CapturedMessage] = []
    current = -1
    for msg in messages:
        if msg.log_time_ns != current:
            if group:
                yield (current, idx, n, group)
                n += 1
            group = []
            current = msg.log_time_ns
        group.append(msg)
    if group:
        yield (current, idx, n, group)
