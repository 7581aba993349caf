"""Config mistakes refused when the scenario loads, and what ``mavguard check`` warns about.

Each case here passed validation once and then crashed the agents (or ran without a
word of warning): ``axis = "z"`` in a 2-D swarm, scenario names that break the agents'
command line or escape ``runs/``, attacks before the monitors are ready, a removal
quorum above a node's degree, a disconnected graph blamed on the gains. No process is
started: the loader, ``design_summary`` and ``tools.cli.main`` are called in-process.
"""

from __future__ import annotations

import re
import uuid
from pathlib import Path
from typing import Any

import pytest

from agents.check import design_summary
from agents.errors import ConfigError
from agents.formation import swarm_graph
from agents.graph import from_edges
from agents.stability import fax_murray, require_stable
from attacks.node import disturbance_for
from tools.battery import builtin_batteries, load_battery
from tools.cli import main
from tools.scenario import (
    NAME_MAX,
    builtin_names,
    is_valid_name,
    load_scenario,
    safe_name,
    scenario_from_dict,
)

SPLIT_EDGES = [[1, 2], [3, 4], [5, 6]]


def _dict(**top: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"name": "unit", "duration_s": 10.0, "rate_hz": 50, "seed": 1,
                            "swarm": {"agents": 6, "graph": "cycle", "formation": "hexagon"},
                            "monitor": {"remove": True, "quorum": 1}}
    data.update(top)
    return data


def _write(tmp_path: Path, text: str, stem: str = "case") -> str:
    path = tmp_path / f"{stem}.toml"
    path.write_text(text)
    return str(path)


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mavguard: error: "), err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------- 1. axis = "z" in 2-D

Z_ATTACKS = [
    {"kind": "node", "target": 2, "start_s": 0.5, "axis": "z", "magnitude": 1.0},
    {"kind": "node", "target": 2, "start_s": 0.5, "axis": "z", "magnitude": 1.0,
     "via": "inbound"},
    {"kind": "bias", "target": 2, "start_s": 1.0, "axis": "z", "magnitude": 0.5},
    {"kind": "noise", "target": 2, "start_s": 1.0, "axis": "z", "magnitude": 0.5},
    {"kind": "spoof", "target": 2, "start_s": 1.0, "axis": "z"},
]


@pytest.mark.parametrize("attack", Z_ATTACKS, ids=lambda a: f"{a['kind']}-{a.get('via', '')}")
def test_axis_z_needs_a_3d_swarm_at_load(attack: dict[str, Any]) -> None:
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(_dict(attack=[attack]), source=Path("z.toml"))
    message = str(exc.value)
    assert message.startswith("z.toml: [[attack]] #1 ")
    assert "key 'axis' = \"z\" needs a 3-D swarm" in message and "axes = 2" in message
    assert "\n" not in message


@pytest.mark.parametrize("attack", Z_ATTACKS, ids=lambda a: f"{a['kind']}-{a.get('via', '')}")
def test_axis_z_loads_in_a_3d_swarm(attack: dict[str, Any]) -> None:
    data = _dict(attack=[attack])
    data["swarm"]["axes"] = 3
    s = scenario_from_dict(data)
    spec = s.attacks[0]
    assert spec.axis == "z"
    if spec.kind == "node" and spec.via == "emulator":  # what the agent then computes
        d = disturbance_for(spec, spec.start_ns, s.swarm.axes)
        assert d is not None and list(d) == [0.0, 0.0, 1.0]


def test_the_agents_own_check_agrees_with_the_loader() -> None:
    # the node attack's emulator form is what crashed the agents (in attacks.node)
    data = _dict(attack=[Z_ATTACKS[0]])
    data["swarm"]["axes"] = 3
    spec = scenario_from_dict(data).attacks[0]
    with pytest.raises(ConfigError, match="needs a 3-D swarm"):
        disturbance_for(spec, spec.start_ns, 2)


