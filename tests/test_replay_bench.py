"""tools/bench/replay.py still runs (one round on a small capture, end to end included).

It prints figures; this only checks that it runs on today's code and that its table
lists every measurement for the tree it was given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_bench_replay_runs_one_round(tmp_path_factory: pytest.TempPathFactory) -> None:
    capture = swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SIGNED_REMOVAL)
    proc = subprocess.run(
        [sys.executable, "-m", "tools.bench.replay", str(capture / "capture.mcap"),
         "--rounds", "1"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split()[0:2] for line in proc.stdout.splitlines() if " wall " in line]
    assert [" ".join(r) for r in rows] == ["cold 1", "cold 2", "warm 1", "warm 2", "e2e 1",
                                          "e2e 2"]
    assert f"tree {ROOT}" in proc.stdout
