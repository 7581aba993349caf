"""MAVLink 2 message signing (https://mavlink.io/en/guide/message_signing.html).

A signed frame ends with a 13-byte block::

    link_id (1) | timestamp (6, little-endian, 10 us units since 2015-01-01 UTC) | signature (6)

``signature = SHA-256(secret_key + header + payload + crc + link_id + timestamp)[:6]``
with a 32-byte key. A receiver keeps the last timestamp per stream
``(sysid, compid, link_id)``; a frame is accepted when its signature is right
AND its timestamp is newer than the stream's last one; the first frame of a
new stream is accepted when its timestamp is at most one minute behind the
receiver's own timestamp.

Bounded state. A :class:`Verifier` keeps at most ``max_streams`` (default
:data:`MAX_STREAMS`) stream timestamps. Only a frame with the right signature
adds a stream, so an identity flood without the key costs nothing; a keyed one
fills the table, and then the idle streams go first: a stream is evicted only
when its last accepted timestamp is more than the new-stream window behind the
receiver's now (every frame it ever had accepted would now be refused as a new
stream's first frame, so eviction never opens a replay, and a stream heard
within the window, a live one, is never evicted). When every stream in a full
table is live, a new stream is refused (``STALE_TIMESTAMP``, counted in
:attr:`Verifier.refused_full`) until one goes idle.

Difference to pymavlink (on purpose): :meth:`Verifier.verify` checks the
signature FIRST and only then looks at and advances the stream timestamp.
pymavlink's ``MAVLink.check_signature`` stores the timestamp before it
verifies, so one forged frame with timestamp 2^48-1 and a garbage signature
locks the genuine sender out for good.

Time is passed in (``t_ns``, scenario nanoseconds) and mapped to signing
timestamps by a *timestamp source*, a callable ``t_ns -> timestamp``. The
default :class:`ScenarioTimestamp` is deterministic (a fixed base plus
``t_ns // 10_000``), so lockstep runs give identical bytes; a realtime
deployment against a real autopilot can pass ``ScenarioTimestamp(
timestamp_from_unix_ns(time.time_ns()))`` built once at start.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType

from agents.errors import CodecError, ConfigError
from bridge import codec
from bridge.framing import frame_msgid, frame_signed

KEY_LEN = 32
TIMESTAMP_UNIT_NS = 10_000
"""One signing timestamp unit: 10 microseconds."""
MAX_TIMESTAMP = (1 << 48) - 1
EPOCH_2015_UNIX_NS = 1_420_070_400 * 1_000_000_000
"""2015-01-01T00:00:00Z in Unix nanoseconds."""
NEW_STREAM_WINDOW = 60 * 1_000_000_000 // TIMESTAMP_UNIT_NS
"""One minute in timestamp units: how far behind a new stream may start."""
MAX_STREAMS = 4096
"""Stream timestamps a :class:`Verifier` keeps at most (about 0.5 MB): 16 links for
each of 256 keyed senders."""
DEFAULT_BASE_TIMESTAMP = (1_767_225_600 * 1_000_000_000 - EPOCH_2015_UNIX_NS) // TIMESTAMP_UNIT_NS
"""Signing timestamp at scenario time 0 by default: 2026-01-01T00:00:00Z (fixed, deterministic)."""

TimestampSource = Callable[[int], int]
"""Maps scenario time ``t_ns`` to a signing timestamp (10 us units since 2015)."""


def timestamp_from_unix_ns(unix_ns: int) -> int:
    """Signing timestamp of a Unix time in nanoseconds."""
    return (unix_ns - EPOCH_2015_UNIX_NS) // TIMESTAMP_UNIT_NS


@dataclass(frozen=True)
class ScenarioTimestamp:
    """Deterministic timestamp source: ``base + t_ns // 10_000``."""

    base: int = DEFAULT_BASE_TIMESTAMP

    def __call__(self, t_ns: int) -> int:
        return self.base + t_ns // TIMESTAMP_UNIT_NS


def check_key(key: bytes) -> bytes:
    """The key as bytes; raises :class:`ConfigError` unless it is 32 bytes."""
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_LEN:
        raise ConfigError(f"signing key must be {KEY_LEN} bytes, got {len(key) if key else 0}")
    return bytes(key)


def compute_signature(key: bytes, signed_part: bytes | bytearray) -> bytes:
    """The 6 signature bytes of a frame; ``signed_part`` is the frame minus its last 6 bytes."""
    return hashlib.sha256(key + signed_part).digest()[:6]


