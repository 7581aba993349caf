"""One agent's replay: a fresh Link, InputAssembler and Supervisor on its recorded inputs.

:class:`AgentReplayer` mirrors the live agent loop's consume-and-step for one agent
(the frames it checked, the believed state of each tick) and keeps what the report
needs; :func:`design_all` computes the monitor designs of a job's agents together
before they are built. A recorded state or truth body is parsed by :func:`state_of`
(:func:`states_with_ticks` for many at once). A monitor report that several agents of
a job receive is decoded once (the assembler's process-wide memo, as in a host).
:class:`ReplayScenario` is what replay needs of a scenario, :class:`ReplayResult`
what it gives back. The capture is read by :mod:`bridge.replay_job`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from agents.bank_batch import Steps
from agents.config import MonitorConfig, SigningConfig, SwarmConfig, VehicleConfig
from bridge.codec import HEADER_LEN as _HEADER_LEN
from bridge.codec import STX
from bridge.framing import VIEW_DECODERS, frame_msgid
from bridge.protocol import accusation_row, alarm_row, decision_row, removal_row
from bridge.recorder import state_from_json
from bridge.signing import signed_by

__all__ = [
    "AgentReplayer",
    "ReplayResult",
    "ReplayScenario",
    "design_all",
    "state_of",
    "states_of",
    "states_with_ticks",
]


class ReplayScenario(Protocol):
    """What replay needs of a scenario (``tools.scenario.Scenario`` satisfies it)."""

    @property
    def name(self) -> str: ...

    @property
    def duration_s(self) -> float: ...

    @property
    def rate_hz(self) -> int: ...

    @property
    def seed(self) -> int: ...

    @property
    def swarm(self) -> SwarmConfig: ...

    @property
    def vehicle(self) -> VehicleConfig: ...

    @property
    def monitor(self) -> MonitorConfig: ...

    @property
    def signing(self) -> SigningConfig: ...

    @property
    def attacks(self) -> Sequence[Any]: ...


@dataclass(frozen=True)
class ReplayResult:
    """What replay collected; ``tools.run_report.build_report`` turns it into report.json.

    ``summaries[i]`` has the keys of the live ``AgentLoop.summary()`` that the
    report uses: ``decisions``, ``alarms``, ``accusations``, ``removals``
    (dicts with ``tick`` and ``t_s``), ``ready_tick``, ``frames`` (the replay
    Link's counters; ``sent`` = frames recorded on ``/uav/{id}/tx``), ``ticks``,
    ``truth`` (list of (n,) ground-truth states: initial state, then one per
    tick, from ``/uav/{id}/truth``) and ``final_truth``.
    """

    scenario: str
    rate_hz: int
    summaries: Mapping[int, Mapping[str, Any]]
    ticks: int
    complete: bool
    error: str
    messages: int
    frames_republished: int = 0

    @property
    def decisions(self) -> list[Mapping[str, Any]]:
        """All decisions, sorted by (tick, observer, suspect)."""
        out = [d for s in self.summaries.values() for d in s["decisions"]]
        return sorted(out, key=lambda d: (d["tick"], d["observer"], d["suspect"]))

    @property
    def alarms(self) -> list[Mapping[str, Any]]:
        """All alarms, sorted by (tick, observer)."""
        out = [a for s in self.summaries.values() for a in s["alarms"]]
        return sorted(out, key=lambda a: (a["tick"], a["observer"]))



class AgentReplayer:
    """One agent's monitor re-run: fresh Link + InputAssembler + Supervisor.

    Mirrors ``bridge.runtime.AgentLoop.consume_and_step``: every frame recorded
    on ``/uav/{id}/rx`` at tick k that the live agent checked (not a barrier
    marker, and :func:`bridge.protocol.uses_frame`) goes through
    ``Link.receive_views(frame, t_ns)`` and ``InputAssembler.feed(..., k)`` as
    :func:`bridge.replay_job.replay_job` reads it (the supervisor has stepped tick k-1, so its
    neighbours are those of the live consume of tick k); the rest is counted
    ``unchecked`` (the rx channel's count minus ``checked``). Once the log time
    moves past k: ``collect(k,
    supervisor.neighbours)`` and ``Supervisor.step`` with the recorded believed
    state of tick k.
    """

    def __init__(
        self,
        agent_id: int,
        scenario: ReplayScenario,
        monitor_lag: int = 0,
    ) -> None:
        from agents.core import Command
        from agents.supervisor import Supervisor
        from bridge.link import Link
        from bridge.protocol import monitor_inputs

        self.agent_id = agent_id
        self.rate_hz = scenario.rate_hz
        self.link = Link(agent_id, signing=scenario.signing)
        self.supervisor = Supervisor(
            agent_id,
            scenario.swarm,
            scenario.vehicle,
            scenario.monitor,
            scenario.rate_hz,
            monitor_lag,
        )
        self.assembler, self.lagged = monitor_inputs(
            agent_id, scenario.swarm, scenario.vehicle, scenario.rate_hz, monitor_lag
        )
        self.command = Command(agent_id, scenario.swarm, scenario.vehicle)
        """The control law, for the own saturation ``du`` (as ``AgentCore``)."""
        # each recorded frame or junk run a unit of its own, as the agent took it
        receive = self.link.receive_with(VIEW_DECODERS, unit=True)
        self.receive: Callable[[bytes, int], list[Any]] = receive
        self.feed = self.assembler.feed
        self._takers = self.assembler.frame_takers()
        self._accept = self.link.accept_whole
        self.neighbours = frozenset(self.supervisor.neighbours)
        self._heard: tuple[int, ...] | None = None
        self.state: list[float] | None = None
        self.state_tick = -1
        self.sent = 0
        self.unchecked = 0
        self.checked = 0
        """rx frames that went through ``Link.receive`` (the others are ``unchecked``)"""
        self.members = frozenset(i for i in scenario.swarm.ids if i != agent_id)
        self.member_ids = np.array(sorted(self.members), dtype=np.int64)
        self.ready_tick: int | None = None
        self.decisions: list[dict[str, Any]] = []
        self.alarms: list[dict[str, Any]] = []
        self.accusations: list[dict[str, Any]] = []
        self.removals: list[dict[str, Any]] = []
        self.truth_bodies: list[bytes] = []
        """The ``/uav/{id}/truth`` bodies, parsed together by :meth:`summary`."""
        self.ticks = 0
        self._scenario = scenario
        self.gcs: Any | None = None
        """Ground-station services, made at the first non-member frame on rx: the same
        frames at the same ticks give the same parameter writes as live."""

    def to_gcs(self, frame: bytes, t_ns: int) -> None:
        """A recorded frame of a non-member (a ground station) to the GCS services, as
        ``AgentLoop._to_gcs``."""
        if len(frame) < _HEADER_LEN + 2 or frame[0] != STX:
            return
        if self.gcs is None:
            from types import SimpleNamespace

            from bridge.gcs import GcsServices

            sc = self._scenario
            plan = SimpleNamespace(agent_id=self.agent_id, swarm=sc.swarm, vehicle=sc.vehicle,
                                   monitor=sc.monitor, signing=sc.signing, rate_hz=sc.rate_hz)
            self.gcs = GcsServices.for_agent(plan, "replay")
        self.gcs.receive_frame(frame, t_ns)

    def take(self, frame: bytes, t_ns: int, tick: int) -> None:
        """An rx frame this agent checks, as ``AgentLoop.consume_and_step`` takes it: a
        state or monitor report read from its payload once the link's checks accept it
        (``Link.accept_whole``, ``InputAssembler.frame_takers``: a report decoded once per
        process for every agent that receives it), anything else through the link's
        receive (as views) into the assembler."""
        self.checked += 1
        msgid = frame_msgid(frame)
        take = self._takers.get(msgid)
        if take is not None:
            accepted = self._accept(frame, msgid, t_ns)
            if accepted:
                take(frame[5], frame, tick)
            if accepted is not None:
                return
        feed = self.feed
        for rm in self.receive(frame, t_ns):
            feed(rm.sysid, rm.msg, tick)

    def marker(self, frame: bytes) -> None:
        """A recorded barrier marker, as ``AgentLoop`` takes it: with a lagged monitor,
        one with the swarm key's signature (or any, unsigned) goes to the assembler
        (``InputAssembler.take_marker``: how late its sender's host is)."""
        if self.lagged is None or len(frame) <= _HEADER_LEN:
            return
        signing = self._scenario.signing
        if signing.enabled and not signed_by(frame, signing.key):
            return
        self.assembler.take_marker(frame[5], frame)

    def steps(self) -> Steps[None]:
        """Step the supervisor on the tick whose believed state was recorded, yielding its
        bank's step (a job steps its agents' banks of a tick together,
        :func:`agents.bank_batch.drive_all`, as a host does)."""
        if self.state is None:
            return  # cut inside this tick, or an agent that stopped: nothing to step
        tick, own = self.state_tick, np.asarray(self.state, dtype=float)
        self.state = None
        sup = self.supervisor
        if self.gcs is not None:  # AgentLoop._apply_gcs_writes
            from bridge.params import apply_write

            for write in self.gcs.drain_writes():
                apply_write(sup, write)
        got = self.assembler.collect(tick, sup.neighbours)
        self.ticks = tick + 1
        out: Any
        command = self.command
        if self.lagged is None:
            saturation = command.with_own(tick - 1, self.assembler.saturation(tick - 1))
            out = yield from sup.steps(
                tick, own, got.neighbour_states, got.fresh, got.neighbour_reports, got.accusations,
                saturation=saturation or None,
            )
        else:  # as AgentLoop.consume_and_step with a monitor lag (realtime captures)
            from agents.core import monitor_steps

            mon, _ = self.lagged.inputs(tick, got, self.assembler, sup.monitored)
            out = None
            if mon is not None:
                out = yield from monitor_steps(
                    sup, mon, command.with_own(mon.tick - 1, mon.saturation))
            self.lagged.controlled(tick, own, got, sup.neighbours, sup.is_removed)
        if command.max_accel is not None:  # the own du, as the live control computed it
            command(tick, own, got.neighbour_states, sup)
        heard = sup.heard  # the next tick's checks use these, as live (AgentLoop._heard_set)
        if heard is not self._heard:
            self._heard = heard
            self.neighbours = frozenset(heard)
        if out is None:
            return
        tick = out.tick  # a lagged step is about an older tick
        rate = self.rate_hz
        if out.ready and self.ready_tick is None:
            self.ready_tick = tick
        if out.decision is not None:
            self.decisions.append(decision_row(self.agent_id, out.decision, rate))
        if out.alarm is not None:
            self.alarms.append(alarm_row(self.agent_id, out.alarm, rate))
        if out.accusation is not None:
            self.accusations.append(accusation_row(out.accusation, rate))
        if out.graph_change is not None:
            self.removals.append(removal_row(self.agent_id, out.graph_change, rate))

    def summary(self) -> dict[str, Any]:
        truth = states_of(self.truth_bodies)
        c = self.link.counters
        link = c.as_dict()
        frames = {
            "sent": self.sent,
            **link,
            "received": link["received"] + self.unchecked,
            "checked": link["received"],
            "unchecked": self.unchecked,
            "rejected": c.rejected,
            "bad_content": self.assembler.bad_content,
        }
        return {
            "agent": self.agent_id,
            "ticks": self.ticks,
            "rate_hz": self.rate_hz,
            "frames": frames,
            "decisions": self.decisions,
            "alarms": self.alarms,
            "accusations": self.accusations,
            "removals": self.removals,
            "removed": sorted(int(i) for i in self.supervisor.removed),
            "ready_tick": self.ready_tick,
            "truth": truth,
            "final_truth": truth[-1] if truth else None,
        }



def design_all(scenario: ReplayScenario, ids: Sequence[int]) -> None:
    """The monitor designs of agents ``ids`` on the scenario's graph, computed together
    (:func:`agents.monitor.design_banks`: the Riccati sequences batched, the same designs
    to the last bit) into the per-process memo the agents' Supervisors then read."""
    if not scenario.monitor.enabled:
        return
    from agents.formation import swarm_graph
    from agents.monitor import design_banks

    swarm = scenario.swarm
    try:
        design_banks(ids, swarm_graph(swarm), swarm, scenario.vehicle, scenario.monitor,
                     scenario.rate_hz)
    except Exception:  # noqa: BLE001 - a prefetch: what failed, the Supervisors redo and raise
        return



_NUMBER = rb"(-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?)"
_STATE_BODY = re.compile(
    rb'\{"agent":-?[0-9]+,"tick":(-?[0-9]+),"t_s":' + _NUMBER.replace(b"(", b"(?:", 1)
    + rb',"x":' + _NUMBER + rb',"vx":' + _NUMBER + rb',"y":' + _NUMBER + rb',"vy":' + _NUMBER
    + rb'(?:,"z":' + _NUMBER + rb',"vz":' + _NUMBER + rb")?\}\Z"
)  # fmt: skip
"""A state/truth body exactly as the recorder writes it (``Recorder.state``)."""


def state_of(data: bytes) -> tuple[int, list[float]]:
    """``(tick, [x, vx, y, vy(, z, vz)])`` of a state/truth message body.

    The recorder's own layout is matched by a regular expression (twice as fast as
    ``json.loads``; ``float`` of a JSON number is what ``json`` gives); anything else
    (another writer's layout, extra fields) goes through ``json.loads``.
    """
    m = _STATE_BODY.match(data)
    if m is not None:
        g = m.groups()
        z = g[5]
        values = [float(g[1]), float(g[2]), float(g[3]), float(g[4])]
        if z is not None:
            values += (float(z), float(g[6]))
        return int(g[0]), values
    body = json.loads(data)
    return int(body["tick"]), state_from_json(body)


_STATE_LINES = re.compile(rb"(?m)^" + _STATE_BODY.pattern.removesuffix(rb"\Z") + rb"$")
""":data:`_STATE_BODY` on every line of bodies joined by newlines."""


def states_of(bodies: Sequence[bytes]) -> list[list[float]]:
    """``[state_of(b)[1] for b in bodies]`` (through :func:`states_with_ticks`)."""
    return [values for _, values in states_with_ticks(bodies)]



def states_with_ticks(bodies: Sequence[bytes]) -> list[tuple[int, list[float]]]:
    """``[state_of(b) for b in bodies]``: bodies all in the recorder's layout are matched in
    one pass over them joined (half the time of one match each); else one by one."""
    joined = b"\n".join(bodies)
    if bodies and joined.count(b"\n") == len(bodies) - 1:
        found = _STATE_LINES.findall(joined)
        if len(found) == len(bodies):  # every line, hence every body, matched whole
            return [
                (int(g[0]), [float(g[1]), float(g[2]), float(g[3]), float(g[4])]
                 + ([float(g[5]), float(g[6])] if g[5] else []))
                for g in found
            ]
    return [state_of(b) for b in bodies]


