"""Declared gusts are filter states (one Gauss-Markov acceleration per node, the emulator's
exact law), not a white bound on the process noise: a node attack stands out of them."""

from __future__ import annotations

import numpy as np
import pytest

from agents import riccati
from agents.config import EnvironmentConfig, MonitorConfig, SwarmConfig, VehicleConfig
from agents.emulator import gust_model
from agents.formation import swarm_graph
from agents.monitor import design_bank
from tools.battery import RunSpec
from tools.bench.realism import condition_battery, run
from tools.scenario import scenario_from_dict

RATE = 50


def test_the_filters_carry_one_gust_per_node_with_the_emulators_law() -> None:
    env = EnvironmentConfig(gust_std=0.1, gust_tau_s=2.0)
    vehicle = VehicleConfig(process_noise=0.05, environment=env)
    swarm = SwarmConfig()
    n = swarm.agents
    design = design_bank(1, swarm_graph(swarm), swarm, vehicle, MonitorConfig(), RATE)
    fd = design.filters
    gm = gust_model(vehicle, env, RATE)
    # 2N node rows, the common-mode state (on with gusts), then one gust per node
    assert fd.extra_states == 1 + n and fd.phi.shape == (3 * n + 1, 3 * n + 1)
    for p in range(n):
        g = 2 * n + 1 + p
        assert fd.phi[g, g] == gm.decay
        assert np.array_equal(fd.phi[2 * p:2 * p + 2, g], gm.gust_to_state)
        # a node's rows take its own gust only
        assert np.flatnonzero(fd.phi[2 * p:2 * p + 2, 2 * n + 1:].any(axis=0)).tolist() == [p]
    assert gm.stationary_var == pytest.approx(0.1**2)
    # the white bound is not in the process noise any more: the gusts are modelled
    assert fd.noise.accel_var == pytest.approx(0.05**2)
    assert design.w.shape[0] == 3 * n + 1 and not design.w[2 * n:].any()


@pytest.mark.slow
@pytest.mark.inprocess
def test_an_intermittent_node_attack_is_isolated_in_gusts_without_false_alarms() -> None:
    """The realism bench's gust condition (noise 0.05 m/s^2 / 0.01 m, gusts 0.1 m/s^2,
    tau 2 s): an attack-free 20 s flight of each swarm raises nothing, and the intermittent
    node attack of 0.5 m/s^2 (0.2 s on, 0.8 s off) on the hexagon's first target is
    isolated within 1.5 s. With the white bound it was not even detected (0/6, 0/8)."""
    battery = condition_battery("gusts", 1, 20.0, ["node/intermittent"])
    free = [s for s in battery.runs if s.kind == "free"]
    attacked = next(s for s in battery.runs if s.kind != "free")
    for spec in free:
        out = run(spec)
        assert out["false_alarms"] == 0 and not out["free_named"], out
    out = run(attacked)
    assert out["isolated"] and not out["honest_named"], out
    assert out["isolation_latency_s"] <= 1.5, out


def _bias_runs(swarm: str) -> list[RunSpec]:
    """The realism bench's constant bias of 0.02 m (2 sigma of the sensor noise) in gusts
    0.1 m/s^2, tau 2 s, at the noisy level: one run per target of ``swarm``."""
    battery = condition_battery("gusts", 1, 10.0, ["bias"])
    return [s for s in battery.runs if s.kind != "free" and s.swarm_label == swarm]


def test_a_gust_designs_gain_sequence_runs_until_s_settles_in_its_own_metric() -> None:
    """The stopping test of the Riccati sequence measures the change of S relative to S in
    every direction (``agents.riccati.batch``, ``whitened``). Relative to S's largest entry
    (the common-mode state's velocities: (0.02 m/s)^2, ~400 times the differential
    velocities the gust states make informative) it stopped the 8/circulant:1,2 design at
    tick 51 with S still changing by 4e-4 a tick in another direction; the gain held from
    there let the biased node's gust state take up its bias (docs/detection.md)."""
    spec = _bias_runs("8/circulant:1,2")[0]
    sc = scenario_from_dict(spec.scenario)
    fd = design_bank(1, swarm_graph(sc.swarm), sc.swarm, sc.vehicle, sc.monitor,
                     sc.rate_hz).filters
    assert fd.converged
    s = np.linalg.inv(fd.sinv_table[-2:])
    change = np.abs(fd.sinv_table[-2] @ (s[1] - s[0])).sum(axis=2).max()
    assert change < riccati.COV_TOL, change
    assert fd.warmup_ticks / sc.rate_hz <= 0.5  # the monitors are still ready within 0.5 s


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_bias_of_two_sensor_sigmas_is_isolated_in_gusts() -> None:
    """8/circulant:1,2, gusts 0.1 m/s^2 (tau 2 s), noise 0.05 m/s^2 / 0.01 m: the constant
    bias of 0.02 m on UAV-1 from 2 s, not detected at all before the fix (the gust state of
    UAV-1 took up the bias in every filter that measures it), is isolated by every
    neighbour within 1 s, nobody else named."""
    spec = next(s for s in _bias_runs("8/circulant:1,2") if s.target == 1)
    out = run(spec)
    assert out["isolated"] and not out["honest_named"] and out["false_alarms"] == 0, out
    assert out["isolation_latency_s"] <= 1.0, out


@pytest.mark.slow
@pytest.mark.inprocess
def test_an_attacked_node_does_not_name_a_neighbour_from_one_filter_a_tick_ahead() -> None:
    """Hexagon, gusts, the intermittent node attack on UAV-5 (the bench's seed): on the
    first tick of the first pulse UAV-5's filter decoupled from UAV-6 crosses its one-shot
    threshold (60.9 against 58.3) while the one decoupled from UAV-4 is just below it
    (38.1, p = 7e-6) with its variance CUSUM just below h/2. Taken for decoupled, that
    filter made UAV-5 name UAV-4, and UAV-6 then discarded UAV-5 for the whole attack. A
    one-shot statistic above its quantile at p ** UNDECIDED_FRACTION is undecided, as a
    sequential one above h/2 is: every neighbour isolates UAV-5."""
    battery = condition_battery("gusts", 1, 10.0, ["node/intermittent"])
    spec = next(s for s in battery.runs
                if s.kind != "free" and s.swarm_label == "6/cycle" and s.target == 5)
    out = run(spec)
    assert out["isolated"] and not out["honest_named"] and out["false_alarms"] == 0, out
    assert out["isolation_latency_s"] <= 1.5, out
