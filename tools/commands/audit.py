"""``mavguard audit``: known MAVLink signing, routing and parser flaws, tried on an endpoint.

Exit status 0 when the target is immune to every case, 1 otherwise (a case vulnerable or
inconclusive), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "audit", help="try known MAVLink signing and parser flaws on an endpoint",
        description="A black-box battery against a MAVLink 2 endpoint that answers "
                    "PARAM_REQUEST_READ (or COMMAND_LONG, --probe command): timestamp "
                    "poisoning, replay, cross-link replay, unsigned requests, an idle "
                    "signer, an identity flood, CRC-valid garbage, zero-truncated payloads, "
                    "unknown incompat flags, bad lengths (README, Auditing an endpoint). "
                    "Exit 0 when immune to every case, 1 otherwise.")
    p.add_argument("--target", required=True, metavar="URI",
                   help="udp:HOST:PORT (the endpoint listens there) or udpin:HOST:PORT "
                        "(listen here; the endpoint sends first, e.g. mavguard run --gcs)")
    p.add_argument("--sysid", type=int, default=1, metavar="N",
                   help="the target's MAVLink system id (default 1)")
    p.add_argument("--signing-key", default=None, metavar="HEX",
                   help="the signing key: 64 hex digits or a passphrase (SHA-256), as the "
                        "scenario's [signing] key; without it the signing cases are "
                        "inconclusive")
    p.add_argument("--probe", choices=("param", "command"), default="param",
                   help="param: PARAM_REQUEST_READ answered by PARAM_VALUE (default); "
                        "command: MAV_CMD_REQUEST_MESSAGE acknowledged ACCEPTED (for "
                        "endpoints that answer reads from anyone, as mavguard's agents)")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="how long to wait for each answer (default 1 s)")
    p.add_argument("--idle", type=float, default=5.0, metavar="S",
                   help="the idle signer's silence (default 5 s; the reported flaw needs "
                        "90 s)")
    p.add_argument("--flood", type=int, default=100_000, metavar="N",
                   help="identities in the flood (default 100000)")
    p.add_argument("--case", action="append", default=None, metavar="NAME",
                   help="run only this case (repeatable)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    return p


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from attacks.proxy import signing_from_hex
    from tools.audit import run_audit
    from tools.audit.wire import parse_target

    parse_target(args.target)
    if not 1 <= args.sysid <= 254:
        raise ConfigError(f"--sysid must be 1..254, got {args.sysid}")
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be > 0 s, got {args.timeout:g}")
    if not args.idle >= 0:
        raise ConfigError(f"--idle must be >= 0 s, got {args.idle:g}")
    if not 1 <= args.flood <= 8_000_000:
        raise ConfigError(f"--flood must be 1..8000000, got {args.flood}")
    signing = signing_from_hex(args.signing_key)
    report = run_audit(args.target, args.sysid, signing.key if signing else None,
                       probe=args.probe, timeout_s=args.timeout, idle_s=args.idle,
                       flood=args.flood, only=tuple(args.case or ()))
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(format_table(report))
    return 0 if report.immune else 1


def format_table(report: Any) -> str:
    """The report as a text table: case, source, result, evidence."""
    rows = [(r.case, r.source, r.outcome.value, r.evidence) for r in report.results]
    head = ("case", "source", "result", "evidence")
    widths = [max(len(head[i]), *(len(row[i]) for row in rows)) if rows else len(head[i])
              for i in range(3)]
    lines = [f"audit of {report.target} (probe {report.probe}, signing "
             f"{'on' if report.signing else 'off'}, usual latency "
             + (f"{report.usual_latency_s * 1000:.0f} ms" if report.usual_latency_s is not None
                else "unknown") + f", {report.duration_s:.1f} s)"]
    for row in (head, *rows):
        lines.append("  ".join(cell.ljust(widths[i]) for i, cell in enumerate(row[:3]))
                     + "  " + row[3])
    verdict = "immune to every case" if report.immune else "NOT immune to every case"
    lines.append(verdict)
    return "\n".join(lines)
