"""Run the full detection battery (tools/battery/full.toml) and print the table.

Usage: ``python -m tools.bench.battery [--battery full] [--jobs N] [--out DIR]``.
Same as ``mavguard sweep --battery full``; prints the wall time and the run count
(docs/detection.md quotes the output). Roughly 10-15 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--battery", default="full")
    parser.add_argument("--jobs", type=int, default=None)
    parser.add_argument("--out", default="runs/bench-battery")
    parser.add_argument("--rescore", metavar="SWEEP_JSON", default=None,
                        help="print the tables of an existing sweep.json without running")
    args = parser.parse_args(argv)
    import json

    from tools.battery import load_battery
    from tools.sweep import (
        check_claims,
        format_minimum_by_swarm,
        format_table,
        minimum_by_swarm,
        summarise,
        sweep,
    )

    battery = load_battery(args.battery)
    if args.rescore:
        doc = json.loads(Path(args.rescore).read_text())
        summary = summarise(doc["runs"])
        summary["claims"] = check_claims(summary["rows"], battery.claims)
        summary["minimum_by_swarm"] = minimum_by_swarm(doc["runs"])
        summary["wall_time_s"] = doc.get("wall_time_s", 0.0)
        summary["cpu_time_s"] = sum(r.get("cpu_s", 0.0) for r in doc["runs"])
    else:
        summary = sweep(battery, out_dir=Path(args.out), jobs=args.jobs, stream=sys.stderr)
    hours = sum(e["hours"] for e in summary["false_alarms"].values())
    print(f"battery {battery.name}: {summary['runs']} runs, {summary['wall_time_s']:.0f} s wall "
          f"({summary.get('cpu_time_s', 0):.0f} s CPU in the runs), "
          f"{hours:.2f} h of attack-free exposure in total")
    print(format_table(summary))
    print()
    print(format_minimum_by_swarm(summary["minimum_by_swarm"]))
    print(f"\nwrote {args.out}/sweep.json and {args.out}/detection_probability.png")
    return 1 if summary["error_count"] else 0


if __name__ == "__main__":
    sys.exit(main())
