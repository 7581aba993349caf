"""Exact model of held data: what an agent's control did with late neighbour states.

A realtime agent whose neighbour's tick-t state is late steps on the newest older one:
it applies ``u_used = consensus(used states)`` where the observers' model has
``u_model = consensus(states of tick t)``. Its next state therefore leaves every model by
``Bd1 du`` with ``du = u_used - u_model`` (about 800 times the float32 floor at 0.1 m/s).
Once the late states arrive, ``du`` is known exactly: the agent broadcasts it
(``MAVGUARD_HELD``) and every monitor adds ``Bd1 du`` to its prediction of that agent
(:meth:`agents.bank.Bank.step`), so held data need no filter restart
(docs/design.md, "Held data").

Pure and deterministic; the live runtime and replay both drive it with the same inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.config import SwarmConfig, VehicleConfig
from agents.formation import consensus_input, gain_matrix, offset_state, swarm_offsets

FloatArray = NDArray[np.float64]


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
