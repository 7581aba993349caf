"""``noise``: seeded gaussian noise on the target's broadcast position.

Each chosen axis of every LOCAL_POSITION_NED frame of the target inside the
window gets an independent N(0, magnitude^2) sample (metres) from a
generator seeded with the stage seed: the same seed gives the same noise.
"""

from __future__ import annotations

import random
from typing import Any

from attacks.base import FieldAttack
from attacks.spec import AttackSpec


class NoiseStage(FieldAttack):
    kind = "noise"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self._rng = random.Random(self.seed)

    def alter(self, fields: list[float], t_ns: int) -> list[float]:
        std = self.spec.magnitude
        gauss = self._rng.gauss
        for index in self.axis_indices:
            fields[index] += gauss(0.0, std)
        return fields
