"""Model error (issue 17): the airframe estimate (agents/airframe.py) and the monitors
that use it (docs/detection.md, "Model error: the airframe estimate")."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.airframe import _EXACT, _NO_FIT, AirframeEstimate, chi2_upper
from agents.chi2 import inverse_survival
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.model import agent_discrete
from tests.capture_runs import assert_replay_reaches
from tools.launcher import run_inprocess
from tools.run_report import build_report
from tools.scenario import scenario_from_dict

RATE = 50.0
SWARM = SwarmConfig(agents=6)
NOISY = VehicleConfig(process_noise=0.05, sensor_noise_m=0.01)


def _flight(true: VehicleConfig, ticks: int, seed: int,
            saturate: float | None = None) -> Iterator[tuple[int, Any, Any]]:
    """One vehicle on a PD law towards a moving point: ``(tick, believed state (sensor
    noise, float32), command)`` per tick; the vehicle moves on when the next is asked for."""
    rng = np.random.default_rng(seed)
    ad, bd = agent_discrete(true, 2, RATE)
    x = np.array([2.0, 0.0, -1.5, 0.0])
    for t in range(ticks):
        believed = x.copy()
        believed[0::2] += 0.01 * rng.standard_normal(2)
        believed = believed.astype(np.float32).astype(np.float64)
        target = np.array([np.cos(t / 40.0), np.sin(t / 55.0)])
        u = -2.0 * (believed[0::2] - target) - 2.5 * believed[1::2]
        applied = u
        if saturate is not None and np.linalg.norm(u) > saturate:
            applied = u * saturate / np.linalg.norm(u)
        yield t, believed, u
        x = ad @ x + bd @ (applied + 0.05 * rng.standard_normal(2))


def _fly(estimate: AirframeEstimate, true: VehicleConfig, ticks: int, seed: int,
         saturate: float | None = None) -> list[VehicleConfig | None]:
    """:func:`_flight` fed to ``estimate``; the result of every due check."""
    out = []
    for t, believed, u in _flight(true, ticks, seed, saturate):
        estimate.observe(believed, u)
        if estimate.due(t):
            out.append(estimate.check(t))
    return out


def _estimate(vehicle: VehicleConfig = NOISY) -> AirframeEstimate:
    return AirframeEstimate(1, SWARM, vehicle, MonitorConfig(), RATE, first_check=5)


def test_the_estimate_finds_the_true_airframe_within_its_uncertainty() -> None:
    est = _estimate()
    true = dataclasses.replace(NOISY, alpha=-0.05, beta=-0.1)
    results = _fly(est, true, 600, seed=1)
    assert any(r is not None for r in results)
    last = est.last_check
    assert last is not None
    assert abs(last["alpha"] + 0.05) < 5 * last["alpha_std"]
    assert abs(last["beta"] + 0.1) < 5 * last["beta_std"]
    assert est.model.alpha == pytest.approx(-0.05, abs=0.01)
    assert est.model.beta == pytest.approx(-0.1, abs=0.03)
    assert last["fit_chi2"] <= last["fit_bound"]


def test_the_model_stays_when_the_vehicle_flies_it() -> None:
    """Under the model the estimate never leaves it (bit-identical monitors)."""
    for seed in range(3):
        est = _estimate()
        assert all(r is None for r in _fly(est, NOISY, 600, seed=seed))
        assert est.model is NOISY and not est.redesigns
        assert est.last_check is not None and est.last_check["G"] < est.significance


def test_a_fit_that_does_not_explain_the_data_is_dropped() -> None:
    """Saturation: the applied command is not the recorded one. The fit is inconsistent
    with the declared noise: the estimate stops, and the model is the scenario's."""
    est = _estimate()
    _fly(est, NOISY, 400, seed=2, saturate=1.0)
    assert est.discarded is not None and est.model is NOISY
    assert not est.due(10**6)


