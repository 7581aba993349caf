"""Hostile frames for the receive-path fuzzing (``tools.fuzz_receive``, the properties test).

:class:`Hostile` makes one *unit* of a class of :data:`CLASSES` at a time (seeded);
:class:`Attacker` groups units into datagrams and keeps the ledger of every piece sent
(split as the runtime splits: :func:`bridge.framing.split_frames`), so a receiver's
recorded stream can be matched piece by piece (:meth:`Attacker.take`). The classes are
described in :mod:`tools.fuzz_receive`.
"""

from __future__ import annotations

import random
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.config import SigningConfig
from bridge import codec, framing
from bridge.dialect import mavguard as dialect
from bridge.framing import frame_msgid, frame_sysid, split_frames
from bridge.link import Link
from bridge.protocol import MSGID_TICK
from bridge.signing import MAX_TIMESTAMP, ScenarioTimestamp, attach_signature, signature_fields

CLASSES = ("random", "truncated", "bitflip", "garbage_payload", "wrong_length", "mavlink1",
           "wrong_key", "replay", "future", "oversized")
"""Hostile classes (see :mod:`tools.fuzz_receive`)."""
SPOOF_CLASSES = frozenset({"wrong_key", "replay", "future"})
"""Classes that carry a neighbour's sysid (the others: the attacker's own)."""
MAX_UDP_PAYLOAD = 65_507
_TEMPLATES = 64


@dataclass(frozen=True)
class Target:
    """Who is attacked and what the attacker knows of the swarm."""

    victim: int
    neighbour: int
    """A neighbour of the victim: the sysid the spoofing classes forge."""
    attacker: int
    """Header sysid of the non-spoofing classes (not a swarm member)."""
    key: bytes
    """The swarm's signing key: used only for ``replay`` (frames genuinely signed earlier)."""
    link_id: int = 0
    axes: int = 2
    rate_hz: int = 50
    replay_before_ns: int = 500_000_000
    """``replay`` timestamps are those of scenario times below this (at least 10 ms)."""
    forge_markers: bool = False


