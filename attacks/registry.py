"""The attack kinds that have a frame stage, and :func:`build_stage`.

An explicit table (kind -> stage class) instead of self-registration: each kind
module imports only :mod:`attacks.base` (and :mod:`attacks.mavframe`), and this
module imports the kind modules, on first use (a process that runs no attack never
imports them), so no import goes round in a circle. A new kind is one line in
:func:`_stage_classes` (and its name in :data:`attacks.spec.KINDS`).
"""

from __future__ import annotations

import functools

from agents.config import SigningConfig
from agents.errors import ConfigError
from attacks.base import AttackStage
from attacks.spec import AttackSpec

__all__ = ["build_stage", "is_frame_attack", "registered_kinds"]


@functools.cache
def _stage_classes() -> dict[str, type[AttackStage]]:
    """``kind -> stage class`` of every frame attack."""
    from attacks.bias import BiasStage
    from attacks.delay import DelayStage
    from attacks.drop import DropStage
    from attacks.flood import FloodStage
    from attacks.node import NodeInboundStage
    from attacks.noise import NoiseStage
    from attacks.replay import ReplayStage
    from attacks.spoof import SpoofStage

    classes: tuple[type[AttackStage], ...] = (
        NodeInboundStage, BiasStage, NoiseStage, ReplayStage, DelayStage, DropStage,
        SpoofStage, FloodStage,
    )  # fmt: skip
    table: dict[str, type[AttackStage]] = {}
    for cls in classes:
        if not cls.kind or cls.kind in table:
            raise ValueError(f"stage kind {cls.kind!r} empty or listed twice")
        table[cls.kind] = cls
    return table


def registered_kinds() -> tuple[str, ...]:
    """Kinds that have a frame stage (``node`` means ``node`` via "inbound")."""
    return tuple(sorted(_stage_classes()))


def is_frame_attack(spec: AttackSpec) -> bool:
    """False for the node attack via the emulator (see :func:`attacks.node.disturbance_for`)."""
    return not (spec.kind == "node" and spec.via == "emulator")


def build_stage(spec: AttackSpec, *, signing: SigningConfig | None = None,
                rate_hz: float = 50.0, seed: int = 0) -> AttackStage:
    """The stage for ``spec`` (a ``bridge.stages.Stage``).

    ``seed`` is used when the spec names no ``seed`` of its own (the runtime
    passes one derived from the scenario seed and the attack's index).

    Raises
    ------
    ConfigError
        For ``node`` via "emulator", which is not a frame stage.
    """
    if not is_frame_attack(spec):
        raise ConfigError("attack 'node': via = \"emulator\" is not a frame stage "
                          "(use attacks.node.disturbance_for)")
    try:
        cls = _stage_classes()[spec.kind]
    except KeyError:
        raise ConfigError(f"attack: no stage for kind {spec.kind!r}") from None
    return cls(spec, signing=signing, rate_hz=rate_hz, seed=seed)
