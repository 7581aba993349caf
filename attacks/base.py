"""The attack stage base classes: :class:`AttackStage`, :class:`FieldAttack` and
:class:`InjectorStage`.

The kinds (``attacks/bias.py`` ...) subclass them; :mod:`attacks.registry` lists the
kinds and builds a stage for a spec (:func:`attacks.registry.build_stage`).

Every attack is a pure stage of the bridge chain (``bridge.stages.Stage``):
``process(frame, t_ns) -> frames``, ``poll(t_ns) -> frames`` and
``drain_events() -> list[dict]``. Time comes in as integer scenario
nanoseconds; a stage reads no clock and opens no socket. The schedule is
``[spec.start_s, spec.stop_s)``, and inside it the ``on_s`` phases of an
intermittent attack (``on_s`` / ``off_s``); outside it (and for other senders
than the target) frames pass untouched, byte for byte. An intermittent attack
emits an "on" and an "off" event at every phase edge.

Attack-truth events (drained by the runtime onto ``/attack/truth``)::

    {"event": "on" | "off", "t_ns": int, "t_s": float, "kind": str,
     "target": int | None, "stage": str, "params": {...AttackSpec.as_dict()},
     "counters": {...}}            # counters only on "off"
"""

from __future__ import annotations

from typing import Any, ClassVar

from agents.config import SigningConfig
from attacks import mavframe
from attacks.spec import AttackSpec, schedule_active, schedule_next_change
from bridge.framing import frame_length, split_frames, sysid_v1v2


class AttackStage:
    """Base of the frame attacks: schedule, target filter, truth events, counters.

    Subclasses implement :meth:`attack` (a target frame inside the window)
    and may override :meth:`observe` (every frame, to record or learn) and
    :meth:`emit` (frames to inject at ``t_ns``).

    Parameters
    ----------
    spec : AttackSpec
        The validated attack.
    signing : SigningConfig or None
        The swarm's signing settings; a ``keyed`` attacker uses its key.
    rate_hz : float
        Control (broadcast) rate of the swarm.
    seed : int
        Seed of the stage's random generator when the spec names none.
    """

    kind: ClassVar[str] = ""

    def __init__(self, spec: AttackSpec, *, signing: SigningConfig | None = None,
                 rate_hz: float = 50.0, seed: int = 0) -> None:
        self.spec = spec
        self.rate_hz = float(rate_hz)
        spec_seed = spec.params.get("seed")
        self.seed = int(seed if spec_seed is None else spec_seed)
        self.key: mavframe.SigningKey | None = None
        if spec.keyed and signing is not None and signing.enabled and signing.key:
            self.key = mavframe.SigningKey(signing.key, signing.link_id)
        self.signing = signing
        target = "any" if spec.target is None else str(spec.target)
        self.name = f"{spec.kind}@{target}"
        self.counters: dict[str, int] = {"seen": 0, "targeted": 0, "altered": 0,
                                         "dropped": 0, "delayed": 0, "injected": 0}
        self._on = False
        self._start_ns = spec.start_ns
        self._stop_ns = spec.stop_ns
        self._cycle = spec.cycle_ns
        self._events: list[dict[str, Any]] = []
        self._params = spec.as_dict()

    # --- schedule and events -------------------------------------------------

    def _update(self, t_ns: int) -> bool:
        on = schedule_active(t_ns, self._start_ns, self._stop_ns, self._cycle)
        if on != self._on:
            self._on = on
            event: dict[str, Any] = {
                "event": "on" if on else "off", "t_ns": int(t_ns), "t_s": t_ns / 1e9,
                "kind": self.spec.kind, "target": self.spec.target, "stage": self.name,
                "params": dict(self._params),
            }
            if not on:
                event["counters"] = dict(self.counters)
            self._events.append(event)
        return on

    @property
    def active(self) -> bool:
        """Whether the last call saw the window open."""
        return self._on

    def drain_events(self) -> list[dict[str, Any]]:
        """Attack-truth events since the last call (on/off with parameters)."""
        out, self._events = self._events, []
        return out

    # --- the stage protocol --------------------------------------------------

    def is_target(self, frame: bytes) -> bool:
        """Frames whose sender (sysid) is the target; any frame when target is None."""
        sender = sysid_v1v2(frame)
        return sender >= 0 and (self.spec.target is None or sender == self.spec.target)

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        """Frames to forward in place of ``frame`` (which may hold several MAVLink frames)."""
        on = self._update(t_ns)
        if frame_length(frame) == len(frame):
            return self._one(frame, t_ns, on)
        out: list[bytes] = []
        for part in split_frames(frame, v1=True):
            out.extend(self._one(part, t_ns, on))
        return out

    def _one(self, frame: bytes, t_ns: int, on: bool) -> list[bytes]:
        self.counters["seen"] += 1
        self.observe(frame, t_ns, on)
        if not on or not self.is_target(frame):
            return [frame]
        self.counters["targeted"] += 1
        return self.attack(frame, t_ns)

    def next_deadline_ns(self, t_ns: int) -> int | None:
        """Next time after ``t_ns`` at which :meth:`poll` has work (schedule edges at least)."""
        return schedule_next_change(t_ns, self._start_ns, self._stop_ns, self._cycle)

    def poll(self, t_ns: int) -> list[bytes]:
        """Frames the stage releases or injects by ``t_ns`` (delay, spoof)."""
        on = self._update(t_ns)
        return self.emit(t_ns, on)

    # --- hooks ------------------------------------------------------------------

    def observe(self, frame: bytes, t_ns: int, on: bool) -> None:  # noqa: B027
        """See every frame (before the target filter); default: nothing."""

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        """Transform one target frame inside the window."""
        raise NotImplementedError

    def emit(self, t_ns: int, on: bool) -> list[bytes]:
        """Frames to inject at ``t_ns``; default: none."""
        return []


