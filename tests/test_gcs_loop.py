"""GCS services in the agent loop, lockstep, in memory: a ground station's write takes
effect, the run stays deterministic, and without writes the services change nothing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
from pymavlink.dialects.v20 import common

from bridge.link import Link
from bridge.replay import replay_capture
from bridge.schemas import SCHEMAS
from bridge.signing import ScenarioTimestamp
from tools.bench.gcs import GCS_SYSID, run_lockstep
from tools.scenario import load_scenario, scenario_from_dict, scenario_table

WRITE_TICK = 100  # 2 s, before the attack (4 s)


def _scenario(duration_s: float = 5.0, signed: bool = False) -> Any:
    table = scenario_table(load_scenario("removal"))
    table["duration_s"] = duration_s
    if signed:
        table["signing"] = {"enabled": True, "key": "loop test key"}
    return scenario_from_dict(table)


def _run(scenario: Any, *, services: bool, write: bytes | None = None,
         out: Path | None = None) -> dict[str, Any]:
    """:func:`tools.bench.gcs.run_lockstep`, the station's ``write`` (a PARAM_SET frame)
    sent at tick :data:`WRITE_TICK`."""
    return run_lockstep(scenario, services=services, write=write, write_tick=WRITE_TICK,
                        out=out)


def _no_removal_write(key: bytes | None = None) -> bytes:
    gcs = common.MAVLink(None, GCS_SYSID, 190)
    if key is not None:  # a station holding the swarm key signs
        gcs.signing.secret_key = key
        gcs.signing.sign_outgoing = True
        gcs.signing.timestamp = ScenarioTimestamp()(WRITE_TICK * 20_000_000)
    # target_system 0: every agent takes it
    return bytes(gcs.param_set_encode(0, 0, b"MON_REMOVE", 0.0,
                                      common.MAV_PARAM_TYPE_INT32).pack(gcs))


def _outcome(run: dict[str, Any]) -> Any:
    return {i: (s["decisions"], s["removals"], s["final_truth"])
            for i, s in run["summaries"].items()}


def test_services_without_a_station_change_no_outcome():
    scenario = _scenario()
    plain, served = _run(scenario, services=False), _run(scenario, services=True)
    assert _outcome(plain) == _outcome(served)
    assert any(s["removals"] for s in plain["summaries"].values())  # UAV-2 was removed
    # with services the station hears the telemetry, without them none
    kinds = {Link(254).receive(f, 0)[0].msg.get_type() for f in _split(served["heard"])}
    assert {"GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS"} <= kinds
    plain_kinds = {Link(254).receive(f, 0)[0].msg.get_type() for f in _split(plain["heard"])}
    assert "GLOBAL_POSITION_INT" not in plain_kinds
    # no agent decodes another's ground-station telemetry (bridge.protocol.GCS_ONLY_MSGIDS)
    for i, s in served["summaries"].items():
        assert s["frames"]["checked"] == plain["summaries"][i]["frames"]["checked"]


def test_a_write_takes_effect_and_the_run_stays_deterministic():
    scenario = _scenario()
    first = _run(scenario, services=True, write=_no_removal_write())
    again = _run(scenario, services=True, write=_no_removal_write())
    assert _outcome(first) == _outcome(again)
    assert first["heard"] == again["heard"]  # byte for byte
    for s in first["summaries"].values():
        assert s["gcs"]["writes"] == 1
        assert s["removals"] == []  # removal off on every agent before the attack
    assert any(s["decisions"] for s in first["summaries"].values())  # still isolated
    for loop in first["loops"]:
        assert loop.core.supervisor.monitor_config.remove is False


def _split(batches: list[bytes]) -> list[bytes]:
    from bridge.framing import split_frames

    return [f for b in batches for f in split_frames(b)]


def test_the_write_is_in_the_capture_and_replays_to_the_same_effect(tmp_path):
    from mcap.reader import make_reader

    scenario = _scenario()
    live = _run(scenario, services=True, write=_no_removal_write(), out=tmp_path)
    capture = tmp_path / "capture.mcap"
    with open(capture, "rb") as f:
        events = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages()
                  if ch.topic.endswith("/decision")]
    writes = [e for e in events if e["event"] == "param"]
    assert sorted(e["observer"] for e in writes) == list(scenario.swarm.ids)
    assert {(e["tick"], e["name"], e["old"], e["new"]) for e in writes} == {
        (WRITE_TICK, "MON_REMOVE", 1.0, 0.0)}
    validator = jsonschema.Draft202012Validator(SCHEMAS["decision"])
    for e in writes:
        validator.validate(e)
    replayed = replay_capture(capture, scenario)
    for i, s in live["summaries"].items():
        again = replayed.summaries[i]
        assert again["decisions"] == s["decisions"]
        assert again["removals"] == s["removals"] == []  # replay removes nobody either
        # the same frames checked as live: the telemetry of others is used by no agent
        assert again["frames"]["checked"] == s["frames"]["checked"]
        assert again["frames"]["unchecked"] == s["frames"]["unchecked"]


def test_a_signed_swarm_obeys_only_a_signed_write():
    scenario = _scenario(signed=True)
    unsigned = _run(scenario, services=True, write=_no_removal_write())
    for s in unsigned["summaries"].values():
        assert s["gcs"]["refused_unsigned"] == 1 and s["gcs"]["writes"] == 0
        assert s["frames"]["unsigned"] == 1  # the link refused the frame as well
    assert any(s["removals"] for s in unsigned["summaries"].values())  # nothing changed
    signed = _run(scenario, services=True, write=_no_removal_write(scenario.signing.key))
    for s in signed["summaries"].values():
        assert s["gcs"]["writes"] == 1 and s["gcs"]["refused_unsigned"] == 0
        assert s["removals"] == []


def test_bench_gcs_runs_one_small_cell():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "tools.bench.gcs", "--scenario", "hexagon",
                           "--duration", "0.5", "--repeats", "1"],
                          cwd=Path(__file__).resolve().parent.parent, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = {line.split()[0] for line in proc.stdout.splitlines()[2:4]}
    assert rows == {"without", "with"} and "% CPU per agent-tick" in proc.stdout
