"""Two attackers, the second shortly after the first (issue 17): the wider check of
docs/detection.md ("Several attackers"), in-process lockstep runs (prints a table).

Every run: ``N``/circulant:1,2 (N in --agents), quorum 2, process noise 0.01 m/s², sensor
noise 0.005 m, seed in --seeds; the first attack from 3 s on UAV-2, the second on the
agent opposite it (UAV-(2 + N // 2)) ``gap`` s later (--gaps); families (--families):
``bias-node`` (bias 0.5 m, then node 1 m/s²), ``node-bias`` and ``noise-node`` (noise
std 0.05 m, then node 1 m/s²). For each run: whether each attacker is named and removed,
the latency of its first and last neighbour's decision after its start, and every
decision naming an honest agent. Printed: one row per (agents, family, gap) over the
seeds, then the runs naming an honest agent and the runs missing an attacker.

Usage::

    python -m tools.bench.two_attackers [--agents 8,9,10,12] [--seeds 1,2,3]
        [--gaps 0,0.1,0.3] [--families bias-node,node-bias,noise-node] [--jobs N]
        [--json PATH]

``--json``: every run's figures (to compare two versions run by run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

FIRST_S = 3.0
"""Start of the first attack (s)."""

ATTACKS: dict[str, dict[str, Any]] = {
    "bias": {"kind": "bias", "magnitude": 0.5, "axis": "x"},
    "node": {"kind": "node", "magnitude": 1.0, "via": "emulator", "axis": "x"},
    "noise": {"kind": "noise", "magnitude": 0.05, "axis": "x"},
}
FAMILIES = ("bias-node", "node-bias", "noise-node")


@dataclass(frozen=True)
class Case:
    """One run: ``agents``/circulant:1,2, ``family`` (first-second), ``gap_s``, ``seed``."""

    agents: int
    family: str
    gap_s: float
    seed: int

    @property
    def targets(self) -> tuple[int, int]:
        """The first and second attacker: UAV-2 and the agent opposite it."""
        return 2, 2 + self.agents // 2

    def label(self) -> str:
        return f"{self.agents} agents, {self.family}, gap {self.gap_s:g} s, seed {self.seed}"


def table(case: Case) -> dict[str, Any]:
    """The scenario of ``case`` (tools.scenario table)."""
    first, second = case.family.split("-")
    b, c = case.targets
    attacks = [dict(ATTACKS[first], target=b, start_s=FIRST_S),
               dict(ATTACKS[second], target=c, start_s=FIRST_S + case.gap_s)]
    return {
        "name": "two-attackers", "duration_s": 5.5 + case.gap_s, "rate_hz": 50,
        "seed": case.seed, "clock": "lockstep", "transport": "zenoh",
        "swarm": {"agents": case.agents, "graph": "circulant:1,2", "formation": "circle",
                  "radius_m": 2.0, "initial": "random", "initial_spread_m": 3.0, "axes": 2},
        "vehicle": {"alpha": 0.0, "beta": 0.0, "k_pos": -2.0, "k_vel": -2.5,
                    "process_noise": 0.01, "sensor_noise_m": 0.005},
        "monitor": {"enabled": True, "remove": True, "quorum": 2},
        "attack": attacks,
    }


def run_case(case: Case) -> dict[str, Any]:
    """Run ``case`` in process; its figures (see the module docstring)."""
    from agents.formation import swarm_graph
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict

    sc = scenario_from_dict(table(case))
    report = build_report(sc, run_inprocess(sc), wall_time_s=None)
    graph = swarm_graph(sc.swarm)
    removed = {int(r["node"]): float(r["t_s"]) for r in report["removed"]}
    out: dict[str, Any] = {"case": case, "removed": removed, "attackers": []}
    for target, start in zip(case.targets, (FIRST_S, FIRST_S + case.gap_s), strict=True):
        by: dict[int, float] = {}
        for d in report["decisions"]:
            if d["suspect"] == target:
                by.setdefault(int(d["observer"]), float(d["t_s"]))
        nbrs = set(graph.neighbours(target))
        out["attackers"].append({
            "target": target, "named": bool(by),
            "first": min(by.values()) - start if by else None,
            "last": max(by.values()) - start if nbrs <= set(by) else None,
            "removed": target in removed})
    honest: dict[tuple[int, int], float] = {}
    for d in report["decisions"]:
        if d["suspect"] not in case.targets:
            honest.setdefault((int(d["observer"]), int(d["suspect"])), float(d["t_s"]))
    out["honest"] = honest
    return out


def _median(values: Sequence[float | None]) -> str:
    got = [v for v in values if v is not None]
    return f"{statistics.median(got):5.2f}" if got else f"{'-':>5}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", default="8,9,10,12")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--gaps", default="0,0.1,0.3")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", default=None, help="write every run's figures here")
    args = ap.parse_args(argv)
    try:
        agents = [int(a) for a in args.agents.split(",")]
        seeds = [int(s) for s in args.seeds.split(",")]
        gaps = [float(g) for g in args.gaps.split(",")]
    except ValueError as exc:
        print(f"two_attackers: bad list: {exc}", file=sys.stderr)
        return 2
    families = args.families.split(",")
    bad = [f for f in families if f not in FAMILIES]
    if bad or args.jobs < 1 or min(agents) < 7:
        print(f"two_attackers: families from {', '.join(FAMILIES)}, --jobs >= 1, "
              "agents >= 7", file=sys.stderr)
        return 2
    cases = [Case(n, f, g, s) for n in agents for f in families for g in gaps for s in seeds]
    if args.jobs == 1:
        results = [run_case(c) for c in cases]
    else:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(run_case, cases))
    if args.json:
        Path(args.json).write_text(json.dumps([
            dict(r, case=dataclasses.asdict(r["case"]),
                 honest=[[o, k, t] for (o, k), t in r["honest"].items()])
            for r in results], indent=1))
    print(f"{len(cases)} runs; latency (s) = median over the seeds of the first / last "
          "neighbour's decision after the attack's start")
    print(f"{'agents':>6} {'family':>10} {'gap':>4} {'both removed':>12} {'honest':>6} "
          f"{'1st unnamed':>11} {'2nd unnamed':>11} {'1st first/last':>14} "
          f"{'2nd first/last':>14}")
    for n in agents:
        for f in families:
            for g in gaps:
                rows = [r for r in results if (r["case"].agents, r["case"].family,
                                               r["case"].gap_s) == (n, f, g)]
                a1 = [r["attackers"][0] for r in rows]
                a2 = [r["attackers"][1] for r in rows]
                both = sum(x["removed"] and y["removed"] for x, y in zip(a1, a2, strict=True))
                print(f"{n:6d} {f:>10} {g:4g} {both:5d} / {len(rows):<4d} "
                      f"{sum(bool(r['honest']) for r in rows):6d} "
                      f"{sum(not x['named'] for x in a1):11d} "
                      f"{sum(not y['named'] for y in a2):11d} "
                      f"{_median([x['first'] for x in a1])} / "
                      f"{_median([x['last'] for x in a1])}    "
                      f"{_median([y['first'] for y in a2])} / "
                      f"{_median([y['last'] for y in a2])}")
    honest = [r for r in results if r["honest"]]
    both = sum(all(a["removed"] for a in r["attackers"]) for r in results)
    print(f"\ntotal: both removed {both} / {len(results)}, a run naming an honest agent "
          f"{len(honest)}, first attacker never named "
          f"{sum(not r['attackers'][0]['named'] for r in results)}, second never named "
          f"{sum(not r['attackers'][1]['named'] for r in results)}")
    print("\nruns naming an honest agent:")
    for r in honest:
        names = ", ".join(f"UAV-{o} names UAV-{s} at {t:.2f} s"
                          for (o, s), t in sorted(r["honest"].items(), key=lambda x: x[1]))
        print(f"  {r['case'].label()}: {names}")
    print("\nruns missing an attacker (never named):")
    for r in results:
        missing = [f"UAV-{a['target']}" for a in r["attackers"] if not a["named"]]
        if missing:
            print(f"  {r['case'].label()}: {', '.join(missing)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
