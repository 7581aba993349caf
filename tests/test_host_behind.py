"""A realtime host that falls behind declares it in its barrier markers
(``MAVGUARD_TICK.late_ms``), and its agents' late states do not make their neighbours name
them for missing data (a machine that cannot keep up is not a jammed radio)."""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

from agents.supervisor import Supervisor
from bridge import codec
from bridge.framing import frame_msgid, payload_u16, payload_u32
from bridge.link import Link
from tests.loop_sink import Sink, duo_plan, hexagon_uav1_at_rest, step_uav1

RATE = 50
BEHIND_FROM = 60
"""The tick from which UAV-2's host is behind."""
BEHIND_TICKS = 25
"""How far behind: its states come 25 ticks (0.5 s) late, beyond the monitor lag."""


def test_the_marker_declares_the_lateness_and_is_unchanged_on_time() -> None:
    tick = 0x01000077  # every byte of the tick field on the wire
    on_time = Link(3).encode(codec.tick_packed(tick), 0)
    assert on_time == Link(3).encode(codec.tick_message(tick), 0)
    assert on_time[1] == 4  # late_ms = 0 is stripped as trailing zeros: the old frame
    for late in (1, 255, 256, 500, 65535, 10**6):
        frame = Link(3).encode(codec.tick_packed(tick, late), 0)
        assert payload_u32(frame) == tick and payload_u16(frame, 4) == min(late, 65535)
        (rm,) = Link(1).receive(frame, 0)
        assert rm.msg.late_ms == min(late, 65535)


def _delay(stamp: int) -> int:
    """Ticks UAV-2's host sends its tick ``stamp`` late: from BEHIND_FROM on it falls
    behind by a tick every tick (it runs at half speed) until BEHIND_TICKS, then keeps
    pace that far behind."""
    return min(BEHIND_TICKS, max(0, stamp - BEHIND_FROM))


def _catch_up(stamp: int) -> int:
    """:func:`_delay`, then UAV-2's host on time again from tick 100 (the ticks it owes
    sent at once)."""
    return _delay(stamp) if stamp < 100 else 0


def _fly(declare: bool, delay: Callable[[int], int] = _delay, silent_from: int = 10**9,
         ticks: int = 200) -> tuple[Supervisor, list[Any]]:
    """UAV-1 of the hexagon at rest, monitored with the realtime lag on real frames; UAV-2's
    host is late by ``delay(stamp)`` ticks, its markers saying so (``declare``) or not, and
    sends nothing from stamp ``silent_from`` on."""
    sup, asm, lagged, rest, rx, tx = hexagon_uav1_at_rest(RATE)
    sent = {2: 0, 6: 0}  # the next stamp each sender sends
    decisions = []
    for tick in range(ticks):
        for j in (2, 6):
            while sent[j] <= tick and sent[j] + (delay(sent[j]) if j == 2 else 0) <= tick:
                stamp = sent[j]
                sent[j] += 1
                if j == 2 and stamp >= silent_from:
                    continue
                late_ms = 20 * delay(stamp) if j == 2 and declare else 0
                for frame in (tx[j].encode(codec.state_packed(rest[j], 2, stamp, RATE), 0),
                              tx[j].encode(codec.tick_packed(stamp, late_ms), 0)):
                    if frame_msgid(frame) == codec.dialect.MAVLINK_MSG_ID_MAVGUARD_TICK:
                        asm.take_marker(j, frame)  # as AgentLoop.consume_and_step does
                        continue
                    asm.add(rx.receive(frame, 0), tick)
        decision = step_uav1(sup, asm, lagged, rest, tick)
        if decision is not None:
            decisions.append(decision)
    return sup, decisions


def test_a_host_behind_the_clock_does_not_get_its_agents_named() -> None:
    sup, decisions = _fly(declare=True)
    assert decisions == []
    assert sup.excused > 100  # every tick of UAV-2's missing data, beyond the lag


