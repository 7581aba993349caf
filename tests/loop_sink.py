"""An ``AgentLoop`` without a network, for tests of what one agent sends: a transport
that keeps what it is given and receives nothing, and the plan of a two-agent line."""

from __future__ import annotations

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
