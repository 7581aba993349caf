"""A lockstep host that takes long to step a tick is busy, not silent (``bridge.host``).

Two agent hosts of the hexagon run in two threads of this process over real UDP sockets
(each agent its own socket, each host its own channel), as two ``mavguard agent``
processes do. One agent of the second host is made slow at one tick (longer than the
lockstep timeout, as the redesign of a large swarm's banks after a removal is): without
busy markers the first host gives up on the second host's agents and records them
missing; with them it waits, and the flight is the in-process runner's, agent by agent.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import pytest

from bridge import barrier
from bridge.clock import LockstepClock
from bridge.host import SlowSteps, UdpHostIO, run_host
from bridge.inprocess import run_swarm_inprocess
from bridge.runtime import AgentLoop, AgentPlan
from bridge.transport.udp import UdpTransport
from tests.loop_sink import slow_loop
from tools.mesh import udp_audience
from tools.scenario import load_scenario

TIMEOUT_S = 0.4
SLOW_TICK = 40
SLOW_S = 1.5  # > 3 timeouts


def _scenario() -> Any:
    sc = load_scenario("node-attack")
    return dataclasses.replace(sc, duration_s=2.0, lockstep_timeout_s=TIMEOUT_S)


def _fly_two_hosts(scenario: Any, say_slow: bool) -> dict[int, dict[str, Any]]:
    ids = list(scenario.swarm.ids)
    hosts = (ids[:3], ids[3:])
    transports = {a: UdpTransport() for a in ids}
    channels = [UdpTransport() for _ in hosts]
    endpoints = ",".join(f"{h}:{p}" for h, p in (transports[a].address for a in ids))
    for a in ids:
        transports[a].set_peers([transports[b].address for b in ids if b != a])
    for i, ch in enumerate(channels):
        ch.set_peers([c.address for j, c in enumerate(channels) if j != i])
    period_ns = int(round(1e9 / scenario.rate_hz))
    loops = {}
    for a in ids:
        cls = slow_loop(SLOW_TICK, SLOW_S) if a == hosts[1][0] else AgentLoop
        loops[a] = cls(AgentPlan.from_scenario(scenario, a), transport=transports[a],
                       clock=LockstepClock(period_ns),
                       audience=udp_audience(transports[a], a, endpoints, len(ids)))
    errors: list[BaseException] = []

    def host(index: int) -> None:
        io = UdpHostIO(channels[index], {a: transports[a] for a in hosts[index]})
        try:
            run_host([loops[a] for a in hosts[index]], io, host=index, say_slow=say_slow)
        except BaseException as exc:  # surfaced by the test
            errors.append(exc)

    threads = [threading.Thread(target=host, args=(i,)) for i in range(len(hosts))]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads), "a host did not finish"
        assert not errors, errors
        return {a: loops[a].summary() for a in ids}
    finally:
        for t in list(transports.values()) + channels:
            t.close()


def _timeouts(summaries: dict[int, dict[str, Any]]) -> int:
    return sum(s["runtime"]["barrier_timeouts"] for s in summaries.values())


@pytest.mark.slow
def test_a_host_slow_past_the_timeout_is_waited_for_and_changes_nothing() -> None:
    scenario = _scenario()
    reference = run_swarm_inprocess(scenario)
    busy = _fly_two_hosts(scenario, say_slow=True)
    assert _timeouts(busy) == 0
    assert sum(s["runtime"]["missing_inputs"] for s in busy.values()) == 0
    # the first host waited past the timeout on the second host's busy markers
    assert all(busy[a]["runtime"]["busy_waits"] == 1 for a in (1, 2, 3))
    assert busy[4]["runtime"]["busy_markers_sent"] >= 3
    # ... and re-announced its agents' markers meanwhile: received by the others apart
    assert all(busy[a]["runtime"]["marker_resends"] >= 1 for a in (1, 2, 3))
    assert sum(s["runtime"]["markers_repeated"] for s in busy.values()) > 0
    for a, ref in reference.items():
        got = busy[a]
        assert got["final_truth"] == ref["final_truth"], a
        assert got["decisions"] == ref["decisions"], a
        assert got["removed"] == ref["removed"], a
        # frames: as in process (the markers re-sent while waiting are runtime counters)
        assert got["frames"] == ref["frames"], a
    # the same flight without busy markers: the slow host is taken for a silent one
    silent = _fly_two_hosts(scenario, say_slow=False)
    assert _timeouts(silent) > 0


def test_busy_markers_go_out_only_while_the_host_steps_long() -> None:
    sink, chan = UdpTransport(), UdpTransport()
    chan.set_peers([sink.address])
    io = UdpHostIO(chan, {})
    slow = SlowSteps(after_s=0.06, every_s=0.02, name="test-busy")

    def busy(tick: int) -> None:
        io.send_marker(barrier.encode(barrier.busy_marker(3, tick), b"k" * 32))

    try:
        time.sleep(0.1)  # not stepping: nothing sent
        assert slow.acts == 0
        slow.stepping(6, busy)
        slow.done()  # a short step: nothing said
        time.sleep(0.1)
        assert slow.acts == 0
        slow.stepping(7, busy)
        time.sleep(0.2)
        slow.done()
        sent = slow.acts
        time.sleep(0.1)
        assert slow.acts == sent >= 3
        got = [barrier.decode(d, b"k" * 32) for d in sink.recv(0.2, want=sent)]
        assert got and all(m is not None and barrier.is_busy(m) and m.host == 3
                           and m.tick == 7 for m in got)
        # an ordinary marker always names its agents: never taken for a busy one
        assert not barrier.is_busy(barrier.HostMarker(3, 7, (barrier.AgentMark(1, False, ()),)))
    finally:
        slow.close()
        io.close()
        sink.close()
