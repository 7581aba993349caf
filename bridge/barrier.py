"""The lockstep barrier between agent hosts: one marker per host and tick.

An agent host is one OS process running several agents (``mavguard run
--agents-per-process``; one agent per process is a host of one). In lockstep every
agent must know, for tick ``k``, that every live agent of the swarm has passed tick ``k``
(removal counts accusations of agents two hops away, so they must be consumed at a fixed
tick). Each agent's ``MAVGUARD_TICK(k)`` travels only with frames it actually sends:

* to its neighbours (and a ground-station relay) with every frame of the tick;
* to everybody else only in a tick with swarm-wide frames (accusations, graph changes,
  held-data corrections), after them.

For the rest, after all its agents broadcast tick ``k`` the host sends **one host marker**
to every other host: for each of its agents, that it passed tick ``k``, whether it sent
swarm-wide frames (then everybody got its own marker) and the agents it sent every frame
to. A receiving agent then waits for the real marker of exactly those senders that sent it
something, and takes the host marker as the marker of the others. The cost of the barrier
per tick is ``hosts x (hosts - 1)`` host markers plus the neighbours' traffic, not
``agents x (agents - 1)`` markers. A tick consumes, per sender, the frames of the
transport messages that belong to it: a message's frames belong to the tick of the
marker that ends it (``AgentLoop.pump``), so the order in which host markers and agents'
frames arrive over different sockets never changes what a tick consumes.

Wire format (little-endian; not a MAVLink frame: it belongs to no vehicle, travels on the
hosts' own sockets or keys and is never recorded nor delivered to an agent)::

    b"MGHM"  u8 version  u16 host  u32 tick  u16 count
    count x (u8 agent  u8 flags (bit 0: swarm-wide)  u8 n  n x u8 recipient)
    [16-byte HMAC-SHA256 of all of the above, when the swarm signs]

A marker that does not parse, or whose HMAC does not verify, is counted and dropped.

A marker with no agent line (count 0) is a **busy marker** (:func:`busy_marker`): host
``host`` is alive and still stepping its agents towards ``tick`` (a step that takes long:
the redesign of large banks after a removal). It covers nobody; a host waiting for that
host's agents restarts its lockstep timeout on it (``bridge.host``), so a slow step is not
taken for a silent one. An ordinary marker always has a line for each hosted agent.

:class:`Barrier` is one agent's side of it (pure, no socket, no clock): the per-sender FIFOs
of pumped frames, the newest marker per sender, the hosts' coverage, the senders given up
on and the planned gaps; ``bridge.runtime.AgentLoop`` fills it and consumes from it.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

MAGIC = b"MGHM"
VERSION = 1
_HEAD = struct.Struct("<4sBHIH")
_MAC_LEN = 16
WIDE = 0x01


@dataclass(frozen=True)
class AgentMark:
    """One agent's line in a host marker."""

    agent: int
    wide: bool
    """It sent swarm-wide frames, hence its own marker, to every agent."""
    recipients: tuple[int, ...]
    """The agents it sent every frame of the tick to."""


@dataclass(frozen=True)
class HostMarker:
    """Host ``host`` passed ``tick`` with the agents of ``marks``."""

    host: int
    tick: int
    marks: tuple[AgentMark, ...]


def encode(marker: HostMarker, key: bytes = b"") -> bytes:
    """The marker's bytes; with ``key`` (the swarm's signing key) an HMAC follows."""
    parts = [_HEAD.pack(MAGIC, VERSION, marker.host, marker.tick, len(marker.marks))]
    for m in marker.marks:
        parts.append(bytes((m.agent, WIDE if m.wide else 0, len(m.recipients),
                            *m.recipients)))
    body = b"".join(parts)
    if key:
        body += hmac.new(key, body, hashlib.sha256).digest()[:_MAC_LEN]
    return body


def decode(data: bytes, key: bytes = b"") -> HostMarker | None:
    """The marker in ``data``; None when it does not parse or its HMAC does not verify."""
    if key:
        if len(data) < _HEAD.size + _MAC_LEN:
            return None
        data, mac = data[:-_MAC_LEN], data[-_MAC_LEN:]
        if not hmac.compare_digest(mac, hmac.new(key, data, hashlib.sha256).digest()[:_MAC_LEN]):
            return None
    if len(data) < _HEAD.size:
        return None
    magic, version, host, tick, count = _HEAD.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        return None
    off = _HEAD.size
    marks = []
    for _ in range(count):
        if off + 3 > len(data):
            return None
        agent, flags, n = data[off], data[off + 1], data[off + 2]
        end = off + 3 + n
        if end > len(data):
            return None
        marks.append(AgentMark(agent, bool(flags & WIDE), tuple(data[off + 3:end])))
        off = end
    if off != len(data):
        return None
    return HostMarker(host, tick, tuple(marks))


