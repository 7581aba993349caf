"""UDP transport: one datagram socket per agent, every frame sent to every peer.

Each :meth:`UdpTransport.send` is one datagram per peer (a MAVLink frame is at
most 280 bytes). Loopback UDP keeps the order of one sender's datagrams and,
with the enlarged receive buffer and lockstep pacing, does not lose them; a
lost datagram would show as a missing frame, never as an error. Binding port 0
lets the OS pick a free port (``.address`` tells which), so parallel runs
never collide.

Strangers (:meth:`UdpTransport.limit_strangers`): a datagram from an address that is not
one of the run's endpoints (a flood from another socket) is sorted out by the kernel,
before any Python code reads it. The agent's socket and a second one, the *strangers'
socket*, form a ``SO_REUSEPORT`` group on the same address, and a classic BPF program
(``SO_ATTACH_REUSEPORT_CBPF``, :func:`steering_program`) picks the socket of each datagram
from its source address and port: an endpoint's goes to the agent's socket, anything else
to the strangers' socket. That socket has a small receive buffer (:data:`STRANGERS_RCVBUF`):
``recv`` takes at most ``per_window`` datagrams a window (an agent's tick) from it, the
kernel drops what does not fit and counts it in the socket's drop counter (``SO_MEMINFO``).
:attr:`UdpTransport.strangers_dropped` is those kernel drops plus the datagrams still
queued there at close; :attr:`UdpTransport.kernel_drops` the agent socket's own (a full
buffer). A flood then costs the agent no receive call at all, whatever its rate, and the
endpoints' datagrams are never dropped for it. Only where a datagram comes from decides,
never what it says: an endpoint's datagrams still pass every check. Without a limit
(``per_window=None``: the fuzz harness's ``--stranger-limit off``) there is one socket and
every datagram is read, strangers' counted in :attr:`UdpTransport.strangers_taken`.

The agent's socket is bound without ``SO_REUSEPORT`` (:func:`bound_socket`: a port already
in use fails as before); the option is set on it when the strangers' socket joins. The
launcher binds its agents' sockets itself (port 0) and hands them over to the host processes
(:meth:`UdpTransport.inherit`), so no other process can take a port between its choice and
the host's start. Another socket of the
same user that sets ``SO_REUSEPORT`` could then bind the port too; the program never picks
it, so it gets nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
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
"""Without a strangers' limit (every datagram read), datagrams one ``recv`` reads at most
(the rest stay queued for the next call): a flood at any rate cannot keep the receive loop
from returning."""
STRANGERS_RCVBUF_PER_DATAGRAM = 2048
"""Receive buffer bytes asked for the strangers' socket per datagram of the limit (the
kernel doubles the request; a datagram of up to 1.5 KB takes about 2 KB of it): about two ticks'
worth of a ground station's datagrams wait there, a flood's rest is dropped by the kernel."""
SO_ATTACH_REUSEPORT_CBPF = 51
SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8
_SKF_NET_OFF = -0x100000
"""Classic BPF: loads at this offset plus k read the IP header (``SKF_NET_OFF``)."""
_BPF_INSN = struct.Struct("=HBBI")
_LD_W_ABS, _LD_H_ABS, _LD_B_ABS, _LD_MEM = 0x20, 0x28, 0x30, 0x60
_ST, _AND_K, _JEQ_K, _RET_K = 0x02, 0x54, 0x15, 0x06
ENDPOINT_SOCKET = 0
STRANGERS_SOCKET = 1
"""Indexes in the ``SO_REUSEPORT`` group that :func:`steering_program` returns."""
_DONTWAIT = socket.MSG_DONTWAIT
_TIMEVAL = struct.Struct("@ll")


STRANGER_DATAGRAMS_PER_TICK = 4
"""The strangers' limit ``mavguard agent`` sets on each agent's socket: datagrams per
tick (a ground station talking to an agent directly sends a few a second; the agents
never answer a stranger's address, the relay is an endpoint); the kernel drops the rest,
counted in the agent summary's ``frames.stranger_datagrams_dropped`` (those taken:
``frames.stranger_datagrams``; each of those goes through every check, so the limit is
what a flood can cost a tick). ``MAVGUARD_STRANGERS_PER_TICK=N`` sets another limit,
``=off`` none (the fuzz harness, ``tools.fuzz_receive --stranger-limit``, to put every
hostile datagram through the checks)."""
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


def steering_program(known: Sequence[Address]) -> list[bytes]:
    """Classic BPF instructions (``struct sock_filter``) that return
    :data:`ENDPOINT_SOCKET` for an IPv4 datagram from one of ``known`` (numeric addresses)
    and :data:`STRANGERS_SOCKET` for any other (IP options included: no source port read).

    The source address is read at ``SKF_NET_OFF + 12``, the source port at
    ``SKF_NET_OFF + 20`` (an IP header of 20 bytes, checked first), so the program does
    not depend on where the packet data starts (the UDP header for a socket filter, the
    payload for a ``SO_REUSEPORT`` program)."""
    ins = _BPF_INSN.pack
    net = _SKF_NET_OFF & 0xFFFFFFFF
    prog = [ins(_LD_B_ABS, 0, 0, net), ins(_AND_K, 0, 0, 0x0F),
            ins(_JEQ_K, 1, 0, 5), ins(_RET_K, 0, 0, STRANGERS_SOCKET),
            ins(_LD_W_ABS, 0, 0, net + 12), ins(_ST, 0, 0, 0),
            ins(_LD_H_ABS, 0, 0, net + 20), ins(_ST, 0, 0, 1)]
    for host, port in dict.fromkeys(known):
        ip = struct.unpack("!I", socket.inet_aton(host))[0]
        prog += [ins(_LD_MEM, 0, 0, 0), ins(_JEQ_K, 0, 3, ip), ins(_LD_MEM, 0, 0, 1),
                 ins(_JEQ_K, 0, 1, int(port)), ins(_RET_K, 0, 0, ENDPOINT_SOCKET)]
    prog.append(ins(_RET_K, 0, 0, STRANGERS_SOCKET))
    return prog


def attach_program(sock: socket.socket, option: int, program: Sequence[bytes]) -> None:
    """``setsockopt(SOL_SOCKET, option, struct sock_fprog)`` for classic BPF
    ``program`` (the kernel copies it: the buffer need not outlive the call)."""
    code = ctypes.create_string_buffer(b"".join(program))
    fprog = struct.pack("@HP", len(program), ctypes.addressof(code))
    sock.setsockopt(socket.SOL_SOCKET, option, fprog)


def socket_drops(sock: socket.socket) -> int:
    """The kernel's drop counter of ``sock`` (``sk_drops``: a full receive buffer, a
    filter's verdict), from ``SO_MEMINFO``."""
    raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 9)
    return int(struct.unpack(f"@{len(raw) // 4}I", raw)[_SK_MEMINFO_DROPS])