def test_a_host_on_time_again_is_not_excused_any_more() -> None:
    """UAV-2's host falls behind 0.5 s, is on time again (its markers carry no
    ``late_ms``: the declaration ends), then UAV-2 falls silent (jammed): named ``comm``
    as any jammed agent."""
    sup, decisions = _fly(declare=True, delay=_catch_up, silent_from=160, ticks=220)
    assert sup.excused > 50  # while it was behind
    assert [(d.suspect, d.cls) for d in decisions] [:1] == [(2, "comm")]
    assert decisions[0].tick >= 160


def test_without_the_declaration_the_late_agent_is_named_as_jammed() -> None:
    """The control: the same late states, markers without ``late_ms`` (an old sender, or
    a delay on the radio, which the sender's own host cannot see): named ``comm``."""
    sup, decisions = _fly(declare=False)
    assert [(d.suspect, d.cls) for d in decisions][:1] == [(2, "comm")]
    assert sup.excused == 0


def test_a_realtime_agent_declares_how_late_it_sends_its_tick() -> None:
    """``AgentLoop``'s marker carries the lateness of its host's send (an injected wall
    clock: 1.234 s after tick 3 was due); a lockstep agent's never does."""
    from bridge.clock import LockstepClock, RealtimeClock
    from bridge.runtime import AgentLoop

    plan = duo_plan()
    wall = 1_000_000_000_000
    clock = RealtimeClock(20_000_000, epoch_ns=wall - 3 * 20_000_000 - 1_234_000_000,
                          wall=lambda: wall)
    frame = AgentLoop(plan, transport=Sink(), clock=clock)._marker_frame(3)
    assert payload_u32(frame) == 3 and payload_u16(frame, 4) == 1234
    lockstep = AgentLoop(plan, transport=Sink(), clock=LockstepClock(20_000_000))
    assert lockstep._marker_frame(3)[1] == 1  # tick 3 alone: no lateness on the wire


class _Inbox(Sink):
    """A transport that hands out the datagrams put in :attr:`inbox`."""

    def __init__(self) -> None:
        super().__init__()
        self.inbox: list[bytes] = []

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        got, self.inbox = self.inbox, []
        return got


def test_a_host_waits_for_a_neighbour_whose_host_declared_itself_late() -> None:
    """What each agent's pump takes from the markers (``MAVGUARD_TICK.late_ms``) and when its
    host's consume waits longer for it (``bridge.host._late_senders_deadline``): a
    neighbour that has not passed the tick, whose newest marker declared its host late and
    is at most the wait's ticks old. On time (no ``late_ms``), not heard from for longer
    (stopped, jammed), or already in: the deadline as before."""
    from bridge.clock import RealtimeClock
    from bridge.host import _late_senders_deadline
    from bridge.runtime import AgentLoop

    period = 20_000_000
    clock = RealtimeClock(period, epoch_ns=0, wall=lambda: 0)
    inbox = _Inbox()
    loop = AgentLoop(duo_plan(1), transport=inbox, clock=clock)
    uav2 = Link(2)

    def marker(tick: int, late_ms: int) -> None:
        inbox.inbox.append(uav2.encode(codec.tick_packed(tick, late_ms), tick * period))
        loop.pump(0.0)

    def deadline(tick: int) -> int:
        return _late_senders_deadline(1_000, period, tick, [loop], 7, 4)

    marker(4, 30)
    assert loop.barrier.declared_ms[2] == 30
    assert loop.late_pending(5, 4) and deadline(5) == 1_000 + 4 * period
    assert not loop.late_pending(9, 4) and deadline(9) == 7  # not heard from since tick 4
    marker(5, 45)  # passed tick 5: nothing to wait for there
    assert not loop.late_pending(5, 4) and deadline(5) == 7
    assert loop.barrier.declared_ms[2] == 45 and deadline(6) == 1_000 + 4 * period
    marker(5, 0)  # tick 5 re-declared: on time now (realtime keeps such markers)
    assert loop.barrier.declared_ms[2] == 0 and deadline(6) == 7


