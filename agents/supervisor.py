"""Monitor + isolation + removal at one agent (docs/design.md, "Supervisor interface").

Pure and deterministic: the same sequence of inputs gives the same outputs, live, in
lockstep and in replay.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Generator, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agents.airframe import AirframeEstimate
from agents.bank import Bank
from agents.bank_batch import BankStep, driven
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.events import (
    Accusation,
    Alarm,
    Decision,
    GraphChange,
    Outcome,
    RemovalRefused,
    Report,
    Residual,
    SupervisorOutput,
    new_residual,
)
from agents.filters import MAX_TABLE_BYTES, REDESIGN_TABLE_BYTES
from agents.formation import swarm_graph
from agents.graph import Graph
from agents.held import SaturationCheck
from agents.isolation import Isolator, classify, corroborated
from agents.kinematics import KinematicCheck
from agents.model import axis_discrete
from agents.monitor import design_bank
from agents.noise import noise_model
from agents.onset import OnsetTracker
from agents.removal import RemovalBook, removal_disconnects
from agents.rewarm import Rewarm
from agents.stability import require_stable

FloatArray = NDArray[np.float64]

FLAG_HOLD_TICKS = 3
"""Ticks an agent keeps a disturbance flag in its report (``Report.held_source`` after it
controlled on held data, ``Report.relay_of`` after it passed a flag on)."""
RESTART_MEMORY_S = 5.0
"""How long after a filter restart isolations need the suspect's corroborating report."""
LATE_CORRECTION_GUARD_S = 1.0
"""A MAVGUARD_HELD that came after its tick was processed restarts the filters it touches
(``Supervisor.step(uncorrected=...)``) at most once per sender in this time: twice the
filters' warm-up on the paper's hexagon, so stale frames sent on purpose every tick leave
the monitors warm half of the time."""
CORROBORATION_WAIT_TICKS = 2
"""Ticks an isolation of k may wait for k's own report to corroborate it (the report
travels one hop per tick; for an outbound attack k sees its neighbours react one tick
later) before it counts as an ``outside`` alarm."""
CLASS_WINDOW_TICKS = 2
"""A kinematic inconsistency this many ticks (plus the persistence window) before an
episode's start still marks it as a communication attack (the onset of a bias)."""


_new = object.__new__
_set = object.__setattr__
WARMING, NONE, ISOLATED, OUTSIDE, AMBIGUOUS = (
    Outcome.WARMING, Outcome.NONE, Outcome.ISOLATED, Outcome.OUTSIDE, Outcome.AMBIGUOUS
)
"""The outcomes, bound as module names for the per-tick code."""
_NONE = (NONE, 0)
_NO_VERDICT = (WARMING, 0)
_NO_CHANGE = (None, None)
_QUIET_TICK = (_NONE, NONE, None, None, None)
_WARMING_TICK = (_NO_VERDICT, WARMING, None, None, None)
"""What the phases of :meth:`Supervisor.step` return in the common cases (no tuple built
per tick): no graph change; (raw, outcome, decision, alarm, accusation) of a quiet tick
and of a warming one."""


_require_stable = functools.lru_cache(maxsize=16)(require_stable)
""":func:`agents.stability.require_stable` once per graph and process (the agents of a host
share the answer; an unstable one raises every time)."""

_residual = new_residual
"""The hot path builds its Residuals, Reports and SupervisorOutputs without the frozen
dataclasses' per-field ``object.__setattr__`` calls (``agents.events.new_residual``;
``tests/test_agents_fastpath.py`` keeps the field lists equal to the dataclasses')."""


@functools.lru_cache(maxsize=16)
def _distances(graph: Graph) -> dict[tuple[int, int], int]:
    """Hop counts ``{(a, b): shortest path length}`` between connected nodes (BFS), once per
    graph and process (O(N^2); the agents of a host share it: read it, do not write it)."""
    out: dict[tuple[int, int], int] = {}
    for src in graph.nodes:
        dist = {src: 0}
        frontier = [src]
        while frontier:
            nxt = []
            for u in frontier:
                for v in graph.neighbours(u):
                    if v not in dist:
                        dist[v] = dist[u] + 1
                        nxt.append(v)
            frontier = nxt
        for dst, d in dist.items():
            out[(src, dst)] = d
    return out


