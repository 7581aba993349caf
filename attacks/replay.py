"""``replay``: frames recorded earlier are sent in place of fresh ones.

Two modes:

* loop (default): the target's LOCAL_POSITION_NED frames of the last
  ``record_s`` seconds before ``start_s`` are recorded; inside the window
  every fresh LOCAL_POSITION_NED frame of the target is replaced by the next
  recorded one (cycling). The recording is frozen at ``start_s``.
* lag (``replay_lag_s``): every fresh frame is replaced by the one the target
  sent ``replay_lag_s`` earlier (the newest recorded at or before then).

The replacement keeps the fresh frame's header (seq, sysid, compid) and
rewrites ``time_boot_ms`` to the fresh frame's (the current tick), so a naive
receiver takes it for a new state. Signing: a keyed attacker re-signs with
the fresh frame's timestamp (accepted); a keyless one leaves the recorded
frame's old signature block (stale timestamp, and it no longer matches: a
signing receiver rejects it). Other message types pass untouched. When
nothing was recorded the fresh frames pass (counted as ``seen`` only).
"""

from __future__ import annotations

from collections import deque
from typing import Any

from attacks import mavframe
from attacks.base import AttackStage
from attacks.spec import AttackSpec
from bridge.signing import signature_block

MAX_RECORDED = 100_000


class ReplayStage(AttackStage):
    kind = "replay"

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        lag = spec.params.get("replay_lag_s")
        self.lag_ns: int | None = None if lag is None else round(float(lag) * 1e9)
        record = spec.params.get("record_s")
        self.record_ns = 0 if record is None else round(float(record) * 1e9)
        self._recorded: deque[tuple[int, list[float], bytes]] = deque(maxlen=MAX_RECORDED)
        self._next = 0

    @property
    def recorded(self) -> int:
        """Frames in the recording."""
        return len(self._recorded)

    def observe(self, frame: bytes, t_ns: int, on: bool) -> None:
        if self.lag_ns is None:
            if on or t_ns >= self._start_ns or t_ns < self._start_ns - self.record_ns:
                return
        if not self.is_target(frame):
            return
        fields = mavframe.lpn_fields(frame)
        if fields is not None:
            self._recorded.append((t_ns, fields, signature_block(frame)))

    def _pick(self, t_ns: int) -> tuple[list[float], bytes] | None:
        rec = self._recorded
        if self.lag_ns is None:
            if not rec:
                return None
            entry = rec[self._next % len(rec)]
            self._next += 1
            return entry[1], entry[2]
        horizon = t_ns - self.lag_ns
        while len(rec) > 1 and rec[1][0] <= horizon:
            rec.popleft()
        if not rec or rec[0][0] > horizon:
            return None
        return rec[0][1], rec[0][2]

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        fresh = mavframe.lpn_fields(frame)
        if fresh is None:
            return [frame]
        picked = self._pick(t_ns)
        if picked is None:
            return [frame]
        old_fields, old_signature = picked
        fields = list(old_fields)
        fields[0] = fresh[0]
        self.counters["altered"] += 1
        return [mavframe.replace_lpn(frame, fields, key=self.key,
                                     old_signature=old_signature or None)]
