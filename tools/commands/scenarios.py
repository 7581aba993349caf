"""``mavguard scenarios``: list the built-in scenarios."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "scenarios", help="list the built-in scenarios",
        description="List the built-in scenarios (run one with `mavguard run NAME`).")
    p.add_argument("--paths", action="store_true", help="also print each scenario's file")
    return p


def run(args: argparse.Namespace) -> int:
    from tools.scenario import builtin_names, load_scenario

    for name in builtin_names():
        scenario = load_scenario(name)
        line = f"{name:<14} {scenario.description}"
        if args.paths:
            line += f"  [{scenario.source}]"
        print(line)
    return 0