@pytest.mark.parametrize(("true", "saturate"), [
    (NOISY, None),
    (dataclasses.replace(NOISY, alpha=-0.05, beta=-0.1), None),
    (dataclasses.replace(NOISY, alpha=-0.02, beta=-0.03), None),
    (NOISY, 1.0),
])
def test_checks_decided_without_the_exact_fit_are_the_exact_ones(
        true: VehicleConfig, saturate: float | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """A check that the plain-float 2 x 2 fit shows to change nothing (far from every
    threshold) skips the LAPACK fit: every check's result, the model, the redesigns, the
    stop and the record of each check (worked out when read) are those of the exact
    checks."""
    quick, exact = _estimate(), _estimate()
    monkeypatch.setattr(exact, "_quick_verdict", lambda refining: _EXACT)
    used = 0
    spied = quick._quick_verdict

    def spy(refining: bool) -> str:
        nonlocal used
        got = spied(refining)
        used += got != _EXACT
        return got

    monkeypatch.setattr(quick, "_quick_verdict", spy)
    checks = _fly_checked(quick, exact, true, 900, seed=3, saturate=saturate)
    if saturate is None:  # (saturated: the first check stops the estimate)
        assert checks > 20 and used > 0
    if true is NOISY and saturate is None:
        assert used > checks // 2  # under the model most checks are decided quickly
    assert quick.redesigns == exact.redesigns and quick.discarded == exact.discarded
    assert quick.model == exact.model


def test_a_still_vehicle_gives_no_fit_quickly_as_exactly() -> None:
    """On station and holding still (a formation that starts in place) the data do not
    determine the fit: the quick check says so without LAPACK, as the exact rank test."""
    quick, exact = _estimate(), _estimate()
    rng = np.random.default_rng(2)
    station = np.array([3.0, 0.0, -2.0, 0.0])
    for t in range(200):
        believed = station + np.array([0.0, 1e-7, 0.0, -1e-7]) * rng.standard_normal(4)
        u = 1e-6 * rng.standard_normal(2)
        quick.observe(believed, u)
        exact.observe(believed, u)
        if exact.due(t):
            if t > 20:
                assert quick._quick_verdict(False) == _NO_FIT
            assert exact._fit(exact._moments, exact.samples) is None
            assert quick.check(t) is None and exact.check(t) is None
            assert quick.last_check is None and exact.last_check is None


def _fly_checked(quick: AirframeEstimate, exact: AirframeEstimate, true: VehicleConfig,
                 ticks: int, seed: int, saturate: float | None) -> int:
    """:func:`_flight` fed to two estimates; asserts after every due check that both
    returned and recorded the same. Returns the number of checks."""
    checks = 0
    for t, believed, u in _flight(true, ticks, seed, saturate):
        quick.observe(believed, u)
        exact.observe(believed, u)
        assert quick.due(t) == exact.due(t)
        if exact.due(t):
            checks += 1
            assert quick.check(t) == exact.check(t)
            assert quick.last_check == exact.last_check
    return checks


def test_the_fit_bound_is_the_chi_square_quantile() -> None:
    assert chi2_upper(20, 1e-9) == inverse_survival(20, 1e-9)
    # Wilson-Hilferty above the exact range: within a few per cent of the exact value
    assert chi2_upper(200, 1e-9) == pytest.approx(inverse_survival(200, 1e-9), rel=0.03)


def _scenario(attack: dict[str, Any] | None, duration_s: float, seed: int = 7936) -> Any:
    data: dict[str, Any] = {
        "name": "model-error", "duration_s": duration_s, "rate_hz": 50, "seed": seed,
        "clock": "lockstep",
        "swarm": {"agents": 8, "graph": "circulant:1,2", "formation": "circle",
                  "radius_m": 2.0, "initial_spread_m": 3.0},
        "vehicle": {"process_noise": 0.05, "sensor_noise_m": 0.01,
                    "true_alpha": -0.05, "true_beta": -0.1},
        "monitor": {"remove": False},
    }
    if attack is not None:
        data["attack"] = [attack]
    return scenario_from_dict(data)


def test_an_8_circulant_model_error_flight_raises_no_alarm_and_isolates_a_bias(
        tmp_path: Path) -> None:
    """On main before the airframe estimate this flight raised ``outside`` alarms from
    0.4 s (docs/detection.md); now: none, and a bias of 0.02 m (2 sigma) from 1.5 s is
    named, UAV-3 only; the replay of the capture reaches the same decisions."""
    free = _scenario(None, 4.0)
    report = build_report(free, run_inprocess(free), wall_time_s=None)
    assert report["decisions"] == [] and report["alarms"] == []
    attacked = _scenario({"kind": "bias", "target": 3, "start_s": 1.5, "magnitude": 0.02}, 3.5)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    report = build_report(attacked, run_inprocess(attacked, run_dir), wall_time_s=None)
    named = {d["suspect"] for d in report["decisions"]}
    assert named == {3}
    first = min(d["t_s"] for d in report["decisions"])
    assert 1.5 <= first <= 2.5
    assert all(a["t_s"] >= 1.5 for a in report["alarms"])
    assert_replay_reaches(run_dir, report, tmp_path / "replay")
