"""In-memory transport for unit tests: a hub and one endpoint per agent.

Same semantics as the real transports (broadcast to every other endpoint, or to those
:meth:`MemoryTransport.set_audience` names; order per sender kept, no own frames);
thread-safe, so tests may run agents in threads.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable

from agents.errors import TransportError
from bridge.transport.base import TransportBase


class MemoryHub:
    """Connects :class:`MemoryTransport` endpoints; ``endpoint(sysid)`` makes one."""

    def __init__(self) -> None:
        self._mutex = threading.RLock()
        self._lock = threading.Condition(self._mutex)
        """Held (as ``_mutex``, the same lock) to touch any endpoint's queue."""
        self._waiting = 0
        """Receivers blocked in ``recv`` now: a send wakes them only when there are any."""
        self._endpoints: dict[int, MemoryTransport] = {}

    def endpoint(self, sysid: int) -> MemoryTransport:
        with self._lock:
            if sysid in self._endpoints:
                raise TransportError(f"memory hub already has an endpoint {sysid}")
            ep = MemoryTransport(self, sysid)
            self._endpoints[sysid] = ep
            return ep

    def _broadcast(self, sender: int, data: bytes,
                   to: frozenset[int] | None = None) -> None:
        with self._mutex:
            endpoints = self._endpoints
            if to is None:
                for sysid, ep in endpoints.items():
                    if sysid != sender:
                        ep._queue.append(data)
            else:  # an audience (the sparse fan-out): its members only, not all N
                for sysid in to:
                    member = endpoints.get(sysid)
                    if member is not None and sysid != sender:
                        member._queue.append(data)
            if self._waiting:
                self._lock.notify_all()

    def _remove(self, sysid: int) -> None:
        with self._lock:
            self._endpoints.pop(sysid, None)


MemoryBus = MemoryHub
"""Alias used by ``bridge.inprocess.run_swarm_inprocess``."""


class MemoryTransport(TransportBase):
    """One endpoint of a :class:`MemoryHub`."""

    def __init__(self, hub: MemoryHub, sysid: int) -> None:
        super().__init__()
        self.hub = hub
        self.sysid = sysid
        self._queue: deque[bytes] = deque()
        self._to: frozenset[int] | None = None

    def set_audience(self, ids: Iterable[int] | None) -> None:
        """Send the next messages to endpoints ``ids`` only (None: to every other one), as
        the runtime's sparse fan-out points a UDP socket at its neighbours."""
        self._to = None if ids is None else frozenset(ids)

    def send(self, data: bytes) -> None:
        if self.closed:
            raise TransportError("send on a closed transport")
        self.frames_sent += 1
        self.hub._broadcast(self.sysid, bytes(data), self._to)

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        if self.closed:
            raise TransportError("recv on a closed memory transport")
        hub = self.hub
        with hub._mutex:
            if not self._queue and timeout_s > 0:
                lock = hub._lock
                deadline = time.monotonic() + timeout_s
                while not self._queue:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    hub._waiting += 1
                    try:
                        lock.wait(left)
                    finally:
                        hub._waiting -= 1
            out = list(self._queue)
            self._queue.clear()
        self.frames_received += len(out)
        return out

    def close(self) -> None:
        if not self.closed:
            super().close()
            self.hub._remove(self.sysid)
