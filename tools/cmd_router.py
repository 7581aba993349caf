"""``mavguard router``: a Zenoh router for swarms spread over several machines."""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "router", help="run a Zenoh router (swarms over several machines)",
        description="Run a Zenoh router that agent peers connect to, for a swarm whose "
                    "agents are started by hand (on this or other machines): `mavguard agent "
                    "--scenario S.toml --id N --out DIR --transport zenoh --run-id RUN "
                    "--endpoints connect=tcp/HOST:PORT --no-handshake` per agent (README, "
                    "Transports). Stops on Ctrl-C or SIGTERM.")
    p.add_argument("--listen", action="append", metavar="tcp/HOST:PORT", required=True,
                   help="endpoint to listen on (repeatable)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until interrupted)")
    return p


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from bridge.transport.zenoh import open_router

    for ep in args.listen:
        if not ep.startswith(("tcp/", "udp/", "quic/", "tls/")):
            raise ConfigError(f"--listen must look like tcp/HOST:PORT, got {ep!r}")
        port = ep.rsplit(":", 1)[-1]
        if ":" not in ep or not port.isdigit() or not 0 <= int(port) < 65536:
            raise ConfigError(f"--listen {ep!r}: the port must be 0..65535")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration:g}")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    router = open_router(args.listen)
    print(f"zenoh router listening on {', '.join(args.listen)}", flush=True)
    try:
        stop.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        router.close()
    return 0
