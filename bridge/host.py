"""An agent host: several agents (:class:`bridge.runtime.AgentLoop`) driven by one thread.

``mavguard run --agents-per-process K`` starts one host process per K agents; one agent
per process is a host of one. Every hosted agent stays a whole MAVLink endpoint: its own
sysid, ``Link`` (sequence numbers, signing stream), attack chains, onboard log and
transport endpoint (its own UDP socket, or its own Zenoh publishers on the host's
session). Frames between two agents of one host go through the transport like any
other; only the barrier's bookkeeping is shared (:mod:`bridge.barrier`).

Per tick ``k`` (:func:`run_host`):

1. every agent broadcasts (in id order);
2. lockstep: the host marks its own agents' progress in the others' barriers and sends
   its host marker to the other hosts;
3. it waits, on every agent endpoint and the host channel at once (:class:`HostIO`);
4. lockstep: once no agent waits for anything (every live agent of the swarm), every agent
   consumes tick ``k`` and steps; realtime: each agent consumes and steps as soon as its
   neighbours' frames of ``k`` are in, the others at the consume deadline with what they
   have (:class:`_TickWaits`).

Lockstep timeouts and marker re-sends are those of one agent per process (each agent gives
up on the senders it still waits for after ``lockstep_timeout_s``), so results do not
depend on the packing. A host whose step of a tick takes long (the redesign of large banks
after a removal) is not silent (:class:`SlowSteps`): in lockstep it sends a busy marker
every :data:`BUSY_EVERY_S` (:func:`bridge.barrier.busy_marker`), and a host waiting for it
restarts its timeout on each one, for at most :data:`BUSY_LIMIT_S` a tick, so lockstep
results do not depend on the machine's speed either; in realtime its agents re-declare how
late they are every period.
"""

from __future__ import annotations

import gc
import logging
import resource
import select
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Any, Protocol

from bridge import barrier, gcpolicy
from bridge.faults import (
    REJOIN_TIMEOUT_S,
    FaultSpec,
    HostFaults,
    rejoin_barriers,
)
from bridge.protocol import HELD_MARGIN, REALTIME_MONITOR_LAG
from bridge.runtime import AgentLoop, StopFlag

SLICE_S = 0.05
"""Longest single wait: stop flags and the launcher are checked at least this often."""
BUSY_EVERY_S = 0.25
"""A lockstep host stepping its agents for longer than this sends a busy marker, and again
every such interval while it steps (an eighth of the 2 s default timeout)."""
LATE_IDLE_BURST_S = 1.0
"""Realtime: the longest a host sits idle in a row of ticks for late neighbours
(:class:`LateIdle`)."""
LATE_IDLE_SHARE = 0.5
"""Realtime: the share of each period a host may sit idle for late neighbours, on average,
once :data:`LATE_IDLE_BURST_S` is spent (:class:`LateIdle`)."""
BUSY_LIMIT_S = 600.0
"""The longest a lockstep host waits for a tick on busy markers alone: past it, the
senders still waited for are given up on as after a timeout (a host stuck in a step whose
keepalive thread still runs must not hold the swarm for ever)."""

log = logging.getLogger(__name__)


class HostIO(Protocol):
    """What a host waits on: its agents' endpoints and the host channel."""

    def send_marker(self, data: bytes) -> None:
        """Send a host marker to every other host."""
        ...

    def poll(self, timeout_s: float) -> tuple[Sequence[int], list[bytes]]:
        """Wait up to ``timeout_s`` for anything; returns the agents whose endpoint has
        something to read (their ``transport.recv(0)`` will return it) and the host
        markers received."""
        ...

    def close(self) -> None: ...


