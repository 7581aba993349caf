"""``[environment]`` and the emulator-only ``[vehicle]`` keys (SPEC §6) in scenario files.

Loaded and validated like every other key (one line naming the key, exit status 2 from
the CLI), shown by ``mavguard check``, and written back by ``Scenario.toml()``. In-process
only: the loader and ``tools.cli.main``.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from agents.config import EnvironmentConfig, VehicleConfig
from agents.errors import ConfigError
from tools.cli import main
from tools.scenario import load_scenario, scenario_from_dict

REALISTIC = """\
name = "windy"
duration_s = 5.0

[swarm]
agents = 6

[vehicle]
process_noise = 0.05
sensor_noise_m = 0.01
max_accel = 3.0
true_alpha = -0.05
true_beta = -0.1

[environment]
wind_accel = [0.3, 0.1, 0.0]   # m/s^2
gust_std = 0.1
gust_tau_s = 2.0
"""


def _dict(**tables: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"name": "unit", "duration_s": 5.0, "swarm": {"agents": 6}}
    data.update(tables)
    return data


def test_the_keys_load_into_the_vehicle_record(tmp_path: Path) -> None:
    path = tmp_path / "windy.toml"
    path.write_text(REALISTIC)
    sc = load_scenario(path)
    assert sc.vehicle.max_accel == 3.0
    assert (sc.vehicle.true_alpha, sc.vehicle.true_beta) == (-0.05, -0.1)
    assert sc.vehicle.environment == EnvironmentConfig((0.3, 0.1, 0.0), 0.1, 2.0)
    emulated = sc.vehicle.emulated
    assert (emulated.alpha, emulated.beta) == (-0.05, -0.1)
    assert (sc.vehicle.alpha, sc.vehicle.beta) == (0.0, 0.0)  # the monitors' model


def test_defaults_fly_the_model() -> None:
    sc = scenario_from_dict(_dict())
    assert sc.vehicle == VehicleConfig()
    assert sc.vehicle.max_accel is None and sc.vehicle.true_alpha is None
    assert sc.vehicle.emulated == sc.vehicle
    sc2 = scenario_from_dict(_dict(environment={"wind_accel": [0.2, 0.0]}))
    assert sc2.vehicle.environment.wind_accel == (0.2, 0.0, 0.0)


def test_toml_round_trips_every_key(tmp_path: Path) -> None:
    path = tmp_path / "windy.toml"
    path.write_text(REALISTIC)
    sc = load_scenario(path)
    assert sc.toml() == REALISTIC  # the file itself while it describes the scenario
    built = dataclasses.replace(sc, source=None)
    text = built.toml()
    assert "[environment]" in text and "max_accel = 3.0" in text
    assert scenario_from_dict(tomllib.loads(text)) == built
    plain = dataclasses.replace(scenario_from_dict(_dict()), source=None)
    assert "[environment]" not in plain.toml() and "max_accel" not in plain.toml()
    assert scenario_from_dict(tomllib.loads(plain.toml())) == plain


@pytest.mark.parametrize("tables, message", [
    ({"environment": {"wind": [0.3, 0.0]}}, "[environment] unknown key 'wind'"),
    ({"environment": {"wind_accel": 0.3}}, "[environment] wind_accel must be a list"),
    ({"environment": {"wind_accel": [0.3]}}, "[environment] wind_accel must be a list"),
    ({"environment": {"wind_accel": [0.3, True]}}, "[environment] wind_accel must be a list"),
    ({"environment": {"wind_accel": [0.3, 0.0, 0.1]}}, "wind_accel z = 0.1 needs a 3-D swarm"),
    ({"environment": {"gust_std": -0.1}}, "[environment] gust_std must be a number >= 0"),
    ({"environment": {"gust_tau_s": 0.0}}, "[environment] gust_tau_s must be a number > 0"),
    ({"environment": {"gust_tau_s": "slow"}}, "[environment] gust_tau_s must be a number"),
    ({"environment": 3}, "environment must be a table"),
    ({"vehicle": {"max_accel": 0.0}}, "[vehicle] max_accel must be a number > 0"),
    ({"vehicle": {"max_accel": -3.0}}, "[vehicle] max_accel must be a number > 0"),
    ({"vehicle": {"true_alpha": "x"}}, "[vehicle] true_alpha must be a number"),
    ({"vehicle": {"true_beta": float("nan")}}, "[vehicle] true_beta must be a number"),
    ({"vehicle": {"environment": {}}}, "[vehicle] unknown key 'environment'"),
])
def test_bad_keys_are_one_line_errors(tables: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(_dict(**tables))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_wind_z_loads_in_a_3d_swarm() -> None:
    sc = scenario_from_dict(_dict(swarm={"agents": 6, "axes": 3},
                                  environment={"wind_accel": [0.0, 0.0, -0.2]}))
    assert sc.vehicle.environment.wind_accel == (0.0, 0.0, -0.2)


def test_check_exits_2_on_a_bad_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(REALISTIC.replace("gust_std = 0.1", "gust_std = -1"))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["mavguard: error: bad.toml: [environment] gust_std must be a number >= 0, "
                   "got -1"]


def test_check_shows_what_the_emulator_flies(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "windy.toml"
    path.write_text(REALISTIC)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert ("emulator (the monitors keep their model): wind [0.3, 0.1, 0] m/s^2, gusts std "
            "0.1 m/s^2 tau 2 s, max_accel 3 m/s^2, true alpha -0.05 beta -0.1") in out
    assert main(["check", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["emulator"] == {"wind_accel": [0.3, 0.1, 0.0], "gust_std": 0.1,
                                   "gust_tau_s": 2.0, "max_accel": 3.0, "true_alpha": -0.05,
                                   "true_beta": -0.1, "model_only": False}
    assert main(["check", "hexagon"]) == 0
    assert "emulator" not in capsys.readouterr().out  # the model only: nothing to say


def test_check_warns_when_the_true_dynamics_are_unstable(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "unstable.toml"
    path.write_text(REALISTIC.replace("true_alpha = -0.05", "true_alpha = 5.0"))
    assert main(["check", str(path)]) == 0  # the design (the model) is feasible
    out = capsys.readouterr().out
    assert "warning: the emulator's true_alpha/true_beta: gains" in out
    assert "do not stabilise" in out
    path.write_text(REALISTIC)
    assert main(["check", str(path)]) == 0
    assert "true_alpha/true_beta:" not in capsys.readouterr().out
