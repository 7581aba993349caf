"""``spoof``: a third party on the mesh forges the target's LOCAL_POSITION_NED.

The stage sees the stream (every frame passes through untouched) and learns
the target's last broadcast state. Inside the window, :meth:`poll` injects
one forged frame per control period (``rate_hz``, default the swarm's) under
the target's sysid/compid, with its own sequence numbers:
position = target's last seen position + ``magnitude`` m on ``axis``,
velocity = last seen, ``time_boot_ms`` = the current scenario time.

Signing:

* keyed: the spoofer signs with the key on its own link id (the swarm's
  link id + 1) and its own monotonic timestamps (starting just above the
  target's newest); a signing receiver accepts the frames.
* keyless: frames go unsigned (a signing receiver drops them as unsigned);
  with ``poison_timestamp = true`` they claim a signature with the
  far-future timestamp 2^48-1 and a garbage signature. A receiver that
  stores the timestamp before verifying (pymavlink) then rejects the genuine
  sender; a correct one rejects only the forgeries.
"""

from __future__ import annotations

import random
from typing import Any

from agents.errors import ConfigError
from attacks import mavframe
from attacks.base import InjectorStage
from attacks.spec import AttackSpec
from bridge.framing import compid_v1v2, sysid_v1v2
from bridge.signing import MAX_TIMESTAMP, signature_trailer, signing_timestamp


class SpoofStage(InjectorStage):
    kind = "spoof"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        if spec.target is None:
            raise ConfigError("attack 'spoof': key 'target' is required (whose sysid to forge)")
        rate = spec.params.get("rate_hz") or self.rate_hz
        self.period_ns = max(1, round(1e9 / float(rate)))
        self.poison = bool(spec.params.get("poison_timestamp", False))
        self.axis_indices = tuple(mavframe.FIELD_INDEX[a] for a in spec.axis_fields)
        if self.key is not None:
            self.key = mavframe.SigningKey(self.key.key, (self.key.link_id + 1) & 0xFF)
        self._rng = random.Random(self.seed)
        self._last: list[float] | None = None
        self._compid = 1
        self._genuine_ts = 0
        self._own_ts = 0
        self._seq = 0
        self._next_ns = self._start_ns

    def observe(self, frame: bytes, t_ns: int, on: bool) -> None:
        if sysid_v1v2(frame) != self.spec.target:
            return
        fields = mavframe.lpn_fields(frame)
        if fields is None:
            return
        self._last = fields
        self._compid = compid_v1v2(frame)
        ts = signing_timestamp(frame)
        if ts is not None and ts > self._genuine_ts:
            self._genuine_ts = ts

    def forge(self, t_ns: int) -> bytes | None:
        """One forged frame for ``t_ns`` (None before the target was ever seen)."""
        if self._last is None:
            return None
        fields = list(self._last)
        fields[0] = round(t_ns / 1e6)
        for index in self.axis_indices:
            fields[index] += self.spec.magnitude
        signed = self.key is not None or self.poison
        header = mavframe.build_header(seq=self._seq, sysid=self.spec.target or 0,
                                       compid=self._compid, signed=signed)
        self._seq = (self._seq + 1) & 0xFF
        body = mavframe.encode_lpn(header, fields, signed=signed)
        if self.key is not None:
            self._own_ts = max(self._own_ts + 1, self._genuine_ts + 1)
            return mavframe.sign(body, self.key, self._own_ts)
        if self.poison:
            garbage = bytes(self._rng.getrandbits(8) for _ in range(6))
            link = self.signing.link_id if self.signing else 0
            return body + signature_trailer(link, MAX_TIMESTAMP, garbage)
        return body

    def inject(self, t_ns: int) -> list[bytes]:
        frame = self.forge(t_ns)
        return [] if frame is None else [frame]
