"""Benchmark of ``mavguard replay``: code trees compared interleaved (prints figures).

Target (issue 5): replay of the 6-agent, 10 s capture >= 50x real time (<= 0.2 s).

For each capture and each code tree (``--tree DIR``, default this checkout; give the
old code as a second tree, e.g. a ``git worktree``), rounds alternate the trees
(A B A B ...) so that the load of a shared machine hits all alike; each round is one
fresh interpreter in that tree measuring, after one untimed replay (imports):

* ``cold 1`` / ``cold 2``: ``replay_capture(..., jobs=1|2)`` with the monitor designs
  not memoised (``agents.monitor.design_bank`` cleared), as in a fresh ``mavguard replay``;
* ``warm 1`` / ``warm 2``: designs memoised;

wall and CPU seconds (this process; ``+w`` the forked worker's CPU from rusage); and
``e2e 1`` / ``e2e 2``: ``python -m tools.cli replay CAPTURE --jobs N`` as a subprocess,
wall and CPU (children rusage) including interpreter start-up and imports. Printed:
min / median / max over the rounds, and the speed-up over real time of the median wall.

Usage: ``python -m tools.bench.replay CAPTURE... [--tree DIR]... [--rounds 5]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_PROBE = r"""
import gc, json, resource, sys, time, tomllib
from bridge.replay import read_scenario_toml, replay_capture
from tools.scenario import scenario_from_dict
import agents.monitor as monitor

cap = sys.argv[1]
scenario = scenario_from_dict(tomllib.loads(read_scenario_toml(cap)[1]))
replay_capture(cap, scenario)  # imports, lazy imports
out = {}
for name, jobs, cold in (("cold 1", 1, True), ("cold 2", 2, True),
                         ("warm 1", 1, False), ("warm 2", 2, False)):
    if cold:
        monitor.design_bank.cache_clear()
    else:
        replay_capture(cap, scenario)  # every design memoised in this process
    gc.collect()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0, c0 = time.perf_counter(), time.process_time()
    replay_capture(cap, scenario, jobs=jobs)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    worker = (after.ru_utime + after.ru_stime) - (kids.ru_utime + kids.ru_stime)
    out[name] = (wall, cpu, worker)
print(json.dumps(out))
"""


def _probe(tree: Path, capture: Path) -> dict[str, tuple[float, float, float]]:
    done = subprocess.run([sys.executable, "-c", _PROBE, str(capture)], cwd=tree,
                          capture_output=True, text=True, timeout=300, check=True)
    result: dict[str, tuple[float, float, float]] = json.loads(done.stdout.splitlines()[-1])
    return result


def _end_to_end(tree: Path, capture: Path, jobs: int, out: Path) -> tuple[float, float, float]:
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(capture), "--out",
                    str(out), "--jobs", str(jobs), "--progress", "off"], cwd=tree,
                   check=True, timeout=300, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (kids.ru_utime + kids.ru_stime)
    return wall, cpu, 0.0


def _row(name: str, samples: list[tuple[float, float, float]], sim_s: float) -> str:
    walls = [s[0] for s in samples]
    cpus = [s[1] for s in samples]
    workers = [s[2] for s in samples]
    med = statistics.median(walls)
    text = (f"    {name:7s} wall {min(walls):.3f} / {med:.3f} / {max(walls):.3f} s "
            f"({sim_s / med:5.1f}x)  cpu {min(cpus):.3f} / {statistics.median(cpus):.3f} / "
            f"{max(cpus):.3f} s")
    if any(workers):
        text += f"  +w {min(workers):.3f} / {statistics.median(workers):.3f} s"
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("captures", nargs="+", type=Path, metavar="CAPTURE")
    parser.add_argument("--tree", action="append", type=Path, default=None,
                        help="code tree to run (repeatable; default: this checkout)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--no-e2e", action="store_true", help="skip the end-to-end runs")
    args = parser.parse_args(argv)
    trees = [t.resolve() for t in (args.tree or [Path(__file__).resolve().parents[2]])]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"min / median / max of {args.rounds} interleaved rounds")
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        for capture in args.captures:
            capture = capture.resolve()
            import tomllib

            sys.path.insert(0, str(trees[0]))
            from bridge.replay import read_scenario_toml

            duration = float(tomllib.loads(read_scenario_toml(capture)[1])["duration_s"])
            samples: dict[Path, dict[str, list[tuple[float, float, float]]]] = {
                t: {} for t in trees}
            for _ in range(args.rounds):
                for tree in trees:
                    got = samples[tree]
                    for name, value in _probe(tree, capture).items():
                        got.setdefault(name, []).append(tuple(value))  # type: ignore[arg-type]
                    if not args.no_e2e:
                        for jobs in (1, 2):
                            got.setdefault(f"e2e {jobs}", []).append(
                                _end_to_end(tree, capture, jobs, Path(tmp) / "out"))
            print(f"== {capture} ({duration:g} s of scenario)")
            for tree in trees:
                print(f"  tree {tree}")
                for name, values in samples[tree].items():
                    print(_row(name, values, duration))
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
