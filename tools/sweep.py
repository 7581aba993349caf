"""Detection quality as a measured property: run a battery, score every run, tabulate.

Each run is scored by :mod:`tools.sweep_run` (what ``isolated``, ``detected`` ... mean).

Workers: ``multiprocessing`` (spawn) over the available cores, or the workers of a Dask
distributed cluster (:mod:`tools.sweep_cluster`, the ``cluster`` extra): the runs are
tasks, the results and progress are the same. Runs are ordered by design so each worker
reuses memoised monitor designs (:func:`agents.monitor.design_bank` is memoised: a pure
function of frozen configs, the same for every seed), which is what makes a battery
affordable.
"""

from __future__ import annotations

import functools
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from tools.battery import Battery
from tools.sweep_run import run_or_error


def run_battery(battery: Battery, jobs: int | None = None,
                progress: Callable[[int, int], None] | None = None,
                late: float = 0.0, cluster: Any = None) -> list[dict[str, Any]]:
    """Every run of ``battery``, ``jobs`` worker processes (default: the usable cores)
    or, with ``cluster`` (a ``distributed.Client``, :func:`dask_client`), as tasks on
    that cluster; ``late`` as in :func:`tools.sweep_run.run_one`."""
    runs = sorted(battery.runs, key=lambda r: (r.design_key, r.index))
    if cluster is not None:
        from tools.sweep_cluster import run_on_cluster

        return run_on_cluster(cluster, runs, progress, late)
    if not jobs:
        jobs = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                else os.cpu_count() or 1)
    results: list[dict[str, Any]] = []
    if jobs <= 1:
        for r in runs:
            results.append(run_or_error(r, late))
            if progress:
                progress(len(results), len(runs))
    else:
        chunk = max(1, min(16, len(runs) // (jobs * 8) or 1))
        ctx = mp.get_context("spawn")
        with ctx.Pool(jobs) as pool:
            for res in pool.imap_unordered(functools.partial(run_or_error, late=late), runs,
                                           chunksize=chunk):
                results.append(res)
                if progress:
                    progress(len(results), len(runs))
    return sorted(results, key=lambda r: r["index"])


# --------------------------------------------------------------------------- aggregation


def _quantile(values: Sequence[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    pos = q * (len(v) - 1)
    lo, hi = math.floor(pos), math.ceil(pos)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def summarise(results: Sequence[Mapping[str, Any]], rate_hz: float = 50.0) -> dict[str, Any]:
    """Table rows per (family, value) at each noise level, false alarms, minimum magnitudes."""
    Group = tuple[str, tuple[float, float], float]
    groups: dict[Group, list[Mapping[str, Any]]] = defaultdict(list)
    errors = [r for r in results if "error" in r]
    ok = [r for r in results if "error" not in r]
    for r in ok:
        if r["kind"] != "free":
            groups[(r["family"], (r["noise"][0], r["noise"][1]), r["value"])].append(r)
    rows = []
    for (family, noise, value), rs in sorted(groups.items()):
        lat = [r["latency_s"] for r in rs if r["latency_s"] is not None]
        iso = [r["isolation_latency_s"] for r in rs if r["isolation_latency_s"] is not None]
        n = len(rs)
        lat_med = _quantile(lat, 0.5)
        rows.append({
            "family": family, "kind": rs[0]["kind"], "sweep": rs[0]["sweep"], "value": value,
            "noise": list(noise), "default_noise": rs[0]["default_noise"], "runs": n,
            "isolated": sum(r["isolated"] for r in rs),
            "isolation_accuracy": sum(r["isolated"] for r in rs) / n,
            "detected": sum(r["detected"] for r in rs),
            "partial": sum(r["partial"] for r in rs),
            "honest_named": sum(r["honest_named"] for r in rs),
            "prevented": sum(r["prevented"] for r in rs),
            "missed": sum(r["missed"] for r in rs),
            "latency_median_s": lat_med, "latency_p95_s": _quantile(lat, 0.95),
            "latency_median_ticks": None if lat_med is None else lat_med * rate_hz,
            "isolation_latency_median_s": _quantile(iso, 0.5),
            "missing_inputs": sum(r["missing_inputs"] for r in rs),
            "rejected": sum(r["rejected"] for r in rs),
        })
    fa: dict[str, dict[str, Any]] = {}
    for r in ok:
        key = f"{r['noise'][0]:g}/{r['noise'][1]:g}"
        entry = fa.setdefault(key, {"noise": r["noise"], "default_noise": r["default_noise"],
                                    "free_runs": 0, "free_exposure_s": 0.0, "free_alarms": 0,
                                    "pre_attack_exposure_s": 0.0, "pre_attack_alarms": 0,
                                    "examples": []})
        if r["kind"] == "free":
            entry["free_runs"] += 1
            entry["free_exposure_s"] += r["exposure_s"]
            entry["free_alarms"] += r["false_alarms"]
        else:
            entry["pre_attack_exposure_s"] += r["exposure_s"]
            entry["pre_attack_alarms"] += r["false_alarms"]
        if r["false_alarms"] and len(entry["examples"]) < 5:
            entry["examples"].append({"index": r["index"], "swarm": r["swarm"],
                                      "family": r["family"], "seed": r["seed"],
                                      "events": r["false_alarm_events"]})
    for entry in fa.values():
        hours = (entry["free_exposure_s"] + entry["pre_attack_exposure_s"]) / 3600.0
        entry["hours"] = hours
        count = entry["free_alarms"] + entry["pre_attack_alarms"]
        entry["per_hour"] = count / hours if hours > 0 else None
    return {"rows": rows, "false_alarms": fa, "minimum": minimum_values(rows),
            "errors": errors[:20], "error_count": len(errors), "runs": len(results)}


def minimum_by_swarm(results: Sequence[Mapping[str, Any]],
                     level: float = 0.99) -> dict[str, dict[str, Any]]:
    """:func:`minimum_values` per swarm (``"6/cycle"``, ...) at the default noise."""
    by_swarm: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for r in results:
        if "error" not in r and r["kind"] != "free" and r["default_noise"]:
            by_swarm[r["swarm"]].append(r)
    return {sw: minimum_values(summarise(rs)["rows"], level) for sw, rs in sorted(by_swarm.items())}


def format_minimum_by_swarm(table: Mapping[str, Mapping[str, Any]]) -> str:
    """One line per family, one column per swarm: the minimum value (``-``: none)."""
    swarms = list(table)
    families = sorted({f for t in table.values() for f in t})
    lines = ["minimum value isolated with >= 99 % per swarm (default noise; '-': none)",
             f"{'family':<22} " + " ".join(f"{s:>16}" for s in swarms)]
    for fam in families:
        cells = []
        for sw in swarms:
            m = table[sw].get(fam)
            cells.append(f"{'-' if m is None else format(m['value'], 'g'):>16}")
        lines.append(f"{fam:<22} " + " ".join(cells))
    return "\n".join(lines)


def check_claims(rows: Sequence[Mapping[str, Any]], claims: Mapping[str, float]) -> dict[str, Any]:
    """Per claimed family: every row at the default noise with value >= claim isolated 100 %."""
    out: dict[str, Any] = {}
    for family, claim in claims.items():
        rs = [r for r in rows if r["family"] == family and r["default_noise"]
              and r["value"] >= claim]
        runs = sum(r["runs"] for r in rs)
        iso = sum(r["isolated"] for r in rs)
        out[family] = {"claim": claim, "runs": runs, "isolated": iso,
                       "ok": runs > 0 and iso == runs}
    return out


def minimum_values(rows: Sequence[Mapping[str, Any]], level: float = 0.99) -> dict[str, Any]:
    """Per family at the default noise: the smallest swept value from which on (this and
    every larger value in the battery) isolation accuracy >= ``level``; None if none."""
    by_family: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        if row["default_noise"]:
            by_family[row["family"]].append(row)
    out: dict[str, Any] = {}
    for family, rs in by_family.items():
        rs = sorted(rs, key=lambda r: r["value"])
        best = None
        for row in reversed(rs):
            if row["isolation_accuracy"] >= level:
                best = row
            else:
                break
        out[family] = None if best is None else {
            "sweep": best["sweep"], "value": best["value"],
            "runs_at_or_above": sum(r["runs"] for r in rs if r["value"] >= best["value"])}
    return out


# --------------------------------------------------------------------------- output


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    return format(v, spec)


def format_table(summary: Mapping[str, Any]) -> str:
    """Plain-text tables: one block per attack family and noise level, then false alarms."""
    lines: list[str] = []
    head = (f"{'value':>9} {'runs':>5} {'iso%':>6} {'det':>4} {'part':>4} {'honest':>6} "
            f"{'prev':>4} {'miss':>4} {'lat_med':>8} {'lat_p95':>8} {'ticks':>5} {'all_med':>8}")
    current = None
    for row in summary["rows"]:
        key = (row["family"], tuple(row["noise"]))
        if key != current:
            current = key
            tag = " (default noise)" if row["default_noise"] else ""
            lines.append("")
            lines.append(f"{row['family']} [{row['sweep']}]  process_noise={row['noise'][0]:g} "
                         f"m/s^2, sensor_noise={row['noise'][1]:g} m{tag}")
            lines.append(head)
        lines.append(
            f"{row['value']:>9g} {row['runs']:>5} {100 * row['isolation_accuracy']:>6.1f} "
            f"{row['detected']:>4} {row['partial']:>4} {row['honest_named']:>6} "
            f"{row['prevented']:>4} {row['missed']:>4} {_fmt(row['latency_median_s']):>8} "
            f"{_fmt(row['latency_p95_s']):>8} {_fmt(row['latency_median_ticks'], '.1f'):>5} "
            f"{_fmt(row['isolation_latency_median_s']):>8}")
    lines.append("")
    lines.append("false alarms (decisions or alarms after warm-up: attack-free runs and "
                 "before attack starts)")
    lines.append(f"{'noise p/s':>12} {'free runs':>9} {'hours':>7} {'alarms':>6} {'per hour':>8}")
    for key, e in sorted(summary["false_alarms"].items()):
        count = e["free_alarms"] + e["pre_attack_alarms"]
        tag = " (default)" if e["default_noise"] else ""
        lines.append(f"{key:>12} {e['free_runs']:>9} {e['hours']:>7.3f} {count:>6} "
                     f"{_fmt(e['per_hour'], '.2f'):>8}{tag}")
    lines.append("")
    lines.append("minimum value isolated with >= 99 % (default noise; this and all larger values)")
    for family, m in sorted(summary["minimum"].items()):
        lines.append(f"  {family:<22} " + ("none in the battery" if m is None else
                                          f"{m['sweep']} = {m['value']:g}  "
                                          f"({m['runs_at_or_above']} runs)"))
    claims = summary.get("claims") or {}
    if claims:
        lines.append("")
        lines.append("claims (docs/detection.md): isolation 100 % at/above the stated minimum")
        for family, c in sorted(claims.items()):
            lines.append(f"  {family:<22} >= {c['claim']:g}: {c['isolated']}/{c['runs']} "
                         f"{'ok' if c['ok'] else 'FAILED'}")
    if summary["error_count"]:
        lines.append(f"\n{summary['error_count']} runs failed, e.g. {summary['errors'][0]}")
    return "\n".join(lines)


def plot_detection_probability(summary: Mapping[str, Any], path: Path) -> None:
    """Isolation probability vs swept value at the default noise, one curve per family."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    by_family: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for row in summary["rows"]:
        if row["default_noise"]:
            by_family[row["family"]].append(row)
    for family, rs in sorted(by_family.items()):
        rs = sorted(rs, key=lambda r: r["value"])
        xs = [r["value"] for r in rs]
        if any(x <= 0 for x in xs):
            continue
        ax.plot(xs, [r["isolation_accuracy"] for r in rs], marker="o",
                label=f"{family} ({rs[0]['sweep']})")
    ax.set_xscale("log")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("attack magnitude (unit of the swept key: m, m/s^2, s or probability)")
    ax.set_ylabel("isolation probability")
    ax.set_title("mavguard sweep: isolation probability at the default noise")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no attack runs at the default noise", ha="center",
                transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(battery: Battery, results: Sequence[Mapping[str, Any]],
                  summary: Mapping[str, Any], out_dir: Path, wall_s: float) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"battery": battery.name, "source": str(battery.source) if battery.source else None,
           "default_noise": list(battery.default_noise), "wall_time_s": wall_s,
           "summary": summary, "runs": list(results)}
    tmp = out_dir / "sweep.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, out_dir / "sweep.json")
    plot_detection_probability(summary, out_dir / "detection_probability.png")


def sweep(battery: Battery, out_dir: Path | None = None, jobs: int | None = None,
          stream: IO[str] | None = None, late: float = 0.0,
          cluster: Any = None) -> dict[str, Any]:
    """Run ``battery``, print progress and the table on ``stream``, write the outputs;
    ``late`` > 0: every run with emulated realtime deadline misses
    (:func:`tools.sweep_run.run_one`);
    ``cluster``: a ``distributed.Client`` to run on instead of ``jobs`` processes."""
    stream = stream or sys.stderr
    show = stream.isatty()
    started = time.perf_counter()

    def progress(done: int, total: int) -> None:
        every = 5 if show else max(1, total // 10)
        if done == total or done % every == 0:
            stream.write(f"{'' if not show else chr(13)}sweep {battery.name}: {done}/{total} "
                         f"runs ({time.perf_counter() - started:.0f} s){'' if show else chr(10)}")
            stream.flush()

    results = run_battery(battery, jobs=jobs, progress=progress, late=late, cluster=cluster)
    if show:
        stream.write("\n")
    wall = time.perf_counter() - started
    rate = float(battery.runs[0].scenario.get("rate_hz", 50)) if battery.runs else 50.0
    summary = summarise(results, rate)
    summary["claims"] = check_claims(summary["rows"], battery.claims)
    summary["minimum_by_swarm"] = minimum_by_swarm(results)
    summary["late_inputs_probability"] = late
    summary["wall_time_s"] = wall
    summary["cpu_time_s"] = sum(r.get("cpu_s", 0.0) for r in results)
    if out_dir is not None:
        write_outputs(battery, results, summary, out_dir, wall)
    return summary
