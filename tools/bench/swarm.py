"""Swarm benchmark: real agent processes through ``mavguard run``'s launcher; prints figures.

Figures (issue 3, "Performance"):

* lockstep, the 6-agent 10 s paper scenario (``hexagon``): wall time including
  process start-up (target <= 5 s) and steady-state speed = scenario seconds
  per wall second of the run phase (target >= 20x real time); with and
  without the MCAP capture; zenoh and udp;
* realtime at 50 Hz: swarms of growing size (circle formation, cycle graph);
  per size the deadline-miss rate (target < 1 %), p50/p99 state-to-neighbour
  latency (arrival time minus the sender's tick start; target p99 <= 5 ms)
  and the largest per-agent resident memory (target <= 80 MB). The largest
  size with < 1 % misses is reported (target >= 50 agents).

* ``--rt-rates 10,50,200`` instead: 6 realtime agents at each tick rate,
  CPU per agent-tick. The work per tick is the same at every rate, so what
  grows as the rate falls is what the sleep between ticks costs (a process
  that comes back after a long sleep finds its caches cold).

Usage::

    python -m tools.bench.swarm [--sizes 6,12,24,50] [--rt-duration 5] [--quick]
    python -m tools.bench.swarm --rt-rates 10,50,200 [--rt-duration 5]

Every run is a real launch (one OS process per agent); the machine's load
(other processes) shows in the figures, so run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.launcher import launch
from tools.scenario import load_scenario, overrides  # noqa: E402

_CIRCLE_SWARM = """
name = "{name}-{n}"
duration_s = {duration}
rate_hz = {rate}
seed = 1
clock = "{clock}"
[swarm]
agents = {n}
graph = "{graph}"
formation = "circle"
radius_m = {radius}
initial = "formation"
[monitor]
enabled = {monitor}
"""


def circle_swarm(n: int, duration: float, *, clock: str = "realtime", graph: str = "cycle",
                 monitor: bool = True, rate: int = 50, name: str = "rt") -> str:
    """The scenario text of the benchmarks' swarms: ``n`` agents on station in a circle
    (neighbours ~1 m apart) on ``graph``, seed 1."""
    return _CIRCLE_SWARM.format(name=name, n=n, duration=duration, rate=rate, clock=clock,
                                graph=graph, radius=max(2.0, n / 3),
                                monitor="true" if monitor else "false")


def _lockstep(transport: str, record: bool, repeats: int, tmp: Path) -> dict[str, Any]:
    scenario = overrides(load_scenario("hexagon"), transport=transport, clock="lockstep")
    walls, runs, startups, merges, cpus, sleeps = [], [], [], [], [], []
    for r in range(repeats):
        res = launch(scenario, tmp / f"ls-{transport}-{record}-{r}", quiet=True, record=record)
        if res.status != 0:
            raise SystemExit(f"lockstep run failed: {res.problems}")
        rep = res.report
        switches = [s for s in _agent_field(res.out_dir, scenario.swarm.agents, "switches_run",
                                            top=True) if s]
        if switches:  # voluntary context switches (sleeps) per agent-tick
            sleeps.append(statistics.mean(s[0] for s in switches) / scenario.ticks)
        walls.append(rep["wall_time_s"])
        runs.append(rep["timing"]["run_s"])
        startups.append(rep["timing"]["startup_s"])
        merges.append(rep["timing"].get("merge_s", 0.0))
        cpu = rep["runtime"].get("cpu_ms_per_agent_tick")
        if cpu is not None:
            cpus.append(cpu)
    return {
        "transport": transport,
        "capture": record,
        "wall_s": statistics.median(walls),
        "startup_s": statistics.median(startups),
        "run_s": statistics.median(runs),
        "merge_s": statistics.median(merges),
        "speed_x": scenario.duration_s / statistics.median(runs),
        "rss_mb": res.report["runtime"]["max_rss_mb"],
        "cpu_ms": statistics.median(cpus) if cpus else None,
        "cpu_ms_range": (min(cpus), max(cpus)) if cpus else None,
        "sleeps": statistics.median(sleeps) if sleeps else None,
    }


def _realtime(n: int, duration: float, transport: str, record: bool, monitor: bool,
              tmp: Path, rate: int = 50) -> dict[str, Any]:
    path = tmp / f"rt-{n}-{rate}.toml"
    path.write_text(circle_swarm(n, duration, monitor=monitor, rate=rate))
    scenario = overrides(load_scenario(path), transport=transport)
    res = launch(scenario, tmp / f"rt-{n}-{rate}-{transport}", quiet=True, record=record)
    rep = res.report
    rt = rep["runtime"]
    p50 = [s for s in _agent_field(res.out_dir, n, "latency_p50_ms") if s is not None]
    p95 = [s for s in _agent_field(res.out_dir, n, "latency_p95_ms") if s is not None]
    p99 = [s for s in _agent_field(res.out_dir, n, "latency_p99_ms") if s is not None]
    return {
        "agents": n,
        "status": res.status,
        "miss_rate": rt.get("deadline_miss_rate"),
        "held_rate": rt.get("missing_inputs", 0) / max(1, 2 * n * round(duration * rate)),
        "late_ticks": rt.get("late_ticks"),
        "p50_ms": statistics.median(p50) if p50 else None,
        "p95_ms": max(p95) if p95 else None,
        "p99_ms": max(p99) if p99 else None,
        "rss_mb": rt.get("max_rss_mb"),
        "rss_mb_per_agent": rt.get("rss_mb_per_agent"),
        "processes": rt.get("processes"),
        "startup_s": rep["timing"].get("startup_s"),
        "cpu_ms": rt.get("cpu_ms_per_agent_tick"),
        "gc_ms": rt.get("gc_pause_max_ms"),
    }


def _agent_field(out: Path, n: int, key: str, top: bool = False) -> list[Any]:
    """``key`` of each agent's summary (``runtime`` section, or the top level)."""
    import json

    vals = []
    for i in range(1, n + 1):
        p = out / f"uav-{i}.json"
        if p.exists():
            summary = json.loads(p.read_text())
            vals.append((summary if top else summary["runtime"]).get(key))
    return vals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="6,12,24,36,50", help="realtime swarm sizes to try")
    ap.add_argument("--rt-duration", type=float, default=5.0, help="realtime run length, s")
    ap.add_argument("--rt-transport", default="udp", choices=("zenoh", "udp"),
                    help="udp fans out sparsely (neighbours get all, others markers), zenoh to all")
    ap.add_argument("--repeats", type=int, default=3, help="lockstep repeats (median)")
    ap.add_argument("--quick", action="store_true", help="one lockstep repeat, sizes 6,12")
    ap.add_argument("--realtime-only", action="store_true", help="skip the lockstep runs")
    ap.add_argument("--lockstep-only", action="store_true", help="skip the realtime sweep")
    ap.add_argument("--transports", default="zenoh,udp", help="lockstep transports to run")
    ap.add_argument("--capture", choices=("both", "on", "off"), default="both",
                    help="lockstep runs with the MCAP capture, without, or both")
    ap.add_argument("--rt-rates", default="",
                    help="instead of the sweeps: 6 realtime agents at each of these tick rates "
                         "(Hz, e.g. 10,50,200), twice, interleaved: CPU per agent-tick")
    args = ap.parse_args(argv)
    if args.rt_rates:
        return _rates([int(r) for r in args.rt_rates.split(",")], args)
    if args.quick:
        args.repeats, args.sizes = 1, "6,12"
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '')!r}")
    with tempfile.TemporaryDirectory(prefix="mavguard-bench-") as tmp_name:
        tmp = Path(tmp_name)
        if not args.realtime_only:
            _lockstep_table(args, tmp)
        if args.lockstep_only:
            return 0
        _realtime_table(args, tmp)
    return 0


