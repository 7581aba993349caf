"""``mavguard sweep``: run a battery of scenarios and tabulate detection quality."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "sweep", help="detection quality over a battery of scenarios (lockstep, parallel)",
        description="Run a battery of scenarios in lockstep (in-process runner, one worker "
                    "per core, every run seeded) and print, per attack kind and magnitude, "
                    "isolation accuracy, detection latency (median, p95), missed "
                    "detections, and false alarms per hour of attack-free flight. Writes "
                    "DIR/sweep.json and DIR/detection_probability.png. See docs/detection.md.")
    p.add_argument("--battery", default="quick", metavar="quick|full|FILE",
                   help="built-in battery name or a battery TOML file (default: quick)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes (default: the usable cores)")
    p.add_argument("--cluster", default=None, metavar="tcp://HOST:PORT|local:N",
                   help="run the runs as tasks on the Dask distributed cluster of that "
                        "scheduler (every worker with this mavguard installed), or on a "
                        "local cluster of N worker processes (loopback, no dashboard); "
                        "needs the cluster extra: pip install 'mavguard[cluster]'")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default runs/sweep-<battery>)")
    p.add_argument("--late", type=float, default=0.0, metavar="P",
                   help="emulate realtime deadline misses: each (receiver, sender, tick) "
                        "delivery comes one tick late with probability P (seeded per run), "
                        "monitors run with the realtime lag (default 0: plain lockstep)")
    p.add_argument("--list", action="store_true",
                   help="print the runs of the battery and exit without running them")
    return p


def run(args: argparse.Namespace) -> int:
    from contextlib import nullcontext

    from agents.errors import ConfigError
    from tools.battery import load_battery
    from tools.sweep import format_table, sweep
    from tools.sweep_cluster import dask_client, parse_cluster, require_distributed

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    cluster = None
    if args.cluster is not None:
        if args.jobs is not None:
            raise ConfigError("--jobs and --cluster exclude each other (a cluster has its "
                              "own workers)")
        cluster = parse_cluster(args.cluster)
        require_distributed()
    if not 0.0 <= args.late < 1.0:
        raise ConfigError(f"--late must be in [0, 1), got {args.late}")
    battery = load_battery(args.battery)
    if args.list:
        for r in battery.runs:
            print(f"{r.index:5d} {r.family:<20} {r.swarm_label:<16} {r.sweep}={r.value:g} "
                  f"target={r.target} noise={r.noise[0]:g}/{r.noise[1]:g} seed={r.seed} "
                  f"{r.duration_s:g}s")
        print(f"{len(battery.runs)} runs")
        return 0
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{battery.name}"
    from tools.outdir import writable_dir

    writable_dir(out)  # a sweep takes minutes: refuse a directory it cannot write first
    with dask_client(cluster) if cluster is not None else nullcontext() as client:
        summary = sweep(battery, out_dir=out, jobs=args.jobs, stream=sys.stderr,
                        late=args.late, cluster=client)
    print(f"battery {battery.name}: {summary['runs']} runs in {summary['wall_time_s']:.1f} s"
          + (f" on {cluster.describe()}" if cluster is not None else "")
          + (f", {args.late:.1%} of deliveries a tick late (realtime monitor lag)"
             if args.late else ""))
    print(format_table(summary))
    print(f"\nwrote {out / 'sweep.json'} and {out / 'detection_probability.png'}")
    return 1 if summary["error_count"] else 0
