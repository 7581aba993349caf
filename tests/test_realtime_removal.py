"""Realtime removals in a swarm of moderate size: a host stalled in a tick's step, and a
host catching up, do not get honest agents named (docs/detection.md, "Realtime removals
at moderate size").

After a removal every remaining observer redesigns its bank in the same tick; in a
12-agent swarm packed two hosts of six that step took 0.7-1.3 s per host on the loaded
2-core machine. Two defects named honest agents at the boundary between the hosts:

* the stalled host sent nothing meanwhile, so its last markers said it was on time and its
  neighbours on the other host named its agents ``comm`` for missing data: it now
  declares itself behind while it steps (``bridge.host.SlowSteps``);
* the host behind, catching up, kept only the 9 ticks before each neighbour's newest
  stamp, so the states of a neighbour on time (30 ticks ahead) that its lagged monitor
  still had to process were gone, and it named that neighbour ``comm`` for missing data:
  an assembler now keeps them back to its own tick (``InputAssembler._take_state``).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import pytest

from agents.formation import offset_state, swarm_offsets
from bridge import codec
from bridge.clock import RealtimeClock
from bridge.framing import payload_u16, payload_u32, split_tagged
from bridge.host import UdpHostIO, run_host
from bridge.link import Link
from bridge.protocol import (
    HELD_MARGIN,
    MAX_HISTORY,
    REALTIME_MONITOR_LAG,
    monitor_inputs,
)
from bridge.runtime import AgentLoop, AgentPlan
from bridge.transport.udp import UdpTransport
from tests.loop_sink import hexagon_uav1_at_rest, slow_loop, step_uav1
from tools.mesh import udp_audience
from tools.scenario import load_scenario, overrides

RATE = 50
MSGID_TICK = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_TICK


# --------------------------------------------------------------- a host catching up


def _fly_behind(ahead: int, ticks: int = 200, behind_from: int = 60) -> list[Any]:
    """UAV-1 of the hexagon at rest, monitored with the realtime lag on real frames. From
    tick ``behind_from`` on UAV-1's own host is behind the clock: at its tick k it has
    received UAV-2's frames up to stamp k + ``ahead`` (UAV-2's host is on time: its
    markers declare nothing) and UAV-6's up to stamp k (UAV-6 is on UAV-1's host).
    Returns UAV-1's decisions."""
    sup, asm, lagged, rest, rx, tx = hexagon_uav1_at_rest(RATE)
    sent = {2: 0, 6: 0}
    decisions = []
    for tick in range(ticks):
        for j in (2, 6):
            newest = tick + (ahead if j == 2 and tick >= behind_from else 0)
            while sent[j] <= newest:
                stamp = sent[j]
                sent[j] += 1
                asm.add(rx.receive(tx[j].encode(codec.state_packed(rest[j], 2, stamp, RATE),
                                                0), 0), tick)
                asm.take_marker(j, tx[j].encode(codec.tick_packed(stamp), 0))
        decision = step_uav1(sup, asm, lagged, rest, tick)
        if decision is not None:
            decisions.append(decision)
    return decisions


def test_a_host_catching_up_does_not_name_its_neighbours_on_time() -> None:
    # 30 ticks (0.6 s) behind: what a host of six measured after its redesign (the states
    # its monitor needed were dropped before it got to them: UAV-2 named comm)
    assert _fly_behind(ahead=30) == []
    assert _fly_behind(ahead=0) == []  # the control: on time


def test_the_state_history_stays_bounded_whatever_the_stamps() -> None:
    sc = load_scenario("hexagon")
    asm, _ = monitor_inputs(1, sc.swarm, sc.vehicle, RATE, REALTIME_MONITOR_LAG)
    rx, tx = Link(1), Link(2)
    state = offset_state(swarm_offsets(sc.swarm)[1])
    for stamp in range(0, 4 * MAX_HISTORY, 2):  # a sender far ahead of this agent's tick 5
        asm.add(rx.receive(tx.encode(codec.state_packed(state, 2, stamp, RATE), 0), 0), 5)
    assert len(asm._hist[2]) == MAX_HISTORY
    # and one on time at tick 300: only the last ticks before its newest stamp are kept
    asm2, _ = monitor_inputs(1, sc.swarm, sc.vehicle, RATE, REALTIME_MONITOR_LAG)
    for stamp in range(300):
        asm2.add(rx.receive(tx.encode(codec.state_packed(state, 2, stamp, RATE), 0), 0),
                 stamp)
    assert min(asm2._hist[2]) >= 299 - 2 * asm2.history


# --------------------------------------------------------------- a host stalled in a step

STALL_TICK = 30
STALL_S = 0.8