def test_check_refuses_axis_z_in_2d_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = load_scenario("node-attack").source.read_text()  # type: ignore[union-attr]
    assert 'axis = "x"' in text
    f = _write(tmp_path, text.replace('axis = "x"', 'axis = "z"'), "z2d")
    assert main(["check", f]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "z2d.toml: [[attack]] #1 'node': key 'axis' = \"z\" needs a 3-D swarm" in line


# --------------------------------------------------------------- 2. the scenario name

BAD_NAMES = ["", "-x", "--run-id", ".hidden", "..", "a*b", "a#b", "a?b", "a$b", "a b",
             "../../escape", "a b/c", "a/b", "a\\b", "x" * (NAME_MAX + 1), "été", "a\nb",
             "a:b", "a,b"]
GOOD_NAMES = ["node-attack", "a", "A_1.2-b", "_x", "9lives", "x" * NAME_MAX, "x."]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_bad_names_are_refused_naming_the_key_and_value(name: str) -> None:
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(_dict(name=name), source=Path("n.toml"))
    message = str(exc.value)
    assert message.startswith("n.toml: name must be ") and message.endswith(f"got {name!r}")
    assert "\n" not in message


def test_a_name_that_is_not_a_string_is_refused() -> None:
    with pytest.raises(ConfigError, match="name must be a string, got 3"):
        scenario_from_dict(_dict(name=3))


@pytest.mark.parametrize("name", GOOD_NAMES)
def test_good_names_load_and_make_valid_run_ids(name: str) -> None:
    from bridge.transport.zenoh import keyexpr

    assert scenario_from_dict(_dict(name=name)).name == name
    # the launcher's run id: "<name>-<12 hex>", checked by the Zenoh transport
    keyexpr(f"{name}-{uuid.uuid4().hex[:12]}", 1)
    # the default output directory runs/<name>-<timestamp> stays one level inside runs/
    out = Path("runs") / f"{name}-20261212-120000"
    assert out.parent == Path("runs") and ".." not in out.parts


def test_names_are_what_the_run_id_check_accepts() -> None:
    from bridge.transport.zenoh import keyexpr

    for name in BAD_NAMES:
        if name and not name.startswith(("-", ".")) and len(name) <= NAME_MAX:
            with pytest.raises(ConfigError, match="run id must be"):
                keyexpr(f"{name}-0123456789ab", 1)


def test_a_missing_name_is_the_file_name_made_valid(tmp_path: Path) -> None:
    assert load_scenario(_write(tmp_path, "duration_s = 1.0\n", "plain")).name == "plain"
    s = load_scenario(_write(tmp_path, "duration_s = 1.0\n", "my scen*rio"))
    assert s.name == "my_scen_rio" and is_valid_name(s.name)
    assert scenario_from_dict({}).name == "scenario"


def test_safe_name() -> None:
    assert safe_name("bias-6/circulant:1,2-0.5-t2") == "bias-6_circulant_1_2-0.5-t2"
    assert safe_name("../../escape") == "_.._escape"
    assert safe_name("-x") == "x" and safe_name("") == "scenario" and safe_name("//") == "_"
    assert len(safe_name("y" * 200)) == NAME_MAX
    for text in BAD_NAMES + GOOD_NAMES:
        assert is_valid_name(safe_name(text)), text
    for name in GOOD_NAMES:
        assert safe_name(name) == name


def test_builtin_scenarios_and_battery_runs_still_load() -> None:
    for name in builtin_names():
        assert is_valid_name(load_scenario(name).name)
    runs = 0
    for battery in builtin_batteries():  # load_battery validates every generated run
        for run in load_battery(battery).runs:
            assert is_valid_name(run.scenario["name"]), run.scenario["name"]
            runs += 1
    assert runs > 100


def test_check_refuses_an_escaping_name_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _write(tmp_path, 'name = "../../escape"\n')
    assert main(["check", f]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "name must be" in line and "'../../escape'" in line


# --------------------------------------------------------------- 3. attack before warm-up


def _warnings(data: dict[str, Any]) -> list[str]:
    s = scenario_from_dict(data)
    summary = design_summary(s.swarm, s.vehicle, s.monitor, s.rate_hz, attacks=s.attacks)
    assert summary["feasible"], summary["reasons"]
    warnings: list[str] = summary["warnings"]
    return warnings


def test_an_attack_before_the_monitors_are_ready_is_warned() -> None:
    attacks = [{"kind": "bias", "target": 3, "start_s": 3.0, "magnitude": 0.5},
               {"kind": "node", "target": 2, "start_s": 0.5, "stop_s": 4.0, "magnitude": 1.0}]
    warnings = _warnings(_dict(rate_hz=10, attack=attacks))  # ready after 24 ticks = 2.4 s
    assert warnings == ["attack 2 (node on UAV-2) starts at 0.5 s, before the monitors are "
                        "ready (2.40 s): it may not be isolated"]
    assert _warnings(_dict(rate_hz=50, attack=attacks)) == []  # ready at 0.48 s


def test_an_attack_over_before_the_monitors_are_ready_cannot_be_isolated() -> None:
    attack = {"kind": "noise", "target": 4, "start_s": 0.1, "stop_s": 0.3, "magnitude": 0.5}
    (warning,) = _warnings(_dict(attack=[attack]))
    assert warning.startswith("attack 1 (noise on UAV-4) starts at 0.1 s, before the monitors")
    assert "ends at 0.3 s" in warning


def test_check_prints_the_warm_up_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = load_scenario("node-attack").source.read_text()  # type: ignore[union-attr]
    f = _write(tmp_path, text.replace("rate_hz = 50", "rate_hz = 10"), "slow")
    assert main(["check", f]) == 0
    out = capsys.readouterr().out
    assert re.search(r"warning: attack 1 \(node on UAV-2\) starts at 0\.5 s, before the "
                     r"monitors are ready \(2\.40 s\): it may not be isolated", out), out
    assert main(["check", f, "--json"]) == 0
    import json

    data = json.loads(capsys.readouterr().out)
    assert any(w.startswith("attack 1 (node on UAV-2)") for w in data["warnings"])


# --------------------------------------------------------------- 4. quorum above the degree


def test_a_quorum_above_every_degree_is_warned() -> None:
    data = _dict()
    data["monitor"]["quorum"] = 10
    (warning,) = _warnings(data)
    assert warning.startswith("quorum 10 exceeds the degree of every node (at most 2)")
    assert "no node can ever be removed" in warning
    data["monitor"]["remove"] = False  # no removal: nothing to warn about
    assert _warnings(data) == []
    data["monitor"].update(remove=True, quorum=2)  # every node of the cycle has 2
    assert _warnings(data) == []


def test_a_quorum_above_some_degrees_names_those_nodes() -> None:
    data = _dict()
    data["swarm"] = {"agents": 6, "formation": "hexagon",
                     "edges": [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 1], [1, 3], [1, 4]]}
    data["monitor"]["quorum"] = 3
    (warning,) = _warnings(data)
    assert warning.startswith("quorum 3 exceeds the degree of UAV-2 (2), UAV-5 (2), UAV-6 (2)")
    assert "they can never be removed" in warning


def test_check_prints_the_quorum_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = load_scenario("removal").source.read_text()  # type: ignore[union-attr]
    assert "quorum = 1" in text and "remove = true" in text
    f = _write(tmp_path, text.replace("quorum = 1", "quorum = 10"), "q10")
    assert main(["check", f]) == 0
    assert "warning: quorum 10 exceeds the degree of every node" in capsys.readouterr().out


# --------------------------------------------------------------- 5. a disconnected graph


def test_fax_murray_says_the_graph_is_not_connected() -> None:
    rep = fax_murray(from_edges(6, SPLIT_EDGES), load_scenario("hexagon").vehicle, 50)
    assert not rep.stable
    assert rep.message.startswith("the communication graph is not connected: 3 components "
                                  "{1, 2}, {3, 4}, {5, 6}")
    assert "gains" not in rep.message.split(";")[0] and "pole" not in rep.message
    with pytest.raises(Exception, match="not connected"):
        require_stable(from_edges(6, SPLIT_EDGES), load_scenario("hexagon").vehicle, 50)


def test_an_isolated_node_is_its_own_component() -> None:
    data = _dict()
    data["swarm"] = {"agents": 6, "formation": "circle", "edges": [[1, 2], [2, 3], [3, 1]]}
    s = scenario_from_dict(data)
    rep = fax_murray(swarm_graph(s.swarm), s.vehicle, 50)
    assert "4 components {1, 2, 3}, {4}, {5}, {6}" in rep.message


def test_check_says_not_connected_not_the_gains(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _write(tmp_path, f'name = "split"\n[swarm]\nedges = {SPLIT_EDGES}\n')
    assert main(["check", f]) == 1
    out = capsys.readouterr().out
    infeasible = [line for line in out.splitlines() if "infeasible:" in line]
    assert len(infeasible) == 1, out
    assert "not connected: 3 components {1, 2}, {3, 4}, {5, 6}" in infeasible[0]
    assert "do not stabilise" not in out and "continuous pole" not in out
    assert main(["check", f, "--json"]) == 1
    import json

    data = json.loads(capsys.readouterr().out)
    assert data["graph"]["components"] == SPLIT_EDGES and not data["feasible"]


def test_run_refuses_a_disconnected_graph_before_starting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _write(tmp_path, f'name = "split"\n[swarm]\nedges = {SPLIT_EDGES}\n', "split")
    out = tmp_path / "out"
    assert main(["run", f, "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "split.toml: the communication graph is not connected" in line
    assert "do not stabilise" not in line
    assert not out.exists()  # no process started, nothing written
