"""``delay``: frames of the target held back by a fixed or random latency.

A link-level attack: every frame of the target inside the window (any
message type) is held for ``delay_s`` plus, when ``jitter_s > 0``, a uniform
seeded extra in ``[0, jitter_s)``; :meth:`poll` releases the frames whose
time has come, in release order (jitter may reorder, as on a real link).
Frames held when the window closes are still released at their time.
"""

from __future__ import annotations

import heapq
import random
from typing import Any

from attacks.base import AttackStage
from attacks.spec import AttackSpec


class DelayStage(AttackStage):
    kind = "delay"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self.delay_ns = round(float(spec.params["delay_s"]) * 1e9)
        self.jitter_ns = round(float(spec.params["jitter_s"]) * 1e9)
        self._rng = random.Random(self.seed)
        self._held: list[tuple[int, int, bytes]] = []
        self._order = 0

    @property
    def held(self) -> int:
        """Frames currently held back."""
        return len(self._held)

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        release = t_ns + self.delay_ns
        if self.jitter_ns > 0:
            release += int(self._rng.random() * self.jitter_ns)
        if release <= t_ns:
            return [frame]
        self._order += 1
        heapq.heappush(self._held, (release, self._order, frame))
        self.counters["delayed"] += 1
        return []

    def emit(self, t_ns: int, on: bool) -> list[bytes]:
        out: list[bytes] = []
        held = self._held
        while held and held[0][0] <= t_ns:
            out.append(heapq.heappop(held)[2])
        return out

    def next_deadline_ns(self, t_ns: int) -> int | None:
        edge = super().next_deadline_ns(t_ns)
        if not self._held:
            return edge
        due = self._held[0][0]
        return due if edge is None else min(due, edge)