def _markers_of_a_stalled_host(declare: bool) -> tuple[list[tuple[int, int]], AgentLoop]:
    """A realtime host of UAV-4 and UAV-5 (hexagon, over real UDP sockets) whose UAV-4 stalls
    a tick's step; the (tick, late_ms) of the markers UAV-3's socket got from UAV-4."""
    sc = dataclasses.replace(overrides(load_scenario("hexagon"), clock="realtime",
                                       transport="udp"), duration_s=0.8)
    ids = list(sc.swarm.ids)
    transports = {a: UdpTransport() for a in ids}
    endpoints = ",".join(f"{h}:{p}" for h, p in (transports[a].address for a in ids))
    for a in ids:
        transports[a].set_peers([transports[b].address for b in ids if b != a])
    channel = UdpTransport()
    period_ns = int(round(1e9 / sc.rate_hz))
    epoch = time.time_ns() + 100_000_000
    hosted = (4, 5)
    loops = {a: (slow_loop(STALL_TICK, STALL_S) if a == 4 else AgentLoop)(
        AgentPlan.from_scenario(sc, a), transport=transports[a],
        clock=RealtimeClock(period_ns, epoch),
        audience=udp_audience(transports[a], a, endpoints, len(ids))) for a in hosted}
    got: list[tuple[int, int]] = []
    errors: list[BaseException] = []

    def host() -> None:
        io = UdpHostIO(channel, {a: transports[a] for a in hosted})
        try:
            run_host([loops[a] for a in hosted], io, say_slow=declare)
        except BaseException as exc:  # surfaced by the test
            errors.append(exc)

    thread = threading.Thread(target=host)
    thread.start()
    try:
        sink = transports[3]
        while thread.is_alive() or sink.recv(0.0):
            for item in sink.recv(0.05):
                for frame, sysid, msgid in split_tagged(item):
                    if sysid == 4 and msgid == MSGID_TICK:
                        got.append((payload_u32(frame), payload_u16(frame, 4)))
        thread.join(timeout=30)
        assert not errors, errors
        return got, loops[4]
    finally:
        for t in list(transports.values()) + [channel]:
            t.close()


def test_a_host_stalled_in_a_step_declares_itself_behind_meanwhile() -> None:
    got, loop = _markers_of_a_stalled_host(declare=True)
    limit_ms = (REALTIME_MONITOR_LAG - HELD_MARGIN) * 1000 // RATE
    again = [late for tick, late in got if tick == STALL_TICK][1:]
    # re-declared every period while stalled, each at least behind by the receivers' limit
    assert len(again) >= 10, got
    assert all(late >= limit_ms for late in again)
    assert max(again) >= STALL_S * 1000 * 0.8
    assert loop.counters.behind_markers_sent >= len(again)  # (and any other long step)
    # the control: without the declarations the stalled tick has its one marker
    silent, loop = _markers_of_a_stalled_host(declare=False)
    assert [t for t, _ in silent].count(STALL_TICK) == 1
    assert loop.counters.behind_markers_sent == 0


def test_a_realtime_receiver_takes_a_re_declared_marker() -> None:
    """A second marker of a tick is a re-declaration in realtime (queued and consumed, so
    its ``late_ms`` reaches the assembler) and a re-announcement in lockstep (dropped)."""
    from bridge.clock import LockstepClock
    from tests.loop_sink import Sink, duo_plan

    class Inbox(Sink):
        def __init__(self, items: list[bytes]) -> None:
            super().__init__()
            self.items = items

        def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
            items, self.items = self.items, []
            return items

    plan = duo_plan()
    tx = Link(2)
    first = tx.encode(codec.tick_packed(0, 0), 0)
    again = tx.encode(codec.tick_packed(0, 300), 0)
    for clock, kept in ((RealtimeClock(20_000_000), 2), (LockstepClock(20_000_000), 1)):
        loop = AgentLoop(plan, transport=Inbox([first, again]), clock=clock)
        loop.pump(0.0)  # two datagrams, the same tick
        assert len(loop.barrier.queues[2]) == kept
        assert loop.counters.markers_repeated == 2 - kept


# --------------------------------------------------------------- lockstep, for the decisions

_RING_24 = """
name = "ring-24-bias"
duration_s = 3.4
rate_hz = 50
seed = 1
clock = "lockstep"
transport = "udp"
[swarm]
agents = 24
graph = "circulant:1,2"
formation = "circle"
radius_m = 4.97
initial = "formation"
[monitor]
remove = true
quorum = 2
[[attack]]
kind = "bias"
target = 2
start_s = 3.0
axis = "x"
magnitude = 0.5
keyed = true
"""


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_24_agent_removal_names_no_honest_agent_in_lockstep(tmp_path: Any) -> None:
    """UAV-2's neighbours start their new banks from the estimate of their filter decoupled
    from it with that filter's error covariance (agents.rewarm.seeded_prior). Started at
    the end of their gain sequence instead (main before), UAV-24 named the honest UAV-1
    at 3.14 s: the estimates of the nodes it does not measure were off by millimetres (the
    old filter early in its sequence), which the new graph's consensus no longer cancels."""
    from tools.launcher import run_inprocess

    path = tmp_path / "ring-24-bias.toml"
    path.write_text(_RING_24)
    res = run_inprocess(load_scenario(str(path)))
    named = {(d["observer"], d["suspect"]) for s in res.values() for d in s["decisions"]}
    assert {o for o, _ in named if _ == 2} == {1, 3, 4, 24}  # the attacker, by all four
    assert {(o, k) for o, k in named if k != 2} == set()
