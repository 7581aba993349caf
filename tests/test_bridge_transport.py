"""Transports on real loopback sockets and real Zenoh sessions (and the in-memory hub).

Every wait is on a received count with a deadline, never a fixed sleep.
"""

from __future__ import annotations

import json
import queue
import socket
import threading
import time
from collections.abc import Sequence

import numpy as np
import pytest
import zenoh

from agents.config import SigningConfig
from agents.errors import ConfigError, TransportError
from bridge import codec
from bridge.link import Link
from bridge.stages import Chain, FunctionStage
from bridge.transport import Transport
from bridge.transport.memory import MemoryHub
from bridge.transport.udp import UdpTransport
from bridge.transport.zenoh import (
    ZenohTransport,
    keyexpr,
    open_router,
    subscription_keyexpr,
    zenoh_config,
)

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
DEADLINE_S = 10.0
FRAMES = 50


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _state(sysid: int, k: int):
    return codec.state_message(np.array([float(sysid), float(k), 0.0, 0.0]), 2, k, 50)


def _exchange(
    transports: Sequence[Transport],
    sysids: Sequence[int],
    signing: SigningConfig | None,
    frames: int = FRAMES,
) -> None:
    """Every agent sends ``frames`` states; every other agent must get all, in order."""
    links = {s: Link(s, signing=signing) for s in sysids}
    for k in range(frames):
        for t, s in zip(transports, sysids, strict=True):
            t.send(links[s].encode(_state(s, k), k * 20_000_000))
    got: dict[int, dict[int, list[int]]] = {s: {} for s in sysids}
    want = frames * (len(sysids) - 1)
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline and any(links[s].counters.accepted < want for s in sysids):
        for t, s in zip(transports, sysids, strict=True):
            for data in t.recv(0.01):
                for r in links[s].receive(data, frames * 20_000_000):
                    assert r.signed is (signing is not None)
                    sender_x, k = codec.state_from_message(r.msg, 2)[:2]
                    assert sender_x == r.sysid
                    got[s].setdefault(r.sysid, []).append(int(k))
    for s in sysids:
        c = links[s].counters
        assert c.accepted == want and c.received == want, (s, c)
        assert set(got[s]) == set(sysids) - {s}, "own frames must never come back"
        for sender, ks in got[s].items():
            assert ks == list(range(frames)), (s, sender)


# ------------------------------------------------------------------ memory


def test_memory_hub_broadcasts_in_order_without_own_frames() -> None:
    hub = MemoryHub()
    eps = [hub.endpoint(s) for s in (1, 2, 3)]
    _exchange(eps, [1, 2, 3], SIGNING)
    assert eps[0].recv(0.0) == []
    with pytest.raises(TransportError):
        hub.endpoint(1)
    eps[2].close()
    eps[0].send(b"x")
    assert eps[1].recv(0.0) == [b"x"]


def test_memory_audience_reaches_its_members_only() -> None:
    """``set_audience``: the named endpoints get the message (not the sender, not an id
    without an endpoint, not the others); None: every other endpoint again."""
    hub = MemoryHub()
    eps = {s: hub.endpoint(s) for s in (1, 2, 3, 4)}
    eps[1].set_audience([1, 3, 4, 9])
    eps[1].send(b"a")
    eps[4].close()
    eps[1].send(b"b")
    eps[1].set_audience(None)
    eps[1].send(b"c")
    assert [eps[s].recv(0.0) for s in (1, 2, 3)] == [[], [b"c"], [b"a", b"b", b"c"]]


# --------------------------------------------------------------------- udp


def test_zenoh_recv_want_waits_for_the_rest_when_one_is_queued() -> None:
    """The first of a burst already queued when recv(want=3) is called (on a loaded
    machine it arrives first): the call still waits for the other two."""
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with ZenohTransport("want1", 1, listen=[ep]) as a, ZenohTransport("want1", 2,
                                                                      connect=[ep]) as b:
        assert b.wait_for_peers([1], DEADLINE_S) == frozenset()
        t0 = time.monotonic()
        while not b.recv(0.2) and time.monotonic() - t0 < DEADLINE_S:  # the route is up
            a.send(b"x")
        while b.recv(1.0):
            pass
        a.send(b"\x00")
        time.sleep(0.3)  # in b's channel, not taken yet (RTT ~0.2 ms)
        sender = threading.Thread(target=lambda: [time.sleep(0.05) or a.send(bytes([i]))
                                                  for i in (1, 2)])
        sender.start()
        got = b.recv(DEADLINE_S, want=3)
        sender.join()
        assert got == [b"\x00", b"\x01", b"\x02"]