def signed_by(raw: bytes, key: bytes) -> bool:
    """Whether frame ``raw`` carries a signature made with ``key`` (the HMAC alone: its
    timestamp is the verifier's to check, in stream order)."""
    return (len(raw) >= codec.HEADER_LEN + codec.CRC_LEN + codec.SIGNATURE_LEN
            and bool(raw[2] & codec.IFLAG_SIGNED)
            and compute_signature(key, raw[:-6]) == raw[-6:])


def signature_fields(raw: bytes) -> tuple[int, int]:
    """``(link_id, timestamp)`` of a signed frame."""
    return raw[-13], int.from_bytes(raw[-12:-6], "little")


def signature_block(raw: bytes) -> bytes:
    """The 13-byte signature block of a signed frame (b"" when unsigned)."""
    return raw[-codec.SIGNATURE_LEN:] if frame_signed(raw) else b""


def signing_timestamp(raw: bytes) -> int | None:
    """The signing timestamp of a signed frame, None when unsigned."""
    return signature_fields(raw)[1] if frame_signed(raw) else None


def _block_head(link_id: int, timestamp: int) -> bytes:
    """The signature block before its 6 signature bytes: link id, 48-bit timestamp."""
    return bytes((link_id,)) + timestamp.to_bytes(6, "little")


def signature_trailer(link_id: int, timestamp: int, signature: bytes) -> bytes:
    """A 13-byte signature block as it follows the CRC (no check that ``signature`` is
    right: also how a forged block is made)."""
    return _block_head(link_id, timestamp) + signature


