"""One agent's step function: emulator + formation controller + :class:`Supervisor`.

Per tick k (docs/design.md, per-tick protocol): the runtime broadcasts ``believed`` (the
float32-rounded sensed state of tick k), collects the neighbour states of tick k and
calls :meth:`AgentCore.step`. The core runs the supervisor on the tick-k data, computes
the consensus input from its own believed state and the neighbour states it was given
(the values used this tick), advances the emulator to k+1 and senses the new state.

A removed agent (itself the removed node) leaves the formation and holds the position it
believed at the removal tick: ``u = K_i (x_b - [p_hold, 0])`` with no neighbour term.
Deterministic for a seed: sensor noise from ``default_rng([seed, agent_id, 1])``, process
noise from ``default_rng([seed, agent_id, 2])``, gusts from ``default_rng([seed, agent_id, 3])``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.emulator import Emulator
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
    """

    tick: int
    neighbour_states: Mapping[int, FloatArray] = field(default_factory=dict)
    fresh: Mapping[int, bool] = field(default_factory=dict)
    neighbour_reports: Mapping[int, Report] = field(default_factory=dict)
    accusations: Sequence[Accusation] = ()
    disturbance: FloatArray | None = None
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


@dataclass(frozen=True)
class TickOutputs:
    """``u`` (axes,) applied over the tick; ``truth`` and ``believed`` (n,) of tick+1.
    ``supervisor_output`` is None when a lagged core had no monitor data to step on."""

    supervisor_output: SupervisorOutput | None
    u: FloatArray
    truth: FloatArray
    believed: FloatArray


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
        self._gain = gain_matrix(vehicle, swarm.axes)
        offsets = swarm_offsets(swarm)
        self._h = {j: offset_state(offsets[j - 1]) for j in swarm.ids}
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
        self._last_seen: dict[int, FloatArray] = {}
        self._hold: FloatArray | None = None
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
        """Consensus input (axes,) on the current graph, or station keeping once removed."""
        me = self.agent_id
        if self.supervisor.is_removed:
            if self._hold is None:
                self._hold = np.zeros_like(self.believed)
                self._hold[0::2] = self.believed[0::2]
            return self._gain @ (self.believed - self._hold)
        states: dict[int, FloatArray] = {}
        for j in self.supervisor.neighbours:
            val = neighbour_states.get(j)
            if val is not None:
                self._last_seen[j] = np.asarray(val, dtype=float)
            if j in self._last_seen:
                states[j] = self._last_seen[j]
        return consensus_input(self._gain, self.believed, self._h[me], states, self._h)

    def step(self, inputs: TickInputs) -> TickOutputs:
        if inputs.tick != self.tick:
            raise ConfigError(
                f"agent {self.agent_id}: expected tick {self.tick}, got {inputs.tick}"
            )
        out: SupervisorOutput | None
        if not self.monitor_lag:
            out = self.supervisor.step(
                self.tick,
                self.believed,
                inputs.neighbour_states,
                inputs.fresh,
                inputs.neighbour_reports,
                inputs.accusations,
            )
        elif inputs.monitor is not None:
            out = step_monitor(self.supervisor, inputs.monitor)
        else:
            out = None
        u = self.control(inputs.neighbour_states)
        truth = self.emulator.step(u, inputs.disturbance)
        self.believed = self._sense(truth)
        self.tick += 1
        return TickOutputs(out, u, truth, self.believed.copy())


def step_monitor(supervisor: Supervisor, mon: MonitorInputs) -> SupervisorOutput:
    """One lagged supervisor step (live agents and replay)."""
    return supervisor.step(
        mon.tick,
        mon.own_state,
        mon.neighbour_states,
        mon.fresh,
        mon.neighbour_reports,
        mon.accusations,
        mon.corrections,
        mon.uncorrected,
        mon.held,
    )
