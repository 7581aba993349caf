"""CPU per agent-tick by swarm size, the whole swarm in this process (prints figures).

Where a tick's cost grows with N, without processes, sockets or the wall clock in the
way: each size is a circle formation on the same graph family (default ``cycle``: two
neighbours per agent at every N), flown in lockstep by
:func:`tools.launcher.run_inprocess` over the memory transport; the monitors' designs are
computed before the timer, so a figure is the step alone (receive, checks, assembly,
supervisor, bank, control, emulator, encode, and the onboard logs with ``--capture``).
Each size flies ``--duration`` and twice that: ``steady`` is the difference of the two
flights' CPU over the difference of their agent-ticks (the ticks past the first
``--duration``, without the run's fixed costs: building the agents, opening and closing
the logs, the summaries), ``all-in`` the shorter flight's CPU over its agent-ticks. Sizes
are interleaved over ``--rounds`` rounds, after one untimed flight (the process's lazy
imports and first calls); each figure is min / median / max.

Usage::

    python -m tools.bench.tick [--sizes 10,20,50,100,200] [--graph cycle]
        [--duration 6] [--rounds 2] [--lag 0] [--capture]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bridge.replay_agent import design_all  # noqa: E402
from tools.bench.swarm import circle_swarm  # noqa: E402
from tools.launcher import run_inprocess  # noqa: E402
from tools.scenario import load_scenario  # noqa: E402


def one(n: int, graph: str, duration: float, lag: int, capture: bool,
        tmp: Path) -> tuple[float, int]:
    """CPU seconds and agent-ticks of one in-process flight of ``n`` agents."""
    path = tmp / f"tick-{n}.toml"
    path.write_text(circle_swarm(n, duration, clock="lockstep", graph=graph, name="tick"))
    scenario = load_scenario(path)
    design_all(scenario, range(1, n + 1))  # into the memo: not timed
    out = None
    if capture:
        out = tmp / f"out-{n}"
        out.mkdir(exist_ok=True)
    started = time.process_time()
    run_inprocess(scenario, out, monitor_lag=lag)
    return time.process_time() - started, n * scenario.ticks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,20,50,100,200")
    ap.add_argument("--graph", default="cycle", help="graph spec, e.g. cycle, circulant:1,2")
    ap.add_argument("--duration", type=float, default=6.0, help="scenario seconds per flight")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--lag", type=int, default=0, help="monitor lag, ticks (realtime: 6)")
    ap.add_argument("--capture", action="store_true", help="write the onboard logs")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"{args.graph}, {args.duration:g} s flights, lag {args.lag}, "
          f"capture {'on' if args.capture else 'off'}, {args.rounds} interleaved rounds")
    steady: dict[int, list[float]] = {n: [] for n in sizes}
    all_in: dict[int, list[float]] = {n: [] for n in sizes}
    with tempfile.TemporaryDirectory(prefix="mavguard-tick-") as tmp:
        # untimed: the process's first flight pays its lazy imports and first calls
        one(min(sizes), args.graph, 1.0, args.lag, args.capture, Path(tmp))
        for _ in range(args.rounds):
            for n in sizes:
                c1, t1 = one(n, args.graph, args.duration, args.lag, args.capture, Path(tmp))
                c2, t2 = one(n, args.graph, 2 * args.duration, args.lag, args.capture,
                             Path(tmp))
                steady[n].append((c2 - c1) / (t2 - t1))
                all_in[n].append(c1 / t1)
    print("  agents   CPU us per agent-tick, min / median / max")
    print("           steady                  all-in")

    def fmt(values: list[float]) -> str:
        us = [1e6 * v for v in values]
        return f"{min(us):5.0f} / {statistics.median(us):5.0f} / {max(us):5.0f}"

    for n in sizes:
        print(f"  {n:6d}   {fmt(steady[n])}   {fmt(all_in[n])}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
