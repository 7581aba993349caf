"""One agent's step function: emulator + formation controller + :class:`Supervisor`.

Per tick k (docs/design.md, per-tick protocol): the runtime broadcasts ``believed`` (the
float32-rounded sensed state of tick k), collects the neighbour states of tick k and
calls :meth:`AgentCore.step`. The core runs the supervisor on the tick-k data, computes
the consensus input from its own believed state and the neighbour states it was given
(the values used this tick), advances the emulator to k+1 and senses the new state.

A removed agent (itself the removed node) leaves the formation and holds the position it
believed at the removal tick: ``u = K_i (x_b - [p_hold, 0])`` with no neighbour term.

Saturation (``[vehicle] max_accel``) is part of the monitors' exact model: the emulator
applies ``sat(u)``, and the agent knows ``du = sat(u) - u`` (:class:`Command`). It
broadcasts it the next tick (``MAVGUARD_SATURATION``, only when nonzero) and hands its
own to its supervisor with the ones received (``TickInputs.saturation``,
``MonitorInputs.saturation``), which checks the others' against what saturation can do
(:class:`agents.held.SaturationCheck`) and adds ``Bd1 du`` to its prediction of each
node, as for held data (docs/detection.md, "Saturation").

Deterministic for a seed: sensor noise from ``default_rng([seed, agent_id, 1])``, process
noise from ``default_rng([seed, agent_id, 2])``, gusts from ``default_rng([seed, agent_id, 3])``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agents.bank_batch import Steps, drive
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.emulator import Emulator, saturate
from agents.errors import ConfigError
from agents.events import Accusation, Report, SupervisorOutput
from agents.formation import consensus_input, gain_matrix, offset_state, swarm_offsets
from agents.model import initial_states
from agents.supervisor import Supervisor

FloatArray = NDArray[np.float64]

SENSOR_STREAM = 1
PROCESS_STREAM = 2
GUST_STREAM = 3


@dataclass(frozen=True)
class TickInputs:
    """What the runtime hands the core for tick ``tick``.

    neighbour_states : id -> (n,) value used this tick (newest received, possibly held).
    fresh : id -> False when that value is held / missing this tick.
    neighbour_reports : id -> that agent's :class:`Report` of its previous tick.
    accusations : every accusation received this tick (from any agent).
    disturbance : (axes,) node-attack acceleration ``b_f f`` for this tick, or None.
    saturation : id -> (axes,) ``du`` of the other agents' commands of tick ``tick - 1``
        that saturated (``MAVGUARD_SATURATION``; the core adds its own).
    """

    tick: int
    neighbour_states: Mapping[int, FloatArray] = field(default_factory=dict)
    fresh: Mapping[int, bool] = field(default_factory=dict)
    neighbour_reports: Mapping[int, Report] = field(default_factory=dict)
    accusations: Sequence[Accusation] = ()
    disturbance: FloatArray | None = None
    saturation: Mapping[int, FloatArray] = field(default_factory=dict)
    monitor: MonitorInputs | None = None
    """With a monitor lag (realtime): the supervisor steps on these (older) data instead
    of the fields above; None there: no monitor step this tick."""


@dataclass(frozen=True)
class MonitorInputs:
    """What the supervisor processes in a lagged (realtime) step: data of tick ``tick``.

    own_state : (n,) own believed state of that tick.
    neighbour_states, fresh : the neighbours' states stamped ``tick`` (fresh), or the
        newest older value (not fresh: never arrived within the lag).
    neighbour_reports, accusations : as in :class:`TickInputs` (newest consumed).
    corrections : id -> (axes,) ``du`` of agents that controlled on held data in tick
        ``tick - 1`` (``agents.held``).
    uncorrected : agents whose ``du`` arrived after its tick had been processed.
    held : the neighbours whose states this agent's control held in tick ``tick`` and
        that came too late to correct it (it flags itself, as on missing data).
    saturation : id -> (axes,) ``du`` of the other agents' commands of tick ``tick - 1``
        that saturated (the core adds its own).
    behind : the neighbours whose newest barrier marker declared their host too late for
        this lag (``MAVGUARD_TICK.late_ms``): their missing data is the machine's, not an
        attack on their radio (it does not count towards the missing-data rule).
    """

    tick: int
    own_state: FloatArray
    neighbour_states: Mapping[int, FloatArray]
    fresh: Mapping[int, bool]
    neighbour_reports: Mapping[int, Report]
    accusations: Sequence[Accusation] = ()
    corrections: Mapping[int, FloatArray] = field(default_factory=dict)
    uncorrected: tuple[int, ...] = ()
    held: tuple[int, ...] = ()
    saturation: Mapping[int, FloatArray] = field(default_factory=dict)
    behind: tuple[int, ...] = ()


@dataclass(frozen=True)
class TickOutputs:
    """``u`` (axes,) applied over the tick; ``truth`` and ``believed`` (n,) of tick+1.
    ``supervisor_output`` is None when a lagged core had no monitor data to step on."""

    supervisor_output: SupervisorOutput | None
    u: FloatArray
    truth: FloatArray
    believed: FloatArray


OWN_SATURATION_TICKS = 64
"""Ticks an agent keeps its own saturation ``du`` for its (lagged) monitor."""


class Command:
    """One agent's control law as its vehicle applies it, and the saturation it leaves.

    The consensus input on the current graph (a neighbour missing this tick: its last
    value seen), or station keeping once removed (module text). With ``max_accel`` each
    call notes ``du = sat(u) - u`` rounded to float32 (what ``MAVGUARD_SATURATION``
    carries, so the agent's own monitor and everybody else's model the same value) when
    it is nonzero. Live (:class:`AgentCore`) and replay (``bridge.replay_agent``) drive
    it with the same inputs.
    """

    def __init__(self, agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig) -> None:
        self.agent_id = agent_id
        self._gain = gain_matrix(vehicle, swarm.axes)
        offsets = swarm_offsets(swarm)
        self._h = {j: offset_state(offsets[j - 1]) for j in swarm.ids}
        self.max_accel = vehicle.max_accel
        self._last_seen: dict[int, FloatArray] = {}
        self._hold: FloatArray | None = None
        self._du: dict[int, FloatArray] = {}

    def __call__(self, tick: int, believed: FloatArray,
                 neighbour_states: Mapping[int, FloatArray], supervisor: Supervisor
                 ) -> FloatArray:
        """The command (axes,) of tick ``tick`` from the own ``believed`` state and the
        neighbour states of this tick (``supervisor`` gives the graph and removal)."""
        if supervisor.is_removed:
            if self._hold is None:
                self._hold = np.zeros_like(believed)
                self._hold[0::2] = believed[0::2]
            u = self._gain @ (believed - self._hold)
        else:
            states: dict[int, FloatArray] = {}
            for j in supervisor.neighbours:
                val = neighbour_states.get(j)
                if val is not None:
                    self._last_seen[j] = np.asarray(val, dtype=float)
                if j in self._last_seen:
                    states[j] = self._last_seen[j]
            u = consensus_input(self._gain, believed, self._h[self.agent_id], states, self._h)
        if self.max_accel is not None:
            du = (saturate(u, self.max_accel) - u).astype(np.float32).astype(np.float64)
            if np.any(du != 0.0):
                self._du[tick] = du
                for t in [t for t in self._du if t < tick - OWN_SATURATION_TICKS]:
                    del self._du[t]
        return u

    def saturation_of(self, tick: int) -> FloatArray | None:
        """Own ``du`` (axes,) of tick ``tick``, None when it did not saturate."""
        return self._du.get(tick)

    def with_own(self, tick: int, received: Mapping[int, FloatArray]
                 ) -> Mapping[int, FloatArray]:
        """``received`` plus the own ``du`` of tick ``tick`` (if any): a monitor step's
        saturation input; forgets the own ones up to ``tick``."""
        own = self._du.pop(tick, None)
        if self._du and min(self._du) < tick:
            for t in [t for t in self._du if t < tick]:
                del self._du[t]
        if own is None:
            return received
        return {**received, self.agent_id: own}


class AgentCore:
    def __init__(
        self,
        agent_id: int,
        swarm: SwarmConfig,
        vehicle: VehicleConfig,
        monitor: MonitorConfig,
        rate_hz: float,
        seed: int,
        monitor_lag: int = 0,
    ) -> None:
        if agent_id not in swarm.ids:
            raise ConfigError(f"agent id {agent_id} is not in 1..{swarm.agents}")
        self.agent_id = agent_id
        self.axes = swarm.axes
        self.tick = 0
        self.supervisor = Supervisor(agent_id, swarm, vehicle, monitor, rate_hz, monitor_lag)
        self.command = Command(agent_id, swarm, vehicle)
        self._sensor_std = float(vehicle.sensor_noise_m)
        self._sensor_rng = np.random.default_rng([seed, agent_id, SENSOR_STREAM])
        self.emulator = Emulator(
            vehicle,
            swarm.axes,
            rate_hz,
            initial_states(swarm, seed)[agent_id - 1],
            np.random.default_rng([seed, agent_id, PROCESS_STREAM]),
            gust_rng=np.random.default_rng([seed, agent_id, GUST_STREAM]),
        )
        self.believed = self._sense(self.emulator.state)

    @property
    def monitor_lag(self) -> int:
        """Ticks the monitor runs behind the control (0: same tick; realtime: see
        ``bridge.protocol.LaggedMonitor``)."""
        return self.supervisor.monitor_lag

    @property
    def truth(self) -> FloatArray:
        return self.emulator.state.copy()

    def _sense(self, truth: FloatArray) -> FloatArray:
        sensed = truth.copy()
        if self._sensor_std > 0:
            sensed[0::2] += self._sensor_std * self._sensor_rng.standard_normal(self.axes)
        return sensed.astype(np.float32).astype(np.float64)

    def control(self, neighbour_states: Mapping[int, FloatArray]) -> FloatArray:
        """Consensus input (axes,) on the current graph, or station keeping once removed
        (:class:`Command`; notes its saturation ``du``)."""
        return self.command(self.tick, self.believed, neighbour_states, self.supervisor)

    def saturation_of(self, tick: int) -> FloatArray | None:
        """Own saturation ``du`` (axes,) of tick ``tick`` (to broadcast the next tick),
        None when that command did not saturate."""
        return self.command.saturation_of(tick)

    def step(self, inputs: TickInputs) -> TickOutputs:
        """One tick (:meth:`steps`, the bank stepped here)."""
        return drive(self.steps(inputs))

    def steps(self, inputs: TickInputs) -> Steps[TickOutputs]:
        """One tick, yielding its bank's step (:meth:`agents.supervisor.Supervisor.steps`)."""
        if inputs.tick != self.tick:
            raise ConfigError(
                f"agent {self.agent_id}: expected tick {self.tick}, got {inputs.tick}"
            )
        out: SupervisorOutput | None
        if not self.monitor_lag:
            saturation = self.command.with_own(self.tick - 1, inputs.saturation)
            out = yield from self.supervisor.steps(
                self.tick,
                self.believed,
                inputs.neighbour_states,
                inputs.fresh,
                inputs.neighbour_reports,
                inputs.accusations,
                saturation=saturation or None,
            )
        elif inputs.monitor is not None:
            mon = inputs.monitor
            out = yield from monitor_steps(self.supervisor, mon,
                                           self.command.with_own(mon.tick - 1, mon.saturation))
        else:
            out = None
        u = self.control(inputs.neighbour_states)
        truth = self.emulator.step(u, inputs.disturbance)
        self.believed = self._sense(truth)
        self.tick += 1
        return TickOutputs(out, u, truth, self.believed.copy())


def step_monitor(supervisor: Supervisor, mon: MonitorInputs,
                 saturation: Mapping[int, FloatArray] | None = None) -> SupervisorOutput:
    """One lagged supervisor step (live agents and replay); ``saturation``: the step's
    saturation input with the own ``du`` (:meth:`Command.with_own`; default
    ``mon.saturation``)."""
    return drive(monitor_steps(supervisor, mon, saturation))


def monitor_steps(supervisor: Supervisor, mon: MonitorInputs,
                  saturation: Mapping[int, FloatArray] | None = None
                  ) -> Steps[SupervisorOutput]:
    """:func:`step_monitor`, yielding its bank's step."""
    saturation = mon.saturation if saturation is None else saturation
    return (yield from supervisor.steps(
        mon.tick,
        mon.own_state,
        mon.neighbour_states,
        mon.fresh,
        mon.neighbour_reports,
        mon.accusations,
        mon.corrections,
        mon.uncorrected,
        mon.held,
        saturation or None,
        mon.behind,
    ))
