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


def noise_model(swarm: SwarmConfig, vehicle: VehicleConfig) -> NoiseModel:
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
        accel_var=vehicle.process_noise**2,
        prior_pos_var=(2.0 * extent) ** 2,
        prior_vel_var=extent**2,
    )
