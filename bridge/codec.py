"""MAVLink 2 codec of mavguard: the ``mavguard`` dialect, message helpers and framing.

Everything here is pure (no socket, no clock). Three layers:

* **Message helpers** build and read the messages an agent sends:
  ``LOCAL_POSITION_NED`` (state), ``HEARTBEAT``, ``STATUSTEXT`` and our own
  ``MAVGUARD_TICK``/``MONITOR``/``ACCUSATION``/``GRAPH`` (dialect
  ``bridge/dialect/mavguard.xml``, ids 43000-43003).
* **Frame level**: :func:`frame_crc`, :func:`decode_frame` (one frame, CRC
  checked, signature not checked), :func:`parse_frames` (split any byte string
  into frames and junk, for tools).
* **Framing scanner** :class:`FrameScanner`: incremental, accepts arbitrary
  chunking and concatenation, resynchronises after garbage. The sans-IO
  :class:`bridge.link.Link` is built on it.

Wire layout of a MAVLink 2 frame (all little-endian)::

    0   STX 0xFD
    1   payload length (0..255, trailing zero bytes stripped)
    2   incompat_flags (bit 0: signed)
    3   compat_flags
    4   seq
    5   sysid
    6   compid
    7-9 msgid (24 bit)
    10  payload
    +0  CRC-16/MCRF4XX over bytes 1..end of payload, then crc_extra(msgid)
    +2  signature block (13 bytes, only when signed): link_id, 48-bit timestamp, 6-byte signature

Time conventions (docs/design.md): tick ``k`` is sent as
``time_boot_ms = ms_from_tick(k, rate_hz)`` and read back with
:func:`tick_from_ms`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from operator import itemgetter
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.errors import CodecError
from bridge.dialect import mavguard as dialect

MAVLink = dialect.MAVLink
MAVLinkMessage = dialect.MAVLink_message

STX = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAX_PAYLOAD_LEN = 255
MAX_FRAME_LEN = HEADER_LEN + MAX_PAYLOAD_LEN + CRC_LEN + SIGNATURE_LEN
MAX_SUSPECTS = 16
"""Residual entries a MAVGUARD_MONITOR message carries."""
STATUSTEXT_LEN = 50
MAX_RATE_HZ = 1000.0
"""Highest rate at which ``time_boot_ms`` (1 ms resolution) still identifies the tick."""

OUTCOMES: tuple[str, ...] = ("warming", "none", "isolated", "outside", "ambiguous")
"""Monitor outcomes; the index is the MAVGUARD_OUTCOME enum value."""
ATTACK_CLASSES: tuple[str, ...] = ("unknown", "node", "comm")
"""Attack classes; the index is the MAVGUARD_ATTACK_CLASS enum value."""

_FLT_MAX = float(np.finfo(np.float32).max)
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_crc16 = dialect.mcrf4xx  # fastcrc's CRC-16/MCRF4XX (the MAVLink X.25 CRC), or None
_CRC_INIT = 0xFFFF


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
    """One pymavlink ``MAVLink`` object (our dialect, no file) for one sender."""
    if not (1 <= sysid <= 255 and 0 <= compid <= 255):
        raise CodecError(f"sysid must be 1..255 and compid 0..255, got {sysid}, {compid}")
    return MAVLink(None, sysid, compid)


def _f32(value: float, name: str) -> float:
    """A float that packs as float32: overflow saturates to +-inf, like a C cast."""
    v = float(value)
    if abs(v) > _FLT_MAX and math.isfinite(v):
        return math.copysign(math.inf, v)
    return v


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
    if axes not in (2, 3):
        raise CodecError(f"axes must be 2 or 3, got {axes!r}")
    s = np.asarray(state, dtype=np.float64)
    if s.shape != (2 * axes,):
        raise CodecError(f"state must have shape ({2 * axes},), got {s.shape}")
    vals = [_f32(v, "state") for v in s.tolist()]
    z, vz = (vals[4], vals[5]) if axes == 3 else (0.0, 0.0)
    ms = ms_from_tick(tick, rate_hz)
    if not 0 <= ms <= 0xFFFFFFFF:
        raise CodecError(f"tick {tick} does not fit time_boot_ms (uint32)")
    return dialect.MAVLink_local_position_ned_message(ms, vals[0], vals[2], z, vals[1], vals[3], vz)


def state_from_message(msg: Any, axes: int) -> NDArray[np.float64]:
    """Agent state ``(2 * axes,)`` (float64 of the float32s) from a ``LOCAL_POSITION_NED``."""
    if msg.get_type() != "LOCAL_POSITION_NED":
        raise CodecError(f"expected LOCAL_POSITION_NED, got {msg.get_type()}")
    if axes == 2:
        return np.array([msg.x, msg.vx, msg.y, msg.vy], dtype=np.float64)
    if axes == 3:
        return np.array([msg.x, msg.vx, msg.y, msg.vy, msg.z, msg.vz], dtype=np.float64)
    raise CodecError(f"axes must be 2 or 3, got {axes!r}")


def heartbeat_message(system_status: int = dialect.MAV_STATE_ACTIVE) -> Any:
    """``HEARTBEAT`` of a quadrotor with a generic autopilot (sent once a second)."""
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_GENERIC, 0, 0, system_status, 3
    )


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


def tick_message(tick: int) -> Any:
    """``MAVGUARD_TICK``: the lockstep barrier marker of tick ``tick``."""
    return dialect.MAVLink_mavguard_tick_message(_u32(tick, "tick"))


def tick_from_message(msg: Any) -> int:
    """Tick of a ``MAVGUARD_TICK`` message."""
    _expect(msg, "MAVGUARD_TICK")
    return int(msg.tick)


@dataclass(frozen=True)
class MonitorReport:
    """Decoded ``MAVGUARD_MONITOR``: one agent's monitor output for one tick.

    ``residuals`` holds ``(suspect, statistic, threshold)`` per suspect, the
    floats as the float32 values that were on the wire.
    """

    tick: int
    outcome: str
    candidate: int
    ready: bool
    residuals: tuple[tuple[int, float, float], ...]


def monitor_message(
    tick: int,
    outcome: str,
    candidate: int,
    ready: bool,
    residuals: Sequence[tuple[int, float, float]] = (),
) -> Any:
    """``MAVGUARD_MONITOR`` from an outcome name (see :data:`OUTCOMES`) and residuals.

    Parameters
    ----------
    residuals
        At most 16 ``(suspect sysid, statistic, threshold)``; statistics beyond
        the float32 range are sent as inf.
    """
    if outcome not in OUTCOMES:
        raise CodecError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
    if len(residuals) > MAX_SUSPECTS:
        raise CodecError(f"at most {MAX_SUSPECTS} residuals per MAVGUARD_MONITOR")
    pad = MAX_SUSPECTS - len(residuals)
    suspects = [_u8(s, "suspect") for s, _, _ in residuals] + [0] * pad
    stats = [_f32(x, "statistic") for _, x, _ in residuals] + [0.0] * pad
    thresholds = [_f32(x, "threshold") for _, _, x in residuals] + [0.0] * pad
    return dialect.MAVLink_mavguard_monitor_message(
        _u32(tick, "tick"),
        OUTCOMES.index(outcome),
        _u8(candidate, "candidate"),
        1 if ready else 0,
        len(residuals),
        suspects,
        stats,
        thresholds,
    )


def monitor_from_message(msg: Any) -> MonitorReport:
    """Decode a ``MAVGUARD_MONITOR``; raises :class:`CodecError` on out-of-range fields."""
    _expect(msg, "MAVGUARD_MONITOR")
    if msg.outcome >= len(OUTCOMES) or msg.count > MAX_SUSPECTS:
        raise CodecError(f"MAVGUARD_MONITOR out of range: outcome={msg.outcome} count={msg.count}")
    n = msg.count
    residuals = tuple(
        (int(msg.suspects[i]), float(msg.statistics[i]), float(msg.thresholds[i])) for i in range(n)
    )
    return MonitorReport(
        int(msg.tick), OUTCOMES[msg.outcome], int(msg.candidate), bool(msg.ready), residuals
    )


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


# ------------------------------------------------------------------ frame level


def crc_extra(msgid: int) -> int | None:
    """CRC extra byte of ``msgid`` in our dialect, None for an unknown id."""
    cls = dialect.mavlink_map.get(msgid)
    return None if cls is None else int(cls.crc_extra)


if _crc16 is not None:
    _crc_fn = _crc16

    def _crc_of(data: bytes | bytearray | memoryview, extra: int) -> int:
        return int(_crc_fn(bytes([extra]), _crc_fn(bytes(data), _CRC_INIT)))

else:  # pragma: no cover - fastcrc is a pymavlink dependency

    def _crc_of(data: bytes | bytearray | memoryview, extra: int) -> int:
        c = dialect.x25crc(bytes(data))
        c.accumulate(bytes([extra]))
        return int(c.crc)


def frame_crc(header_and_payload: bytes | bytearray | memoryview, extra: int) -> int:
    """MAVLink CRC of a frame: over bytes 1..end of payload, then ``extra``.

    ``header_and_payload`` starts with the STX byte (which the CRC skips).
    """
    return _crc_of(memoryview(header_and_payload)[1:], extra)


def _make_decoder(cls: Any) -> Callable[[bytes], Any]:
    """Payload bytes -> message object of ``cls`` (the logic of pymavlink's MAVLink.decode)."""
    unpacker = cls.unpacker
    size = unpacker.size
    orders, lengths = list(cls.orders), list(cls.lengths)
    if sum(lengths) == len(lengths):
        getter = itemgetter(*orders)
        single = len(orders) == 1

        def take(t: tuple[Any, ...]) -> list[Any]:
            return [getter(t)] if single else list(getter(t))

    else:
        starts = [sum(lengths[:o]) for o in range(len(lengths))]
        spec = [(starts[o], lengths[o]) for o in orders]

        def take(t: tuple[Any, ...]) -> list[Any]:
            out: list[Any] = []
            for start, n in spec:
                f = t[start]
                out.append(f if n == 1 or isinstance(f, bytes) else list(t[start : start + n]))
            return out

    has_bytes = any("s" in c for c in unpacker.format)

    def decode(payload: bytes) -> Any:
        n = len(payload)
        if n < size:
            payload = payload + bytes(size - n)
        elif n > size:
            payload = payload[:size]
        args = take(unpacker.unpack(payload))
        if has_bytes:
            args = [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]
        return cls(*args)

    return decode


_DECODERS: dict[int, Callable[[bytes], Any]] = {
    msgid: _make_decoder(cls) for msgid, cls in dialect.mavlink_map.items()
}
_CRC_EXTRA: dict[int, int] = {
    msgid: int(cls.crc_extra) for msgid, cls in dialect.mavlink_map.items()
}


def decode_payload(
    raw: bytes, plen: int, flags: int, seq: int, sysid: int, compid: int, msgid: int
) -> Any:
    """Message object from a complete, CRC-checked frame ``raw`` (header fields given).

    Raises whatever the generated constructor raises on nonsense fields; callers
    that must not raise (:class:`bridge.link.Link`) catch it.
    """
    payload = raw[HEADER_LEN : HEADER_LEN + plen]
    m = _DECODERS[msgid](payload)
    signed = bool(flags & IFLAG_SIGNED)
    m._header = dialect.MAVLink_header(msgid, flags, raw[3], plen, seq, sysid, compid)
    m._msgbuf = bytearray(raw)
    m._payload = payload
    m._crc = _CRC.unpack_from(raw, HEADER_LEN + plen)[0]
    if signed:
        m._link_id = raw[HEADER_LEN + plen + CRC_LEN]
    return m


class FrameStatus(IntEnum):
    """What the scanner found at a position of the byte stream."""

    VALID = 0
    """Complete frame, known message id, CRC correct (signature not checked here)."""
    BAD_CRC = 1
    """Complete frame of a known message id whose CRC is wrong."""
    UNKNOWN = 2
    """Complete frame of a message id not in the dialect (CRC cannot be checked)."""
    JUNK = 3
    """Bytes that are not a frame: garbage, a truncated frame, bad incompat flags."""


class Scanned(NamedTuple):
    """One item of a scanned byte stream; header fields are 0 for JUNK."""

    status: FrameStatus
    raw: bytes
    msgid: int = 0
    sysid: int = 0
    compid: int = 0
    seq: int = 0
    flags: int = 0
    plen: int = 0

    @property
    def signed(self) -> bool:
        """True when the frame carries a signature block (it is not verified here)."""
        return bool(self.flags & IFLAG_SIGNED)


_INCOMPLETE = -1
_NOT_A_FRAME = -2


def _probe(buf: bytes | bytearray, i: int, n: int) -> tuple[int, int]:
    """Classify the candidate frame at ``buf[i]`` (an STX): (status or sentinel, total length)."""
    if n - i < HEADER_LEN:
        return _INCOMPLETE, 0
    flags = buf[i + 2]
    if flags & ~IFLAG_SIGNED:
        return _NOT_A_FRAME, 0
    plen = buf[i + 1]
    total = HEADER_LEN + plen + CRC_LEN + (SIGNATURE_LEN if flags else 0)
    if n - i < total:
        return _INCOMPLETE, total
    msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
    extra = _CRC_EXTRA.get(msgid)
    if extra is None:
        return FrameStatus.UNKNOWN, total
    end = i + HEADER_LEN + plen
    crc = buf[end] | (buf[end + 1] << 8)
    if _crc_of(memoryview(buf)[i + 1 : end], extra) != crc:
        return FrameStatus.BAD_CRC, total
    return FrameStatus.VALID, total


def _valid_inside(buf: bytes | bytearray, lo: int, hi: int, n: int) -> tuple[int, bool]:
    """First j in (lo, hi) where a VALID frame starts: (j or -1, any candidate still incomplete)."""
    j = buf.find(STX, lo + 1, hi)
    incomplete = False
    while j != -1:
        status, _ = _probe(buf, j, n)
        if status == FrameStatus.VALID:
            return j, incomplete
        if status == _INCOMPLETE:
            incomplete = True
        j = buf.find(STX, j + 1, hi)
    return -1, incomplete


def _make_item(status: FrameStatus, buf: bytes | bytearray, i: int, total: int) -> Scanned:
    raw = bytes(buf[i : i + total])
    seq, sysid, compid = raw[4], raw[5], raw[6]
    msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
    return Scanned(status, raw, msgid, sysid, compid, seq, raw[2], raw[1])


def scan(buf: bytes | bytearray, final: bool) -> tuple[list[Scanned], int]:
    """Split ``buf`` into frames and junk.

    Returns the items and the number of bytes consumed; when ``final`` is
    False an incomplete frame at the end is left unconsumed (feed it again
    with more bytes). Resynchronisation: a candidate that fails (bad CRC,
    unknown id) is a frame only if no valid frame starts inside it; a
    truncated frame followed by a valid one is junk up to that frame; an
    incomplete candidate followed by a complete valid frame is junk too (so a
    forged length byte cannot hold back a genuine sender).
    """
    items: list[Scanned] = []
    n = len(buf)
    pos = 0
    junk = -1  # start of pending junk bytes, -1 for none
    while pos < n:
        i = buf.find(STX, pos)
        if i == -1:
            if junk < 0:
                junk = pos
            pos = n
            break
        if i > pos and junk < 0:
            junk = pos
        status, total = _probe(buf, i, n)
        if status == FrameStatus.VALID:
            if junk >= 0:
                items.append(Scanned(FrameStatus.JUNK, bytes(buf[junk:i])))
                junk = -1
            items.append(_make_item(FrameStatus.VALID, buf, i, total))
            pos = i + total
            continue
        if status == _NOT_A_FRAME:
            if junk < 0:
                junk = i
            pos = i + 1
            continue
        if status == _INCOMPLETE:
            j, _ = _valid_inside(buf, i, n, n)
            if j != -1:
                if junk < 0:
                    junk = i
                pos = j
                continue
            if final:
                if junk < 0:
                    junk = i
                pos = n
                break
            pos = i
            break
        # BAD_CRC or UNKNOWN: a frame unless a valid frame starts inside it
        j, incomplete = _valid_inside(buf, i, i + total, n)
        if j != -1:
            if junk < 0:
                junk = i
            pos = j
            continue
        if incomplete and not final and _valid_inside(buf, i + total - 1, n, n)[0] == -1:
            # a candidate inside may still become a frame; unless a valid frame already
            # follows this one (then this one is the frame), wait for more bytes
            pos = i
            break
        if junk >= 0:
            items.append(Scanned(FrameStatus.JUNK, bytes(buf[junk:i])))
            junk = -1
        items.append(_make_item(FrameStatus(status), buf, i, total))
        pos = i + total
    if junk >= 0:
        items.append(Scanned(FrameStatus.JUNK, bytes(buf[junk:pos])))
    return items, pos


class FrameScanner:
    """Incremental framing over a byte stream delivered in arbitrary chunks.

    Keeps at most one incomplete frame (< 280 bytes) between calls.
    """

    __slots__ = ("_buf",)

    def __init__(self) -> None:
        self._buf = b""

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a frame not complete yet."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Scanned]:
        """Scan ``data`` appended to what was held back; returns the items found."""
        buf = self._buf + bytes(data) if self._buf else data
        if not isinstance(buf, bytes | bytearray):
            buf = bytes(buf)
        items, used = scan(buf, final=False)
        self._buf = bytes(buf[used:])
        return items

    def flush(self) -> list[Scanned]:
        """End of stream: whatever is held back becomes JUNK (or frames)."""
        buf, self._buf = self._buf, b""
        return scan(buf, final=True)[0] if buf else []


def parse_frames(data: bytes | bytearray) -> list[Scanned]:
    """All frames and junk of a complete byte string (tools, captures, attack stages)."""
    return scan(data, final=True)[0]


def decode_frame(raw: bytes | bytearray) -> Any:
    """The message of exactly one complete frame; CRC checked, signature NOT checked.

    Raises
    ------
    CodecError
        If ``raw`` is not exactly one valid frame of the dialect.
    """
    raw = bytes(raw)
    status, total = _probe(raw, 0, len(raw)) if raw[:1] == bytes([STX]) else (_NOT_A_FRAME, 0)
    if status != FrameStatus.VALID or total != len(raw):
        reason = {
            FrameStatus.BAD_CRC: "bad CRC",
            FrameStatus.UNKNOWN: "unknown message id",
            _INCOMPLETE: "truncated",
        }.get(status, "not a MAVLink 2 frame")
        if status == FrameStatus.VALID:
            reason = f"{len(raw) - total} trailing bytes"
        raise CodecError(f"cannot decode frame: {reason}")
    try:
        return decode_payload(
            raw, raw[1], raw[2], raw[4], raw[5], raw[6], raw[7] | (raw[8] << 8) | (raw[9] << 16)
        )
    except Exception as exc:  # nonsense field values in a CRC-valid frame
        raise CodecError(f"cannot decode frame: {exc}") from exc


def pack_header(plen: int, flags: int, seq: int, sysid: int, compid: int, msgid: int) -> bytes:
    """The 10-byte MAVLink 2 header."""
    return _HEADER.pack(STX, plen, flags, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
