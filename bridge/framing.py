"""MAVLink 2 framing of mavguard: frame CRC, one-frame decoder and the frame scanner.

Everything here is pure (no socket, no clock). Two layers:

* **Frame level**: :func:`frame_crc`, :func:`decode_frame` (one frame, CRC
  checked, signature not checked), :func:`parse_frames` (split any byte string
  into frames and junk, for tools), :func:`whole_frame` (is this chunk exactly one
  valid frame: the receive fast path).
* **Frame peeks** (no CRC check): :func:`frame_sysid`, :func:`frame_msgid`,
  :func:`frame_signed`, :func:`payload_u32`, and the frames of one transport message,
  :func:`split_frames` and :func:`split_tagged` (each with its sysid and msgid: the
  runtime's receive loop); of many frames at once, :func:`header_arrays` (replay).
* **MAVLink 1 too**, for an attacker on the wire of foreign tools
  (:mod:`attacks.mavframe`): :func:`frame_length`, :func:`sysid_v1v2`,
  :func:`compid_v1v2`, :func:`msgid_v1v2`, :func:`checked_payload`, :func:`reheader`,
  :func:`with_crc`, ``split_frames(v1=True)``.
* **Decoders** :data:`DECODERS`, :data:`VIEW_DECODERS` (a frame's payload to its message
  or :class:`bridge.payload.MessageView`; the payload side itself, views and packers,
  is :mod:`bridge.payload`).
* **Framing scanner** :class:`FrameScanner`: incremental, accepts arbitrary
  chunking and concatenation, resynchronises after garbage. The sans-IO
  :class:`bridge.link.Link` is built on it.

The message helpers (building and reading the messages an agent sends) live
in :mod:`bridge.codec`, which re-exports every public name of this module.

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
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from enum import IntEnum
from operator import itemgetter
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.errors import CodecError
from bridge.dialect import core as dialect
from bridge.dialect.table import CRC_EXTRA
from bridge.payload import plain_template, view_class

__all__ = [
    "CRC_LEN",
    "DECODERS",
    "HEADER_LEN",
    "HEADER_LEN_V1",
    "IFLAG_SIGNED",
    "MAX_FRAME_LEN",
    "MIN_FRAME",
    "MAX_PAYLOAD_LEN",
    "SIGNATURE_LEN",
    "STX",
    "STX_V1",
    "VIEW_DECODERS",
    "FrameScanner",
    "FrameStatus",
    "Scanned",
    "crc16",
    "crc_extra",
    "decode_frame",
    "decode_payload",
    "checked_payload",
    "compid_v1v2",
    "frame_crc",
    "frame_length",
    "frame_msgid",
    "frame_signed",
    "frames_with",
    "frame_sysid",
    "header_arrays",
    "msgid_v1v2",
    "reheader",
    "sysid_v1v2",
    "with_crc",
    "pack_header",
    "parse_frames",
    "payload_u32",
    "payload_items",
    "payload_reader",
    "scan",
    "split_frames",
    "split_tagged",
    "whole_frame",
]

STX = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAX_PAYLOAD_LEN = 255
MAX_FRAME_LEN = HEADER_LEN + MAX_PAYLOAD_LEN + CRC_LEN + SIGNATURE_LEN
MIN_FRAME = HEADER_LEN + CRC_LEN
"""The shortest MAVLink 2 frame: header and CRC, empty payload."""
STX_V1 = 0xFE
"""The first byte of a MAVLink 1 frame: ``0xFE len seq sysid compid msgid payload[len]
crc[2]``, no flags and no signature, the CRC as MAVLink 2's. mavguard sends MAVLink 2 only
and its link rejects MAVLink 1; foreign tools send it, and an attacker on the wire edits
both (:mod:`attacks.mavframe`)."""
HEADER_LEN_V1 = 6

_HEADER = struct.Struct("<BBBBBBBHB")
_crc16 = dialect.mcrf4xx  # fastcrc's CRC-16/MCRF4XX (the MAVLink X.25 CRC), or None
_CRC_INIT = 0xFFFF


# ------------------------------------------------------------------ frame level


def crc_extra(msgid: int) -> int | None:
    """CRC extra byte of ``msgid`` in our dialect, None for an unknown id."""
    return CRC_EXTRA.get(msgid)


def message_class(msgid: int) -> Any:
    """The dialect's class of ``msgid``: from ``bridge.dialect.core`` (what a host sends
    and takes on its swarm path), else from the whole dialect, imported on first use (a
    ground station's messages, a stranger's). KeyError for an id not in the dialect."""
    cls: Any = dialect.mavlink_map.get(msgid)
    if cls is None:
        from bridge.dialect import mavguard  # 4.4 MB more than core: only when needed

        cls = mavguard.mavlink_map[msgid]
    return cls


if _crc16 is not None:
    _crc_fn = _crc16

    def _crc_of(data: bytes | bytearray | memoryview, extra: int) -> int:
        return int(_crc_fn(bytes([extra]), _crc_fn(bytes(data), _CRC_INIT)))

    crc16: Callable[[bytes], int] = _crc_fn
    """CRC-16/MCRF4XX of ``data`` from the MAVLink initial value (fastcrc starts there;
    an int): the frame CRC before its crc_extra byte, for builders of frames."""

else:  # pragma: no cover - fastcrc is a pymavlink dependency

    def _crc_of(data: bytes | bytearray | memoryview, extra: int) -> int:
        c = dialect.x25crc(bytes(data))
        c.accumulate(bytes([extra]))
        return int(c.crc)

    def crc16(data: bytes) -> int:
        return int(dialect.x25crc(data).crc)


def frame_crc(header_and_payload: bytes | bytearray | memoryview, extra: int) -> int:
    """MAVLink CRC of a frame: over bytes 1..end of payload, then ``extra``.

    ``header_and_payload`` starts with the STX byte (which the CRC skips).
    """
    return _crc_of(memoryview(header_and_payload)[1:], extra)


_Decoder = Callable[[bytes, int, int, int, int, int], Any]


def _make_decoder(cls: Any) -> tuple[_Decoder, _Decoder]:
    """``decode(raw, plen, flags, seq, sysid, compid)`` -> message object of ``cls``, and
    the same for its :class:`MessageView` (``decode`` itself where there is none).

    The logic of pymavlink's ``MAVLink.decode`` (payload zero-padded to the struct
    size, fields in constructor order, char arrays stripped of trailing NULs), then
    the header, buffer, payload, CRC and link id set as :func:`decode_payload`
    documents. ``raw`` is one complete frame whose header says ``plen`` and ``flags``.
    """
    unpack = cls.unpacker.unpack
    size = cls.unpacker.size
    msgid = int(cls.id)
    header = dialect.MAVLink_header
    orders, lengths = list(cls.orders), list(cls.lengths)
    has_bytes = any("s" in c for c in cls.unpacker.format)
    take: Callable[[tuple[Any, ...]], Sequence[Any]]
    if sum(lengths) == len(lengths):
        if orders == list(range(len(orders))):  # wire order = constructor order
            take = tuple
        else:
            getter = itemgetter(*orders)
            single = len(orders) == 1

            def take(t: tuple[Any, ...]) -> Sequence[Any]:
                return [getter(t)] if single else list(getter(t))

    else:  # array fields: a list of their n struct items (a char array is one bytes item)
        starts = [sum(lengths[:o]) for o in range(len(lengths))]
        spec = [(starts[o], lengths[o]) for o in orders]
        kinds = unpack(bytes(size))  # the item types follow from the format alone
        arrays = [n > 1 and not isinstance(kinds[start], bytes) for start, n in spec]
        items = [slice(s, s + n) if a else s for (s, n), a in zip(spec, arrays, strict=True)]
        pick = itemgetter(*items)
        at = [k for k, a in enumerate(arrays) if a]
        if len(spec) == 1:

            def take(t: tuple[Any, ...]) -> Sequence[Any]:
                return [list(pick(t)) if arrays[0] else pick(t)]

        else:

            def take(t: tuple[Any, ...]) -> Sequence[Any]:
                args = list(pick(t))
                for k in at:
                    args[k] = list(args[k])
                return args

    def decode(raw: bytes, plen: int, flags: int, seq: int, sysid: int, compid: int) -> Any:
        end = HEADER_LEN + plen
        payload = raw[HEADER_LEN:end]
        if plen == size:
            t = unpack(payload)
        elif plen < size:
            t = unpack(payload.ljust(size, b"\0"))
        else:
            t = unpack(payload[:size])
        args = take(t)
        if has_bytes:
            args = [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]
        if template is None:
            m = cls(*args)
            d = m.__dict__
        else:  # what cls(*args) gives, without running the constructor
            d = template.copy()
            d.update(zip(names, args, strict=True))
            m = new(cls)
            m.__dict__ = d
        d["_header"] = header(msgid, flags, raw[3], plen, seq, sysid, compid)
        d["_msgbuf"] = bytearray(raw)
        d["_payload"] = payload
        d["_crc"] = raw[end] | (raw[end + 1] << 8)
        if flags & IFLAG_SIGNED:
            d["_link_id"] = raw[end + CRC_LEN]
        return m

    names = tuple(cls.fieldnames)
    template = plain_template(cls, names, take(unpack(bytes(size))))
    new = object.__new__
    view = view_class(cls, names) if template is not None and not has_bytes else None
    if view is not None:
        new_view = tuple.__new__
        if take is tuple:

            def decode_view(raw: bytes, plen: int, flags: int, seq: int, sysid: int,
                            compid: int) -> Any:
                if plen == size:
                    return new_view(view, unpack(raw[HEADER_LEN:HEADER_LEN + plen]))
                payload = raw[HEADER_LEN:HEADER_LEN + plen]
                return new_view(view, unpack(payload.ljust(size, b"\0") if plen < size
                                             else payload[:size]))
        else:

            def decode_view(raw: bytes, plen: int, flags: int, seq: int, sysid: int,
                            compid: int) -> Any:
                payload = raw[HEADER_LEN:HEADER_LEN + plen]
                if plen == size:
                    t = unpack(payload)
                elif plen < size:
                    t = unpack(payload.ljust(size, b"\0"))
                else:
                    t = unpack(payload[:size])
                return new_view(view, take(t))

        return decode, decode_view
    return decode, decode


class _Decoders(dict[int, "_Decoder"]):
    """``msgid -> decoder``, each built when first asked for (all of them at import cost
    ~12 ms of every process's start-up; an agent uses a handful). Index it: ``get``,
    ``in`` and iteration see only the decoders built so far. KeyError for an id not in
    the dialect. Read-only by convention (do not assign)."""

    def __init__(self, views: bool) -> None:
        super().__init__()
        self._views = views

    def __missing__(self, msgid: int) -> _Decoder:
        full, view = _make_decoder(message_class(msgid))
        dict.__setitem__(_FULL, msgid, full)
        dict.__setitem__(_VIEWS, msgid, view)
        return view if self._views else full


_FULL = _Decoders(views=False)
_VIEWS = _Decoders(views=True)
DECODERS: Mapping[int, _Decoder] = _FULL
"""``msgid -> decode(raw, plen, flags, seq, sysid, compid)``: :func:`decode_payload`
without the lookup, for every message id of the dialect (built on first use)."""
VIEW_DECODERS: Mapping[int, _Decoder] = _VIEWS
""":data:`DECODERS` for readers of fields only (``bridge.protocol.InputAssembler``): the
messages whose constructor only stores its arguments and that have no char array come out
as a :class:`MessageView` (a tuple of the same field values, readable by name, with
``get_type``, ``id`` and ``msgname``; no header, buffer, CRC or signed flag); the others
as :data:`DECODERS` builds them. ~4x cheaper to build than the full message object."""
_CRC_EXTRA: dict[int, int] = CRC_EXTRA
_CRC_EXTRA_BYTE: dict[int, bytes] = {msgid: bytes([x]) for msgid, x in _CRC_EXTRA.items()}


def decode_payload(
    raw: bytes, plen: int, flags: int, seq: int, sysid: int, compid: int, msgid: int
) -> Any:
    """Message object from a complete, CRC-checked frame ``raw`` (header fields given).

    The object is what pymavlink's parser gives: fields, ``_header``,
    ``_msgbuf`` (a bytearray of ``raw``), ``_payload`` (as on the wire, zero
    bytes stripped), ``_crc`` and, for a signed frame, ``_link_id``.
    ``_signed`` stays False (the caller sets it once it verified the signature).

    Raises whatever the generated constructor raises on nonsense fields, and
    ``KeyError`` for an id not in the dialect; callers that must not raise
    (:class:`bridge.link.Link`) catch it.
    """
    return DECODERS[msgid](raw, plen, flags, seq, sysid, compid)


def payload_items(cls: Any) -> dict[str, int]:
    """Each field of ``cls``'s payload: the index of its first item in the tuple its
    struct unpacks (wire order; an array field's items follow it). With the payload
    zero-padded to the struct size where MAVLink 2 stripped trailing zeros (extra bytes
    ignored), as the decoders unpack it, this reads a field without a message or a view
    (the receive path of :func:`bridge.codec.state_from_frame`)."""
    lengths = list(cls.lengths)  # wire order
    starts = [sum(lengths[:o]) for o in range(len(lengths))]
    return {name: starts[o] for name, o in zip(cls.fieldnames, cls.orders, strict=True)}


def payload_reader(cls: Any) -> Callable[[bytes], tuple[Any, ...]]:
    """``fields(frame)``: the items ``cls``'s payload struct unpacks from one whole frame
    of it (wire order, :func:`payload_items` indexes them), the trailing zeros MAVLink 2
    stripped restored as the decoders restore them."""
    unpacker = cls.unpacker
    unpack, unpack_from, size = unpacker.unpack, unpacker.unpack_from, unpacker.size

    def fields(frame: bytes) -> tuple[Any, ...]:
        plen = frame[1]
        if plen >= size:
            return unpack_from(frame, HEADER_LEN)
        return unpack(frame[HEADER_LEN:HEADER_LEN + plen].ljust(size, b"\0"))

    return fields


def whole_frame(data: bytes) -> int:
    """Message id when ``data`` is exactly one complete, CRC-valid frame of the dialect.

    -1 otherwise (then :func:`scan` decides what it is). The fast path of
    :meth:`bridge.link.Link.receive`: a frame alone in its chunk, which is how the
    runtime delivers them; :func:`scan` gives this same frame as one ``VALID`` item.
    """
    n = len(data)
    if n < HEADER_LEN + CRC_LEN or data[0] != STX:
        return -1
    plen = data[1]
    flags = data[2]
    if flags == 0:
        total = HEADER_LEN + plen + CRC_LEN
    elif flags == IFLAG_SIGNED:
        total = HEADER_LEN + plen + CRC_LEN + SIGNATURE_LEN
    else:
        return -1
    if total != n:
        return -1
    msgid = data[7] | (data[8] << 8) | (data[9] << 16)
    extra = _CRC_EXTRA_BYTE.get(msgid)
    if extra is None:
        return -1
    end = HEADER_LEN + plen
    if crc16(data[1:end] + extra) != data[end] | (data[end + 1] << 8):
        return -1
    return msgid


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
    extra = _CRC_EXTRA_BYTE.get(msgid)
    if extra is None:
        return FrameStatus.UNKNOWN, total
    end = i + HEADER_LEN + plen
    crc = buf[end] | (buf[end + 1] << 8)
    if crc16(bytes(buf[i + 1 : end]) + extra) != crc:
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
        if status == FrameStatus.VALID and buf[i + 2] & IFLAG_SIGNED:
            # the CRC does not cover the signature block: a signed frame cut inside it
            # is completed by the next bytes. When a valid frame starts in that block,
            # the cut frame is junk and that frame is kept (one hostile datagram must
            # not take the next sender's frame)
            sig_at = i + total - SIGNATURE_LEN
            j, _ = _valid_inside(buf, sig_at - 1, i + total, n)
            if j != -1:
                if junk < 0:
                    junk = i
                pos = j
                continue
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

    __slots__ = ("partial",)

    def __init__(self) -> None:
        self.partial = b""
        """The start of a frame not complete yet, kept for the next :meth:`feed` (read
        it, do not set it)."""

    @property
    def pending(self) -> int:
        """Bytes kept as the start of a frame not complete yet."""
        return len(self.partial)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Scanned]:
        """Scan ``data`` appended to the partial frame kept; returns the items found."""
        buf = self.partial + bytes(data) if self.partial else data
        if not isinstance(buf, bytes | bytearray):
            buf = bytes(buf)
        items, used = scan(buf, final=False)
        self.partial = bytes(buf[used:])
        return items

    def flush(self) -> list[Scanned]:
        """End of stream: whatever partial frame is kept becomes JUNK (or frames)."""
        buf, self.partial = self.partial, b""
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


def pack_header_v1(plen: int, seq: int, sysid: int, compid: int, msgid: int) -> bytes:
    """The 6-byte MAVLink 1 header (``msgid`` < 256)."""
    return bytes((STX_V1, plen, seq, sysid, compid, msgid))


# --------------------------------------------------------------------------- frame peeks


def frame_sysid(frame: bytes) -> int:
    """Sender sysid of a MAVLink 2 frame (0 when the bytes are no v2 header)."""
    return frame[5] if len(frame) >= HEADER_LEN and frame[0] == STX else 0


def frame_msgid(frame: bytes) -> int:
    """Message id of a MAVLink 2 frame (-1 when the bytes are no v2 header)."""
    if len(frame) < HEADER_LEN or frame[0] != STX:
        return -1
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def frames_with(frames: Sequence[bytes], msgids: frozenset[int]) -> list[bytes]:
    """The frames among ``frames`` (in order) whose :func:`frame_msgid` is in ``msgids``."""
    return [f for f in frames if frame_msgid(f) in msgids]


def frame_signed(frame: bytes) -> bool:
    """Whether the bytes are a MAVLink 2 header announcing a signature block."""
    return len(frame) >= HEADER_LEN and frame[0] == STX and bool(frame[2] & IFLAG_SIGNED)


def frame_length(data: bytes, offset: int = 0) -> int:
    """Declared length of the MAVLink 2 or 1 frame at ``offset`` (0 when the bytes there are
    no complete header of either)."""
    n = len(data) - offset
    if n < HEADER_LEN_V1:
        return 0
    magic = data[offset]
    if magic == STX:
        if n < HEADER_LEN:
            return 0
        length = HEADER_LEN + data[offset + 1] + CRC_LEN
        if data[offset + 2] & IFLAG_SIGNED:
            length += SIGNATURE_LEN
        return length
    if magic == STX_V1:
        return HEADER_LEN_V1 + data[offset + 1] + CRC_LEN
    return 0


def sysid_v1v2(frame: bytes) -> int:
    """Sender sysid of a MAVLink 2 or 1 frame (-1 when the bytes are no header of either)."""
    if len(frame) >= HEADER_LEN and frame[0] == STX:
        return frame[5]
    if len(frame) >= HEADER_LEN_V1 and frame[0] == STX_V1:
        return frame[3]
    return -1


def compid_v1v2(frame: bytes) -> int:
    """Sender component id of a MAVLink 2 or 1 frame (-1 when the bytes are no header of
    either)."""
    if len(frame) >= HEADER_LEN and frame[0] == STX:
        return frame[6]
    if len(frame) >= HEADER_LEN_V1 and frame[0] == STX_V1:
        return frame[4]
    return -1


def msgid_v1v2(frame: bytes) -> int:
    """Message id of a MAVLink 2 or 1 frame (-1 when the bytes are no header of either)."""
    if len(frame) >= HEADER_LEN_V1 and frame[0] == STX_V1:
        return frame[5]
    return frame_msgid(frame)


def checked_payload(frame: bytes, extra: int) -> tuple[int, int] | None:
    """``(start, end)`` of the payload of ``frame``, exactly one MAVLink 2 or 1 frame whose
    CRC is right with ``extra`` (its message's CRC extra byte); None otherwise."""
    n = len(frame)
    if n < HEADER_LEN_V1 + CRC_LEN:
        return None
    magic = frame[0]
    if magic == STX and n >= HEADER_LEN:
        head = HEADER_LEN
        sig = SIGNATURE_LEN if frame[2] & IFLAG_SIGNED else 0
    elif magic == STX_V1:
        head, sig = HEADER_LEN_V1, 0
    else:
        return None
    end = head + frame[1]
    if n != end + CRC_LEN + sig:
        return None
    if frame_crc(frame[:end], extra) != frame[end] | (frame[end + 1] << 8):
        return None
    return head, end


def reheader(header: bytes, plen: int, msgid: int, *, signed: bool) -> bytes:
    """The header of ``header`` (a MAVLink 2 or 1 frame's; sequence, sender, component and
    the other flags kept) for a payload of ``plen`` bytes of ``msgid``, announcing a
    signature block or not (MAVLink 2; MAVLink 1 has none)."""
    if header[0] == STX_V1:
        return bytes((STX_V1, plen)) + header[2:5] + bytes((msgid,))
    flags = header[2]
    flags = (flags | IFLAG_SIGNED) if signed else (flags & ~IFLAG_SIGNED & 0xFF)
    return (bytes((STX, plen, flags)) + header[3:7]
            + bytes((msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16)))


def with_crc(body: bytes, extra: int) -> bytes:
    """``body`` (header and payload of a MAVLink 2 or 1 frame) with its CRC appended."""
    return body + frame_crc(body, extra).to_bytes(2, "little")


def header_arrays(buf: bytes, starts: NDArray[np.int64], stops: NDArray[np.int64],
                  ) -> tuple[NDArray[np.bool_], NDArray[np.int64], NDArray[np.int64]]:
    """The headers of many frames at once (replay's chunk loop): for the frames
    ``buf[starts[i]:stops[i]]``, whether each has a MAVLink 2 header, and its sysid and
    msgid (read at offset 0 for a frame shorter than a header; meaningless where the
    first array is False)."""
    u8 = np.frombuffer(buf, np.uint8)
    full = stops - starts >= HEADER_LEN
    head = np.where(full, starts, 0)
    sysid = u8[head + 5].astype(np.int64)
    msgid = (u8[head + 7].astype(np.int64) | (u8[head + 8].astype(np.int64) << 8)
             | (u8[head + 9].astype(np.int64) << 16))
    return full & (u8[head] == STX), sysid, msgid


def payload_u32(frame: bytes) -> int:
    """First uint32 of the payload (MAVGUARD_TICK.tick, LOCAL_POSITION_NED.time_boot_ms).

    MAVLink 2 strips trailing zero bytes of the payload, so pad before reading.
    """
    head = frame[HEADER_LEN : HEADER_LEN + min(frame[1], 4)]
    return int.from_bytes(head.ljust(4, b"\0"), "little")


def payload_u16(frame: bytes, offset: int) -> int:
    """The uint16 at ``offset`` of the payload (MAVGUARD_TICK.late_ms:
    :func:`bridge.codec.tick_late_ms`), 0 where MAVLink 2 stripped it as trailing zeros."""
    start = HEADER_LEN + offset
    head = frame[start : HEADER_LEN + min(frame[1], offset + 2)]
    return int.from_bytes(head.ljust(2, b"\0"), "little")


def split_tagged(data: bytes) -> list[tuple[bytes, int, int]]:
    """The MAVLink 2 frames of one transport message, each ``(frame, sysid, msgid)``.

    A tick's frames travel together in one datagram or sample. Whatever does not parse as
    a complete v2 frame comes out as one trailing chunk (the link counts it as
    malformed), tagged with the sysid and msgid of its header when it has one, else
    ``(chunk, 0, -1)``. The header is read, not checked: the link checks it later.
    """
    n = len(data)
    if n >= MIN_FRAME and data[0] == STX and n == MIN_FRAME + data[1] + (
            SIGNATURE_LEN if data[2] & IFLAG_SIGNED else 0):  # the usual case: one frame
        return [(data, data[5], data[7] | (data[8] << 8) | (data[9] << 16))]
    out = []
    off = 0
    while off < n:
        rest = n - off
        if rest >= HEADER_LEN and data[off] == STX:
            end = n
            if rest >= MIN_FRAME:
                end = off + MIN_FRAME + data[off + 1] + (
                    SIGNATURE_LEN if data[off + 2] & IFLAG_SIGNED else 0)
                if end > n:
                    end = n
            out.append((data[off:end], data[off + 5],
                        data[off + 7] | (data[off + 8] << 8) | (data[off + 9] << 16)))
        else:
            end = n
            out.append((data[off:], 0, -1))
        off = end
    return out


def split_frames(data: bytes, *, v1: bool = False) -> list[bytes]:
    """The frames of one transport message (:func:`split_tagged` without the tags).

    With ``v1`` MAVLink 1 frames are frames too (an attacker on the wire of foreign
    tools); whatever does not parse comes out as one trailing chunk, as without it."""
    if not v1:
        return [frame for frame, _, _ in split_tagged(data)]
    out = []
    offset = 0
    end = len(data)
    while offset < end:
        length = frame_length(data, offset)
        if length == 0 or offset + length > end:
            out.append(data[offset:])
            break
        out.append(data[offset:offset + length])
        offset += length
    return out


# --------------------------------------------------------------------------- payload packing
