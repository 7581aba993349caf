"""Noise model of the believed / broadcast states, derived from the scenario (SPEC §2).

Every agent's believed state is ``float32(truth + sensor noise on positions)``; it is
used both for its own control and as its broadcast. Writing ``v = believed - truth``:

* positions: ``v_p = sensor noise + float32 rounding``,
* velocities: ``v_v = float32 rounding``.

The rounding error of a value of magnitude below ``B = 2^E`` is at most half an ulp,
with ``ulp <= B 2^-24``; modelled as uniform, its variance is ``ulp^2 / 12``. ``B`` is
the next power of two above twice the geometric extent of the scenario
(``max |h~_i| + initial_spread_m``; the factor 2 is the margin for transients,
overshoot and manoeuvres after a removal). Velocities are bounded by the same number
in m/s, which over-covers the slow formation flight. Over-covering the rounding makes
the chi-square test conservative (fewer false alarms, slightly less sensitive).

Process noise is a piecewise-constant random acceleration (std ``process_noise``)
held over each tick (see :mod:`agents.emulator`), so its discrete covariance is
``process_noise^2 Bd Bd^T`` exactly.

Gusts (``[environment] gust_std``, ``gust_tau_s``: a declared noise level, like
``process_noise``) are a first-order Gauss-Markov acceleration per vehicle, correlated
over ``a = exp(-T / tau)`` per tick. The filters keep a white acceleration noise and
take for it the gusts' spectral density at zero frequency, which bounds their density at
every frequency (``sigma^2 (1 - a^2) / |1 - a e^-jw|^2 <= sigma^2 (1 + a) / (1 - a)``):
``accel_var = process_noise^2 + gust_std^2 (1 + a) / (1 - a)``. Every linear function of
the gusts (a window sum of innovations included) then has a variance at most the
model's: conservative, at the price of the sensitivity to node attacks (0.1 m/s^2, tau 2
s at 50 Hz: a white std of 1.4 m/s^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.config import SwarmConfig, VehicleConfig
from agents.formation import swarm_offsets

FLOAT32_MANTISSA_BITS = 24


@dataclass(frozen=True)
class NoiseModel:
    """Per-axis noise of one agent's believed state (physical units).

    Attributes
    ----------
    magnitude_bound : float  ``B`` (m and m/s) the rounding model assumes.
    quant_var : float  ``(B 2^-24)^2 / 12``.
    pos_var : float  ``sensor_noise_m^2 + quant_var`` (m^2).
    vel_var : float  ``quant_var`` ((m/s)^2).
    accel_var : float  ``process_noise^2`` ((m/s^2)^2).
    prior_pos_var, prior_vel_var : float  prior of the states an observer does not measure.
    """

    magnitude_bound: float
    quant_var: float
    pos_var: float
    vel_var: float
    accel_var: float
    prior_pos_var: float
    prior_vel_var: float


def gust_accel_var(vehicle: VehicleConfig, rate_hz: float) -> float:
    """The white acceleration variance that bounds the declared gusts' spectral density
    (module docstring); 0 without gusts."""
    env = vehicle.environment
    if env.gust_std <= 0.0:
        return 0.0
    a = math.exp(-1.0 / (rate_hz * env.gust_tau_s))
    return env.gust_std**2 * (1.0 + a) / (1.0 - a)


def noise_model(swarm: SwarmConfig, vehicle: VehicleConfig,
                rate_hz: float | None = None) -> NoiseModel:
    """The noise model of the scenario; with ``rate_hz`` the declared gusts are in
    ``accel_var`` (:func:`gust_accel_var`), without it only ``process_noise``."""
    offsets = swarm_offsets(swarm)
    extent = float(np.max(np.linalg.norm(offsets, axis=1))) + swarm.initial_spread_m
    extent = max(extent, 0.5)
    bound = 2.0 ** math.ceil(math.log2(2.0 * extent))
    ulp = bound * 2.0**-FLOAT32_MANTISSA_BITS
    quant_var = ulp**2 / 12.0
    return NoiseModel(
        magnitude_bound=bound,
        quant_var=quant_var,
        pos_var=vehicle.sensor_noise_m**2 + quant_var,
        vel_var=quant_var,
        accel_var=vehicle.process_noise**2
        + (gust_accel_var(vehicle, rate_hz) if rate_hz is not None else 0.0),
        prior_pos_var=(2.0 * extent) ** 2,
        prior_vel_var=extent**2,
    )
