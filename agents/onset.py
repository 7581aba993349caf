"""Anomaly onsets: who saw the anomaly first, and whom they named first.

An effect travels one hop per tick and is attenuated by the control gain at every
hop: a disturbance at node a reaches a's own measurements and its neighbours' at
the same tick (node attack) or one tick apart (communication attack, compromised
receiver), an agent two hops away later and much weaker; and it enters every
neighbourhood first through the neighbour closest to a. The observer's rules
(docs/detection.md, "Suspect-consistency rules"), each a reason why its neighbour k
cannot be the attacked node:

* :meth:`OnsetTracker.relays` -- k saw its anomaly before the observer did and had
  named another agent before the observer saw anything;
* :meth:`OnsetTracker.detected_before_me` -- another neighbour of the observer, two
  hops from k, detected it no later than the observer, adjacent to k, did;
* :meth:`OnsetTracker.named_away_from` -- a neighbour first named an agent that is
  not on a shortest path towards k;
* :meth:`OnsetTracker.named_by_neighbours` (used by k itself for its report) -- one
  of k's own neighbours first named another agent, so k's report names that agent.

The second and third rule assume a single source: a neighbour's onset seen first
elsewhere shows a source other than k. :meth:`OnsetTracker.pinpointed` says when the
namings of k themselves admit no source but k; then that onset shows a second source and
the two rules do not refuse the isolation.

An agent's *anomaly period* starts at the first tick whose outcome is not
``"none"`` (``"warming"`` does not count) and ends once its outcomes have been
``"none"`` for ``quiet_ticks`` consecutive ticks, so a residual that flickers
below its threshold for a few ticks does not reset the onset. Ticks are the
agents' common tick numbers (a report carries the tick it describes).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from agents.events import Outcome

ANOMALY_MEMORY_S = 1.0
"""How long an anomaly period outlives its last non-"none" outcome (seconds)."""

WARMING, ISOLATED = Outcome.WARMING, Outcome.ISOLATED
_QUIET = (Outcome.NONE, WARMING)


@dataclass
class Onset:
    """Onset bookkeeping of one agent's outcome sequence."""

    quiet_ticks: int
    start: int | None = None
    """First tick of the current anomaly period, None when there is none."""
    last_anomaly: int | None = None
    named: int | None = None
    """First tick of the period at which the agent isolated another agent."""
    first_named: int = 0
    """The agent it isolated at ``named`` (0: none yet)."""
    detected: int | None = None
    """First tick of the period at which the agent's own residuals showed the anomaly (a
    disturbance flag, i.e. held data, is not a detection)."""
    fresh: bool = False
    """No tested outcome since the agent's monitor (re)started (``"warming"`` last, or set
    by the owner when the monitor starts): a period that starts now is :attr:`censored`."""
    censored: bool = False
    """The period started on the agent's first tested tick: the anomaly may have been there
    before (an attack active before the monitors were ready, or across a graph change), so
    its start says nothing about the order in which agents saw it."""

    def update(
        self,
        tick: int,
        outcome: Outcome,
        names_other: bool = False,
        candidate: int = 0,
    ) -> None:
        """Feed the outcome of ``tick`` (ticks must not go backwards); ``names_other``: the
        outcome isolates ``candidate``, an agent other than the one that reports it."""
        if outcome in _QUIET:
            self.quiet(tick, outcome == WARMING)
            return
        self.disturbed(tick)
        if names_other and self.named is None:
            self.named = tick
            self.first_named = candidate
        if self.detected is None:
            self.detected = tick

    def disturbed(self, tick: int) -> None:
        """An anomaly at ``tick`` that is not a detection: a disturbance flag (held data,
        :class:`agents.events.Report`), which names nobody."""
        if self.start is None:
            self.start = tick
            self.censored = self.fresh
        self.fresh = False
        self.last_anomaly = tick

    def quiet(self, tick: int, warming: bool = False) -> None:
        """A quiet outcome (``"none"``, or ``"warming"`` with ``warming``) at ``tick``: the
        period ends once it has been quiet for ``quiet_ticks``."""
        self.fresh = warming
        if self.last_anomaly is not None and tick - self.last_anomaly >= self.quiet_ticks:
            self.start = self.last_anomaly = self.named = self.detected = None
            self.first_named = 0
            self.censored = False


