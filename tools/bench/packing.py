"""Agent hosts: lockstep results across packings, and what each packing costs; prints figures.

For every scenario x transport x signing x agents-per-process K, one real ``mavguard run``
(lockstep). Prints per run the wall time (start-up included), the start-up, the run
phase's speed (scenario s per wall s), the CPU per agent-tick and memory per agent, and
whether states, decisions, removals, formation error and every agent's frame counters
are identical to the first packing's (issue 15, "Must show").

Usage::

    python -m tools.bench.packing [--scenarios hexagon,node-attack] [--transports udp,zenoh]
                                  [--packings 1,2,3,6] [--signing both|on|off] [--repeats 1]

Run it on a quiet machine: the figures are the machine's as much as the code's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from tools.launcher import launch
from tools.scenario import load_scenario, overrides, scenario_from_dict


def _signed(scenario: Any) -> Any:
    import tomllib

    data = tomllib.loads(scenario.toml())
    data["name"] = f"{scenario.name}-signed"
    data.setdefault("signing", {})["enabled"] = True
    return scenario_from_dict(data)


def _key(out: Path, report: dict[str, Any]) -> dict[str, Any]:
    agents = {i: json.loads((out / f"uav-{i}.json").read_text()) for i in report["agents"]}
    key = {k: report[k] for k in ("decisions", "alarms", "removed", "formation_error_m",
                                  "final_truth", "monitor_ready_s")}
    key["frames"] = report["frames"]["per_agent"]
    key["truth"] = {i: s["truth"] for i, s in agents.items()}
    key["missing"] = {i: s["missing"] for i, s in agents.items()}
    return key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="hexagon,node-attack")
    ap.add_argument("--transports", default="udp,zenoh")
    ap.add_argument("--packings", default="1,2,3,6", help="agents per process, or auto")
    ap.add_argument("--signing", choices=("both", "on", "off"), default="both")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-capture", action="store_true")
    args = ap.parse_args(argv)
    packings: list[int | str] = [p if p == "auto" else int(p)
                                 for p in args.packings.split(",")]
    signings = {"both": (False, True), "on": (True,), "off": (False,)}[args.signing]
    failures = 0
    print(f"{'scenario':<22} {'transport':<6} {'K':>4} {'procs':>5} {'wall s':>7} "
          f"{'start s':>7} {'speed':>6} {'cpu ms/at':>9} {'MB/agent':>8}  identical")
    with tempfile.TemporaryDirectory(prefix="bench-packing-") as tmp:
        for name in args.scenarios.split(","):
            for transport in args.transports.split(","):
                for signed in signings:
                    base = overrides(load_scenario(name), transport=transport,
                                     clock="lockstep")
                    scenario = _signed(base) if signed else base
                    first: dict[str, Any] | None = None
                    for k in packings:
                        walls, starts, speeds, cpus, mems = [], [], [], [], []
                        same = "-"
                        for r in range(args.repeats):
                            out = Path(tmp) / f"{scenario.name}-{transport}-{k}-{r}"
                            res = launch(scenario, out, quiet=True, record=not args.no_capture,
                                         agents_per_process=k)
                            if res.status != 0:
                                print(f"  run failed: {res.problems}")
                                failures += 1
                                continue
                            rep = res.report
                            walls.append(rep["wall_time_s"])
                            starts.append(rep["timing"]["startup_s"])
                            speeds.append(scenario.duration_s / rep["timing"]["run_s"])
                            cpus.append(rep["runtime"]["cpu_ms_per_agent_tick"] or 0.0)
                            mems.append(rep["runtime"]["rss_mb_per_agent"] or 0.0)
                            key = _key(out, rep)
                            if first is None:
                                first, same = key, "(reference)"
                            else:
                                diff = [f for f in first if first[f] != key[f]]
                                same = "yes" if not diff else "NO: " + ",".join(diff)
                                failures += bool(diff)
                        if not walls:
                            continue
                        med = statistics.median
                        print(f"{scenario.name:<22} {transport:<6} {k!s:>4} "
                              f"{rep['runtime']['processes']:>5} {med(walls):>7.2f} "
                              f"{med(starts):>7.2f} {med(speeds):>5.1f}x {med(cpus):>9.3f} "
                              f"{med(mems):>8.1f}  {same}"
                              + (f"  [wall {min(walls):.2f}-{max(walls):.2f}]"
                                 if len(walls) > 1 else ""))
    print("all identical" if not failures else f"{failures} differences or failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