class UdpHostIO:
    """A host over UDP: the agents' own sockets plus one host socket for host markers.

    Parameters
    ----------
    channel
        The host socket (a :class:`bridge.transport.udp.UdpTransport` whose peers are the
        other hosts' sockets).
    agents
        Agent id -> its :class:`~bridge.transport.udp.UdpTransport`.
    """

    def __init__(self, channel: Any, agents: Mapping[int, Any]) -> None:
        self.channel = channel
        self._poll = select.epoll()
        self._by_fd: dict[int, int] = {}
        for agent, transport in agents.items():
            fd = transport.fileno()
            self._by_fd[fd] = agent
            self._poll.register(fd, select.EPOLLIN)
        self._channel_fd = channel.fileno()
        self._poll.register(self._channel_fd, select.EPOLLIN)

    def send_marker(self, data: bytes) -> None:
        self.channel.send(data)

    def poll(self, timeout_s: float) -> tuple[Sequence[int], list[bytes]]:
        events = self._poll.poll(max(0.0, timeout_s))
        ready = []
        markers: list[bytes] = []
        for fd, _ in events:
            if fd == self._channel_fd:
                markers = self.channel.recv(0.0)
            else:
                ready.append(self._by_fd[fd])
        return ready, markers

    def close(self) -> None:
        self._poll.close()
        self.channel.close()


