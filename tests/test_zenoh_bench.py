"""tools/bench/zenoh.py still runs end to end (one small round; figures, not a speed test)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_bench_zenoh_runs_a_small_round() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "tools.bench.zenoh", "--rounds", "1", "--ticks", "120",
         "--agents", "3", "--variants", f"transport:{ROOT},fifo+rt1"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if "us CPU/agent-tick" in line]
    assert len(rows) == 2 and all("misses 0" in r for r in rows), proc.stdout
    assert "failed" not in proc.stdout
