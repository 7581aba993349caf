"""The stage chain between an agent and the mesh (attack modules plug in here).

A :class:`Stage` is a pure transform of one direction of an agent's frame
stream: ``process(frame, t_ns)`` returns the frames to pass on in place of
``frame`` (none to drop it, several to inject), ``poll(t_ns)`` releases frames
the stage holds back (delays) or makes up (spoofs) when time advances, and
``drain_events()`` returns attack-truth announcements (dicts for the
``/attack/truth`` channel) since the last call. Stages never read a clock.

:class:`Chain` runs stages in order; frames a stage releases in ``poll`` go
through the stages after it. A chain is itself a stage.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Stage(Protocol):
    """One transform on a frame stream (see the module docstring)."""

    name: str

    def process(self, frame: bytes, t_ns: int) -> list[bytes]: ...

    def poll(self, t_ns: int) -> list[bytes]: ...

    def drain_events(self) -> list[dict[str, Any]]: ...


class Chain:
    """Stages applied in order; an empty chain passes every frame unchanged."""

    name = "chain"

    def __init__(self, stages: Sequence[Stage] = ()) -> None:
        self.stages: tuple[Stage, ...] = tuple(stages)

    def __len__(self) -> int:
        return len(self.stages)

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        """Frames that leave the chain for ``frame`` entering it at ``t_ns``."""
        frames = [frame]
        for stage in self.stages:
            if not frames:
                break
            if len(frames) == 1:
                frames = stage.process(frames[0], t_ns)
            else:
                frames = [out for f in frames for out in stage.process(f, t_ns)]
        return frames

    def poll(self, t_ns: int) -> list[bytes]:
        """Frames released by the stages at ``t_ns``, each passed through the later stages."""
        carried: list[bytes] = []
        for stage in self.stages:
            released = [out for f in carried for out in stage.process(f, t_ns)]
            released += stage.poll(t_ns)
            carried = released
        return carried

    def drain_events(self) -> list[dict[str, Any]]:
        """Events of all stages, in stage order."""
        return [event for stage in self.stages for event in stage.drain_events()]


class FunctionStage:
    """A stateless stage from a function ``(frame, t_ns) -> frames`` (tests, simple taps)."""

    def __init__(self, name: str, fn: Callable[[bytes, int], list[bytes]]) -> None:
        self.name = name
        self._fn = fn

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        return self._fn(frame, t_ns)

    def poll(self, t_ns: int) -> list[bytes]:
        return []

    def drain_events(self) -> list[dict[str, Any]]:
        return []
