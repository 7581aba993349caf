"""MCAP onboard logs: the capture's topics, channel and schema ids, JSON bodies, Recorder.

Each agent process records what it sent and what was delivered to it (its
*onboard log*) with a :class:`Recorder`; at the end of a run the launcher merges the
logs into one time-ordered ``capture.mcap`` (the merge). This module
owns the topic layer (names, fixed channel and schema ids), the JSON record builders
and :class:`Recorder`. The byte-level writer is :mod:`bridge.mcap_writer`, the record
layout :mod:`bridge.mcap_format`, the reader :mod:`bridge.mcap_reader`, the metadata
records :mod:`bridge.provenance`, the JSON Schemas :mod:`bridge.schemas`.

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

import json as _json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from mcap.records import Channel, Schema

from bridge.mcap_format import COMPRESSIONS, MSG_RECORD, CaptureError
from bridge.mcap_writer import McapWriter
from bridge.provenance import software_versions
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
    "known_channel_id",
    "known_schema_id",
    "schema_id_of",
    "topic_agent",
    "topic_channel_id",
    "topic_family",
    "uav_topic",
    # channels
    "MAVLINK_ENCODING",
    "RAW_CHANNEL_METADATA",
    # record builders
    "attack_json",
    "event_json",
    "graph_json",
    "residual_bytes",
    "residual_json",
    "state_bytes",
    "state_from_json",
    "state_json",
    # recorder
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_CHUNK_SPAN_NS",
    "ONBOARD_COMPRESSION",
    "Recorder",
]

MAVLINK_ENCODING = "mavlink2"
"""Custom message encoding of the raw-frame channels: one MAVLink 2 frame per message."""
RAW_CHANNEL_METADATA: Mapping[str, str] = {"dialect": "mavguard", "protocol": "2.0"}
DEFAULT_CHUNK_SIZE = 64 * 1024
"""Small chunks: a crash loses at most one chunk of (uncompressed) messages."""
ONBOARD_COMPRESSION = "none"
"""Chunk compression of the onboard logs (the :class:`Recorder` default). Uncompressed:
zstd level 1 was ~13 % of an agent's recording CPU (lz4 ~7 %) for a log that lives only
until the merge decompresses it again; the merged ``capture.mcap`` is zstd."""
DEFAULT_CHUNK_SPAN_NS = 500_000_000
"""A chunk is also closed at the first tick 0.5 s (log time) after it was opened, so a
crash (kill -9, power loss) loses at most about half a second of scenario time."""

RAW_FAMILIES = frozenset({"tx", "rx"})
JSON_FAMILIES = ("state", "truth", "residual", "decision", "report", "summary", "graph", "attack")

_STATE_FIELDS = ("x", "vx", "y", "vy", "z", "vz")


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
    ``/attack/truth`` -> 2. Fixed ids let the merge copy records without renumbering.
    """
    fixed = _SWARM_IDS.get(topic)
    if fixed is not None:
        return fixed
    family = topic_family(topic)
    agent = topic_agent(topic)
    if agent is None or not 0 < agent < 255:
        raise CaptureError(f"agent id of {topic!r} must be 1..254")
    return 16 * agent + _UAV_FAMILIES.index(family)

def known_channel_id(topic: str) -> int | None:
    try:
        return topic_channel_id(topic)
    except CaptureError:
        return None


def known_schema_id(schema: Schema) -> int | None:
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




_ENCODE = _json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
_isfinite = math.isfinite
_MSG_PACK = MSG_RECORD.pack  # message record head: opcode, length, channel, seq, log time,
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
    compression : ``"none"`` (default: an onboard log, whose chunks the merge copies
        into the compressed capture), ``"zstd"`` (level 1) or ``"lz4"``.
    chunk_size : uncompressed chunk size in bytes (default 64 KiB).
    chunk_span_ns : a chunk is closed at the first new log time this long after it
        was opened (default 0.5 s), whichever comes first.
    background_compression : compress (and CRC) each finished chunk in a worker thread
        while the caller goes on; a chunk then reaches the file when the next one is
        finished, so only for files that need no crash guarantee (the merge).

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
        if compression not in COMPRESSIONS:
            raise CaptureError(f"compression must be zstd, lz4 or none, not {compression!r}")
        try:
            # unbuffered: a finished chunk reaches the OS at once (crash guarantee)
            self._stream: IO[bytes] = open(self.path, "wb", buffering=0)  # noqa: SIM115
        except OSError as exc:
            raise CaptureError(f"cannot create capture {self.path}: {exc}") from exc
        self._writer = McapWriter(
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

    # -- messages (hot path: the body of McapWriter.add_message, in _put and _append)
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
            size = len(data)
            parts += _MSG_PACK(0x05, 22 + size, cid, seq, log_time_ns, publish_time_ns)
            parts += data
            at += 31 + size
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
                if t_s is None:
                    t_s = self._t_s.get(t_ns) or self._t_s_of(t_ns)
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
        """Copy a message read from another capture (the merge of :mod:`bridge.merge`)."""
        cid = self._copied.get(topic)
        if cid is None:
            sid = 0
            if schema is not None:
                sid = self._schemas.get(schema.name, 0) or self._writer.register_schema(
                    schema.name, schema.encoding, schema.data, known_schema_id(schema)
                )
                self._schemas[schema.name] = sid
            cid = self._writer.register_channel(
                topic, encoding, sid, ch_metadata, channel_id=known_channel_id(topic)
            )
            self._copied[topic] = cid
        if log_time_ns != self._last_log_ns:
            self._new_tick(log_time_ns)
        self._writer.add_message(cid, log_time_ns, publish_time_ns, data)

    def add_group(self, log_ns: int, blob: bytes, entries: Sequence[int]) -> None:
        """Copy message records verbatim (fast merge; ids are the fixed topic ids)."""
        if log_ns != self._last_log_ns:
            self._new_tick(log_ns)
        self._writer.add_group(log_ns, blob, entries)

    def define(self, record: Channel | Schema) -> None:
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
