"""The Foxglove scene of a real ``mavguard run`` (agent processes, lockstep clock), written
by the live merge as it copies the onboard logs: the same messages the post-pass
``add_scene_channels`` gives a merge of those logs, without reading the capture again."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL

from bridge.mcap_reader import CaptureContents, read_capture
from bridge.merge import merge, onboard_logs
from bridge.scene import LOG_TOPIC, SCENE_TOPIC
from bridge.scene_capture import add_scene_channels
from tools.foxglove_live import scene_config
from tools.run_report import merge_metadata
from tools.scenario import load_scenario

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent

Message = tuple[str, int, int, bytes, str, str, dict[str, str]]


def _messages(capture: Path) -> tuple[list[Message], dict[str, dict[str, str]]]:
    """Every message in file order (topic, log and publish time, data, schema name,
    encoding, channel metadata), and the capture's metadata records."""
    info = CaptureContents(capture)
    msgs = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data,
             m.schema.name if m.schema is not None else "", m.channel.message_encoding,
             dict(m.channel.metadata)) for m in read_capture(capture, info)]
    assert info.complete, info.error
    return msgs, info.metadata


def test_a_lockstep_runs_scene_is_written_live_with_the_post_passs_messages(
    tmp_path: Path,
) -> None:
    """4 s, 6 agents, a bias attack isolated and removed (decisions, alarms, removals,
    attack truth and the agents' STATUSTEXT in the log): ``capture.mcap`` of the run,
    message by message, is ``add_scene_channels`` applied to ``merge`` of its onboard
    logs, and its messages are in log-time order."""
    toml = tmp_path / "all-topics.toml"
    toml.write_text(SIGNED_REMOVAL)
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", str(toml), "--clock", "lockstep",
         "--out", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())["capture"]
    assert report["merged"] == "live", report  # the scene came from the live copy
    live, live_meta = _messages(out / "capture.mcap")

    scenario = load_scenario(str(toml))
    again = tmp_path / "again.mcap"
    merged = merge(onboard_logs(out), again, metadata=merge_metadata(scenario))
    added = add_scene_channels(again, scene_config(scenario))
    post, post_meta = _messages(again)

    assert len(live) == len(post) == merged.messages + added.scenes + added.logs + \
        added.locations == report["messages"]
    for k, (a, b) in enumerate(zip(live, post, strict=True)):
        assert a == b, f"message {k}: {a[:3]} != {b[:3]}"
    assert live_meta == post_meta
    assert report["scene"] == {"scenes": added.scenes, "logs": added.logs,
                               "locations": added.locations}
    times = [m[1] for m in live]
    assert times == sorted(times)
    # the run has every kind of log line the scene writes, and 4 s of scenes at 10 Hz
    texts = [json.loads(m[3])["message"] for m in live if m[0] == LOG_TOPIC]
    assert "attack bias on UAV-2 started" in texts
    assert any(t.startswith("UAV-1 isolated UAV-2") for t in texts)
    assert any("alarm: attack detected" in t for t in texts)
    assert any(t.startswith("UAV-2 removed from the formation") for t in texts)
    assert "UAV-1: attack isolated at UAV-2 (comm)" in texts  # an agent's STATUSTEXT
    assert 35 <= sum(m[0] == SCENE_TOPIC for m in live) <= 41