def test_a_host_counts_the_time_it_sat_idle_for_a_late_neighbour() -> None:
    """``runtime.late_wait_ms``: the time a host's consume sat idle past the tick's own
    deadline because it waited longer for a late neighbour (``LateIdle.from_ns``); its
    agents' steps in that time are not idle, and without a longer wait nothing is counted."""
    from bridge.host import SLICE_S, LateIdle, _TickWaits

    ms = 1_000_000
    now = [0]

    class Clock:
        def wall_ns(self) -> int:
            return now[0]

    class Io:
        def poll(self, timeout_s: float) -> tuple[list[int], list[bytes]]:
            now[0] += int(timeout_s * 1e9)  # nothing comes
            return [], []

    class Planned:
        silent: set[int] = set()

        def step(self, loop: Any, tick: int) -> None:
            now[0] += 10 * ms  # a step: 10 ms of CPU

        def step_all(self, loops: list[Any], tick: int, after: Any = None) -> None:
            for i, loop in enumerate(loops):  # (HostFaults.step_all: the banks as one)
                self.step(loop, tick)
                if after is not None:
                    after(i)

    def consume(idle_from: int | None, agents: list[int],
                allow: int = 10**9) -> tuple[int, int]:
        now[0] = 0
        waits = _TickWaits(Io(), {}, Planned(), Clock(), 0, b"", {},  # type: ignore[arg-type]
                           rejoin_ns=0, timeout_ns=0, resend_ns=0)
        idle = LateIdle(20 * ms)
        idle.from_ns, idle.allow_ns = idle_from, allow
        todo = [types.SimpleNamespace(id=a) for a in agents]
        waits._consume_when_in(3, todo, {2}, [], 80 * ms, idle)  # type: ignore[arg-type]
        assert idle.allow_ns == allow - idle.spent_ns
        return idle.spent_ns, now[0] - 10 * ms  # when the waiting agent stepped

    assert 80 * ms > SLICE_S * 1e9  # more than one poll
    # from its own deadline (5 ms) to the later one; UAV-1 stepped first, 0-10 ms: not idle
    assert consume(5 * ms, [2]) == (75 * ms, 80 * ms)
    assert consume(5 * ms, [1, 2]) == (70 * ms, 80 * ms)
    assert consume(None, [2]) == (0, 80 * ms)  # its own deadline: not counted
    # out of a budget (LateIdle): 30 ms idle left, the wait ends at 5 + 30 ms; none left,
    # at its own deadline
    assert consume(5 * ms, [2], allow=30 * ms) == (30 * ms, 35 * ms)
    assert consume(5 * ms, [1, 2], allow=30 * ms) == (30 * ms, 10 * ms + 30 * ms)
    assert consume(5 * ms, [2], allow=0) == (0, 5 * ms)


def test_a_late_neighbour_one_tick_behind_drains_the_idle_budget_not_the_swarm() -> None:
    """A sender that declares its host late and keeps its markers a tick behind (a key
    holder, or a delay on a late host's frames) is waited for out of a budget
    (``bridge.host.LateIdle``): a burst of ``LATE_IDLE_BURST_S``, then ``LATE_IDLE_SHARE``
    of a period per tick; on time again, the budget fills back up."""
    from bridge.host import LATE_IDLE_BURST_S, LATE_IDLE_SHARE, LateIdle

    period = 20_000_000
    budget = LateIdle(period)
    idle, ticks = [], 500
    for _ in range(ticks):  # each tick waited to its longest and nothing came: all idle
        budget.begin(5, 5 + 4 * period)
        idle.append(budget.allow_ns)
        budget.spend(5, 5 + budget.allow_ns)
        budget.end()
    burst, share = int(LATE_IDLE_BURST_S * 1e9), int(LATE_IDLE_SHARE * period)
    assert idle[0] == burst and all(i == share for i in idle[1:])
    assert sum(idle) == burst + (ticks - 1) * share == budget.spent_ns
    for _ in range(int(burst / share) + 1):  # on time (no longer wait): refilled
        budget.begin(5, 5)
        assert budget.from_ns is None and budget.bound(5, 7) == 7
        budget.end()
    budget.begin(5, 5 + period)
    assert budget.allow_ns == burst
