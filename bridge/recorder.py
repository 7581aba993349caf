"""MCAP onboard logs and the merge into one swarm capture: topics, channels, records.

Each agent process records what it sent and what was delivered to it (its
*onboard log*) with a :class:`Recorder`; at the end of a run the launcher
calls :func:`merge` to produce one time-ordered ``capture.mcap`` for the
swarm. This module owns the topic layer (names, fixed channel and schema ids),
the JSON record builders, the capture metadata, :class:`Recorder` and
:func:`merge`. The byte-level MCAP writer and the tolerant reader
:func:`read_capture` (keeps going up to the cut of a truncated file: crash,
``kill -9``, disk full) live in :mod:`bridge.mcap_io`, the JSON Schemas in
:mod:`bridge.schemas`; their public names are re-exported here.

Topics (SPEC §4)::

    /uav/{id}/tx        raw MAVLink 2 frames as sent by agent id      (mavlink2)
    /uav/{id}/rx        raw frames as delivered to agent id           (mavlink2)
    /uav/{id}/state     what agent id believes of itself              (json)
    /uav/{id}/truth     emulator ground truth                         (json)
    /uav/{id}/residual  residual statistic per suspect + threshold    (json)
    /uav/{id}/decision  decisions, alarms, accusations, ready         (json)
    /uav/{id}/report    monitor reports received from neighbours      (json)
    /uav/{id}/summary   frame counters and results at agent exit      (json)
    /swarm/graph        graph changes (one message per observer)      (json)
    /attack/truth       which attack is active on whom                (json)

Times: ``log_time_ns`` is the scenario time of the tick (``k * period_ns``;
deterministic in lockstep), ``publish_time_ns`` the wall clock. The recorder
never reads a clock: when ``publish_time_ns`` is omitted it equals the log time.

Call order of a :class:`Recorder`: construct (opens the file, writes the
header and the metadata records) → :meth:`Recorder.frame` / :meth:`Recorder.frames`
/ :meth:`Recorder.json` / :meth:`Recorder.state` / :meth:`Recorder.residuals` … →
:meth:`Recorder.close` (writes summary and index; idempotent). Channels are
registered lazily on first use. ``state`` and ``residuals`` write the same bytes
as ``json(topic, state_json(...))`` / ``json(topic, residual_json(...))`` from
preformatted templates (the per-tick bodies are most of the recording cost).
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import io
import itertools
import json as _json
import math
import struct
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Schema

from bridge.mcap_io import (
    _COMPRESSIONS,
    _MAGIC,
    _MSG_RECORD,
    _OP_CHANNEL,
    _OP_MESSAGE,
    _OP_SCHEMA,
    _RECORD_HEAD,
    CaptureContents,
    CapturedMessage,
    CaptureError,
    CaptureTruncatedWarning,
    _chunk_data,
    _index_plan,
    _McapWriter,
    _NotCopyable,
    read_capture,
    tolerant_records,
    warn_truncated,
)
from bridge.schemas import SCHEMAS

_fast_dumps: Callable[[Any], bytes] | None
try:  # optional: a C encoder with a shortest round-trip float format (Ryu-like)
    from orjson import dumps as _fast_dumps
except ImportError:  # pragma: no cover - the template path below is used instead
    _fast_dumps = None

__all__ = [
    # topics and ids
    "ATTACK_TOPIC",
    "GRAPH_TOPIC",
    "JSON_FAMILIES",
    "RAW_FAMILIES",
    "schema_id_of",
    "topic_agent",
    "topic_channel_id",
    "topic_family",
    "uav_topic",
    # channels and schemas
    "MAVLINK_ENCODING",
    "RAW_CHANNEL_METADATA",
    "SCHEMAS",
    # record builders
    "attack_json",
    "event_json",
    "graph_json",
    "residual_bytes",
    "residual_json",
    "state_bytes",
    "state_from_json",
    "state_json",
    # metadata
    "capture_metadata",
    "software_versions",
    # recorder
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_CHUNK_SPAN_NS",
    "ONBOARD_COMPRESSION",
    "Recorder",
    # merge
    "MergeResult",
    "merge",
    "onboard_logs",
    # reader and errors (bridge.mcap_io)
    "CaptureContents",
    "CaptureError",
    "CaptureTruncatedWarning",
    "CapturedMessage",
    "read_capture",
    "warn_truncated",
]

MAVLINK_ENCODING = "mavlink2"
"""Custom message encoding of the raw-frame channels: one MAVLink 2 frame per message."""
RAW_CHANNEL_METADATA: Mapping[str, str] = {"dialect": "mavguard", "protocol": "2.0"}
DEFAULT_CHUNK_SIZE = 64 * 1024
"""Small chunks: a crash loses at most one chunk of (uncompressed) messages."""
ONBOARD_COMPRESSION = "none"
"""Chunk compression of the onboard logs (the :class:`Recorder` default). Uncompressed:
zstd level 1 was ~13 % of an agent's recording CPU (lz4 ~7 %) for a log that lives only
until :func:`merge` decompresses it again; the merged ``capture.mcap`` is zstd."""
DEFAULT_CHUNK_SPAN_NS = 500_000_000
"""A chunk is also closed at the first tick 0.5 s (log time) after it was opened, so a
crash (kill -9, power loss) loses at most about half a second of scenario time."""

RAW_FAMILIES = frozenset({"tx", "rx"})
JSON_FAMILIES = ("state", "truth", "residual", "decision", "report", "summary", "graph", "attack")

_STATE_FIELDS = ("x", "vx", "y", "vy", "z", "vz")
_RECORD_PEEK = struct.Struct("<BQH4xQ")
"""Record head plus, for a message record, its channel id and log time (one unpack)."""


# --------------------------------------------------------------------------- topics


def uav_topic(agent_id: int, family: str) -> str:
    """Topic ``/uav/{agent_id}/{family}`` (family: tx, rx, state, truth, residual, ...)."""
    return f"/uav/{int(agent_id)}/{family}"


GRAPH_TOPIC = "/swarm/graph"
ATTACK_TOPIC = "/attack/truth"


def topic_family(topic: str) -> str:
    """Family of a topic: ``"tx"``, ``"state"``, ..., ``"graph"``, ``"attack"``.

    Raises
    ------
    CaptureError
        For a topic outside SPEC §4.
    """
    if topic == GRAPH_TOPIC:
        return "graph"
    if topic == ATTACK_TOPIC:
        return "attack"
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "uav" and parts[2].isdigit():
        family = parts[3]
        if family in RAW_FAMILIES or family in SCHEMAS:
            return family
    raise CaptureError(f"unknown capture topic {topic!r}")


def topic_agent(topic: str) -> int | None:
    """Agent id of a ``/uav/{id}/...`` topic, ``None`` for swarm-wide topics."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[1] == "uav" and parts[2].isdigit():
        return int(parts[2])
    return None