class FieldAttack(AttackStage):
    """An attack that rewrites LOCAL_POSITION_NED fields of the target's frames.

    Other message types pass untouched. :meth:`alter` gets the decoded
    ``[time_boot_ms, x, y, z, vx, vy, vz]`` and returns the new list.
    """

    def __init__(self, spec: AttackSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self.axis_indices = tuple(mavframe.FIELD_INDEX[a] for a in spec.axis_fields)

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        fields = mavframe.lpn_fields(frame)
        if fields is None:
            return [frame]
        self.counters["altered"] += 1
        return [mavframe.replace_lpn(frame, self.alter(fields, t_ns), key=self.key)]

    def alter(self, fields: list[float], t_ns: int) -> list[float]:
        raise NotImplementedError


class InjectorStage(AttackStage):
    """A stage that injects frames once per ``period_ns`` inside its window (a third party
    on the mesh: ``spoof``, ``flood``); the frames it sees pass through untouched.
    Subclasses set ``period_ns`` and implement :meth:`inject`."""

    period_ns: int = 20_000_000
    _next_ns: int = 0

    def attack(self, frame: bytes, t_ns: int) -> list[bytes]:
        return [frame]

    def inject(self, t_ns: int) -> list[bytes]:
        """The frames injected at ``t_ns`` (one period after the last injection)."""
        raise NotImplementedError

    def next_deadline_ns(self, t_ns: int) -> int | None:
        edge = super().next_deadline_ns(t_ns)
        if not self._on:
            return edge
        return self._next_ns if edge is None else min(self._next_ns, edge)

    def emit(self, t_ns: int, on: bool) -> list[bytes]:
        if not on or t_ns < self._next_ns:
            return []
        self._next_ns += self.period_ns
        if self._next_ns <= t_ns:
            self._next_ns = t_ns + self.period_ns
        out = self.inject(t_ns)
        self.counters["injected"] += len(out)
        return out

