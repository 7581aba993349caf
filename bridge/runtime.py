"""The agent runtime: clock + transport + link + stage chains + recorder + AgentCore.

This is the only module of the swarm that reads a clock or touches a socket
on behalf of an agent; everything it drives is sans-IO. It implements the
per-tick protocol of ``docs/design.md`` for one agent, tick ``k``:

1. **broadcast**: the agent's own believed state of tick ``k`` (LOCAL_POSITION_NED),
   the monitor report of tick ``k-1`` (MAVGUARD_MONITOR), new accusations and
   graph changes, STATUSTEXT alerts on decisions, HEARTBEAT once a second. Each
   frame is encoded by the :class:`bridge.link.Link`, recorded on
   ``/uav/{id}/tx``, passed through the outbound chain and sent; then the
   chain is polled (delayed / injected frames) and the ``MAVGUARD_TICK(k)``
   barrier marker is sent **outside** the chain (and outside the receivers'
   inbound chains: a drop attack cannot stall the barrier).
2. **gather**: frames are pulled from the transport into one FIFO per sender
   (sender = the sysid in the frame). Tick ``k`` consumes, per sender, every
   frame up to and including that sender's ``MAVGUARD_TICK(k)``; later frames
   wait for tick ``k+1``. Consumption never depends on how the frames of
   different senders interleaved, so lockstep runs are deterministic on any
   transport. *Lockstep* waits until every live agent's marker ``k`` is in
   (timeout ``lockstep_timeout_s``; a silent agent is recorded as missing,
   dropped from the barrier until it speaks again, and the tick proceeds with
   its last value). *Realtime* waits until the markers are in or until
   ``clock.CONSUME_AT`` (3/4) of the period, whichever is first; a tick that
   started late waits at least ``period/4`` after its own broadcast (even past
   the start of the next tick, which is late anyway), since a machine-wide
   stall delays every sender alike. A neighbour whose tick-``k`` state is not
   in by then is a deadline miss. With no misses both consume exactly the
   same frames.
3. **consume**: per sender in sysid order, frames go through the inbound
   chain (markers bypass it), are recorded on ``/uav/{id}/rx`` with the tick's
   time, checked and decoded by ``Link.receive`` (counted, never raised), and
   fed to the :class:`InputAssembler` with the tick they were consumed in.
4. **step**: ``AgentCore.step`` (monitor, isolation, removal, control law,
   emulator); state, truth, residuals and decisions are recorded. In realtime
   the monitor runs :data:`REALTIME_MONITOR_LAG` ticks behind the control
   (:class:`LaggedMonitor`): it sees late states at their own tick and the
   exact effect of held data (``MAVGUARD_HELD``), docs/design.md "Held data".

The lockstep barrier spans every live agent of the swarm, not only the
neighbours: removal counts accusations from any neighbour of the suspect,
which may be two hops away, and a deterministic run needs those consumed at
a fixed tick.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from agents.bank_batch import Steps, drive
from agents.config import MonitorConfig, SigningConfig, SwarmConfig, VehicleConfig
from agents.core import AgentCore, TickInputs
from bridge import codec
from bridge.barrier import Barrier
from bridge.clock import Clock
from bridge.framing import (
    MIN_FRAME,
    VIEW_DECODERS,
    frame_msgid,
    frame_sysid,
    frames_with,
    payload_u32,
    split_tagged,
)
from bridge.link import Link
from bridge.protocol import (
    GCS_ONLY_MSGIDS,
    MAX_BATCH_BYTES,
    MSGID_STATE,
    MSGID_TICK,
    REALTIME_MONITOR_LAG,
    SWARM_WIDE_MSGIDS,
    accusation_row,
    alarm_row,
    decision_row,
    monitor_inputs,
    outbound_messages,
    removal_row,
    uses_frame,
)
from bridge.recorder import (
    ATTACK_TOPIC,
    GRAPH_TOPIC,
    attack_json,
    event_json,
    graph_json,
    uav_topic,
)
from bridge.signing import signed_by
from bridge.stages import Chain, Stage
from bridge.summary import TruthTrack, agent_summary
from bridge.transport.base import Transport

if TYPE_CHECKING:  # the ground-station services import the whole dialect: only with --gcs
    from bridge.gcs import GcsServices

# --------------------------------------------------------------------------- the agent loop


@dataclass(frozen=True)
class AgentPlan:
    """Everything one agent needs from the scenario (``tools.scenario.Scenario`` fields)."""

    agent_id: int
    swarm: SwarmConfig
    vehicle: VehicleConfig
    monitor: MonitorConfig
    signing: SigningConfig
    rate_hz: int
    ticks: int
    seed: int
    lockstep_timeout_s: float = 2.0
    scenario_name: str = ""

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    @classmethod
    def from_scenario(cls, scenario: Any, agent_id: int) -> AgentPlan:
        """Plan for ``agent_id`` from a ``tools.scenario.Scenario`` (duck-typed)."""
        return cls(agent_id=agent_id, swarm=scenario.swarm, vehicle=scenario.vehicle,
                   monitor=scenario.monitor, signing=scenario.signing,
                   rate_hz=scenario.rate_hz, ticks=scenario.ticks, seed=scenario.seed,
                   lockstep_timeout_s=scenario.lockstep_timeout_s,
                   scenario_name=scenario.name)


@dataclass
class AgentAttacks:
    """The attacks that sit at one agent: stage chains and the emulator disturbance."""

    outbound: Sequence[Stage] = ()
    inbound: Sequence[Stage] = ()
    disturbance: Callable[[int], NDArray[np.float64] | None] | None = None
    """``t_ns -> (axes,)`` acceleration added to the emulator, or None."""
    emulator_specs: Sequence[Any] = ()
    """The attack specs behind ``disturbance`` (``active(t_ns)``, ``as_dict()``, ``kind``,
    ``target``): their on/off transitions go to ``/attack/truth`` like a stage's events."""


