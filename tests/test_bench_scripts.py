"""The benchmark scripts added for realtime and acceptance still run (a small cell each).

They print figures, they are not tests of speed: these only check that a script runs
end to end on today's code and that its table says what was run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str, timeout: float = 120) -> str:
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_bench_misses_runs_one_cell() -> None:
    out = _run("-m", "tools.bench.misses", "--seeds", "1", "--rates", "0.01",
               "--scenarios", "node-attack")
    row = [line.split() for line in out.splitlines() if line.strip().startswith("node-attack")]
    assert len(row) == 1 and row[0][1] == "0.010"
    assert row[0][2].endswith("%") and float(row[0][2].rstrip("%")) > 0  # inputs were late


@pytest.mark.slow
def test_bench_paper_runs_one_cell() -> None:
    out = _run("-m", "tools.bench.paper", "--scenarios", "hexagon", "--transports", "udp",
               "--clocks", "lockstep")
    assert "hexagon       udp lockstep   pass" in out
    assert "0 of the cells failed" in out


def test_bench_machine_lockstep_runs_small_barriers() -> None:
    out = _run("-m", "tools.bench.machine", "--lockstep", "--sizes", "3", "--work-us", "0,50",
               "--fanout", "all,ring", "--ticks", "200", timeout=60)
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["3"]]
    assert [(r[1], r[2]) for r in rows] == [("all", "0"), ("all", "50"),
                                            ("ring", "0"), ("ring", "50")]
    for r in rows:
        ticks_per_s, speed = float(r[3]), float(r[4])
        assert ticks_per_s > 0 and abs(speed - ticks_per_s / 50) < 0.1


def test_bench_monitor_removal_redesigns_every_remaining_observer() -> None:
    out = _run("-m", "tools.bench.monitor", "--removal", "--sizes", "6", "8",
               "--graphs", "circulant:1,2", timeout=60)
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["6"], ["8"])]
    assert [(r[0], r[2], r[3]) for r in rows] == [("6", "3", "5"), ("8", "4", "7")]
    for r in rows:
        total, median, worst = float(r[4]), float(r[5]), float(r[6])
        assert 0 < median <= worst <= total
