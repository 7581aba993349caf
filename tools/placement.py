"""Where each attack of a scenario sits: :func:`attack_placement` (the agent hosts and the
in-process runner share it)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from tools.scenario import Scenario

if TYPE_CHECKING:  # the launcher itself never loads the agent core
    from bridge.runtime import AgentAttacks


def _stage_seed(scenario_seed: int, index: int, agent_id: int) -> int:
    return (scenario_seed * 1_000_003 + index * 7919 + agent_id) & 0x7FFFFFFF


def attack_placement(scenario: Scenario) -> Callable[[int], AgentAttacks]:
    """``agent_id -> AgentAttacks``: where each attack of the scenario sits.

    * ``via = "outbound"`` (bias, noise, replay, delay/drop outbound) and
      ``"mesh"`` (spoof: the injector observes the target's broadcast and
      adds forged frames to the mesh) — the target's outbound chain;
    * ``node`` via ``"inbound"`` — the target's inbound chain (compromised receiver);
    * delay/drop with ``direction = "inbound"`` — the inbound chain of every
      other agent, filtering the target's frames (one seeded stage per receiver);
    * ``node`` via ``"emulator"`` — the target's emulator disturbance.
    """
    specs = scenario.attacks

    def place(agent_id: int) -> AgentAttacks:
        from bridge.runtime import AgentAttacks

        if not specs:
            return AgentAttacks()
        from attacks.node import disturbance_for
        from attacks.registry import build_stage

        outbound: list[Any] = []
        inbound: list[Any] = []
        emulator = []
        for index, spec in enumerate(specs):
            def stage(spec: Any = spec, index: int = index) -> Any:
                return build_stage(spec, signing=scenario.signing, rate_hz=scenario.rate_hz,
                                   seed=_stage_seed(scenario.seed, index, agent_id))

            mine = spec.target == agent_id
            if spec.kind == "node" and spec.via == "emulator":
                if mine:
                    emulator.append(spec)
            elif spec.kind == "node":
                if mine:
                    inbound.append(stage())
            elif spec.via == "inbound":
                if not mine:
                    inbound.append(stage())
            elif mine:
                outbound.append(stage())
        axes = scenario.swarm.axes
        disturbance = None
        if emulator:
            import numpy as np

            def disturbance(t_ns: int) -> Any:
                parts = [d for s in emulator if (d := disturbance_for(s, t_ns, axes)) is not None]
                return np.sum(parts, axis=0) if parts else None

        return AgentAttacks(outbound=outbound, inbound=inbound, disturbance=disturbance,
                            emulator_specs=tuple(emulator))

    return place
