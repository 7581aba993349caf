"""The in-process runner carries out a scenario's ``[[fault]]`` tables as an agent host does.

One lockstep run with a restart, a hang, a radio silence and a crash (``test_faults.FAULTS``)
in process and in host processes of three agents: the same flight for every agent, the
crashed one's records aside."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_faults import FAULTS, ROOT

from tools.launcher import run_inprocess
from tools.scenario import load_scenario


@pytest.mark.slow
def test_the_in_process_runner_flies_the_faults_as_a_host_does(tmp_path: Path) -> None:
    path = tmp_path / "hex-faults.toml"
    path.write_text(FAULTS)
    scenario = load_scenario(str(path))
    logs = tmp_path / "inproc"
    logs.mkdir()
    inproc = run_inprocess(scenario, logs)
    out = tmp_path / "k3"
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", str(path), "--out", str(out), "--quiet",
         "--agents-per-process", "3"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    hosted = {i: json.loads((out / f"uav-{i}.json").read_text()) for i in scenario.swarm.ids}
    # the faults happened in process: the crash stopped agent 4, the restart's fresh agent 6
    # started at its rejoin tick with a log of its own, the silent agent lost frames, the
    # hung one was named by its neighbours from missing data
    assert inproc[4]["crashed_tick"] == hosted[4]["crashed_tick"] == 250
    assert inproc[6]["start_tick"] == 45
    assert (logs / "uav-6.rejoined-45.mcap").exists()
    assert inproc[5]["frames"]["radio_lost"] > 0
    for neighbour in (1, 3):
        assert 2 in {d["suspect"] for d in inproc[neighbour]["decisions"]}
    for i in (1, 2, 3, 5, 6):
        for key in ("truth", "decisions", "alarms", "removals", "missing"):
            assert inproc[i][key] == hosted[i][key], (i, key)
