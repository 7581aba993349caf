"""Attack spec parsing: scenario tables and KIND:key=value specs."""

from __future__ import annotations

import pytest

from agents.errors import ConfigError
from attacks.spec import AttackSpec, parse_attack_cli, parse_attack_table

AGENTS = (1, 2, 3, 4, 5, 6)


def table(**kw: object) -> AttackSpec:
    return parse_attack_table(kw, agents=AGENTS, duration_s=10.0)


def test_paper_node_attack_table() -> None:
    spec = table(kind="node", target=2, start_s=0.5, stop_s=4.0, axis="x", magnitude=1.0,
                 via="emulator", keyed=True)
    assert spec == AttackSpec("node", 2, 0.5, 4.0, "x", 1.0, "emulator", True, spec.params)
    assert spec.active(500_000_000) and not spec.active(4_000_000_000)
    assert not spec.active(499_999_999)
    assert spec.axis_fields == ("x",)


def test_defaults_per_kind() -> None:
    assert table(kind="bias", target=2, magnitude=0.5).stop_s is None
    assert table(kind="bias", target=2, magnitude=0.5).via == "outbound"
    assert table(kind="node", target=2, magnitude=1.0).via == "emulator"
    d = table(kind="delay", target=2)
    assert d.params["delay_s"] == 0.2 and d.params["jitter_s"] == 0.0 and d.via == "outbound"
    assert table(kind="drop", target=2).params["probability"] == 1.0
    s = table(kind="spoof", target=2)
    assert s.keyed is False and s.magnitude == 1.0 and s.via == "mesh"
    assert s.params["poison_timestamp"] is False
    r = table(kind="replay", target=2, start_s=0.5)
    assert r.params["record_s"] == 0.5 and r.params["replay_lag_s"] is None
    assert table(kind="drop", target=2, direction="inbound").via == "inbound"


def test_cli_spec() -> None:
    spec = parse_attack_cli("bias:axis=x,magnitude=0.5", target=3)
    assert (spec.kind, spec.target, spec.axis, spec.magnitude) == ("bias", 3, "x", 0.5)
    drop = parse_attack_cli("drop:probability=0.3")
    assert drop.target is None and drop.params["probability"] == 0.3
    spoof = parse_attack_cli("spoof:poison_timestamp=true,magnitude=2", target=2)
    assert spoof.params["poison_timestamp"] is True and spoof.magnitude == 2.0
    assert parse_attack_cli("drop").kind == "drop"


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"kind": "laser", "target": 2}, "unknown kind"),
        ({"target": 2}, "'kind'"),
        ({"kind": "bias", "target": 2}, "'magnitude' is missing"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "colour": 1}, "unknown key 'colour'"),
        ({"kind": "drop", "target": 2, "axis": "x"}, "unknown key 'axis'"),
        ({"kind": "bias", "target": 9, "magnitude": 1}, "'target' = 9 is not in the swarm"),
        ({"kind": "bias", "magnitude": 1}, "'target' is missing"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "start_s": 12}, "'start_s'"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "stop_s": 11}, "'stop_s'"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "start_s": 3, "stop_s": 2}, "'stop_s'"),
        ({"kind": "bias", "target": 2, "magnitude": "big"}, "'magnitude' must be a number"),
        ({"kind": "noise", "target": 2, "magnitude": -1}, "'magnitude' must be >= 0"),
        ({"kind": "drop", "target": 2, "probability": 1.5}, "'probability'"),
        ({"kind": "node", "target": 2, "magnitude": 1, "via": "radio"}, "'via'"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "axis": "w"}, "'axis'"),
        ({"kind": "bias", "target": 2, "magnitude": 1, "keyed": "yes"}, "'keyed'"),
        ({"kind": "replay", "target": 2}, "'start_s' must be > 0"),
        ({"kind": "delay", "target": 2, "delay_s": -0.1}, "'delay_s'"),
        ({"kind": "delay", "target": 2, "direction": "sideways"}, "'direction'"),
        ({"kind": "noise", "target": 2, "magnitude": 1, "seed": -3}, "'seed'"),
    ],
)
def test_bad_tables_name_the_key(kw: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_attack_table(kw, agents=AGENTS, duration_s=10.0)
    message = str(err.value)
    assert needle in message and "\n" not in message


@pytest.mark.parametrize(
    "text", ["laser:x=1", "bias", "bias:magnitude", "bias:magnitude=1,magnitude=2",
             "drop:probability=0.3,target=4"],
)
def test_bad_cli_specs(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_attack_cli(text, target=2)


def test_spec_is_hashable_picklable_and_read_only() -> None:
    import copy
    import pickle

    spec = parse_attack_cli("delay:delay_s=0.1,jitter_s=0.02", target=2)
    assert pickle.loads(pickle.dumps(spec)) == spec and copy.deepcopy(spec) == spec
    assert hash(spec) == hash(parse_attack_cli("delay:jitter_s=0.02,delay_s=0.1", target=2))
    with pytest.raises(TypeError):
        spec.params["delay_s"] = 1.0  # type: ignore[index]
    assert spec.as_dict()["delay_s"] == 0.1
