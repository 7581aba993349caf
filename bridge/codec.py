"""MAVLink 2 codec of mavguard: the ``mavguard`` dialect and message helpers.

Everything here is pure (no socket, no clock).

* **Message helpers** build and read the messages an agent sends:
  ``LOCAL_POSITION_NED`` (state), ``HEARTBEAT``, ``STATUSTEXT`` and our own
  ``MAVGUARD_TICK``/``MONITOR``/``ACCUSATION``/``GRAPH`` (dialect
  ``bridge/dialect/mavguard.xml``, ids 43000-43003).
* **Framing** (frame CRC, :func:`decode_frame`, :func:`parse_frames`, the
  incremental :class:`FrameScanner` and the wire layout) lives in
  :mod:`bridge.framing`; its public names are re-exported here, so
  ``codec.decode_frame`` and ``from bridge.codec import FrameScanner`` keep working.

Time conventions (docs/design.md): tick ``k`` is sent as
``time_boot_ms = ms_from_tick(k, rate_hz)`` and read back with
:func:`tick_from_ms`.
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.errors import CodecError
from agents.events import Outcome, Report, new_report, new_residual
from bridge.dialect import core as dialect
from bridge.framing import (
    CRC_LEN,
    HEADER_LEN,
    IFLAG_SIGNED,
    MAX_FRAME_LEN,
    MAX_PAYLOAD_LEN,
    SIGNATURE_LEN,
    STX,
    FrameScanner,
    FrameStatus,
    Scanned,
    crc_extra,
    decode_frame,
    decode_payload,
    frame_crc,
    pack_header,
    parse_frames,
    payload_items,
    payload_reader,
    payload_u16,
    scan,
)
from bridge.payload import payload_packer

__all__ = [
    # dialect
    "MAVLink",
    "MAVLinkMessage",
    "dialect",
    # constants
    "ATTACK_CLASSES",
    "CRC_LEN",
    "HEADER_LEN",
    "IFLAG_SIGNED",
    "MAX_FRAME_LEN",
    "MAX_PAYLOAD_LEN",
    "MAX_RATE_HZ",
    "MAX_SUSPECTS",
    "OUTCOMES",
    "OUTCOME_WIRE",
    "SIGNATURE_LEN",
    "STATUSTEXT_LEN",
    "STX",
    # time
    "ms_from_tick",
    "tick_from_ms",
    # messages
    "AccusationInfo",
    "GraphInfo",
    "MonitorFields",
    "Packed",
    "accusation_from_message",
    "accusation_message",
    "agent_system_status",
    "graph_from_message",
    "graph_message",
    "heartbeat_message",
    "late_field",
    "monitor_from_message",
    "monitor_message",
    "monitor_packed",
    "new_encoder",
    "new_mavlink",
    "report_from_frame",
    "report_from_message",
    "report_wire",
    "state_from_frame",
    "state_from_message",
    "state_message",
    "state_packed",
    "statustext_from_messages",
    "statustext_messages",
    "system_status",
    "tick_from_message",
    "tick_message",
    "tick_packed",
    "tick_payload",
    "TICK_ID",
    "TICK_CRC_EXTRA",
    # framing (bridge.framing)
    "FrameScanner",
    "FrameStatus",
    "Scanned",
    "crc_extra",
    "decode_frame",
    "decode_payload",
    "frame_crc",
    "pack_header",
    "parse_frames",
    "scan",
]

MAVLink = dialect.MAVLink
MAVLinkMessage = dialect.MAVLink_message

MAX_SUSPECTS = 16
"""Residual entries a MAVGUARD_MONITOR message carries."""
STATUSTEXT_LEN = 50
MAX_RATE_HZ = 1000.0
"""Highest rate at which ``time_boot_ms`` (1 ms resolution) still identifies the tick."""

OUTCOME_WIRE: dict[str, int] = {
    o: getattr(dialect, f"MAVGUARD_OUTCOME_{o.name}") for o in Outcome
}
"""The ``MAVGUARD_OUTCOME`` value of each :class:`agents.events.Outcome` (its entry of the
same name)."""
OUTCOMES: tuple[Outcome, ...] = tuple(sorted(Outcome, key=OUTCOME_WIRE.__getitem__))
"""The outcomes by ``MAVGUARD_OUTCOME`` value (the index)."""
ATTACK_CLASSES: tuple[str, ...] = ("unknown", "node", "comm")
"""Attack classes; the index is the MAVGUARD_ATTACK_CLASS enum value."""

_FLT_MAX = float(np.finfo(np.float32).max)


# --------------------------------------------------------------------------- time


def _check_rate(rate_hz: float) -> None:
    if not 0.0 < rate_hz <= MAX_RATE_HZ:
        raise CodecError(f"rate_hz must be in (0, {MAX_RATE_HZ:g}], got {rate_hz!r}")


def ms_from_tick(tick: int, rate_hz: float) -> int:
    """``time_boot_ms`` of tick ``tick`` at ``rate_hz``: ``round(tick * 1000 / rate_hz)``."""
    _check_rate(rate_hz)
    return round(tick * 1000 / rate_hz)


def tick_from_ms(ms: int, rate_hz: float) -> int:
    """Tick of a ``time_boot_ms`` value: ``round(ms * rate_hz / 1000)`` (exact inverse)."""
    _check_rate(rate_hz)
    return round(ms * rate_hz / 1000)


# ------------------------------------------------------------------- messages


def new_mavlink(sysid: int, compid: int = 1) -> Any:
    """One pymavlink ``MAVLink`` object of the whole dialect (no file) for one sender: it
    parses every message (``parse_buffer``), as tools and ground-station code need; it
    imports ``bridge.dialect.mavguard``. An agent's :class:`bridge.link.Link` packs with
    :func:`new_encoder` instead."""
    _check_ids(sysid, compid)
    from bridge.dialect import mavguard

    return mavguard.MAVLink(None, sysid, compid)


def new_encoder(sysid: int, compid: int = 1) -> Any:
    """The ``MAVLink`` object a sender packs with: its sequence, ids and signing state
    (any message's own ``pack`` takes it). From the core dialect, so a host does not
    import the whole one; it parses only the core messages."""
    _check_ids(sysid, compid)
    return MAVLink(None, sysid, compid)


def _check_ids(sysid: int, compid: int) -> None:
    if not (1 <= sysid <= 255 and 0 <= compid <= 255):
        raise CodecError(f"sysid must be 1..255 and compid 0..255, got {sysid}, {compid}")


def _f32(value: float, name: str) -> float:
    """A float that packs as float32: overflow saturates to +-inf, like a C cast."""
    v = float(value)
    if abs(v) > _FLT_MAX and math.isfinite(v):
        return math.copysign(math.inf, v)
    return v


class Packed(NamedTuple):
    """A message whose payload is packed already (what its generated ``pack`` packs):
    :meth:`bridge.link.Link.encode` frames it like the message, without the object."""

    msgid: int
    crc_extra: int
    payload: bytes


def _state_fields(state: NDArray[np.floating], axes: int, tick: int,
                  rate_hz: float) -> tuple[Any, ...]:
    if axes not in (2, 3):
        raise CodecError(f"axes must be 2 or 3, got {axes!r}")
    s = np.asarray(state, dtype=np.float64)
    if s.shape != (2 * axes,):
        raise CodecError(f"state must have shape ({2 * axes},), got {s.shape}")
    vals = s.tolist()
    # every value within float32 range (a NaN fails the test: the per-value path keeps it)
    if not (max(vals) <= _FLT_MAX and min(vals) >= -_FLT_MAX):
        vals = [_f32(v, "state") for v in vals]
    z, vz = (vals[4], vals[5]) if axes == 3 else (0.0, 0.0)
    ms = ms_from_tick(tick, rate_hz)
    if not 0 <= ms <= 0xFFFFFFFF:
        raise CodecError(f"tick {tick} does not fit time_boot_ms (uint32)")
    return ms, vals[0], vals[2], z, vals[1], vals[3], vz


def state_message(state: NDArray[np.floating], axes: int, tick: int, rate_hz: float) -> Any:
    """``LOCAL_POSITION_NED`` carrying one agent state.

    Parameters
    ----------
    state : (2 * axes,)
        ``[p_x, v_x, p_y, v_y(, p_z, v_z)]``; sent as float32.
    axes : 2 or 3
        With 2 axes ``z`` and ``vz`` are sent as 0.
    tick, rate_hz
        ``time_boot_ms = ms_from_tick(tick, rate_hz)``.
    """
    return dialect.MAVLink_local_position_ned_message(*_state_fields(state, axes, tick, rate_hz))


_STATE_CLS = dialect.MAVLink_local_position_ned_message
_PACK_STATE = payload_packer(_STATE_CLS)


def state_packed(state: NDArray[np.floating], axes: int, tick: int, rate_hz: float) -> Packed:
    """:func:`state_message`, packed (the same frame, fewer steps: sent every tick)."""
    return Packed(_STATE_CLS.id, _STATE_CLS.crc_extra,
                  _PACK_STATE(*_state_fields(state, axes, tick, rate_hz)))


def state_from_message(msg: Any, axes: int) -> NDArray[np.float64]:
    """Agent state ``(2 * axes,)`` (float64 of the float32s) from a ``LOCAL_POSITION_NED``.

    Raises :class:`CodecError` for a NaN or infinite field: one such state would make
    every filter and the control law of its receivers non-finite for good.
    """
    if msg.get_type() != "LOCAL_POSITION_NED":
        raise CodecError(f"expected LOCAL_POSITION_NED, got {msg.get_type()}")
    return _state_of(axes, msg.x, msg.vx, msg.y, msg.vy, msg.z, msg.vz)


def _state_of(axes: int, x: float, vx: float, y: float, vy: float, z: float,
              vz: float) -> NDArray[np.float64]:
    """The state ``(2 * axes,)`` of a ``LOCAL_POSITION_NED``'s fields (a message's or a
    payload's), with :func:`state_from_message`'s checks."""
    if axes == 2:
        vals = [x, vx, y, vy]
    elif axes == 3:
        vals = [x, vx, y, vy, z, vz]
    else:
        raise CodecError(f"axes must be 2 or 3, got {axes!r}")
    if not all(map(math.isfinite, vals)):
        raise CodecError(f"LOCAL_POSITION_NED with a non-finite field: {vals}")
    return np.array(vals, dtype=np.float64)


_STATE_AT = payload_items(_STATE_CLS)
_STATE_FIELDS = operator.itemgetter(*(_STATE_AT[name] for name in ("x", "vx", "y", "vy", "z",
                                                                     "vz")))
_MS_AT = _STATE_AT["time_boot_ms"]
_STATE_PAYLOAD = payload_reader(_STATE_CLS)


def state_from_frame(frame: bytes, axes: int) -> tuple[int, NDArray[np.float64]]:
    """``(time_boot_ms, state)`` of one whole, checked ``LOCAL_POSITION_NED`` frame: what
    :func:`state_from_message` gives of its message (the same floats and checks), read
    straight from the payload (the receive path, :meth:`bridge.link.Link.accept_whole`)."""
    t = _STATE_PAYLOAD(frame)
    return t[_MS_AT], _state_of(axes, *_STATE_FIELDS(t))


FLYING_BASE_MODE = (dialect.MAV_MODE_FLAG_SAFETY_ARMED | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
                    | dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
"""HEARTBEAT ``base_mode`` of a flying agent: armed, guided by the formation controller (a
ground station showed base mode 0 as a disarmed vehicle)."""


def heartbeat_message(system_status: int = dialect.MAV_STATE_ACTIVE,
                      base_mode: int = FLYING_BASE_MODE) -> Any:
    """``HEARTBEAT`` of a quadrotor with a generic autopilot (sent once a second)."""
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_GENERIC, base_mode, 0,
        system_status, 3
    )


def system_status(*, isolating: bool, named: bool, removed: bool) -> int:
    """``HEARTBEAT.system_status`` of an agent.

    * ``MAV_STATE_EMERGENCY``: the swarm removed this agent (it holds its position alone,
      out of the formation; its frames are ignored);
    * ``MAV_STATE_CRITICAL``: its monitor currently isolates a neighbour, or it holds an
      accusation naming itself (it knows the swarm suspects it);
    * ``MAV_STATE_ACTIVE``: otherwise (flying in formation, monitor warming included).
    """
    if removed:
        return int(dialect.MAV_STATE_EMERGENCY)
    if isolating or named:
        return int(dialect.MAV_STATE_CRITICAL)
    return int(dialect.MAV_STATE_ACTIVE)


def agent_system_status(supervisor: Any, last_output: Any | None) -> int:
    """:func:`system_status` of an ``agents.supervisor.Supervisor`` and its last
    ``SupervisorOutput`` (None: none yet): isolating when that output's outcome is
    ``isolated``, named when its removal book holds an accusation against it."""
    me = supervisor.agent_id
    isolating = last_output is not None and last_output.outcome == Outcome.ISOLATED
    named = bool(supervisor.book.accusations.get(me))
    return system_status(isolating=isolating, named=named, removed=supervisor.is_removed)


def statustext_messages(
    text: str, severity: int = dialect.MAV_SEVERITY_WARNING, text_id: int = 0
) -> list[Any]:
    """``STATUSTEXT`` message(s) for ``text`` (UTF-8).

    Text up to 50 bytes is one message with ``id = 0``. Longer text is split
    into 50-byte chunks sharing ``text_id`` (must be 1..65535) with
    ``chunk_seq`` 0, 1, ... as MAVLink specifies; the last chunk is shorter
    than 50 bytes (an empty one is added when the text is a multiple of 50).
    NUL characters are refused (the field is a C string).
    """
    data = text.encode("utf-8", errors="replace")  # lone surrogates become "?"
    if b"\x00" in data:
        raise CodecError("STATUSTEXT cannot carry NUL characters")
    if len(data) <= STATUSTEXT_LEN:
        return [dialect.MAVLink_statustext_message(severity, data, 0, 0)]
    if not 1 <= text_id <= 0xFFFF:
        raise CodecError("a STATUSTEXT longer than 50 bytes needs text_id in 1..65535")
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    if len(chunks) > 256:
        raise CodecError(f"STATUSTEXT too long ({len(data)} bytes)")
    return [
        dialect.MAVLink_statustext_message(severity, c, text_id, i) for i, c in enumerate(chunks)
    ]


def statustext_from_messages(msgs: Sequence[Any]) -> str:
    """Text of one STATUSTEXT or of the chunks of one long text, in ``chunk_seq`` order."""
    raws = [m._text_raw.split(b"\x00", 1)[0] for m in sorted(msgs, key=lambda m: m.chunk_seq)]
    return b"".join(raws).decode("utf-8", errors="replace")


def tick_message(tick: int, late_ms: int = 0) -> Any:
    """``MAVGUARD_TICK``: the barrier marker of tick ``tick``; ``late_ms``: how late the
    sender's host started the tick (realtime), saturated at 65535 (:func:`late_field`)."""
    return dialect.MAVLink_mavguard_tick_message(_u32(tick, "tick"), late_field(late_ms))


def late_field(late_ms: int) -> int:
    """``MAVGUARD_TICK.late_ms`` of a lateness in ms: saturated at 65535, 0 if negative."""
    return min(max(int(late_ms), 0), 0xFFFF)


_TICK_CLS = dialect.MAVLink_mavguard_tick_message
_PACK_TICK = payload_packer(_TICK_CLS)
_TICK_LATE_AT = struct.calcsize(_TICK_CLS.unpacker.format[:1 + payload_items(_TICK_CLS)["late_ms"]])
"""Byte offset of ``late_ms`` in the MAVGUARD_TICK payload (after the uint32 tick)."""


def tick_late_ms(frame: bytes) -> int:
    """``late_ms`` of one whole MAVGUARD_TICK frame, read from its payload (0 where MAVLink
    2 stripped it: an on-time marker)."""
    return payload_u16(frame, _TICK_LATE_AT)


def tick_packed(tick: int, late_ms: int = 0) -> Packed:
    """:func:`tick_message`, packed (the same frame: every agent ends every tick with one)."""
    return Packed(_TICK_CLS.id, _TICK_CLS.crc_extra, tick_payload(tick, late_ms))


def tick_payload(tick: int, late_ms: int = 0) -> bytes:
    """The payload of :func:`tick_packed` (``Link.encode_payload`` of :data:`TICK_ID`,
    :data:`TICK_CRC_EXTRA`)."""
    return _PACK_TICK(_u32(tick, "tick"), late_field(late_ms))


TICK_ID: int = _TICK_CLS.id
TICK_CRC_EXTRA: int = _TICK_CLS.crc_extra


def tick_from_message(msg: Any) -> int:
    """Tick of a ``MAVGUARD_TICK`` message."""
    _expect(msg, "MAVGUARD_TICK")
    return int(msg.tick)


@dataclass(frozen=True)
class MonitorFields:
    """Decoded ``MAVGUARD_MONITOR``: one agent's monitor output for one tick.

    ``residuals`` holds ``(suspect, statistic, threshold)`` per suspect, the
    floats as the float32 values that were on the wire. ``outcome``, ``candidate``,
    ``held_source`` and ``relay_of`` as in :class:`agents.events.Report` (a disturbance
    flag read back from its wire form, :func:`report_wire`).
    """

    tick: int
    outcome: Outcome
    candidate: int
    ready: bool
    residuals: tuple[tuple[int, float, float], ...]
    held_source: bool = False
    relay_of: int = 0


def _monitor_fields(tick: int, outcome: str, candidate: int, ready: bool,
                    residuals: Sequence[tuple[int, float, float]]) -> tuple[Any, ...]:
    wire = OUTCOME_WIRE.get(outcome)
    if wire is None:
        raise CodecError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
    if len(residuals) > MAX_SUSPECTS:
        raise CodecError(f"at most {MAX_SUSPECTS} residuals per MAVGUARD_MONITOR")
    pad = MAX_SUSPECTS - len(residuals)
    suspects = [_u8(s, "suspect") for s, _, _ in residuals] + [0] * pad
    stats = [_f32(x, "statistic") for _, x, _ in residuals] + [0.0] * pad
    thresholds = [_f32(x, "threshold") for _, _, x in residuals] + [0.0] * pad
    return (_u32(tick, "tick"), wire, _u8(candidate, "candidate"),
            1 if ready else 0, len(residuals), suspects, stats, thresholds)


def monitor_message(
    tick: int,
    outcome: str,
    candidate: int,
    ready: bool,
    residuals: Sequence[tuple[int, float, float]] = (),
) -> Any:
    """``MAVGUARD_MONITOR`` from an outcome (:class:`agents.events.Outcome`) and residuals.

    Parameters
    ----------
    residuals
        At most 16 ``(suspect sysid, statistic, threshold)``; statistics beyond
        the float32 range are sent as inf.
    """
    return dialect.MAVLink_mavguard_monitor_message(
        *_monitor_fields(tick, outcome, candidate, ready, residuals))


_MONITOR_CLS = dialect.MAVLink_mavguard_monitor_message
_PACK_MONITOR = payload_packer(_MONITOR_CLS)


_MONITOR_WIRE = _MONITOR_CLS.unpacker.pack if (
    _MONITOR_CLS.unpacker.format == "<I16f16fBBBB16B" and MAX_SUSPECTS == 16) else None
"""The payload struct in wire order: tick, statistics, thresholds, outcome, candidate,
ready, count, suspects (:func:`monitor_packed` fills it directly)."""
_NO_FLOATS = (0.0,) * MAX_SUSPECTS
_NO_SUSPECTS = (0,) * MAX_SUSPECTS


def monitor_packed(tick: int, outcome: str, candidate: int, ready: bool,
                   residuals: Sequence[tuple[int, float, float]] = ()) -> Packed:
    """:func:`monitor_message`, packed (the same frame, fewer steps: sent every tick).

    Fields already in their wire ranges (the usual report: suspects and candidate
    uint8, statistics and thresholds within float32, NaN included) go straight into the
    payload struct; anything else takes :func:`monitor_message`'s checks, which saturate
    or raise as documented there."""
    wire = OUTCOME_WIRE.get(outcome)
    n = len(residuals)
    if wire is not None and n <= MAX_SUSPECTS and _MONITOR_WIRE is not None:
        try:
            suspects = [int(s) for s, _, _ in residuals]
            stats = [float(x) for _, x, _ in residuals]
            thresholds = [float(x) for _, _, x in residuals]
            tick_u32, candidate_u8 = int(tick), int(candidate)
            plain = (0 <= tick_u32 <= 0xFFFFFFFF and 0 <= candidate_u8 <= 0xFF
                     and (not n or (min(suspects) >= 0 and max(suspects) <= 0xFF
                                    and max(stats) <= _FLT_MAX and min(stats) >= -_FLT_MAX
                                    and max(thresholds) <= _FLT_MAX
                                    and min(thresholds) >= -_FLT_MAX)))
        except Exception:  # the checks below raise what they raise
            plain = False
        if plain:  # (a NaN never hides a value out of range from max or min)
            pad = MAX_SUSPECTS - n
            return Packed(_MONITOR_CLS.id, _MONITOR_CLS.crc_extra, _MONITOR_WIRE(
                tick_u32, *stats, *_NO_FLOATS[:pad], *thresholds, *_NO_FLOATS[:pad], wire,
                candidate_u8, 1 if ready else 0, n, *suspects, *_NO_SUSPECTS[:pad]))
    return Packed(_MONITOR_CLS.id, _MONITOR_CLS.crc_extra,
                  _PACK_MONITOR(*_monitor_fields(tick, outcome, candidate, ready, residuals)))


def _monitor_count(msg: Any) -> int:
    """The residual count of a ``MAVGUARD_MONITOR``, checked with its outcome; raises
    :class:`CodecError` for another message or out-of-range fields."""
    _expect(msg, "MAVGUARD_MONITOR")
    n = msg.count
    if (msg.outcome >= len(OUTCOMES) or n > MAX_SUSPECTS or n > len(msg.suspects)
            or n > len(msg.statistics) or n > len(msg.thresholds)):
        raise CodecError(f"MAVGUARD_MONITOR out of range: outcome={msg.outcome} count={n}")
    return n


_WARMING, _ISOLATED, _AMBIGUOUS = Outcome.WARMING, Outcome.ISOLATED, Outcome.AMBIGUOUS


def report_wire(report: Report) -> tuple[Outcome, int]:
    """The ``(outcome, candidate)`` fields ``report`` goes on the wire with: its verdict, or
    its disturbance flag (``MAVGUARD_MONITOR`` has no field for one): ``held_source`` as
    ``ISOLATED`` naming the sender, ``relay_of`` as ``AMBIGUOUS`` naming the source. The
    receiver reads them back (:func:`report_from_message`): a verdict never has these
    forms (an agent isolates a neighbour, never itself; an ambiguous verdict names
    nobody)."""
    if report.held_source:
        return _ISOLATED, report.sender
    if report.relay_of:
        return _AMBIGUOUS, report.relay_of
    return report.outcome, report.candidate


def _is_flag(sender: int, outcome: Outcome, candidate: int) -> bool:
    """Whether the wire fields ``(outcome, candidate)`` from ``sender`` are the form of a
    disturbance flag (:func:`report_wire`)."""
    return candidate != 0 and (outcome is _AMBIGUOUS or (outcome is _ISOLATED
                                                         and candidate == sender))


def monitor_from_message(msg: Any, sender: int | None = None) -> MonitorFields:
    """Decode a ``MAVGUARD_MONITOR`` of ``sender`` (default: the frame's system id); raises
    :class:`CodecError` on out-of-range fields."""
    n = _monitor_count(msg)
    residuals = tuple(zip(map(int, msg.suspects[:n]), map(float, msg.statistics[:n]),
                          map(float, msg.thresholds[:n]), strict=True))
    outcome, candidate = OUTCOMES[msg.outcome], int(msg.candidate)
    if _is_flag(msg.get_srcSystem() if sender is None else sender, outcome, candidate):
        held = outcome is _ISOLATED
        return MonitorFields(int(msg.tick), _WARMING, 0, bool(msg.ready), residuals,
                             held, 0 if held else candidate)
    return MonitorFields(int(msg.tick), outcome, candidate, bool(msg.ready), residuals)


def report_from_message(sender: int, msg: Any) -> Report:
    """The :class:`agents.events.Report` of a ``MAVGUARD_MONITOR`` from ``sender``.

    The same object (fields, types, residual order) as building it from
    :func:`monitor_from_message` (``Report(sender, info.tick, info.outcome,
    info.candidate, info.ready, tuple(Residual(*r) for r in info.residuals),
    info.held_source, info.relay_of)``), in one step for the receive path; raises
    :class:`CodecError` where that one does.
    """
    n = _monitor_count(msg)
    residuals = tuple(map(new_residual, map(int, msg.suspects[:n]),
                          map(float, msg.statistics[:n]), map(float, msg.thresholds[:n])))
    return _report(sender, int(msg.tick), OUTCOMES[msg.outcome], int(msg.candidate),
                   bool(msg.ready), residuals)


def _report(sender: int, tick: int, outcome: Outcome, candidate: int, ready: bool,
            residuals: tuple[Any, ...]) -> Report:
    """The Report of a decoded ``MAVGUARD_MONITOR`` (a message's or a payload's): a
    disturbance flag in its candidate (:func:`_is_flag`) becomes the report's
    ``held_source`` / ``relay_of``."""
    if candidate and _is_flag(sender, outcome, candidate):
        held = outcome is _ISOLATED
        return new_report(sender, tick, _WARMING, 0, ready, residuals, held,
                          0 if held else candidate)
    return new_report(sender, tick, outcome, candidate, ready, residuals)


_MONITOR_AT = payload_items(_MONITOR_CLS)
(_M_TICK, _M_OUTCOME, _M_CANDIDATE, _M_READY, _M_COUNT, _M_SUSPECTS, _M_STATISTICS,
 _M_THRESHOLDS) = (_MONITOR_AT[name] for name in _MONITOR_CLS.fieldnames)
_MONITOR_PAYLOAD = payload_reader(_MONITOR_CLS)
_M_ARRAY = min(_MONITOR_CLS.array_lengths[o] for o in (_MONITOR_CLS.orders[5],
                                                       _MONITOR_CLS.orders[6],
                                                       _MONITOR_CLS.orders[7]))


def report_from_frame(sender: int, frame: bytes) -> Report:
    """:func:`report_from_message` of one whole, checked ``MAVGUARD_MONITOR`` frame, read
    straight from the payload: the same Report (fields, types, residual order) and the
    same :class:`CodecError` on out-of-range fields."""
    t = _MONITOR_PAYLOAD(frame)
    n = t[_M_COUNT]
    if t[_M_OUTCOME] >= len(OUTCOMES) or n > MAX_SUSPECTS or n > _M_ARRAY:
        raise CodecError(f"MAVGUARD_MONITOR out of range: outcome={t[_M_OUTCOME]} count={n}")
    residuals = tuple(map(new_residual, t[_M_SUSPECTS:_M_SUSPECTS + n],
                          t[_M_STATISTICS:_M_STATISTICS + n],
                          t[_M_THRESHOLDS:_M_THRESHOLDS + n]))
    return _report(sender, t[_M_TICK], OUTCOMES[t[_M_OUTCOME]], t[_M_CANDIDATE],
                   bool(t[_M_READY]), residuals)


@dataclass(frozen=True)
class AccusationInfo:
    """Decoded ``MAVGUARD_ACCUSATION``; ``cls`` is a name of :data:`ATTACK_CLASSES`."""

    tick: int
    accuser: int
    suspect: int
    cls: str


def accusation_message(tick: int, accuser: int, suspect: int, cls: str) -> Any:
    """``MAVGUARD_ACCUSATION``: ``accuser`` isolated ``suspect`` (class ``cls``) at ``tick``."""
    if cls not in ATTACK_CLASSES:
        raise CodecError(f"cls must be one of {ATTACK_CLASSES}, got {cls!r}")
    return dialect.MAVLink_mavguard_accusation_message(
        _u32(tick, "tick"),
        _u8(accuser, "accuser"),
        _u8(suspect, "suspect"),
        ATTACK_CLASSES.index(cls),
    )


def accusation_from_message(msg: Any) -> AccusationInfo:
    """Decode a ``MAVGUARD_ACCUSATION``."""
    _expect(msg, "MAVGUARD_ACCUSATION")
    if msg.cls >= len(ATTACK_CLASSES):
        raise CodecError(f"MAVGUARD_ACCUSATION cls out of range: {msg.cls}")
    return AccusationInfo(
        int(msg.tick), int(msg.accuser), int(msg.suspect), ATTACK_CLASSES[msg.cls]
    )


@dataclass(frozen=True)
class GraphInfo:
    """Decoded ``MAVGUARD_GRAPH``: ``removed`` left the graph; ``count`` removed so far."""

    tick: int
    removed: int
    count: int


def graph_message(tick: int, removed: int, count: int) -> Any:
    """``MAVGUARD_GRAPH``: the sender removed node ``removed`` (``count`` removed so far)."""
    return dialect.MAVLink_mavguard_graph_message(
        _u32(tick, "tick"), _u8(removed, "removed"), _u8(count, "count")
    )


def graph_from_message(msg: Any) -> GraphInfo:
    """Decode a ``MAVGUARD_GRAPH``."""
    _expect(msg, "MAVGUARD_GRAPH")
    return GraphInfo(int(msg.tick), int(msg.removed), int(msg.count))


@dataclass(frozen=True)
class HeldInfo:
    """Decoded ``MAVGUARD_HELD``: ``du`` (axes,) is the command the sender applied in tick
    ``tick`` minus the one its neighbours' tick-``tick`` states give (m/s^2)."""

    tick: int
    du: tuple[float, ...]


def held_message(tick: int, du: Sequence[float]) -> Any:
    """``MAVGUARD_HELD`` for tick ``tick``; ``du`` has 2 or 3 entries (sent as float32)."""
    return dialect.MAVLink_mavguard_held_message(*_du_fields(tick, du))


def held_from_message(msg: Any, axes: int) -> HeldInfo:
    """Decode a ``MAVGUARD_HELD`` into ``axes`` components."""
    return HeldInfo(*_du_of(msg, "MAVGUARD_HELD", axes))


_HELD_CLS = dialect.MAVLink_mavguard_held_message
_HELD_PAYLOAD = payload_reader(_HELD_CLS)
_HELD_FIELDS = operator.itemgetter(*(payload_items(_HELD_CLS)[name]
                                     for name in ("tick", "ax", "ay", "az")))


def held_from_frame(frame: bytes) -> HeldInfo:
    """:func:`held_from_message` of one whole, checked ``MAVGUARD_HELD`` frame, read
    straight from the payload, all three components (the caller takes its ``axes``): the
    same floats and the same :class:`CodecError` on a non-finite one."""
    tick, ax, ay, az = _HELD_FIELDS(_HELD_PAYLOAD(frame))
    return HeldInfo(*_du_checked("MAVGUARD_HELD", tick, ax, ay, az, 3))


def _du_fields(tick: int, du: Sequence[float]) -> tuple[int, float, float, float]:
    """``(tick, ax, ay, az)`` of a command difference message (MAVGUARD_HELD,
    MAVGUARD_SATURATION): ``du`` of 2 or 3 entries, as float32."""
    vals = [_f32(v, "du") for v in du]
    if len(vals) not in (2, 3):
        raise CodecError(f"du must have 2 or 3 entries, got {len(vals)}")
    return _u32(tick, "tick"), vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0


def _du_of(msg: Any, kind: str, axes: int) -> tuple[int, tuple[float, ...]]:
    """``(tick, du[:axes])`` of a command difference message ``kind``; raises
    :class:`CodecError` for another message or a non-finite field."""
    _expect(msg, kind)
    return _du_checked(kind, msg.tick, msg.ax, msg.ay, msg.az, axes)


def _du_checked(kind: str, tick: Any, ax: Any, ay: Any, az: Any,
                axes: int) -> tuple[int, tuple[float, ...]]:
    """``(tick, du[:axes])`` of a command difference message's fields (a message's or a
    payload's); raises :class:`CodecError` for a non-finite one."""
    du = (float(ax), float(ay), float(az))
    if not all(map(math.isfinite, du)):
        raise CodecError(f"{kind} with a non-finite field: {du}")
    return int(tick), du[:axes]


@dataclass(frozen=True)
class SaturationInfo:
    """Decoded ``MAVGUARD_SATURATION``: ``du`` (axes,) is the command the sender's vehicle
    applied in tick ``tick`` (limited to ``max_accel``) minus the one it computed (m/s^2)."""

    tick: int
    du: tuple[float, ...]


def saturation_message(tick: int, du: Sequence[float]) -> Any:
    """``MAVGUARD_SATURATION`` for tick ``tick``; ``du`` has 2 or 3 entries (float32)."""
    return dialect.MAVLink_mavguard_saturation_message(*_du_fields(tick, du))


def saturation_from_message(msg: Any, axes: int) -> SaturationInfo:
    """Decode a ``MAVGUARD_SATURATION`` into ``axes`` components."""
    return SaturationInfo(*_du_of(msg, "MAVGUARD_SATURATION", axes))


def _expect(msg: Any, name: str) -> None:
    if msg.get_type() != name:
        raise CodecError(f"expected {name}, got {msg.get_type()}")


def _u8(value: int, name: str) -> int:
    if not 0 <= int(value) <= 0xFF:
        raise CodecError(f"{name} must fit uint8, got {value!r}")
    return int(value)


def _u32(value: int, name: str) -> int:
    if not 0 <= int(value) <= 0xFFFFFFFF:
        raise CodecError(f"{name} must fit uint32, got {value!r}")
    return int(value)
