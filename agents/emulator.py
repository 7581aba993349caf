"""Vehicle emulator: exact ZOH step of one agent's second-order dynamics (SPEC §2, §6).

Per tick and axis, with ``Ad``, ``Bd`` the exact ZOH matrices of the *emulated* dynamics
(``true_alpha``/``true_beta``, default the model's ``alpha``/``beta``)::

    x[t+1] = Ad x[t] + Bd (sat(u) + d + w + a_noise) + (gust terms, below)

* ``u`` — the acceleration command, held over the tick; ``sat`` limits its norm over the
  axes to ``max_accel`` (direction kept: a tilt limit), when given;
* ``d = b_f f`` — the node-attack disturbance (paper), held over the tick;
* ``w`` — the steady wind ``[environment] wind_accel`` (the first ``axes`` components),
  constant, so exactly held;
* ``a_noise ~ N(0, sigma^2 I)`` — the process noise, a piecewise-constant random
  acceleration held over the tick: its discrete covariance is ``sigma^2 Bd Bd^T``
  exactly (what :mod:`agents.noise` gives the monitors).

The deterministic parts are therefore exact (no approximation beyond rounding).

Gusts (``gust_std`` > 0) are a first-order Gauss-Markov acceleration per axis and vehicle,
``dg = -g / tau dt + sqrt(2 std^2 / tau) dW``, stationary with std ``gust_std``. They vary
*within* a tick, so they are not held: each axis carries the augmented state
``[p, v, g]`` with continuous matrix ``M = [[0, 1, 0], [alpha, beta, 1], [0, 0, -1/tau]]``,
discretised exactly (``expm(M T)`` for the mean, Van Loan's method for the covariance
``Qd`` of the integrated white noise), and one correlated sample ``~ N(0, Qd)`` is drawn
per axis and tick. The sampled process is exact in distribution at the ticks: ``g`` keeps
std ``gust_std`` and correlation ``exp(-T / tau)`` per tick, and its effect on ``p`` and
``v`` over the tick is included. The initial gust is drawn from the stationary law.

Pure: no clock; the random generators are owned by the object (seed them).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.config import EnvironmentConfig, VehicleConfig
from agents.errors import ConfigError
from agents.model import agent_discrete, axis_continuous, expm

FloatArray = NDArray[np.float64]


class Emulator:
    """One agent's point-mass dynamics.

    Parameters
    ----------
    vehicle : VehicleConfig
        Its ``emulated`` dynamics, ``max_accel``, ``process_noise`` and ``environment``
        are used.
    axes : int  (d = 2 or 3)
    rate_hz : float  control rate; one :meth:`step` is one tick.
    state0 : (2 d,) initial state ``[p_x, v_x, p_y, v_y(, p_z, v_z)]``.
    rng : numpy Generator for the process noise (only drawn when ``process_noise > 0``).
    gust_rng : numpy Generator for the gusts (only drawn when ``gust_std > 0``);
        None: ``rng``.
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        axes: int,
        rate_hz: float,
        state0: FloatArray,
        rng: np.random.Generator,
        gust_rng: np.random.Generator | None = None,
    ) -> None:
        self.axes = axes
        emulated = vehicle.emulated
        self.ad, self.bd = agent_discrete(emulated, axes, rate_hz)
        state = np.asarray(state0, dtype=float).copy()
        if state.shape != (2 * axes,):
            raise ConfigError(f"state0 must have shape ({2 * axes},), got {state.shape}")
        self.state: FloatArray = state
        self.noise_std = float(vehicle.process_noise)
        self.max_accel = vehicle.max_accel
        self.rng = rng
        env = vehicle.environment
        wind = np.asarray(env.wind_accel[:axes], dtype=float)
        self.wind: FloatArray | None = wind if wind.any() else None
        self.gusts: GustModel | None = None
        self.gust: FloatArray = np.zeros(axes)
        if env.gust_std > 0:
            self.gusts = gust_model(emulated, env, rate_hz)
            self._gust_rng = gust_rng if gust_rng is not None else rng
            self.gust = env.gust_std * self._gust_rng.standard_normal(axes)

    def saturate(self, u: FloatArray) -> FloatArray:
        """``u`` with its norm limited to ``max_accel`` (unchanged without a limit)."""
        return saturate(u, self.max_accel)

    def step(self, u: FloatArray, disturbance: FloatArray | None = None) -> FloatArray:
        """Advance one tick with acceleration ``u`` (axes,) and optional disturbance (axes,).

        Returns the new state (a copy of ``self.state``).
        """
        acc = self.saturate(np.asarray(u, dtype=float).reshape(self.axes)).copy()
        if disturbance is not None:
            acc += np.asarray(disturbance, dtype=float).reshape(self.axes)
        if self.wind is not None:
            acc += self.wind
        if self.noise_std > 0:
            acc += self.noise_std * self.rng.standard_normal(self.axes)
        state = self.ad @ self.state + self.bd @ acc
        if self.gusts is not None:
            state = state + self._gust_step()
        self.state = state
        return self.state.copy()

    def _gust_step(self) -> FloatArray:
        """The gusts' contribution to ``x[t+1]`` (n,); advances ``self.gust``."""
        model = self.gusts
        assert model is not None
        sample = self._gust_rng.standard_normal((self.axes, 3)) @ model.noise_root.T
        out = np.empty(2 * self.axes)
        for axis in range(self.axes):
            out[2 * axis:2 * axis + 2] = model.gust_to_state * self.gust[axis] + sample[axis, :2]
        self.gust = model.decay * self.gust + sample[:, 2]
        return out


