"""Anomaly onsets (agents.onset): a relay saw the anomaly before the observer, a culprit did not."""

from __future__ import annotations

from agents.onset import Onset, OnsetTracker


def test_period_survives_flicker_and_ends_after_quiet_ticks() -> None:
    onset = Onset(quiet_ticks=3)
    for tick, outcome in enumerate(["none", "isolated", "none", "none", "outside"]):
        onset.update(tick, outcome)
    assert onset.start == 1  # two "none" ticks did not end the period
    for tick in (5, 6, 7):
        onset.update(tick, "none")
    assert onset.start is None  # three quiet ticks after the last anomaly (tick 4)
    onset.update(8, "ambiguous")
    assert onset.start == 8


def test_warming_is_quiet() -> None:
    onset = Onset(quiet_ticks=2)
    onset.update(0, "warming")
    assert onset.start is None


def test_relay_is_a_neighbour_that_saw_it_first() -> None:
    tracker = OnsetTracker(rate_hz=50)
    # node attack on a at tick 10: a's neighbour k isolates a at 11, observer i (two hops
    # from a) sees k move at 12; k's report of tick 11 reaches i at tick 12.
    tracker.observe_report(3, 10, "none")
    tracker.observe_report(3, 11, "isolated", candidate=2)
    tracker.observe_own(11, "none")
    tracker.observe_own(12, "isolated")
    assert tracker.relays(3)


def test_culprit_seen_at_the_same_tick_or_later_is_not_a_relay() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_own(11, "isolated")  # node attack: both see it at 11
    assert not tracker.relays(2)  # no report of the onset yet
    tracker.observe_report(2, 11, "outside")
    assert not tracker.relays(2)
    tracker.observe_report(2, 12, "outside")
    assert not tracker.relays(2)
    later = OnsetTracker(rate_hz=50)  # comm attack: the culprit sees its neighbours react later
    later.observe_own(10, "isolated")
    later.observe_report(2, 11, "outside")
    assert not later.relays(2)


def test_repeated_or_older_reports_are_ignored_and_reset_forgets() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(4, 20, "isolated", candidate=5)
    tracker.observe_report(4, 19, "outside")  # older: ignored
    tracker.observe_own(21, "isolated")
    assert tracker.reported[4].start == 20 and tracker.relays(4)
    tracker.reset()
    assert not tracker.relays(4) and tracker.own.start is None


def test_compromised_receiver_that_names_nobody_is_not_a_relay() -> None:
    """node attack via the inbound stream: k sees its altered inputs first (all residuals
    above: "outside"), its neighbours see k move a tick later; k must stay isolable."""
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(2, 10, "outside")
    tracker.observe_own(11, "isolated")
    tracker.observe_report(2, 11, "outside")
    assert not tracker.relays(2)


def test_held_data_flag_is_not_naming_another() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(2, 10, "warming", flag=True)  # "I controlled on held data"
    tracker.observe_own(11, "isolated")
    assert not tracker.relays(2)


def _hops(n: int) -> dict[tuple[int, int], int]:
    """Hop counts on n/circulant:1,2 (nodes 1..n)."""
    from agents.graph import circulant

    graph = circulant(n, (1, 2))
    out: dict[tuple[int, int], int] = {}
    for src in graph.nodes:
        dist, frontier = {src: 0}, [src]
        while frontier:
            frontier = [v for u in frontier for v in graph.neighbours(u)
                        if v not in dist and not dist.update({v: dist[u] + 1})]
        out.update({(src, dst): d for dst, d in dist.items()})
    return out


def test_namings_from_two_sides_pinpoint_a_second_source() -> None:
    # 8/circulant:1,2, noise on UAV-2 and node attack on UAV-6 from the same tick: at
    # UAV-5 (neighbours 3, 4, 6, 7) UAV-3, two hops from 6, detected on the same tick and
    # first named 2 (rules 4 and 5 refuse 6), UAV-7 first named 6 as UAV-5 does. Only 6
    # has 6 on a shortest path from both 5 and 7 to it: the anomaly starts at 6.
    hops = _hops(8)
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_own(151, "isolated", 6)
    tracker.observe_report(3, 151, "isolated", candidate=2)
    tracker.observe_report(4, 151, "outside")
    assert tracker.detected_before_me((3,)) and tracker.named_away_from(6, hops)
    assert not tracker.pinpointed(6, 5, hops)  # 5's naming alone: a source at 8 fits
    tracker.observe_report(7, 151, "isolated", candidate=6)
    assert tracker.pinpointed(6, 5, hops)
    tracker.observe_report(7, 152, "isolated", candidate=6)
    assert tracker.pinpointed(6, 5, hops)


def test_a_relay_named_from_one_side_is_not_pinpointed() -> None:
    # one source, UAV-8 of 8/circulant:1,2, relay UAV-6: its neighbours 4 and 5 farther
    # from 8 may both name it first (8 is beyond 6 from both), so nothing is pinpointed;
    # a first naming of another agent does not count, nor does the suspect's own report
    hops = _hops(8)
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_own(60, "isolated", 6)
    tracker.observe_report(4, 60, "isolated", candidate=6)
    tracker.observe_report(3, 60, "isolated", candidate=2)
    assert not tracker.pinpointed(6, 5, hops)
    alone = OnsetTracker(rate_hz=50)
    alone.observe_own(60, "isolated", 6)
    alone.observe_report(6, 60, "isolated", candidate=8)
    alone.observe_report(7, 60, "isolated", candidate=8)  # first named another agent
    alone.observe_report(7, 61, "isolated", candidate=6)
    assert not alone.pinpointed(6, 5, hops)
    late = OnsetTracker(rate_hz=50)  # the observer itself first named another agent
    late.observe_own(60, "isolated", 4)
    late.observe_own(61, "isolated", 6)
    late.observe_report(7, 60, "isolated", candidate=6)
    assert not late.pinpointed(6, 5, hops)
