"""Detection under the emulator's realism (SPEC §6): false alarms and the new attack shapes.

Usage: ``python -m tools.bench.realism [--seeds 3] [--free-s 60] [--condition NAME ...]
[--free-only] [--family LABEL ...]``.

Each condition is the battery ``tools/battery/realism.toml`` (hexagon and an 8-agent
``circulant:1,2`` swarm at process noise 0.05 m/s^2 / sensor noise 0.01 m) with its
``[environment]`` / ``[vehicle]`` replaced:

* ``calm``        — the monitors' own model (reference);
* ``wind``        — wind 0.3 m/s^2 on x, gusts std 0.1 m/s^2, tau 2 s (the battery's own);
* ``wind-steady`` / ``gusts`` — each part of ``wind`` alone;
* ``saturation``  — ``max_accel`` 3 m/s^2;
* ``model-error`` — ``true_alpha`` -0.05, ``true_beta`` -0.1 (the monitors keep 0, 0).

Per condition and swarm it prints the attack-free exposure after warm-up, the false
alarms (decisions and alarms), the honest agents named in the attack-free runs, and per
attack family (ramp bias 0.05 m/s, intermittent node 0.5 m/s^2 0.2 s on / 0.8 s off,
constant bias 0.02 m; every agent a target in turn) the runs isolated, detected, with
honest agents named, and the detection latency (first decision naming the target minus
the start). Every run is lockstep in this process (``tools.launcher.run_inprocess``), scored by
:func:`tools.sweep_run.score`. Functional figures only (counts, latencies in scenario time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tomllib
from collections import defaultdict
from typing import Any

from tools.battery import BATTERY_DIR, RunSpec, expand

CONDITIONS: dict[str, dict[str, Any]] = {
    "calm": {},
    "wind": {"environment": {"wind_accel": [0.3, 0.0, 0.0], "gust_std": 0.1,
                             "gust_tau_s": 2.0}},
    "wind-steady": {"environment": {"wind_accel": [0.3, 0.0, 0.0]}},
    "gusts": {"environment": {"gust_std": 0.1, "gust_tau_s": 2.0}},
    "saturation": {"vehicle": {"max_accel": 3.0}},
    "model-error": {"vehicle": {"true_alpha": -0.05, "true_beta": -0.1}},
}


BIAS_FAMILY: dict[str, Any] = {
    "label": "bias", "kind": "bias", "values": [0.02], "targets": "all",
    "start_s": 2.0, "duration_s": 8.0,
}
"""A constant bias of 0.02 m (2 sigma of the sensor noise) on x, the smallest of
``tools/battery/sensitivity.toml``, over the same window as the battery's families."""


def condition_battery(name: str, seeds: int, free_s: float,
                      families: list[str] | None = None) -> Any:
    """``realism.toml`` with the condition's environment / vehicle and the run counts, plus
    :data:`BIAS_FAMILY`; ``families``: only the attack families of these labels."""
    data = tomllib.loads((BATTERY_DIR / "realism.toml").read_text())
    data.pop("environment", None)
    data.pop("vehicle", None)
    data.update(CONDITIONS[name])
    data["name"] = f"realism-{name}"
    data["free"] = dict(data["free"], seeds=seeds, duration_s=free_s)
    attacks = [*data.get("attack", []), BIAS_FAMILY]
    data["attack"] = [a for a in attacks if families is None or a["label"] in families]
    return expand(data)


def run(spec: RunSpec) -> dict[str, Any]:
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict
    from tools.sweep_run import score

    scenario = scenario_from_dict(spec.scenario)
    report = build_report(scenario, run_inprocess(scenario), wall_time_s=None)
    out = score(spec, report, scenario.swarm.edges)
    ready = report["monitor_ready_s"] or 0.0
    end = spec.duration_s if spec.kind == "free" else spec.start_s
    out["free_named"] = sorted({d["suspect"] for d in report["decisions"]
                                if ready <= d["t_s"] < end})
    out["alarm_kinds"] = sorted({a["kind"] for a in report["alarms"] if ready <= a["t_s"] < end})
    times = [e["t_s"] for e in report["decisions"] + report["alarms"] if ready <= e["t_s"] < end]
    out["false_alarm_span_s"] = [min(times), max(times)] if times else None
    return out


def _lat(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.2f}/{max(values):.2f}"


def report(name: str, results: list[dict[str, Any]]) -> list[str]:
    lines = [f"condition {name}:"]
    by_swarm: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        by_swarm[r["swarm"]].append(r)
    for swarm, rs in by_swarm.items():
        free = [r for r in rs if r["kind"] == "free"]
        hours = sum(r["exposure_s"] for r in free) / 3600
        alarms = sum(r["false_alarms"] for r in free)
        named = sorted({s for r in free for s in r["free_named"]})
        kinds = sorted({k for r in free for k in r["alarm_kinds"]})
        spans = [r["false_alarm_span_s"] for r in free if r["false_alarm_span_s"]]
        span = (f"{min(s[0] for s in spans):.2f}..{max(s[1] for s in spans):.2f} s"
                if spans else "-")
        lines.append(
            f"  {swarm:>16}: free {len(free)} runs {hours:.3f} h: {alarms} false alarms "
            f"({sum(1 for r in free if r['false_alarms'])} runs, at {span}; alarm kinds "
            f"{','.join(kinds) or '-'}), honest named {named or 'none'}")
        families: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in rs:
            if r["kind"] != "free":
                families[r["family"]].append(r)
        for family, fr in families.items():
            lat = [r["latency_s"] for r in fr if r["latency_s"] is not None]
            lines.append(
                f"  {'':>16}  {family:<22} runs {len(fr):>2}: isolated "
                f"{sum(r['isolated'] for r in fr):>2}, named {len(lat):>2}, detected "
                f"{sum(r['detected'] for r in fr):>2}, honest named "
                f"{sum(r['honest_named'] for r in fr):>2}, pre-attack alarms "
                f"{sum(r['false_alarms'] for r in fr):>2}, latency median/max s {_lat(lat)}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="attack-free runs per swarm")
    parser.add_argument("--free-s", type=float, default=60.0, help="length of a free run, s")
    parser.add_argument("--condition", action="append", choices=sorted(CONDITIONS),
                        help="conditions to run (default: all)")
    parser.add_argument("--free-only", action="store_true",
                        help="only the attack-free runs, one line per run as it ends")
    parser.add_argument("--family", action="append",
                        choices=["bias", "bias/ramp", "node/intermittent"],
                        help="attack families to run (default: all)")
    args = parser.parse_args(argv)
    for name in args.condition or list(CONDITIONS):
        battery = condition_battery(name, args.seeds, args.free_s, args.family)
        specs = [s for s in battery.runs if s.kind == "free" or not args.free_only]
        results = []
        for spec in specs:
            results.append(run(spec))
            if args.free_only:
                r = results[-1]
                print(f"  {name} {r['swarm']} seed {spec.seed}: {r['exposure_s'] / 3600:.4f} h, "
                      f"{r['false_alarms']} false alarms, named {r['free_named'] or '-'}",
                      flush=True)
        print("\n".join(report(name, results)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