_UAV_FAMILIES = ("tx", "rx", "state", "truth", "residual", "decision", "report", "summary")
_SWARM_IDS = {GRAPH_TOPIC: 1, ATTACK_TOPIC: 2}


def topic_channel_id(topic: str) -> int:
    """The MCAP channel id of a capture topic, the same in every file of a run.

    ``/uav/{id}/{family}`` -> ``16 * id + k`` (k = family index), ``/swarm/graph`` -> 1,
    ``/attack/truth`` -> 2. Fixed ids let :func:`merge` copy records without renumbering.
    """
    fixed = _SWARM_IDS.get(topic)
    if fixed is not None:
        return fixed
    family = topic_family(topic)
    agent = topic_agent(topic)
    if agent is None or not 0 < agent < 255:
        raise CaptureError(f"agent id of {topic!r} must be 1..254")
    return 16 * agent + _UAV_FAMILIES.index(family)


def _take_definition(opcode: int, body: bytes, info: CaptureContents, defs: list[Any]) -> None:
    """A channel or schema record of a chunk being copied: into ``info`` and ``defs``
    (its id must be the one the recorder gives that topic or schema); other records
    are ignored."""
    if opcode == _OP_CHANNEL:
        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
        if _known_channel_id(ch.topic) != ch.id:
            raise _NotCopyable(f"channel {ch.topic} has id {ch.id}")
        info.channels[ch.id] = ch
        defs.append(ch)
    elif opcode == _OP_SCHEMA:
        sc = Schema.read(ReadDataStream(io.BytesIO(body)))
        if _known_schema_id(sc) != sc.id:
            raise _NotCopyable(f"schema {sc.name} has id {sc.id}")
        info.schemas[sc.id] = sc
        defs.append(sc)


def _known_channel_id(topic: str) -> int | None:
    try:
        return topic_channel_id(topic)
    except CaptureError:
        return None


def _known_schema_id(schema: Schema) -> int | None:
    """The fixed id of one of our schemas (same name and text), else None."""
    for family, body in SCHEMAS.items():
        if body["title"] == schema.name and schema.data == _json.dumps(body).encode():
            return schema_id_of(family)
    return None


def schema_id_of(family: str) -> int:
    """The MCAP schema id of a JSON topic family (fixed, like the channel ids)."""
    return 1 + list(SCHEMAS).index(family)


# --------------------------------------------------------------------------- records