class _EmulatorTruth:
    """On/off truth events of emulator (node) attacks, in the attack stages' event format."""

    def __init__(self, specs: Sequence[Any]) -> None:
        self.specs = list(specs)
        self._on = [False] * len(self.specs)
        self._events: list[dict[str, Any]] = []

    def update(self, t_ns: int) -> None:
        for index, spec in enumerate(self.specs):
            on = bool(spec.active(t_ns))
            if on != self._on[index]:
                self._on[index] = on
                self._events.append({
                    "event": "on" if on else "off", "t_ns": int(t_ns), "t_s": t_ns / 1e9,
                    "kind": spec.kind, "target": spec.target,
                    "stage": f"{spec.kind}@{spec.target}:emulator", "params": spec.as_dict()})

    def drain_events(self) -> list[dict[str, Any]]:
        out, self._events = self._events, []
        return out


@dataclass
class _Counters:
    sent: int = 0
    unchecked: int = 0
    own_sysid: int = 0
    barrier_timeouts: int = 0
    deadline_misses: int = 0
    missing_inputs: int = 0
    marker_resends: int = 0
    """This agent's tick markers re-announced (:meth:`AgentLoop.send_marker`): a wall-time
    effect, as ``markers_repeated``."""
    markers_repeated: int = 0
    """Markers received for the tick their sender had already marked (a re-announcement),
    not queued, recorded or counted as received."""
    busy_waits: int = 0
    """Lockstep ticks whose wait outlasted the timeout on another host's busy markers."""
    busy_markers_sent: int = 0
    """Busy markers this agent's host sent (lockstep, ``bridge.host.SlowSteps``)."""
    behind_markers_sent: int = 0
    """Realtime: markers of a tick re-declaring how late this agent's host is while it
    steps that tick for long (``bridge.host.SlowSteps``); also in ``sent``."""
    late_ticks: int = 0
    held_sent: int = 0
    host_markers_rejected: int = 0
    late_wait_ms: int = 0
    """Realtime: the time this agent's host sat past its ticks' own deadlines for neighbours
    whose host declared itself late (``bridge.host._late_senders_deadline``): idle, in all."""


_LAT_FINE_NS, _LAT_FINE_BINS = 10_000, 2_000
_LAT_COARSE_NS, _LAT_COARSE_BINS = 1_000_000, 2_000
_LAT_WIDE_NS, _LAT_WIDE_BINS = 100_000_000, 580
_LAT_FINE_END = _LAT_FINE_NS * _LAT_FINE_BINS  # 20 ms
_LAT_COARSE_END = _LAT_FINE_END + _LAT_COARSE_NS * _LAT_COARSE_BINS  # 2.02 s
_LAT_WIDE_FROM = _LAT_FINE_BINS + _LAT_COARSE_BINS  # the first 100 ms bin
_LAT_BINS = _LAT_WIDE_FROM + _LAT_WIDE_BINS + 1  # the last: 60.02 s and more


