"""A scenario's TOML text reads back as that very scenario, however it was built.

Agent processes load the scenario from the text the launcher writes, and replay
rebuilds it from the text in the capture's metadata: a scenario built from a dict or
changed with ``dataclasses.replace`` must reach both unchanged (it used to reach them
as its source file's text, or as an empty file: the defaults).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from attacks.spec import KINDS, attack_table, parse_attack_table
from tools.battery import builtin_batteries, load_battery
from tools.scenario import (
    Scenario,
    builtin_names,
    dump_toml,
    load_scenario,
    scenario_from_dict,
    scenario_table,
)


def _read_back(text: str) -> Scenario:
    return scenario_from_dict(tomllib.loads(text))


@pytest.mark.parametrize("name", builtin_names())
def test_builtin_scenarios_read_back_equal(name: str) -> None:
    s = load_scenario(name)
    assert s.toml() == s.source.read_text()  # unchanged: the file itself, comments kept
    back = _read_back(dump_toml(scenario_table(s)))
    assert back == dataclasses.replace(s, source=None)


def test_battery_scenarios_read_back_equal() -> None:
    seen = 0
    for battery in builtin_batteries():
        for run in load_battery(battery).runs:
            s = scenario_from_dict(run.scenario)
            assert _read_back(s.toml()) == s
            seen += 1
    assert seen > 100


def test_changed_and_dict_scenarios_are_written_out() -> None:
    base = load_scenario("node-attack")
    attack = dataclasses.replace(base.attacks[0], target=5, start_s=1.25, stop_s=2.5)
    swarm = dataclasses.replace(base.swarm, edges=((1, 2), (1, 3), (1, 6), (2, 3), (3, 4),
                                                   (4, 5), (5, 6)))
    changed = dataclasses.replace(base, duration_s=3.0, seed=7, attacks=(attack,), swarm=swarm,
                                  signing=dataclasses.replace(base.signing, enabled=True))
    text = changed.toml()
    assert text != base.source.read_text()
    back = _read_back(text)
    assert back.duration_s == 3.0 and back.seed == 7 and back.attacks == (attack,)
    assert back.swarm.edges == swarm.edges and back.signing == changed.signing
    # the swarm's graph no longer is the named one: written as edges
    assert "edges = [[1, 2], [1, 3]" in text and back.swarm.graph_name == "edges"
    built = scenario_from_dict({"name": "trio", "duration_s": 1.5,
                                "swarm": {"agents": 3, "formation": "circle"}})
    assert built.source is None and _read_back(built.toml()) == built


def _attack_cases() -> list[dict]:
    return [
        {"kind": "node", "target": 2, "start_s": 0.5, "stop_s": 4.0, "axis": "y",
         "magnitude": -1.5, "via": "inbound"},
        {"kind": "bias", "target": 3, "start_s": 1.0, "axis": "all", "magnitude": 0.25,
         "keyed": False},
        {"kind": "noise", "target": 1, "magnitude": 0.1, "seed": 9},
        {"kind": "replay", "target": 4, "start_s": 2.0, "replay_lag_s": 0.75},
        {"kind": "replay", "target": 4, "start_s": 2.0},
        {"kind": "delay", "target": 5, "delay_s": 0.3, "jitter_s": 0.05, "direction": "inbound"},
        {"kind": "drop", "target": 6, "probability": 0.5, "seed": 3},
        {"kind": "spoof", "target": 2, "poison_timestamp": True, "rate_hz": 10.0, "axis": "z"},
        {"kind": "spoof", "target": 2},
        {"kind": "flood", "target": 4, "start_s": 1.0, "per_tick": 200, "keyed": True},
        {"kind": "flood", "target": 4},
    ]


def test_every_attack_kind_reads_back_equal() -> None:
    cases = _attack_cases()
    assert {c["kind"] for c in cases} == set(KINDS)
    for table in cases:
        spec = parse_attack_table(table, agents=range(1, 7), duration_s=10.0)
        back = parse_attack_table(attack_table(spec), agents=range(1, 7), duration_s=10.0)
        assert back == spec, table
        assert tomllib.loads(dump_toml({"attack": [attack_table(spec)]}))["attack"][0] == \
            attack_table(spec)


def test_dump_toml_strings_and_numbers() -> None:
    data = {"name": 'a "quoted" \\ name\nwith é, \x7f and 🛩', "x": 1e-05, "y": -0.0,
            "big": 12345678901234567890, "big_f": 1.5e300, "flag": False,
            "list": [1, 2.5, "s"], "none": None, "t": {"k": [[1, 2], [3, 4]]}}
    back = tomllib.loads(dump_toml(data))
    expect = {k: v for k, v in data.items() if v is not None}
    assert json.dumps(back, sort_keys=True) == json.dumps(expect, sort_keys=True)
    assert str(back["y"]) == "-0.0"


@pytest.mark.slow
def test_launch_runs_a_scenario_built_from_a_dict(tmp_path: Path) -> None:
    from tools.launcher import launch

    s = scenario_from_dict({"name": "trio", "duration_s": 0.6, "transport": "udp",
                            "swarm": {"agents": 3, "formation": "circle", "radius_m": 3.0,
                                      "initial": "formation"}})
    launch(s, tmp_path / "run", quiet=True, record=True)
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["agents"] == [1, 2, 3] and report["duration_s"] == 0.6
    assert report["runtime"]["ticks"] == 30 and report["complete"]  # per agent
    assert _read_back((tmp_path / "run" / "scenario.toml").read_text()) == s

    from bridge.replay import read_scenario_toml

    name, text = read_scenario_toml(tmp_path / "run" / "capture.mcap")
    assert name == "trio" and _read_back(text) == s
