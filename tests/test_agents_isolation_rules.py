"""Reproducers of honest agents named in the full battery (docs/detection.md, "Why honest
nodes are named"), fixed by the onset-order rules of agents.onset.OnsetTracker: observer i
does not isolate its neighbour k when another neighbour of i, two hops from k, detected
the anomaly no later than i did (``detected_before_me``), or when a neighbour of i first
isolated an agent that is not on a shortest path towards k (``named_away_from``), or
when k's report names another agent because one of k's own
neighbours first isolated someone else (relay evidence, ``named_by_neighbours``).

Each case is one run of ``tools/battery/full.toml`` or of a validation battery on other
graphs (same scenario and seed, lockstep, in-process, real MAVLink frames over the
memory transport) that named an honest agent before the rules. Without them every case
names the listed honest agent.
"""

from __future__ import annotations

from typing import Any

import pytest

from agents.onset import OnsetTracker

_TEN = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9], [9, 10], [1, 10],
        [1, 6], [3, 8]]
_SEVEN = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [1, 7], [1, 4]]


def _scenario(
    name: str, seed: int, swarm: dict[str, Any], attack: dict[str, Any]
) -> dict[str, Any]:
    return {"name": name, "duration_s": 3.0, "rate_hz": 50, "seed": seed, "clock": "lockstep",
            "swarm": dict(swarm, formation="circle", radius_m=2.0, initial_spread_m=3.0),
            "vehicle": {"process_noise": 0.0, "sensor_noise_m": 0.0},
            "monitor": {"remove": False}, "attack": [dict(attack, start_s=1.0)]}


# case -> (scenario, the (observer, honest suspect) pair named before the rule)
CASES: dict[str, tuple[dict[str, Any], tuple[int, int]]] = {
    # UAV-1 sees the bias on UAV-4 from both sides (via 2 and 6) on its first anomalous
    # tick and reports "outside"; UAV-10, one hop further, isolated UAV-1 although UAV-9
    # (not adjacent to 1) had seen the wave two ticks before UAV-10.
    "relay-outside-first": (
        _scenario("relay-outside-first", 233375, {"agents": 10, "edges": _TEN},
                  {"kind": "bias", "target": 4, "magnitude": 0.1}), (10, 1)),
    # UAV-5 never sees anything (reports "none"); UAV-6, three hops from the attacked
    # UAV-9, dips one statistic below threshold 0.5 s after its neighbours 1 and 7 had
    # seen the wave.
    "quiet-suspect": (
        _scenario("quiet-suspect", 233277, {"agents": 10, "edges": _TEN},
                  {"kind": "node", "via": "emulator", "target": 9, "magnitude": 0.01}),
        (6, 5)),
    # a weak node attack on UAV-1: UAV-4 (a neighbour of 1) names 1 from the tick UAV-5
    # first sees anything, then turns "ambiguous"; UAV-5 isolated UAV-4.
    "relay-named-late": (
        _scenario("relay-named-late", 31680, {"agents": 12, "graph": "circulant:1,3"},
                  {"kind": "node", "via": "emulator", "target": 1, "magnitude": 1e-4}),
        (5, 4)),
    # every neighbour of UAV-8 (all two hops from the attacked UAV-3) reports "outside"
    # a tick before UAV-8; near threshold, UAV-8's filter decoupled from 5 dips below.
    "symmetric-outside": (
        _scenario("symmetric-outside", 241305, {"agents": 12, "graph": "circulant:1,3"},
                  {"kind": "noise", "target": 3, "magnitude": 0.01}), (8, 5)),
    # 7-cycle with the chord 1-4: UAV-4 sees the bias on UAV-2 from both sides (via 1 and
    # 3) and reports "outside"; UAV-5 isolated UAV-4 on the tick UAV-6 (not adjacent to 4)
    # saw the wave through 7 -- too early for an agent two hops from a source 4 (and 6
    # names 7, not 5: the neighbour through which a source 4 would reach it).
    "two-hop-same-tick": (
        _scenario("two-hop-same-tick", 138, {"agents": 7, "edges": _SEVEN},
                  {"kind": "bias", "target": 2, "magnitude": 0.1}), (5, 4)),
    # same graph, node attack on UAV-2: UAV-4 detects at tick 52 ("outside"), UAV-5 at 54,
    # UAV-6 only at 55 (naming 7, not 5). UAV-4's neighbours 1 and 3 had isolated 2, so
    # UAV-4's report names 2 (relay evidence) and UAV-5 does not isolate it.
    "relay-long-before": (
        _scenario("relay-long-before", 209500, {"agents": 7, "edges": _SEVEN},
                  {"kind": "node", "via": "emulator", "target": 2, "magnitude": 0.1}),
        (5, 4)),
    # same graph, a compromised receiver UAV-2 (inbound offset 0.01 m): UAV-4 reports
    # "outside" from tick 52, five ticks before UAV-5 detects; UAV-6 only detects later.
    # UAV-4's neighbours 1 and 3 had isolated 2, so UAV-4's report names 2 (relay evidence)
    # and UAV-5 does not isolate it.
    "relay-evidence": (
        _scenario("relay-evidence", 31750, {"agents": 7, "edges": _SEVEN},
                  {"kind": "node", "via": "inbound", "target": 2, "magnitude": 0.01}),
        (5, 4)),
}