@dataclass
class OnsetTracker:
    """The observer's own onset and those its neighbours report."""

    rate_hz: float
    since: int = -(10**9)
    """First tick this tracker describes (the tick of the graph change its bank models): a
    report of an earlier tick describes an anomaly of the graph before the change, which
    the change ended (the new bank models the data from then on), and is ignored."""
    own: Onset = field(init=False)
    reported: dict[int, Onset] = field(init=False, default_factory=dict)
    _last_tick: dict[int, int] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self._quiet = max(1, round(ANOMALY_MEMORY_S * self.rate_hz))
        self.own = Onset(self._quiet)

    @property
    def quiet_ticks(self) -> int:
        return self._quiet

    def observe_own(self, tick: int, outcome: Outcome, candidate: int = 0) -> None:
        """The observer's raw outcome of ``tick`` (before any rule changed it) and, with
        ``"isolated"``, the agent it isolates."""
        self.own.update(tick, outcome, outcome == ISOLATED and candidate != 0, candidate)

    def observe_report(
        self, sender: int, tick: int, outcome: Outcome, candidate: int = 0, flag: bool = False
    ) -> None:
        """A neighbour's report of its tick ``tick`` (``flag``: a disturbance flag instead of
        a verdict); a repeated or older report, or one of a tick before :attr:`since`, is
        ignored."""
        last = self._last_tick
        if tick <= last.get(sender, -1) or tick < self.since:
            return
        last[sender] = tick
        onset = self.reported.get(sender)
        if onset is None:
            onset = self.reported[sender] = Onset(self._quiet)
        if flag:
            onset.disturbed(tick)
            return
        if outcome in _QUIET:  # the common case
            onset.quiet(tick, outcome == WARMING)
            return
        onset.update(tick, outcome, outcome == ISOLATED and candidate not in (0, sender),
                     candidate)

    def relays(self, suspect: int) -> bool:
        """True when ``suspect`` saw its current anomaly strictly before the observer did and,
        before the observer saw anything, isolated another agent: it relays an effect whose
        source it pointed at. (A compromised receiver also sees its altered inputs before its
        neighbours see it move, but its residuals are all above threshold: it names nobody.)"""
        theirs = self.reported.get(suspect)
        own = self.own.start
        if theirs is None or theirs.start is None or own is None or self.own.censored:
            return False  # censored: the observer's own start is not known
        return theirs.start < own and theirs.named is not None and theirs.named < own

    def detected_before_me(self, others: Iterable[int]) -> bool:
        """True when one of ``others`` (neighbours of the observer two hops from the suspect)
        detected its current anomaly strictly before the observer did.

        If the suspect k were the attacked node, the observer, adjacent to k, would see k's
        own data deviate directly (node attack: k's state; communication attack: k's
        broadcast), while an agent two hops from k sees only the reactions of k's
        neighbours: one tick later (an effect travels one hop per tick) and attenuated by
        the control gain. So such an agent cannot detect the anomaly first, and if it did,
        the anomaly reaches the observer from elsewhere and k only relays it."""
        own = self.own.detected
        if own is None or self.own.censored:
            return False  # censored: the observer's own onset is not known
        for j in others:
            theirs = self.reported.get(j)
            if theirs is not None and theirs.detected is not None and theirs.detected <= own:
                return True
        return False

    def named_away_from(self, suspect: int, distance: Mapping[tuple[int, int], int]) -> bool:
        """True when a neighbour j of the observer (not ``suspect``) first isolated, in its
        current anomaly period, an agent c that is not on a shortest path from j to the
        suspect (``distance[(c, suspect)] >= distance[(j, suspect)]``, hop counts).

        If the suspect k were the attacked node, the anomaly would enter j's neighbourhood
        first through a neighbour of j closer to k (an effect travels one hop per tick, and
        is attenuated at every hop), so the first agent j isolates is k itself (j adjacent
        to k) or a neighbour of j one hop closer to k."""
        for j, theirs in self.reported.items():
            c = theirs.first_named
            if j == suspect or c == 0:
                continue
            dj = distance.get((j, suspect))
            dc = distance.get((c, suspect))
            if dj is not None and dc is not None and dc >= dj:
                return True
        return False

    def pinpointed(self, suspect: int, me: int,
                   distance: Mapping[tuple[int, int], int]) -> bool:
        """True when the observer ``me`` and at least one of its neighbours first isolated
        ``suspect`` in their current anomaly periods and these namers have no common source
        of anomaly but ``suspect``: no node s other than ``suspect`` is farther from every
        namer than ``suspect`` is (``distance[(j, s)] > distance[(suspect, s)]``, hop
        counts).

        The first agent an agent isolates is the neighbour through which the anomaly
        entered its neighbourhood first: the source, or one hop closer to it (the premise
        of :meth:`named_away_from`), so the source is ``suspect`` or lies beyond it from
        every namer. With a single source s other than ``suspect`` (an honest relay), s is
        such a node, and this is False. When it is True the namings show an anomaly that
        starts at ``suspect``, and an onset seen first elsewhere (:meth:`detected_before_me`,
        :meth:`named_away_from`) shows a second source, not a relay."""
        if self.own.first_named != suspect:
            return False
        namers = [j for j, theirs in self.reported.items()
                  if j != suspect and theirs.first_named == suspect]
        if not namers:
            return False
        namers.append(me)
        for (a, s), dk in distance.items():
            if a != suspect or s == suspect:
                continue
            if all(distance.get((j, s), -1) > dk for j in namers):
                return False  # s, beyond suspect from every namer, could be the source
        return True

    def named_by_neighbours(self, me: int) -> int:
        """The agent a neighbour of ``me`` first isolated in its current anomaly period, if
        that is not ``me`` (the earliest such naming, then the lowest neighbour id); 0 if
        none. If ``me`` were the attacked node, every neighbour would first isolate ``me``
        (the anomaly enters its neighbourhood through ``me``), so a neighbour that first
        named another agent shows that ``me`` only relays the anomaly."""
        best: tuple[int, int, int] | None = None
        for j, theirs in self.reported.items():
            c = theirs.first_named
            if c in (0, j, me) or theirs.named is None:
                continue
            key = (theirs.named, j, c)
            if best is None or key < best:
                best = key
        return 0 if best is None else best[2]

    def reset(self) -> None:
        """Forget everything (a graph change: banks are redesigned and warm up again)."""
        self.own = Onset(self._quiet)
        self.reported.clear()
        self._last_tick.clear()
