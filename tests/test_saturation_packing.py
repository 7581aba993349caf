"""Saturation through real agent processes: the lockstep results are the same for one agent
per process and for ``--agents-per-process auto`` (the ``MAVGUARD_SATURATION`` frames are
swarm-wide: the UDP fan-out sends them, and the tick's marker, to every agent)."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from test_saturation import saturation_frames

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = """name = "saturation-packing"
duration_s = 2.0
seed = 1
clock = "lockstep"

[swarm]
agents = 6
initial = "random"
initial_spread_m = 3.0

[vehicle]
max_accel = 3.0
process_noise = 0.05
sensor_noise_m = 0.01

[monitor]
remove = false

[[attack]]
kind = "bias"
target = 3
start_s = 1.0
magnitude = 0.5
"""


def _run(scenario: Path, per_process: str, out: Path) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", str(scenario), "--out", str(out), "--quiet",
         "--transport", "udp", "--agents-per-process", per_process],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    truth = {i: json.loads((out / f"uav-{i}.json").read_text())["truth"]
             for i in report["agents"]}
    return {"report": report, "truth": truth}


@pytest.mark.slow
def test_saturated_lockstep_results_do_not_depend_on_the_packing(tmp_path: Path) -> None:
    scenario = tmp_path / "saturation-packing.toml"
    scenario.write_text(SCENARIO)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {k: pool.submit(_run, scenario, k, tmp_path / f"k-{k}") for k in ("1", "auto")}
        runs = {k: f.result() for k, f in futures.items()}
    one, auto = runs["1"], runs["auto"]
    assert {d["suspect"] for d in one["report"]["decisions"]} == {3}
    assert all(e["t_s"] >= 1.0 for e in one["report"]["decisions"] + one["report"]["alarms"])
    assert auto["report"]["runtime"]["processes"] < one["report"]["runtime"]["processes"]
    for key in ("decisions", "alarms", "removed", "formation_error_m", "final_truth",
                "monitor_ready_s"):
        assert one["report"][key] == auto["report"][key], key
    assert one["report"]["frames"]["per_agent"] == auto["report"]["frames"]["per_agent"]
    assert one["truth"] == auto["truth"]
    # the du frames went over the wire, the same ones in both
    counts = [saturation_frames(tmp_path / f"k-{k}" / "capture.mcap") for k in ("1", "auto")]
    assert counts[0] > 0 and counts[0] == counts[1]
