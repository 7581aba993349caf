"""UdpTransport's blocking recv (SO_RCVTIMEO instead of select): same semantics as before."""

from __future__ import annotations

import threading
import time

from bridge.transport.udp import UdpTransport


def test_recv_returns_everything_queued_and_never_blocks_at_zero() -> None:
    with UdpTransport() as a, UdpTransport() as b:
        a.set_peers([b.address])
        assert b.recv(0.0) == []
        for k in range(5):
            a.send(bytes([k]) * (k + 1))
        time.sleep(0.05)
        assert b.recv(0.0) == [bytes([k]) * (k + 1) for k in range(5)]
        for k in range(3):
            a.send(bytes([k]))
        time.sleep(0.05)
        assert b.recv(1.0, want=7) == [b"\x00", b"\x01", b"\x02"]  # no wait when queued
        assert b.frames_received == 8


def test_recv_wakes_at_the_first_datagram_and_respects_each_timeout() -> None:
    with UdpTransport() as a, UdpTransport() as b:
        a.set_peers([b.address])
        for timeout in (0.03, 0.08, 0.03):  # the socket timeout follows each call
            start = time.monotonic()
            assert b.recv(timeout) == []
            assert timeout * 0.8 <= time.monotonic() - start < timeout + 0.5
        timer = threading.Timer(0.05, a.send, args=(b"late",))
        timer.start()
        try:
            start = time.monotonic()
            got = b.recv(2.0)
            waited = time.monotonic() - start
        finally:
            timer.join()
        assert got == [b"late"] and waited < 1.0
        a.send(b"y")  # the socket still works afterwards
        assert b.recv(1.0) == [b"y"]


def test_tiny_timeout_does_not_block_forever() -> None:
    with UdpTransport() as b:
        start = time.monotonic()
        assert b.recv(1e-9) == []  # a zero timeval would block forever
        assert time.monotonic() - start < 0.5
