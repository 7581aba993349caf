"""Scenario loader: built-ins, every SPEC §4 key, one-line errors naming the key."""

from __future__ import annotations

import hashlib
import tomllib
from pathlib import Path

import pytest

from agents.errors import ConfigError
from tools.scenario import (
    builtin_names,
    load_scenario,
    overrides,
    scenario_from_dict,
    signing_key,
)

PAPER = ["comm-bias", "comm-noise", "hexagon", "node-attack", "removal"]


def _hexagon_dict() -> dict:
    return tomllib.loads((Path(__file__).parent.parent / "tools" / "scenarios"
                          / "hexagon.toml").read_text())


LARGE = ["swarm-100", "swarm-100-bias"]


def test_the_five_paper_scenarios_and_the_large_swarms_are_built_in() -> None:
    assert builtin_names() == sorted(PAPER + LARGE)


def test_the_large_built_in_swarms() -> None:
    plain, bias = (load_scenario(name) for name in LARGE)
    for s in (plain, bias):
        assert s.swarm.agents == 100 and s.swarm.graph_name == "circulant:1,2"
        assert s.swarm.formation_name == "circle" and s.monitor.quorum == 2
    assert plain.attacks == () or list(plain.attacks) == []
    (attack,) = bias.attacks
    assert attack.kind == "bias" and attack.target == 50 and attack.start_s == 4.0