@dataclass
class _Latency:
    """State-to-neighbour latency histogram: 10 us bins up to 20 ms, 1 ms bins up to 2.02 s
    (a loaded machine sees stalls of 100 ms and more), then 100 ms bins up to 60.02 s (a
    swarm far behind the clock: a realtime 100-agent flight's redesigns after a removal
    put its hosts 2 s and more behind); the last bin holds the rest."""

    counts: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(_LAT_BINS, dtype=np.int64))

    def add(self, latency_ns: int) -> None:
        lat = max(latency_ns, 0)
        if lat < _LAT_FINE_END:
            idx = lat // _LAT_FINE_NS
        elif lat < _LAT_COARSE_END:
            idx = _LAT_FINE_BINS + (lat - _LAT_FINE_END) // _LAT_COARSE_NS
        else:
            idx = min(_LAT_WIDE_FROM + (lat - _LAT_COARSE_END) // _LAT_WIDE_NS, _LAT_BINS - 1)
        self.counts[idx] += 1

    def quantile_ms(self, q: float) -> float | None:
        """Upper edge of the bin holding the q-quantile, in ms (the last bin's lower edge:
        the quantile is at least that)."""
        total = int(self.counts.sum())
        if total == 0:
            return None
        idx = int(np.searchsorted(np.cumsum(self.counts), q * total))
        if idx < _LAT_FINE_BINS:
            return (idx + 1) * _LAT_FINE_NS / 1e6
        if idx < _LAT_WIDE_FROM:
            return (_LAT_FINE_END + (idx - _LAT_FINE_BINS + 1) * _LAT_COARSE_NS) / 1e6
        wide = min(idx - _LAT_WIDE_FROM + 1, _LAT_WIDE_BINS)
        return (_LAT_COARSE_END + wide * _LAT_WIDE_NS) / 1e6


MAX_QUEUED = 1 << 16
"""Frames one sender's FIFO holds between two consumes (a genuine sender puts ~5 a tick
there): a flood cannot grow an agent's memory without bound."""
MAX_ARRIVALS = 1 << 14
"""Latencies of pumped, unchecked state frames an agent keeps (a flood cannot grow it)."""


class AgentLoop:
    """One agent's per-tick protocol as separate phases (see the module docstring).

    :func:`bridge.host.run_host` drives one or several in a host process;
    :func:`run_swarm_inprocess` drives many of them round-robin in one thread.
    """

    def __init__(self, plan: AgentPlan, *, transport: Transport, clock: Clock,
                 attacks: AgentAttacks | None = None, recorder: Any | None = None,
                 audience: Callable[[Sequence[int], bool], None] | None = None,
                 monitor_lag: int | None = None, gcs: GcsServices | None = None,
                 start_tick: int = 0) -> None:
        self.plan = plan
        self.gcs = gcs
        """Ground-station services (``--gcs``): their telemetry and answers go out with
        each broadcast; frames of non-members are handed to them; accepted parameter
        writes are applied before the step and recorded (a ``param`` event)."""
        if monitor_lag is None:
            monitor_lag = REALTIME_MONITOR_LAG if clock.realtime else 0
        self.monitor_lag = monitor_lag
        """Ticks the monitor runs behind the control: 0 in lockstep, where every tick's
        data are in before the step; :data:`REALTIME_MONITOR_LAG` in realtime."""
        self.audience = audience
        """Optional sparse fan-out (UDP): ``audience(ids, relay)`` points the next
        sends at agents ``ids`` (plus extra listeners such as a GCS relay when
        ``relay``). See :meth:`_send_batch`; both clocks (the lockstep barrier
        only needs every agent's markers). Without it every frame goes to
        every peer (Zenoh: fan-out by subscription)."""
        self._audience_now: tuple[tuple[int, ...], bool] | None = None
        self._rest_key: tuple[int, ...] | None = None
        self._rest: tuple[int, ...] = ()
        self.id = plan.agent_id
        self.transport = transport
        self.clock = clock
        self.recorder = recorder
        attacks = attacks or AgentAttacks()
        self.outbound = Chain(attacks.outbound)
        self.inbound = Chain(attacks.inbound)
        self.disturbance = attacks.disturbance
        self._emulator_truth = _EmulatorTruth(attacks.emulator_specs)
        self.link = Link(plan.agent_id, signing=plan.signing)
        # (one binding, every tick; each frame or junk run of a datagram a unit of its own)
        self._receive = self.link.receive_with(VIEW_DECODERS, unit=True)
        if gcs is not None:  # SYS_STATUS: the link's received and rejected frames
            gcs.telemetry.link_counts = self._link_counts
        self.core = AgentCore(plan.agent_id, plan.swarm, plan.vehicle, plan.monitor,
                              plan.rate_hz, plan.seed, monitor_lag=monitor_lag)
        self.assembler, self.lagged = monitor_inputs(plan.agent_id, plan.swarm, plan.vehicle,
                                                     plan.rate_hz, monitor_lag)
        self._held_out: list[tuple[int, NDArray[np.float64]]] = []
        """Own resolved ``du`` waiting for the next broadcast."""
        self.others = tuple(i for i in plan.swarm.ids if i != plan.agent_id)
        self._members = frozenset(self.others)
        self.barrier = Barrier(self.others)
        """The tick barrier's state for this agent: what :meth:`pump` brought in, per sender."""
        self.sent_to: tuple[int, ...] = ()
        """The agents the last broadcast sent every frame to (its neighbours then)."""
        self.sent_wide = False
        """Whether the last broadcast also went to every other agent (swarm-wide frames)."""
        self._last_out: Any | None = None
        self.counters = _Counters()
        self.frames_from: dict[int, int] = {}
        """Frames pulled from the transport per sender sysid (before any check)."""
        self._marked: tuple[int, bytes] = (-1, b"")
        """The tick this agent last marked and its marker frame (:meth:`send_marker`)."""
        self.latency = _Latency()
        self.decisions: list[dict[str, Any]] = []
        self.alarms: list[dict[str, Any]] = []
        self.accusations: list[dict[str, Any]] = []
        self.removals: list[dict[str, Any]] = []
        self.missing: list[dict[str, Any]] = []
        self.truth = TruthTrack(self.core.truth, plan.ticks)
        """The emulator's state at :attr:`start_tick` and after every step (one row per tick)."""
        self.start_tick = start_tick
        """The first tick this agent steps: 0, or a ``restart`` fault's rejoin tick (a fresh
        agent, :mod:`bridge.faults`: its core starts there from the initial state)."""
        self.core.tick = start_tick
        self.ready_tick: int | None = None
        self.ticks_done = max(0, start_tick - 1)
        """The next tick to consume (a fresh agent passes the tick before its first with
        the others, consuming nothing: the lockstep rejoin barrier, ``bridge.faults``)."""
        self.cpu_at_start: float | None = None
        """Process CPU seconds when the first tick started (set by :func:`bridge.host.run_host`)."""
        self.switches_at_start: tuple[int, int] | None = None
        """Process (voluntary, involuntary) context switches when the first tick started."""
        self.niceness: int | None = None
        """Scheduling niceness the agent ran at (set by the agent process in realtime)."""
        self.cpu: int | None = None
        """The core a lockstep agent process is pinned to (None: not pinned)."""
        self.forked = False
        """Its host process was forked from the launcher (:mod:`tools.prefork`), not started
        as a fresh interpreter."""
        self.pss_mb: float | None = None
        """Its host's proportional set size at the end of the run (Linux; None elsewhere)."""
        self.now_tick = start_tick
        self._arrived: dict[bytes, int] = {}
        """Realtime: state frames pumped but not yet checked -> their latency, ns."""
        self.crashed_tick: int | None = None
        """The tick a planned ``crash`` stopped the agent at (its host runs on)."""
        """The tick its host is at (ahead of :attr:`ticks_done` while the agent hangs)."""
        self.radio_lost = 0
        self.queue_dropped = 0
        """Frames dropped because a sender's FIFO already held :data:`MAX_QUEUED` (a flood)."""
        """Frames that arrived while the agent's radio was off (a ``silence`` fault)."""
        self.gc_pauses: Any = None
        """The garbage collector's passes during the host's run (``bridge.host.GcPauses``)."""
        self.hosted = 1
        """Agents in this agent's process (its host, :mod:`bridge.host`); process-wide
        figures of the summary (CPU, memory) are the host's."""
        self._tx = uav_topic(self.id, "tx")
        self._rx = uav_topic(self.id, "rx")
        self._state_topic = uav_topic(self.id, "state")
        self._residual_topic = uav_topic(self.id, "residual")
        self._truth_topic = uav_topic(self.id, "truth")
        self._declared: list[tuple[bytes, int]] = []
        """Markers :meth:`declare_behind` sent in the current step, with their wall times."""
        self._delivered: list[bytes] = []
        """Frames delivered in the current consume, in order (recorded on /uav/{id}/rx)."""
        self._heard_key: tuple[int, ...] | None = None
        self._heard: frozenset[int] = frozenset()

    # -- helpers
    def _now_wall(self) -> int:
        return self.clock.wall_ns()

    def _set_audience(self, wanted: tuple[int, ...], relay: bool) -> None:
        key = (wanted, relay)
        if self.audience is not None and key != self._audience_now:
            self.audience(wanted, relay)
            self._audience_now = key

    def _send_batch(self, batch: list[bytes]) -> None:
        """Send a tick's frames concatenated into as few transport messages as possible.

        One datagram / Zenoh sample per tick instead of one per frame (receivers
        split them again); per-sender order is kept. With a sparse audience (UDP)
        the neighbours (and a ``--gcs`` relay) get the whole batch, the other
        agents only its accusations and graph changes, plus the tick markers in
        lockstep (:data:`FANOUT_ALL_MSGIDS`), still in order: each receiver sees a
        subsequence of the sender's stream, so signing timestamps never go back.
        In realtime a tick without a swarm-wide message therefore costs
        ``degree`` datagrams instead of ``N - 1``.
        """
        if not batch:
            return
        if self.audience is None:
            self._send_joined(batch)
            self.sent_to, self.sent_wide = self.others, True
        else:
            neighbours = self.core.supervisor.neighbours
            self._set_audience(tuple(neighbours), True)
            self._send_joined(batch)
            if neighbours is not self._rest_key:  # the others, once per neighbour tuple
                self._rest_key = neighbours
                self._rest = tuple(i for i in self.others if i not in neighbours)
            rest = self._rest
            # the marker goes with the swarm-wide frames, never alone
            wide = frames_with(batch, SWARM_WIDE_MSGIDS) if rest else []
            self.sent_to = tuple(neighbours)
            self.sent_wide = bool(wide)
            if wide:
                last = batch[-1]
                if frame_msgid(last) == MSGID_TICK:
                    wide.append(last)
                self._set_audience(rest, False)
                self._send_joined(wide)

    def _send_joined(self, frames: list[bytes]) -> None:
        if sum(map(len, frames)) <= MAX_BATCH_BYTES:  # the usual case: one message
            self.transport.send(b"".join(frames))
            return
        start, size = 0, 0
        for index, frame in enumerate(frames):
            if size + len(frame) > MAX_BATCH_BYTES and index > start:
                self.transport.send(b"".join(frames[start:index]))
                start, size = index, 0
            size += len(frame)
        self.transport.send(b"".join(frames[start:]))

    # -- phase 1: broadcast
    def broadcast(self, tick: int) -> None:
        """Encode, record, pass through the outbound chain and send tick ``tick``'s frames."""
        t_ns = self.clock.tick_ns(tick)
        wall = self._now_wall()
        rec = self.recorder
        batch: list[bytes] = []
        sent: list[bytes] = []
        held, self._held_out = self._held_out, []
        self.counters.held_sent += len(held)
        sup = self.core.supervisor
        status = (codec.agent_system_status(sup, self._last_out) if tick % self.plan.rate_hz == 0
                  else codec.dialect.MAV_STATE_ACTIVE)  # only the heartbeat carries it
        du = self.core.saturation_of(tick - 1)
        msgs = outbound_messages(self.id, tick, self.core.believed, self.plan.swarm.axes,
                                 self.plan.rate_hz, self._last_out, len(sup.removed), held,
                                 status, None if du is None else (tick - 1, du))
        if self.gcs is not None:
            msgs += self.gcs.outbound(tick, t_ns, self.core.believed)
        encode = self.link.encode
        outbound = self.outbound
        if outbound.stages:
            for msg in msgs:
                frame = encode(msg, t_ns)
                sent.append(frame)
                batch.extend(outbound.process(frame, t_ns))
        else:  # no outbound stage: the frames go out as encoded (the chain's identity)
            sent = [encode(msg, t_ns) for msg in msgs]
            batch = sent.copy()
        if rec is not None:
            rec.frames(self._tx, sent, t_ns, wall)
        if outbound.stages:  # (an empty chain releases nothing and has no events)
            batch.extend(outbound.poll(t_ns))
            self._attack_truth(outbound, tick, t_ns)
        batch.append(self._marker_frame(tick))
        self._send_batch(batch)
        self.counters.sent += len(batch)

    def _marker_frame(self, tick: int) -> bytes:
        frame = self._encode_marker(tick)
        if self.recorder is not None:
            self.recorder.frame(self._tx, frame, self.clock.tick_ns(tick), self._now_wall())
        self._marked = (tick, frame)
        return frame

    def _encode_marker(self, tick: int) -> bytes:
        """MAVGUARD_TICK(tick) with how late this host is sending it now (0 in lockstep)."""
        t_ns = self.clock.tick_ns(tick)
        late_ms = 0
        if self.clock.realtime:
            late_ms = (self.clock.wall_ns() - self.clock.wall_of(t_ns)) // 1_000_000  # type: ignore[attr-defined]
        return self.link.encode_payload(codec.TICK_ID, codec.TICK_CRC_EXTRA,
                                        codec.tick_payload(tick, late_ms), t_ns)

    def declare_behind(self, tick: int) -> None:
        """Realtime, from the host's declaration thread while it steps ``tick``: a new
        MAVGUARD_TICK(tick) with how late the host is now (``late_ms``), sent alone.

        A host stalled in a long step (the redesign of its banks after a removal) sends
        nothing else meanwhile; without this its neighbours would take its agents' missing
        states for a jammed radio. The frame is recorded by :meth:`record_declared` once
        the step is over (the recorder is the main thread's); the main thread encodes
        nothing while the host steps in realtime, so the link is not shared."""
        frame = self._encode_marker(tick)
        self._declared.append((frame, self._now_wall()))
        self._send_batch([frame])
        self.counters.sent += 1
        self.counters.behind_markers_sent += 1

    def record_declared(self, tick: int) -> None:
        """Record the markers :meth:`declare_behind` sent while the host stepped ``tick``."""
        if not self._declared:  # (the usual tick: its step was short)
            return
        declared, self._declared = self._declared, []
        if self.recorder is not None:
            t_ns = self.clock.tick_ns(tick)
            for frame, wall in declared:
                self.recorder.frame(self._tx, frame, t_ns, wall)

    def send_marker(self, tick: int) -> None:
        """Send MAVGUARD_TICK(tick) alone, outside the chain (re-announcing a tick).

        A tick this agent has marked goes out as the same frame again: not counted in
        ``sent`` and not recorded (its receivers count it in ``markers_repeated``,
        :meth:`pump`), so how often a host re-announces (wall time, counted here in
        ``marker_resends``) changes neither the frame counters nor the capture. Any other
        tick gets a new marker, as :meth:`broadcast` sends it."""
        self.counters.marker_resends += 1
        marked, frame = self._marked
        if marked == tick:
            self._send_batch([frame])
            return
        self._send_batch([self._marker_frame(tick)])
        self.counters.sent += 1

    def _attack_truth(self, chain: Any, tick: int, t_ns: int) -> None:
        events = chain.drain_events()
        if self.recorder is None:
            return
        for ev in events:
            body = attack_json(ev)
            body.update(tick=tick, observer=self.id)
            self.recorder.json(ATTACK_TOPIC, _jsonable(body), t_ns, self._now_wall())

    # -- phase 2: gather
    def pump(self, timeout_s: float, want: int = 1) -> int:
        """Move what the transport has (waiting up to ``timeout_s``, or for ``want``
        messages: see ``Transport.recv``) into the sender FIFOs.

        Each FIFO entry is ``(frame, msgid, marker tick, due tick)`` (msgid -1 for bytes
        that are no v2 header, marker tick -1 for any frame but MAVGUARD_TICK, -2 for a marker whose
        signature is not the swarm key's: recorded and counted, but no barrier), parsed
        once here for :meth:`consume_and_step`. The due tick is the one a transport
        message's frames belong to: the tick of the marker that ends it (an agent's
        message always ends with its marker; at most one tick ahead of this agent, so
        a forged far-future marker cannot hold frames back), or -1 for a message
        without one (a ground station, junk): the next consume takes it. A marker of the
        tick its sender last marked (a re-announcement, :meth:`send_marker`) is counted in
        ``markers_repeated`` and dropped here: it is not recorded, consumed or received.
        """
        items = self.transport.recv(timeout_s, want)
        if not items:
            return 0
        realtime = self.clock.realtime
        count = 0
        own = self.id
        frames_from = self.frames_from
        barrier = self.barrier
        queues = barrier.queues
        filled = barrier.filled
        markers = barrier.markers
        ahead = max(self.ticks_done, self.now_tick) + 1
        # with signing, only a marker signed with the swarm key moves the barrier (its
        # timestamp is left to the link's check at consume, in stream order)
        key = self.plan.signing.key if self.plan.signing.enabled else None
        arrived = self._arrived
        if len(arrived) > MAX_ARRIVALS:  # never consumed (a flood): bounded, not kept
            arrived.clear()
        taken: list[tuple[deque[tuple[bytes, int, int, int]], bytes, int, int]] = []
        for item in items:
            last_marker = -1
            for frame, sysid, msgid in split_tagged(item):
                count += 1
                last_marker = -1
                if sysid == own:
                    self.counters.own_sysid += 1
                    continue
                marker = -1
                if msgid == MSGID_TICK:
                    marker = payload_u32(frame) if key is None or signed_by(frame, key) else -2
                    # (realtime sends no re-announcements: a second marker of a tick
                    # re-declares its host's lateness, AgentLoop.declare_behind)
                    if marker >= 0 and marker == markers.get(sysid) and not realtime:
                        # the tick it marked, again (send_marker): nothing new, counted apart
                        self.counters.markers_repeated += 1
                        last_marker = marker
                        continue
                frames_from[sysid] = frames_from.get(sysid, 0) + 1
                queue = queues.get(sysid)
                if queue is None:  # not a swarm member (junk, a stranger): consumed with everyone
                    queue = queues.setdefault(0, deque())
                    filled.add(0)
                else:
                    filled.add(sysid)
                if marker >= 0:
                    taken.append((queue, frame, msgid, marker))
                    last_marker = marker
                    newest = markers.get(sysid, -1)
                    if marker > newest:
                        markers[sysid] = marker
                    if realtime and marker >= newest:  # (a re-declaration: the same tick)
                        barrier.declared_ms[sysid] = codec.tick_late_ms(frame)
                    barrier.silent.discard(sysid)
                    continue
                taken.append((queue, frame, msgid, marker))
                if realtime and msgid == MSGID_STATE and len(frame) >= 14:
                    # counted once the frame passed every check (consume_and_step): hostile
                    # traffic that the link rejects must not move the statistics
                    stamp = codec.tick_from_ms(payload_u32(frame), self.plan.rate_hz)
                    start = self.clock.wall_of(stamp * self.plan.period_ns)  # type: ignore[attr-defined]
                    arrived[frame] = self._now_wall() - start
            due = last_marker if last_marker < ahead else ahead
            for queue, frame, msgid, mt in taken:
                if len(queue) < MAX_QUEUED:
                    queue.append((frame, msgid, mt, due))
                else:  # a flood between two consumes: bounded, counted, not kept
                    self.queue_dropped += 1
            taken.clear()
        return count

    def drop_received(self, tick: int) -> int:
        """A ``silence`` fault: what was sent to this agent for ``tick`` (or earlier) is lost
        (counted in :attr:`radio_lost`); frames of a later tick, which a sender one tick
        ahead may already have sent, are not: the loss goes by tick, whatever the timing."""
        self.pump(0.0)
        lost = self.barrier.drop_through(tick)
        self.radio_lost += lost
        return lost

    def waiting_for(self, tick: int) -> list[int]:
        """Agents that have not shown they passed ``tick``: every live agent in lockstep (a
        deterministic barrier), the current neighbours in realtime (:class:`Barrier`). A
        planned gap the barrier reaches is recorded missing, once."""
        barrier = self.barrier
        if self.clock.realtime:
            return barrier.waiting_among(tick, self.core.supervisor.neighbours)
        pool = barrier.waiting_for(tick)
        if barrier.gap_starts:
            for agent, start in barrier.gap_starts:
                self.missing.append({"agent": agent, "tick": start,
                                     "t_s": self.clock.tick_ns(start) / 1e9, "planned": True})
            barrier.gap_starts.clear()
        return pool

    def late_pending(self, tick: int, alive: int) -> bool:
        """Realtime: a neighbour this agent still waits for on ``tick`` declared its host late
        (:meth:`bridge.barrier.Barrier.late_pending`)."""
        return self.barrier.late_pending(tick, self.core.supervisor.neighbours, alive)

    def host_mark(self, tick: int, senders: Iterable[int]) -> None:
        """A host's barrier marker: ``senders`` passed ``tick`` and sent this agent nothing
        for it (:mod:`bridge.barrier`). Ignored for ticks already consumed."""
        if tick >= self.ticks_done:
            self.barrier.host_mark(tick, senders)

    def give_up_on(self, agents: Iterable[int], tick: int) -> None:
        """Lockstep timeout: record ``agents`` as missing and leave them out of the barrier."""
        agents = list(agents)
        self.barrier.give_up(agents)
        t_ns = self.clock.tick_ns(tick)
        for i in agents:
            self.counters.barrier_timeouts += 1
            self.missing.append({"agent": i, "tick": tick, "t_s": t_ns / 1e9})
            if self.recorder is not None:
                self.recorder.json(f"/uav/{self.id}/decision",
                                   {"observer": self.id, "tick": tick, "t_s": t_ns / 1e9,
                                    "event": "missing", "suspect": i}, t_ns)

    # -- phase 3+4: consume and step
    def _deliver(self, frame: bytes, tick: int, t_ns: int, neighbours: frozenset[int],
                 marker: int | None = None) -> None:
        """Record a delivered frame and check/decode it if this agent uses its content.

        Barrier markers and the state/report/alert frames of swarm members that
        are not neighbours carry nothing the step uses: they are recorded and
        counted (``unchecked``) but not decoded. Accusations and graph changes
        are used from every sender (removal needs them swarm-wide).
        """
        self._delivered.append(frame)  # recorded in one batch at the end of the consume
        if marker is not None:  # its tick (-2: a signature that is not the swarm key's)
            self.counters.unchecked += 1
            if marker >= 0 and self.lagged is not None:  # how late its host is
                self.assembler.take_marker(frame_sysid(frame), frame)
            return
        if self.gcs is not None and frame_sysid(frame) not in self._members:
            self._to_gcs(frame, t_ns)
        if not uses_frame(frame, self._members, neighbours):
            self.counters.unchecked += 1
            return
        received = self.link.receive_views(frame, t_ns, unit=True)
        self.assembler.add(received, tick)
        if received and self._arrived:
            lat = self._arrived.pop(frame, None)
            if lat is not None:
                self.latency.add(lat)

    def _link_counts(self) -> tuple[int, int]:
        counts = self.link.counters
        return counts.received, counts.rejected

    def _to_gcs(self, frame: bytes, t_ns: int) -> None:
        """A non-member's frame (a ground station, via ``--gcs``) to the GCS services
        (the link checks and counts it as well); junk without a v2 header is not."""
        if frame_msgid(frame) >= 0 and len(frame) >= MIN_FRAME and self.gcs is not None:
            self.gcs.receive_frame(frame, t_ns)

    def _apply_gcs_writes(self, tick: int, t_ns: int) -> None:
        """Apply the parameter writes accepted in this consume and record each one."""
        from bridge.params import apply_write  # with --gcs only (the whole dialect)

        assert self.gcs is not None
        for write in self.gcs.drain_writes():
            apply_write(self.core.supervisor, write)
            self._event(tick, t_ns, "param", name=write.name, old=write.old, new=write.new,
                        sysid=write.sysid, compid=write.compid, signed=write.signed)

    def _heard_set(self) -> frozenset[int]:
        """``frozenset(supervisor.heard)``, rebuilt only when that tuple changes."""
        heard = self.core.supervisor.heard
        if heard is not self._heard_key:
            self._heard_key = heard
            self._heard = frozenset(heard)
        return self._heard

    def consume_and_step(self, tick: int) -> Any:
        """Consume tick ``tick``'s frames, step the core; returns its TickOutputs."""
        return drive(self.consume_and_steps(tick))

    def consume_and_steps(self, tick: int) -> Steps[Any]:
        """:meth:`consume_and_step`, yielding its bank's step
        (:meth:`agents.core.AgentCore.steps`: a host steps its agents' banks together)."""
        t_ns = self.clock.tick_ns(tick)
        wall = self._now_wall()
        inbound = self.inbound
        core = self.core
        neighbours = self._heard_set()
        delivered = self._delivered
        queues = self.barrier.queues
        filled = self.barrier.filled
        if inbound.stages:
            deliver = self._deliver
            for sysid in sorted(filled):
                queue = queues[sysid]
                while queue and queue[0][3] <= tick:
                    frame, _, mt, _ = queue.popleft()
                    if mt != -1:  # a marker (-2: one whose signature is wrong)
                        deliver(frame, tick, t_ns, neighbours, marker=mt)
                        continue
                    for part in inbound.process(frame, t_ns):
                        deliver(part, tick, t_ns, neighbours)
            for part in inbound.poll(t_ns):
                deliver(part, tick, t_ns, neighbours)
        else:  # no inbound stage: _deliver inlined, with the msgid parsed by pump
            arrived = self._arrived
            receive = self._receive
            accept = self.link.accept_whole
            direct = self.assembler.frame_takers()
            assembler = self.assembler
            lagged = self.lagged is not None
            feed = self.assembler.feed
            wide = SWARM_WIDE_MSGIDS
            gcs_only = GCS_ONLY_MSGIDS
            unchecked = 0
            for sysid in sorted(filled):
                queue = queues[sysid]
                # uses_frame: every frame of a non-member (sysid 0 holds them all); of a
                # member, a neighbour's (but its ground-station ones) and the swarm-wide ones
                stranger = sysid == 0
                all_used = stranger or sysid in neighbours
                while queue and queue[0][3] <= tick:
                    frame, msgid, mt, _ = queue.popleft()
                    delivered.append(frame)
                    if mt != -1:  # a marker (-2: one whose signature is wrong)
                        unchecked += 1
                        if mt >= 0 and lagged:  # how late its host is
                            assembler.take_marker(sysid, frame)
                        continue
                    if sysid == 0 and self.gcs is not None:
                        self._to_gcs(frame, t_ns)
                    if (all_used and (stranger or msgid not in gcs_only)) or msgid in wide:
                        take = direct.get(msgid)
                        # a state or report alone in its chunk: checked by the link and
                        # read from the payload; anything else through the link's receive
                        accepted = None
                        if take is not None:
                            accepted = accept(frame, msgid, t_ns)
                            if accepted:
                                take(frame[5], frame, tick)
                        if accepted is None:
                            for rm in receive(frame, t_ns):
                                feed(rm.sysid, rm.msg, tick)
                                accepted = True
                        if arrived and msgid == MSGID_STATE:
                            lat = arrived.pop(frame, None)
                            if lat is not None and accepted:
                                self.latency.add(lat)
                    else:
                        unchecked += 1
            self.counters.unchecked += unchecked
        if self.recorder is not None and delivered:
            self.recorder.frames(self._rx, delivered, t_ns, wall)
        delivered.clear()
        for sysid in [i for i in filled if not queues[i]]:
            filled.discard(sysid)
        self.barrier.release(tick)
        if inbound.stages:
            self._attack_truth(inbound, tick, t_ns)
        if self.gcs is not None:
            self._apply_gcs_writes(tick, t_ns)

        got = self.assembler.collect(tick, core.supervisor.neighbours)
        if got.missing:
            self.counters.missing_inputs += len(got.missing)
            if self.clock.realtime:
                self.counters.deadline_misses += len(got.missing)
        disturbance = self.disturbance(t_ns) if self.disturbance is not None else None
        if self._emulator_truth.specs:
            self._emulator_truth.update(t_ns)
            self._attack_truth(self._emulator_truth, tick, t_ns)
        monitor = None
        if self.lagged is not None:
            monitor, resolved = self.lagged.inputs(tick, got, self.assembler,
                                                   core.supervisor.monitored)
            self._held_out.extend(resolved)
        inputs = TickInputs(tick=tick, neighbour_states=got.neighbour_states, fresh=got.fresh,
                            neighbour_reports=got.neighbour_reports,
                            accusations=got.accusations, disturbance=disturbance,
                            monitor=monitor,
                            saturation=(self.assembler.saturation(tick - 1)
                                        if self.lagged is None else {}))
        believed = self.core.believed
        out = yield from core.steps(inputs)
        if self.lagged is not None:
            sup = core.supervisor
            self.lagged.controlled(tick, believed, got, sup.neighbours, sup.is_removed)
        self._record_step(tick, t_ns, wall, believed, out)
        self.truth.append(out.truth)
        self.ticks_done = tick + 1
        return out

    def _record_step(self, tick: int, t_ns: int, wall: int, believed: Any, out: Any) -> None:
        sup = out.supervisor_output
        self._last_out = sup if self.plan.monitor.enabled else None
        rec = self.recorder
        if rec is not None:
            # state: what the step used at tick k; truth: the emulator after it (tick k+1),
            # logged at the tick that computed it
            rec.state(self._state_topic, self.id, tick, t_ns, believed, t_ns, wall)
            rec.state(self._truth_topic, self.id, tick + 1, t_ns + self.plan.period_ns,
                      out.truth, t_ns, wall)
        if sup is None:
            return
        # a lagged monitor (realtime) reports on an older tick: its records carry that
        # tick and time, logged now
        t_log = t_ns
        tick, t_ns = sup.tick, self.clock.tick_ns(sup.tick)
        if rec is not None:  # residuals not tested this tick (NaN) are skipped by the recorder
            rec.residuals(self._residual_topic, self.id, tick, t_ns, sup.residuals, t_log, wall)
        if sup.ready and self.ready_tick is None:
            self.ready_tick = tick
            self._event(tick, t_ns, "ready", t_log)
        if sup.decision is not None:
            d = sup.decision
            self.decisions.append(decision_row(self.id, d, self.plan.rate_hz))
            self._event(tick, t_ns, "decision", t_log, suspect=int(d.suspect), **{"class": d.cls})
        if sup.alarm is not None:
            a = sup.alarm
            self.alarms.append(alarm_row(self.id, a, self.plan.rate_hz))
            self._event(tick, t_ns, "alarm", t_log, kind=a.kind)
        if sup.accusation is not None:
            ac = sup.accusation
            self.accusations.append(accusation_row(ac, self.plan.rate_hz))
            self._event(tick, t_ns, "accusation", t_log, suspect=int(ac.suspect),
                        accuser=int(ac.accuser))
        if sup.graph_change is not None:
            g = sup.graph_change
            self.removals.append(removal_row(self.id, g, self.plan.rate_hz))
            if rec is not None:
                rec.json(GRAPH_TOPIC, graph_json(self.id, tick, t_ns, g.removed_node, g.edges),
                         t_log, wall)

    def _event(self, tick: int, t_ns: int, event: str, log_ns: int | None = None,
               **fields: Any) -> None:
        if self.recorder is not None:
            self.recorder.json(f"/uav/{self.id}/decision",
                               event_json(self.id, tick, t_ns, event, **fields),
                               t_ns if log_ns is None else log_ns)

    # -- results
    def summary(self, wall_time_s: float | None = None) -> dict[str, Any]:
        """Per-agent results (JSON-able) for the launcher's report
        (:func:`bridge.summary.agent_summary`)."""
        return agent_summary(self, wall_time_s)


def _jsonable(obj: Any) -> Any:
    try:
        json.dumps(obj)
        return obj
    except TypeError:
        if isinstance(obj, Mapping):
            return {str(k): _jsonable(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [_jsonable(v) for v in obj]
        return repr(obj)


# --------------------------------------------------------------------------- drivers


class StopFlag(Protocol):
    def is_set(self) -> bool: ...
