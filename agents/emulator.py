"""Vehicle emulator: exact ZOH step of one agent's second-order dynamics (SPEC §2).

Per tick: ``x[t+1] = Ad x[t] + Bd (u + d + a_noise)`` where the acceleration command
``u`` and the node-attack disturbance ``d = b_f f`` (paper eq. for the node attack)
are held over the tick, and the process noise ``a_noise ~ N(0, sigma^2 I)`` is a
piecewise-constant random acceleration held over the tick. With that noise model
the discretisation is exact: its covariance in the discrete model is
``sigma^2 Bd Bd^T`` (what :mod:`agents.noise` gives the monitors).
Pure: no clock; the random generator is owned by the object (seed it).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.config import VehicleConfig
from agents.errors import ConfigError
from agents.model import agent_discrete

FloatArray = NDArray[np.float64]


class Emulator:
    """One agent's point-mass dynamics.

    Parameters
    ----------
    vehicle : VehicleConfig
    axes : int  (d = 2 or 3)
    rate_hz : float  control rate; one :meth:`step` is one tick.
    state0 : (2 d,) initial state ``[p_x, v_x, p_y, v_y(, p_z, v_z)]``.
    rng : numpy Generator for the process noise (only drawn when ``process_noise > 0``).
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        axes: int,
        rate_hz: float,
        state0: FloatArray,
        rng: np.random.Generator,
    ) -> None:
        self.axes = axes
        self.ad, self.bd = agent_discrete(vehicle, axes, rate_hz)
        state = np.asarray(state0, dtype=float).copy()
        if state.shape != (2 * axes,):
            raise ConfigError(f"state0 must have shape ({2 * axes},), got {state.shape}")
        self.state: FloatArray = state
        self.noise_std = float(vehicle.process_noise)
        self.rng = rng

    def step(self, u: FloatArray, disturbance: FloatArray | None = None) -> FloatArray:
        """Advance one tick with acceleration ``u`` (axes,) and optional disturbance (axes,).

        Returns the new state (a copy of ``self.state``).
        """
        acc = np.asarray(u, dtype=float).reshape(self.axes).copy()
        if disturbance is not None:
            acc += np.asarray(disturbance, dtype=float).reshape(self.axes)
        if self.noise_std > 0:
            acc += self.noise_std * self.rng.standard_normal(self.axes)
        self.state = self.ad @ self.state + self.bd @ acc
        return self.state.copy()
