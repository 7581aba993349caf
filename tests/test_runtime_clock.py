"""Clocks: integer-ns tick times, realtime pacing from a shared epoch, deadline 3/4 in."""

from __future__ import annotations

import pytest

from bridge.clock import LockstepClock, RealtimeClock, make_clock


class FakeWall:
    def __init__(self, start: int) -> None:
        self.now = start
        self.sleeps: list[float] = []

    def __call__(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += int(seconds * 1e9)


def test_lockstep_never_waits_and_has_no_deadline() -> None:
    clock = LockstepClock(20_000_000, wall=lambda: 5)
    assert not clock.realtime
    assert clock.tick_ns(3) == 60_000_000
    assert clock.wait_tick(10**9) == 0
    assert clock.deadline_ns(7) is None
    assert clock.wall_ns() == 5


def test_realtime_waits_for_the_tick_and_reports_lateness() -> None:
    wall = FakeWall(1_000_000_000)
    clock = RealtimeClock(20_000_000, epoch_ns=1_000_000_000, wall=wall, sleep=wall.sleep)
    assert clock.realtime
    assert clock.wait_tick(0) == 0
    assert clock.wait_tick(5) == 0 and wall.now == 1_100_000_000  # slept to tick 5
    assert all(s <= 0.05 for s in wall.sleeps)  # sleeps in short slices (stop stays responsive)
    wall.now += 33_000_000  # busy: 33 ms past tick 5
    assert clock.wait_tick(6) == 13_000_000  # 13 ms late for tick 6, no sleep
    assert clock.deadline_ns(6) == 1_000_000_000 + 6 * 20_000_000 + 15_000_000  # 3/4 in


def test_make_clock() -> None:
    assert isinstance(make_clock("lockstep", 1000), LockstepClock)
    assert isinstance(make_clock("realtime", 1000, epoch_ns=0), RealtimeClock)
    with pytest.raises(ValueError, match="unknown clock"):
        make_clock("sundial", 1000)
    with pytest.raises(ValueError):
        LockstepClock(0)
