"""The garbage collector while agents step (hosts, the in-process runner, replay jobs).

A tick makes and frees many containers (the frames' tuples, reports, monitor inputs) that
die by reference count. With Python's first threshold (700) their transient count set off
a young pass several times a tick, and each pass promoted what was still in use, so older
passes came often: 100 agents in one process (6 s, cycle, monitor lag 6) spent 750-800 ms
of their 11 s of CPU in 1 150 young, 104 middle and 9 full passes (a full one 27-29 ms,
every hosted agent stopped meanwhile); with :data:`YOUNG_THRESHOLD` 65 ms in 14 young
passes and one middle one (27-30 ms: the longest pause stays, once a flight instead of 9
times). A realtime host of 50 agents: 550 passes and 140-230 ms in 6 s before, one after. Only
when cyclic garbage is reclaimed changes (a flight makes little: 2 400 such objects in
that one, taken by the next young pass), never what an agent computes.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

YOUNG_THRESHOLD = 10_000
"""The collector's first threshold while agents step (the others stay as they are)."""


def begin() -> tuple[int, ...]:
    """Set :data:`YOUNG_THRESHOLD`; returns the thresholds to give :func:`end`."""
    before = gc.get_threshold()
    gc.set_threshold(YOUNG_THRESHOLD, *before[1:])
    return before


def end(before: tuple[int, ...]) -> None:
    gc.set_threshold(*before)


@contextlib.contextmanager
def stepping() -> Iterator[None]:
    """:data:`YOUNG_THRESHOLD` inside, the thresholds as they were after."""
    before = begin()
    try:
        yield
    finally:
        end(before)
