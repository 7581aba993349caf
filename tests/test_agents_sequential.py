"""The sequential test (agents/sequential.py) and its place in the bank (agents/bank.py)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from agents.bank import Bank
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.formation import swarm_graph
from agents.monitor import design_bank
from agents.sequential import MixtureCusum, ScaleCusum, sequential_threshold, window_ticks

RATE = 50.0


def test_threshold_is_the_union_bound_of_the_stated_rate() -> None:
    h = sequential_threshold(12, RATE, 0.01)
    assert h == pytest.approx(math.log(12 * RATE * 3600 / 0.01))
    # twice the filters or a tenfold lower rate: ln 2, ln 10 higher
    assert sequential_threshold(24, RATE, 0.01) - h == pytest.approx(math.log(2))
    assert sequential_threshold(12, RATE, 0.001) - h == pytest.approx(math.log(10))
    assert window_ticks(1.0, RATE) == 50 and window_ticks(0.0, RATE) == 1
    with pytest.raises(ValueError):
        sequential_threshold(12, RATE, 0.0)


def _upcrossings(lam: np.ndarray, h: float) -> int:
    above = lam >= h
    return int(above[0]) + int(np.count_nonzero(above[1:] & ~above[:-1]))


def test_false_crossings_stay_below_the_ville_bound() -> None:
    """Under the model (white unit innovations) a start crosses h with probability
    <= e^-h, so the false crossings per tick are <= e^-h; at a low h there are enough of
    them to count (a wrong mixture penalty would give several times more)."""
    rng = np.random.default_rng(3)
    n, filters, dof, h = 20_000, 4, 8, 4.0
    cus = MixtureCusum(filters, dof, shift=1.0, window=50)
    lam = np.array([cus.update(rng.standard_normal((filters, dof))) for _ in range(n)])
    crossings = sum(_upcrossings(lam[:, f], h) for f in range(filters))
    assert 0 < crossings <= n * filters * math.exp(-h)


def test_a_mean_shift_is_found_near_the_lorden_delay() -> None:
    """A shift of Mahalanobis norm 1 from tick 200: found after about h / (1/2) ticks
    (Lorden's asymptotic delay), not before the shift."""
    rng = np.random.default_rng(5)
    dof, h = 8, 12.0
    cus = MixtureCusum(1, dof, shift=1.0, window=50)
    mu = np.zeros(dof)
    mu[2] = 1.0
    first = None
    for t in range(400):
        z = rng.standard_normal((1, dof)) + (mu if t >= 200 else 0.0)
        if cus.update(z)[0] >= h and first is None:
            first = t
    assert first is not None and 200 <= first <= 200 + 3 * h / 0.5


def test_the_variance_cusum_keeps_its_bound_and_finds_noise() -> None:
    """Page's CUSUM of an exact likelihood ratio: false crossings per tick and component
    <= e^-h under the model; a component whose variance grows fourfold (a noise attack)
    crosses h = 20 after about h / 0.78 ticks."""
    rng = np.random.default_rng(7)
    n, filters, dof, h = 20_000, 2, 8, 4.0
    cus = ScaleCusum(filters, dof, ratio=3.0)
    g = []
    for _ in range(n):
        cus.update(rng.standard_normal((filters, dof)))
        g.append(cus._g.copy())
    gs = np.array(g).reshape(n, -1)
    crossings = sum(_upcrossings(gs[:, j], h) for j in range(gs.shape[1]))
    assert 0 < crossings <= n * filters * dof * math.exp(-h)
    cus = ScaleCusum(1, dof, ratio=3.0)
    first = None
    for t in range(300):
        z = rng.standard_normal((1, dof))
        if t >= 100:
            z[0, 5] *= 2.0
        if cus.update(z)[0] >= 20.0 and first is None:
            first = t
    assert first is not None and 100 <= first <= 100 + 3 * 20.0 / 0.78
    with pytest.raises(ValueError):
        ScaleCusum(1, 2, ratio=1.0)


def test_an_invalid_filter_restarts_its_sum() -> None:
    cus = MixtureCusum(2, 4, shift=1.0, window=10)
    for _ in range(10):
        cus.update(np.full((2, 4), 3.0))
    assert (cus.last > 10).all()
    out = cus.update(np.full((2, 4), 3.0), np.array([True, False]))
    assert out[1] == 0.0 and cus.count.tolist() == [10, 0] and out[0] > 10
    cus.update(np.full((2, 4), 3.0))
    assert cus.count.tolist() == [10, 1]


def _bank(monitor: MonitorConfig) -> Bank:
    swarm = SwarmConfig()
    vehicle = VehicleConfig(process_noise=0.05, sensor_noise_m=0.01)
    return Bank(design_bank(1, swarm_graph(swarm), swarm, vehicle, monitor, RATE))


def test_the_whitening_table_factors_the_inverse_covariance() -> None:
    fd = _bank(MonitorConfig()).design.filters
    wtw = np.swapaxes(fd.whiten_table, -1, -2) @ fd.whiten_table
    assert np.allclose(wtw, fd.sinv_table, rtol=1e-8, atol=0.0)
    # the hexagon's 12 filters, 1 + 8 statistics each, at 0.01 false crossings per hour
    assert fd.seq_threshold == pytest.approx(math.log(12 * 9 * RATE * 3600 / 0.01))
    assert fd.seq_window == 50


def test_the_bank_reports_the_larger_of_both_tests() -> None:
    rng = np.random.default_rng(1)
    on, off = _bank(MonitorConfig()), _bank(MonitorConfig(sequential=False))
    assert off._seq is None and math.isinf(off.design.filters.seq_threshold)
    offsets = on.design.offsets
    d = on.design
    h = d.filters.seq_threshold
    thr = float(d.thresholds[0])
    raised = False
    for t in range(150):
        own = np.zeros(4)
        own[[0, 2]] = offsets[0] + rng.normal(0, 0.01, 2)
        nbr = {}
        for k in d.suspects:
            s = np.zeros(4)
            s[[0, 2]] = offsets[k - 1] + rng.normal(0, 0.01, 2)
            if k == 2 and t >= 80:
                s[0] += 0.05  # a bias of 5 sensor std on one neighbour's broadcast
            nbr[k] = s
        fresh = dict.fromkeys(d.suspects, True)
        a = on.step(own, nbr, fresh)
        b = off.step(own, nbr, fresh)
        # the one-shot statistics are the same numbers with or without the sequential test
        assert np.array_equal(on.last_chi2, b, equal_nan=True)
        expect = np.maximum(b, on.last_sequential * (thr / h))
        assert np.array_equal(a, expect, equal_nan=True)
        raised |= bool((on.last_sequential >= h).any())
    assert raised


def test_reinitialise_restarts_the_sequential_sums() -> None:
    bank = _bank(MonitorConfig())
    d = bank.design
    state = {k: np.r_[d.offsets[k - 1][0], 0.0, d.offsets[k - 1][1], 0.0] for k in d.suspects}
    own = np.r_[d.offsets[0][0], 0.0, d.offsets[0][1], 0.0]
    for _ in range(60):
        bank.step(own, state, dict.fromkeys(d.suspects, True))
    assert bank._seq is not None and (bank._seq.count > 0).all()
    bank.reinitialise()
    bank.step(own, state, dict.fromkeys(d.suspects, True))
    assert (bank._seq.count == 0).all() and (bank.last_sequential == 0).all()
    assert bank._seq_var is not None and (bank._seq_var.last == 0).all()


def test_monitor_config_defaults_are_stated() -> None:
    m = MonitorConfig()
    assert m.sequential and m.false_alarms_per_hour == 0.01
    assert dataclasses.replace(m, sequential=False) != m


def test_declared_gusts_enter_the_noise_model_as_their_dominating_white_level() -> None:
    """The gusts' spectral density at zero frequency bounds it at every frequency."""
    from agents.config import EnvironmentConfig
    from agents.noise import gust_accel_var, noise_model

    env = EnvironmentConfig(gust_std=0.1, gust_tau_s=2.0)
    vehicle = VehicleConfig(process_noise=0.05, environment=env)
    a = math.exp(-1.0 / (RATE * 2.0))
    assert gust_accel_var(vehicle, RATE) == pytest.approx(0.01 * (1 + a) / (1 - a))
    w = np.linspace(0.0, np.pi, 200)
    density = 0.01 * (1 - a * a) / np.abs(1 - a * np.exp(-1j * w)) ** 2
    assert density.max() <= gust_accel_var(vehicle, RATE) * (1 + 1e-12)
    swarm = SwarmConfig()
    assert noise_model(swarm, vehicle).accel_var == pytest.approx(0.05**2)  # no rate: none
    assert noise_model(swarm, vehicle, RATE).accel_var == pytest.approx(
        0.05**2 + gust_accel_var(vehicle, RATE))
    assert gust_accel_var(VehicleConfig(), RATE) == 0.0


def test_check_states_the_swarm_wide_threshold() -> None:
    """``mavguard check`` prints the threshold of the whole swarm's statistics; on a graph
    with mixed degrees each observer's filters count with their own dof."""
    from agents.sequential import swarm_statistics
    from tools.commands.check import sequential_summary
    from tools.scenario import load_scenario

    assert swarm_statistics([2, 3], 2) == 2 * (1 + 8) + 3 * (1 + 12)
    sc = load_scenario("hexagon")
    seq = sequential_summary(sc)
    assert seq is not None and seq["filters"] == 12 and seq["statistics"] == 108
    assert seq["threshold"] == pytest.approx(math.log(108 * sc.rate_hz * 3600 / 0.01))
    off = dataclasses.replace(sc, monitor=dataclasses.replace(sc.monitor, sequential=False))
    assert sequential_summary(off) is None


def test_common_mode_is_on_for_a_declared_environment() -> None:
    from agents.config import EnvironmentConfig
    from agents.filters import common_mode_on

    calm, windy = VehicleConfig(), VehicleConfig(environment=EnvironmentConfig((0.3, 0, 0)))
    gusty = VehicleConfig(environment=EnvironmentConfig(gust_std=0.1))
    assert not common_mode_on(MonitorConfig(), calm)
    assert common_mode_on(MonitorConfig(), windy) and common_mode_on(MonitorConfig(), gusty)
    assert common_mode_on(MonitorConfig(common_mode=True), calm)
    assert not common_mode_on(MonitorConfig(common_mode=False), windy)
    swarm = SwarmConfig()
    graph = swarm_graph(swarm)
    plain = design_bank(1, graph, swarm, windy, MonitorConfig(common_mode=False), RATE)
    aug = design_bank(1, graph, swarm, windy, MonitorConfig(), RATE)
    assert plain.filters.phi.shape == (12, 12) and aug.filters.phi.shape == (13, 13)
    assert aug.filters.gain_table.shape[2] == 13 and aug.w.shape == (13, 2)
    assert (aug.w[12] == 0).all() and aug.filters.extra_states == 1


def _wind_run(common_mode: bool) -> dict[str, Any]:
    from agents.config import EnvironmentConfig
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import load_scenario

    sc = load_scenario("hexagon")
    env = EnvironmentConfig(wind_accel=(0.3, 0.1, 0.0))
    sc = dataclasses.replace(
        sc, duration_s=4.0, attacks=(),
        vehicle=dataclasses.replace(sc.vehicle, process_noise=0.05, sensor_noise_m=0.01,
                                    environment=env),
        monitor=dataclasses.replace(sc.monitor, common_mode=common_mode))
    return build_report(sc, run_inprocess(sc), wall_time_s=None)


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_steady_wind_raises_alarms_only_without_the_common_mode_state() -> None:
    """Hexagon at the noisy level in a steady wind of (0.3, 0.1) m/s^2, 4 s, no attack:
    without the common-mode state every residual carries the wind; with it, none."""
    assert _wind_run(False)["alarms"]
    on = _wind_run(True)
    assert not on["alarms"] and not on["decisions"]


def test_scenario_files_set_the_new_monitor_keys(tmp_path: Any) -> None:
    import tomllib

    from agents.errors import ConfigError
    from tools.scenario import dump_toml, load_scenario, scenario_from_dict, scenario_table

    path = tmp_path / "s.toml"
    path.write_text('name = "s"\n[monitor]\nsequential = false\ncommon_mode = true\n'
                    'false_alarms_per_hour = 0.1\nsequential_window_s = 0.5\n')
    mon = load_scenario(str(path)).monitor
    assert (mon.sequential, mon.common_mode, mon.false_alarms_per_hour,
            mon.sequential_window_s) == (False, True, 0.1, 0.5)
    sc = load_scenario("hexagon")
    assert sc.monitor.common_mode is None
    for mon in (sc.monitor, dataclasses.replace(sc.monitor, common_mode=False)):
        table = scenario_table(dataclasses.replace(sc, monitor=mon))
        assert scenario_from_dict(tomllib.loads(dump_toml(table))).monitor == mon
    path.write_text('name = "s"\n[monitor]\nsequential_variance_ratio = 1.0\n')
    with pytest.raises(ConfigError, match="sequential_variance_ratio"):
        load_scenario(str(path))


def test_the_variance_cusum_is_capped_and_recovers_within_a_second() -> None:
    """After a large transient it is back below h/2 within ~1 s (uncapped: minutes)."""
    rng = np.random.default_rng(9)
    h = 20.0
    cus = ScaleCusum(1, 8, ratio=3.0, cap=h * (1 + 1e-9))
    for _ in range(100):
        cus.update(rng.standard_normal((1, 8)) * 10.0)
    assert h <= cus.last[0] <= h * (1 + 1e-9)
    ticks = next(t for t in range(200) if cus.update(rng.standard_normal((1, 8)))[0] < h / 2)
    assert ticks < 75
