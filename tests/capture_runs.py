"""Shared by the capture, replay and report tests: one in-process recorded run per
scenario and pytest session (cached under the session's base temp directory)."""

from __future__ import annotations

from pathlib import Path

SIGNED_REMOVAL = """\
name = "all-topics"
description = "signed bias attack on UAV-2 from 1.5 s, isolated and removed"
duration_s = 4.0
rate_hz = 50
seed = 3
clock = "lockstep"

[swarm]
agents = 6
graph = "circulant:1,2"
formation = "hexagon"

[monitor]
remove = true

[signing]
enabled = true
key = "capture test passphrase"

[[attack]]
kind = "bias"
target = 2
start_s = 1.5
axis = "x"
magnitude = 0.5
keyed = true
"""


def swarm_run(base: Path, name: str, toml_text: str | None = None) -> Path:
    """Run a scenario in process with recorders, merge, write report.json (cached per session)."""
    from bridge.merge import merge
    from bridge.provenance import capture_metadata
    from tools.launcher import run_inprocess
    from tools.run_report import build_report, write_report
    from tools.scenario import load_scenario

    out = base / f"run-{name}"
    if (out / "report.json").exists():
        return out
    out.mkdir(parents=True)
    source = name
    if toml_text is not None:
        (out / "scenario.toml").write_text(toml_text)
        source = str(out / "scenario.toml")
    scenario = load_scenario(source)
    summaries = run_inprocess(scenario, out)
    logs = sorted(out.glob("uav-*.mcap"))
    merge(
        logs,
        out / "capture.mcap",
        metadata=capture_metadata(scenario.name, scenario.toml()),
    )
    write_report(out / "report.json", build_report(scenario, summaries, wall_time_s=None))
    return out


def assert_replay_reaches(run_dir: Path, report: dict, out: Path) -> dict:
    """Merge ``run_dir``'s capture, replay it into ``out`` and check the replay reaches the
    run's decisions (observer, suspect, tick) and alarms; the replay's report."""
    import json

    from tools.cli import main

    assert main(["merge", str(run_dir)]) == 0
    assert main(["replay", str(run_dir / "capture.mcap"), "--out", str(out),
                 "--progress", "off"]) == 0
    replayed: dict = json.loads((out / "report.json").read_text())
    assert [(d["observer"], d["suspect"], d["tick"]) for d in replayed["decisions"]] == [
        (d["observer"], d["suspect"], d["tick"]) for d in report["decisions"]]
    assert replayed["alarms"] == json.loads(json.dumps(report["alarms"]))
    return replayed

