"""The design without flying (``mavguard check``): stability, connectivity, UIO existence.

:func:`design_summary` returns a JSON-ready dict. The design is *feasible* when the gains
stabilise the formation (Fax–Murray, continuous and at the rate), the graph is connected
and a UIO exists for every (observer, suspect) pair. A graph that is not 2-vertex-connected
is flagged (removal may then be refused) but is not infeasible (SPEC §2: warn).

Warnings also name what the design cannot do for this scenario: nodes a removal quorum
larger than their degree can never remove, and attacks that start before the monitors
are ready (they may not be isolated).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.filters import existence_report
from agents.formation import swarm_graph, swarm_offsets
from agents.graph import Graph, is_connected, is_two_connected
from agents.monitor import design_bank
from agents.noise import noise_model
from agents.stability import components, fax_murray


class AttackWindow(Protocol):
    """What the check reads of an attack (``attacks.spec.AttackSpec`` has it)."""

    @property
    def kind(self) -> str: ...

    @property
    def target(self) -> int | None: ...

    @property
    def start_s(self) -> float: ...

    @property
    def stop_s(self) -> float | None: ...


def _num(x: float | None) -> float | None:
    if x is None or not np.isfinite(x):
        return None
    return float(x)


def quorum_warning(graph_nodes: Sequence[int], degrees: Sequence[int],
                   quorum: int) -> str | None:
    """The warning for nodes whose degree is below the removal ``quorum`` (None if none).

    Removing node k needs accusations from ``quorum`` distinct neighbours of k, so a node
    with fewer neighbours can never be removed.
    """
    short = [(k, d) for k, d in zip(graph_nodes, degrees, strict=True) if d < quorum]
    if not short:
        return None
    why = (f"removal needs {quorum} distinct accusing "
           f"{'neighbour' if quorum == 1 else 'neighbours'} of the suspect")
    if len(short) == len(graph_nodes):
        return (f"quorum {quorum} exceeds the degree of every node (at most {max(degrees)}): "
                f"{why}, so no node can ever be removed")
    names = ", ".join(f"UAV-{k} ({d})" for k, d in short)
    return (f"quorum {quorum} exceeds the degree of {names}: {why}, so "
            f"{'it' if len(short) == 1 else 'they'} can never be removed")


def attack_warnings(attacks: Sequence[AttackWindow], ready_s: float) -> list[str]:
    """One warning per attack that starts before the monitors are ready at ``ready_s``."""
    out: list[str] = []
    for n, a in enumerate(attacks, start=1):
        if a.start_s >= ready_s:
            continue
        on = "every sender" if a.target is None else f"UAV-{a.target}"
        text = (f"attack {n} ({a.kind} on {on}) starts at {a.start_s:g} s, before the "
                f"monitors are ready ({ready_s:.2f} s): it may not be isolated")
        if a.stop_s is not None and a.stop_s <= ready_s:
            text += f" (it ends at {a.stop_s:g} s, before they are ready: it cannot be)"
        out.append(text)
    return out


ATTACKER_SETS_MAX = 2000
"""Most removal sets :func:`removable_attackers` tries (then it says "at least")."""
ATTACKER_UIO_MAX_NODES = 16
"""Up to this size it also checks the UIO existence after each removal set."""


def removable_attackers(graph: Graph, vehicle: VehicleConfig, rate_hz: float,
                        offsets: np.ndarray, limit: int = 3) -> tuple[int, bool]:
    """The largest k <= ``limit`` such that removing *any* k nodes (k attackers, isolated
    and removed) leaves a 2-connected graph (up to :data:`ATTACKER_UIO_MAX_NODES` nodes
    also: with a UIO for every remaining observer and suspect). Returns ``(k, exact)``;
    ``exact`` False when :data:`ATTACKER_SETS_MAX` sets were tried first (then "at least k").
    """
    tried = 0
    best = 0
    for k in range(1, limit + 1):
        for removed in itertools.combinations(graph.nodes, k):
            tried += 1
            if tried > ATTACKER_SETS_MAX:
                return best, False
            g = graph
            for node in removed:
                g = g.without(node)
            if not is_two_connected(g):
                return best, True
            if graph.size <= ATTACKER_UIO_MAX_NODES:
                for i in g.nodes:
                    rep = existence_report(i, g, vehicle, rate_hz, offsets)
                    if any(v is not None for v in rep.values()):
                        return best, True
        best = k
    return best, True


def design_summary(
    swarm: SwarmConfig, vehicle: VehicleConfig, monitor: MonitorConfig, rate_hz: float,
    attacks: Sequence[AttackWindow] = (),
) -> dict[str, Any]:
    """Everything ``mavguard check`` prints.

    Keys: ``feasible`` (bool), ``reasons`` (why not), ``warnings``, ``graph`` (with its
    ``components``), ``stability``, ``noise``, ``monitor`` (per observer: suspects with
    ``uio`` existence, ``reason``, ``threshold``, ``dof``; warm-up ticks and seconds).
    ``attacks`` (the scenario's, in file order; numbered from 1 in the warnings) are
    checked against the monitors' warm-up.
    """
    graph = swarm_graph(swarm)
    offsets = swarm_offsets(swarm)
    reasons: list[str] = []
    warnings: list[str] = []
    connected = is_connected(graph)
    two = is_two_connected(graph)
    if connected and not two:
        warnings.append(
            "the graph is not 2-vertex-connected: removing some node would disconnect it "
            "(such a removal is refused)"
        )
    if monitor.enabled and monitor.remove and connected:
        few = quorum_warning(graph.nodes, [graph.degree(k) for k in graph.nodes], monitor.quorum)
        if few is not None:
            warnings.append(few)
    attackers, exact = (removable_attackers(graph, vehicle, rate_hz, offsets) if two
                        else (0, True))
    stab = fax_murray(graph, vehicle, rate_hz)
    if not stab.stable:  # a graph that is not connected: the message says so
        reasons.append(stab.message)
    noise = noise_model(swarm, vehicle)
    observers: list[dict[str, Any]] = []
    ready_ticks = 0
    for i in graph.nodes:
        exist = existence_report(i, graph, vehicle, rate_hz, offsets)
        entry: dict[str, Any] = {"observer": i, "suspects": []}
        for k, why in exist.items():
            if why is not None and connected:  # else a consequence of the split graph
                reasons.append(f"no UIO at UAV-{i} for suspect UAV-{k}: {why}")
        design = None
        if monitor.enabled and stab.stable and connected and all(v is None for v in exist.values()):
            try:
                design = design_bank(i, graph, swarm, vehicle, monitor, rate_hz)
            except DesignError as exc:
                reasons.append(str(exc))
        for idx, (k, why) in enumerate(exist.items()):
            entry["suspects"].append(
                {
                    "suspect": k,
                    "uio": why is None,
                    "reason": why,
                    "measured": list(design.measured[idx]) if design else None,
                    "dof": design.dof if design else None,
                    "threshold": float(design.thresholds[idx]) if design else None,
                }
            )
        if design is not None:
            entry["warmup_ticks"] = design.warmup_ticks
            entry["sequence_ticks"] = design.sequence_ticks
            entry["sequence_converged"] = design.converged
            ready_ticks = max(ready_ticks, design.warmup_ticks)
        observers.append(entry)
    ready_s = ready_ticks / rate_hz
    if ready_ticks:
        warnings.extend(attack_warnings(attacks, ready_s))
    return {
        "feasible": not reasons,
        "reasons": reasons,
        "warnings": warnings,
        "graph": {
            "nodes": list(graph.nodes),
            "edges": [list(e) for e in graph.edges],
            "connected": connected,
            "two_connected": two,
            "attackers": attackers,
            "attackers_exact": exact,
            "components": [list(p) for p in components(graph)],
        },
        "stability": {
            "stable": stab.stable,
            "margin": _num(stab.margin),
            "spectral_radius": _num(stab.spectral_radius),
            "failing_eigenvalue": stab.failing_eigenvalue,
            "worst_eigenvalue": stab.worst_eigenvalue,
            "eigenvalues": [round(v, 12) for v in stab.eigenvalues],
            "rate_hz": rate_hz,
            "message": stab.message,
        },
        "noise": {
            "magnitude_bound": noise.magnitude_bound,
            "quantisation_std": float(np.sqrt(noise.quant_var)),
            "position_std": float(np.sqrt(noise.pos_var)),
            "velocity_std": float(np.sqrt(noise.vel_var)),
            "acceleration_std": float(np.sqrt(noise.accel_var)),
        },
        "monitor": {
            "enabled": monitor.enabled,
            "false_alarm_probability": monitor.false_alarm_probability,
            "persistence_ticks": monitor.persistence_ticks,
            "quorum": monitor.quorum,
            "warmup_ticks": ready_ticks,
            "ready_s": ready_s,
            "observers": observers,
        },
    }
