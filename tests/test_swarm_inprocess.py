"""The whole swarm in one process over the memory transport, same AgentLoop as live agents."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from tools.launcher import run_inprocess
from tools.run_report import build_report
from tools.scenario import load_scenario


@pytest.fixture(scope="module")
def hexagon_report() -> dict:
    s = load_scenario("hexagon")
    return build_report(s, run_inprocess(s), wall_time_s=None)


def test_hexagon_forms_from_random_starts(hexagon_report: dict) -> None:
    fe = hexagon_report["formation_error_m"]
    assert fe["max"] > 1.0  # random starts within 3 m: far from the formation at t = 0
    assert fe["final"] < 0.05
    assert hexagon_report["decisions"] == [] and hexagon_report["alarms"] == []
    assert hexagon_report["monitor_ready_s"] is not None
    assert hexagon_report["monitor_ready_s"] <= 1.0


def test_every_frame_is_accepted_and_counted(hexagon_report: dict) -> None:
    fr = hexagon_report["frames"]
    # 6 agents x 500 ticks: state + report + marker each tick (no report at tick 0) + 10 heartbeats
    assert fr["sent"] == 6 * (500 * 3 - 1 + 10)
    # sparse fan-out, as the agent processes: the two neighbours hear every frame, the
    # others nothing (no swarm-wide frame in an attack-free run; host marks stand in)
    assert fr["received"] == 2 * fr["sent"]
    detail = fr["detail"]
    # the neighbours' markers are recorded but not decoded
    assert detail["accepted"] == detail["checked"] == fr["received"] - detail["unchecked"]
    assert detail["unchecked"] == 6 * 2 * 500
    assert fr["rejected"] == 0 and fr["malformed"] == 0


def test_node_attack_isolated_by_the_neighbours() -> None:
    s = load_scenario("node-attack")
    rep = build_report(s, run_inprocess(s), wall_time_s=None)
    named = {(d["observer"], d["suspect"]) for d in rep["decisions"]}
    assert named == {(1, 2), (3, 2)}
    first = min(d["t_s"] for d in rep["decisions"])
    assert 0.5 <= first <= 1.5


def test_signed_and_deterministic(tmp_path: Path) -> None:
    s = load_scenario("hexagon")
    s = dataclasses.replace(s, duration_s=2.0,
                            signing=dataclasses.replace(s.signing, enabled=True))
    a = run_inprocess(s)
    b = run_inprocess(s, out_dir=tmp_path)
    for i in s.swarm.ids:
        assert a[i]["truth"] == b[i]["truth"]
        assert a[i]["frames"] == b[i]["frames"]
        assert a[i]["frames"]["accepted"] == a[i]["frames"]["checked"] > 0
    logs = sorted(p.name for p in tmp_path.glob("uav-*.mcap"))
    assert logs == [f"uav-{i}.mcap" for i in range(1, 7)]


def test_onboard_logs_hold_schema_valid_records(tmp_path: Path) -> None:
    import json

    import jsonschema

    from bridge.mcap_reader import read_capture
    from bridge.recorder import topic_family
    from bridge.schemas import SCHEMAS

    s = load_scenario("removal")
    s = dataclasses.replace(s, duration_s=5.0)
    run_inprocess(s, out_dir=tmp_path)
    families: dict[str, int] = {}
    # one checked validator per schema (jsonschema.validate checks the schema itself
    # again on every call: 15 s of this test's 16)
    validators: dict[str, Any] = {}
    for family, schema in SCHEMAS.items():
        cls = jsonschema.validators.validator_for(schema)
        cls.check_schema(schema)
        validators[family] = cls(schema)
    for i in s.swarm.ids:
        for msg in read_capture(tmp_path / f"uav-{i}.mcap"):
            family = topic_family(msg.topic)
            families[family] = families.get(family, 0) + 1
            if family not in ("tx", "rx"):
                validators[family].validate(json.loads(msg.data))
    for family in ("tx", "rx", "state", "truth", "residual", "decision", "graph", "attack"):
        assert families.get(family, 0) > 0, family


def test_late_frames_emulate_realtime_misses_one_tick_late() -> None:
    from bridge.inprocess import run_swarm_inprocess

    s = dataclasses.replace(load_scenario("hexagon"), duration_s=1.0)
    base = run_swarm_inprocess(s)
    late_at = {(1, 2, 30), (1, 2, 31), (4, 5, 40)}
    got = run_swarm_inprocess(s, late=lambda r, snd, t: (r, snd, t) in late_at)
    # each late (receiver, neighbour, tick) is one missing input at that receiver only
    assert got[1]["runtime"]["missing_inputs"] == 2
    assert got[4]["runtime"]["missing_inputs"] == 1
    assert all(got[i]["runtime"]["missing_inputs"] == 0 for i in (2, 3, 5, 6))
    # the frames are not lost: every agent received as many frames as without misses
    assert [got[i]["frames"]["received"] for i in got] == [base[i]["frames"]["received"]
                                                           for i in base]
    # UAV-1 stepped on held data: its trajectory leaves the undisturbed one
    assert got[1]["final_truth"] != base[1]["final_truth"]


def test_end_of_run_summary_lists_who_isolated_whom() -> None:
    from tools.run_report import _decision_lines

    s = load_scenario("node-attack")
    lines = _decision_lines(build_report(s, run_inprocess(s), wall_time_s=None))
    assert lines == ["    UAV-1 isolates UAV-2 at 0.54 s (node)",
                     "    UAV-3 isolates UAV-2 at 0.54 s (node)"]
    many = {"decisions": [{"observer": 1, "suspect": 2, "t_s": i / 50, "class": "comm"}
                          for i in range(9)],
            "removed": [{"node": 2, "t_s": 0.3}]}
    lines = _decision_lines(many)
    assert len(lines) == 8 and lines[-2] == "    ... 3 more in report.json"
    assert lines[-1] == "    UAV-2 removed from the formation at 0.30 s"


def test_end_of_run_summary_shows_what_the_lagged_monitor_made_of_late_inputs() -> None:
    from tools.run_report import _realtime_lines

    rt = {"deadline_misses": 45, "deadline_miss_rate": 0.0075, "held_sent": 42,
          "beyond_lag": 1,
          "monitor_lag_ticks": 6, "latency_p99_ms_max": 12.5}
    assert _realtime_lines({"clock": "realtime", "runtime": rt}) == [
        "  realtime: 45 late inputs (0.8%), 42 held-data corrections sent, 1 beyond the "
        "6-tick monitor lag; state latency p99 12.5 ms"]
    assert _realtime_lines({"clock": "lockstep", "runtime": rt}) == []
    behind = {**rt, "late_ticks": 1200, "ticks_planned": 500}
    lines = _realtime_lines({"clock": "realtime", "runtime": behind, "agents": [1, 2, 3]})
    assert len(lines) == 2 and lines[1].startswith("  realtime: 80% of the agent-ticks started")
    fine = {**behind, "late_ticks": 700}  # under half of 1500 agent-ticks
    assert len(_realtime_lines({"clock": "realtime", "runtime": fine, "agents": [1, 2, 3]})) == 1