def state_json(agent_id: int, tick: int, t_ns: int, state: Sequence[float]) -> dict[str, Any]:
    """JSON body of a state/truth message.

    Parameters
    ----------
    state : (n,) array-like
        Ordered per axis ``[p_x, v_x, p_y, v_y(, p_z, v_z)]``, n = 4 or 6.
    """
    tolist = getattr(state, "tolist", None)  # numpy: Python floats without per-item scalars
    values = [float(v) for v in (tolist() if tolist is not None else state)]
    if len(values) not in (4, 6):
        raise CaptureError(f"state must have 4 or 6 entries, got {len(values)}")
    body: dict[str, Any] = {"agent": int(agent_id), "tick": int(tick), "t_s": t_ns / 1e9}
    body.update(zip(_STATE_FIELDS, values, strict=False))
    return body


def state_from_json(body: Mapping[str, Any]) -> list[float]:
    """Inverse of :func:`state_json`: ``[x, vx, y, vy(, z, vz)]`` (exact float round trip)."""
    n = 6 if "z" in body and "vz" in body else 4
    return [float(body[name]) for name in _STATE_FIELDS[:n]]


def residual_json(observer: int, tick: int, t_ns: int, residual: Any) -> dict[str, Any]:
    """JSON body of one residual (``residual`` has ``suspect, statistic, threshold``)."""
    stat = float(residual.statistic)
    thr = float(residual.threshold)
    return {
        "observer": int(observer),
        "tick": int(tick),
        "t_s": t_ns / 1e9,
        "suspect": int(residual.suspect),
        "statistic": stat,
        "threshold": thr,
        "ratio": stat / thr if thr > 0 else 0.0,
    }


def event_json(observer: int, tick: int, t_ns: int, event: str, **fields: Any) -> dict[str, Any]:
    """JSON body of a ``/uav/{id}/decision`` message (decision, alarm, accusation, ready)."""
    body: dict[str, Any] = {
        "observer": int(observer),
        "tick": int(tick),
        "t_s": t_ns / 1e9,
        "event": event,
    }
    body.update(fields)
    return body


def graph_json(
    observer: int, tick: int, t_ns: int, removed_node: int, edges: Iterable[Sequence[int]]
) -> dict[str, Any]:
    """JSON body of a ``/swarm/graph`` message (the graph at ``observer`` after a change)."""
    edge_list = [[int(a), int(b)] for a, b in edges]
    return {
        "observer": int(observer),
        "tick": int(tick),
        "t_s": t_ns / 1e9,
        "removed_node": int(removed_node),
        "edge_count": len(edge_list),
        "edges": edge_list,
    }


def attack_json(event: Mapping[str, Any]) -> dict[str, Any]:
    """JSON body of an ``/attack/truth`` message from an attack stage's truth event.

    Events are ``{"event": "on"|"off", "t_ns", "t_s", "kind", "target", "stage",
    "params", "counters"}`` (``attacks.base``); ``active`` (1/0) is added for
    plotting and a ``None`` target (every sender) becomes 0.
    """
    body = {k: v for k, v in event.items() if k != "t_ns"}
    body["event"] = str(event.get("event", "on"))
    body["active"] = 1 if body["event"] == "on" else 0
    target = event.get("target")
    body["target"] = 0 if target is None else int(target)
    body.setdefault("t_s", int(event.get("t_ns", 0)) / 1e9)
    return body


# --------------------------------------------------------------------------- metadata


def software_versions() -> dict[str, str]:
    """Installed versions of mavguard and the libraries a capture depends on."""
    return dict(_versions())


_VERSIONED = ("mavguard", "pymavlink", "eclipse-zenoh", "mcap", "numpy", "scipy")


@functools.cache
def _versions() -> dict[str, str]:
    import platform

    out: dict[str, str] = {"python": platform.python_version()}
    found = _dist_info_versions(_VERSIONED)
    missing = [d for d in _VERSIONED if d not in found]
    if missing:  # not installed as a wheel-style .dist-info (egg, zip, ...): ask importlib
        from importlib import metadata as _importlib_metadata  # ~25 ms for all six

        for dist in missing:
            try:
                found[dist] = _importlib_metadata.version(dist)
            except _importlib_metadata.PackageNotFoundError:
                found[dist] = "unknown"
    out.update((d, found[d]) for d in _VERSIONED)
    return out


