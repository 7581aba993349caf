"""End to end with real agent processes: `mavguard run` -> capture -> replay -> report."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.scenario import SCENARIO_DIR

pytestmark = pytest.mark.slow


ROOT = Path(__file__).resolve().parent.parent


def _mavguard(*args: str, timeout: float, cwd: Path | None = None
              ) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                     else "")  # fmt: skip
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        cwd=cwd,
        env=env,
    )


def test_mavguard_run_capture_replays_to_the_same_decisions(tmp_path: Path) -> None:
    text = (SCENARIO_DIR / "node-attack.toml").read_text()
    text = (
        text.replace("duration_s = 10.0", "duration_s = 2.0")
        .replace('name = "node-attack"', 'name = "node-short"')
        .replace("stop_s = 4.0", "stop_s = 1.5")
    )
    scenario = tmp_path / "node-short.toml"
    scenario.write_text(text)
    run_dir = tmp_path / "run"
    # paths relative to a directory that is not the project's (the agents run in that one)
    done = _mavguard("run", scenario.name, "--out", "run", "--transport", "udp", timeout=90,
                     cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    live = json.loads((run_dir / "report.json").read_text())
    assert live["decisions"]
    # merged while the agents flew (the scene with it), into the messages a merge of their
    # logs and the scene post-pass give now (the same messages in the same order; the copy
    # keeps the logs' own channel records and sequence numbers, so not the same bytes)
    assert live["capture"]["merged"] == "live", live["capture"]
    from bridge.merge import merge
    from tools.run_report import merge_metadata
    from tools.scenario import load_scenario, overrides

    logs = [run_dir / f"uav-{i}.mcap" for i in range(1, 7)]
    ran = overrides(load_scenario(str(scenario)), transport="udp")
    merge(logs, tmp_path / "again.mcap", metadata=merge_metadata(ran))
    from bridge.mcap_reader import read_capture
    from bridge.scene_capture import add_scene_channels  # the run's capture has the scene
    from tools.foxglove_live import scene_config

    add_scene_channels(tmp_path / "again.mcap", scene_config(ran))
    assert [(m.topic, m.log_time_ns, m.publish_time_ns, m.data)
            for m in read_capture(run_dir / "capture.mcap")] == \
        [(m.topic, m.log_time_ns, m.publish_time_ns, m.data)
         for m in read_capture(tmp_path / "again.mcap")]

    info = _mavguard("capture-info", str(run_dir / "capture.mcap"), timeout=30)
    assert info.returncode == 0 and "status    complete" in info.stdout
    for i in range(1, 7):
        assert f"/uav/{i}/rx" in info.stdout and f"/uav/{i}/tx" in info.stdout

    replayed = _mavguard("replay", "run/capture.mcap", "--out", "replay", timeout=60,
                         cwd=tmp_path)  # fmt: skip
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    rep = json.loads((tmp_path / "replay" / "report.json").read_text())

    def key(r: dict) -> list[tuple[int, int, int]]:
        return [(d["observer"], d["suspect"], d["tick"]) for d in r["decisions"]]

    assert key(rep) == key(live)
    assert rep["frames"]["received"] == live["frames"]["received"]

    report = _mavguard("report", str(run_dir), timeout=60)
    assert report.returncode == 0, report.stderr[-2000:]
    for name in ("formation_xy.png", "x_error.png", "residuals_uav1.png", "summary.md"):
        assert (run_dir / name).stat().st_size > 1000
    # a replay's directory: the figures of the capture it read, its own decisions
    report = _mavguard("report", str(tmp_path / "replay"), timeout=60)
    assert report.returncode == 0, report.stderr[-2000:]
    summary = (tmp_path / "replay" / "summary.md").read_text()
    assert summary.startswith("# mavguard replay: node-short")
    assert f"- replayed: {run_dir / 'capture.mcap'} (the figures are its live" in summary
    first = min(rep["decisions"], key=lambda d: d["t_s"])
    assert f"| UAV-{first['observer']} | UAV-2 | {first['t_s']:.3f} |" in summary
    assert (tmp_path / "replay" / "residuals_uav1.png").stat().st_size > 1000


def test_realtime_capture_replays_within_one_tick(tmp_path: Path) -> None:
    """Realtime consumption depends on arrival times; the capture records what each agent
    consumed in which tick, so replay reproduces the run's decisions (within one tick)."""
    text = (SCENARIO_DIR / "node-attack.toml").read_text()
    text = (
        text.replace("duration_s = 10.0", "duration_s = 1.5")
        .replace('name = "node-attack"', 'name = "node-rt"')
        .replace("stop_s = 4.0", "stop_s = 1.2")
        .replace('clock = "lockstep"', 'clock = "realtime"')
    )
    scenario = tmp_path / "node-rt.toml"
    scenario.write_text(text)
    run_dir = tmp_path / "run"
    done = _mavguard("run", str(scenario), "--out", str(run_dir), "--transport", "udp", timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    live = json.loads((run_dir / "report.json").read_text())
    assert live["clock"] == "realtime"
    replayed = _mavguard("replay", "run/capture.mcap", "--out", "replay", timeout=60,
                         cwd=tmp_path)  # fmt: skip
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    rep = json.loads((tmp_path / "replay" / "report.json").read_text())
    got = sorted((d["observer"], d["suspect"], d["tick"]) for d in rep["decisions"])
    want = sorted((d["observer"], d["suspect"], d["tick"]) for d in live["decisions"])
    # the issue allows one tick; the capture holds everything the lagged monitors and
    # their held-data corrections used, so replay gives the very same decisions
    assert want and got == want
