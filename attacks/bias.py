"""``bias``: a constant offset on the target's broadcast position (paper: x).

Every LOCAL_POSITION_NED frame of the target inside the window leaves with
``magnitude`` metres added to each chosen axis (``axis = "all"``: x, y, z);
the CRC is fixed, a keyed attacker re-signs, a keyless one leaves the old
(now invalid) signature.
"""

from __future__ import annotations

from attacks.base import FieldAttack, register


@register
class BiasStage(FieldAttack):
    kind = "bias"

    def alter(self, fields: list[float], t_ns: int) -> list[float]:
        offset = self.spec.magnitude
        for index in self.axis_indices:
            fields[index] += offset
        return fields
