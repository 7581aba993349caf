"""``mavguard run SCENARIO``: the swarm, one OS process per UAV."""

from __future__ import annotations

import argparse
import os
import signal
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "run", help="run a scenario: UAV agents in OS processes over Zenoh or UDP",
        description="Run SCENARIO (a built-in name, see `mavguard scenarios`, or a TOML file) "
                    "with its UAV agents in OS processes (one or several per process) "
                    "exchanging MAVLink 2 frames. Writes DIR/report.json and "
                    "DIR/capture.mcap.")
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
                        "frames back; the agents then also send GCS telemetry and answer "
                        "parameters, commands and mission requests (README: Ground station)")
    p.add_argument("--no-capture", action="store_true",
                   help="do not record onboard logs / capture.mcap")
    p.add_argument("--no-scene", action="store_true",
                   help="leave the Foxglove scene, log and location channels out of "
                        "capture.mcap (they are added once the capture is merged)")
    p.add_argument("--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT",
                   help="serve the swarm live to Foxglove (default 127.0.0.1:8765); the run "
                        "never waits for a viewer")
    p.add_argument("--agents-per-process", metavar="K|auto", default="auto",
                   type=_per_process,
                   help="agents per host process: K, or auto (default: one process per "
                        "core but a second only for more than 6 agents, agents spread "
                        "evenly, at most 128 per process); 1 = one process per UAV. "
                        "Results do not depend on it")
    p.add_argument("--quiet", action="store_true", help="no progress and no summary")
    several = p.add_argument_group(
        "one swarm, several launchers (README 'Several machines')")
    several.add_argument("--only", metavar="IDS", default=None,
                         help="run only these agents (e.g. 1-50 or 1,3,7-9); the others "
                              "are run by other launchers joined through --connect")
    several.add_argument("--connect", metavar="EP", action="append", default=[],
                         help="Zenoh router endpoint (tcp/HOST:PORT or tls/HOST:PORT) to join "
                              "the other launchers through; repeatable")
    several.add_argument("--wait", metavar="S", type=float, default=60.0,
                         help="how long to wait for the other launchers (default 60 s)")
    several.add_argument("--run-id", default=None,
                         help="the run's name on the mesh, the same for every launcher "
                              "(default: the scenario's name)")
    several.add_argument("--tls-cert", default=None, help="TLS certificate (PEM)")
    several.add_argument("--tls-key", default=None, help="TLS private key (PEM)")
    several.add_argument("--tls-ca", default=None, help="TLS CA certificate (PEM)")
    several.add_argument("--user", default=None,
                         help="Zenoh user/password authentication: the user the hosts present")
    several.add_argument("--password-file", default=None, metavar="FILE",
                         help="its password (first line of FILE; handed to the hosts in their "
                              "environment, never written to the run directory)")
    return p


def _join(args: argparse.Namespace, scenario: Any) -> Any:
    """The :class:`tools.mesh.Join` of ``--only``/``--connect``, or None."""
    from agents.errors import ConfigError

    if args.only is None:
        if args.connect:
            raise ConfigError("--connect goes with --only IDS (the agents this launcher runs)")
        return None
    if not args.connect:
        raise ConfigError("--only needs --connect EP (a Zenoh router of the run)")
    from bridge.transport.zenoh import check_run_id
    from bridge.transport.zenoh_config import Tls, check_endpoint
    from tools.agent_ids import parse_ids
    from tools.mesh import Join

    for ep in args.connect:
        check_endpoint(ep, "--connect")
    if args.run_id is not None:
        check_run_id(args.run_id)
    if not args.wait > 0:
        raise ConfigError(f"--wait must be > 0 s, got {args.wait:g}")
    auth = None
    if args.user is not None or args.password_file is not None:
        from pathlib import Path

        from bridge.transport.zenoh_config import UserPassword, read_password_file

        if args.password_file is None:
            raise ConfigError("--user needs --password-file")
        auth = UserPassword(args.user, read_password_file(Path(args.password_file)))
    return Join(only=tuple(parse_ids(args.only)), connect=tuple(args.connect),
                run_id=args.run_id or scenario.name, wait_s=args.wait,
                tls=Tls.from_options(args.tls_cert, args.tls_key, args.tls_ca), auth=auth)


def _per_process(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a number >= 1 or auto, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"want a number >= 1 or auto, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    from tools.prefork import one_blas_thread

    # before numpy loads: the launcher stays one OS thread, so it may fork its hosts
    one_blas_thread(os.environ)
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
                    record=not args.no_capture, agents_per_process=args.agents_per_process,
                    foxglove=args.foxglove, scene=not args.no_scene,
                    join=_join(args, scenario), fork=True)
    return result.status