@pytest.mark.parametrize("signing", [None, SIGNING], ids=["unsigned", "signed"])
def test_two_udp_sockets_exchange_frames(signing) -> None:
    with UdpTransport() as a, UdpTransport() as b:
        assert a.address[0] == "127.0.0.1" and a.address[1] > 0
        a.set_peers([b.address, a.address])
        b.set_peers([a.address])
        assert a.peers == (b.address,)  # own address dropped
        _exchange([a, b], [1, 2], signing)


@pytest.mark.parametrize("signing", [None, SIGNING], ids=["unsigned", "signed"])
def test_six_udp_sockets_full_mesh(signing) -> None:
    ts = [UdpTransport() for _ in range(6)]
    try:
        for t in ts:
            t.set_peers([u.address for u in ts])
        _exchange(ts, [1, 2, 3, 4, 5, 6], signing)
    finally:
        for t in ts:
            t.close()


def test_udp_recv_waits_at_most_the_timeout_and_errors_when_closed() -> None:
    t = UdpTransport()
    start = time.monotonic()
    assert t.recv(0.05) == []
    assert 0.04 <= time.monotonic() - start < 1.0
    t.close()
    t.close()
    with pytest.raises(TransportError):
        t.send(b"x")
    with UdpTransport() as u, pytest.raises(TransportError, match="cannot bind"):
        UdpTransport(bind=u.address)


def test_a_port_with_a_strangers_socket_is_still_taken() -> None:
    """The strangers' socket joins the agent's port with SO_REUSEPORT; a plain bind of
    that port (another run that picked it) still fails, and a closed transport leaves the
    port free."""
    u = UdpTransport()
    u.limit_strangers([], per_window=4, window_s=1.0)
    with pytest.raises(TransportError, match="cannot bind"):
        UdpTransport(bind=u.address)
    u.close()
    with UdpTransport(bind=u.address) as again:
        assert again.address == u.address


# ------------------------------------------------------------------- zenoh


def test_keyexprs_and_config() -> None:
    assert keyexpr("run-1", 3) == "mavguard/run-1/uav/3/tx"
    assert subscription_keyexpr("run-1") == "mavguard/run-1/uav/*/tx"
    with pytest.raises(ConfigError):
        keyexpr("bad/run", 1)
    conf = json.loads(zenoh_config("peer", ["tcp/127.0.0.1:0"], []).get_json("scouting"))
    assert conf["multicast"]["enabled"] is False and conf["gossip"]["enabled"] is True
    with pytest.raises(ConfigError):
        zenoh_config("peer", ["127.0.0.1:7447"])


def test_plain_zenoh_subscriber_gets_own_publications_ours_does_not() -> None:
    """Why ZenohTransport publishes with allowed_destination=REMOTE (and its sparse
    subscribers take allowed_origin=REMOTE)."""
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with zenoh.open(zenoh_config("peer", [ep], [])) as session:
        q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        sub = session.declare_subscriber(
            "mavguard/own/uav/*/tx", lambda s: q.put(s.payload.to_bytes())
        )
        session.put("mavguard/own/uav/1/tx", b"mine")
        assert q.get(timeout=DEADLINE_S) == b"mine"
        sub.undeclare()
    with ZenohTransport("own", 1, listen=[ep]) as t:
        t.send(b"mine")
        assert t.recv(0.3) == []
        assert t.frames_sent == 1


@pytest.mark.parametrize("signing", [None, SIGNING], ids=["unsigned", "signed"])
def test_two_zenoh_peers_exchange_frames(signing) -> None:
    run = f"two-{signing is not None:d}"
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with ZenohTransport(run, 1, listen=[ep]) as a, ZenohTransport(run, 2, connect=[ep]) as b:
        assert a.wait_for_peers([2], DEADLINE_S) == frozenset()
        assert b.wait_for_peers([1], DEADLINE_S) == frozenset()
        _exchange([a, b], [1, 2], signing)


def test_zenoh_neighbour_subscriptions_and_the_wide_key() -> None:
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with ZenohTransport("nbr", 1, listen=[ep], neighbours=[2]) as a, \
            ZenohTransport("nbr", 2, connect=[ep], neighbours=[1]) as b, \
            ZenohTransport("nbr", 3, connect=[ep]) as c:
        for t in (a, b, c):
            assert t.wait_for_peers([1, 2, 3], DEADLINE_S) == frozenset()
        got: list[bytes] = []
        t0 = time.monotonic()
        while b"b-tx" not in got and time.monotonic() - t0 < DEADLINE_S:
            b.send(b"b-tx")  # the routes may take a moment to form
            c.send(b"c-tx")
            got += a.recv(0.2)
        while a.recv(0.3):  # drain the warm-up samples
            pass
        b.use_wide(True)  # a neighbour's swarm-wide frames: a already has them on tx
        b.send(b"b-wide")
        c.use_wide(True)  # a transport without neighbour lists ignores use_wide
        c.send(b"c-plain")
        b.use_wide(False)
        b.send(b"b-tx2")
        got = []
        t0 = time.monotonic()
        while b"b-tx2" not in got and time.monotonic() - t0 < DEADLINE_S:
            got += a.recv(0.2)
        assert got == [b"b-tx2"]  # c's tx and b's wide copy never reach a
        with ZenohTransport("nbr", 4, connect=[ep], neighbours=[2]) as d:
            assert d.wait_for_peers([1, 2, 3, 4], DEADLINE_S) == frozenset()
            got = []
            t0 = time.monotonic()
            while b"a-wide" not in got and time.monotonic() - t0 < DEADLINE_S:
                a.use_wide(True)  # a is not d's neighbour: d gets a's wide key only
                a.send(b"a-wide")
                a.use_wide(False)
                a.send(b"a-tx")
                got += d.recv(0.2)
            assert b"a-wide" in got and b"a-tx" not in got


