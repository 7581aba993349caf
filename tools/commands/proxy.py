"""``mavguard proxy``: a standalone MITM between two MAVLink endpoints (udp or zenoh)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

DESCRIPTION = """\
Forward MAVLink frames between --listen and --forward, passing them through
the attack stages given with --attack (KIND:key=value,..., the keys of a
scenario's [[attack]] table; e.g. bias:axis=x,magnitude=0.5 or
drop:probability=0.3). Times in the specs are seconds since the proxy
started. URIs: udp:HOST:PORT (listen binds there and answers the last client;
forward sends there and relays the replies back) or zenoh:KEYEXPR (subscribe
and publish on the key; --zenoh-connect/--zenoh-listen set the endpoints).
Stops on SIGINT/SIGTERM or after --duration and prints its counters.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from attacks.proxy import add_arguments

    p: argparse.ArgumentParser = subparsers.add_parser(
        "proxy", help="a man-in-the-middle attack proxy between two MAVLink endpoints",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    return add_arguments(p)


def run(args: argparse.Namespace) -> int:
    from agents.errors import TransportError
    from attacks.proxy import config_from_args, run_proxy

    config = config_from_args(args)  # ConfigError -> one line, exit 2 (tools.cli)
    try:
        return run_proxy(config)
    except TransportError as exc:
        print(f"mavguard proxy: error: {exc}", file=sys.stderr)
        return 1
