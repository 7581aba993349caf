"""A hostile flood from a stranger's socket (issue 16, "bounded under flood"): the kernel
steers it to the strangers' socket (``UdpTransport.limit_strangers``), over its per-tick
limit it is never read (the kernel drops it, unsplit), so it reaches neither the
runtime's splitting nor the link's checks, the endpoints' datagrams are never dropped,
and every piece sent is in exactly one counter. Real sockets, real signed MAVLink 2
frames, the fuzz harness's hostile classes, a real ``AgentLoop``."""

from __future__ import annotations

import socket
import time

import numpy as np

from agents.config import SigningConfig
from bridge import codec
from bridge.clock import LockstepClock
from bridge.framing import frame_sysid, split_frames
from bridge.link import Link
from bridge.runtime import AgentLoop, AgentPlan
from bridge.transport.udp import UdpTransport
from tools.fuzz_frames import Attacker, Target
from tools.scenario import scenario_from_dict

PERIOD = 20_000_000
KEY = bytes(range(32))
CLASSES = ("random", "truncated", "bitflip", "garbage_payload", "wrong_length", "mavlink1",
           "wrong_key", "future")
"""The fuzz classes but ``replay`` (frames genuinely signed, accepted as a new stream when
they come before the genuine ones: not a question for this test) and ``oversized``
(kept small: no kernel drop in the 4 MB receive buffer)."""


def _drain(transport: UdpTransport, until: float = 2.0) -> list[bytes]:
    got: list[bytes] = []
    end = time.monotonic() + until
    while time.monotonic() < end:
        batch = transport.recv(0.05)
        if not batch and got:
            break
        got += batch
    return got


def test_a_strangers_flood_is_dropped_over_its_limit_and_the_endpoints_never() -> None:
    with UdpTransport() as victim, UdpTransport() as peer, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        victim.limit_strangers([peer.address], per_window=8, window_s=60.0)
        peer.set_peers([victim.address])
        for i in range(300):
            stranger.sendto(b"junk %d" % i, victim.address)
            if i % 6 == 0:
                peer.send(b"genuine %d" % i)
        got = _drain(victim)
    genuine = [g for g in got if g.startswith(b"genuine")]
    assert genuine == [b"genuine %d" % i for i in range(0, 300, 6)]  # all, in order
    assert [g for g in got if g.startswith(b"junk")] == [b"junk %d" % i for i in range(8)]
    assert victim.strangers_taken == 8
    assert victim.strangers_dropped == 300 - 8  # kernel drops + what was queued at close
    assert victim.kernel_drops == 0


def test_a_strangers_datagram_never_reaches_the_agents_socket() -> None:
    """Limit 0: the kernel puts a stranger's datagrams on the strangers' socket, which is
    never read, and an endpoint's on the agent's socket: the agent's socket's queue
    (``/proc/net/udp``, one line per socket of the port) only ever holds the endpoint's."""
    from tools.fuzz_receive import udp_socket_states

    with UdpTransport() as victim, UdpTransport() as peer, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        victim.limit_strangers([peer.address], per_window=0, window_s=60.0)
        peer.set_peers([victim.address])
        for i in range(50):
            stranger.sendto(b"junk %d" % i, victim.address)
        peer.send(b"genuine")
        time.sleep(0.05)
        lines = udp_socket_states(victim.address[1])
        assert len(lines) == 2  # the agent's socket and the strangers' one
        # nothing read yet: the strangers' socket holds (or dropped) all 50, the agent's
        # socket the one genuine datagram (7 bytes of payload, its kernel size more)
        queued = sorted(rx for rx, _ in lines.values())
        assert 0 < queued[0] < queued[1]
        assert sum(drops for _, drops in lines.values()) == victim.strangers_dropped
        got = _drain(victim)
        dropped_open = victim.strangers_dropped
    assert got == [b"genuine"]
    assert victim.strangers_taken == 0
    assert 0 < dropped_open <= 50 and victim.strangers_dropped == 50


def test_the_endpoints_can_change_and_no_limit_takes_everything() -> None:
    """A second ``limit_strangers`` replaces the kernel's program (a new endpoint is no
    stranger any more); ``per_window=None`` reads everything on one socket, counted."""
    with UdpTransport() as victim, UdpTransport() as peer, UdpTransport() as other:
        victim.limit_strangers([peer.address], per_window=0, window_s=60.0)
        other.set_peers([victim.address])
        other.send(b"before")
        time.sleep(0.02)
        assert _drain(victim, 0.2) == []
        victim.limit_strangers([peer.address, other.address], per_window=0, window_s=60.0)
        other.send(b"after")
        assert _drain(victim) == [b"after"]
        victim.limit_strangers([peer.address], per_window=None, window_s=60.0)
        other.send(b"unlimited")
        assert _drain(victim) == [b"unlimited"]
    assert victim.strangers_taken == 1 and victim.strangers_dropped == 1


