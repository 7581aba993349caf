"""Threshold logic (paper §III.B.1), suspect-consistency rule and persistence (docs/design.md).

Outcomes per observer and tick (SPEC §2):

* every residual below its threshold -> ``"none"``;
* exactly one suspect k below, every other above -> ``"isolated"`` (candidate k);
* every residual above -> ``"outside"`` (attack outside the neighbourhood or at the observer);
* anything else -> ``"ambiguous"``.

Suspect-consistency rule, in its corroboration form (:func:`corroborated`): an isolation
of k is confirmed on a tick only if k's own report (its previous tick) says that k sees
the anomaly itself; otherwise the tick counts as ``"outside"``. Persistence: an outcome
must hold ``persistence_ticks`` consecutive tested ticks before its episode yields one
:class:`Decision` or :class:`Alarm`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agents.events import Alarm, Decision, Outcome, Report

WARMING, NONE, ISOLATED, OUTSIDE, AMBIGUOUS = (
    Outcome.WARMING, Outcome.NONE, Outcome.ISOLATED, Outcome.OUTSIDE, Outcome.AMBIGUOUS
)


def classify(
    suspects: Sequence[int],
    stats: NDArray[np.float64],
    thresholds: NDArray[np.float64],
    warm: NDArray[np.bool_] | None = None,
) -> tuple[Outcome, int] | None:
    """Raw paper logic.

    ``stats`` is NaN for a filter not tested this tick. A statistic above its threshold is
    evidence whatever the filter's age; one below it counts as evidence of decoupling only
    for a ``warm`` filter (one restarted less than a warm-up ago can still ascribe a
    disturbance to its large-prior unmeasured states). Returns ``(outcome, candidate)``, or
    None when the evidence is incomplete (the caller holds its previous outcome).
    """
    # plain Python on the (F,) values: exact comparisons, no numpy call overhead per tick.
    # Per filter: "below" (s < t), evidence only if warm; "above" (s >= t); neither (NaN):
    # not tested. All below -> none; any filter that is no evidence -> None (incomplete:
    # "outside" would need every one above); else by the number of warm filters below.
    st = stats.tolist() if isinstance(stats, np.ndarray) else [float(v) for v in stats]
    th = thresholds.tolist() if isinstance(thresholds, np.ndarray) else list(thresholds)
    wl = None
    if warm is not None:
        wl = warm.tolist() if isinstance(warm, np.ndarray) else list(warm)
        if len(wl) != len(st):
            raise ValueError("warm and stats differ in length")
    all_low = True
    unknown = False
    n_below = 0
    first_below = -1
    for i, (s, t) in enumerate(zip(st, th, strict=True)):
        if s < t:
            if wl is None or wl[i]:
                n_below += 1
                if first_below < 0:
                    first_below = i
            else:
                unknown = True  # a cold filter below: no evidence
        else:
            all_low = False
            if not s >= t:  # NaN: not tested
                unknown = True
    if all_low:
        return (NONE, 0)
    if unknown:
        return None
    if n_below == 0:
        return (OUTSIDE, 0)
    if len(suspects) >= 2 and n_below == 1:
        return (ISOLATED, int(suspects[first_below]))
    return (AMBIGUOUS, 0)


def corroborated(candidate: int, reports: Mapping[int, Report]) -> bool:
    """Corroboration rule (a stricter form of the consistency rule): k's own report of its
    previous tick must say that k's monitor sees the anomaly itself (``outside`` or
    ``ambiguous`` with no candidate). An attacked node always does: its own state (node
    attack) or its neighbours' reactions to its broadcast (communication attack) leave the
    model in every filter it runs, none of which is decoupled from itself. An honest node
    that merely relays an effect from further away reports ``isolated`` (the real culprit),
    ``none`` (the effect is below its thresholds) or a disturbance flag."""
    rep = reports.get(candidate)
    return rep is not None and rep.outcome in _DETECTED and rep.candidate == 0


_DETECTED = (OUTSIDE, AMBIGUOUS)


class Isolator:
    """Persistence and episodes of one observer's outcomes."""

    def __init__(self, observer: int, persistence_ticks: int) -> None:
        self.observer = observer
        self.persistence = max(1, int(persistence_ticks))
        self.reset()

    def reset(self) -> None:
        self.current: tuple[Outcome, int] = (WARMING, 0)
        self.length = 0
        self.start_tick = -1
        self.recorded = False

    def update(
        self, tick: int, outcome: Outcome, candidate: int, cls: str = "node",
        confirmed: bool = True,
    ) -> Decision | Alarm | None:
        """Feed the effective outcome of a tested tick; returns the episode's record once.

        ``confirmed=False`` (an isolation still waiting for corroboration) counts towards the
        persistence of the episode but records nothing yet."""
        key = (outcome, candidate if outcome == ISOLATED else 0)
        if key == self.current:
            self.length += 1
        else:
            self.current, self.length, self.start_tick, self.recorded = key, 1, tick, False
        if self.recorded or self.length < self.persistence or not confirmed:
            return None
        if outcome == ISOLATED:
            self.recorded = True
            return Decision(self.observer, candidate, tick, cls)
        if outcome in _DETECTED:
            self.recorded = True
            return Alarm(self.observer, tick, outcome)
        return None
