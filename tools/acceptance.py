"""Acceptance checks of the paper's five built-in scenarios (issue 6), on a ``report.json``.

Used by the test suite (``tests/test_paper_scenarios.py``) and by the full matrix
benchmark (``tools/bench/paper.py``: five scenarios x two transports x two clocks).
Each check raises ``AssertionError`` with the reason; ``slack_s`` (one tick in
realtime) widens every time bound.

* ``hexagon``: no decision and no alarm after warm-up; formation error < 0.05 m at the end;
* ``node-attack``: UAV-1 and UAV-3 name UAV-2, nobody names anyone else, first isolation
  within 1.0 s of the attack start, no decision or alarm before it;
* ``comm-bias``: UAV-1 and UAV-3 name UAV-2 within 0.1 s; ``comm-noise``: within 0.2 s;
* ``removal``: UAV-2 isolated (by a neighbour) within 0.5 s and removed, the remaining
  five within 0.05 m of their formation at the end, no other removal;
* ``monitor_ready_s`` <= 1.0 everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

TARGET = 2
TARGET_NEIGHBOURS = {1, 3}  # UAV-2's neighbours on the 6-cycle
FORMATION_TOLERANCE_M = 0.05
READY_LIMIT_S = 1.0

Report = dict[str, Any]


def _attack_start(report: Report) -> float:
    return float(report["attacks"][0]["start_s"])


def _names(report: Report) -> set[tuple[int, int]]:
    return {(d["observer"], d["suspect"]) for d in report["decisions"]}


def _first_naming(report: Report, observer: int, suspect: int) -> float | None:
    times = [d["t_s"] for d in report["decisions"]
             if d["observer"] == observer and d["suspect"] == suspect]
    return min(times) if times else None


def _common(report: Report, slack_s: float) -> None:
    assert report["complete"], report["problems"]
    assert report["monitor_ready_s"] is not None
    assert report["monitor_ready_s"] <= READY_LIMIT_S + slack_s


def _isolated_by_neighbours(report: Report, within_s: float, slack_s: float,
                            every_neighbour: bool = True) -> float:
    """UAV-2 named within ``within_s`` of the start, by both its neighbours (or, with
    ``every_neighbour`` False, by at least one); nobody else is named; nothing (decision
    or alarm) happens before the first isolation. Returns its time."""
    start = _attack_start(report)
    named = _names(report)
    assert named, "nobody isolated anyone"
    assert {s for _, s in named} == {TARGET}, f"honest node named: {sorted(named)}"
    first = min(d["t_s"] for d in report["decisions"])
    assert start <= first <= start + within_s + slack_s, f"first isolation at {first} s"
    for obs in TARGET_NEIGHBOURS if every_neighbour else ():
        t = _first_naming(report, obs, TARGET)
        assert t is not None, f"UAV-{obs} never names UAV-{TARGET}"
        assert start <= t <= start + within_s + slack_s, f"UAV-{obs} at {t} s"
    early = [e for e in report["decisions"] + report["alarms"] if e["t_s"] < first]
    assert early == [], f"before the first isolation: {early}"
    return first


def check_hexagon(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    assert report["decisions"] == [] and report["alarms"] == []
    assert report["formation_error_m"]["final"] < FORMATION_TOLERANCE_M
    assert report["removed"] == []


def isolation_check(within_s: float) -> Callable[[Report, float], None]:
    """The check of an attack scenario: UAV-2's neighbours name it within ``within_s``."""

    def check(report: Report, slack_s: float) -> None:
        _common(report, slack_s)
        _isolated_by_neighbours(report, within_s, slack_s)

    return check


check_node_attack = isolation_check(1.0)
check_comm_bias = isolation_check(0.1)
check_comm_noise = isolation_check(0.2)


def check_removal(report: Report, slack_s: float) -> None:
    # the issue: "UAV-2 isolated within 0.5 s, removed": once one neighbour's accusation
    # removed it (quorum 1), the other may never get to name it
    _common(report, slack_s)
    _isolated_by_neighbours(report, 0.5, slack_s, every_neighbour=False)
    assert [r["node"] for r in report["removed"]] == [TARGET]
    assert report["formation_error_m"]["final"] < FORMATION_TOLERANCE_M


CHECKS: dict[str, Callable[[Report, float], None]] = {
    "hexagon": check_hexagon,
    "node-attack": check_node_attack,
    "comm-bias": check_comm_bias,
    "comm-noise": check_comm_noise,
    "removal": check_removal,
}


def slack_s(clock: str, rate_hz: int) -> float:
    """One tick of slack in realtime, none in lockstep."""
    return 1.0 / rate_hz if clock == "realtime" else 0.0