def busy_marker(host: int, tick: int) -> HostMarker:
    """Host ``host`` is alive and still stepping towards ``tick`` (no agent line)."""
    return HostMarker(host, tick, ())


def is_busy(marker: HostMarker) -> bool:
    """Whether ``marker`` is a :func:`busy_marker`."""
    return not marker.marks


def covered(marker: HostMarker, receivers: Iterable[int]) -> dict[int, frozenset[int]]:
    """Per receiving agent: the senders of ``marker`` it need not wait for (they sent it
    nothing for the tick), to hand to ``AgentLoop.host_mark``."""
    quiet = frozenset(m.agent for m in marker.marks if not m.wide)
    to: dict[int, set[int]] = {}
    for m in marker.marks:
        if not m.wide:
            for r in m.recipients:
                to.setdefault(r, set()).add(m.agent)
    out = {}
    for r in receivers:
        got = to.get(r)
        mine = quiet - got if got else quiet
        out[r] = mine - {r} if r in mine else mine
    return out


def apply(marker: HostMarker, loops: Mapping[int, Any]) -> None:
    """Hand ``marker``'s coverage to the receiving ``loops`` (agent id -> ``AgentLoop``)."""
    for agent, senders in covered(marker, loops).items():
        loops[agent].host_mark(marker.tick, senders)


def marks_of(loops: Sequence[object],
             recipients: Mapping[int, tuple[int, ...]] | None = None) -> tuple[AgentMark, ...]:
    """The lines of a host marker for ``loops`` (``AgentLoop`` objects) after their
    broadcast; ``recipients`` overrides what an agent sent every frame to (Zenoh: the
    agents subscribed to its frames, which do not change with removals)."""
    out = []
    for loop in loops:
        agent = loop.id  # type: ignore[attr-defined]
        sent_to = (recipients[agent] if recipients is not None and agent in recipients
                   else loop.sent_to)  # type: ignore[attr-defined]
        out.append(AgentMark(agent, bool(loop.sent_wide), tuple(sent_to)))  # type: ignore[attr-defined]
    return tuple(out)


def host_marker(host: int, tick: int, loops: Sequence[object], sending: Sequence[object],
                recipients: Mapping[int, tuple[int, ...]] | None = None) -> HostMarker:
    """Host ``host``'s marker of ``tick``: :func:`marks_of` its ``sending`` loops, and a
    line that sent nothing for each other one of its ``loops`` (hung, silent or crashed:
    the host keeps the swarm within a tick of it)."""
    marks = marks_of(sending, recipients)
    if sending is not loops and len(sending) != len(loops):
        sent = {id(loop) for loop in sending}
        marks += tuple(AgentMark(loop.id, False, ())  # type: ignore[attr-defined]
                       for loop in loops if id(loop) not in sent)
    return HostMarker(host, tick, marks)


Entry = tuple[bytes, int, int, int]
"""A pumped frame in its sender's FIFO: ``(frame, msgid, marker tick, due tick)`` (marker
tick -1 for any frame but MAVGUARD_TICK, -2 for a marker whose signature is not the swarm
key's; due tick: the tick the frame's transport message belongs to, -1 for the next)."""


