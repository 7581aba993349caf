"""Field edits of LOCAL_POSITION_NED frames for attack stages (v2, and v1 from foreign tools).

An attacker on the wire works on encoded frames: it decodes the payload of the messages
it cares about, writes new field values, fixes the CRC and either re-signs the frame (it
holds the key) or leaves the old signature block in place (it does not: the receiver's
check must fail). This module makes only the field edits; the frame layout (headers of
both versions, CRC, splitting) is :mod:`bridge.framing`'s and the signature block
:mod:`bridge.signing`'s. The field layout and CRC_EXTRA come from the generated pymavlink
dialect, so what comes out is a real frame that pymavlink (and ``bridge.link``) parse.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from bridge.dialect import core as mavlink  # the state message and our own
from bridge.framing import (
    IFLAG_SIGNED,
    STX_V1,
    checked_payload,
    frame_signed,
    msgid_v1v2,
    pack_header,
    reheader,
    with_crc,
)
from bridge.signing import finish_signed, signature_block, signature_fields, signing_timestamp

LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
LPN = mavlink.MAVLink_local_position_ned_message
LPN_STRUCT: struct.Struct = LPN.unpacker
LPN_SIZE = LPN_STRUCT.size
LPN_CRC_EXTRA = LPN.crc_extra
FIELD_INDEX = {"time_boot_ms": 0, "x": 1, "y": 2, "z": 3, "vx": 4, "vy": 5, "vz": 6}


def lpn_fields(frame: bytes) -> list[float] | None:
    """Decoded LOCAL_POSITION_NED ``[time_boot_ms, x, y, z, vx, vy, vz]`` or None.

    Returns None for other messages, short frames and frames whose CRC is
    wrong (an attacker does not bother with garbage).
    """
    if msgid_v1v2(frame) != LPN_ID:
        return None
    span = checked_payload(frame, LPN_CRC_EXTRA)
    if span is None:
        return None
    head, end = span
    if end - head >= LPN_SIZE:
        return list(LPN_STRUCT.unpack_from(frame, head))
    return list(LPN_STRUCT.unpack(frame[head:end] + bytes(LPN_SIZE - (end - head))))


@dataclass(frozen=True)
class SigningKey:
    """What a keyed attacker holds: the 32-byte secret and the link id it signs with."""

    key: bytes
    link_id: int = 0


def sign(unsigned: bytes, key: SigningKey, timestamp: int) -> bytes:
    """Append a valid signature block to ``unsigned`` (whose signed flag is already set):
    :func:`bridge.signing.finish_signed` with the attacker's key."""
    return finish_signed(unsigned, key.key, key.link_id, timestamp)


def encode_lpn(header: bytes, fields: list[float] | tuple[float, ...], *, signed: bool) -> bytes:
    """Encode LOCAL_POSITION_NED under an existing header (seq, sysid, compid kept).

    Returns the frame without signature block; when ``signed`` the incompat
    flag announces one (the caller appends it: :func:`sign` or an old block).
    The payload is zero-trimmed as MAVLink 2 requires, the CRC is correct. Under a
    MAVLink 1 header: a MAVLink 1 frame (no trimming, no signature).
    """
    payload = LPN_STRUCT.pack(int(fields[0]) & 0xFFFFFFFF, *fields[1:7])
    if header[0] != STX_V1:
        payload = payload.rstrip(b"\0") or b"\0"
    return with_crc(reheader(header, len(payload), LPN_ID, signed=signed) + payload,
                    LPN_CRC_EXTRA)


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
    signed = frame_signed(frame)
    out = encode_lpn(frame, fields, signed=signed)  # MAVLink 1: never signed
    if not signed:
        return out
    if key is not None:
        if timestamp is None:  # take the genuine frame's place in its stream
            return finish_signed(out, key.key, signature_fields(frame)[0],
                                 signing_timestamp(frame) or 0)
        return sign(out, key, timestamp)
    return out + (old_signature if old_signature is not None else signature_block(frame))
