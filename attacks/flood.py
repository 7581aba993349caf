"""``flood``: a third party on the mesh sends frames under ever new identities.

The "router table overflow" of the field (Damn Vulnerable Drone; ``mavguard audit``'s
identity-flood case) as a scenario attack: inside the window, next to the target's
broadcast, the stage injects ``per_tick`` HEARTBEAT frames per control period, each
from a new ``(sysid, compid, link_id)`` triple (frame ``i`` of the flood: sysid
``1 + i % 255``, compid ``2 + (i // 255) % 254``, link id ``(i // 64770) % 256``: the
first 16.5 million are distinct, and none is a member's own stream, component 1: frames
that reuse a genuine stream are the ``spoof`` attack's business; a keyed flood on a
member's stream makes its genuine frames stale). A receiver keeping state per sender or per signing
stream sees that state grow; mavguard's receivers bound it (``bridge.signing.Verifier``:
at most 4096 streams, oldest idle first, never a live one).

Signing: keyed (``keyed = true``, a compromised member holding the swarm key), every
frame is signed with a fresh stream's timestamp, so a signing receiver accepts it and
makes room for its stream; keyless (the default), the frames are unsigned and a
signing receiver refuses them as such. The genuine frames pass through untouched. The
monitors' decisions must not change: ``tests/test_attacks_flood.py``.
"""

from __future__ import annotations

import struct
from typing import Any

from agents.errors import ConfigError
from attacks import mavframe
from attacks.base import InjectorStage
from attacks.spec import AttackSpec
from bridge.dialect import core as mavlink
from bridge.framing import IFLAG_SIGNED, pack_header, with_crc
from bridge.signing import ScenarioTimestamp

DEFAULT_PER_TICK = 500
_HEARTBEAT = mavlink.MAVLink_heartbeat_message
_HB_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_HB_EXTRA = int(_HEARTBEAT.crc_extra)
_HB_PAYLOAD = struct.Struct("<IBBBBB").pack(
    0, mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, mavlink.MAV_STATE_ACTIVE, 3
).rstrip(b"\0")


def identity(index: int) -> tuple[int, int, int]:
    """``(sysid, compid, link_id)`` of the flood's frame ``index``."""
    return 1 + index % 255, 2 + (index // 255) % 254, (index // 64770) % 256


class FloodStage(InjectorStage):
    kind = "flood"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        per_tick = spec.params.get("per_tick")
        self.per_tick = DEFAULT_PER_TICK if per_tick is None else int(per_tick)
        if self.per_tick < 1:
            raise ConfigError(f"attack 'flood': key 'per_tick' must be >= 1, got {per_tick}")
        self.period_ns = max(1, round(1e9 / float(self.rate_hz)))
        self._index = 0
        self._next_ns = self._start_ns

    def forge(self, index: int, t_ns: int) -> bytes:
        """The flood's frame ``index`` (a HEARTBEAT of a new identity)."""
        sysid, compid, link = identity(index)
        signed = self.key is not None
        body = pack_header(len(_HB_PAYLOAD), IFLAG_SIGNED if signed else 0, index & 0xFF,
                           sysid, compid, _HB_ID) + _HB_PAYLOAD
        frame = with_crc(body, _HB_EXTRA)
        if self.key is None:
            return frame
        # a new stream each frame: any timestamp inside the receivers' window is fresh
        return mavframe.sign(frame, mavframe.SigningKey(self.key.key, link),
                             self.signing_timestamp(t_ns))

    def signing_timestamp(self, t_ns: int) -> int:
        """MAVLink signing time (10 µs units since 2015) of scenario time ``t_ns``."""
        return ScenarioTimestamp()(t_ns)

    def inject(self, t_ns: int) -> list[bytes]:
        out = [self.forge(self._index + i, t_ns) for i in range(self.per_tick)]
        self._index += self.per_tick
        return out
