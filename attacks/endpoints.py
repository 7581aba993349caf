"""The proxy's two sides: thin UDP and Zenoh endpoints behind one small interface.

URIs
----
``udp:HOST:PORT``
    As ``--listen``: bind there, remember the address of the last client that
    sent a datagram, send replies to it. As ``--forward``: send to HOST:PORT
    from an ephemeral port and take whatever comes back on that port.
``zenoh:KEYEXPR``
    Subscribe to KEYEXPR (frames from remote sessions only, so the proxy never
    hears itself) and publish on KEYEXPR. A key with wildcards can only be
    read; frames for it are counted ``unroutable``. The session is a peer with
    the given connect/listen endpoints, multicast scouting off.

Every endpoint has a ``fileno()`` that becomes readable when data is queued
(sockets natively; Zenoh through a self-pipe), so the proxy waits on both
sides with one selector and no busy loop.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol

from agents.errors import ConfigError, TransportError
from bridge.udp_uri import parse_udp

MAX_DATAGRAM = 65535


class Endpoint(Protocol):
    """One side of the proxy."""

    name: str
    counters: dict[str, int]

    def fileno(self) -> int: ...
    def recv_nowait(self) -> list[bytes]: ...
    def send(self, data: bytes) -> None: ...
    def close(self) -> None: ...


def _recv_batch(sock: socket.socket) -> list[tuple[bytes, Any]]:
    """Up to 256 queued datagrams ``(data, sender address)`` of a non-blocking socket.

    An ``OSError`` (ICMP port unreachable from an old client, or nobody listening
    at a forward address yet) skips to the next datagram.
    """
    out: list[tuple[bytes, Any]] = []
    while len(out) < 256:
        try:
            out.append(sock.recvfrom(MAX_DATAGRAM))
        except (BlockingIOError, InterruptedError):
            break
        except OSError:
            continue
    return out


class UdpListen:
    """Bound socket; replies go to the last client address."""

    def __init__(self, host: str, port: int) -> None:
        self.name = f"udp-listen:{host}:{port}"
        self.counters = {"received": 0, "sent": 0, "no_client": 0, "send_errors": 0}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise TransportError(f"cannot bind udp:{host}:{port}: {exc}") from exc
        self.sock.setblocking(False)
        self.client: tuple[str, int] | None = None

    @property
    def address(self) -> tuple[str, int]:
        addr = self.sock.getsockname()
        return addr[0], addr[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_nowait(self) -> list[bytes]:
        got = _recv_batch(self.sock)
        if got:
            self.client = got[-1][1]
        self.counters["received"] += len(got)
        return [data for data, _addr in got]

    def send(self, data: bytes) -> None:
        if self.client is None:
            self.counters["no_client"] += 1
            return
        try:
            self.sock.sendto(data, self.client)
            self.counters["sent"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def close(self) -> None:
        self.sock.close()


class UdpForward:
    """Ephemeral socket sending to a fixed address; replies come back on it."""

    def __init__(self, host: str, port: int) -> None:
        self.name = f"udp-forward:{host}:{port}"
        self.counters = {"received": 0, "sent": 0, "send_errors": 0}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.peer = (socket.gethostbyname(host), port)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            self.sock.bind(("127.0.0.1" if self.peer[0] == "127.0.0.1" else "0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            raise TransportError(f"cannot open udp:{host}:{port}: {exc}") from exc
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_nowait(self) -> list[bytes]:
        got = _recv_batch(self.sock)
        self.counters["received"] += len(got)
        return [data for data, _addr in got]

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
            self.counters["sent"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def close(self) -> None:
        self.sock.close()


def zenoh_config_json(*, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> str:
    """Peer-mode session config: explicit endpoints, multicast off, gossip on."""
    conf: dict[str, Any] = {
        "mode": "peer",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
    }
    return json.dumps(conf)


class ZenohSide:
    """Subscribe + publish on one key expression of a Zenoh session."""

    def __init__(self, session: Any, key: str, *, owns_session: bool = False) -> None:
        import zenoh

        if not key:
            raise ConfigError("bad Zenoh URI 'zenoh:' (want zenoh:KEYEXPR)")
        self.name = f"zenoh:{key}"
        self.counters = {"received": 0, "sent": 0, "unroutable": 0}
        self.session = session
        self._owns_session = owns_session
        self._queue: deque[bytes] = deque()
        self._lock = threading.Lock()
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._signalled = False
        self.publisher = None
        if "*" not in key and "$" not in key:
            self.publisher = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.subscriber = self.session.declare_subscriber(
            key, self._on_sample, allowed_origin=zenoh.Locality.REMOTE)

    def _on_sample(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self._queue.append(data)
            if self._signalled:
                return
            self._signalled = True
        try:
            os.write(self._wfd, b"\0")
        except OSError:
            pass

    def fileno(self) -> int:
        return self._rfd

    def recv_nowait(self) -> list[bytes]:
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            self._signalled = False
            try:
                while os.read(self._rfd, 4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        self.counters["received"] += len(out)
        return out

    def send(self, data: bytes) -> None:
        if self.publisher is None:
            self.counters["unroutable"] += 1
            return
        self.publisher.put(data)
        self.counters["sent"] += 1

    def close(self) -> None:
        try:
            self.subscriber.undeclare()
            if self.publisher is not None:
                self.publisher.undeclare()
            if self._owns_session:
                self.session.close()
        finally:
            os.close(self._rfd)
            os.close(self._wfd)


def open_zenoh_session(*, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> Any:
    """A peer session on explicit endpoints (``bridge.transport.zenoh`` settings).

    Raises ConfigError for a malformed endpoint, TransportError when it cannot open.
    """
    from bridge.transport.zenoh import open_session, zenoh_config

    return open_session(zenoh_config("peer", listen=listen, connect=connect))


def open_endpoint(uri: str, *, listen_side: bool, zenoh_session: Any = None) -> Endpoint:
    """Open the endpoint a URI names (see the module doc).

    ``zenoh_session`` is the (shared) session for ``zenoh:`` URIs; both sides
    of a proxy use one session so they can share listen endpoints.
    """
    if uri.startswith("udp:"):
        host, port = parse_udp(uri)
        return UdpListen(host, port) if listen_side else UdpForward(host, port)
    if uri.startswith("zenoh:"):
        if zenoh_session is None:
            raise ConfigError(f"{uri!r} needs a Zenoh session")
        return ZenohSide(zenoh_session, uri[len("zenoh:"):])
    raise ConfigError(f"bad URI {uri!r} (want udp:HOST:PORT or zenoh:KEYEXPR)")