class SlowSteps:
    """What a host says while it steps a tick for long: ``act(tick)`` from a thread, every
    ``every_s`` once the step has lasted ``after_s``, until it ends.

    A host stalled in one tick's step (the redesign of its agents' banks after a removal)
    sends nothing else meanwhile. In lockstep ``act`` sends a busy marker
    (:func:`bridge.barrier.busy_marker`: the hosts waiting for this one restart their
    timeout); in realtime each agent that broadcast the tick re-declares its lateness
    (:meth:`bridge.runtime.AgentLoop.declare_behind`: its neighbours take it as behind,
    not jammed). The host calls :meth:`stepping` before it steps the tick and :meth:`done`
    after; ``act`` runs under a lock that :meth:`done` takes, so nothing of it is under way
    once the step is over (the host's own sends and records come only then).
    """

    def __init__(self, after_s: float, every_s: float, name: str) -> None:
        self._after, self._every = after_s, every_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tick = -1
        self._since = 0.0
        self._act: Callable[[int], None] | None = None
        self.acts = 0
        """Times ``act`` ran."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def stepping(self, tick: int, act: Callable[[int], None]) -> None:
        """The host starts stepping ``tick``; ``act(tick)`` says so if the step lasts."""
        with self._lock:
            self._act, self._since, self._tick = act, time.monotonic(), tick

    def done(self) -> None:
        """The host stepped the tick (waits for an ``act`` under way)."""
        with self._lock:
            self._tick, self._act = -1, None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * self._every + 1.0)

    def _run(self) -> None:
        while not self._stop.wait(self._every):
            with self._lock:
                tick, act = self._tick, self._act
                if tick < 0 or act is None or time.monotonic() - self._since < self._after:
                    continue
                try:
                    act(tick)
                except Exception:  # a closed channel at the end of the run: nothing to say
                    log.debug("slow step of tick %d not declared", tick, exc_info=True)
                    return
                self.acts += 1


class GcPauses:
    """The garbage collector's passes in a host's run: how many, the longest, the total
    (a pass stops every hosted agent: the first suspect of a latency outlier)."""

    def __init__(self) -> None:
        self.count = 0
        self.max_ns = 0
        self.total_ns = 0
        self._start = 0

    def __call__(self, phase: str, info: Mapping[str, Any]) -> None:
        if phase == "start":
            self._start = time.perf_counter_ns()
            return
        took = time.perf_counter_ns() - self._start
        self.count += 1
        self.total_ns += took
        if took > self.max_ns:
            self.max_ns = took

    def as_dict(self) -> dict[str, Any]:
        return {"gc_passes": self.count, "gc_pause_max_ms": self.max_ns / 1e6,
                "gc_pause_total_ms": self.total_ns / 1e6}


class _TickWaits:
    """How a host waits for a tick's inputs and steps its agents (:func:`run_host`, 3-4)."""

    def __init__(self, io: HostIO, by_id: dict[int, AgentLoop], planned: HostFaults,
                 clock: Any, host: int, key: bytes, barriers: Mapping[int, frozenset[int]],
                 *, rejoin_ns: int, timeout_ns: int, resend_ns: int) -> None:
        self.io, self.by_id, self.planned, self.clock = io, by_id, planned, clock
        self.host, self.key, self.barriers = host, key, barriers
        self.rejoin_ns, self.timeout_ns, self.resend_ns = rejoin_ns, timeout_ns, resend_ns
        self.rejected = 0
        """Host markers whose HMAC (or form) was wrong."""

    def take(self, ready: Sequence[int], markers: list[bytes], pending: set[int], tick: int,
             sending: Sequence[AgentLoop], marker_bytes: bytes) -> bool:
        """Pump the agents with something to read, apply the other hosts' markers, and drop
        from ``pending`` the agents that no longer wait for anything. True when another
        host said it is busy stepping towards ``tick`` (a busy marker of ``tick - 1`` or
        later)."""
        by_id = self.by_id
        touched = set(ready)
        busy = False
        for agent in ready:
            by_id[agent].pump(0.0)
        rejoining = self.barriers.get(tick)
        for data in markers:
            got = barrier.decode(data, self.key)
            if got is None:
                self.rejected += 1
                continue
            if got.host == self.host:
                continue
            if barrier.is_busy(got):
                busy = busy or got.tick >= tick - 1
                continue
            barrier.apply(got, by_id)
            touched.update(pending)
            if rejoining and got.tick == tick and any(m.agent in rejoining for m in got.marks):
                # a fresh process is back: what this host sent for the tick may have gone out
                # before it could take it (once per such marker)
                for loop in sending:
                    loop.send_marker(tick)
                self.io.send_marker(marker_bytes)
        for agent in touched & pending:
            if not by_id[agent].waiting_for(tick):
                pending.discard(agent)
        return busy

    def lockstep(self, tick: int, loops: Sequence[AgentLoop], sending: Sequence[AgentLoop],
                 started: int, marker_bytes: bytes, stop: StopFlag | None) -> None:
        """Wait until no live agent of this host waits for anything of ``tick`` (or give
        up on the senders after the lockstep timeout, as one agent per process does).

        The timeout counts from ``started`` or from the last busy marker of another host,
        whichever is later (a host still stepping is not silent), but never past
        :data:`BUSY_LIMIT_S` after ``started``."""
        by_id, clock = self.by_id, self.clock
        # a stopped agent or one whose radio is off still keeps the swarm's tick (its host
        # waits for the others as ever; its host marker covers it for them)
        pending = {loop.id for loop in loops
                   if loop.id not in self.planned.crashed and loop.waiting_for(tick)}
        resent = False
        limit_ns = self.rejoin_ns if tick in self.barriers else self.timeout_ns
        busy_limit_ns = max(limit_ns, int(BUSY_LIMIT_S * 1e9))
        heard = started  # the later of the start of the wait and the last busy marker
        while pending:
            now = clock.wall_ns()
            if now - heard >= limit_ns or now - started >= busy_limit_ns:
                for agent in sorted(pending):
                    loop = by_id[agent]
                    loop.give_up_on(loop.waiting_for(tick), tick)
                break
            if not resent and now - started >= self.resend_ns:
                # a marker lost at start-up must not cost the timeout
                for agent in sorted(pending):
                    by_id[agent].send_marker(tick)
                self.io.send_marker(marker_bytes)
                resent = True
            if stop is not None and stop.is_set():
                return
            wait_ns = min(limit_ns - (now - heard), busy_limit_ns - (now - started))
            ready, markers = self.io.poll(min(SLICE_S, wait_ns / 1e9))
            if self.take(ready, markers, pending, tick, sending, marker_bytes):
                heard = clock.wall_ns()
        if heard != started and clock.wall_ns() - started >= limit_ns:
            # this tick's wait outlasted the timeout on busy markers alone
            for loop in loops:
                loop.counters.busy_waits += 1

    def consume_realtime(self, tick: int, sending: Sequence[AgentLoop],
                         stepping: Sequence[AgentLoop], deadline: int,
                         idle: LateIdle) -> None:
        """Step every agent as soon as its neighbours' frames of ``tick`` are in, the others
        at ``deadline`` with what they have.

        An agent whose inputs are complete does not wait for the slowest input of its host:
        the host steps it while the frames of the others are still on their way (and looks
        for them between two steps), so its CPU goes into the wait instead of after it.
        Between two steps it reads whatever came in, so a frame's arrival is taken when it
        arrives, not after the host's last step of the tick. The time it sits idle past the
        tick's own deadline comes out of ``idle`` (:meth:`LateIdle.begin`)."""
        silent = self.planned.silent
        pending = {loop.id for loop in sending if loop.waiting_for(tick)}
        # a silent agent (radio off) steps last: what is sent to it for the tick is lost
        todo = [loop for loop in stepping if loop.id not in silent]
        self._consume_when_in(tick, todo, pending, sending, deadline, idle)
        for loop in stepping:
            if loop.id in silent:
                self.planned.step(loop, tick)

    def _consume_when_in(self, tick: int, todo: list[AgentLoop], pending: set[int],
                         sending: Sequence[AgentLoop], deadline: int, idle: LateIdle) -> None:
        io, clock = self.io, self.clock

        def look(_: int) -> None:
            # what came in meanwhile: the inputs still missing, and the next tick's frames
            # of a host a little ahead (read as each agent's step ends: their latency is
            # theirs, not the time this host spends stepping)
            ready, markers = io.poll(0.0)
            if ready or markers:
                self.take(ready, markers, pending, tick, sending, b"")

        while todo:
            now_in = [loop for loop in todo if loop.id not in pending]
            if now_in:  # stepped together (their banks as one), the others may be in after
                todo = [loop for loop in todo if loop.id in pending]
                self.planned.step_all(now_in, tick, look)
                continue
            now = clock.wall_ns()
            timeout = idle.bound(now, deadline - now)
            if timeout <= 0:  # the rest step with what they have
                self.planned.step_all(todo, tick)
                return
            ready, markers = io.poll(min(SLICE_S, timeout / 1e9))
            idle.spend(now, clock.wall_ns())
            self.take(ready, markers, pending, tick, sending, b"")


