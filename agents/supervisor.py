"""Monitor + isolation + removal at one agent (docs/design.md, "Supervisor interface").

Pure and deterministic: the same sequence of inputs gives the same outputs, live, in
lockstep and in replay.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.events import (
    Accusation,
    Alarm,
    Decision,
    GraphChange,
    RemovalRefused,
    Report,
    Residual,
    SupervisorOutput,
)
from agents.formation import swarm_graph
from agents.graph import Graph
from agents.isolation import Isolator, classify, consistent
from agents.kinematics import KinematicCheck
from agents.model import axis_discrete
from agents.monitor import Bank, design_bank
from agents.noise import noise_model
from agents.removal import RemovalBook, removal_disconnects
from agents.stability import require_stable

FloatArray = NDArray[np.float64]

CLASS_WINDOW_TICKS = 2
"""A kinematic inconsistency this many ticks (plus the persistence window) before an
episode's start still marks it as a communication attack (the onset of a bias)."""


class Supervisor:
    """Parameters as in docs/design.md; raises :class:`DesignError` for unstable gains."""

    def __init__(
        self,
        agent_id: int,
        swarm: SwarmConfig,
        vehicle: VehicleConfig,
        monitor: MonitorConfig,
        rate_hz: float,
    ) -> None:
        self.agent_id = agent_id
        self.swarm = swarm
        self.vehicle = vehicle
        self.monitor_config = monitor
        self.rate_hz = rate_hz
        self.graph: Graph = swarm_graph(swarm)
        require_stable(self.graph, vehicle, rate_hz)
        self.removed: frozenset[int] = frozenset()
        self.book = RemovalBook(quorum=monitor.quorum)
        self.isolator = Isolator(agent_id, monitor.persistence_ticks)
        ad1, bd1 = axis_discrete(vehicle, rate_hz)
        self.kinematics = KinematicCheck(
            ad1, bd1, noise_model(swarm, vehicle), swarm.axes, monitor.false_alarm_probability
        )
        self._kin_alarm: dict[int, int] = {}
        self._accused: set[int] = set()
        self.bank: Bank | None = None
        self.ready = False
        self._build_bank()

    @property
    def neighbours(self) -> tuple[int, ...]:
        return self.graph.neighbours(self.agent_id)

    @property
    def is_removed(self) -> bool:
        return self.agent_id in self.removed

    def _build_bank(self) -> None:
        self.ready = False
        self.isolator.reset()
        if self.monitor_config.enabled and not self.is_removed and self.neighbours:
            design = design_bank(
                self.agent_id,
                self.graph,
                self.swarm,
                self.vehicle,
                self.monitor_config,
                self.rate_hz,
            )
            self.bank = Bank(design)
        else:
            self.bank = None

    def _apply_removals(self, tick: int) -> tuple[GraphChange | None, RemovalRefused | None]:
        refused: RemovalRefused | None = None
        while True:
            node = self.book.next_due(self.graph, tick)
            if node is None:
                return None, refused
            if removal_disconnects(self.graph, node):
                self.book.refused.add(node)
                refused = RemovalRefused(
                    tick, node, f"removing UAV-{node} would disconnect the graph"
                )
                continue
            self.graph = self.graph.without(node)
            self.removed = self.removed | {node}
            self.kinematics.forget(node)
            self._build_bank()
            return GraphChange(tick, node, self.graph.edges), refused

    def step(
        self,
        tick: int,
        own_state: FloatArray,
        neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        neighbour_reports: Mapping[int, Report],
        accusations: Sequence[Accusation],
    ) -> SupervisorOutput:
        """One tick. ``neighbour_reports[k]`` is k's report of its previous tick."""
        for acc in accusations:
            self.book.add(acc)
        change, refused = (None, None)
        if self.monitor_config.remove:
            change, refused = self._apply_removals(tick)
        me = self.agent_id
        if self.bank is None:
            rep = Report(me, tick, "none" if self.is_removed else "warming", 0, False, ())
            return SupervisorOutput(
                tick,
                False,
                (),
                rep.outcome,
                0,
                rep,
                graph_change=change,
                removal_refused=refused,
            )
        bank = self.bank
        stats = bank.step(own_state, neighbour_states, fresh)
        self.ready = bank.ready
        suspects = bank.design.suspects
        thresholds = bank.design.thresholds
        residuals = tuple(
            Residual(k, float(s), float(t))
            for k, s, t in zip(suspects, stats, thresholds, strict=True)
        )
        for k in suspects:
            kin = self.kinematics.step(k, neighbour_states.get(k), fresh.get(k, True))
            if np.isfinite(kin) and kin >= self.kinematics.threshold:
                self._kin_alarm[k] = tick
        decision: Decision | None = None
        alarm: Alarm | None = None
        accusation: Accusation | None = None
        if not self.ready:
            raw = ("warming", 0)
            outcome = "warming"
        else:
            got = classify(suspects, stats, thresholds)
            raw = got if got is not None else (self.isolator.current[0], 0)
            outcome = raw[0]
            if outcome == "isolated" and not consistent(me, raw[1], neighbour_reports):
                outcome = "outside"
            if got is not None:
                cls = "node"
                if raw[0] == "isolated":
                    start = (
                        tick
                        if self.isolator.current != (outcome, raw[1])
                        else (self.isolator.start_tick)
                    )
                    last = self._kin_alarm.get(raw[1])
                    window = CLASS_WINDOW_TICKS + self.isolator.persistence
                    if last is not None and last >= start - window:
                        cls = "comm"
                record = self.isolator.update(tick, outcome, raw[1], cls)
                if isinstance(record, Decision):
                    decision = record
                    k = record.suspect
                    if self.monitor_config.remove and k not in self._accused:
                        self._accused.add(k)
                        accusation = Accusation(me, k, tick)
                        self.book.add(accusation)
                elif isinstance(record, Alarm):
                    alarm = record
        report = Report(me, tick, raw[0], raw[1], self.ready, residuals)
        return SupervisorOutput(
            tick=tick,
            ready=self.ready,
            residuals=residuals,
            outcome=outcome,
            candidate=raw[1],
            report=report,
            decision=decision,
            alarm=alarm,
            accusation=accusation,
            graph_change=change,
            removal_refused=refused,
        )
