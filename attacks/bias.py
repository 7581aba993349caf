"""``bias``: an offset on the target's broadcast position (paper: x), constant or a ramp.

Every LOCAL_POSITION_NED frame of the target inside the window leaves with
``magnitude + rate * (t - start_s)`` metres added to each chosen axis (``axis = "all"``:
x, y, z; ``rate`` in m/s, default 0: the paper's constant bias; t the frame's time);
the CRC is fixed, a keyed attacker re-signs, a keyless one leaves the old
(now invalid) signature.
"""

from __future__ import annotations

from typing import Any

from attacks.base import FieldAttack
from attacks.spec import AttackSpec


class BiasStage(FieldAttack):
    kind = "bias"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self.rate = float(spec.params.get("rate", 0.0))

    def offset(self, t_ns: int) -> float:
        """The offset (m) at ``t_ns``: ``magnitude + rate * (t - start_s)``."""
        if not self.rate:
            return self.spec.magnitude
        return self.spec.magnitude + self.rate * (t_ns - self._start_ns) / 1e9

    def alter(self, fields: list[float], t_ns: int) -> list[float]:
        offset = self.offset(t_ns)
        for index in self.axis_indices:
            fields[index] += offset
        return fields