def _lockstep_table(args: argparse.Namespace, tmp: Path) -> None:
    print("\nlockstep, hexagon (6 agents, 10 s at 50 Hz), median of", args.repeats)
    print(f"{'transport':>9} {'capture':>7} {'wall s':>7} {'start-up':>8} {'run s':>6} "
          f"{'merge s':>7} {'speed':>7} {'RSS MB':>7} {'CPU ms/agent-tick':>18} "
          f"{'(min-max)':>11} {'sleeps/agent-tick':>17}")
    records = {"both": (True, False), "on": (True,), "off": (False,)}[args.capture]
    for transport in args.transports.split(","):
        for record in records:
            r = _lockstep(transport, record, args.repeats, tmp)
            lo_hi = r["cpu_ms_range"]
            span = f"{lo_hi[0]:.2f}-{lo_hi[1]:.2f}" if lo_hi else "-"
            print(f"{r['transport']:>9} {str(r['capture']):>7} {r['wall_s']:7.2f} "
                  f"{r['startup_s']:8.2f} {r['run_s']:6.2f} {r['merge_s']:7.2f} "
                  f"{r['speed_x']:6.1f}x {r['rss_mb']:7.1f} {_fmt(r['cpu_ms'], 18)} "
                  f"{span:>11} {_fmt(r['sleeps'], 17)}")


