"""The MCAP record layout mavguard's writer and reader share (MCAP spec, version 0).

One owner for the bytes both sides must agree on: the magic, the opcodes of the
records we write or read fast, the fixed heads of a record, a message record and a
chunk record, the chunk compressions, and the errors of capture I/O. The writer is
:mod:`bridge.mcap_writer`, the readers :mod:`bridge.mcap_reader` and
:mod:`bridge.mcap_dispatch`; the rare records (header, schema, channel, metadata,
indexes, footer) are serialized and parsed with the ``mcap`` package's record classes.
"""

from __future__ import annotations

import struct

from agents.errors import MavguardError

__all__ = [
    "CHUNK_HEAD",
    "COMPRESSIONS",
    "MAGIC",
    "MESSAGE_HEAD",
    "MSG_FIXED",
    "MSG_RECORD",
    "MSG_RECORD_PEEK",
    "OP_CHANNEL",
    "OP_CHUNK",
    "OP_DATA_END",
    "OP_FOOTER",
    "OP_MESSAGE",
    "OP_MESSAGE_INDEX",
    "OP_METADATA",
    "OP_SCHEMA",
    "RECORD_HEAD",
    "CaptureError",
    "CaptureTruncatedWarning",
]

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 0x07, 0x0C, 0x0F
RECORD_HEAD = struct.Struct("<BQ")
"""Every record's head: opcode, body length."""
MESSAGE_HEAD = struct.Struct("<HIQQ")
"""A message record's body head: channel id, sequence, log time, publish time."""
MSG_RECORD = struct.Struct("<BQHIQQ")
"""A whole message record head: opcode, length, channel id, sequence, log time, publish."""
MSG_FIXED = 22
"""Bytes of a message record's body before its data (:data:`MESSAGE_HEAD`)."""
MSG_RECORD_PEEK = struct.Struct("<BQH4xQ")
"""Record head plus, for a message record, its channel id and log time (one unpack)."""
CHUNK_HEAD = struct.Struct("<QQQII")
"""A chunk record's body head: start, end, uncompressed size, CRC, compression length."""
COMPRESSIONS = ("zstd", "lz4", "none")
"""Chunk compressions the writer offers (``"none"`` is written as the empty string)."""


class CaptureError(MavguardError, OSError):
    """A capture file could not be written or is not an MCAP capture at all."""


class CaptureTruncatedWarning(UserWarning):
    """The capture has no summary/footer: it was cut short (crash, kill -9, disk full)."""
