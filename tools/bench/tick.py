"""CPU per agent-tick by swarm size, the whole swarm in this process (prints figures).

Where a tick's cost grows with N, without processes, sockets or the wall clock in the
way: each size is a circle formation on the same graph family (default ``cycle``: two
neighbours per agent at every N), flown in lockstep by
:func:`tools.launcher.run_inprocess` over the memory transport; the monitors' designs are
computed before the timer, so a figure is the step alone (receive, checks, assembly,
supervisor, bank, control, emulator, encode, and the onboard logs with ``--capture``).
Sizes are interleaved over ``--rounds`` rounds; each line gives min / median / max.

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
from tools.launcher import run_inprocess  # noqa: E402
from tools.scenario import load_scenario  # noqa: E402

SCENARIO = """\
name = "tick-{n}"
duration_s = {duration}
rate_hz = 50
seed = 1
clock = "lockstep"
[swarm]
agents = {n}
graph = "{graph}"
formation = "circle"
radius_m = {radius}
initial = "formation"
"""


def one(n: int, graph: str, duration: float, lag: int, capture: bool, tmp: Path) -> float:
    """CPU seconds per agent-tick of one in-process flight of ``n`` agents."""
    path = tmp / f"tick-{n}.toml"
    path.write_text(SCENARIO.format(n=n, duration=duration, graph=graph,
                                    radius=max(2.0, n / 3)))
    scenario = load_scenario(path)
    design_all(scenario, range(1, n + 1))  # into the memo: not timed
    out = None
    if capture:
        out = tmp / f"out-{n}"
        out.mkdir(exist_ok=True)
    started = time.process_time()
    run_inprocess(scenario, out, monitor_lag=lag)
    return (time.process_time() - started) / (n * scenario.ticks)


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
    figures: dict[int, list[float]] = {n: [] for n in sizes}
    with tempfile.TemporaryDirectory(prefix="mavguard-tick-") as tmp:
        for _ in range(args.rounds):
            for n in sizes:
                figures[n].append(one(n, args.graph, args.duration, args.lag, args.capture,
                                      Path(tmp)))
    print("  agents   CPU us per agent-tick (min / median / max)")
    for n in sizes:
        us = [1e6 * f for f in figures[n]]
        print(f"  {n:6d}   {min(us):6.0f} / {statistics.median(us):6.0f} / {max(us):6.0f}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
