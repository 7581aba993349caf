"""Records exchanged between the math core, the runtime and the capture (docs/design.md).

All frozen dataclasses; ticks are integer control ticks (``t_s = tick / rate_hz``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Outcome(enum.StrEnum):
    """The threshold-logic outcome of one agent's monitor for one tick (paper §III.B.1).

    The entries of the dialect's ``MAVGUARD_OUTCOME`` enum, by name (``bridge.codec`` maps
    each to its wire value; ``tests/test_bridge_codec.py`` keeps the two equal). A
    :class:`enum.StrEnum`: a member is the word itself (``Outcome.NONE == "none"``, in JSON
    and in text), compared and hashed as a ``str``.
    """

    WARMING = "warming"
    """The monitor is warming up (after start, a graph change or a filter restart): no
    decision."""
    NONE = "none"
    """Every residual below its threshold."""
    ISOLATED = "isolated"
    """Exactly one suspect (the candidate) below its threshold, every other above."""
    OUTSIDE = "outside"
    """Every residual above its threshold: the anomaly is outside the neighbourhood or at
    the observer itself."""
    AMBIGUOUS = "ambiguous"
    """Any other pattern."""


DECISION_CLASSES = ("node", "comm")
ALARM_KINDS = (Outcome.OUTSIDE, Outcome.AMBIGUOUS)


@dataclass(frozen=True)
class Residual:
    """Test statistic of the UIO decoupled from ``suspect`` and its threshold (NaN: not tested)."""

    suspect: int
    statistic: float
    threshold: float


@dataclass(frozen=True)
class Report:
    """What an agent puts on the wire each tick about its own previous-tick monitor.

    ``outcome`` is the raw threshold-logic outcome, ``candidate`` the raw isolation suspect
    or 0 (with ``OUTSIDE``: the agent a neighbour of the sender first isolated, if any).

    A disturbance flag instead of a verdict, at most one of: ``held_source``, the sender
    controlled on held data (its own dynamics left the model); ``relay_of``, the source of
    such a flag the sender relays (0: none). A flag restarts the filters that see it, so a
    flagged report's verdict is ``WARMING`` with candidate 0. (On the wire,
    ``MAVGUARD_MONITOR`` has no field for a flag: ``bridge.codec`` sends ``held_source`` as
    ``ISOLATED`` naming the sender and ``relay_of`` as ``AMBIGUOUS`` naming the source, and
    reads them back.)
    """

    sender: int
    tick: int
    outcome: Outcome
    candidate: int
    ready: bool = False
    residuals: tuple[Residual, ...] = ()
    held_source: bool = False
    relay_of: int = 0


@dataclass(frozen=True)
class Decision:
    """An isolation: ``observer`` names ``suspect``; ``cls`` in ``{"node", "comm"}``."""

    observer: int
    suspect: int
    tick: int
    cls: str


@dataclass(frozen=True)
class Alarm:
    """A detection without an isolated suspect; ``kind`` one of :data:`ALARM_KINDS`."""

    observer: int
    tick: int
    kind: Outcome


@dataclass(frozen=True)
class Accusation:
    accuser: int
    suspect: int
    tick: int


@dataclass(frozen=True)
class GraphChange:
    """``removed_node`` left the graph from ``tick`` on; ``edges`` is the graph after it."""

    tick: int
    removed_node: int
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class RemovalRefused:
    """A quorum was reached for ``node`` but removing it would disconnect the graph."""

    tick: int
    node: int
    reason: str


@dataclass(frozen=True)
class SupervisorOutput:
    """Result of one :meth:`agents.supervisor.Supervisor.step`.

    ``outcome`` is the effective outcome of the tick (after the suspect-consistency rule,
    before persistence); ``candidate`` the raw isolation suspect or 0; ``report`` what
    goes on the wire next tick; ``decision`` / ``alarm`` are set on the first tick of an
    episode that passed the persistence rule; ``accusation`` once per confirmed suspect.
    """

    tick: int
    ready: bool
    residuals: tuple[Residual, ...]
    outcome: Outcome
    candidate: int
    report: Report
    decision: Decision | None = None
    alarm: Alarm | None = None
    accusation: Accusation | None = None
    graph_change: GraphChange | None = None
    removal_refused: RemovalRefused | None = None


_new = object.__new__
_set = object.__setattr__


def new_residual(suspect: int, statistic: float, threshold: float) -> Residual:
    """``Residual(suspect, statistic, threshold)`` without the frozen dataclass's per-field
    ``object.__setattr__`` calls: the same object (equal, same repr), for per-tick hot
    paths. ``tests/test_agents_fastpath.py`` keeps the field lists equal."""
    o = _new(Residual)
    _set(o, "__dict__", {"suspect": suspect, "statistic": statistic, "threshold": threshold})
    return o


def new_report(sender: int, tick: int, outcome: Outcome, candidate: int, ready: bool,
               residuals: tuple[Residual, ...], held_source: bool = False,
               relay_of: int = 0) -> Report:
    """``Report(...)`` built like :func:`new_residual` (no validation: the caller's
    fields come from a checked source)."""
    o = _new(Report)
    _set(o, "__dict__", {"sender": sender, "tick": tick, "outcome": outcome,
                         "candidate": candidate, "ready": ready, "residuals": residuals,
                         "held_source": held_source, "relay_of": relay_of})
    return o
