"""The paper's five scenarios on both transports and both clocks, through real agent
processes, each checked against the issue's acceptance (prints a table; not a test).

Every cell is one ``mavguard run`` (``tools.launcher.launch``: one OS process per UAV,
real sockets) scored by ``tools.acceptance``; realtime cells get one tick of slack.
Columns: pass/FAIL (with the first failed check), first isolation after the attack
start, the time until the last neighbour of UAV-2 named it, deadline misses and held
inputs (realtime), wall time. The test suite runs a subset of this matrix
(``tests/test_paper_scenarios.py``); this script is the whole of it.

Usage::

    python -m tools.bench.paper [--scenarios hexagon,node-attack,...]
        [--transports zenoh,udp] [--clocks lockstep,realtime]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.acceptance import CHECKS, TARGET, slack_s  # noqa: E402
from tools.launcher import launch
from tools.scenario import load_scenario, overrides  # noqa: E402


def run_cell(name: str, transport: str, clock: str, tmp: Path) -> dict[str, Any]:
    scenario = overrides(load_scenario(name), transport=transport, clock=clock)
    out = tmp / f"{name}-{transport}-{clock}"
    t0 = time.perf_counter()
    result = launch(scenario, out, quiet=True, record=False)
    wall = time.perf_counter() - t0
    if result.status != 0:
        return {"ok": False, "why": f"exit {result.status}: {result.problems}", "wall": wall}
    report = json.loads((out / "report.json").read_text())
    why = ""
    try:
        CHECKS[name](report, slack_s(clock, scenario.rate_hz))
    except AssertionError as exc:
        why = str(exc).splitlines()[0][:70]
    start = scenario.attacks[0].start_s if scenario.attacks else None
    named = [d for d in report["decisions"] if d["suspect"] == TARGET]
    first = min((d["t_s"] for d in named), default=None)
    by_obs: dict[int, float] = {}
    for d in sorted(named, key=lambda d: d["t_s"]):
        by_obs.setdefault(d["observer"], d["t_s"])
    rt = report["runtime"]
    return {
        "ok": not why, "why": why, "wall": wall,
        "first": None if first is None or start is None else first - start,
        "last": None if len(by_obs) < 2 or start is None else max(by_obs.values()) - start,
        "misses": rt.get("deadline_misses", 0) if clock == "realtime" else None,
        "held": rt.get("missing_inputs", 0),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default=",".join(CHECKS))
    ap.add_argument("--transports", default="zenoh,udp")
    ap.add_argument("--clocks", default="lockstep,realtime")
    args = ap.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print(f"{'scenario':>12} {'transport':>9} {'clock':>8} {'result':>6} {'first s':>7} "
          f"{'all s':>6} {'misses':>6} {'held':>5} {'wall s':>6}  failed check")
    failed = 0
    with tempfile.TemporaryDirectory(prefix="mavguard-paper-") as tmp_name:
        for name in args.scenarios.split(","):
            for transport in args.transports.split(","):
                for clock in args.clocks.split(","):
                    r = run_cell(name, transport, clock, Path(tmp_name))
                    failed += not r["ok"]
                    print(f"{name:>12} {transport:>9} {clock:>8} "
                          f"{'pass' if r['ok'] else 'FAIL':>6} {_f(r.get('first'), 7)} "
                          f"{_f(r.get('last'), 6)} {_n(r.get('misses'))} {_n(r.get('held'), 5)} "
                          f"{r['wall']:6.1f}  {r['why']}", flush=True)
    print(f"\n{failed} of the cells failed their acceptance")
    return 0


def _f(value: float | None, width: int) -> str:
    return f"{value:{width}.2f}" if value is not None else f"{'-':>{width}}"


def _n(value: int | None, width: int = 6) -> str:
    return f"{value:{width}d}" if value is not None else f"{'-':>{width}}"


if __name__ == "__main__":
    raise SystemExit(main())
