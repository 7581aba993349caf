"""Exact model of held data and saturation: what an agent's control did that the model
does not say (late neighbour states; a command beyond ``max_accel``).

A realtime agent whose neighbour's tick-t state is late steps on the newest older one:
it applies ``u_used = consensus(used states)`` where the observers' model has
``u_model = consensus(states of tick t)``. Its next state therefore leaves every model by
``Bd1 du`` with ``du = u_used - u_model`` (about 800 times the float32 floor at 0.1 m/s).
Once the late states arrive, ``du`` is known exactly: the agent broadcasts it
(``MAVGUARD_HELD``) and every monitor adds ``Bd1 du`` to its prediction of that agent
(:meth:`agents.bank.Bank.step`), so held data need no filter restart
(docs/design.md, "Held data").

Saturation (:class:`SaturationCheck`): an agent whose command ``u`` exceeds
``[vehicle] max_accel`` flies ``sat(u)``; it broadcasts ``du = sat(u) - u``
(``MAVGUARD_SATURATION``, ``agents.core.Command``) and the monitors add ``Bd1 du`` as for
held data. A receiver admits a neighbour's ``du`` only if it is what saturation can do:
the vehicle then applied exactly ``a = -max_accel du / |du|``, which must agree with the
acceleration the sender's own two broadcasts show (docs/detection.md, "Saturation").

Pure and deterministic; the live runtime and replay both drive it with the same inputs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.chi2 import inverse_survival
from agents.config import SwarmConfig, VehicleConfig
from agents.formation import consensus_input, gain_matrix, offset_state, swarm_offsets
from agents.model import axis_discrete
from agents.noise import noise_model
from agents.onset import OnsetTracker

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Held:
    believed: FloatArray
    used: dict[int, FloatArray]
    held: tuple[int, ...]


class HeldLedger:
    """One agent's ticks controlled on held data, until their ``du`` is known.

    Parameters
    ----------
    agent_id : int
    swarm, vehicle : the configuration the control law (``agents.core``) runs with.
    """

    def __init__(self, agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig) -> None:
        self.agent_id = agent_id
        self._gain = gain_matrix(vehicle, swarm.axes)
        offsets = swarm_offsets(swarm)
        self._h = {j: offset_state(offsets[j - 1]) for j in swarm.ids}
        self._pending: dict[int, _Held] = {}
        self._resolved: dict[int, FloatArray] = {}

    @property
    def pending(self) -> tuple[int, ...]:
        """Ticks controlled on held data whose ``du`` is not known yet."""
        return tuple(sorted(self._pending))

    def controlled(
        self,
        tick: int,
        believed: FloatArray,
        used: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        neighbours: Iterable[int],
    ) -> None:
        """Note tick ``tick``'s control: own ``believed`` (n,), the neighbour states it
        ``used`` (id -> (n,), newest received) and which of them were ``fresh``."""
        nbrs = tuple(neighbours)
        held = tuple(j for j in nbrs if not fresh.get(j, False))
        if held:
            self._pending[tick] = _Held(
                np.array(believed, dtype=float),
                {j: np.asarray(used[j], dtype=float) for j in nbrs if j in used},
                held,
            )

    def expire(
        self, before: int, state_at: Callable[[int, int], FloatArray | None] | None = None
    ) -> list[tuple[int, tuple[int, ...]]]:
        """Give up on the pending ticks before ``before`` (their ``du`` would reach the
        other monitors too late); returns ``(tick, neighbours)`` sorted by tick, the
        neighbours being those whose state of that tick is still not in (all held ones
        without ``state_at``). They are uncorrected: the agent flags them instead."""
        gone = sorted(t for t in self._pending if t < before)
        out = []
        for t in gone:
            held = self._pending.pop(t).held
            late = held if state_at is None else tuple(
                j for j in held if state_at(j, t) is None)
            out.append((t, late or held))
        return out

    def resolve(
        self, state_at: Callable[[int, int], FloatArray | None]
    ) -> list[tuple[int, FloatArray]]:
        """Compute ``du`` of every pending tick whose late states are all in.

        ``state_at(sender, tick)`` gives a neighbour's state stamped ``tick`` or None.
        Returns the newly known ``(tick, du (axes,))``, zero ``du`` left out (the held
        value equalled the fresh one).
        """
        out: list[tuple[int, FloatArray]] = []
        for t in sorted(self._pending):
            entry = self._pending[t]
            exact = dict(entry.used)
            for j in entry.held:
                value = state_at(j, t)
                if value is None:
                    break
                exact[j] = np.asarray(value, dtype=float)
            else:
                del self._pending[t]
                me = self._h[self.agent_id]
                du = consensus_input(self._gain, entry.believed, me, entry.used, self._h)
                du = du - consensus_input(self._gain, entry.believed, me, exact, self._h)
                if np.any(du != 0.0):
                    self._resolved[t] = du
                    out.append((t, du))
        return out

    def take(self, tick: int) -> FloatArray | None:
        """Own ``du`` of tick ``tick`` (None: not held, or not resolved in time); forgets
        it and anything older."""
        for t in [t for t in self._resolved if t < tick]:
            del self._resolved[t]
        return self._resolved.pop(tick, None)


MAX_REJECTIONS_KEPT = 256
"""Rejected saturation ``du`` kept in :attr:`SaturationCheck.rejections` (the count goes on)."""


class SaturationCheck:
    """What one monitor accepts of the others' saturation ``du`` (``MAVGUARD_SATURATION``).

    A ``du != 0`` of sender j for tick t says: j's command exceeded ``max_accel`` and its
    vehicle applied ``a = -max_accel du / |du|`` (``sat`` keeps the direction, so
    ``du = sat(u) - u`` points against ``u`` and ``sat(u)`` has norm ``max_accel``). Where
    the receiver holds j's fresh states of t and t+1 (j is its neighbour), the velocity rows
    ``v[t+1] = Ad1[1] x[t] + Bd1[1] a_obs`` give the acceleration j really flew, ``a_obs``;
    ``du`` is admitted iff ``|a_obs - a| <= sqrt(q) sigma + |wind|``, ``q`` the chi-square
    (axes) quantile at ``false_alarm_probability``, ``sigma^2`` the per-axis variance of
    ``a_obs - a`` under the model (the declared process noise, the gusts' marginal
    variance ``gust_std^2``, the float32 rounding of both velocities, the sensor noise
    through ``Ad1[1, 0]``), ``|wind|`` the
    declared steady wind (the model's acceleration has none). Otherwise (j is not a
    neighbour, or a state missing) ``du`` is admitted if finite and saturation is declared
    at all, and an isolation of a neighbour of that sender needs that neighbour's
    corroboration for a while (:meth:`unverified_near`). Without ``max_accel`` every
    ``du`` is rejected (no honest agent sends one).

    What a liar gains: to hide a disturbance ``d`` on its own vehicle it must claim
    ``u_model + du = sat(u) + d``; passing the check needs that to be ``a``, i.e. ``d``
    within the tolerance (docs/detection.md, "Saturation", the residual risk).

    Parameters
    ----------
    agent_id : int  the receiver (its own ``du`` is trusted).
    swarm, vehicle : the configuration (the model's ``alpha``/``beta``, ``max_accel``,
        the noise levels, the declared environment).
    rate_hz : float.  false_alarm_probability : float  per check.
    """

    def __init__(self, agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig,
                 rate_hz: float, false_alarm_probability: float) -> None:
        self.agent_id = agent_id
        self.max_accel = vehicle.max_accel
        self.axes = swarm.axes
        ad1, bd1 = axis_discrete(vehicle, rate_hz)
        self._vrow = ad1[1].copy()  # (2,)  velocity row of Ad1
        self._bv = float(bd1[1, 0])
        noise = noise_model(swarm, vehicle)
        # one tick's acceleration: the process noise and the gust's marginal variance (the
        # white bound of agents.noise is for window sums; one tick sees gust_std itself)
        var = (noise.accel_var + vehicle.environment.gust_std**2
               + noise.vel_var * (1.0 + ad1[1, 1] ** 2) / self._bv**2
               + ad1[1, 0] ** 2 * noise.pos_var / self._bv**2)
        wind = float(np.linalg.norm(vehicle.environment.wind_accel[: swarm.axes]))
        self.radius = math.sqrt(inverse_survival(swarm.axes, false_alarm_probability) * var)
        self.radius += wind
        """Largest admitted ``|a_obs - a|`` (m/s^2)."""
        self._last: dict[int, FloatArray] = {}
        self.accepted = 0
        self._unchecked: dict[int, int] = {}
        """Sender -> the last monitor tick that admitted a ``du`` of it without a check
        (:meth:`unverified_near`)."""
        self.rejected = 0
        self.rejections: list[tuple[int, int, str]] = []
        """(tick of the ``du``, sender, reason) of the first :data:`MAX_REJECTIONS_KEPT`."""

    @property
    def active(self) -> bool:
        """Whether saturation is declared (the check keeps the neighbours' states)."""
        return self.max_accel is not None

    def corrections(self, tick: int, saturation: Mapping[int, FloatArray] | None,
                    neighbour_states: Mapping[int, FloatArray], fresh: Mapping[int, bool],
                    corrections: Mapping[int, FloatArray] | None
                    ) -> Mapping[int, FloatArray] | None:
        """A monitor step's corrections: the held-data ``corrections`` plus the admitted
        ``saturation`` (:meth:`admit`; both are ``Bd1 du`` on that node's prediction);
        notes the step's states (:meth:`remember`)."""
        admitted = self.admit(tick, saturation, neighbour_states, fresh) if saturation else {}
        self.remember(neighbour_states, fresh)
        if not admitted:
            return corrections
        merged = dict(corrections) if corrections else {}
        for j, du in admitted.items():
            merged[j] = merged[j] + du if j in merged else du
        return merged

    def admit(self, tick: int, received: Mapping[int, FloatArray],
              neighbour_states: Mapping[int, FloatArray], fresh: Mapping[int, bool]
              ) -> dict[int, FloatArray]:
        """The admitted part of ``received`` (sender -> ``du`` of tick ``tick - 1``) at the
        monitor step of tick ``tick`` (``neighbour_states``, ``fresh``: that step's, checked
        against the previous step's, :meth:`remember`); each rejection is counted and
        logged."""
        out: dict[int, FloatArray] = {}
        for j, du in received.items():
            if j == self.agent_id:
                out[j] = du
                continue
            reason = self._refuse(j, np.asarray(du, dtype=float), neighbour_states, fresh)
            if reason is None:
                self.accepted += 1
                out[j] = du
                if j not in self._last or j not in neighbour_states:
                    self._unchecked[j] = tick
            else:
                self.rejected += 1
                if len(self.rejections) < MAX_REJECTIONS_KEPT:
                    self.rejections.append((tick - 1, j, reason))
                    log.warning("UAV-%d: saturation du of UAV-%d for tick %d rejected: %s",
                                self.agent_id, j, tick - 1, reason)
        return out

    def unverified_near(self, nodes: Iterable[int], tick: int, onsets: OnsetTracker) -> bool:
        """Whether one of ``nodes`` (the neighbours of a suspect k) had a ``du`` admitted
        without a check since ``onsets.quiet_ticks`` before the current anomaly began (or
        before ``tick``). A forged ``du`` of a node two hops away moves this monitor's model
        of it, and the error shows at k, the neighbour between them, as an isolation of k
        (measured: UAV-2 forging 5 m/s^2 made UAV-4 and UAV-6 name the honest UAV-3 and
        UAV-1 on the hexagon) and lingers after the forgery stops; k's neighbours check
        the ``du`` and see nothing. The isolation then needs k's corroboration (k's own
        report shows the anomaly, as after a filter restart; else an ``outside`` alarm)."""
        if not self._unchecked:
            return False
        start = onsets.own.start
        since = (tick if start is None else start) - onsets.quiet_ticks
        return any(self._unchecked.get(j, -(10**9)) >= since for j in nodes)

    def remember(self, neighbour_states: Mapping[int, FloatArray],
                 fresh: Mapping[int, bool]) -> None:
        """Note the fresh neighbour states of this step (the next step checks against
        them); a neighbour not fresh now has no previous state then."""
        if self.max_accel is None:
            return
        last = self._last
        for j, state in neighbour_states.items():
            if fresh.get(j, True):
                last[j] = state
            else:
                last.pop(j, None)
        for j in [j for j in last if j not in neighbour_states]:
            del last[j]

    def _refuse(self, sender: int, du: FloatArray,
                neighbour_states: Mapping[int, FloatArray], fresh: Mapping[int, bool]
                ) -> str | None:
        """Why ``du`` of ``sender`` is not admitted (None: it is)."""
        if self.max_accel is None:
            return "no max_accel declared"
        if du.shape != (self.axes,) or not np.all(np.isfinite(du)):
            return "malformed"
        norm = float(np.linalg.norm(du))
        if norm == 0.0:
            return "zero"
        before = self._last.get(sender)
        after = neighbour_states.get(sender)
        if before is None or after is None or not fresh.get(sender, True):
            return None  # nothing to check it against: bounded by the model alone
        claimed = -self.max_accel * du / norm
        x0 = np.asarray(before, dtype=float).reshape(self.axes, 2)
        v1 = np.asarray(after, dtype=float).reshape(self.axes, 2)[:, 1]
        observed = (v1 - x0 @ self._vrow) / self._bv
        miss = float(np.linalg.norm(observed - claimed))
        if miss > self.radius:
            return (f"the applied acceleration it implies is {miss:.3g} m/s^2 from the one "
                    f"its broadcasts show (at most {self.radius:.3g})")
        return None