def bound_socket(bind: Address = ("127.0.0.1", 0)) -> socket.socket:
    """An IPv4 UDP socket bound to ``bind`` (port 0: a free port the kernel picks), without
    ``SO_REUSEPORT``: a port already in use fails (TransportError), and port 0 never lands
    in another socket's ``SO_REUSEPORT`` group (the kernel's free-port search skips only
    ports it could not share). :meth:`UdpTransport.limit_strangers` sets the option later."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(bind)
    except OSError as exc:
        sock.close()
        raise TransportError(f"cannot bind udp {bind[0]}:{bind[1]}: {exc}") from exc
    return sock


class UdpTransport(TransportBase):
    """One UDP socket bound to ``bind`` broadcasting to ``peers``.

    Parameters
    ----------
    bind
        Local address; port 0 picks a free port.
    peers
        Addresses every frame is sent to (this socket's own address is skipped).
    sock
        A bound IPv4 UDP socket to use instead of binding ``bind`` (the transport owns it
        from now on): :func:`bound_socket`, or :meth:`inherit` of one a launcher handed
        over.
    """

    def __init__(self, bind: Address = ("127.0.0.1", 0), peers: Sequence[Address] = (), *,
                 sock: socket.socket | None = None) -> None:
        super().__init__()
        if sock is None:
            sock = bound_socket(bind)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_BYTES)
            # blocking: recv waits in recv itself (SO_RCVTIMEO) instead of select + recv;
            # every other call passes MSG_DONTWAIT
            sock.setblocking(True)
        except OSError as exc:
            sock.close()
            raise TransportError(f"cannot use udp socket {sock.fileno()}: {exc}") from exc
        self._sock = sock
        host, port = sock.getsockname()[:2]
        self._address: Address = (host, port)
        self._peers: tuple[Address, ...] = ()
        self._rcvtimeo_us = -1
        self.send_errors = 0
        self._known: frozenset[Address] | None = None
        self._strangers: socket.socket | None = None
        self._budget = 0
        self._window_ns = 0
        self._window_end = 0
        self._left = 0
        self._buf = bytearray(MAX_DATAGRAM)
        self.strangers_taken = 0
        """Datagrams from strangers returned (within the limit, :meth:`limit_strangers`)."""
        self._strangers_closed_drops = 0
        self._kernel_drops_at_close = 0
        self._kernel_drops_before = 0
        """The socket's kernel drops before this transport took it (an inherited one)."""
        with contextlib.suppress(OSError):
            self._kernel_drops_before = socket_drops(sock)
        self.set_peers(peers)

    @classmethod
    def inherit(cls, fd: int, peers: Sequence[Address] = ()) -> UdpTransport:
        """The transport of a bound IPv4 UDP socket that this process inherited as file
        descriptor ``fd`` (:func:`bound_socket` in the launcher, passed to the host with
        ``pass_fds``); TransportError when ``fd`` is not one."""
        try:
            sock = socket.socket(fileno=fd)
        except OSError as exc:
            raise TransportError(f"no inherited udp socket at fd {fd}: {exc}") from exc
        if sock.family != socket.AF_INET or sock.type != socket.SOCK_DGRAM:
            sock.detach()  # not ours to close
            raise TransportError(f"fd {fd} is not an IPv4 UDP socket")
        if sock.getsockname()[1] == 0:
            sock.close()
            raise TransportError(f"the inherited udp socket at fd {fd} is not bound")
        sock.set_inheritable(False)  # this process's own from now on (pass_fds set it)
        return cls(peers=peers, sock=sock)

    def discard_queued(self) -> int:
        """Drop every datagram queued on the agent's socket (an inherited socket that other
        processes held: what reached it before this process took it); returns how many.
        They count as neither received nor dropped, as if the socket were bound now."""
        if self.closed:
            raise TransportError("discard_queued on a closed UDP transport")
        left = len(self._drain())
        with contextlib.suppress(OSError):
            self._kernel_drops_before = socket_drops(self._sock)
        return left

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

    def limit_strangers(self, known: Sequence[Address], per_window: int | None,
                        window_s: float) -> None:
        """Return at most ``per_window`` datagrams per ``window_s`` from addresses not in
        ``known`` (the run's endpoints), the kernel dropping and counting the rest; None:
        every datagram read, strangers' counted (module docstring). Called again (other
        endpoints, another limit), it replaces the kernel's program."""
        if self.closed:
            raise TransportError("limit_strangers on a closed UDP transport")
        self._known = frozenset((socket.gethostbyname(h), int(p)) for h, p in known)
        self._window_ns = max(1, int(window_s * 1e9))
        self._window_end = 0
        if per_window is None:
            self._close_strangers()
            self._budget = self._left = 1 << 62
            return
        self._budget = self._left = max(0, int(per_window))
        try:
            if self._strangers is None:
                self._strangers = self._open_strangers(self._budget)
            attach_program(self._sock, SO_ATTACH_REUSEPORT_CBPF,
                           steering_program(sorted(self._known)))
        except OSError as exc:
            self._close_strangers()
            raise TransportError(f"cannot steer strangers' datagrams of udp "
                                 f"{self._address[0]}:{self._address[1]}: {exc}") from exc

    def _open_strangers(self, budget: int) -> socket.socket:
        """The strangers' socket, in a ``SO_REUSEPORT`` group with the agent's."""
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF,
                            max(1, budget) * STRANGERS_RCVBUF_PER_DATAGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind(self._address)
        except OSError:
            sock.close()
            raise
        return sock

    def _close_strangers(self) -> None:
        """Count what the strangers' socket still holds as dropped, and close it."""
        sock = self._strangers
        if sock is None:
            return
        self._strangers = None
        with contextlib.suppress(OSError):  # from now on everything to the agent's socket
            attach_program(self._sock, SO_ATTACH_REUSEPORT_CBPF,
                           [_BPF_INSN.pack(_RET_K, 0, 0, ENDPOINT_SOCKET)])
        left = errors = 0
        while errors < 16:  # bounded: the buffer is small and nothing reaches it any more
            try:
                sock.recv_into(self._buf, MAX_DATAGRAM, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error the kernel filed on this socket of the group
                errors += 1
                continue
            left += 1
        with contextlib.suppress(OSError):
            left += socket_drops(sock)
        self._strangers_closed_drops += left
        sock.close()

    @property
    def strangers_dropped(self) -> int:
        """Datagrams from strangers dropped over the limit: the kernel's drops on the
        strangers' socket, and what it still held when it closed."""
        sock = self._strangers
        live = 0
        if sock is not None:
            with contextlib.suppress(OSError):
                live = socket_drops(sock)
        return self._strangers_closed_drops + live

    @property
    def kernel_drops(self) -> int:
        """Datagrams the kernel dropped on this transport's own socket (a full buffer)."""
        if self.closed:
            return self._kernel_drops_at_close
        return socket_drops(self._sock) - self._kernel_drops_before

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
        if self._strangers is not None:
            out = self._take_strangers()
            out += self._recv_plain(timeout_s if not out else 0.0)
            self.frames_received += len(out)
            return out
        if self._known is not None:
            return self._recv_counted(timeout_s)
        out = self._recv_plain(timeout_s)
        self.frames_received += len(out)
        return out

    def _recv_plain(self, timeout_s: float) -> list[bytes]:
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
        return out

    def _take_strangers(self) -> list[bytes]:
        """Up to the window's remaining limit from the strangers' socket; one failing
        read at most per window when it is empty (a stranger's datagram then waits for
        the next window)."""
        now = time.monotonic_ns()
        if now >= self._window_end:
            self._window_end = now + self._window_ns
            self._left = self._budget
        out: list[bytes] = []
        if self._left <= 0:
            return out
        recv = self._strangers.recv  # type: ignore[union-attr]
        while self._left > 0:
            try:
                out.append(recv(MAX_DATAGRAM, _DONTWAIT))
            except OSError:  # empty (or an error reported for an earlier send)
                self._left = 0
                break
            self._left -= 1
        self.strangers_taken += len(out)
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

    def _recv_counted(self, timeout_s: float) -> list[bytes]:
        """:meth:`recv` without a strangers' limit but with the endpoints known: every
        datagram returned, strangers' counted in :attr:`strangers_taken`."""
        out: list[bytes] = []
        recv_from = self._sock.recvfrom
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
                data, addr = recv_from(MAX_DATAGRAM, flags)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                errors += 1
                flags = _DONTWAIT
                continue
            flags = _DONTWAIT  # the first one waited: the rest is what is queued
            if addr not in known:
                self.strangers_taken += 1
            out.append(data)
        self.frames_received += len(out)
        return out

    def close(self) -> None:
        if not self.closed:
            self._close_strangers()
            with contextlib.suppress(OSError):
                self._kernel_drops_at_close = socket_drops(self._sock) - self._kernel_drops_before
            super().close()
            self._sock.close()