class Supervisor:
    """Parameters as in docs/design.md; raises :class:`DesignError` for unstable gains."""

    def __init__(
        self,
        agent_id: int,
        swarm: SwarmConfig,
        vehicle: VehicleConfig,
        monitor: MonitorConfig,
        rate_hz: float,
        monitor_lag: int = 0,
    ) -> None:
        self.agent_id = agent_id
        self.monitor_lag = monitor_lag
        """Ticks this supervisor's data run behind the control (realtime): a graph change
        decided at data tick m reaches the control laws at tick m + lag, so the bank
        switches to the new graph's model then (:attr:`monitored`)."""
        self._rebuilds: list[tuple[int, Graph]] = []
        """Pending bank switches with a monitor lag: (data tick, graph to model from then)."""
        self._late_restart: dict[int, int] = {}
        self.swarm = swarm
        self.vehicle = vehicle
        self.monitor_config = monitor
        self.rate_hz = rate_hz
        self.graph: Graph = swarm_graph(swarm)
        _require_stable(self.graph, vehicle, rate_hz)
        self.removed: frozenset[int] = frozenset()
        self.book = RemovalBook(quorum=monitor.quorum)
        self.isolator = Isolator(agent_id, monitor.persistence_ticks)
        ad1, bd1 = axis_discrete(vehicle, rate_hz)
        self.kinematics = KinematicCheck(
            ad1, bd1, noise_model(swarm, vehicle), swarm.axes, monitor.false_alarm_probability
        )
        self._kin_alarm: dict[int, int] = {}
        self.saturation = SaturationCheck(agent_id, swarm, vehicle, rate_hz,
                                          monitor.false_alarm_probability)
        """What this monitor admits of the others' saturation ``du`` (agents.held)."""
        self._missing_run: dict[int, int] = {}
        self._missing_ticks = max(1, round(monitor.missing_timeout_s * rate_hz))
        self.excused = 0
        """Missing-data ticks of neighbours not counted: they declared their host behind."""
        self._reinit_next = False
        self._source_until = -(10**9)
        self._pending = 0
        self._last_disturbance = -(10**9)
        self._last_raw: tuple[Outcome, int] = _NONE
        self._relay = (0, -(10**9))
        self._last_relay: dict[int, int] = {}
        self._flag_seen: dict[int, int] = {}
        self._flag_window = FLAG_HOLD_TICKS + max(1, monitor.persistence_ticks)
        self._accused: set[int] = set()
        self._cold: dict[int, int] = {}
        """Suspect -> the last tick its filter was cold or untested (:meth:`_note_unsure`)."""
        self._last_stats: list[float] = []
        """The statistics of the last step, suspect order."""
        self.bank: Bank | None = None
        self._rewarm = Rewarm()  # the start after a graph change (agents.rewarm)
        self.ready = False
        self.airframe: AirframeEstimate | None = None
        """The online estimate of the airframe (agents.airframe); None without a bank."""
        self._build_bank()
        if self.bank is not None:
            self.airframe = AirframeEstimate(agent_id, swarm, vehicle, monitor, rate_hz,
                                             self.bank.design.warmup_ticks)

    @property
    def model_vehicle(self) -> VehicleConfig:
        """The vehicle model the bank is designed for: the scenario's, or the airframe
        estimate once it replaced it (agents.airframe)."""
        return self.vehicle if self.airframe is None else self.airframe.model

    @property
    def neighbours(self) -> tuple[int, ...]:
        return self.graph.neighbours(self.agent_id)

    @property
    def is_removed(self) -> bool:
        return self.agent_id in self.removed

    @property
    def heard(self) -> tuple[int, ...]:
        """The neighbours whose frames a step uses: the control's, plus, while a bank switch
        is pending (monitor lag), the ones the bank still models."""
        nbrs = self.neighbours
        if not self._rebuilds:
            return nbrs
        return nbrs + tuple(k for k in self.monitored if k not in nbrs)

    @property
    def monitored(self) -> tuple[int, ...]:
        """The neighbours whose states the bank needs: its suspects, which are the
        neighbours of the graph the bank models (before a graph change with a monitor
        lag, still the old one's), or the current neighbours without a bank."""
        return self._suspects if self.bank is not None else self.neighbours

    def _build_bank(self, graph: Graph | None = None, tick: int = -(10**9)) -> None:
        """The bank (and the graph-derived rule tables) for ``graph`` (default: the current
        one; with a monitor lag an older graph stays modelled for a few ticks), modelling
        the data from ``tick`` on. A bank that replaces one (a graph change) starts from
        its estimates (:meth:`_handover`)."""
        graph = self.graph if graph is None else graph
        previous = self.bank
        self.ready = False
        self._last_raw = _NONE
        # a wave crosses the graph and its echoes die out within about twice the diameter
        self._distance = _distances(graph)
        self._relay_guard = 2 * max(self._distance.values(), default=0) + FLAG_HOLD_TICKS
        self.isolator.reset()
        self.onsets = OnsetTracker(self.rate_hz, since=tick)
        self.onsets.own.fresh = True  # the monitor (re)starts: its first onset is censored
        self._bank_tick = max(tick, 0)
        """The first tick the bank models (0 at the start)."""
        # per neighbour k: the observer's other neighbours that are not adjacent to k (two
        # hops from k, through the observer)
        me = self.agent_id
        nbrs = graph.neighbours(me) if me in graph.nodes else ()
        self._two_hop: dict[int, tuple[int, ...]] = {
            k: tuple(j for j in nbrs if j != k and j not in graph.neighbours(k))
            for k in nbrs
        }
        if self.monitor_config.enabled and not self.is_removed and nbrs:
            design = design_bank(
                self.agent_id,
                graph,
                self.swarm,
                self.model_vehicle,
                self.monitor_config,
                self.rate_hz,
                # after a removal every observer designs its own bank: a bounded one
                table_bytes=REDESIGN_TABLE_BYTES if self.removed else MAX_TABLE_BYTES,
                # a model the airframe estimated is this flight's own: not kept on disk
                keep=self.model_vehicle == self.vehicle,
            )
            bank = Bank(design)
            if previous is not None:
                estimates, warm = self._handover(previous, graph, tick)
                bank.start_from(estimates, warm)
            self.bank = bank = self._rewarm.new_bank(
                self.agent_id, previous, bank, tick, self.onsets.quiet_ticks,
                self.model_vehicle, self.monitor_config, self.rate_hz)
            self._suspects: tuple[int, ...] = design.suspects
            self._thresholds = design.thresholds
            self._thr_list: list[float] = design.thresholds.tolist()
        else:
            self.bank = None
            self._suspects, self._thresholds, self._thr_list = (), np.zeros(0), []
        self._cold.clear()
        self._last_stats = [math.nan] * len(self._suspects)

    def _handover(
        self, old: Bank, graph: Graph, tick: int
    ) -> tuple[dict[int, dict[int, FloatArray]], set[int]]:
        """What the bank of a new graph starts from (docs/detection.md, "Graph changes"):
        per suspect k in ``graph``, the estimate its filter takes over from ``old`` (every
        node of ``graph`` but k) and whether it starts warm.

        If the only node the change removed, r, was a suspect here, the estimate of the
        filter decoupled from r is exact whatever r did (it takes r's broadcast as an input,
        and the neighbours of r used the same broadcast): every new filter takes it over and
        starts warm, provided that filter ran warm and tested on every tick of the anomaly
        memory before the change (a filter restarted meanwhile may have absorbed an attack
        into its estimate). If that filter was quiet on its last tick, the new filters
        then take its error covariance as their prior and run their gain sequence from it
        (:func:`agents.rewarm.seeded_prior`: an estimate early in its sequence is exact
        only up to that error). Its statistic may be above threshold: another attacker,
        still active, then shows in the warm new bank at once (a new bank started up from
        the prior absorbs a running attack into its unmeasured states).

        Otherwise nothing is handed over and the new bank starts up as at t = 0: every other
        filter models r's dynamics, so an attack on r that is still below its thresholds
        may have moved its estimate, and a warm filter (a small gain) would carry that
        error into the new model and name an honest agent (measured: the paper's removal
        cell, two hops from the removed node)."""
        removed = set(old.design.graph.nodes) - set(graph.nodes)
        r = removed.pop() if len(removed) == 1 else 0
        if r not in old.design.suspects:
            return {}, set()
        pos = old.design.suspects.index(r)
        x = self._last_stats[pos]
        fresh_warm = bool(old.warm[pos]) and math.isfinite(x) and self._rewarm.watch.quiet_seen
        if not fresh_warm or tick - self._cold.get(r, -(10**9)) <= self.onsets.quiet_ticks:
            return {}, set()
        suspects = graph.neighbours(self.agent_id)
        exact = old.node_estimates(r)
        return {k: exact for k in suspects}, set(suspects)

    def _note_unsure(self, tick: int, stats: list[float], bank: Bank) -> None:
        """Note the suspects whose filter is cold or untested this tick (:attr:`_cold`)."""
        warm = bank.warm.tolist()
        for k, x, w in zip(self._suspects, stats, warm, strict=True):
            if not (w and math.isfinite(x)):
                self._cold[k] = tick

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
            if self.monitor_lag and not self.is_removed:
                # the control laws (and the data of ticks before tick + lag) still follow
                # the old graph: the bank models it until then, each change at its own tick
                self._rebuilds.append((tick + self.monitor_lag, self.graph))
            else:
                self._rebuilds.clear()
                self._build_bank(tick=tick)
            return GraphChange(tick, node, self.graph.edges), refused

    def _restarted_recently(self, tick: int) -> bool:
        """Filters restarted (a disturbance wave, or held data here) within
        RESTART_MEMORY_S: a filter restarted during an ongoing attack adapts to it, so an
        honest neighbour may then report "none" while the effect it relays is visible here;
        isolations then need the suspect's corroboration. Without restarts (lockstep, no
        deadline misses) the consistency rule alone applies."""
        return tick - self._last_disturbance <= RESTART_MEMORY_S * self.rate_hz

    def _record(
        self, tick: int, outcome: Outcome, candidate: int, cls: str, confirmed: bool = True
    ) -> tuple[Decision | None, Alarm | None, Accusation | None]:
        """Persistence / episode bookkeeping; the accusation for a new confirmed suspect."""
        record = self.isolator.update(tick, outcome, candidate, cls, confirmed)
        if record is None:
            return None, None, None
        if isinstance(record, Decision):
            k = record.suspect
            accusation = None
            if self.monitor_config.remove and k not in self._accused:
                self._accused.add(k)
                accusation = Accusation(self.agent_id, k, tick)
                self.book.add(accusation)
            return record, None, accusation
        if isinstance(record, Alarm):
            return None, record, None
        return None, None, None

    def _judge(
        self,
        tick: int,
        raw: tuple[Outcome, int],
        tested: bool,
        neighbour_reports: Mapping[int, Report],
    ) -> tuple[Outcome, Decision | None, Alarm | None, Accusation | None]:
        """The effective outcome of a ready tick with the raw outcome ``raw`` (``tested``:
        from this tick's residuals, else held from an earlier tick), after the
        suspect-consistency rules, and the records of the persistence rule."""
        onsets = self.onsets
        outcome = raw[0]
        onsets.own.update(tick, outcome, outcome == ISOLATED, raw[1])  # = observe_own
        if outcome != ISOLATED:
            self._pending = 0
            if not tested:
                return outcome, None, None, None
            return (outcome, *self._record(tick, outcome, raw[1], "node"))
        # an isolation of k, unless a suspect-consistency rule says k is not the source
        k = raw[1]
        confirmed = True
        k_rep = neighbour_reports.get(k)
        recently_flagged = tick - self._flag_seen.get(k, -(10**9)) <= self._flag_window
        # agents.onset: relays(k): k saw its current anomaly before this observer
        # did and named another; detected_before_me: an agent two hops from k saw
        # it no later than this observer, adjacent to k; named_away_from: a
        # neighbour first named an agent not on a shortest path towards k (these two
        # assume one source: not when the namings of k pinpoint k, a second source).
        # A report candidate of k: k names another culprit (or relays one, see below);
        # a flag in k's report: k controlled on held data or relays such a flag
        if (
            recently_flagged
            or (k_rep is not None
                and (k_rep.candidate != 0 or k_rep.held_source or k_rep.relay_of != 0))
            or onsets.relays(k)
            or ((onsets.detected_before_me(self._two_hop.get(k, ()))
                 or onsets.named_away_from(k, self._distance))
                and not onsets.pinpointed(k, self.agent_id, self._distance))
        ):
            # k names another culprit or controlled on held data: the disturbance
            # comes from beyond k
            outcome = OUTSIDE
            self._pending = 0
        elif (
            self._restarted_recently(tick) or k_rep is None or k_rep.tick < tick - 1
            # a node next to k sent a saturation du this monitor could not check, shortly
            # before the anomaly or during it (agents.held.SaturationCheck.unverified_near)
            or self.saturation.unverified_near(self.graph.neighbours(k), tick, onsets)
        ) and not corroborated(k, neighbour_reports):
            # k's own report does not show the anomaly (yet: it travels one hop); also when
            # k's newest report is older than the previous tick (realtime: a late report
            # may predate the anomaly k saw), not only after restarts
            self._pending += 1
            if self._pending > CORROBORATION_WAIT_TICKS:
                outcome = OUTSIDE
            else:
                confirmed = False
        else:
            self._pending = 0
        if not tested:
            return outcome, None, None, None
        start = tick if self.isolator.current != (outcome, k) else self.isolator.start_tick
        if onsets.own.censored:
            # the anomaly was there on the bank's first tested tick: its onset (a bias's
            # kinematic inconsistency) may lie anywhere since the bank started
            start = min(start, self._bank_tick)
        last = self._kin_alarm.get(k)
        window = CLASS_WINDOW_TICKS + self.isolator.persistence
        cls = "comm" if last is not None and last >= start - window else "node"
        return (outcome, *self._record(tick, outcome, raw[1], cls, confirmed))

    def steps(
        self,
        tick: int,
        own_state: FloatArray,
        neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        neighbour_reports: Mapping[int, Report],
        accusations: Sequence[Accusation],
        corrections: Mapping[int, FloatArray] | None = None,
        uncorrected: Sequence[int] = (),
        held: Sequence[int] = (),
        saturation: Mapping[int, FloatArray] | None = None,
        behind: Sequence[int] = (),
    ) -> Generator[BankStep, FloatArray, SupervisorOutput]:
        """One tick, as a generator: it yields its bank's step (a :class:`BankStep`) and takes
        its statistics back (:func:`agents.bank_batch.drive`; a host steps its agents' banks
        together, :func:`agents.bank_batch.drive_all`), and returns the tick's output.
        ``neighbour_reports[k]`` is k's report of its previous tick.

        ``corrections`` (realtime, :meth:`agents.bank.Bank.step`): agent -> ``du`` of its
        control on held data in the previous tick. ``uncorrected``: agents whose ``du``
        for an earlier tick came after this monitor had processed that tick; their own
        dynamics left the model unseen, so this agent's filters restart as on a
        disturbance flag (the filter decoupled from such an agent, if it is a neighbour,
        keeps running). ``held``: the neighbours whose states this agent's control held in
        this tick and that came too late to correct it (realtime): it flags itself in its
        report as on missing data, and they count towards the missing-data rule (a
        neighbour persistently that late is isolated as ``comm`` after
        ``missing_timeout_s``, as any delay is in lockstep). Without a monitor lag
        (lockstep) both come from ``fresh`` alone. ``saturation``: agent -> ``du`` of its
        command of the previous tick that exceeded ``max_accel`` (this agent's own
        included); the ones :class:`agents.held.SaturationCheck` admits are added to the
        corrections. ``behind`` (realtime): the neighbours that declared their own host
        too late for the lag (``MAVGUARD_TICK.late_ms``); their missing or held states do
        not count towards the missing-data rule (:attr:`excused`): a machine that cannot
        keep up does not make its agents look jammed.

        The phases, in order: graph changes (:meth:`_graph_changes`), per-neighbour intake
        (:meth:`_intake`), filter restarts (:meth:`_restart_filters`), the bank's step
        (:meth:`_bank_stepped`), threshold logic and isolation (:meth:`_threshold_logic`),
        the report (:meth:`_report`).
        """
        change, refused = self._graph_changes(tick, accusations)
        bank = self.bank
        if bank is None:
            return self._output_without_bank(tick, change, refused)
        # the per-neighbour intake fills these (the bank's inputs, the missing data, the
        # disturbance waves); the phases after it read them
        values = [own_state]  # what the bank steps on (agents.bank.Bank.step_values)
        not_fresh: list[int] = []  # the suspects the bank does not test
        stale: list[int] = []  # the suspects with missing data
        waves: set[int] = set()  # sources of disturbance waves seen this tick
        carriers: list[int] = []  # the neighbours that delivered them (suspect order)
        self._intake(tick, bank, neighbour_states, fresh, neighbour_reports, held, behind,
                     values, not_fresh, stale, waves, carriers)
        if saturation or self.saturation.active:
            corrections = self.saturation.corrections(tick, saturation, neighbour_states,
                                                      fresh, corrections)
        bank = self._restart_filters(tick, bank, uncorrected, waves, carriers, not_fresh)
        if self.airframe is not None:  # the airframe estimate may redesign the bank
            bank = self._track_airframe(tick, own_state, neighbour_states, fresh,
                                        corrections, held, bank)
        stats = yield BankStep(bank, values, not_fresh, corrections)
        self._bank_stepped(tick, bank, stats, values, not_fresh, corrections, stale or held)
        raw, outcome, decision, alarm, accusation = self._threshold_logic(
            tick, bank, stats, stale, held, neighbour_reports
        )
        residuals = tuple(map(_residual, self._suspects, self._last_stats, self._thr_list))
        report = self._report(tick, raw, residuals)
        out = _new(SupervisorOutput)
        _set(out, "__dict__", {
            "tick": tick, "ready": self.ready, "residuals": residuals, "outcome": outcome,
            "candidate": raw[1], "report": report, "decision": decision, "alarm": alarm,
            "accusation": accusation, "graph_change": change, "removal_refused": refused,
        })  # fmt: skip
        return out

    step = driven(steps)
    """One tick: :meth:`steps` with its bank stepped here (live agents one by one, replay)."""

    def _graph_changes(
        self, tick: int, accusations: Sequence[Accusation]
    ) -> tuple[GraphChange | None, RemovalRefused | None]:
        """Phase 1 of :meth:`step`: the new accusations, the removals due (with a monitor
        lag, the bank switches due)."""
        if accusations:
            for acc in accusations:
                self.book.add(acc)
        change, refused = _NO_CHANGE
        if self.monitor_config.remove and self.book.accusations:  # else nothing can be due
            change, refused = self._apply_removals(tick)
        if self._rebuilds and tick >= self._rebuilds[0][0]:
            while self._rebuilds and tick >= self._rebuilds[0][0]:
                _, graph = self._rebuilds.pop(0)
            self._build_bank(graph, tick)
        if change is None and refused is None:
            return _NO_CHANGE
        return change, refused

    def _output_without_bank(
        self, tick: int, change: GraphChange | None, refused: RemovalRefused | None
    ) -> SupervisorOutput:
        """The output of a tick without a bank (monitor off, removed, no neighbours)."""
        rep = Report(self.agent_id, tick, NONE if self.is_removed else WARMING, 0, False, ())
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

    def _intake(
        self,
        tick: int,
        bank: Bank,
        neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        neighbour_reports: Mapping[int, Report],
        held: Sequence[int],
        behind: Sequence[int],
        values: list[FloatArray],
        not_fresh: list[int],
        stale: list[int],
        waves: set[int],
        carriers: list[int],
    ) -> None:
        """Phase 2 of :meth:`step`, per neighbour in one pass: the kinematic consistency of
        its broadcast (class "comm" vs "node"), its state or missing data (into ``values``,
        ``not_fresh``, ``stale``), and its report (the onsets, disturbance flags into
        ``waves`` and ``carriers``).

        Disturbance flags in the reports. Source flag (Report.held_source): the sender
        controlled on held data, so its own dynamics left the model. Relay
        (Report.relay_of, the source): passed on so that agents further away restart too,
        on the tick the physical effect reaches them. On either, every filter not
        decoupled from the neighbour that delivered it restarts and isolating that
        neighbour is suspended for a while (:meth:`_restart_filters`). Flags are held
        FLAG_HOLD_TICKS (one late report does not lose them); a wave of one source is
        relayed once per relay guard (its echoes die out)."""
        me = self.agent_id
        own_state = values[0]
        onsets = self.onsets
        kinematics = self.kinematics
        kin_threshold = kinematics.threshold
        missing_run = self._missing_run
        for k in self._suspects:
            state = neighbour_states.get(k)
            is_fresh = fresh.get(k, True)
            kin = kinematics.step(k, state, is_fresh)
            if kin >= kin_threshold and math.isfinite(kin):  # NaN compares False
                self._kin_alarm[k] = tick
            if state is not None and is_fresh:  # the common case
                values.append(state)
                # a state in time for the monitor but too late for the control's
                # correction (realtime) counts towards the missing-data rule
                missing = bool(held) and k in held
            else:
                not_fresh.append(k)  # the bank does not test it
                values.append(state if state is not None else bank.recall(k, own_state))
                # an entry None marked fresh: the bank holds it, no missing data
                missing = not is_fresh or k not in neighbour_states
                if missing:
                    stale.append(k)
            if not missing:
                missing_run[k] = 0
            elif behind and k in behind:  # its host is behind the clock: not its radio
                missing_run[k] = 0
                self.excused += 1
            else:
                missing_run[k] = missing_run.get(k, 0) + 1
            nrep = neighbour_reports.get(k)
            if nrep is None:
                continue
            outcome = nrep.outcome
            if outcome == NONE:  # the common case: no candidate, no flag
                onsets.observe_report(k, nrep.tick, outcome)
            elif nrep.held_source:
                onsets.observe_report(k, nrep.tick, outcome, 0, True)
                waves.add(k)
                carriers.append(k)
            elif nrep.relay_of:
                onsets.observe_report(k, nrep.tick, outcome, 0, True)
                if nrep.relay_of != me:  # not my own wave, echoed back
                    waves.add(nrep.relay_of)
                    carriers.append(k)
            else:
                onsets.observe_report(k, nrep.tick, outcome, nrep.candidate)

    def _restart_filters(
        self,
        tick: int,
        bank: Bank,
        uncorrected: Sequence[int],
        waves: set[int],
        carriers: list[int],
        not_fresh: list[int],
    ) -> Bank:
        """Phase 3 of :meth:`step`: the filter restarts of this tick (after own held data,
        a late correction, a disturbance flag; first, and before missing data,
        :meth:`agents.rewarm.Rewarm.before_restart`) and a new wave's relay; the bank."""
        bank = self.bank = self._rewarm.before_restart(
            bank, bool(self._reinit_next or uncorrected or carriers or not_fresh))
        if self._reinit_next:
            bank.reinitialise()
            self._reinit_next = False
        if uncorrected:
            nodes = bank.design.graph.nodes
            # at most one restart per sender per LATE_CORRECTION_GUARD_S: a compromised
            # agent sending stale MAVGUARD_HELD every tick must not keep every filter of
            # the swarm restarting (never warm, its own attack never isolated)
            guard = LATE_CORRECTION_GUARD_S * self.rate_hz
            late = {k for k in uncorrected if k in nodes
                    and tick - self._late_restart.get(k, -(10**9)) > guard}
            for k in late:
                self._late_restart[k] = tick
            if late:
                self._last_disturbance = tick
                keep = tuple(k for k in late if k in self._suspects)
                bank.reinitialise(keep=keep if len(late) == 1 else ())
        if carriers:
            self._last_disturbance = tick
            for k in carriers:
                self._flag_seen[k] = tick
            bank.reinitialise(keep=tuple(carriers) if len(carriers) == 1 else ())
            for src in sorted(waves):
                if tick - self._last_relay.get(src, -(10**9)) > self._relay_guard:
                    self._last_relay[src] = tick
                    self._relay = (src, tick + FLAG_HOLD_TICKS - 1)
        return bank

    def _bank_stepped(
        self,
        tick: int,
        bank: Bank,
        stats: FloatArray,
        values: list[FloatArray],
        not_fresh: list[int],
        corrections: Mapping[int, FloatArray] | None,
        unsure: Sequence[int],
    ) -> None:
        """Phase 4 of :meth:`steps`, after the bank's step: its statistics (also as the list
        :attr:`_last_stats`), readiness, and the suspects whose filters are cold or
        untested (with ``unsure``, missing or held data, or a bank not all warm)."""
        self.ready = bank.last_ready
        st = stats.tolist()
        self._last_stats = st
        if not bank.all_warm or unsure:
            self._note_unsure(tick, st, bank)
        self._rewarm.watch.observe(tick, bank, values, corrections, st, self._thr_list,
                                   bool(unsure or not_fresh))

    def _threshold_logic(
        self,
        tick: int,
        bank: Bank,
        stats: FloatArray,
        stale: list[int],
        held: Sequence[int],
        neighbour_reports: Mapping[int, Report],
    ) -> tuple[
        tuple[Outcome, int], Outcome, Decision | None, Alarm | None, Accusation | None
    ]:
        """Phase 5 of :meth:`step`: the raw outcome (the paper's threshold logic, or on
        missing data none), the effective outcome after the suspect-consistency rules and
        the records of the persistence rule (isolation, alarm, accusation)."""
        if stale or held:
            # Missing data: this agent controlled on a held value this tick, so its own next
            # state leaves the model. Its report carries the source flag (the neighbours'
            # consistency rule then does not isolate it), no verdict; an isolation of the
            # missing neighbour (class "comm": DoS, jamming, rejected frames) once it has
            # been missing_timeout_s.
            self._reinit_next = True
            self._last_disturbance = tick
            self._source_until = tick + FLAG_HOLD_TICKS - 1
            outcome = self.isolator.current[0] if self.ready else WARMING
            missing_run = self._missing_run
            long = [k for k in self._suspects
                    if (k in stale or k in held) and missing_run[k] >= self._missing_ticks]
            if self.ready and long:
                outcome = ISOLATED if len(long) == 1 else AMBIGUOUS
                cand = long[0] if len(long) == 1 else 0
                return (_NO_VERDICT, outcome, *self._record(tick, outcome, cand, "comm"))
            return (_NO_VERDICT, outcome, None, None, None)
        if not self.ready:
            return _WARMING_TICK
        # a filter restarted less than the warm-up ago may be blind to a disturbance it
        # ascribes to its (large-prior) unmeasured states: it gives no isolation evidence;
        # nor does one whose sequential statistic is still accumulating (Bank.evidence)
        for x, t in zip(self._last_stats, self._thr_list, strict=True):
            if not x < t:  # classify's first test, on the lists (NaN compares False)
                got = classify(
                    self._suspects, stats, self._thresholds,
                    None if bank.all_evidence else bank.evidence
                )
                break
        else:
            got = _NONE
        raw = got if got is not None else self._last_raw  # no information: hold
        self._last_raw = raw
        if raw[0] == NONE:  # the common case, short: what _judge does with "none"
            self.onsets.own.quiet(tick)
            self._pending = 0
            if got is not None:  # Isolator.update, which never records "none"
                iso = self.isolator
                if iso.current == _NONE:
                    iso.length += 1
                else:
                    iso.update(tick, NONE, raw[1])
            return _QUIET_TICK if raw is _NONE else (raw, NONE, None, None, None)
        return (raw, *self._judge(tick, raw, got is not None, neighbour_reports))

    def _report(
        self, tick: int, raw: tuple[Outcome, int], residuals: tuple[Residual, ...]
    ) -> Report:
        """Phase 6 of :meth:`step`: the report of this tick (raw outcome ``raw``), or a
        disturbance flag in its place."""
        held_source = False
        relay_of = 0
        if tick <= self._source_until:  # source flag: I controlled on held data
            held_source = True
            report_outcome, report_candidate = _NO_VERDICT
        elif tick <= self._relay[1]:  # relayed flag of that source
            relay_of = self._relay[0]
            report_outcome, report_candidate = _NO_VERDICT
        else:
            report_outcome, report_candidate = raw
            if report_outcome == OUTSIDE and report_candidate == 0:
                # relay evidence: a neighbour first isolated another agent, so the anomaly
                # I see everywhere does not start at me; my report names that agent, and
                # my neighbours do not isolate me (a report with a candidate names another
                # culprit)
                report_candidate = self.onsets.named_by_neighbours(self.agent_id)
        report = _new(Report)  # built as _residual builds a Residual
        _set(report, "__dict__", {
            "sender": self.agent_id, "tick": tick, "outcome": report_outcome,
            "candidate": report_candidate, "ready": self.ready, "residuals": residuals,
            "held_source": held_source, "relay_of": relay_of,
        })  # fmt: skip
        return report

    def _track_airframe(
        self, tick: int, own_state: FloatArray, neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool], corrections: Mapping[int, FloatArray] | None,
        held: Sequence[int], bank: Bank,
    ) -> Bank:
        """Feed this tick to the airframe estimate (agents.airframe) and, at a check that
        replaces the model, switch to a bank designed for it that takes over the running
        one (:meth:`agents.bank.Bank.continue_from`) and restarts its filters, as after
        held data (the unmeasured nodes' estimates carry the old model's error); returns
        the bank to step."""
        airframe = self.airframe
        assert airframe is not None
        if self.removed or airframe.discarded is not None:
            airframe.stop()  # the control law changed, or the estimate stopped
            return bank
        nbrs = self.neighbours
        exact = (not self._rebuilds and bool(nbrs)
                 and all(j in neighbour_states and fresh.get(j, True) and j not in held
                         for j in nbrs))
        own_du = corrections.get(self.agent_id) if corrections else None
        airframe.observe_consensus(own_state, nbrs,
                                   [neighbour_states[j] for j in nbrs] if exact else None,
                                   own_du)
        if not airframe.due(tick):
            return bank
        model = airframe.check(tick)
        if model is None:
            return bank
        design = design_bank(self.agent_id, bank.design.graph, self.swarm, model,
                             self.monitor_config, self.rate_hz, keep=False)
        new = Bank(design)
        new.continue_from(bank)
        new.reinitialise()  # the old model's estimates carry its error: restart them
        self.bank = new
        self._thresholds = design.thresholds
        self._thr_list = design.thresholds.tolist()
        return new
