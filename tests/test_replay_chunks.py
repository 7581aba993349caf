"""Replay's chunk loop (numpy sorting of the frames an agent checks, states parsed per
chunk, frames and reports shared within a tick) gives exactly what the per-message
handlers give: on a signed capture with a removal (the neighbours change mid-chunk),
on copies cut at several points, for one and two jobs, and against the live run."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run

from bridge.replay import read_scenario_toml, replay_capture
from tools.scenario import scenario_from_dict


@pytest.fixture(scope="module")
def signed_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SIGNED_REMOVAL)


def _result(capture: Path, **kw) -> str:
    scenario = scenario_from_dict(tomllib.loads(read_scenario_toml(capture)[1]))
    r = replay_capture(capture, scenario, **kw)
    body = {"summaries": r.summaries, "ticks": r.ticks, "complete": r.complete,
            "error": r.error, "messages": r.messages}
    return json.dumps(body, sort_keys=True, default=repr)


def _per_message(capture: Path) -> str:
    """The per-message handlers only: an ``on_frame`` callback turns the chunk loop off."""
    frames = []
    out = _result(capture, on_frame=lambda topic, data, log_ns: frames.append(log_ns))
    assert frames == sorted(frames)
    return out


@pytest.mark.parametrize("cut", [None, 0.35, 0.6, 0.9])
def test_chunk_loop_equals_the_per_message_handlers(signed_run: Path, tmp_path: Path,
                                                    cut) -> None:
    capture = signed_run / "capture.mcap"
    if cut is not None:
        data = capture.read_bytes()
        capture = tmp_path / "cut.mcap"
        capture.write_bytes(data[: int(len(data) * cut)])
    want = _per_message(capture)
    assert _result(capture) == want
    assert _result(capture, jobs=2) == want
    body = json.loads(want)
    frames = [s["frames"] for s in body["summaries"].values()]
    assert all(f["unchecked"] > 0 and f["checked"] > 0 for f in frames)
    if cut is None:
        assert body["complete"] and any(s["removals"] for s in body["summaries"].values())


def test_chunk_loop_reproduces_the_live_decisions_and_counters(signed_run: Path) -> None:
    capture = signed_run / "capture.mcap"
    live = json.loads((signed_run / "report.json").read_text())
    body = json.loads(_result(capture, jobs=2))
    rows = sorted((d["observer"], d["suspect"], d["tick"])
                  for s in body["summaries"].values() for d in s["decisions"])
    assert rows and rows == sorted((d["observer"], d["suspect"], d["tick"])
                                   for d in live["decisions"])
    removed = {r["node"] for s in body["summaries"].values() for r in s["removals"]}
    assert removed == {r["node"] for r in live["removed"]} and removed
    received = sum(s["frames"]["received"] for s in body["summaries"].values())
    assert received == live["frames"]["received"]


def test_a_lagged_capture_replays_alike_both_ways(tmp_path: Path) -> None:
    """Late deliveries (the in-process emulation of realtime deadline misses): lagged
    monitors, MAVGUARD_HELD corrections; the chunk loop and the handlers agree, and both
    reproduce the live decisions exactly (the late table is deterministic)."""
    from bridge.merge import merge
    from bridge.provenance import capture_metadata
    from tools.launcher import run_inprocess
    from tools.scenario import load_scenario

    source = tmp_path / "late.toml"
    source.write_text(SIGNED_REMOVAL.replace('name = "all-topics"', 'name = "late"'))
    scenario = load_scenario(str(source))
    live = run_inprocess(scenario, tmp_path, late=0.05, late_seed=3)
    capture = tmp_path / "capture.mcap"
    merge(sorted(tmp_path.glob("uav-*.mcap")), capture,
          metadata=capture_metadata(scenario.name, scenario.toml(), {"monitor_lag": "6"}))
    want = _per_message(capture)
    assert _result(capture) == want and _result(capture, jobs=2) == want
    body = json.loads(want)
    for i, s in body["summaries"].items():
        assert s["decisions"] == live[int(i)]["decisions"]
        assert s["removals"] == live[int(i)]["removals"]
    assert any(s["decisions"] for s in body["summaries"].values())
