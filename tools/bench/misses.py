"""Detection under realtime deadline misses, emulated deterministically (prints figures).

A realtime agent whose neighbour's tick-k frames miss the consume deadline steps
on held data and gets the late frames one tick later. This benchmark emulates
exactly that in the in-process lockstep runner
(``bridge.inprocess.run_swarm_inprocess(late=...)``): every (receiver, sender, tick)
is late with probability ``p``, drawn from a seeded generator, so a figure can be
reproduced and a change to the held-data handling compared run for run. It
measures what realtime users see on a loaded machine without depending on the
machine's load: first isolation latency of the target, the time until every
neighbour names it, runs that name an honest agent, and decisions or alarms in
the attack-free windows.

Usage::

    python -m tools.bench.misses [--rates 0,0.005,0.01,0.02,0.05] [--seeds 3]
        [--scenarios node-attack,comm-bias,comm-noise,hexagon]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from agents.formation import swarm_graph  # noqa: E402
from bridge.protocol import REALTIME_MONITOR_LAG
from tools.launcher import run_inprocess
from tools.scenario import load_scenario, overrides  # noqa: E402


def run_one(name: str, rate: float, seed: int, lag: int = REALTIME_MONITOR_LAG) -> dict[str, Any]:
    scenario = overrides(load_scenario(name), clock="lockstep")
    summaries = run_inprocess(scenario, late=rate, late_seed=seed, monitor_lag=lag)
    attack = scenario.attacks[0] if scenario.attacks else None
    start = attack.start_s if attack is not None else None
    target = attack.target if attack is not None else None
    neighbours = set(swarm_graph(scenario.swarm).neighbours(target)) if target else set()
    decisions = [d for s in summaries.values() for d in s["decisions"]]
    alarms = [a for s in summaries.values() for a in s["alarms"]]
    ready = max((s["ready_tick"] or 0) for s in summaries.values()) / scenario.rate_hz
    before = start if start is not None else scenario.duration_s + 1
    false = [e for e in decisions + alarms if ready <= e["t_s"] < before]
    named = [d for d in decisions if start is not None and d["t_s"] >= start
             and d["suspect"] == target]
    honest = [d for d in decisions if d["suspect"] != target and d["t_s"] >= ready]
    first = min((d["t_s"] for d in named), default=None)
    per_obs: dict[int, float] = {}
    for d in named:
        per_obs.setdefault(d["observer"], d["t_s"])
    all_t = max(per_obs.values()) if neighbours and neighbours <= set(per_obs) else None
    misses = sum(s["runtime"]["missing_inputs"] for s in summaries.values())
    inputs = sum(s["ticks"] for s in summaries.values()) * 2 * len(scenario.swarm.edges) \
        // scenario.swarm.agents  # ticks x degree
    return {
        "attack": attack is not None,
        "first": None if first is None or start is None else first - start,
        "all": None if all_t is None or start is None else all_t - start,
        "honest": len(honest),
        "false": len(false),
        "missed_inputs": misses / max(1, inputs),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", default="0,0.005,0.01,0.02,0.05")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--scenarios", default="node-attack,comm-bias,comm-noise,hexagon")
    ap.add_argument("--lag", type=int, default=REALTIME_MONITOR_LAG,
                    help="monitor lag in ticks (default: the realtime one; 0: the monitor "
                         "steps on the control's data, held values included)")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    print("late deliveries emulated per (receiver, sender, tick) with probability p; "
          f"{args.seeds} seeds per cell; monitor lag {args.lag} ticks; latencies in s after "
          "the attack start")
    print(f"{'scenario':>12} {'p':>6} {'inputs late':>11} {'first med':>9} {'first max':>9} "
          f"{'all med':>8} {'not all':>7} {'honest':>6} {'false':>5} {'s/run':>6}")
    for name in args.scenarios.split(","):
        for rate in rates:
            t0 = time.perf_counter()
            rows = [run_one(name, rate, seed, args.lag) for seed in range(args.seeds)]
            wall = (time.perf_counter() - t0) / len(rows)
            firsts = [r["first"] for r in rows if r["first"] is not None]
            alls = [r["all"] for r in rows if r["all"] is not None]
            share = statistics.mean(r["missed_inputs"] for r in rows)
            print(f"{name:>12} {rate:6.3f} {share:10.2%} "
                  f"{_f(statistics.median(firsts) if firsts else None)} "
                  f"{_f(max(firsts) if firsts else None)} "
                  f"{_f(statistics.median(alls) if alls else None, 8)} "
                  f"{_n(sum(r['all'] is None for r in rows) if rows[0]['attack'] else None)} "
                  f"{sum(r['honest'] for r in rows):6d} "
                  f"{sum(r['false'] for r in rows):5d} {wall:6.2f}")
    return 0


def _n(value: int | None, width: int = 7) -> str:
    return f"{value:{width}d}" if value is not None else f"{'-':>{width}}"


def _f(value: float | None, width: int = 9) -> str:
    return f"{value:{width}.2f}" if value is not None else f"{'-':>{width}}"


if __name__ == "__main__":
    raise SystemExit(main())
