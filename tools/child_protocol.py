"""The line protocol between ``mavguard run`` (the launcher) and its agent hosts.

An agent host (``mavguard agent``, :mod:`tools.commands.agent`) talks to the launcher that
started it (:mod:`tools.launcher`) in lines of ASCII:

* host -> launcher, on the host's stdout: ``ready`` once its transport is open and its
  agents built; ``tick K`` once a second of scenario time; ``done K`` at the end, after
  the onboard logs are closed and the summaries written;
* launcher -> host, on the host's stdin: ``go EPOCH_NS``, the wall time of tick 0
  (``time.time_ns``), which starts every host's first tick together. The end of the
  host's stdin (the launcher went away) ends the run at the host's next check.

Both sides use this module: the host's half (:func:`say_ready`, :func:`say_tick`,
:func:`say_done`, :func:`wait_go`, :func:`stdin_open`) and the launcher's
(:func:`go_line`, :func:`parse`).
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from typing import NamedTuple

READY = "ready"
TICK = "tick"
DONE = "done"
GO = "go"

GO_TIMEOUT_S = 900.0
"""How long a host waits for ``go`` after ``ready`` (a launcher that never answers)."""


# ----------------------------------------------------------------- the host's half


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def say_ready() -> None:
    _say(READY)


def say_tick(tick: int) -> None:
    _say(f"{TICK} {int(tick)}")


def say_done(ticks: int) -> None:
    _say(f"{DONE} {int(ticks)}")


def wait_go(stop: threading.Event, timeout_s: float = GO_TIMEOUT_S) -> int | None:
    """Read ``go EPOCH`` from stdin: the epoch; None on end of stdin (the launcher gone), a
    line that is not ``go``, ``stop`` or the timeout."""
    end = time.monotonic() + timeout_s
    buf = b""
    fd = sys.stdin.fileno()
    while not stop.is_set() and time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if not ready:
            continue
        chunk = os.read(fd, 256)
        if not chunk:
            return None
        buf += chunk
        if b"\n" in buf:
            words = buf.split(b"\n", 1)[0].split()
            if len(words) == 2 and words[0] == GO.encode() and words[1].isdigit():
                return int(words[1])
            return None
    return None


def stdin_open() -> bool:
    """False once the launcher closed the host's stdin (it exited or was killed)."""
    try:
        ready, _, _ = select.select([sys.stdin.fileno()], [], [], 0)
        if ready:
            return bool(os.read(sys.stdin.fileno(), 256))
    except (OSError, ValueError):
        return False
    return True


# ------------------------------------------------------------- the launcher's half


def go_line(epoch_ns: int) -> bytes:
    """The ``go`` line for a host's stdin."""
    return f"{GO} {int(epoch_ns)}\n".encode()


class Line(NamedTuple):
    """A host's line: ``kind`` (:data:`READY`, :data:`TICK` or :data:`DONE`) and its tick
    (None for ``ready``, or a ``done`` without one)."""

    kind: str
    tick: int | None


def parse(line: bytes) -> Line | None:
    """A line a host printed; None for anything else (a host's stray output)."""
    words = line.decode(errors="replace").split()
    if not words:
        return None
    if words[0] == READY and len(words) == 1:
        return Line(READY, None)
    if words[0] == TICK and len(words) == 2 and words[1].isdigit():
        return Line(TICK, int(words[1]))
    if words[0] == DONE and len(words) <= 2:
        return Line(DONE, int(words[1]) if len(words) == 2 and words[1].isdigit() else None)
    return None