def _dist_info_versions(names: Sequence[str]) -> dict[str, str]:
    """Versions from the ``NAME-VERSION.dist-info`` directory names on ``sys.path`` (the
    first entry that has a distribution wins, as for importlib), ~1 ms instead of the
    ~25 ms of ``importlib.metadata.version`` reading and parsing each METADATA file."""
    import os
    import re
    import sys

    def norm(name: str) -> str:
        return re.sub(r"[-_.]+", "_", name).lower()

    wanted = {norm(n): n for n in names}
    found: dict[str, str] = {}
    for entry in sys.path:
        try:
            listing = os.listdir(entry or ".")
        except OSError:
            continue
        for fn in listing:
            if fn.endswith(".dist-info"):
                name, _, version = fn[: -len(".dist-info")].partition("-")
                dist = wanted.get(norm(name))
                if dist is not None and dist not in found and version:
                    found[dist] = version
        if len(found) == len(wanted):
            break
    return found


def capture_metadata(
    scenario_name: str, scenario_toml: str, run: Mapping[str, str] | None = None
) -> dict[str, dict[str, str]]:
    """Standard metadata records: ``scenario`` (name, toml), ``versions``, and ``run``
    when given (left out otherwise, so that :func:`merge` keeps its inputs' ``run``
    record, which says how the agents ran: clock, ``monitor_lag``, which replay needs)."""
    out = {
        "scenario": {"name": scenario_name, "toml": scenario_toml},
        "versions": software_versions(),
    }
    if run is not None:
        out["run"] = {str(k): str(v) for k, v in run.items()}
    return out


# --------------------------------------------------------------------------- recorder


_ENCODE = _json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
_isfinite = math.isfinite
_MSG_PACK = _MSG_RECORD.pack  # message record head: opcode, length, channel, seq, log time,
# publish time

# Preformatted bodies of the fixed-shape per-tick messages: byte for byte what
# ``_ENCODE(state_json(...))`` / ``_ENCODE(residual_json(...))`` give (``%r`` of a float is
# the repr the json module writes), at a third of the cost.
_STATE_TEMPLATES = {
    4: '{"agent":%d,"tick":%d,"t_s":%r,"x":%r,"vx":%r,"y":%r,"vy":%r}',
    6: '{"agent":%d,"tick":%d,"t_s":%r,"x":%r,"vx":%r,"y":%r,"vy":%r,"z":%r,"vz":%r}',
}
_RESIDUAL_TEMPLATE = (
    '{"observer":%d,"tick":%d,"t_s":%r,"suspect":%d,"statistic":%r,"threshold":%r,"ratio":%r}'
)
# the recorder's own copies take ``t_s`` as a string: ``repr(t_ns / 1e9)``, formatted once
# per log time (state, truth and residuals of a tick share it)
_STATE_TEMPLATES_TS = {n: t.replace('"t_s":%r', '"t_s":%s') for n, t in _STATE_TEMPLATES.items()}
_RESIDUAL_TEMPLATE_TS = _RESIDUAL_TEMPLATE.replace('"t_s":%r', '"t_s":%s').replace(
    '"threshold":%r', '"threshold":%s'
)
_T_S_CACHE = 64
"""Formatted ``t_s`` (and threshold) strings a recorder keeps (cleared when full)."""


def state_bytes(agent_id: int, tick: int, t_ns: int, state: Iterable[float]) -> bytes:
    """Encoded JSON of :func:`state_json` (the same bytes the recorder writes for it).

    Raises
    ------
    CaptureError
        When ``state`` has not 4 or 6 entries.
    ValueError
        When an entry is NaN or infinite (JSON has no such numbers).
    """
    tolist = getattr(state, "tolist", None)
    values = list(map(float, tolist() if tolist is not None else state))
    template = _STATE_TEMPLATES.get(len(values))
    if template is not None and math.isfinite(sum(values)):
        return (template % (agent_id, tick, t_ns / 1e9, *values)).encode()
    # wrong length, or a non-finite (or huge) entry: the generic path raises as it should
    return _ENCODE(state_json(agent_id, tick, t_ns, values)).encode()


def residual_bytes(observer: int, tick: int, t_ns: int, residual: Any) -> bytes:
    """Encoded JSON of :func:`residual_json` (the same bytes the recorder writes for it).

    Raises
    ------
    ValueError
        When the statistic, threshold or ratio is NaN or infinite.
    """
    stat = float(residual.statistic)
    thr = float(residual.threshold)
    ratio = stat / thr if thr > 0 else 0.0
    if math.isfinite(stat) and math.isfinite(thr) and math.isfinite(ratio):
        return (
            _RESIDUAL_TEMPLATE % (observer, tick, t_ns / 1e9, residual.suspect, stat, thr, ratio)
        ).encode()
    return _ENCODE(residual_json(observer, tick, t_ns, residual)).encode()


