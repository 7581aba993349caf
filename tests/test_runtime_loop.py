"""AgentLoop: tick k consumes exactly each sender's frames up to its MAVGUARD_TICK(k)."""

from __future__ import annotations

import numpy as np

from bridge import codec
from bridge.clock import LockstepClock
from bridge.link import Link
from bridge.runtime import AgentLoop, AgentPlan
from tools.scenario import scenario_from_dict

PERIOD = 20_000_000


class ScriptedTransport:
    """Delivers prepared transport messages; records what the agent sends."""

    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(data)

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        pass


def _scenario():
    return scenario_from_dict({"name": "trio", "duration_s": 1.0,
                               "swarm": {"agents": 3, "graph": "complete",
                                         "formation": "circle"}})


def _tick_message(link: Link, tick: int, x: float) -> bytes:
    t_ns = tick * PERIOD
    frames = [link.encode(codec.state_message(np.array([x, 0.0, 1.0, 0.0]), 2, tick, 50), t_ns),
              link.encode(codec.tick_message(tick), t_ns)]
    return b"".join(frames)


def _loop() -> tuple[AgentLoop, ScriptedTransport]:
    transport = ScriptedTransport()
    plan = AgentPlan.from_scenario(_scenario(), 1)
    return AgentLoop(plan, transport=transport, clock=LockstepClock(PERIOD)), transport


def test_consumption_does_not_depend_on_cross_sender_interleaving() -> None:
    l2, l3 = Link(2), Link(3)
    m20, m21, m30, m31 = (_tick_message(l2, 0, 2.0), _tick_message(l2, 1, 2.5),
                          _tick_message(l3, 0, 3.0), _tick_message(l3, 1, 3.5))
    a, ta = _loop()
    b, tb = _loop()
    ta.inbox = [m20, m30]
    tb.inbox = [m20, m21, m30]  # agent 2 is a tick ahead: its tick-1 frames arrive early
    for loop in (a, b):
        loop.broadcast(0)
        loop.pump(0.0)
        assert loop.waiting_for(0) == []
        loop.consume_and_step(0)
    assert a.assembler.state_tick(2) == b.assembler.state_tick(2) == 0
    np.testing.assert_array_equal(a.core.truth, b.core.truth)
    assert b.waiting_for(1) == [3]  # 2's marker of tick 1 is already in
    ta.inbox = [m21, m31]
    tb.inbox = [m31]
    for loop in (a, b):
        loop.broadcast(1)
        loop.pump(0.0)
        assert loop.waiting_for(1) == []
        loop.consume_and_step(1)
    np.testing.assert_array_equal(a.core.truth, b.core.truth)
    assert a.assembler.state_tick(2) == b.assembler.state_tick(2) == 1
    assert a.summary()["frames"] == b.summary()["frames"]


def test_broadcast_is_one_message_ending_with_the_marker() -> None:
    loop, transport = _loop()
    loop.broadcast(0)
    assert len(transport.sent) == 1
    items = Link(9).receive(transport.sent[0], 0)
    kinds = [rm.msg.get_type() for rm in items]
    assert kinds == ["LOCAL_POSITION_NED", "HEARTBEAT", "MAVGUARD_TICK"]
    assert {rm.sysid for rm in items} == {1}
    assert loop.summary()["frames"]["sent"] == 3


def test_a_silent_agent_is_given_up_and_recorded_missing() -> None:
    loop, transport = _loop()
    transport.inbox = [_tick_message(Link(2), 0, 2.0)]
    loop.broadcast(0)
    loop.pump(0.0)
    assert loop.waiting_for(0) == [3]
    loop.give_up_on([3], 0)
    assert loop.waiting_for(0) == [] and loop.waiting_for(1) == [2]
    loop.consume_and_step(0)
    summary = loop.summary()
    assert summary["missing"] == [{"agent": 3, "tick": 0, "t_s": 0.0}]
    assert summary["runtime"]["barrier_timeouts"] == 1
    assert loop.waiting_for(2) == [2]  # while silent, 3 is left out of the barrier
    # agent 3 speaks again: it rejoins the barrier
    transport.inbox = [_tick_message(Link(3), 1, 3.0)]
    loop.pump(0.0)
    assert loop.waiting_for(1) == [2]
    assert loop.waiting_for(2) == [2, 3]


def test_latency_histogram_resolves_long_stalls() -> None:
    from bridge.runtime import _Latency

    lat = _Latency()
    for ns in (5_000, 15_000_000, 150_000_000):
        lat.add(ns)
    assert lat.quantile_ms(0.2) == 0.01  # 10 us bins below 20 ms
    assert lat.quantile_ms(0.5) == 15.01
    assert lat.quantile_ms(0.99) == 151.0  # 1 ms bins above: a 150 ms stall is not "100 ms"
    behind = _Latency()  # a swarm seconds behind the clock: 100 ms bins, not "2 s"
    for ns in (5_000, 2_500_000_000, 5_000_000_000):
        behind.add(ns)
    assert behind.quantile_ms(0.5) == 2_520.0
    assert behind.quantile_ms(0.99) == 5_020.0
    beyond = _Latency()  # the last bin: at least its lower edge
    beyond.add(600_000_000_000)
    assert beyond.quantile_ms(0.99) == 60_020.0


def test_latency_counts_only_frames_that_passed_the_checks() -> None:
    """A hostile copy of a state frame (CRC broken) is counted as rejected and leaves the
    latency statistics alone; the genuine frame is measured (issue 16)."""
    from bridge.clock import RealtimeClock

    now = [10 * PERIOD]
    transport = ScriptedTransport()
    plan = AgentPlan.from_scenario(_scenario(), 1)
    loop = AgentLoop(plan, transport=transport,
                     clock=RealtimeClock(PERIOD, epoch_ns=0, wall=lambda: now[0]))
    genuine = _tick_message(Link(2), 0, 2.0)
    state_len = genuine.index(b"\xfd", 1)  # the state frame, before the marker
    broken = bytearray(genuine[:state_len])
    broken[12] ^= 0xFF  # a payload byte: the CRC no longer matches
    transport.inbox = [bytes(broken)]
    loop.broadcast(0)
    loop.pump(0.0)
    loop.consume_and_step(0)
    assert loop.link.counters.bad_crc == 1
    assert int(loop.latency.counts.sum()) == 0  # 200 ms "late", but never accepted
    transport.inbox = [genuine]
    loop.broadcast(1)
    loop.pump(0.0)
    loop.consume_and_step(1)
    assert int(loop.latency.counts.sum()) == 1


def test_a_flood_between_two_consumes_is_bounded_and_counted() -> None:
    """More than MAX_QUEUED frames of one sender before a consume: the rest are dropped
    and counted (frames.detail.queue_dropped), so every frame is still in one counter."""
    from bridge.runtime import MAX_QUEUED

    loop, transport = _loop()
    junk = Link(3).encode(codec.heartbeat_message(), 0)
    transport.inbox = [junk] * (MAX_QUEUED + 10)
    loop.broadcast(0)
    loop.pump(0.0)
    assert len(loop.barrier.queues[3]) == MAX_QUEUED and loop.queue_dropped == 10
    loop.consume_and_step(0)
    summary = loop.summary()["frames"]
    assert summary["queue_dropped"] == 10
    assert summary["received"] == MAX_QUEUED + 10
