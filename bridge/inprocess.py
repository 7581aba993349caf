"""A whole swarm in one process and thread, lockstep, over the memory transport.

:func:`run_swarm_inprocess` runs the same :class:`bridge.runtime.AgentLoop` as the agent
processes (sparse fan-out, host marks), round robin; tests, the battery and the golden
checks use it. ``late`` emulates realtime deadline misses deterministically. The
scenario's ``[[fault]]`` tables are carried out as a host of all the agents does
(:class:`bridge.faults.HostFaults`): the same flight as ``mavguard run`` in lockstep.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bridge import barrier, gcpolicy
from bridge.clock import LockstepClock
from bridge.faults import HostFaults
from bridge.runtime import AgentAttacks, AgentLoop, AgentPlan


def run_swarm_inprocess(scenario: Any, transport: str = "memory",
                        attacks: Callable[[int], AgentAttacks] | None = None,
                        out_dir: str | Path | None = None,
                        late: Callable[[int, int, int], bool] | None = None,
                        monitor_lag: int | None = None,
                        ) -> dict[int, dict[str, Any]]:
    """All agents of ``scenario`` in this process, lockstep, round-robin in one thread.

    Same code path as the agent processes (:class:`AgentLoop`), over
    :class:`bridge.transport.memory.MemoryTransport`. Returns the per-agent
    summaries by id. ``attacks(agent_id)`` places the attack stages (the
    tools layer knows how: ``tools.placement.attack_placement``).

    ``late(receiver, sender, tick)`` True emulates a realtime deadline miss,
    deterministically: the sender's tick frames reach the receiver one tick
    late (held back, then queued before the next tick's), so the receiver
    steps on held data exactly as a realtime agent whose neighbour missed
    the consume deadline (``tools/bench/misses.py``). ``monitor_lag`` as in
    :class:`AgentLoop` (default 0 here: lockstep; give
    :data:`REALTIME_MONITOR_LAG` to run the realtime monitor).
    """
    if transport != "memory":
        raise ValueError("run_swarm_inprocess runs over the memory transport only")
    from bridge.transport.memory import MemoryHub

    bus = MemoryHub()
    period_ns = int(round(1e9 / scenario.rate_hz))
    loops: list[AgentLoop] = []
    recorders: list[Any] = []
    log_dir = None if out_dir is None else Path(out_dir)
    if log_dir is not None:
        from bridge.provenance import capture_metadata
        from bridge.recorder import Recorder

        # one scenario text and version table for every agent's log
        metadata = capture_metadata(scenario.name, _toml_text(scenario),
                                    {"monitor_lag": str(monitor_lag or 0)})
    thresholds = gcpolicy.begin()
    try:
        by_recorder: dict[int, Any] = {}

        def build(agent_id: int, endpoint: Any, start_tick: int = 0) -> AgentLoop:
            rec = None
            if log_dir is not None:
                name = (f"uav-{agent_id}.mcap" if not start_tick
                        else f"uav-{agent_id}.rejoined-{start_tick}.mcap")
                rec = by_recorder[agent_id] = Recorder(log_dir / name, metadata=metadata)
                recorders.append(rec)
            return AgentLoop(AgentPlan.from_scenario(scenario, agent_id), transport=endpoint,
                             clock=LockstepClock(period_ns),
                             attacks=attacks(agent_id) if attacks else None,
                             recorder=rec, monitor_lag=monitor_lag,
                             audience=_memory_audience(endpoint), start_tick=start_tick)

        for agent_id in scenario.swarm.ids:
            loops.append(build(agent_id, bus.endpoint(agent_id)))
        held_back: dict[tuple[int, int], list[Any]] = {}
        by_id = {loop.id: loop for loop in loops}
        faults = tuple(getattr(scenario, "faults", ()))
        planned = HostFaults(faults, scenario.rate_hz)  # never a process of its own to kill
        if faults:
            planned.plan_gaps(loops, faults, scenario.ticks)

        def restart(old: AgentLoop, tick: int) -> AgentLoop:
            """A ``restart`` fault: the agent's first log finished, a fresh loop from
            ``tick`` on the same endpoint (as in a host of several agents)."""
            rec = by_recorder.pop(old.id, None)
            if rec is not None:
                rec.close()
            fresh = build(old.id, old.transport, tick)
            loops[loops.index(old)] = fresh
            return fresh

        for tick in range(scenario.ticks):
            if planned.any:
                planned.begin(tick, by_id, restart)
            sending, stepping = planned.split(loops)
            for loop in sending:
                loop.broadcast(tick)
            # one host: its marker reaches only its own agents (the sparse fan-out of the
            # agent processes: neighbours get every frame, the others swarm-wide ones); it
            # covers the agents that sent nothing (hung, silent, crashed), as a host's does
            barrier.apply(barrier.host_marker(0, tick, loops, sending), by_id)
            for loop in loops:  # a hung agent's backlog too (it catches up on it)
                loop.now_tick = tick
                loop.pump(0.0)
            for loop in stepping:
                if late is not None:
                    _delay_frames(loop, tick, late, held_back)
                waiting = loop.waiting_for(tick)
                if waiting:
                    loop.give_up_on(waiting, tick)
            planned.step_all(stepping, tick)  # their banks stepped together
        return {loop.id: loop.summary() for loop in loops}
    finally:
        gcpolicy.end(thresholds)
        for rec in recorders:
            rec.close()
        for loop in loops:
            loop.transport.close()


def _memory_audience(endpoint: Any) -> Callable[[Sequence[int], bool], None]:
    """The sparse fan-out (``AgentLoop(audience=...)``) over a memory endpoint."""

    def audience(ids: Sequence[int], relay: bool) -> None:
        endpoint.set_audience(ids)

    return audience


def _delay_frames(loop: AgentLoop, tick: int, late: Callable[[int, int, int], bool],
                  held_back: dict[tuple[int, int], list[Any]]) -> None:
    """Last tick's late frames go back in front of this tick's; this tick's late ones wait."""
    for sender in loop.others:
        earlier = held_back.pop((loop.id, sender), None)
        if earlier:
            loop.barrier.put_back(sender, earlier)
        if late(loop.id, sender, tick):
            queued = loop.barrier.take(sender)
            if queued:
                held_back[(loop.id, sender)] = queued


def _toml_text(scenario: Any) -> str:
    """The scenario's TOML text for the capture metadata (``tools.scenario.Scenario.toml``:
    reads back as this very scenario, however it was built)."""
    text = getattr(scenario, "toml", None)
    return text() if callable(text) else ""