def _decisions(case: str) -> tuple[list[dict[str, Any]], int, set[int]]:
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict

    scenario = scenario_from_dict(CASES[case][0])
    report = build_report(scenario, run_inprocess(scenario), wall_time_s=None)
    target = int(scenario.attacks[0].target or 0)
    nbrs = {b if a == target else a for a, b in scenario.swarm.edges if target in (a, b)}
    return report["decisions"], target, nbrs


@pytest.mark.parametrize("case", list(CASES))
def test_battery_case_isolates_the_target_and_names_nobody_else(case: str) -> None:
    decisions, target, nbrs = _decisions(case)
    named = {(d["observer"], d["suspect"]) for d in decisions}
    assert CASES[case][1] not in named
    assert {s for _, s in named} == {target}
    assert {o for o, _ in named} == nbrs  # every neighbour of the target names it


def test_two_hop_agent_that_detected_first_blocks_isolation() -> None:
    # observer 10, suspect 1, other neighbour 9 (not adjacent to 1): the wave reached 9 at
    # tick 52, the observer at 54 -> 1 is not the source
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(9, 52, "isolated", candidate=8)
    tracker.observe_report(1, 52, "outside")
    tracker.observe_own(54, "isolated")
    assert tracker.detected_before_me((9,))
    assert not tracker.detected_before_me(())


def test_two_hop_agent_one_tick_later_does_not_block_at_the_same_tick_does() -> None:
    # a genuine source k: the observer sees k's data at tick 50, the two-hop agent sees the
    # reactions of k's neighbours at 51
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_own(50, "isolated")
    tracker.observe_report(6, 50, "none")
    tracker.observe_report(6, 51, "isolated", candidate=1)
    assert not tracker.detected_before_me((6,))
    # the same tick as the observer is too early for an agent two hops from a source
    same = OnsetTracker(rate_hz=50)
    same.observe_report(6, 50, "outside")
    same.observe_own(50, "isolated")
    assert same.detected_before_me((6,))


def test_held_data_flags_are_not_detections() -> None:
    # a neighbour that controlled on held data or relays such a flag (Report.held_source,
    # Report.relay_of) has detected nothing
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(6, 40, "warming", flag=True)
    tracker.observe_report(7, 40, "warming", flag=True)
    tracker.observe_own(50, "isolated")
    assert not tracker.detected_before_me((6, 7))
    tracker.observe_report(6, 45, "outside")  # a detection later in the same period counts
    assert tracker.reported[6].start == 40 and tracker.reported[6].detected == 45
    assert tracker.detected_before_me((6,))


def test_observer_that_saw_nothing_is_not_blocked_and_reset_forgets() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(6, 40, "outside")
    assert not tracker.detected_before_me((6,))  # no own anomaly: nothing to compare
    tracker.observe_own(41, "isolated")
    assert tracker.detected_before_me((6,))
    tracker.reset()
    assert not tracker.detected_before_me((6,))


DISTANCES_7 = {  # hop counts on the 7-cycle with the chord 1-4 (only the pairs used)
    (6, 4): 2, (7, 4): 2, (5, 4): 1, (4, 4): 0, (3, 4): 1,
}


def test_first_naming_away_from_the_suspect_blocks() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(6, 55, "isolated", candidate=7)  # 7 is as far from 4 as 6 is
    assert tracker.named_away_from(4, DISTANCES_7)
    toward = OnsetTracker(rate_hz=50)
    toward.observe_report(6, 55, "isolated", candidate=5)  # 5 is one hop closer to 4
    toward.observe_report(3, 55, "isolated", candidate=4)  # adjacent to 4: names 4
    assert not toward.named_away_from(4, DISTANCES_7)
    toward.observe_report(6, 56, "isolated", candidate=7)  # later namings do not count
    assert not toward.named_away_from(4, DISTANCES_7)
    flag = OnsetTracker(rate_hz=50)
    flag.observe_report(6, 55, "warming", flag=True)  # held-data flag: names nobody
    assert not flag.named_away_from(4, DISTANCES_7)


def test_relay_evidence_names_what_a_neighbour_first_named() -> None:
    tracker = OnsetTracker(rate_hz=50)  # at UAV-4: neighbours 1, 3, 5
    assert tracker.named_by_neighbours(4) == 0
    tracker.observe_report(5, 51, "isolated", candidate=4)  # names me: no evidence
    assert tracker.named_by_neighbours(4) == 0
    tracker.observe_report(3, 52, "isolated", candidate=2)
    tracker.observe_report(1, 51, "isolated", candidate=2)
    assert tracker.named_by_neighbours(4) == 2  # the earliest naming
    flag = OnsetTracker(rate_hz=50)
    flag.observe_report(1, 51, "warming", flag=True)  # held-data flag: names nobody
    assert flag.named_by_neighbours(4) == 0

