"""The lockstep (FIFO) receive path of ZenohTransport on real Zenoh sessions.

Timeouts stay bounded (the receive timer wakes a blocked ``recv``), the timer's
empty wake samples never surface as frames nor leave the session, a burst
arrives whole and in order, and opening a transport leaves the environment as
it was. Every wait has a deadline.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from bridge.transport.zenoh import ZenohTransport, keyexpr_wake, subscription_keyexpr

DEADLINE_S = 10.0


def _ep() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _connected(run: str) -> tuple[ZenohTransport, ZenohTransport]:
    """Two lockstep transports whose route a -> b carries samples (warm-up drained)."""
    ep = _ep()
    a = ZenohTransport(run, 1, listen=[ep])
    b = ZenohTransport(run, 2, connect=[ep])
    assert b.wait_for_peers([1], DEADLINE_S) == frozenset()
    t0 = time.monotonic()
    a.send(b"warm")
    while not b.recv(0.1) and time.monotonic() - t0 < DEADLINE_S:
        a.send(b"warm")
    while b.recv(0.2):
        pass
    return a, b


def test_wake_key_matches_the_subscription_and_is_not_an_agent() -> None:
    assert keyexpr_wake("r") == "mavguard/r/uav/wake/tx"
    assert subscription_keyexpr("r").replace("*", "wake") == keyexpr_wake("r")


@pytest.mark.parametrize("timeout_s", [0.02, 0.1, 0.3])
def test_recv_with_nothing_returns_after_about_the_timeout(timeout_s: float) -> None:
    with ZenohTransport("fifo-timeout", 1) as t:
        for _ in range(3):
            t0 = time.monotonic()
            assert t.recv(timeout_s, want=5) == []
            took = time.monotonic() - t0
            assert timeout_s * 0.9 <= took < timeout_s + 0.1
        assert t.frames_received == 0  # the timer's wake samples are no frames
        t0 = time.monotonic()
        assert t.recv(0) == []  # never blocks
        assert time.monotonic() - t0 < 0.05


def test_a_shorter_timeout_after_a_long_one_is_kept() -> None:
    """The timer sleeps towards an earlier, longer deadline; a shorter one must still wake."""
    a, b = _connected("fifo-short")
    with a, b:
        a.send(b"x")
        t0 = time.monotonic()
        assert b.recv(5.0) == [b"x"]  # returns on the sample; the timer sleeps towards +5 s
        assert time.monotonic() - t0 < 2.0
        t0 = time.monotonic()
        assert b.recv(0.05) == []
        assert time.monotonic() - t0 < 0.5
        # a want that is never met ends at the deadline with what came meanwhile
        later = threading.Timer(0.05, a.send, (b"y",))
        t0 = time.monotonic()
        later.start()
        got = b.recv(0.3, want=3)
        took = time.monotonic() - t0
        later.join()
        assert got == [b"y"]
        assert 0.27 <= took < 1.0


def test_burst_arrives_whole_in_order_and_no_wake_leaves_the_session() -> None:
    a, b = _connected("fifo-burst")
    with a, b:
        for _ in range(3):  # a's timer puts wake samples; b must never see them
            assert a.recv(0.02) == []
        frames = [i.to_bytes(4, "little") * 8 for i in range(3000)]
        received_before = b.frames_received
        for f in frames:
            a.send(f)
        got: list[bytes] = []
        t0 = time.monotonic()
        while len(got) < len(frames) and time.monotonic() - t0 < DEADLINE_S:
            got += b.recv(0.2, want=len(frames) - len(got))
        assert got == frames
        assert b.recv(0.1) == []  # nothing else: no empty samples from a's timer
        assert b.frames_received == received_before + len(frames)


def test_a_burst_larger_than_the_old_channel_is_not_lost() -> None:
    """100 000 frames sent before the receiver drains any: with a 65 536-sample channel
    zenoh's thread blocked, the publisher's link was closed and a third were lost."""
    a, b = _connected("fifo-big-burst")
    with a, b:
        n = 100_000
        for i in range(n):
            a.send(i.to_bytes(4, "little"))
        got: list[bytes] = []
        t0 = time.monotonic()
        while len(got) < n and time.monotonic() - t0 < DEADLINE_S:
            got += b.recv(0.5)
        assert len(got) == n
        assert got == [i.to_bytes(4, "little") for i in range(n)]


def test_own_frames_and_environment() -> None:
    before = os.environ.get("ZENOH_RUNTIME")
    with ZenohTransport("fifo-own", 1) as t:
        assert os.environ.get("ZENOH_RUNTIME") == before  # restored after the open
        t.send(b"mine")
        assert t.recv(0.2) == []


def test_close_stops_the_timer_thread() -> None:
    t = ZenohTransport("fifo-close", 1)
    assert t.recv(0.01) == []
    thread = t._waker._thread if t._waker is not None else None
    assert thread is not None and thread.is_alive()
    t.close()
    assert not thread.is_alive()
