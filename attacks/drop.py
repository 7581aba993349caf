"""``drop``: frames of the target lost with a probability (DoS, jamming).

A link-level attack: every frame of the target inside the window (any
message type) is dropped with probability ``probability``, independently,
from a generator seeded with the stage seed. ``direction`` only tells the
runtime which chain the stage sits on.
"""

from __future__ import annotations

import random
from typing import Any

from attacks.base import AttackStage
from attacks.spec import AttackSpec


class DropStage(AttackStage):
    kind = "drop"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self.probability = float(spec.params["probability"])
        self._rng = random.Random(self.seed)

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        if self._rng.random() < self.probability:
            self.counters["dropped"] += 1
            return []
        return [frame]
