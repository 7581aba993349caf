"""UDP transport: one datagram socket per agent, every frame sent to every peer.

Each :meth:`UdpTransport.send` is one datagram per peer (a MAVLink frame is at
most 280 bytes). Loopback UDP keeps the order of one sender's datagrams and,
with the enlarged receive buffer and lockstep pacing, does not lose them; a
lost datagram would show as a missing frame, never as an error. Binding port 0
lets the OS pick a free port (``.address`` tells which), so parallel runs
never collide.

Strangers (:meth:`UdpTransport.limit_strangers`): a datagram from an address that is not
one of the run's endpoints (a flood from another socket) costs the genuine frames queued
behind it in the same socket the work done on it before the checks reject it. With a
limit, at most ``per_window`` strangers' datagrams per window (an agent's tick) are
returned; the rest are read into one reusable buffer and dropped unsplit, counted in
:attr:`UdpTransport.strangers_dropped` (datagrams) and ``strangers_dropped_bytes``: a
flood then costs a receive call per datagram, and the endpoints' datagrams are never
dropped. Only where a datagram comes from decides, never what it says: an endpoint's
datagrams still pass every check.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import struct
import time
from collections.abc import Sequence

from agents.errors import TransportError
from bridge.transport.base import TransportBase

Address = tuple[str, int]
RECV_BUFFER_BYTES = 4 * 1024 * 1024
MAX_DATAGRAM = 65535
SEND_BLOCK_LIMIT_S = 1.0
"""How long ``send`` waits for socket buffer space before dropping a datagram."""
MAX_READS_PER_CALL = 4096
"""With a strangers' limit, datagrams one ``recv`` reads at most (the rest stay queued for
the next call): a flood at any rate cannot keep the receive loop from returning."""
_DONTWAIT = socket.MSG_DONTWAIT
_TIMEVAL = struct.Struct("@ll")


STRANGER_DATAGRAMS_PER_TICK = 64
"""The strangers' limit ``mavguard agent`` sets on each agent's socket: datagrams per
tick (a ground station talking to an agent directly sends a few a second); the rest are
dropped unsplit, counted in the agent summary's ``frames.stranger_datagrams_dropped``
(those taken: ``frames.stranger_datagrams``). ``MAVGUARD_STRANGERS_PER_TICK=N`` sets
another limit, ``=off`` none (the fuzz harness, ``tools.fuzz_receive --stranger-limit``,
to put every hostile datagram through the checks)."""
STRANGERS_ENV = "MAVGUARD_STRANGERS_PER_TICK"


def stranger_limit() -> int | None:
    """The strangers' datagrams per tick (:data:`STRANGER_DATAGRAMS_PER_TICK`, or the
    environment's), None for no limit; ConfigError for a value that is neither."""
    from agents.errors import ConfigError

    text = os.environ.get(STRANGERS_ENV, "").strip()
    if not text:
        return STRANGER_DATAGRAMS_PER_TICK
    if text == "off":
        return None
    if not text.isdigit():
        raise ConfigError(f"{STRANGERS_ENV} must be a number of datagrams or 'off', "
                          f"got {text!r}")
    return int(text)