def test_zenoh_recv_want_waits_for_that_many_samples() -> None:
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with ZenohTransport("want", 1, listen=[ep]) as a, ZenohTransport("want", 2, connect=[ep]) as b:
        assert b.wait_for_peers([1], DEADLINE_S) == frozenset()
        a.send(b"x")  # the route may take a moment to form: wait for a first sample
        t0 = time.monotonic()
        while not b.recv(0.2) and time.monotonic() - t0 < DEADLINE_S:
            a.send(b"x")
        # drain the warm-up samples still in flight (quiet for 1 s: on a loaded machine
        # one came 0.3 s late and was taken for the first of the three)
        while b.recv(1.0):
            pass
        sender = threading.Thread(target=lambda: [a.send(bytes([i])) or time.sleep(0.05)
                                                  for i in range(3)])
        t0 = time.monotonic()
        sender.start()
        got = b.recv(DEADLINE_S, want=3)  # one wake-up for three samples sent 50 ms apart
        took = time.monotonic() - t0
        sender.join()
        assert got == [b"\x00", b"\x01", b"\x02"]
        assert 0.08 < took < DEADLINE_S


@pytest.mark.parametrize("signing", [None, SIGNING], ids=["unsigned", "signed"])
@pytest.mark.parametrize("hub", ["router", "peer"])
def test_six_zenoh_peers_mesh_through_one_hub_endpoint(hub: str, signing) -> None:
    """The documented recipe: everyone connects to one hub and listens on tcp/127.0.0.1:0."""
    run = f"six-{hub}-{signing is not None:d}"
    hub_ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    router = open_router([hub_ep]) if hub == "router" else None
    ts: list[ZenohTransport] = []
    try:
        for s in range(1, 7):
            if hub == "peer" and s == 1:
                ts.append(ZenohTransport(run, s, listen=[hub_ep]))
            else:
                ts.append(ZenohTransport(run, s, connect=[hub_ep]))
        for t in ts:
            assert t.wait_for_peers(range(1, 7), DEADLINE_S) == frozenset(), t.sysid
        _exchange(ts, [1, 2, 3, 4, 5, 6], signing)
        ts[5].close()
        deadline = time.monotonic() + DEADLINE_S
        while 6 in ts[0].alive_peers and time.monotonic() < deadline:
            ts[0].recv(0.01)
        assert ts[0].alive_peers == frozenset({2, 3, 4, 5})
    finally:
        for t in ts:
            t.close()
        if router is not None:
            router.close()


def test_send_and_recv_after_close_raise_on_every_transport() -> None:
    for t in (ZenohTransport("closed", 1), UdpTransport(), MemoryHub().endpoint(1)):
        t.close()
        t.close()
        with pytest.raises(TransportError):
            t.send(b"x")
        with pytest.raises(TransportError):
            t.recv(0.0)


# ------------------------------------------------------------------- stages


def test_chain_runs_stages_in_order_and_polls_through_later_stages() -> None:
    held: list[bytes] = []

    class Hold:
        name = "hold"

        def process(self, frame: bytes, t_ns: int) -> list[bytes]:
            held.append(frame)
            return []

        def poll(self, t_ns: int) -> list[bytes]:
            out = list(held)
            held.clear()
            return out

        def drain_events(self) -> list[dict]:
            return [{"stage": "hold"}]

    tag = FunctionStage("tag", lambda f, t: [f + b"!"])
    dup = FunctionStage("dup", lambda f, t: [f, f])
    assert Chain([]).process(b"a", 0) == [b"a"]
    assert Chain([tag, dup]).process(b"a", 0) == [b"a!", b"a!"]
    assert Chain([dup, tag]).process(b"a", 0) == [b"a!", b"a!"]
    chain = Chain([tag, Hold(), dup])
    assert chain.process(b"a", 0) == []
    assert chain.poll(1) == [b"a!", b"a!"]  # released by Hold, then through dup
    assert chain.poll(2) == []
    assert chain.drain_events() == [{"stage": "hold"}]
    assert len(chain) == 3
