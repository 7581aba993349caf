"""Battery-wide conditions (``[environment]``, emulator ``[vehicle]`` keys) and the
second-round attack shapes as battery families (tools/battery/*.toml)."""

from __future__ import annotations

from typing import Any

import pytest

from agents.config import EnvironmentConfig
from agents.errors import ConfigError
from tools.battery import expand, load_battery
from tools.scenario import scenario_from_dict


def _battery(**top: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"swarm": [{"agents": 4, "graph": "cycle"}],
                            "free": {"seeds": 1, "duration_s": 5.0},
                            "attack": [{"label": "ramp", "kind": "bias", "magnitude": 0.0,
                                        "sweep": "rate", "values": [0.05], "targets": "all"}]}
    data.update(top)
    return data


def test_the_environment_and_vehicle_go_into_every_run() -> None:
    b = expand(_battery(environment={"wind_accel": [0.3, 0.0], "gust_std": 0.1},
                        vehicle={"max_accel": 3.0, "true_beta": -0.1}))
    assert len(b.runs) == 1 + 4
    for run in b.runs:
        sc = scenario_from_dict(run.scenario)
        assert sc.vehicle.environment == EnvironmentConfig((0.3, 0.0, 0.0), 0.1, 1.0)
        assert sc.vehicle.max_accel == 3.0 and sc.vehicle.true_beta == -0.1
    ramp = [r for r in b.runs if r.family == "ramp"]
    assert all(scenario_from_dict(r.scenario).attacks[0].params["rate"] == 0.05 for r in ramp)


@pytest.mark.parametrize("top, message", [
    ({"vehicle": {"process_noise": 0.1}}, "[vehicle] unknown key 'process_noise'"),
    ({"vehicle": 3}, "environment and vehicle must be tables"),
    ({"environment": {"gust_std": -1.0}}, "[environment] gust_std must be a number >= 0"),
    ({"environment": {"wind": 1.0}}, "[environment] unknown key 'wind'"),
])
def test_bad_conditions_are_refused(top: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        expand(_battery(**top))


def test_builtin_batteries_carry_the_new_families() -> None:
    realism = load_battery("realism")
    sc = scenario_from_dict(realism.runs[0].scenario)
    assert sc.vehicle.environment.wind_accel == (0.3, 0.0, 0.0)
    assert sc.vehicle.process_noise == 0.05 and sc.vehicle.sensor_noise_m == 0.01
    for name in ("quick", "full", "realism"):
        families = {r.family for r in load_battery(name).runs}
        assert {"bias/ramp", "node/intermittent"} <= families, name
    inter = next(r for r in load_battery("quick").runs if r.family == "node/intermittent")
    spec = scenario_from_dict(inter.scenario).attacks[0]
    assert (spec.on_s, spec.off_s) == (0.2, 0.8)