def test_every_piece_of_a_flood_is_in_exactly_one_counter() -> None:
    """An agent (signing on) takes one tick of a neighbour's genuine frames and a flood
    of 400 hostile datagrams from a stranger: the genuine state is accepted, only the
    limit's worth of hostile datagrams is split and checked (and rejected), the rest is
    counted dropped, and pieces pumped + datagrams dropped add up to what was sent."""
    scenario = scenario_from_dict({"name": "trio", "duration_s": 1.0,
                                   "swarm": {"agents": 3, "graph": "complete",
                                             "formation": "circle"},
                                   "signing": {"enabled": True, "key": KEY.hex()}})
    limit = 16
    with UdpTransport() as transport, UdpTransport() as peer, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        transport.limit_strangers([peer.address], per_window=limit, window_s=60.0)
        peer.set_peers([transport.address])
        loop = AgentLoop(AgentPlan.from_scenario(scenario, 1), transport=transport,
                         clock=LockstepClock(PERIOD))
        link = Link(2, signing=SigningConfig(enabled=True, key=KEY))
        genuine = [link.encode(m, 0) for m in (
            codec.state_message(np.array([1.0, 0.0, 2.0, 0.0]), 2, 0, 50),
            codec.monitor_message(0, "none", 0, True, [(1, 0.5, 9.0)]), codec.tick_message(0))]
        attacker = Attacker(Target(victim=1, neighbour=2, attacker=200, key=b"\x01" * 32),
                            CLASSES, per_datagram=4, seed=7)
        hostile = []
        for i in range(400):
            _, data = attacker.datagram()
            stranger.sendto(data, transport.address)
            hostile.append(data)
            if i == 200:  # the genuine tick in the middle of the flood
                peer.send(b"".join(genuine))
        pumped = 0
        end = time.monotonic() + 2.0
        while time.monotonic() < end and (not pumped or loop.pump(0.05)):
            pumped += loop.pump(0.05)
        loop.consume_and_step(0)
    summary = loop.summary()
    frames = summary["frames"]
    kept = [piece for d in hostile[:limit] for piece in split_frames(d)]
    assert transport.strangers_dropped == 400 - limit and transport.kernel_drops == 0
    # what reached the runtime: the genuine frames and the kept datagrams' pieces, once
    assert sum(summary["frames_from"].values()) + frames["own_sysid_ignored"] \
        == len(genuine) + len(kept)
    # the link's counters are those of the same pieces through a fresh link (the harness's
    # recount), the marker unchecked; nothing hostile accepted
    recount = Link(1, signing=SigningConfig(enabled=True, key=KEY))
    for piece in genuine[:-1] + [p for p in kept if frame_sysid(p) != 1]:
        recount.receive(piece, 0)
    assert frames["checked"] == recount.counters.received and frames["unchecked"] == 1
    assert frames["received"] == frames["checked"] + frames["unchecked"]
    assert frames["accepted"] == recount.counters.accepted == 2  # the state and the report
    assert frames["queue_dropped"] == frames["radio_lost"] == 0
    assert loop.assembler.state_tick(2) == 0  # the neighbour's state of the tick is in


def test_a_zenoh_flood_is_bounded_per_key_and_counted() -> None:
    """An agent host's budget (``ZenohHost.limit_samples``): a flood on a member's key
    and on a stranger's key, from another real Zenoh session; each key brings at most its
    budget to the hosted agent, the rest is dropped and counted, except the member's
    genuine messages (each ends with its signed tick marker) of a newer tick; a replayed
    one is dropped; every sample published is in exactly one of the two."""
    import zenoh

    from bridge.transport.zenoh import keyexpr, open_session, zenoh_config
    from bridge.transport.zenoh_host import ZenohHost
    from tools.mesh import free_tcp_port

    link = Link(2, signing=SigningConfig(enabled=True, key=KEY))
    genuine = [link.encode(codec.state_message(np.array([1.0, 0.0, 2.0, 0.0]), 2, t, 50), 0)
               + link.encode(codec.tick_message(t), 0) for t in range(10)]
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    host = ZenohHost("zflood", 0, {1: [2]}, [1, 2], listen=[ep], lockstep=False)
    session = open_session(zenoh_config("peer", ["tcp/127.0.0.1:0"], [ep]))
    try:
        block = zenoh.CongestionControl.BLOCK
        member = session.declare_publisher(keyexpr("zflood", 2), congestion_control=block)
        stranger = session.declare_publisher(keyexpr("zflood", 66), congestion_control=block)
        queue = host.endpoints[1].queue
        end = time.monotonic() + 10.0
        while not queue and time.monotonic() < end:  # until the routes are up
            member.put(b"warm-up")
            host.poll(0.1)
        time.sleep(0.2)
        host.poll(0.1)
        queue.clear()
        host.limit_samples(8, 60.0, strangers=4, key=KEY)
        for i in range(100):
            if i % 10 == 0:
                member.put(genuine[i // 10])
            member.put(b"flood %d" % i)
            if i < 50:
                stranger.put(b"stranger %d" % i)
        member.put(genuine[3])  # a replay: not newer than what came over the budget
        ep1 = host.endpoints[1]
        end = time.monotonic() + 10.0
        while len(queue) + ep1.samples_dropped + ep1.strangers_dropped < 161 \
                and time.monotonic() < end:
            host.poll(0.1)
        got = list(queue)
    finally:
        session.close()
        host.close()
    assert [g for g in got if g.startswith(b"flood")] == [b"flood %d" % i for i in range(7)]
    assert [g for g in got if g in genuine] == genuine  # each once, in order
    assert [g for g in got if g.startswith(b"stranger")] == [b"stranger %d" % i
                                                            for i in range(4)]
    assert len(got) == 7 + 10 + 4
    assert ep1.samples_dropped == 111 - 17
    assert ep1.strangers_taken == 4 and ep1.strangers_dropped == 50 - 4
