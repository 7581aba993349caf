"""The emulator's realism (SPEC §6): wind, Gauss-Markov gusts, saturation, model error.

Pure math, no process: the deterministic parts are checked against the exact ZOH step
written out by hand, the gust discretisation against its closed forms (double
integrator) and against long sampled runs (stationary std and per-tick correlation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from agents.config import EnvironmentConfig, MonitorConfig, SwarmConfig, VehicleConfig
from agents.core import AgentCore
from agents.emulator import Emulator, emulator_summary, gust_model
from agents.model import agent_discrete

RATE = 50.0
T = 1.0 / RATE
X0 = np.array([1.0, 0.5, -2.0, 0.0])


def emulator(seed: int = 0, **vehicle: Any) -> Emulator:
    return Emulator(VehicleConfig(**vehicle), 2, RATE, X0, np.random.default_rng(seed),
                    gust_rng=np.random.default_rng([seed, 9]))


def test_defaults_are_the_plain_exact_zoh_step() -> None:
    em = emulator()
    ad, bd = agent_discrete(VehicleConfig(), 2, RATE)
    x = X0.copy()
    for k in range(50):
        u = np.array([math.sin(k), math.cos(k)]) * 5.0
        x = ad @ x + bd @ u
        assert np.array_equal(em.step(u), x)  # bit for bit: nothing added by default


def test_steady_wind_is_an_exactly_held_acceleration_on_every_axis() -> None:
    wind = emulator(environment=EnvironmentConfig(wind_accel=(0.3, -0.1, 0.7)))
    plain = emulator()
    u = np.array([0.2, 0.4])
    for _ in range(100):
        a = wind.step(u)
        b = plain.step(u + np.array([0.3, -0.1]))  # z ignored in 2-D
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    # free fall in the wind from rest: p = w t^2 / 2 exactly at the ticks
    still = Emulator(VehicleConfig(environment=EnvironmentConfig(wind_accel=(0.3, 0.0, 0.0))),
                     2, RATE, np.zeros(4), np.random.default_rng(0))
    for _ in range(500):
        x = still.step(np.zeros(2))
    assert x[0] == pytest.approx(0.3 * 10.0**2 / 2, rel=1e-12)
    assert x[1] == pytest.approx(3.0, rel=1e-12)


def test_saturation_limits_the_norm_of_the_command_keeping_its_direction() -> None:
    sat = emulator(max_accel=3.0)
    plain = emulator()
    u = np.array([8.0, -6.0])  # norm 10
    assert np.allclose(sat.step(u), plain.step(u * 0.3))
    small = np.array([1.0, 2.0])  # below the limit: untouched
    assert np.array_equal(sat.step(small), plain.step(small))
    assert np.array_equal(sat.saturate(u), u * 0.3)


def test_true_alpha_beta_fly_other_dynamics_than_the_model() -> None:
    em = emulator(alpha=0.0, beta=0.0, true_alpha=-0.05, true_beta=-0.1)
    ad, bd = agent_discrete(VehicleConfig(alpha=-0.05, beta=-0.1), 2, RATE)
    assert np.array_equal(em.ad, ad) and np.array_equal(em.bd, bd)
    model, _ = agent_discrete(VehicleConfig(), 2, RATE)
    assert not np.allclose(em.ad, model)
    half = emulator(alpha=-0.2, true_beta=-0.1)  # only beta given: alpha stays the model's
    assert np.array_equal(half.ad, agent_discrete(VehicleConfig(alpha=-0.2, beta=-0.1), 2,
                                                  RATE)[0])


def test_gust_discretisation_matches_the_closed_forms() -> None:
    std, tau = 0.1, 2.0
    model = gust_model(VehicleConfig(), EnvironmentConfig(gust_std=std, gust_tau_s=tau), RATE)
    a = math.exp(-T / tau)
    assert model.decay == pytest.approx(a, rel=1e-12)
    # mean effect of g(t) over one tick on a double integrator
    v_gain = tau * (1 - a)
    p_gain = tau * T - tau**2 * (1 - a)
    np.testing.assert_allclose(model.gust_to_state, [p_gain, v_gain], rtol=1e-9)
    # the gust's own increment keeps it stationary: Var = std^2 (1 - a^2)
    assert model.covariance[2, 2] == pytest.approx(std**2 * (1 - a * a), rel=1e-9)
    np.testing.assert_allclose(model.noise_root @ model.noise_root.T, model.covariance,
                               rtol=1e-9, atol=1e-18)
    assert np.all(np.linalg.eigvalsh(model.covariance) > 0)


def test_sampled_gusts_are_stationary_with_the_stated_std_and_correlation() -> None:
    std, tau = 0.1, 2.0
    em = emulator(seed=4, environment=EnvironmentConfig(gust_std=std, gust_tau_s=tau))
    samples = []
    for _ in range(100_000):
        samples.append(em.gust.copy())
        em.step(np.zeros(2))
    g = np.array(samples)  # (ticks, axes)
    assert np.abs(g.std(axis=0) / std - 1).max() < 0.1  # ~ 200 correlation times
    lag1 = np.mean(g[1:] * g[:-1], axis=0) / g.var(axis=0)
    assert np.abs(lag1 - math.exp(-T / tau)).max() < 0.01


def test_gusts_are_seeded_and_per_vehicle() -> None:
    env = EnvironmentConfig(gust_std=0.1, gust_tau_s=2.0)
    swarm = SwarmConfig()
    vehicle = VehicleConfig(environment=env)

    def truth(agent: int, seed: int, vehicle: VehicleConfig = vehicle) -> np.ndarray:
        core = AgentCore(agent, swarm, vehicle, MonitorConfig(enabled=False), RATE, seed)
        for _ in range(100):
            core.emulator.step(np.zeros(2))
        return core.truth

    assert np.array_equal(truth(1, 3), truth(1, 3))
    still = truth(1, 3, VehicleConfig())  # same start and process noise: only the gusts
    assert np.abs(truth(1, 3) - still).max() > 1e-3
    g1 = AgentCore(1, swarm, vehicle, MonitorConfig(enabled=False), RATE, 3).emulator.gust
    g2 = AgentCore(2, swarm, vehicle, MonitorConfig(enabled=False), RATE, 3).emulator.gust
    assert not np.allclose(g1, g2)


def test_summary_says_what_the_emulator_flies_beyond_the_model() -> None:
    assert emulator_summary(VehicleConfig(alpha=-0.1))["model_only"] is True
    s = emulator_summary(VehicleConfig(max_accel=3.0, true_beta=-0.1,
                                       environment=EnvironmentConfig(wind_accel=(0.3, 0, 0))))
    assert s["model_only"] is False
    assert s["max_accel"] == 3.0 and s["true_beta"] == -0.1 and s["true_alpha"] == 0.0