@pytest.mark.parametrize("name", PAPER)
def test_builtin_scenarios_follow_issue_6(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name
    assert (s.swarm.agents, s.rate_hz, s.duration_s, s.ticks) == (6, 50, 10.0, 500)
    assert s.swarm.edges == ((1, 2), (1, 6), (2, 3), (3, 4), (4, 5), (5, 6))
    assert s.swarm.initial == "random" and s.swarm.initial_spread_m == 3.0
    assert s.swarm.radius_m == 2.0 and len(s.swarm.offsets) == 6
    assert all(t.target == 2 for t in s.attacks)
    assert len(s.attacks) == (0 if name == "hexagon" else 1)


def test_attack_windows_of_the_paper_cases() -> None:
    node = load_scenario("node-attack").attacks[0]
    assert (node.kind, node.via, node.start_s, node.stop_s, node.magnitude) == (
        "node", "emulator", 0.5, 4.0, 1.0)
    bias = load_scenario("comm-bias").attacks[0]
    assert (bias.kind, bias.start_s, bias.stop_s, bias.axis) == ("bias", 4.0, None, "x")
    noise = load_scenario("comm-noise").attacks[0]
    assert (noise.kind, noise.start_s, noise.stop_s, noise.magnitude) == ("noise", 2.0, 5.0, 0.5)
    removal = load_scenario("removal")
    assert removal.monitor.remove and removal.attacks[0].start_s == 4.0


def test_hexagon_offsets_are_the_paper_formula() -> None:
    import math

    offs = load_scenario("hexagon").swarm.offsets
    for i, (x, y) in enumerate(offs, start=1):
        assert x == pytest.approx(2 * math.cos(math.pi / 3 * i))
        assert y == pytest.approx(2 * math.sin(math.pi / 3 * i))


def test_file_path_loads_and_keeps_its_source(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text('name = "mine"\nseed = 7\n[swarm]\nagents = 4\ngraph = "complete"\n'
                 'formation = "circle"\n')
    s = load_scenario(p)
    assert s.source == p and s.seed == 7 and s.swarm.agents == 4
    assert len(s.swarm.edges) == 6


@pytest.mark.parametrize(("table", "key", "value", "needle"), [
    ("swarm", "agnets", 6, "[swarm] unknown key 'agnets'"),
    (None, "durration_s", 1.0, "unknown key 'durration_s'"),
    ("vehicle", "kpos", 1.0, "[vehicle] unknown key 'kpos'"),
    ("monitor", "quorom", 1, "[monitor] unknown key 'quorom'"),
    ("swarm", "agents", "six", "[swarm] agents must be an integer"),
    ("swarm", "agents", 1, "[swarm] agents must be an integer >= 2"),
    ("swarm", "axes", 4, "[swarm] axes must be an integer"),
    (None, "rate_hz", 0, "rate_hz must be an integer >= 1"),
    (None, "clock", "fast", "clock must be one of"),
    (None, "transport", "tcp", "transport must be one of"),
    (None, "duration_s", -1.0, "duration_s must be a number > 0"),
    ("monitor", "enabled", "yes", "[monitor] enabled must be true or false"),
    ("monitor", "quorum", 0, "[monitor] quorum must be an integer >= 1"),
    ("swarm", "graph", "star", "[swarm] graph"),
    ("swarm", "formation", "square", "[swarm] formation must be"),
    ("vehicle", "sensor_noise_m", -0.1, "[vehicle] sensor_noise_m must be a number >= 0"),
    ("signing", "key", "", "[signing] key must be"),
])
def test_bad_keys_and_values_name_the_key(table: str | None, key: str, value: object,
                                          needle: str) -> None:
    data = _hexagon_dict()
    (data if table is None else data.setdefault(table, {}))[key] = value
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(data, source=Path("scenario.toml"))
    message = str(exc.value)
    assert needle in message
    assert message.startswith("scenario.toml: ")
    assert "\n" not in message


def test_bad_attack_table_names_the_key() -> None:
    data = _hexagon_dict()
    data["attack"] = [{"kind": "bias", "target": 2, "magnitude": 0.5, "axsi": "x"}]
    with pytest.raises(ConfigError, match=r"\[\[attack\]\] #1 'bias': unknown key 'axsi'"):
        scenario_from_dict(data, source=Path("scenario.toml"))
    data["attack"] = [{"kind": "bias", "target": 9, "magnitude": 0.5}]
    with pytest.raises(ConfigError, match="'target' = 9 is not in the swarm"):
        scenario_from_dict(data, source=Path("scenario.toml"))


def test_invalid_toml_and_unknown_name() -> None:
    with pytest.raises(ConfigError, match="unknown scenario 'hexagn'"):
        load_scenario("hexagn")
    with pytest.raises(ConfigError, match="scenario file not found"):
        load_scenario("nowhere/x.toml")


def test_invalid_toml_is_a_config_error(tmp_path: Path) -> None:
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        load_scenario(p)


def test_edges_and_offsets_explicit() -> None:
    data = _hexagon_dict()
    del data["swarm"]["graph"], data["swarm"]["formation"]
    data["swarm"]["agents"] = 4
    data["swarm"]["edges"] = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]
    data["swarm"]["offsets"] = [[0, 0], [1, 0], [1, 1], [0, 1]]
    s = scenario_from_dict(data)
    assert s.swarm.edges == ((1, 2), (1, 3), (1, 4), (2, 3), (3, 4))
    assert s.swarm.offsets[2] == (1.0, 1.0)
    data["swarm"]["edges"] = [[1, 1]]
    with pytest.raises(ConfigError, match=r"\[swarm\] edges must be"):
        scenario_from_dict(data)


def test_signing_key_forms() -> None:
    hexkey = "ab" * 32
    assert signing_key(hexkey, 1) == bytes.fromhex(hexkey)
    assert signing_key("swordfish", 1) == hashlib.sha256(b"swordfish").digest()
    assert signing_key(None, 1) != signing_key(None, 2)
    assert len(signing_key(None, 1)) == 32
    data = _hexagon_dict()
    data["signing"] = {"enabled": True, "key": "swordfish"}
    s = scenario_from_dict(data)
    assert s.signing.enabled and s.signing.key == hashlib.sha256(b"swordfish").digest()


def test_overrides() -> None:
    s = load_scenario("hexagon")
    t = overrides(s, transport="udp", clock="realtime")
    assert (t.transport, t.clock) == ("udp", "realtime")
    assert overrides(s) is s
    with pytest.raises(ConfigError, match="--transport"):
        overrides(s, transport="carrier-pigeon")


def test_every_monitor_key_reaches_the_config(tmp_path) -> None:
    """A key the loader accepts must not be silently dropped."""
    import dataclasses

    from agents.config import MonitorConfig
    from tools.scenario import load_scenario

    values = {"enabled": False, "remove": False, "quorum": 2,
              "false_alarm_probability": 1e-6, "persistence_ticks": 3,
              "missing_timeout_s": 0.5, "sequential": False, "false_alarms_per_hour": 0.1,
              "sequential_shift": 2.0, "sequential_window_s": 0.5, "common_mode": True,
              "sequential_variance_ratio": 4.0}
    assert set(values) == {f.name for f in dataclasses.fields(MonitorConfig)}
    body = "\n".join(f"{k} = {str(v).lower() if isinstance(v, bool) else v}"
                     for k, v in values.items())
    path = tmp_path / "s.toml"
    path.write_text(f'name = "m"\nduration_s = 1.0\n[monitor]\n{body}\n')
    monitor = load_scenario(str(path)).monitor
    assert dataclasses.asdict(monitor) == values
