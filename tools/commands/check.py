"""``mavguard check SCENARIO [--json]``: the design without flying.

Exit status: 0 feasible, 1 infeasible (the reason is printed), 2 bad scenario file.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "check",
        help="check a scenario's design (stability, 2-connectivity, UIOs, thresholds)",
        description=(
            "Check the design of SCENARIO without flying: Fax-Murray stability of the "
            "formation gains (with the margin and the failing eigenvalue of D^-1 L), "
            "connectivity and 2-vertex-connectivity of the graph, existence of a UIO for "
            "every (observer, suspect) pair, chi-square thresholds and monitor warm-up; "
            "warnings for a removal quorum above a node's degree (it can never be removed) "
            "and for attacks that start before the monitors are ready; then the design "
            "cross-checked with python-control (ZOH, the whole loop's poles, observability "
            "and detectability of each filter, the Riccati steady state: agents.analysis). "
            "Exit 0 when feasible, 1 when infeasible, 2 for a bad scenario file."
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name or path to a TOML file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def _emulator_line(em: dict[str, Any]) -> str:
    wind = ", ".join(f"{v:g}" for v in em["wind_accel"])
    limit = "none" if em["max_accel"] is None else f"{em['max_accel']:g} m/s^2"
    return (f"  emulator (the monitors keep their model): wind [{wind}] m/s^2, gusts std "
            f"{em['gust_std']:g} m/s^2 tau {em['gust_tau_s']:g} s, max_accel {limit}, "
            f"true alpha {em['true_alpha']:g} beta {em['true_beta']:g}")


def _cross_check_lines(cc: dict[str, Any]) -> list[str]:
    d = cc["discretisation"]
    lines = [f"  python-control {cc['control']} cross-checks: ZOH |Ad - c2d| {d['ad_error']:.2g}, "
             f"|Bd - c2d| {d['bd_error']:.2g}"]
    st = cc["stability"]
    if st is not None:
        lines.append(f"    whole-loop poles: margin {st['margin']:.6g} 1/s, spectral radius "
                     f"{st['spectral_radius']:.6g} (Fax-Murray's differ by "
                     f"{st['margin_error']:.2g}, {st['radius_error']:.2g})")
    fl = cc["filters"]
    if fl:
        obs = [f for f in fl if "observable" in f]
        if obs:
            lines.append(
                f"    filters: {sum(f['observable'] for f in obs)} of {len(obs)} observable, "
                f"{sum(f['detectable'] for f in obs)} detectable (control.obsv), "
                f"{'all agree' if all(f['agrees'] for f in obs) else 'NOT all agree'} with "
                "the UIO test")
        solved = [f for f in fl if f["dare"]]
        if solved:
            worst = max(f["dare_rel_error"] for f in solved)
            above = all(f["design_above_dare"] for f in solved)
            lines.append(f"    Riccati: the design's S within {worst:.2%} of control.dare's "
                         f"steady state, {'at or above it' if above else 'NOT above it'} "
                         f"({len(solved)} of {len(fl)} distinct filters)")
    return lines


def sequential_summary(sc: Any) -> dict[str, Any] | None:
    """The sequential test's settings and derived threshold (agents/sequential.py), or None
    when it is off."""
    from agents.formation import swarm_graph
    from agents.sequential import sequential_threshold, swarm_statistics, window_ticks

    mon = sc.monitor
    if not (mon.enabled and mon.sequential):
        return None
    graph = swarm_graph(sc.swarm)
    filters = 2 * len(graph.edges)
    stats = swarm_statistics((graph.degree(j) for j in graph.nodes), sc.swarm.axes)
    return {
        "filters": filters,
        "statistics": stats,
        "shift": mon.sequential_shift,
        "window_ticks": window_ticks(mon.sequential_window_s, sc.rate_hz),
        "false_alarms_per_hour": mon.false_alarms_per_hour,
        "threshold": sequential_threshold(stats, sc.rate_hz, mon.false_alarms_per_hour),
    }


def _text(name: str, s: dict[str, Any]) -> str:
    st, g, mon = s["stability"], s["graph"], s["monitor"]
    lines = [f"scenario {name}: {'feasible' if s['feasible'] else 'INFEASIBLE'}"]
    lines.append(f"  stability: {st['message']}")
    lines.append(
        f"  graph: {len(g['nodes'])} nodes, {len(g['edges'])} edges, "
        f"connected={'yes' if g['connected'] else 'NO'}, "
        f"2-connected={'yes' if g['two_connected'] else 'NO'}"
    )
    lines.append(
        f"  attackers: any {'' if g['attackers_exact'] else '>= '}{g['attackers']} "
        "isolated and removed keep the graph 2-connected"
        + (" with every UIO" if len(g["nodes"]) <= 16 else "")
    )
    nz = s["noise"]
    lines.append(
        f"  noise: float32 bound {nz['magnitude_bound']:g}, quantisation std "
        f"{nz['quantisation_std']:.3g}, position std {nz['position_std']:.3g} m"
    )
    lines.append(
        f"  monitor: false-alarm probability {mon['false_alarm_probability']:g} per test, "
        f"persistence {mon['persistence_ticks']} ticks, quorum {mon['quorum']}, "
        f"ready after {mon['warmup_ticks']} ticks ({mon['ready_s']:.2f} s)"
    )
    seq = s.get("sequential")
    if seq is not None:
        lines.append(
            f"  sequential tests: mixture CUSUM (shift {seq['shift']:g}, window "
            f"{seq['window_ticks']} ticks) and variance CUSUMs, {seq['statistics']} "
            f"statistics on {seq['filters']} filters, threshold h = {seq['threshold']:.2f} "
            f"(<= {seq['false_alarms_per_hour']:g} false crossings per hour over the swarm: "
            f"h = ln(statistics x rate_hz x 3600 / that))")
    if not s["emulator"]["model_only"]:
        lines.append(_emulator_line(s["emulator"]))
    for obs in mon["observers"]:
        parts = []
        for sus in obs["suspects"]:
            if not sus["uio"]:
                parts.append(f"UAV-{sus['suspect']}: no UIO ({sus['reason']})")
            elif sus["threshold"] is not None:
                parts.append(f"UAV-{sus['suspect']}: chi2({sus['dof']}) > {sus['threshold']:.2f}")
            else:
                parts.append(f"UAV-{sus['suspect']}: UIO exists")
        lines.append(f"  UAV-{obs['observer']}: " + ("; ".join(parts) or "no neighbours"))
    if "cross_checks" in s:
        lines.extend(_cross_check_lines(s["cross_checks"]))
    for w in s["warnings"]:
        lines.append(f"  warning: {w}")
    for r in s["reasons"]:
        lines.append(f"  infeasible: {r}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from agents.analysis import cross_checks
    from agents.check import design_summary
    from agents.emulator import emulator_summary
    from agents.errors import ConfigError
    from agents.formation import swarm_graph
    from agents.stability import fax_murray
    from tools.scenario import load_scenario

    try:
        sc = load_scenario(args.scenario)
        summary = design_summary(sc.swarm, sc.vehicle, sc.monitor, sc.rate_hz,
                                 attacks=sc.attacks)
        summary["emulator"] = emulator_summary(sc.vehicle)
        summary["sequential"] = sequential_summary(sc)
        if sc.vehicle.emulated != sc.vehicle:
            true_loop = fax_murray(swarm_graph(sc.swarm), sc.vehicle.emulated, sc.rate_hz)
            if not true_loop.stable:
                summary["warnings"].append(
                    f"the emulator's true_alpha/true_beta: {true_loop.message} (the "
                    f"monitors' model is stable; the flight is not)")
        checks = cross_checks(sc.swarm, sc.vehicle, sc.monitor, sc.rate_hz)
        summary["cross_checks"] = checks
        summary["warnings"].extend(checks["warnings"])
    except ConfigError as exc:
        print(f"mavguard: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"scenario": sc.name, **summary}, indent=2))
    else:
        print(_text(sc.name, summary))
    if not summary["feasible"]:
        if args.json:
            print(f"mavguard check: infeasible: {summary['reasons'][0]}", file=sys.stderr)
        return 1
    return 0
