"""Clocks of the runtime: lockstep (as fast as it goes) and realtime (wall clock).

The runtime is the only place that reads time (docs/design.md, "Time"); it
does so through one of these injected objects. Scenario time is integer
nanoseconds: tick ``k`` starts at ``k * period_ns``.

* :class:`LockstepClock` never sleeps. Its ``deadline_ns`` is "no deadline":
  the runtime waits for the neighbours' tick markers (the barrier) instead,
  bounded by a wall-clock timeout measured with :meth:`Clock.wall_ns`.
* :class:`RealtimeClock` maps scenario time to the wall clock from a shared
  epoch (``time.time_ns()`` at the launcher, so agent processes tick in
  phase). Tick ``k`` starts at ``epoch + k * period``; the consume deadline is
  three quarters into the tick (:data:`CONSUME_AT`), which leaves a quarter
  period for the step (0.3-1 ms) before the next broadcast.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

CONSUME_AT = 0.75
"""Realtime consume deadline as a fraction of the period after the tick start.

Late enough that a sender scheduled 10-14 ms late on a loaded 2-core machine still
makes it at 50 Hz, early enough that the step ends before the next tick."""


class Clock(Protocol):
    """What the runtime needs from a clock."""

    realtime: bool
    period_ns: int

    def tick_ns(self, tick: int) -> int:
        """Scenario time of the start of ``tick``, ns."""
        ...

    def wait_tick(self, tick: int) -> int:
        """Block until ``tick`` may start; returns its lateness in ns (0 if on time)."""
        ...

    def deadline_ns(self, tick: int) -> int | None:
        """Wall time (``wall_ns`` scale) by which tick inputs must be in; None = barrier."""
        ...

    def wall_ns(self) -> int:
        """Wall clock, ns (for timeouts and wall-time fields only)."""
        ...


class LockstepClock:
    """Deterministic clock: ticks follow each other as fast as the barrier allows."""

    realtime = False

    def __init__(self, period_ns: int, wall: Callable[[], int] = time.monotonic_ns) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self._wall = wall

    def tick_ns(self, tick: int) -> int:
        return tick * self.period_ns

    def wait_tick(self, tick: int) -> int:
        return 0

    def deadline_ns(self, tick: int) -> int | None:
        return None

    def wall_ns(self) -> int:
        return self._wall()


class RealtimeClock:
    """Wall-clock ticks at ``1e9 / period_ns`` Hz from ``epoch_ns`` (``time.time_ns`` scale).

    Parameters
    ----------
    period_ns : int
        Tick period, ns.
    epoch_ns : int, optional
        Wall time of tick 0 (shared by all agents of a run); default: now.
    wall, sleep : callables
        Injected for tests; default ``time.time_ns`` and ``time.sleep``.
    """

    realtime = True

    def __init__(self, period_ns: int, epoch_ns: int | None = None,
                 wall: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self._wall = wall
        self._sleep = sleep
        self.epoch_ns = wall() if epoch_ns is None else int(epoch_ns)

    def tick_ns(self, tick: int) -> int:
        return tick * self.period_ns

    def wall_of(self, t_ns: int) -> int:
        """Wall time of scenario time ``t_ns``."""
        return self.epoch_ns + t_ns

    def wait_tick(self, tick: int) -> int:
        start = self.wall_of(self.tick_ns(tick))
        while True:
            now = self._wall()
            if now >= start:
                return now - start
            self._sleep(min((start - now) / 1e9, 0.05))

    def deadline_ns(self, tick: int) -> int | None:
        return self.wall_of(self.tick_ns(tick) + int(self.period_ns * CONSUME_AT))

    def wall_ns(self) -> int:
        return self._wall()


def make_clock(kind: str, period_ns: int, epoch_ns: int | None = None) -> Clock:
    """``"lockstep"`` or ``"realtime"`` clock for ``period_ns``."""
    if kind == "lockstep":
        return LockstepClock(period_ns)
    if kind == "realtime":
        return RealtimeClock(period_ns, epoch_ns)
    raise ValueError(f"unknown clock {kind!r} (lockstep | realtime)")
