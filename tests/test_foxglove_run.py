"""``mavguard run --foxglove`` watched by a real WebSocket client; its capture carries the
Foxglove channels. Skipped while ``mavguard run`` has no ``--foxglove`` option."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("websockets")

from bridge.scene import LOG_TOPIC, SCENE_TOPIC  # noqa: E402

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = """\
name = "fox-run"
duration_s = 3.0
rate_hz = 50
seed = 1
clock = "realtime"
transport = "udp"

[swarm]
agents = 6
graph = "circulant:1,2"
formation = "hexagon"

[[attack]]
kind = "bias"
target = 2
start_s = 1.0
axis = "x"
magnitude = 0.5
"""


def _has_option() -> bool:
    import argparse

    from tools.commands.run import add_parser

    parser = add_parser(argparse.ArgumentParser().add_subparsers())
    return any("--foxglove" in a.option_strings for a in parser._actions)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_run_serves_foxglove_and_records_the_scene(tmp_path: Path) -> None:
    if not _has_option():
        pytest.skip("mavguard run has no --foxglove option (tools.launcher hook)")
    from foxglove_client import advertised, collect, connect, subscribe
    from mcap.reader import make_reader

    (tmp_path / "s.toml").write_text(SCENARIO)
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", str(tmp_path / "s.toml"), "--out",
         str(tmp_path / "out"), "--quiet", "--foxglove", f"127.0.0.1:{port}"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        with connect(f"ws://127.0.0.1:{port}", timeout_s=60.0) as ws:
            channels = advertised(ws, [SCENE_TOPIC, LOG_TOPIC])
            subs = subscribe(ws, channels, [SCENE_TOPIC, LOG_TOPIC])
            got = collect(ws, subs, lambda g: bool(g[SCENE_TOPIC]) and any(
                "UAV-2" in b["message"] for _, b in g[LOG_TOPIC]), 60.0)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert got[SCENE_TOPIC], err
    ids = [e["id"] for e in got[SCENE_TOPIC][-1][1]["entities"]]
    assert ids[:6] == [f"uav-{i}" for i in range(1, 7)]
    assert any("UAV-2" in b["message"] for _, b in got[LOG_TOPIC])
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["decisions"] and {d["suspect"] for d in report["decisions"]} == {2}
    names = {}
    with (tmp_path / "out" / "capture.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            names[ch.topic] = summary.schemas[ch.schema_id].name if ch.schema_id else ""
    assert names[SCENE_TOPIC] == "foxglove.SceneUpdate"
    assert names[LOG_TOPIC] == "foxglove.Log"
    assert names["/uav/1/location"] == "foxglove.LocationFix"
