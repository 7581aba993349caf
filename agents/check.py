"""The design without flying (``mavguard check``): stability, connectivity, UIO existence.

:func:`design_summary` returns a JSON-ready dict. The design is *feasible* when the gains
stabilise the formation (Fax–Murray, continuous and at the rate), the graph is connected
and a UIO exists for every (observer, suspect) pair. A graph that is not 2-vertex-connected
is flagged (removal may then be refused) but is not infeasible (SPEC §2: warn).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.formation import swarm_graph, swarm_offsets
from agents.graph import is_connected, is_two_connected
from agents.monitor import design_bank, existence_report
from agents.noise import noise_model
from agents.stability import fax_murray


def _num(x: float | None) -> float | None:
    if x is None or not np.isfinite(x):
        return None
    return float(x)


def design_summary(
    swarm: SwarmConfig, vehicle: VehicleConfig, monitor: MonitorConfig, rate_hz: float
) -> dict[str, Any]:
    """Everything ``mavguard check`` prints.

    Keys: ``feasible`` (bool), ``reasons`` (why not), ``warnings``, ``graph``,
    ``stability``, ``noise``, ``monitor`` (per observer: suspects with ``uio`` existence,
    ``reason``, ``threshold``, ``dof``; warm-up ticks and seconds).
    """
    graph = swarm_graph(swarm)
    offsets = swarm_offsets(swarm)
    reasons: list[str] = []
    warnings: list[str] = []
    connected = is_connected(graph)
    two = is_two_connected(graph)
    if not connected:
        reasons.append("the communication graph is not connected")
    if not two:
        warnings.append(
            "the graph is not 2-vertex-connected: removing some node would disconnect it "
            "(such a removal is refused)"
        )
    stab = fax_murray(graph, vehicle, rate_hz)
    if not stab.stable:
        reasons.append(stab.message)
    noise = noise_model(swarm, vehicle)
    observers: list[dict[str, Any]] = []
    ready_ticks = 0
    for i in graph.nodes:
        exist = existence_report(i, graph, vehicle, rate_hz, offsets)
        entry: dict[str, Any] = {"observer": i, "suspects": []}
        for k, why in exist.items():
            if why is not None:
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
    return {
        "feasible": not reasons,
        "reasons": reasons,
        "warnings": warnings,
        "graph": {
            "nodes": list(graph.nodes),
            "edges": [list(e) for e in graph.edges],
            "connected": connected,
            "two_connected": two,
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
            "ready_s": ready_ticks / rate_hz,
            "observers": observers,
        },
    }
