"""Re-run fresh monitors on a capture: same inputs as the live agents, same decisions.

For every agent id of the scenario a fresh :class:`agents.supervisor.Supervisor`
and a fresh :class:`bridge.link.Link` (with the scenario's signing key) are
built. The capture is read sequentially in file (= log-time) order; per agent
and tick the recorded ``/uav/{id}/rx`` frames go through ``Link.receive`` and
the same :class:`bridge.runtime.InputAssembler` as live, and the agent's own
believed state comes from ``/uav/{id}/state`` (recorded at the tick's log
time, the value the live supervisor used). A tick is stepped once the log
time moves past it. A truncated capture replays up to its cut (the last,
possibly partial tick is dropped when its state message is missing).

Nothing here opens a socket or reads a clock: ``on_frame`` (republishing) and
``progress`` are callbacks supplied by the caller (``tools/cmd_replay.py``).
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from agents.config import MonitorConfig, SigningConfig, SwarmConfig, VehicleConfig
from bridge.recorder import (
    CaptureContents,
    CaptureError,
    read_capture,
    state_from_json,
    topic_agent,
    topic_family,
)
from bridge.runtime import (
    MSGID_TICK,
    accusation_row,
    alarm_row,
    decision_row,
    frame_msgid,
    removal_row,
    uses_frame,
)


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
    """What replay collected; ``tools.launcher.build_report`` turns it into report.json.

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


def read_scenario_toml(capture: str | Path) -> tuple[str, str]:
    """``(name, toml_text)`` of the scenario stored in a capture's metadata.

    Raises
    ------
    CaptureError
        When the capture has no ``scenario`` metadata record with a ``toml`` key.
    """
    info = CaptureContents(Path(capture))
    reader = read_capture(capture, info)
    for _ in reader:  # metadata records come first: one message is enough
        break
    reader.close()
    scenario = info.metadata.get("scenario", {})
    if not scenario.get("toml", "").strip():
        raise CaptureError(f"{capture} has no scenario metadata (not a mavguard capture?)")
    return scenario.get("name", "?"), scenario["toml"]


class _AgentReplayer:
    """One agent's monitor re-run: fresh Link + InputAssembler + Supervisor.

    Mirrors ``bridge.runtime.AgentLoop.consume_and_step``: every frame recorded
    on ``/uav/{id}/rx`` at tick k goes through ``Link.receive(frame, t_ns)`` and
    ``InputAssembler.add(..., k)``; then ``collect(k, supervisor.neighbours)``
    and ``Supervisor.step`` with the recorded believed state of tick k.
    """

    def __init__(
        self, agent_id: int, scenario: ReplayScenario, initial: NDArray[np.float64]
    ) -> None:
        from agents.supervisor import Supervisor
        from bridge.link import Link
        from bridge.runtime import InputAssembler

        self.agent_id = agent_id
        self.rate_hz = scenario.rate_hz
        self.link = Link(agent_id, signing=scenario.signing)
        self.supervisor = Supervisor(
            agent_id, scenario.swarm, scenario.vehicle, scenario.monitor, scenario.rate_hz
        )
        self.assembler = InputAssembler(
            agent_id, rate_hz=scenario.rate_hz, axes=scenario.swarm.axes
        )
        self.frames: list[tuple[bytes, int]] = []
        self.state: list[float] | None = None
        self.state_tick = -1
        self.sent = 0
        self.unchecked = 0
        self.members = frozenset(i for i in scenario.swarm.ids if i != agent_id)
        self.ready_tick: int | None = None
        self.decisions: list[dict[str, Any]] = []
        self.alarms: list[dict[str, Any]] = []
        self.accusations: list[dict[str, Any]] = []
        self.removals: list[dict[str, Any]] = []
        self.truth: list[list[float]] = [[float(v) for v in initial]]
        self.ticks = 0

    def step(self, t_ns: int, tick_of_frames: int) -> None:
        """Consume what was recorded at log time ``t_ns`` and step the supervisor."""
        frames, self.frames = self.frames, []
        if frames:
            neighbours = frozenset(self.supervisor.neighbours)
            members = self.members
            receive = self.link.receive
            add = self.assembler.add
            for data, frame_ns in frames:
                # barrier markers are recorded but never checked (AgentLoop._deliver)
                if frame_msgid(data) == MSGID_TICK or not uses_frame(data, members, neighbours):
                    self.unchecked += 1
                    continue
                add(receive(data, frame_ns), tick_of_frames)
        if self.state is None:
            return  # cut inside this tick, or an agent that stopped: nothing to step
        tick, own = self.state_tick, np.asarray(self.state, dtype=float)
        self.state = None
        sup = self.supervisor
        got = self.assembler.collect(tick, sup.neighbours)
        out = sup.step(
            tick, own, got.neighbour_states, got.fresh, got.neighbour_reports, got.accusations
        )
        self.ticks = tick + 1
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
        c = self.link.counters
        link = c.as_dict()
        frames = {
            "sent": self.sent,
            **link,
            "received": link["received"] + self.unchecked,
            "checked": link["received"],
            "unchecked": self.unchecked,
            "rejected": c.rejected,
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
            "truth": self.truth,
            "final_truth": self.truth[-1],
        }


