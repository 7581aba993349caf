"""``mavguard router``: a Zenoh router, one per machine, linked to the others.

Configuration by :mod:`bridge.transport.zenoh_config` (endpoints, mutual TLS,
user/password). While it runs, the router prints a line each time the number of
routers it is linked to changes (``linked to N router(s)``), so a link refused for a
wrong CA or password shows as a link that never comes.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from pathlib import Path
from typing import Any

LINK_POLL_S = 0.2
"""How often the router looks at its links to other routers."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "router", help="run a Zenoh router (swarms over several machines)",
        description="Run a Zenoh router: one per machine, linked to the routers of the "
                    "other machines with --connect; the agents of a machine connect to "
                    "its router. Access control: mutual TLS (--tls-cert/--tls-key/"
                    "--tls-ca, tls/HOST:PORT endpoints) and Zenoh user/password "
                    "authentication (--credentials: accepted users; --user/--password: "
                    "what this router presents to the routers it links to). Stops on "
                    "Ctrl-C or SIGTERM. See README, `mavguard router`.")
    p.add_argument("--listen", action="append", metavar="tcp/HOST:PORT", required=True,
                   help="endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="another router to link to (repeatable; retried until it is up)")
    p.add_argument("--tls-cert", metavar="PEM", help="this router's certificate (TLS)")
    p.add_argument("--tls-key", metavar="PEM", help="its private key (TLS)")
    p.add_argument("--tls-ca", metavar="PEM",
                   help="the CA that signed every node's certificate (TLS)")
    p.add_argument("--credentials", metavar="FILE",
                   help="user:password lines accepted from whoever connects")
    p.add_argument("--user", metavar="NAME",
                   help="user this router presents on its links (needs --credentials)")
    pw = p.add_mutually_exclusive_group()
    pw.add_argument("--password", metavar="PW", help="its password (visible in ps)")
    pw.add_argument("--password-file", metavar="FILE",
                    help="file whose first line is its password")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until interrupted)")
    return p


def _auth(args: argparse.Namespace) -> Any:
    from bridge.transport.zenoh_config import UserPassword, read_password_file

    password = args.password
    if args.password_file is not None:
        password = read_password_file(Path(args.password_file))
    if args.user is None and password is None and args.credentials is None:
        return None
    return UserPassword(args.user, password,
                        Path(args.credentials) if args.credentials else None)


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from bridge.transport.zenoh_config import Tls, open_configured, router_config

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration:g}")
    tls = Tls.from_options(args.tls_cert, args.tls_key, args.tls_ca)
    auth = _auth(args)
    conf = router_config(args.listen, args.connect, tls=tls, auth=auth)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    router = open_configured(conf)
    extras = ["TLS"] * (tls is not None) + ["user/password"] * (auth is not None)
    print(f"zenoh router listening on {', '.join(args.listen)}"
          + (f" ({', '.join(extras)})" if extras else ""), flush=True)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    linked = 0
    try:
        while not stop.is_set():
            now_linked = len(list(router.info.routers_zid()))
            if now_linked != linked:
                linked = now_linked
                print(f"linked to {linked} router(s)", flush=True)
            wait = LINK_POLL_S if deadline is None else min(LINK_POLL_S,
                                                            deadline - time.monotonic())
            if wait <= 0 or stop.wait(wait):
                break
    except KeyboardInterrupt:
        pass
    finally:
        router.close()
    return 0
