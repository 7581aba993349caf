"""An ``AgentLoop`` without a network, for tests of what one agent sends: a transport
that keeps what it is given and receives nothing, and the plan of a two-agent line; and an
``AgentLoop`` whose step of one tick is slow (a host stalled in a long step)."""

from __future__ import annotations

import time
from typing import Any


class Sink:
    """A transport that keeps every message sent (:attr:`sent`) and receives nothing."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(data)

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        return []

    def close(self) -> None:
        pass


def duo_plan(agent_id: int = 1) -> Any:
    """``AgentPlan`` of agent ``agent_id`` in a 1 s two-agent line on a complete graph."""
    from bridge.runtime import AgentPlan
    from tools.scenario import scenario_from_dict

    scenario = scenario_from_dict({"name": "duo", "duration_s": 1.0,
                                   "swarm": {"agents": 2, "graph": "complete",
                                             "formation": "line"}})
    return AgentPlan.from_scenario(scenario, agent_id)


def slow_loop(tick: int, seconds: float) -> Any:
    """An ``AgentLoop`` class whose step of ``tick`` lasts ``seconds`` longer (it sleeps:
    the GIL is free, as in numpy's long products, the redesign of a large bank)."""
    from bridge.runtime import AgentLoop

    class SlowLoop(AgentLoop):
        def consume_and_steps(self, at: int) -> Any:  # (consume_and_step drives it)
            if at == tick:
                time.sleep(seconds)
            return (yield from super().consume_and_steps(at))

    return SlowLoop


def hexagon_uav1_at_rest(rate_hz: int = 50
                         ) -> tuple[Any, Any, Any, dict[int, Any], Any, dict[int, Any]]:
    """UAV-1 of the hexagon monitored with the realtime lag, fed real frames by hand:
    ``(supervisor, assembler, lagged monitor, rest state by id, UAV-1's receiving Link,
    {2, 6: the neighbours' sending Links})``."""
    from agents.formation import offset_state, swarm_offsets
    from agents.supervisor import Supervisor
    from bridge.link import Link
    from bridge.protocol import REALTIME_MONITOR_LAG, LaggedMonitor, monitor_inputs
    from tools.scenario import load_scenario, overrides

    sc = overrides(load_scenario("hexagon"), clock="lockstep")
    sup = Supervisor(1, sc.swarm, sc.vehicle, sc.monitor, rate_hz, REALTIME_MONITOR_LAG)
    asm, lagged = monitor_inputs(1, sc.swarm, sc.vehicle, rate_hz, REALTIME_MONITOR_LAG)
    assert isinstance(lagged, LaggedMonitor)
    offsets = swarm_offsets(sc.swarm)
    rest = {j: offset_state(offsets[j - 1]) for j in sc.swarm.ids}
    return sup, asm, lagged, rest, Link(1), {2: Link(2), 6: Link(6)}


def step_uav1(sup: Any, asm: Any, lagged: Any, rest: dict[int, Any], tick: int) -> Any:
    """One tick of :func:`hexagon_uav1_at_rest`'s UAV-1 (its own state at rest): collect,
    step the lagged monitor, note the control; returns the monitor step's decision (or
    None)."""
    from agents.core import step_monitor

    got = asm.collect(tick, sup.neighbours)
    mon, _ = lagged.inputs(tick, got, asm, sup.monitored)
    decision = None if mon is None else step_monitor(sup, mon).decision
    lagged.controlled(tick, rest[1], got, sup.neighbours, sup.is_removed)
    return decision