class Recorder:
    """One MCAP file written in tick order (an agent's onboard log, or a merged capture).

    Parameters
    ----------
    path : path of the file to create (parent directories must exist).
    metadata : name -> {key: value}; written as MCAP metadata records at open,
        in the data section, so they survive a truncated file.
    compression : ``"none"`` (default: an onboard log, whose chunks :func:`merge` copies
        into the compressed capture), ``"zstd"`` (level 1) or ``"lz4"``.
    chunk_size : uncompressed chunk size in bytes (default 64 KiB).
    chunk_span_ns : a chunk is closed at the first new log time this long after it
        was opened (default 0.5 s), whichever comes first.
    background_compression : compress (and CRC) each finished chunk in a worker thread
        while the caller goes on; a chunk then reaches the file when the next one is
        finished, so only for files that need no crash guarantee (:func:`merge`).

    Not thread-safe; one recorder per agent loop. The file is unbuffered and each
    finished chunk (with its message indexes) goes to the OS in one ``write``, so a
    killed process (``kill -9``) leaves a readable file that lacks at most the open
    chunk: at most 64 KiB of messages or 0.5 s of log time.

    Hot path: :meth:`frame` / :meth:`frames` (raw frames), :meth:`state` and
    :meth:`residuals` (preformatted JSON of the per-tick bodies), :meth:`json` (any
    body) append one message record each to the open chunk in memory; nothing else
    happens per message.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, Mapping[str, str]],
        compression: str = ONBOARD_COMPRESSION,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_span_ns: int = DEFAULT_CHUNK_SPAN_NS,
        background_compression: bool = False,
    ) -> None:
        self.path = Path(path)
        self.chunk_span_ns = chunk_span_ns
        self._chunks_seen = 0
        self._chunk_t0 = 0
        if compression not in _COMPRESSIONS:
            raise CaptureError(f"compression must be zstd, lz4 or none, not {compression!r}")
        try:
            # unbuffered: a finished chunk reaches the OS at once (crash guarantee)
            self._stream: IO[bytes] = open(self.path, "wb", buffering=0)  # noqa: SIM115
        except OSError as exc:
            raise CaptureError(f"cannot create capture {self.path}: {exc}") from exc
        self._writer = _McapWriter(
            self._stream,
            compression=compression,
            chunk_size=chunk_size,
            library=f"mavguard {software_versions()['mavguard']}",
            background=background_compression,
        )
        self._parts = self._writer.parts  # the open chunk (same list for the file's life)
        self._chunk_size = chunk_size
        self._schemas: dict[str, int] = {}
        self._raw: dict[str, list[Any]] = {}  # topic -> the writer's slot of its channel
        self._json: dict[str, list[Any]] = {}
        self._copied: dict[str, int] = {}
        self._last_log_ns = -1
        self._closed = False
        self._t_s: dict[int, str] = {}  # t_ns -> repr(t_ns / 1e9)
        self._reprs: dict[float, str] = {}  # threshold -> repr(threshold)
        for name, data in metadata.items():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # -- channels
    def _schema_id(self, family: str) -> int:
        name = SCHEMAS[family]["title"]
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(
                name=name,
                encoding="jsonschema",
                data=_json.dumps(SCHEMAS[family]).encode(),
                schema_id=schema_id_of(family),
            )
            self._schemas[name] = sid
        return sid

    def _register(self, topic: str) -> list[Any]:
        family = topic_family(topic)
        cid = topic_channel_id(topic)
        if family in RAW_FAMILIES:
            self._writer.register_channel(
                topic, MAVLINK_ENCODING, 0, RAW_CHANNEL_METADATA, channel_id=cid
            )
            slot = self._raw[topic] = self._writer.slots[cid]
        else:
            self._writer.register_channel(
                topic, "json", self._schema_id(family), {}, channel_id=cid
            )
            slot = self._json[topic] = self._writer.slots[cid]
        return slot

    def _raw_slot(self, topic: str) -> list[Any]:
        if topic in self._json or topic_family(topic) not in RAW_FAMILIES:
            raise CaptureError(f"{topic} is a JSON topic; use json()")
        return self._register(topic)

    def _json_slot(self, topic: str) -> list[Any]:
        if topic in self._raw or topic_family(topic) in RAW_FAMILIES:
            raise CaptureError(f"{topic} is a raw mavlink2 topic; use frame()")
        return self._register(topic)

    def channel(self, topic: str) -> int:
        """Channel id of ``topic``, registering it (and its schema) on first use."""
        slot = self._raw.get(topic) or self._json.get(topic)
        if slot is not None:
            return int(slot[0])
        cid = self._copied.get(topic)
        return cid if cid is not None else int(self._register(topic)[0])

    def _new_tick(self, log_time_ns: int) -> None:
        """A new log time (tick): close the open chunk once it spans ``chunk_span_ns``."""
        if self._closed:
            raise CaptureError(f"recorder {self.path} is closed")
        writer = self._writer
        if writer.chunks != self._chunks_seen:  # a chunk was closed during the last tick
            self._chunks_seen = writer.chunks
            self._chunk_t0 = log_time_ns
        elif log_time_ns - self._chunk_t0 >= self.chunk_span_ns:
            writer.finish_chunk()
            self._chunks_seen = writer.chunks
            self._chunk_t0 = log_time_ns
        self._last_log_ns = log_time_ns

    # -- messages (hot path: the body of _McapWriter.add_message, in _put and _append)
    def frame(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Record one raw MAVLink 2 frame on a ``/uav/{id}/tx`` or ``/uav/{id}/rx`` topic."""
        slot = self._raw.get(topic)
        if slot is None:
            slot = self._raw_slot(topic)
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._put(slot, data, log_time_ns, publish_time_ns)

    def _put(self, slot: list[Any], data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """One message record on the channel of ``slot`` (its log time already seen)."""
        w = self._writer
        seq = slot[1]
        slot[1] = seq + 1
        at = w.size
        slot[2] += (log_time_ns, at)
        parts = self._parts
        parts += _MSG_PACK(0x05, 22 + len(data), slot[0], seq, log_time_ns, publish_time_ns)
        parts += data
        w.size = at = at + 31 + len(data)
        if at >= self._chunk_size:
            w.finish_chunk()

    def frames(
        self, topic: str, frames: Iterable[bytes], log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Record raw frames (in order) on one raw topic at one time: ``frame`` per item."""
        slot = self._raw.get(topic)
        if slot is None:
            slot = self._raw_slot(topic)
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._append(slot, frames, log_time_ns, publish_time_ns)

    def _append(
        self, slot: list[Any], items: Iterable[bytes], log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Message records of ``items`` (in order) on the channel of ``slot``, one time."""
        w = self._writer
        parts = self._parts
        cid, seq, index = slot
        at = w.size
        limit = self._chunk_size
        for data in items:
            index += (log_time_ns, at)
            parts += _MSG_PACK(0x05, 22 + len(data), cid, seq, log_time_ns, publish_time_ns)
            parts += data
            at += 31 + len(data)
            seq += 1
            if at >= limit:
                slot[1] = seq
                w.size = at
                w.finish_chunk()
                at = 0
        slot[1] = seq
        w.size = at

    def _t_s_of(self, t_ns: int) -> str:
        """``repr(t_ns / 1e9)``, remembered for the next messages of the same time."""
        cache = self._t_s
        if len(cache) >= _T_S_CACHE:
            cache.clear()
        t_s = cache[t_ns] = repr(t_ns / 1e9)
        return t_s

    def _put_json(
        self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None
    ) -> None:
        slot = self._json.get(topic)
        if slot is None:
            slot = self._json_slot(topic)
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._put(slot, data, log_time_ns,
                  log_time_ns if publish_time_ns is None else publish_time_ns)

    def json(
        self,
        topic: str,
        obj: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one JSON message (``obj`` must match the schema of the topic family)."""
        self._put_json(topic, _ENCODE(obj).encode(), log_time_ns, publish_time_ns)

    def state(
        self,
        topic: str,
        agent_id: int,
        tick: int,
        t_ns: int,
        state: Iterable[float],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record ``state_json(agent_id, tick, t_ns, state)`` on a state/truth topic.

        The content of ``json(topic, state_json(...), ...)``: with ``orjson`` installed,
        its encoding (the same bytes but for the exponent form of tiny or huge numbers,
        ``1e-7`` for ``1e-07``; the same floats), else the very bytes, preformatted.
        ``state`` is ``(n,)``, n = 4 or 6, ordered per axis (p, v).
        """
        # state_bytes, inlined (two calls per agent and tick)
        try:
            items = state.tolist()  # type: ignore[attr-defined]  # numpy: Python floats
        except AttributeError:
            items = state
        values = list(map(float, items))
        n = len(values)
        if (n == 4 or n == 6) and _isfinite(sum(values)):
            if _fast_dumps is not None:  # float formatting was ~30 % of recording
                if n == 4:
                    x, vx, y, vy = values
                    body = {"agent": int(agent_id), "tick": int(tick), "t_s": t_ns / 1e9,
                            "x": x, "vx": vx, "y": y, "vy": vy}  # fmt: skip
                else:
                    x, vx, y, vy, z, vz = values
                    body = {"agent": int(agent_id), "tick": int(tick), "t_s": t_ns / 1e9,
                            "x": x, "vx": vx, "y": y, "vy": vy, "z": z, "vz": vz}  # fmt: skip
                data = _fast_dumps(body)
            else:
                t_s = self._t_s.get(t_ns) or self._t_s_of(t_ns)
                data = (_STATE_TEMPLATES_TS[n] % (agent_id, tick, t_s, *values)).encode()
        else:  # wrong length, or a non-finite (or huge) entry: raises as it should
            data = _ENCODE(state_json(agent_id, tick, t_ns, values)).encode()
        self._put_json(topic, data, log_time_ns, publish_time_ns)

    def residuals(
        self,
        topic: str,
        observer: int,
        tick: int,
        t_ns: int,
        residuals: Iterable[Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one ``residual_json`` message per residual on a residual topic.

        Residuals with a non-finite statistic or threshold (not tested this tick;
        JSON has no NaN) are skipped. The content of ``json(topic, residual_json(...))``
        (the encoding as for :meth:`state`).
        """
        bodies = []
        t_s = None
        reprs = self._reprs
        for r in residuals:
            stat = r.statistic
            thr = r.threshold
            if not (_isfinite(stat) and _isfinite(thr)):
                continue
            stat = float(stat)
            thr = float(thr)
            ratio = stat / thr if thr > 0 else 0.0
            if t_s is None:
                t_s = self._t_s.get(t_ns) or self._t_s_of(t_ns)
            if _isfinite(ratio) and _fast_dumps is not None:
                bodies.append(
                    _fast_dumps(
                        {
                            "observer": int(observer),
                            "tick": int(tick),
                            "t_s": t_ns / 1e9,
                            "suspect": int(r.suspect),
                            "statistic": stat,
                            "threshold": thr,
                            "ratio": ratio,
                        }
                    )
                )
            elif _isfinite(ratio):
                # a suspect's threshold is the same tick after tick (> 0: -0.0 == 0.0)
                thr_s = reprs.get(thr) if thr > 0 else repr(thr)
                if thr_s is None:
                    if len(reprs) >= _T_S_CACHE:
                        reprs.clear()
                    thr_s = reprs[thr] = repr(thr)
                bodies.append(
                    (
                        _RESIDUAL_TEMPLATE_TS
                        % (observer, tick, t_s, r.suspect, stat, thr_s, ratio)
                    ).encode()
                )
            else:  # raises (JSON has no infinity)
                bodies.append(_ENCODE(residual_json(observer, tick, t_ns, r)).encode())
        if not bodies:
            return
        slot = self._json.get(topic)
        if slot is None:
            slot = self._json_slot(topic)
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._append(
            slot, bodies, log_time_ns, log_time_ns if publish_time_ns is None else publish_time_ns
        )

    @property
    def messages(self) -> int:
        """Messages recorded so far (all channels)."""
        self._writer.settle()
        return sum(slot[1] for slot in self._writer.slots.values())

    def add_raw(
        self,
        topic: str,
        encoding: str,
        schema: Schema | None,
        ch_metadata: Mapping[str, str],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Copy a message read from another capture (used by :func:`merge`)."""
        cid = self._copied.get(topic)
        if cid is None:
            sid = 0
            if schema is not None:
                sid = self._schemas.get(schema.name, 0) or self._writer.register_schema(
                    schema.name, schema.encoding, schema.data, _known_schema_id(schema)
                )
                self._schemas[schema.name] = sid
            cid = self._writer.register_channel(
                topic, encoding, sid, ch_metadata, channel_id=_known_channel_id(topic)
            )
            self._copied[topic] = cid
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._writer.add_message(cid, log_time_ns, publish_time_ns, data)

    def _add_group(self, log_ns: int, blob: bytes, entries: Sequence[int]) -> None:
        """Copy message records verbatim (fast merge; ids are the fixed topic ids)."""
        if log_ns != self._last_log_ns:
            self._new_tick(log_ns)
        self._writer.add_group(log_ns, blob, entries)

    def _define(self, record: Channel | Schema) -> None:
        """Register a channel or schema met in a copied file, with its own id."""
        if isinstance(record, Schema):
            if record.name not in self._schemas:
                self._writer.register_schema(record.name, record.encoding, record.data, record.id)
                self._schemas[record.name] = record.id
        elif record.topic not in self._copied:
            self._writer.register_channel(
                record.topic,
                record.message_encoding,
                record.schema_id,
                record.metadata,
                channel_id=record.id,
            )
            self._copied[record.topic] = record.id

    # -- lifecycle
    @property
    def channel_count(self) -> int:
        """Channels registered so far."""
        return len(self._raw) + len(self._json) + len(self._copied)

    @property
    def closed(self) -> bool:
        return self._closed

    def compress_in_background(self) -> None:
        """From now on compress finished chunks on a worker thread created by the caller
        (so at its priority); for files that need no crash guarantee (see ``__init__``)."""
        self._writer.compress_in_background()

    def flush(self) -> None:
        """No-op kept for callers: finished chunks are handed to the OS when written."""
        if not self._closed:
            self._stream.flush()

    @property
    def write_error(self) -> str:
        """Why the log could not be written on ("" while it can): the recorder then drops
        what follows, and the log reads back as one cut where the failure began."""
        return str(self._writer.write_error)

    def on_write_error(self, callback: Any) -> None:
        """``callback(reason)`` once, when a write of the log first fails."""
        self._writer.on_write_error = callback

    def close(self) -> None:
        """Write the summary and index and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._last_log_ns = -2  # the next _add checks ``closed``
        try:
            self._writer.finish()
        finally:
            self._writer.close_pool()
            try:
                self._stream.close()
            except OSError as exc:  # the last buffered bytes could not be written either
                if not self._writer.write_error:
                    self._writer.write_error = f"{exc.strerror or exc} at close"

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- merge


_RawGroup = tuple[int, list[Any], bytes, list[int]]
"""(log_ns, channel/schema records to define first, message records, [cid, offset, ...])."""


def _chunk_groups(
    record: bytes,
    info: CaptureContents,
    wanted: frozenset[str] | None,
    data: bytes | None = None,
) -> Iterator[_RawGroup]:
    """Runs of message records with one log time, as raw bytes, from one chunk (``data``:
    the chunk's records when already decompressed)."""
    buf = _chunk_data(record) if data is None else data
    end = len(buf)
    head = _RECORD_HEAD.unpack_from
    peek = _RECORD_PEEK.unpack_from
    channels = info.channels
    defs: list[Any] = []
    start = off = 0
    current = -1
    entries: list[int] = []
    while off < end:
        rec_start = off
        if end - off >= _RECORD_PEEK.size:  # opcode, length and (messages) channel, log time
            opcode, length, channel_id, log_ns = peek(buf, off)
        else:
            opcode, length = head(buf, off)
        body = off + 9
        off = body + length
        if off > end:
            raise McapError("chunk record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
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
    buf = _chunk_data(record)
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
    :func:`bridge.mcap_io._index_plan`; None when the indexes do not describe every
    message record of ``buf`` exactly."""
    import numpy as np

    plan = _index_plan(buf, indexes)
    if plan is None:
        return None
    _per_channel, cids, logs, data_starts, ends, definitions = plan
    offs = data_starts - _MSG_RECORD.size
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


class _CopyMerge:
    """The merge of inputs written by :class:`Recorder`, copying message records per tick
    group, as steps: :meth:`copy` (all of it, or until asked to stop), then :meth:`finish`.

    Opening reads each input up to its first group (the metadata records come first).
    ``opener`` opens the inputs (:class:`bridge.mcap_io.GrowingFile`: still being
    written); ``background``: compress the output's chunks on a worker thread.
    """

    def __init__(self, paths: Sequence[Path], out: Path, metadata: Mapping[str, Mapping[str, str]],
                 compression: str, chunk_size: int, *,
                 opener: Callable[[Path], IO[bytes]] | None = None,
                 background: bool = True) -> None:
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
        self.count = self.out_of_order = 0
        self.start_ns = self.last = -1

    def copy(self, stop: Callable[[], bool] | None = None) -> bool:
        """Copy groups in log-time order until the inputs are used up (True) or ``stop()``
        says so between two groups (False)."""
        rec = self.rec
        for log_ns, _idx, _n, defs, blob, entries in self._groups:
            for d in defs:
                rec._define(d)
            if entries:
                if log_ns < self.last:
                    self.out_of_order += len(entries) >> 1
                elif self.start_ns < 0:
                    self.start_ns = log_ns
                self.last = max(self.last, log_ns)
                rec._add_group(log_ns, blob, entries)
                self.count += len(entries) >> 1
            if stop is not None and stop():
                return False
        return True

    def finish(self) -> MergeResult:
        """Close the output (summary and index) and say what was merged."""
        self.rec.close()
        truncated = tuple(info.path for info in self.infos if not info.complete)
        return MergeResult(self.out, len(self.infos), self.count, self.rec.channel_count,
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
        copier = _CopyMerge(paths, Path(out), metadata or {}, compression, chunk_size)
        copier.copy()
        result = copier.finish()
    except _NotCopyable:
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
            return f.read(len(_MAGIC)) == _MAGIC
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