def finish_signed(body: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """``body`` with its signature block, signed with ``key``: ``body`` is a frame that
    announces a signature (signed flag set, its CRC over that header) and lacks the block,
    as a holder of the key builds one. ``link_id`` and ``timestamp`` are cut to their
    field widths (8 and 48 bits); no other check."""
    signed_part = body + _block_head(link_id & 0xFF, timestamp & MAX_TIMESTAMP)
    return signed_part + compute_signature(key, signed_part)


def attach_signature(raw: bytes, link_id: int, timestamp: int, signature: bytes) -> bytes:
    """Frame ``raw`` (signed or not) with the signed flag set, its CRC fixed and this block.

    No check that ``signature`` is right: this is also how a forged frame is
    made (:func:`sign_frame` computes the right one).

    Raises
    ------
    CodecError
        If ``raw`` is not one frame of a known message id or a field is out of range.
    """
    msgid, plen = _frame_shape(raw)
    if not (0 <= link_id <= 255 and 0 <= timestamp <= MAX_TIMESTAMP and len(signature) == 6):
        raise CodecError("link_id must be 0..255, timestamp 0..2^48-1, signature 6 bytes")
    extra = codec.crc_extra(msgid)
    if extra is None:
        raise CodecError(f"unknown message id {msgid}: cannot fix the CRC")
    body = bytearray(raw[: codec.HEADER_LEN + plen])
    body[2] |= codec.IFLAG_SIGNED
    crc = codec.frame_crc(body, extra)
    body += crc.to_bytes(2, "little")
    body += _block_head(link_id, timestamp)
    body += signature
    return bytes(body)


def sign_frame(raw: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """Frame ``raw`` (signed or not) correctly signed with ``key`` at ``timestamp``."""
    unsigned_sig = attach_signature(raw, link_id, timestamp, bytes(6))
    return unsigned_sig[:-6] + compute_signature(key, unsigned_sig[:-6])


def _frame_shape(raw: bytes) -> tuple[int, int]:
    if len(raw) < codec.HEADER_LEN + codec.CRC_LEN or raw[0] != codec.STX:
        raise CodecError("not a MAVLink 2 frame")
    plen = raw[1]
    expected = codec.HEADER_LEN + plen + codec.CRC_LEN
    expected += codec.SIGNATURE_LEN if raw[2] & codec.IFLAG_SIGNED else 0
    if len(raw) != expected:
        raise CodecError(f"frame length {len(raw)} does not match its header ({expected})")
    return frame_msgid(raw), plen


class Signer:
    """Signs one sender's frames: key, link id and a strictly increasing timestamp.

    The timestamp of each frame is ``max(last + 1, source(t_ns))``: derived
    from scenario time (deterministic in lockstep) and strictly increasing
    even for several frames in one tick.
    """

    __slots__ = ("key", "link_id", "_source", "_last")

    def __init__(
        self, key: bytes, link_id: int = 0, timestamp_source: TimestampSource | None = None
    ) -> None:
        self.key = check_key(key)
        if not 0 <= link_id <= 255:
            raise ConfigError(f"signing link_id must be 0..255, got {link_id}")
        self.link_id = link_id
        self._source: TimestampSource = timestamp_source or ScenarioTimestamp()
        self._last = -1

    @property
    def last_timestamp(self) -> int:
        """Timestamp of the last frame signed (-1 before the first)."""
        return self._last

    def next_timestamp(self, t_ns: int) -> int:
        """Reserve the timestamp of the next frame sent at scenario time ``t_ns``."""
        ts = self._source(t_ns)
        if ts <= self._last:
            ts = self._last + 1
        if not 0 <= ts <= MAX_TIMESTAMP:
            raise CodecError(f"signing timestamp {ts} out of the 48-bit range")
        self._last = ts
        return ts

    def sign(self, raw: bytes, t_ns: int, *, timestamp: int | None = None) -> bytes:
        """``raw`` signed with this key and link id; a fresh timestamp unless one is given."""
        ts = self.next_timestamp(t_ns) if timestamp is None else timestamp
        return sign_frame(raw, self.key, self.link_id, ts)


class Verdict(IntEnum):
    """Outcome of :meth:`Verifier.verify`."""

    OK = 0
    UNSIGNED = 1
    BAD_SIGNATURE = 2
    STALE_TIMESTAMP = 3


class Verifier:
    """Checks signed frames of every stream seen by one receiver.

    Parameters
    ----------
    key
        The 32-byte shared secret.
    now_ts
        Receiver's timestamp source (``t_ns -> timestamp``), for the new-stream
        window.
    window
        How far (timestamp units) a new stream may start behind ``now_ts``.
    max_streams
        Streams kept at most (module docstring, "Bounded state").
    """

    __slots__ = ("key", "_now", "_window", "_streams", "_max_streams", "_idle_from",
                 "refused_full", "evicted")

    def __init__(
        self, key: bytes, now_ts: TimestampSource | None = None, *, window: int = NEW_STREAM_WINDOW,
        max_streams: int = MAX_STREAMS,
    ) -> None:
        self.key = check_key(key)
        if max_streams < 1:
            raise ConfigError(f"max_streams must be >= 1, got {max_streams}")
        self._now: TimestampSource = now_ts or ScenarioTimestamp()
        self._window = window
        self._streams: dict[tuple[int, int, int], int] = {}
        self._max_streams = max_streams
        self._idle_from = -1
        """No stream can be evicted before the receiver's timestamp passes this (a lower
        bound: the oldest last timestamp plus the window at the last full sweep)."""
        self.refused_full = 0
        """New streams refused because the table was full of live streams."""
        self.evicted = 0
        """Idle streams evicted to make room."""

    @property
    def stream_timestamps(self) -> Mapping[tuple[int, int, int], int]:
        """Last accepted timestamp per ``(sysid, compid, link_id)`` (read-only view)."""
        return MappingProxyType(self._streams)

    def verify(self, raw: bytes, t_ns: int) -> Verdict:
        """Check one complete, CRC-valid frame at scenario time ``t_ns``.

        Signature first; only a frame with the right signature can reject on,
        or advance, its stream's timestamp.
        """
        if not raw[2] & codec.IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if hashlib.sha256(self.key + raw[:-6]).digest()[:6] != raw[-6:]:
            return Verdict.BAD_SIGNATURE
        ts = int.from_bytes(raw[-12:-6], "little")
        stream = (raw[5], raw[6], raw[-13])
        last = self._streams.get(stream)
        if last is None:
            now = self._now(t_ns)
            if ts + self._window < now:
                return Verdict.STALE_TIMESTAMP
            if len(self._streams) >= self._max_streams and not self._evict_idle(now):
                self.refused_full += 1
                return Verdict.STALE_TIMESTAMP
        elif ts <= last:
            return Verdict.STALE_TIMESTAMP
        self._streams[stream] = ts
        return Verdict.OK

    def _evict_idle(self, now: int) -> bool:
        """Drop every stream whose last timestamp is more than the window behind ``now``;
        True when room was made."""
        if now <= self._idle_from:
            return False
        window = self._window
        idle = [s for s, last in self._streams.items() if last + window < now]
        for stream in idle:
            del self._streams[stream]
        self.evicted += len(idle)
        if not idle:
            self._idle_from = min(self._streams.values()) + window
        return bool(idle)