class Hostile:
    """Seeded generator of hostile units, one class at a time (:meth:`unit`)."""

    def __init__(self, target: Target, seed: int = 0) -> None:
        self.target = target
        self.rng = random.Random(seed)
        rng = self.rng
        other_key = bytes(rng.randrange(256) for _ in range(32))
        self._ids = sorted(dialect.mavlink_map)
        own = [self._genuine_like(target.attacker, k, other_key) for k in range(_TEMPLATES)]
        spoof = [self._genuine_like(target.neighbour, k, other_key) for k in range(_TEMPLATES)]
        self._own = own
        self._v1 = [t for t in own if t[8] == t[9] == 0]
        """Templates whose message id fits MAVLink 1 (below 256)."""
        self._spoof = spoof
        stamp = ScenarioTimestamp()
        replay_link = Link(target.neighbour, signing=SigningConfig(True, target.key,
                                                                    target.link_id))
        self._replay = []
        step = max(1, target.replay_before_ns // (4 * _TEMPLATES))
        for k in range(4 * _TEMPLATES):
            t_ns = k * step
            msg = self._message(target.neighbour, k)
            self._replay.append(replay_link.encode(msg, t_ns))
        assert all(signature_fields(f)[1] < stamp(target.replay_before_ns) for f in self._replay)
        self._makers: dict[str, Callable[[], bytes]] = {
            "random": self._random, "truncated": self._truncated, "bitflip": self._bitflip,
            "garbage_payload": self._garbage_payload, "wrong_length": self._wrong_length,
            "mavlink1": self._mavlink1, "wrong_key": self._wrong_key, "replay": self._replay_one,
            "future": self._future, "oversized": self._oversized}

    def unit(self, cls: str) -> bytes:
        """One hostile unit of class ``cls``."""
        return self._makers[cls]()

    # -- templates: frames shaped like the agents' own, signed with a key not the swarm's
    def _message(self, sysid: int, k: int) -> Any:
        axes = self.target.axes
        kinds = 4 if self.target.forge_markers else 3
        kind = k % kinds
        if kind == 0:
            state = np.array([float(k % 7), 0.1, float(k % 5), -0.1] * (axes // 2))
            return codec.state_message(state, axes, k, self.target.rate_hz)
        if kind == 1:
            return codec.heartbeat_message()
        if kind == 2:
            return codec.monitor_message(k, "none", 0, True, [(self.target.victim, 0.5, 1.0)])
        return codec.tick_message(k * 1_000)

    def _genuine_like(self, sysid: int, k: int, key: bytes) -> bytes:
        link = Link(sysid, signing=SigningConfig(True, key, self.target.link_id))
        return link.encode(self._message(sysid, k), 10**9 + k * 20_000_000)

    # -- classes
    def _random(self) -> bytes:
        return self.rng.randbytes(self.rng.randint(1, 300))

    def _truncated(self) -> bytes:
        t = self.rng.choice(self._own)
        return t[: self.rng.randint(1, len(t) - 1)]

    def _bitflip(self) -> bytes:
        rng = self.rng
        buf = bytearray(rng.choice(self._own))
        for _ in range(rng.randint(1, 4)):
            bit = rng.randrange(len(buf) * 8)
            buf[bit >> 3] ^= 1 << (bit & 7)
        return bytes(buf)

    def _garbage_payload(self) -> bytes:
        rng = self.rng
        msgid = rng.choice(self._ids)
        if msgid == MSGID_TICK and not self.target.forge_markers:
            msgid = codec.dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        size = dialect.mavlink_map[msgid].unpacker.size
        payload = rng.randbytes(rng.randint(1, min(size, 255))).rstrip(b"\0") or b"\1"
        signed = rng.random() < 0.5
        head = codec.pack_header(len(payload), codec.IFLAG_SIGNED if signed else 0,
                                 rng.randrange(256), self.target.attacker, 1, msgid)
        body = head + payload
        extra = codec.crc_extra(msgid)
        assert extra is not None
        frame = body + codec.frame_crc(body, extra).to_bytes(2, "little")
        if signed:
            frame += rng.randbytes(codec.SIGNATURE_LEN)
        return frame

    def _wrong_length(self) -> bytes:
        rng = self.rng
        t = rng.choice(self._own)
        if rng.random() < 0.5:  # length byte changed, bytes as they were
            return t[:1] + bytes([(t[1] + rng.randint(1, 255)) % 256]) + t[2:]
        # a valid-CRC frame whose payload is longer than its message's
        msgid = frame_msgid(t)
        size = dialect.mavlink_map[msgid].unpacker.size
        payload = t[codec.HEADER_LEN:codec.HEADER_LEN + t[1]].ljust(size, b"\0")
        payload = (payload + rng.randbytes(max(1, 255 - size)))[:255]
        unsigned = codec.pack_header(len(payload), 0, t[4], t[5], t[6], msgid) + payload
        extra = codec.crc_extra(msgid)
        assert extra is not None
        unsigned += codec.frame_crc(unsigned, extra).to_bytes(2, "little")
        return attach_signature(unsigned, self.target.link_id, signature_fields(t)[1], t[-6:])

    def _mavlink1(self) -> bytes:
        rng = self.rng
        t = rng.choice(self._v1)
        msgid = t[7]
        size = dialect.mavlink_map[msgid].unpacker.size
        payload = t[codec.HEADER_LEN:codec.HEADER_LEN + t[1]].ljust(size, b"\0")
        body = framing.pack_header_v1(size, rng.randrange(256), t[5], t[6], msgid) + payload
        extra = codec.crc_extra(msgid)
        assert extra is not None
        return framing.with_crc(body, extra)

    def _wrong_key(self) -> bytes:
        return self.rng.choice(self._spoof)

    def _replay_one(self) -> bytes:
        return self.rng.choice(self._replay)

    def _future(self) -> bytes:
        t = self.rng.choice(self._spoof)
        return attach_signature(t, self.target.link_id, MAX_TIMESTAMP, self.rng.randbytes(6))

    def _oversized(self) -> bytes:
        rng = self.rng
        size = rng.randint(codec.MAX_FRAME_LEN + 1, MAX_UDP_PAYLOAD)
        parts = []
        n = 0
        while n < size:
            cls = rng.choice(CLASSES[:-1])
            part = self.unit(cls) if rng.random() < 0.8 else rng.randbytes(rng.randint(1, 2000))
            parts.append(part)
            n += len(part)
        return b"".join(parts)[:size]


@dataclass
class ClassFigures:
    """What was sent of one class and what became of it."""

    units: int = 0
    datagrams: int = 0
    bytes: int = 0
    pieces: int = 0
    """Pieces the runtime splits the datagrams into (:func:`bridge.framing.split_frames`)."""
    own_sysid: int = 0
    """Pieces with the victim's sysid (the runtime drops them before its checks)."""
    delivered: int = 0
    counters: Counter[str] = field(default_factory=Counter)
    """Recount of the delivered pieces: link counters plus ``unchecked``."""


def piece_sysid(piece: bytes) -> int:
    """The sysid the runtime files a piece under (0: no v2 header; see ``AgentLoop.pump``)."""
    return frame_sysid(piece)


class Attacker:
    """Builds datagrams of the hostile classes and remembers every piece sent."""

    def __init__(self, target: Target, classes: Sequence[str], per_datagram: int,
                 seed: int, oversized_every: int = 1) -> None:
        self.target = target
        self.classes = tuple(classes)
        small = [c for c in self.classes if c != "oversized"]
        self._schedule = tuple(small * oversized_every + ["oversized"]
                               if "oversized" in self.classes else small) or ("oversized",)
        """Datagram classes in sending order: the others ``oversized_every`` times round,
        then one ``oversized`` (the costly one: up to 65 507 bytes)."""
        self.per_datagram = per_datagram
        self.gen = Hostile(target, seed)
        self.figures = {c: ClassFigures() for c in self.classes}
        self.sent_pieces: dict[int, str | list[str]] = {}
        """``hash(piece) ->`` the class it was sent in (a list, in sending order, for
        bytes sent more than once): every hostile piece sent, see :meth:`take`."""
        self._next = 0

    def datagram(self) -> tuple[str, bytes]:
        """The next datagram (classes round-robin, see ``_schedule``)."""
        cls = self._schedule[self._next % len(self._schedule)]
        self._next += 1
        count = 1 if cls == "oversized" else self.per_datagram
        data = b"".join(self.gen.unit(cls) for _ in range(count))[:MAX_UDP_PAYLOAD]
        return cls, data

    def sent(self, cls: str, data: bytes) -> None:
        """Account a datagram that left (units, pieces, own-sysid pieces)."""
        fig = self.figures[cls]
        fig.units += 1 if cls == "oversized" else self.per_datagram
        fig.datagrams += 1
        fig.bytes += len(data)
        victim = self.target.victim
        sent = self.sent_pieces
        for piece in split_frames(data):
            fig.pieces += 1
            if piece_sysid(piece) == victim:
                fig.own_sysid += 1
            else:
                key = hash(piece)
                was = sent.get(key)
                if was is None:
                    sent[key] = cls
                elif isinstance(was, list):
                    was.append(cls)
                else:
                    sent[key] = [was, cls]

    def take(self, piece: bytes) -> str | None:
        """The class ``piece`` was sent in (each sending is taken once), None for a piece
        this attacker did not send (or sent fewer times)."""
        key = hash(piece)
        was = self.sent_pieces.get(key)
        if was is None:
            return None
        if isinstance(was, str):
            del self.sent_pieces[key]
            return was
        cls = was.pop(0)
        if not was:
            del self.sent_pieces[key]
        return cls

    @property
    def units(self) -> int:
        return sum(f.units for f in self.figures.values())
