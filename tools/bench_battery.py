"""Run the full detection battery (tools/battery/full.toml) and print the table.

Usage: ``python tools/bench_battery.py [--battery full] [--jobs N] [--out DIR]``.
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
    args = parser.parse_args(argv)
    from tools.battery import load_battery
    from tools.sweep import format_table, sweep

    battery = load_battery(args.battery)
    summary = sweep(battery, out_dir=Path(args.out), jobs=args.jobs, stream=sys.stderr)
    hours = sum(e["hours"] for e in summary["false_alarms"].values())
    print(f"battery {battery.name}: {summary['runs']} runs, {summary['wall_time_s']:.0f} s wall "
          f"({summary.get('cpu_time_s', 0):.0f} s CPU in the runs), "
          f"{hours:.2f} h of attack-free exposure in total")
    print(format_table(summary))
    print(f"\nwrote {args.out}/sweep.json and {args.out}/detection_probability.png")
    return 1 if summary["error_count"] else 0


if __name__ == "__main__":
    sys.exit(main())
