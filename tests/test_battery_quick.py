"""The quick battery (tools/battery/quick.toml) in CI: the claims of docs/detection.md hold.

The battery runs through ``mavguard sweep`` itself (in-process lockstep runs on worker
processes, real MAVLink frames and attack stages). Asserted: isolation 100 % at or
above every claimed minimum magnitude, zero false alarms in the attack-free runs and
before the attack starts, a keyless spoofer against a signed swarm is prevented
(rejected, never reaches the monitors), and every output file is written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from agents.errors import ConfigError
from tools.battery import RunSpec, expand, load_battery
from tools.cli import main
from tools.sweep import summarise
from tools.sweep_run import score


@pytest.fixture(scope="module")
def quick(quick_sweep: dict[str, Any]) -> dict[str, Any]:
    doc = quick_sweep["doc"]
    assert doc["summary"]["error_count"] == 0, doc["summary"]["errors"][:1]
    assert quick_sweep["status"] == 0
    assert (quick_sweep["out"] / "detection_probability.png").stat().st_size > 1000
    return doc


@pytest.mark.slow
def test_claims_hold(quick: dict[str, Any]) -> None:
    claims = quick["summary"]["claims"]
    assert set(claims) == set(load_battery("quick").claims)
    for family, c in claims.items():
        assert c["ok"], f"{family}: {c['isolated']}/{c['runs']} isolated at >= {c['claim']}"


@pytest.mark.slow
def test_no_false_alarm(quick: dict[str, Any]) -> None:
    fa = quick["summary"]["false_alarms"]
    assert fa and all(e["free_alarms"] == 0 and e["pre_attack_alarms"] == 0 for e in fa.values())
    assert sum(e["free_runs"] for e in fa.values()) >= 2
    assert quick["summary"]["error_count"] == 0


@pytest.mark.slow
def test_keyless_spoofer_against_signing_is_prevented(quick: dict[str, Any]) -> None:
    runs = [r for r in quick["runs"] if r["family"] == "spoof/keyless-signed"]
    assert runs and all(r["prevented"] and r["rejected"] > 0 and not r["detected"] for r in runs)


@pytest.mark.slow
def test_bias_within_two_ticks(quick: dict[str, Any]) -> None:
    rows = [r for r in quick["summary"]["rows"] if r["family"] in ("bias", "noise")]
    assert rows and all(r["latency_median_ticks"] <= 2.0 for r in rows)


def _run(kind: str = "bias", target: int = 2) -> RunSpec:
    return RunSpec(0, kind, kind, "magnitude", 0.1, "6/cycle", (0.0, 0.0), True, target, 1,
                   1.0, 3.0, False, {})


def _report(decisions: list[dict[str, Any]], alarms: list[dict[str, Any]] = (),  # type: ignore[assignment]
            rejected: int = 0) -> dict[str, Any]:
    return {"monitor_ready_s": 0.5, "decisions": decisions, "alarms": list(alarms),
            "duration_s": 3.0, "runtime": {"missing_inputs": 0}, "frames": {"rejected": rejected}}


CYCLE6 = [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (1, 6)]


def _d(obs: int, sus: int, t: float) -> dict[str, Any]:
    return {"observer": obs, "suspect": sus, "t_s": t, "class": "comm"}


def test_score_isolation_definition() -> None:
    ok = score(_run(), _report([_d(1, 2, 1.02), _d(3, 2, 1.04)]), CYCLE6)
    assert ok["isolated"] and ok["latency_s"] == pytest.approx(0.02)
    assert ok["isolation_latency_s"] == pytest.approx(0.04)
    partial = score(_run(), _report([_d(1, 2, 1.02)]), CYCLE6)
    assert not partial["isolated"] and partial["partial"] and partial["detected"]
    wrong = score(_run(), _report([_d(1, 2, 1.02), _d(3, 2, 1.02), _d(4, 3, 1.1)]), CYCLE6)
    assert not wrong["isolated"] and wrong["honest_named"] and wrong["wrong"] == [[4, 3]]
    early = score(_run(), _report([_d(1, 2, 0.8), _d(1, 2, 1.02), _d(3, 2, 1.02)]), CYCLE6)
    assert early["false_alarms"] == 1 and early["exposure_s"] == pytest.approx(0.5)
    prevented = score(_run(), _report([], rejected=100), CYCLE6)
    assert prevented["prevented"] and not prevented["missed"]
    missed = score(_run(), _report([]), CYCLE6)
    assert missed["missed"] and not missed["prevented"]


def test_summary_minimum_needs_every_larger_value() -> None:
    def res(value: float, isolated: bool) -> dict[str, Any]:
        return {"index": 0, "family": "bias", "kind": "bias", "sweep": "magnitude",
                "value": value, "noise": [0.0, 0.0], "default_noise": True, "isolated": isolated,
                "detected": True, "partial": False, "honest_named": not isolated,
                "prevented": False, "missed": False, "latency_s": 0.02,
                "isolation_latency_s": 0.02, "missing_inputs": 0, "rejected": 0,
                "exposure_s": 0.5, "false_alarms": 0, "swarm": "6/cycle", "seed": 1}

    s = summarise([res(1e-4, True), res(1e-3, False), res(1e-2, True), res(1.0, True)])
    assert s["minimum"]["bias"]["value"] == 1e-2
    assert s["false_alarms"]["0/0"]["hours"] == pytest.approx(2.0 / 3600)


def test_battery_expansion_and_errors(tmp_path: Path) -> None:
    b = expand({"swarm": [{"agents": 4, "graph": "cycle"}], "free": {"seeds": 2, "duration_s": 5},
                "attack": [{"kind": "bias", "values": [0.1, 1.0], "targets": "all"}]})
    assert sum(r.kind == "free" for r in b.runs) == 2
    attacks = [r for r in b.runs if r.kind == "bias"]
    assert sorted({r.target for r in attacks}) == [1, 2, 3, 4] and len(attacks) == 8
    assert len({r.seed for r in b.runs}) == len(b.runs)
    with pytest.raises(ConfigError, match="unknown key"):
        expand({"swarm": [{"agents": 4}], "swram": []})
    bad = tmp_path / "bad.toml"
    bad.write_text('[[swarm]]\nagents = 4\n[[attack]]\nkind = "bias"\nvalues = [1]\nmagic = 2\n')
    assert main(["sweep", "--battery", str(bad), "--list"]) == 2  # every run is validated
    assert main(["sweep", "--battery", "nosuchbattery"]) == 2


# Reproducers of the two ways honest agents are named in the full battery
# (docs/detection.md, "Why honest nodes were named"); owners: agents.isolation /
# agents.supervisor. Both were named honest relays before the onset rule (agents.onset):
# an observer does not isolate a neighbour that saw the anomaly before it did.

_REPRODUCERS = {
    "near-threshold-flicker": {
        "name": "flicker", "duration_s": 3.0, "rate_hz": 50, "seed": 7949,
        "swarm": {"agents": 6, "graph": "cycle", "formation": "hexagon"},
        "monitor": {"remove": False},
        "attack": [{"kind": "node", "via": "emulator", "target": 4, "start_s": 1.0,
                    "magnitude": 1e-3}]},
    "multi-path-wavefront": {
        "name": "multipath", "duration_s": 3.0, "rate_hz": 50, "seed": 23937,
        "swarm": {"agents": 10, "formation": "circle",
                  "edges": [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9],
                            [9, 10], [1, 10], [1, 6], [3, 8]]},
        "monitor": {"remove": False},
        "attack": [{"kind": "bias", "target": 5, "start_s": 1.0, "magnitude": 1.0}]},
}


@pytest.mark.parametrize("case", list(_REPRODUCERS))
def test_reproducer_names_no_honest_agent(case: str) -> None:
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict

    scenario = scenario_from_dict(_REPRODUCERS[case])
    report = build_report(scenario, run_inprocess(scenario), wall_time_s=None)
    target = scenario.attacks[0].target
    assert report["decisions"], "the attack must be detected"
    assert {d["suspect"] for d in report["decisions"]} == {target}


@pytest.mark.slow
def test_claims_hold_with_emulated_deadline_misses(tmp_path: Path) -> None:
    """``--late``: 2 % of deliveries a tick late, realtime monitor lag; the exact model of
    held data keeps every claim and nobody honest is named (docs/design.md, "Held data")."""
    out = tmp_path / "late"
    status = main(["sweep", "--battery", "quick", "--jobs", "2", "--late", "0.02",
                   "--out", str(out)])
    doc = json.loads((out / "sweep.json").read_text())
    assert status == 0 and doc["summary"]["late_inputs_probability"] == 0.02
    for family, c in doc["summary"]["claims"].items():
        assert c["ok"], f"{family}: {c['isolated']}/{c['runs']} isolated at >= {c['claim']}"
    assert not any(r.get("honest_named") for r in doc["runs"])
    assert sum(r["missing_inputs"] for r in doc["runs"]) > 100  # data were held
    fa = doc["summary"]["false_alarms"]
    assert all(e["free_alarms"] == 0 and e["pre_attack_alarms"] == 0 for e in fa.values())


def test_sweep_rejects_a_bad_late_probability(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", "--battery", "quick", "--late", "1.5"]) == 2
    assert "--late must be in [0, 1)" in capsys.readouterr().err
