"""``mavguard run SCENARIO``: the swarm, one OS process per UAV."""

from __future__ import annotations

import argparse
import signal
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "run", help="run a scenario: one process per UAV over Zenoh or UDP",
        description="Run SCENARIO (a built-in name, see `mavguard scenarios`, or a TOML file) "
                    "with one OS process per UAV exchanging MAVLink 2 frames. Writes "
                    "DIR/report.json and DIR/capture.mcap.")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name or path to a .toml file")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default runs/<scenario>-<timestamp>)")
    p.add_argument("--transport", choices=("zenoh", "udp"), default=None,
                   help="mesh transport (default: the scenario's, normally zenoh)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="lockstep: deterministic, as fast as it goes; realtime: wall-clock "
                        "ticks (default: the scenario's)")
    p.add_argument("--gcs", metavar="udp:HOST:PORT", default=None,
                   help="forward every agent's frames to a ground station and take its "
                        "frames back")
    p.add_argument("--no-capture", action="store_true",
                   help="do not record onboard logs / capture.mcap")
    p.add_argument("--quiet", action="store_true", help="no progress and no summary")
    return p


def run(args: argparse.Namespace) -> int:
    from tools.scenario import load_scenario, overrides

    scenario = overrides(load_scenario(args.scenario), transport=args.transport,
                         clock=args.clock)
    from agents.errors import ConfigError, DesignError
    from agents.formation import swarm_graph
    from agents.stability import require_stable
    from tools.launcher import Terminated, launch

    try:  # refuse gains that do not stabilise the formation before starting any process
        require_stable(swarm_graph(scenario.swarm), scenario.vehicle, scenario.rate_hz)
    except DesignError as exc:
        raise ConfigError(f"{scenario.source.name if scenario.source else scenario.name}: "
                          f"{exc}") from None

    def on_sigterm(signum: int, frame: object) -> None:
        raise Terminated  # same clean stop as Ctrl-C: children stopped, report written

    signal.signal(signal.SIGTERM, on_sigterm)
    result = launch(scenario, args.out, gcs=args.gcs, quiet=args.quiet,
                    record=not args.no_capture)
    return result.status