class UdpTransport(TransportBase):
    """One UDP socket bound to ``bind`` broadcasting to ``peers``.

    Parameters
    ----------
    bind
        Local address; port 0 picks a free port.
    peers
        Addresses every frame is sent to (this socket's own address is skipped).
    """

    def __init__(self, bind: Address = ("127.0.0.1", 0), peers: Sequence[Address] = ()) -> None:
        super().__init__()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_BYTES)
            sock.bind(bind)
            # blocking: recv waits in recv itself (SO_RCVTIMEO) instead of select + recv;
            # every other call passes MSG_DONTWAIT
            sock.setblocking(True)
        except OSError as exc:
            sock.close()
            raise TransportError(f"cannot bind udp {bind[0]}:{bind[1]}: {exc}") from exc
        self._sock = sock
        host, port = sock.getsockname()[:2]
        self._address: Address = (host, port)
        self._peers: tuple[Address, ...] = ()
        self._rcvtimeo_us = -1
        self.send_errors = 0
        self._known: frozenset[Address] | None = None
        self._budget = 0
        self._window_ns = 0
        self._window_end = 0
        self._left = 0
        self._buf = bytearray(MAX_DATAGRAM)
        self.strangers_taken = 0
        """Datagrams from strangers returned within the limit (:meth:`limit_strangers`)."""
        self.strangers_dropped = 0
        """Datagrams from strangers dropped over the limit."""
        self.strangers_dropped_bytes = 0
        self.set_peers(peers)

    @property
    def address(self) -> Address:
        """The bound ``(host, port)``."""
        return self._address

    def fileno(self) -> int:
        """The socket's file descriptor (for a host waiting on several sockets at once)."""
        return self._sock.fileno()

    @property
    def peers(self) -> tuple[Address, ...]:
        return self._peers

    def set_peers(self, peers: Sequence[Address]) -> None:
        """Replace the peer list (own address dropped, duplicates removed, order kept)."""
        own = self._address
        seen: dict[Address, None] = {}
        for host, port in peers:
            addr = (socket.gethostbyname(host), int(port))
            if addr != own:
                seen[addr] = None
        self._peers = tuple(seen)

    def limit_strangers(self, known: Sequence[Address], per_window: int,
                        window_s: float) -> None:
        """Return at most ``per_window`` datagrams per ``window_s`` from addresses not in
        ``known`` (the run's endpoints); drop and count the rest (module docstring)."""
        self._known = frozenset((socket.gethostbyname(h), int(p)) for h, p in known)
        self._budget = self._left = max(0, int(per_window))
        self._window_ns = max(1, int(window_s * 1e9))
        self._window_end = 0

    def use_peers(self, peers: tuple[Address, ...]) -> None:
        """Switch to a peer tuple earlier returned by :attr:`peers` (no resolution)."""
        self._peers = peers

    def send(self, data: bytes) -> None:
        """Send ``data`` as one datagram to every peer.

        A peer that cannot be reached is counted in ``send_errors`` (it may have
        exited); only a closed transport raises.
        """
        if self.closed:
            raise TransportError("send on a closed UDP transport")
        sendto = self._sock.sendto
        for peer in self._peers:
            try:
                sendto(data, _DONTWAIT, peer)
            except BlockingIOError:
                self._send_when_writable(data, peer)
            except OSError:
                self.send_errors += 1
        self.frames_sent += 1

    def _send_when_writable(self, data: bytes, peer: Address) -> None:
        _, writable, _ = select.select([], [self._sock], [], SEND_BLOCK_LIMIT_S)
        try:
            if not writable:
                raise BlockingIOError
            self._sock.sendto(data, _DONTWAIT, peer)
        except OSError:
            self.send_errors += 1

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        """All queued datagrams, waiting up to ``timeout_s`` for the first one (``want``
        is ignored: the wait ends at the first datagram)."""
        if self.closed:
            raise TransportError("recv on a closed UDP transport")
        if self._known is not None:
            return self._recv_limited(timeout_s)
        if timeout_s > 0:
            # one blocking recv bounded by SO_RCVTIMEO: it returns at once when a datagram
            # is queued (no select, and no failing non-blocking recv before it)
            self._set_rcvtimeo(timeout_s)
            try:
                out = [self._sock.recv(MAX_DATAGRAM)]
            except (BlockingIOError, InterruptedError):  # timed out
                out = []
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                out = self._drain()
            else:
                out += self._drain()
        else:
            out = self._drain()
        self.frames_received += len(out)
        return out

    def _set_rcvtimeo(self, timeout_s: float) -> None:
        usec = max(1, int(timeout_s * 1e6))  # a zero timeval would mean "block forever"
        if usec != self._rcvtimeo_us:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                  _TIMEVAL.pack(usec // 1_000_000, usec % 1_000_000))
            self._rcvtimeo_us = usec

    def _drain(self) -> list[bytes]:
        out: list[bytes] = []
        recv = self._sock.recv
        errors = 0
        while errors < 16:
            try:
                out.append(recv(MAX_DATAGRAM, _DONTWAIT))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                errors += 1
        return out

    def _recv_limited(self, timeout_s: float) -> list[bytes]:
        """:meth:`recv` with the strangers' limit: each datagram read into one buffer,
        copied out only when it is kept."""
        now = time.monotonic_ns()
        if now >= self._window_end:
            self._window_end = now + self._window_ns
            self._left = self._budget
        out: list[bytes] = []
        recv_into = self._sock.recvfrom_into
        buf = self._buf
        view = memoryview(buf)
        known = self._known
        assert known is not None
        flags = 0
        if timeout_s > 0:
            self._set_rcvtimeo(timeout_s)
        else:
            flags = _DONTWAIT
        errors = reads = 0
        while errors < 16 and reads < MAX_READS_PER_CALL:
            reads += 1
            try:
                n, addr = recv_into(buf, MAX_DATAGRAM, flags)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                errors += 1
                flags = _DONTWAIT
                continue
            flags = _DONTWAIT  # the first one waited: the rest is what is queued
            if addr in known:
                out.append(bytes(view[:n]))
            elif self._left > 0:
                self._left -= 1
                self.strangers_taken += 1
                out.append(bytes(view[:n]))
            else:
                self.strangers_dropped += 1
                self.strangers_dropped_bytes += n
        self.frames_received += len(out)
        return out

    def close(self) -> None:
        if not self.closed:
            super().close()
            self._sock.close()