def saturate(u: FloatArray, max_accel: float | None) -> FloatArray:
    """``u`` (axes,) with its norm limited to ``max_accel`` (direction kept; ``u`` itself
    without a limit or below it). The one rule: the emulator applies it, and the agent's
    broadcast ``du = saturate(u) - u`` (``agents.core.Command``) is computed with it."""
    if max_accel is None:
        return u
    norm = float(np.linalg.norm(u))
    return u * (max_accel / norm) if norm > max_accel else u


class GustModel:
    """Exact discretisation of one axis's ``[p, v, g]`` gust block (see the module text).

    Attributes
    ----------
    gust_to_state : (2,)  effect of the gust at tick t on ``[p, v]`` at t+1 (mean).
    decay : float  ``exp(-T / tau)``.
    covariance : (3, 3)  ``Qd`` of ``[p, v, g]`` from the white noise over one tick.
    noise_root : (3, 3)  ``L`` with ``L L^T = Qd`` (symmetric square root).
    """

    def __init__(self, gust_to_state: FloatArray, decay: float, covariance: FloatArray) -> None:
        self.gust_to_state = gust_to_state
        self.decay = decay
        self.covariance = covariance
        self.stationary_var = covariance[2, 2] / (1.0 - decay**2)
        """The gust's stationary variance (``gust_std^2``)."""
        values, vectors = np.linalg.eigh(covariance)
        self.noise_root: FloatArray = vectors * np.sqrt(np.clip(values, 0.0, None))


def gust_model(vehicle: VehicleConfig, env: EnvironmentConfig, rate_hz: float) -> GustModel:
    """:class:`GustModel` of ``vehicle``'s dynamics (its ``alpha``/``beta`` as given: pass
    the emulated record) at ``rate_hz``."""
    period = 1.0 / rate_hz
    a1, b1 = axis_continuous(vehicle)
    m = np.zeros((3, 3))
    m[:2, :2] = a1
    m[:2, 2] = b1[:, 0]
    m[2, 2] = -1.0 / env.gust_tau_s
    q = np.zeros((3, 3))
    q[2, 2] = 2.0 * env.gust_std**2 / env.gust_tau_s
    van_loan = np.zeros((6, 6))
    van_loan[:3, :3] = -m
    van_loan[:3, 3:] = q
    van_loan[3:, 3:] = m.T
    big = expm(van_loan * period)
    phi = big[3:, 3:].T
    cov = phi @ big[:3, 3:]
    cov = 0.5 * (cov + cov.T)
    return GustModel(phi[:2, 2].copy(), float(phi[2, 2]), cov)


def emulator_summary(vehicle: VehicleConfig) -> dict[str, object]:
    """What the emulators fly beyond the monitors' model (``mavguard check``), JSON-ready:
    wind, gusts, the acceleration limit and the true ``alpha``/``beta``; ``model_only`` is
    true when the emulator flies exactly the monitors' model."""
    env = vehicle.environment
    emulated = vehicle.emulated
    return {
        "wind_accel": list(env.wind_accel),
        "gust_std": env.gust_std,
        "gust_tau_s": env.gust_tau_s,
        "max_accel": vehicle.max_accel,
        "true_alpha": emulated.alpha,
        "true_beta": emulated.beta,
        "model_only": (env == EnvironmentConfig() and vehicle.max_accel is None
                       and emulated == vehicle),
    }