def replay_capture(
    capture: str | Path,
    scenario: ReplayScenario,
    *,
    on_frame: Callable[[str, bytes, int], None] | None = None,
    progress: Callable[[int], None] | None = None,
    jobs: int = 1,
) -> ReplayResult:
    """Replay ``capture`` through fresh monitors built from ``scenario``.

    Parameters
    ----------
    on_frame : called ``(topic, data, log_time_ns)`` for every raw frame (tx and rx)
        in log-time order, before it is consumed (republishing, pacing).
    progress : called with the log time (ns) whenever it advances.
    jobs : agents are independent in replay; with ``jobs > 1`` (and no ``on_frame``)
        they are split over that many forked worker processes, each reading the
        capture and replaying its share. Same result as ``jobs = 1``.

    Raises
    ------
    CaptureError
        When the file is not a readable capture. A truncated capture is not an
        error: ``ReplayResult.complete`` is False and ``error`` says why.
    """
    ids = tuple(scenario.swarm.ids)
    jobs = max(1, min(jobs, len(ids)))
    if jobs > 1 and on_frame is None and "fork" in multiprocessing.get_all_start_methods():
        groups = [ids[k::jobs] for k in range(jobs)]
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(jobs - 1) as pool:
            pending = pool.starmap_async(
                _replay_group, [(Path(capture), scenario, g, None, None) for g in groups[1:]]
            )
            parts = [_replay_group(Path(capture), scenario, groups[0], None, progress)]
            parts += pending.get()
    else:
        parts = [_replay_group(Path(capture), scenario, ids, on_frame, progress)]
    summaries = {i: part.summaries[i] for part in parts for i in part.summaries}
    first = parts[0]
    return ReplayResult(
        scenario=scenario.name,
        rate_hz=scenario.rate_hz,
        summaries={i: summaries[i] for i in ids},
        ticks=max(p.ticks for p in parts),
        complete=first.complete,
        error=first.error,
        messages=first.messages,
    )


def _replay_group(
    capture: Path,
    scenario: ReplayScenario,
    ids: Sequence[int],
    on_frame: Callable[[str, bytes, int], None] | None,
    progress: Callable[[int], None] | None,
) -> ReplayResult:
    """Replay the agents ``ids`` of ``capture`` (one process)."""
    from agents.model import initial_states

    initial = initial_states(scenario.swarm, scenario.seed)
    agents = {i: _AgentReplayer(i, scenario, initial[i - 1]) for i in ids}
    period_ns = int(round(1e9 / scenario.rate_hz))
    info = CaptureContents(Path(capture))
    current_ns = -1
    routes: dict[int, tuple[str, _AgentReplayer | None]] = {}

    def flush_tick(t_ns: int) -> None:
        tick = int(round(t_ns / period_ns))
        for agent in agents.values():
            if agent.frames or agent.state is not None:
                agent.step(t_ns, tick)

    for msg in read_capture(capture, info):
        log_ns = msg.log_time_ns
        if log_ns > current_ns:
            if current_ns >= 0:
                flush_tick(current_ns)
            current_ns = log_ns
            if progress is not None:
                progress(log_ns)
        route = routes.get(msg.channel.id)
        if route is None:
            try:
                family = topic_family(msg.topic)
            except CaptureError:
                family = "other"  # a topic of a newer mavguard: not needed here
            route = routes[msg.channel.id] = (family, agents.get(topic_agent(msg.topic) or 0))
        family, agent = route
        if family == "rx" or family == "tx":
            if on_frame is not None:
                on_frame(msg.topic, msg.data, log_ns)
            if agent is None:
                continue
            if family == "rx":
                agent.frames.append((msg.data, log_ns))
            else:
                agent.sent += 1
        elif agent is None:
            continue
        elif family == "state":
            body = json.loads(msg.data)
            agent.state = state_from_json(body)
            agent.state_tick = int(body["tick"])
        elif family == "truth":
            agent.truth.append(state_from_json(json.loads(msg.data)))
    if current_ns >= 0:
        # a cut inside the last tick leaves agents without their state: they are not stepped
        flush_tick(current_ns)
    summaries = {i: a.summary() for i, a in agents.items()}
    return ReplayResult(
        scenario=scenario.name,
        rate_hz=scenario.rate_hz,
        summaries=summaries,
        ticks=max((a.ticks for a in agents.values()), default=0),
        complete=info.complete,
        error=info.error,
        messages=info.messages,
    )