class Barrier:
    """One agent's side of the tick barrier.

    An agent has passed tick ``k`` for this agent when its marker of ``k`` (or a later one)
    is in (:attr:`markers`), or when its host said it passed ``k`` without sending this
    agent anything (:meth:`host_mark`). Lockstep waits for every live member; realtime
    only for the current neighbours (:meth:`waiting_among`).
    """

    def __init__(self, members: Iterable[int]) -> None:
        self.members = frozenset(members)
        self.queues: dict[int, deque[Entry]] = {i: deque() for i in sorted(self.members)}
        """Per sender (0: every non-member): its frames waiting to be consumed."""
        self.filled: set[int] = set()
        """The keys of :attr:`queues` that may hold frames (a superset of the non-empty
        ones): a tick looks at these, not at every member's FIFO (a swarm of hundreds)."""
        self.markers: dict[int, int] = {}
        """Per sender: the newest MAVGUARD_TICK it sent this agent."""
        self.declared_ms: dict[int, int] = {}
        """Realtime, per sender: how late its host said it was in that marker
        (``MAVGUARD_TICK.late_ms``, 0 when on time): :meth:`late_pending`."""
        self.covered: dict[int, set[int]] = {}
        """Per tick not yet consumed: senders whose host said they passed the tick without
        sending this agent anything."""
        self.silent: set[int] = set()
        """Senders given up on (:meth:`give_up`), until they speak again."""
        self.gaps: dict[int, list[tuple[int, int]]] = {}
        """Lockstep: the ticks ``[start, end)`` in which a planned fault keeps an agent from
        sending (``bridge.faults``; end is huge for a crash): not waited for, never timed out."""
        self.gap_starts: list[tuple[int, int]] = []
        """``(agent, tick)`` of each planned gap the barrier reached, once, in order (the
        agent records them missing)."""
        self._noted: set[tuple[int, int]] = set()

    def waiting_for(self, tick: int) -> list[int]:
        """Lockstep: the live members that have not passed ``tick``, in id order."""
        # set differences first (C speed): once the hosts' markers are in, what is left to
        # look at one by one is the few senders that sent this agent frames
        rest = self.members
        if self.gaps:
            rest = rest - {i for i in self.gaps if self._in_gap(i, tick)}
        covered = self.covered.get(tick)
        if covered:
            rest = rest - covered
        if self.silent:
            rest = rest - self.silent
        marker = self.markers
        pool = [i for i in rest if marker.get(i, -1) < tick]
        pool.sort()
        return pool

    def late_pending(self, tick: int, agents: Iterable[int], alive: int) -> bool:
        """Realtime: one of ``agents`` has not passed ``tick``, its host declared itself late
        in its newest marker (``MAVGUARD_TICK.late_ms``), and that marker is at most
        ``alive`` ticks old (a sender that stopped, or one further behind than that, is not
        waited for)."""
        silent, marker, declared = self.silent, self.markers, self.declared_ms
        return any(declared.get(i, 0) and tick - alive <= marker.get(i, -1) < tick
                   for i in agents if i not in silent)

    def waiting_among(self, tick: int, agents: Iterable[int]) -> list[int]:
        """Realtime: those of ``agents`` (the neighbours) that have not passed ``tick``."""
        silent, marker = self.silent, self.markers
        return [i for i in agents if i not in silent and marker.get(i, -1) < tick]

    def _in_gap(self, agent: int, tick: int) -> bool:
        for start, end in self.gaps.get(agent, ()):
            if start <= tick < end:
                if tick == start and (agent, start) not in self._noted:
                    self._noted.add((agent, start))
                    self.gap_starts.append((agent, start))
                return True
        return False

    def host_mark(self, tick: int, senders: Iterable[int]) -> None:
        """A host marker: ``senders`` passed ``tick`` and sent this agent nothing for it."""
        covered = self.covered.setdefault(tick, set())
        covered.update(senders)
        if self.silent:
            self.silent.difference_update(covered)

    def give_up(self, agents: Iterable[int]) -> None:
        """Leave ``agents`` out of the barrier until they speak again (a timeout)."""
        self.silent.update(agents)

    def release(self, tick: int) -> None:
        """Forget the coverage of ``tick`` and earlier (consumed)."""
        covered = self.covered
        if covered:
            for t in [t for t in covered if t <= tick]:
                del covered[t]

    def take(self, sender: int) -> list[Entry]:
        """Take everything queued from ``sender`` out of its FIFO."""
        queue = self.queues[sender]
        out = list(queue)
        queue.clear()
        self.filled.discard(sender)
        return out

    def put_back(self, sender: int, entries: Sequence[Entry]) -> None:
        """Put entries taken by :meth:`take` back in front of ``sender``'s FIFO."""
        self.queues[sender].extendleft(reversed(entries))
        if entries:
            self.filled.add(sender)

    def drop_through(self, tick: int) -> int:
        """Drop every queued frame due at ``tick`` or earlier; returns how many."""
        lost = 0
        for queue in self.queues.values():
            while queue and queue[0][3] <= tick:
                queue.popleft()
                lost += 1
        return lost