def run_host(loops: Sequence[AgentLoop], io: HostIO, *, host: int = 0,
             key: bytes = b"", recipients: Mapping[int, tuple[int, ...]] | None = None,
             faults: Sequence[FaultSpec] = (),
             restart: Callable[[AgentLoop, int], AgentLoop] | None = None, start: int = 0,
             stop: StopFlag | None = None,
             progress: Callable[[int], None] | None = None, progress_every: int = 0,
             alive: Callable[[], bool] | None = None,
             say_slow: bool = True) -> int:
    """Run the hosted ``loops`` for their plan's ticks (or until ``stop``); returns ticks done.

    ``host`` is this host's index (in its markers), ``key`` the swarm's signing key (host
    markers carry an HMAC when it is set), ``recipients`` what each agent's frames reach
    when the transport decides it (Zenoh subscriptions) rather than the agent, ``faults``
    the planned faults of the hosted agents (:mod:`bridge.faults`), ``restart(old, tick)``
    the fresh loop of a hosted agent restarted at ``tick`` (it takes the old one's place in
    ``loops``), ``start`` the first tick (a restarted agent's process: ``loops`` were
    built to start there; in lockstep the host first passes ``start - 1`` with the swarm,
    sending nothing and consuming nothing, so that no agent sends a frame of ``start``
    before this process can take it, and its agents send none before every other agent
    is at ``start``). ``say_slow``: while a step lasts long, say so (:class:`SlowSteps`:
    busy markers in lockstep, re-declared lateness in realtime).
    """
    if not loops:
        return 0
    plan = loops[0].plan
    clock = loops[0].clock
    realtime = clock.realtime
    by_id = {loop.id: loop for loop in loops}
    planned = HostFaults([f for f in faults if f.agent in by_id], plan.rate_hz,
                         own_process=len(by_id) == 1)
    barriers: dict[int, frozenset[int]] = {}
    if faults and not realtime:
        barriers = rejoin_barriers(faults, plan.rate_hz)
        planned.plan_gaps(loops, faults, plan.ticks)
    loops = list(loops)
    replace = None
    if planned.rejoins and restart is not None:
        make = restart

        def replace(old: AgentLoop, tick: int) -> AgentLoop:
            fresh = make(old, tick)
            fresh.hosted = old.hosted
            fresh.gc_pauses = old.gc_pauses
            fresh.cpu_at_start, fresh.switches_at_start = old.cpu_at_start, old.switches_at_start
            loops[loops.index(old)] = fresh
            return fresh
    rejoin_ns = int(REJOIN_TIMEOUT_S * 1e9)
    first = start - 1 if start and not realtime else start  # the rejoin barrier first
    timeout_ns = int(plan.lockstep_timeout_s * 1e9)
    resend_ns = min(timeout_ns // 4, 250_000_000)
    grace_ns = plan.period_ns // 4
    wait_ticks = REALTIME_MONITOR_LAG - HELD_MARGIN  # a late sender waited for, at most
    late_idle = LateIdle(plan.period_ns)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    for loop in loops:
        loop.cpu_at_start = usage.ru_utime + usage.ru_stime
        loop.switches_at_start = (usage.ru_nvcsw, usage.ru_nivcsw)
        loop.hosted = len(loops)
    slow = None
    if say_slow and realtime:
        # declared once a step lasts what the receivers take as behind (the monitor lag
        # less its margin), then every period
        period_s = plan.period_ns / 1e9
        slow = SlowSteps((REALTIME_MONITOR_LAG - HELD_MARGIN) * period_s, period_s,
                         "mavguard-behind")
    elif say_slow:
        every_s = min(BUSY_EVERY_S, timeout_ns / 8e9)
        slow = SlowSteps(every_s, every_s, f"mavguard-busy-{host}")

    def busy(tick: int) -> None:
        io.send_marker(barrier.encode(barrier.busy_marker(host, tick), key))

    waits = _TickWaits(io, by_id, planned, clock, host, key, barriers,
                       rejoin_ns=rejoin_ns, timeout_ns=timeout_ns, resend_ns=resend_ns)
    ticks_done = 0
    pauses = GcPauses()
    for loop in loops:
        loop.gc_pauses = pauses
    gc.callbacks.append(pauses)
    thresholds = gcpolicy.begin()
    try:
        for tick in range(first, plan.ticks):
            if stop is not None and stop.is_set():
                break
            if alive is not None and tick % plan.rate_hz == 0 and tick and not alive():
                break
            late = clock.wait_tick(tick)
            if planned.any:
                planned.begin(tick, by_id, replace)
            sending: list[AgentLoop]
            stepping: list[AgentLoop]
            if tick < start:  # a fresh process at the rejoin barrier: quiet, nothing consumed
                sending, stepping = [], []
            else:
                sending, stepping = planned.split(loops)
            for loop in loops:
                loop.now_tick = tick
            for loop in sending:
                if late > plan.period_ns // 2:
                    loop.counters.late_ticks += 1
                loop.broadcast(tick)
            marker_bytes = b""
            if not realtime:
                own = barrier.host_marker(host, tick, loops, sending, recipients)
                barrier.apply(own, by_id)
                marker_bytes = barrier.encode(own, key)
                io.send_marker(marker_bytes)
            deadline = clock.deadline_ns(tick)
            started = clock.wall_ns()
            if deadline is not None:  # a tick that started late still gives a quarter period
                deadline = max(deadline, started + grace_ns)
            for loop in loops:
                loop.pump(0.0)
            if realtime:
                assert deadline is not None
                own_deadline = deadline
                deadline = _late_senders_deadline(started, plan.period_ns, tick, sending,
                                                  deadline, wait_ticks)
                late_idle.begin(own_deadline, deadline)
                if slow is not None:
                    slow.stepping(tick, partial(_declare_behind, sending))
                waits.consume_realtime(tick, sending, stepping, deadline, late_idle)
                late_idle.end()
                if slow is not None:
                    slow.done()
                    for loop in sending:
                        loop.record_declared(tick)
            else:
                waits.lockstep(tick, loops, sending, started, marker_bytes, stop)
                if slow is not None:
                    slow.stepping(tick, busy)
                planned.step_all(stepping, tick)  # their banks stepped together
                if slow is not None:
                    slow.done()
            ticks_done = tick + 1
            if progress is not None and progress_every and ticks_done % progress_every == 0:
                progress(ticks_done)
    finally:
        gcpolicy.end(thresholds)
        gc.callbacks.remove(pauses)
        if slow is not None:
            slow.close()
    for loop in loops:
        loop.counters.host_markers_rejected = waits.rejected
        loop.counters.late_wait_ms = late_idle.spent_ns // 1_000_000
        if not realtime:
            loop.counters.busy_markers_sent = 0 if slow is None else slow.acts
    return ticks_done


class LateIdle:
    """Realtime: the budget of idle time a host may spend waiting for neighbours whose host
    declared itself late (:func:`_late_senders_deadline`): :data:`LATE_IDLE_BURST_S` at
    most, refilled by :data:`LATE_IDLE_SHARE` of a period per tick, spent by the time the
    host sits idle past a tick's own deadline. Honest late hosts sat idle so for 114-699 ms
    of a 5.4-8.4 s run at 80 agents, 209-1193 ms of 7-8.3 s at 100 (two hosts, UDP; the
    budget did not run out: 0 missing inputs, as without it); a sender that declares itself
    late and keeps its markers a tick behind (a key holder, or a ``delay`` on a late host's
    frames) slows its neighbours' hosts by that share of a period per tick at most, not to
    a quarter of real time. Only idle time counts: the steps of the agents not waiting,
    done meanwhile, would be done anyway (counted, they drained the budget, and a late
    neighbour slipped past the wait for the rest of the run: 80 agents, 761-909 missing
    inputs against 0)."""

    def __init__(self, period_ns: int) -> None:
        self.cap_ns = int(LATE_IDLE_BURST_S * 1e9)
        self.refill_ns = int(LATE_IDLE_SHARE * period_ns)
        self.credit_ns = self.cap_ns
        self.from_ns: int | None = None
        """During a consume waiting longer for a late neighbour: the tick's own deadline,
        from which idle time counts (else None)."""
        self.allow_ns = 0
        """With :attr:`from_ns`: how long the host may still sit idle past it."""
        self.spent_ns = 0
        """The time the host sat idle past its ticks' own deadlines, in all
        (``runtime.late_wait_ms``)."""

    def begin(self, own: int, deadline: int) -> None:
        """A tick's consume, whose own deadline ``own`` the wait for late senders put off to
        ``deadline``: it may sit idle past ``own`` for what the budget holds."""
        self.credit_ns = min(self.cap_ns, self.credit_ns + self.refill_ns)
        if deadline > own:
            self.from_ns, self.allow_ns = own, max(0, self.credit_ns)
        else:
            self.from_ns = None

    def bound(self, now: int, timeout: int) -> int:
        """``timeout`` (ns from ``now``) cut to what the budget lets the host sit idle."""
        if self.from_ns is None:
            return timeout
        return min(timeout, max(0, self.from_ns - now) + self.allow_ns)

    def spend(self, before: int, after: int) -> None:
        """The host sat idle from ``before`` to ``after``: the part past the own deadline
        comes off what it may still sit idle."""
        if self.from_ns is not None:
            idle = max(0, after - max(before, self.from_ns))
            self.allow_ns -= idle
            self.spent_ns += idle

    def end(self) -> None:
        """The consume is over: what it sat idle comes off the budget."""
        if self.from_ns is not None:
            self.credit_ns = min(self.credit_ns, self.allow_ns)
            self.from_ns = None


def _late_senders_deadline(started: int, period_ns: int, tick: int,
                           sending: Sequence[AgentLoop], deadline: int, wait_ticks: int) -> int:
    """Realtime: the consume deadline of ``tick``, later when a neighbour the host's agents
    still wait for declared its host late (``MAVGUARD_TICK.late_ms``) and is at most
    ``wait_ticks`` behind: the host waits for its frames up to ``wait_ticks`` periods from
    ``started`` (docs/design.md, "A late host").

    Stepping without them, an agent controls on held data, and the held-data corrections
    (swarm-wide), the late corrections and the data beyond the monitor lag that follow cost
    its host more per tick than the step it saved: the host fell behind too and stayed
    behind (measured: 100 agents on two hosts). Waiting, hosts that are late run with each
    other at the speed the machine allows and catch up together. Senders not heard from in
    ``wait_ticks`` ticks (stopped, jammed, far behind) are not waited for."""
    if any(loop.late_pending(tick, wait_ticks) for loop in sending):
        return max(deadline, started + wait_ticks * period_ns)
    return deadline


def _declare_behind(loops: Sequence[AgentLoop], tick: int) -> None:
    """Realtime: every agent of ``loops`` re-declares how late its host is on ``tick``."""
    for loop in loops:
        loop.declare_behind(tick)
