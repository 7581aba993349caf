"""Byte-level MAVLink frame surgery for attack stages (v2, and v1 from foreign tools).

An attacker on the wire works on encoded frames: it reads the header, decodes
the payload of the messages it cares about, writes new field values, fixes the
CRC and either re-signs the frame (it holds the key) or leaves the old
signature block in place (it does not: the receiver's check must fail). This
module does exactly that, with the field layout and CRC_EXTRA taken from the
generated pymavlink dialect, so what comes out is a real frame that pymavlink
(and ``bridge.link``) parse.

Frame layout (MAVLink 2): ``0xFD len incompat compat seq sysid compid msgid[3]
payload[len] crc[2] (link_id ts[6] sig[6])``; the CRC covers bytes 1..end of
payload plus CRC_EXTRA; the signature is ``sha256(key + frame[:-6])[:6]``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from bridge.dialect import mavguard as mavlink  # includes common.xml
from bridge.framing import (
    CRC_LEN,
    HEADER_LEN,
    IFLAG_SIGNED,
    SIGNATURE_LEN,
    STX,
    frame_crc,
    frame_msgid,
    pack_header,
)
from bridge.signing import MAX_TIMESTAMP as MAX_SIGNING_TIMESTAMP
from bridge.signing import compute_signature, signature_fields

MAGIC_V1 = 0xFE
"""The first byte of a MAVLink 1 frame (the MAVLink 2 layout is :mod:`bridge.framing`'s)."""
HEADER_LEN_V1 = 6
LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
LPN = mavlink.MAVLink_local_position_ned_message
LPN_STRUCT: struct.Struct = LPN.unpacker
LPN_SIZE = LPN_STRUCT.size
LPN_CRC_EXTRA = LPN.crc_extra
FIELD_INDEX = {"time_boot_ms": 0, "x": 1, "y": 2, "z": 3, "vx": 4, "vy": 5, "vz": 6}
_TS = struct.Struct("<Q")
_CRC = struct.Struct("<H")
_LPN_ID_BYTES = bytes((LPN_ID & 0xFF, (LPN_ID >> 8) & 0xFF, LPN_ID >> 16))


def frame_length(data: bytes, offset: int = 0) -> int:
    """Declared length of the MAVLink 1 or 2 frame at ``offset`` (0 when not a frame)."""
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
    if magic == MAGIC_V1:
        return HEADER_LEN_V1 + data[offset + 1] + CRC_LEN
    return 0


def sysid(frame: bytes) -> int:
    """Sender sysid of a v1 or v2 frame (-1 for anything else)."""
    if len(frame) >= HEADER_LEN and frame[0] == STX:
        return frame[5]
    if len(frame) >= HEADER_LEN_V1 and frame[0] == MAGIC_V1:
        return frame[3]
    return -1


def split_frames(data: bytes) -> Iterator[bytes]:
    """The MAVLink 2 frames of a datagram; anything unparsable comes out as one chunk."""
    offset = 0
    end = len(data)
    while offset < end:
        length = frame_length(data, offset)
        if length == 0 or offset + length > end:
            yield data[offset:]
            return
        yield data[offset:offset + length]
        offset += length


def msgid(frame: bytes) -> int:
    """Message id of a v1 or v2 frame (-1 for anything else)."""
    if len(frame) >= HEADER_LEN_V1 and frame[0] == MAGIC_V1:
        return frame[5]
    return frame_msgid(frame)  # -1 unless a v2 header


def is_signed(frame: bytes) -> bool:
    return len(frame) >= HEADER_LEN and frame[0] == STX and bool(frame[2] & IFLAG_SIGNED)


def signature_block(frame: bytes) -> bytes:
    """The 13-byte signature block of a signed frame (b"" when unsigned)."""
    return frame[-SIGNATURE_LEN:] if is_signed(frame) else b""


def signing_timestamp(frame: bytes) -> int | None:
    """Signing timestamp (10 us units since 2015) of a signed frame, else None."""
    if not is_signed(frame):
        return None
    return signature_fields(frame)[1]


def lpn_fields(frame: bytes) -> list[float] | None:
    """Decoded LOCAL_POSITION_NED ``[time_boot_ms, x, y, z, vx, vy, vz]`` or None.

    Returns None for other messages, short frames and frames whose CRC is
    wrong (an attacker does not bother with garbage).
    """
    n = len(frame)
    if n < HEADER_LEN_V1 + CRC_LEN:
        return None
    magic = frame[0]
    plen = frame[1]
    if magic == STX:
        if frame_msgid(frame) != LPN_ID:
            return None
        head = HEADER_LEN
        sig = SIGNATURE_LEN if frame[2] & IFLAG_SIGNED else 0
    elif magic == MAGIC_V1 and frame[5] == LPN_ID:
        head, sig = HEADER_LEN_V1, 0
    else:
        return None
    end = head + plen
    if n != end + CRC_LEN + sig:
        return None
    if frame_crc(frame[:end], LPN_CRC_EXTRA) != frame[end] | (frame[end + 1] << 8):
        return None
    if plen >= LPN_SIZE:
        return list(LPN_STRUCT.unpack_from(frame, head))
    return list(LPN_STRUCT.unpack(frame[head:end] + bytes(LPN_SIZE - plen)))


def encode_lpn_v1(header: bytes, fields: list[float] | tuple[float, ...]) -> bytes:
    """LOCAL_POSITION_NED as a MAVLink 1 frame under an existing v1 header (no trimming)."""
    payload = LPN_STRUCT.pack(int(fields[0]) & 0xFFFFFFFF, *fields[1:7])
    head = bytearray(header[:HEADER_LEN_V1])
    head[1] = len(payload)
    head[5] = LPN_ID
    body = bytes(head) + payload
    return body + _CRC.pack(frame_crc(body, LPN_CRC_EXTRA))


@dataclass(frozen=True)
class SigningKey:
    """What a keyed attacker holds: the 32-byte secret and the link id it signs with."""

    key: bytes
    link_id: int = 0


def sign(unsigned: bytes, key: SigningKey, timestamp: int) -> bytes:
    """Append a valid signature block to ``unsigned`` (whose signed flag is already set)."""
    body = unsigned + bytes((key.link_id & 0xFF,)) + _TS.pack(timestamp & MAX_SIGNING_TIMESTAMP)[:6]
    return body + compute_signature(key.key, body)


def encode_lpn(header: bytes, fields: list[float] | tuple[float, ...], *, signed: bool) -> bytes:
    """Encode LOCAL_POSITION_NED under an existing header (seq, sysid, compid kept).

    Returns the frame without signature block; when ``signed`` the incompat
    flag announces one (the caller appends it: :func:`sign` or an old block).
    The payload is zero-trimmed as MAVLink 2 requires, the CRC is correct.
    """
    payload = LPN_STRUCT.pack(int(fields[0]) & 0xFFFFFFFF, *fields[1:7]).rstrip(b"\0") or b"\0"
    flags = header[2]
    flags = (flags | IFLAG_SIGNED) if signed else (flags & ~IFLAG_SIGNED & 0xFF)
    body = bytes((STX, len(payload), flags)) + header[3:7] + _LPN_ID_BYTES + payload
    return body + _CRC.pack(frame_crc(body, LPN_CRC_EXTRA))


def build_header(*, seq: int, sysid: int, compid: int, signed: bool) -> bytes:
    """A v2 header for LOCAL_POSITION_NED (the length byte is set by :func:`encode_lpn`)."""
    return pack_header(0, IFLAG_SIGNED if signed else 0, seq & 0xFF, sysid & 0xFF, compid & 0xFF,
                       LPN_ID)


def replace_lpn(frame: bytes, fields: list[float] | tuple[float, ...], *,
                key: SigningKey | None, old_signature: bytes | None = None,
                timestamp: int | None = None) -> bytes:
    """Rewrite the LOCAL_POSITION_NED payload of ``frame`` as an attacker would.

    Parameters
    ----------
    frame : bytes
        The original (genuine) frame; its header (seq, sysid, compid) is kept.
    fields : sequence of 7 numbers
        New ``[time_boot_ms, x, y, z, vx, vy, vz]``.
    key : SigningKey or None
        With a key and a signed original, the frame is re-signed with
        ``timestamp`` (default: the original's own link id and timestamp, so
        the forged frame takes the genuine one's place in its stream).
        Without a key a signed original keeps a signature block
        (``old_signature``, default its own): now invalid.
        Unsigned originals stay unsigned.
    """
    if frame[0] == MAGIC_V1:  # MAVLink 1: no signing
        return encode_lpn_v1(frame, fields)
    signed = is_signed(frame)
    out = encode_lpn(frame, fields, signed=signed)
    if not signed:
        return out
    if key is not None:
        if timestamp is None:  # take the genuine frame's place in its stream
            link = SigningKey(key.key, signature_fields(frame)[0])
            return sign(out, link, signing_timestamp(frame) or 0)
        return sign(out, key, timestamp)
    return out + (old_signature if old_signature is not None else signature_block(frame))
