"""Attacks of SPEC §3 as stages of the bridge chain, and the standalone proxy.

``parse_attack_table`` / ``parse_attack_cli`` give an :class:`AttackSpec`;
``build_stage`` turns a frame attack into a stage; ``disturbance_for`` gives
the node attack's acceleration for the emulator.
"""

from attacks.base import AttackStage
from attacks.node import disturbance_for
from attacks.registry import build_stage, is_frame_attack, registered_kinds
from attacks.spec import KINDS, AttackSpec, parse_attack_cli, parse_attack_table

__all__ = ["KINDS", "AttackSpec", "AttackStage", "build_stage", "disturbance_for",
           "is_frame_attack", "parse_attack_cli", "parse_attack_table", "registered_kinds"]