def _realtime_table(args: argparse.Namespace, tmp: Path) -> None:
    print(f"\nrealtime, 50 Hz, {args.rt_duration:g} s, {args.rt_transport}, circle + cycle "
          "graph, monitor on, capture on")
    print("misses: neighbour states not in by the deadline (3/4 into the tick); held: "
          "steps on a held value; latency: arrival minus the sender's tick start "
          "(p50 median over agents, p95/p99 worst agent)")
    print(f"{'agents':>6} {'misses':>8} {'held':>7} {'late':>6} {'p50 ms':>7} {'p95 ms':>7} "
          f"{'p99 ms':>7} {'RSS MB':>7} {'start-up':>8} {'CPU ms/agent-tick':>18} "
          f"{'GC pause ms':>11}")
    best = 0
    cpu_ms = 0.0
    for n in (int(s) for s in args.sizes.split(",")):
        r = _realtime(n, args.rt_duration, args.rt_transport, True, True, tmp)
        miss = r["miss_rate"]
        print(f"{n:6d} {100 * (miss or 0):7.3f}% {100 * r['held_rate']:6.2f}% "
              f"{r['late_ticks']:6d} {_fmt(r['p50_ms'])} {_fmt(r['p95_ms'])} "
              f"{_fmt(r['p99_ms'])} {_fmt(r['rss_mb'])} "
              f"{_fmt(r['startup_s'], 8)} {_fmt(r['cpu_ms'], 18)} {_fmt(r['gc_ms'], 11)}"
              + ("" if r["status"] == 0 else "  (failed)"))
        if r["cpu_ms"]:
            cpu_ms = r["cpu_ms"]
        if r["status"] == 0 and miss is not None and miss < 0.001:
            best = n
        elif miss is not None and miss > 0.2:
            break
    print(f"\nlargest realtime swarm with < 0.1 % deadline misses: {best or 'none'} agents")
    if cpu_ms:
        cores = os.cpu_count() or 1
        print(f"CPU budget from the last size run: {cpu_ms:.2f} ms per agent-tick -> "
              f"{cores} cores hold about {int(cores * 1000 / (50 * cpu_ms))} agents at 50 Hz "
              "(CPU per tick grows when other jobs compete for the cores)")


def _rates(rates: list[int], args: argparse.Namespace) -> int:
    """The same work per tick at several tick rates: what the sleep between ticks costs."""
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print(f"realtime, 6 agents, {args.rt_duration:g} s, {args.rt_transport}, circle + cycle "
          "graph, monitor on, no capture; the same step at each rate, rounds interleaved")
    print(f"{'rate Hz':>7} {'round':>5} {'CPU ms/agent-tick':>18} {'misses':>8} {'late':>6}")
    with tempfile.TemporaryDirectory(prefix="mavguard-bench-") as tmp_name:
        for rnd in (1, 2):
            for rate in rates:
                r = _realtime(6, args.rt_duration, args.rt_transport, False, True,
                              Path(tmp_name), rate)
                print(f"{rate:7d} {rnd:5d} {_fmt(r['cpu_ms'], 18)} "
                      f"{100 * (r['miss_rate'] or 0):7.2f}% {r['late_ticks']:6d}"
                      + ("" if r["status"] == 0 else "  (failed)"), flush=True)
    return 0


def _fmt(value: float | None, width: int = 7) -> str:
    return f"{value:{width}.2f}" if value is not None else f"{'-':>{width}}"


if __name__ == "__main__":
    sys.exit(main())
