"""The ``mavguard`` command line: one entry point, one module per subcommand.

Each subcommand lives in ``tools/commands/<name>.py`` and exposes
``add_parser(subparsers) -> argparse.ArgumentParser`` and ``run(args) -> int``.
A command is listed only when its module exists (``importlib.util.find_spec``;
absent, never faked). Only the chosen subcommand's module is imported (all of
them for ``--help``), and every ``tools.commands`` module keeps its heavy imports inside
``run``, so ``mavguard --help`` and agent start-up stay fast.

Errors: a :class:`agents.errors.ConfigError` prints one line on stderr and
exits 2 (no traceback); Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from typing import Any

# (command, module) in the order ``--help`` lists them.
COMMANDS: tuple[tuple[str, str], ...] = (
    ("run", "tools.commands.run"),
    ("scenarios", "tools.commands.scenarios"),
    ("check", "tools.commands.check"),
    ("replay", "tools.commands.replay"),
    ("report", "tools.commands.report"),
    ("capture-info", "tools.commands.capture_info"),
    ("merge", "tools.commands.merge"),
    ("proxy", "tools.commands.proxy"),
    ("router", "tools.commands.router"),
    ("sweep", "tools.commands.sweep"),
    ("agent", "tools.commands.agent"),
    ("audit", "tools.commands.audit"),
    ("cache", "tools.commands.cache"),
)


def available_commands() -> list[tuple[str, str]]:
    """The (command, module) pairs whose module is present in this install."""
    present = []
    for command, module in COMMANDS:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if found:
            present.append((command, module))
    return present


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """The parser; only the module of the chosen subcommand (or all, for --help) is imported."""
    parser = argparse.ArgumentParser(
        prog="mavguard",
        description="MAVLink 2 SITL bridge for formation-flying UAV swarms under cyber attack.",
    )
    parser.add_argument("--version", action=_VersionAction, nargs=0,
                        help="show the program's version number and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for command, module in available_commands():
        if chosen is not None and chosen != command and chosen in dict(COMMANDS):
            # Another subcommand was named: register a cheap placeholder only.
            sub.add_parser(command)
            continue
        mod = importlib.import_module(module)
        p = mod.add_parser(sub)
        p.set_defaults(_module=module)
    return parser


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata costs ~20-40 ms of
    every command's start-up, agents' included)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        print(f"{parser.prog} {mavguard_version()}")  # on stdout, as argparse's own version action
        parser.exit()


def mavguard_version() -> str:
    """The installed mavguard version (``0+checkout`` when run from a checkout)."""
    try:
        from importlib.metadata import version

        return version("mavguard")
    except Exception:  # noqa: BLE001 - not installed: running from a checkout
        return "0+checkout"


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``mavguard`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from agents.errors import ConfigError, MavguardError

    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(args_list)
        args = parser.parse_args(args_list)
        if not getattr(args, "_module", None):
            parser.print_help(sys.stderr)
            return 2
        mod = importlib.import_module(args._module)
        return int(mod.run(args) or 0)
    except ConfigError as exc:
        print(f"mavguard: error: {exc}", file=sys.stderr)
        return 2
    except MavguardError as exc:  # transport, codec, design: one line, no traceback
        print(f"mavguard: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mavguard: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError as exc:
        if not _stdout_gone():  # another pipe (a worker's, a socket's): a real failure
            print(f"mavguard: error: {exc}", file=sys.stderr)
            return 1
        import os  # `mavguard capture-info X | head`: the reader left, not an error

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second BrokenPipeError at interpreter exit
        return 0


def _stdout_gone() -> bool:
    """Standard output is a pipe whose reader has left (its write end polls as an error)."""
    import os
    import select
    import stat

    try:
        fd = sys.stdout.fileno()
        if not stat.S_ISFIFO(os.fstat(fd).st_mode):
            return False
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, ValueError, OSError):  # no real stdout (captured, closed)
        return False


if __name__ == "__main__":
    sys.exit(main())
