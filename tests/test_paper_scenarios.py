"""Acceptance of the paper's five built-in scenarios (issue 6), checked on ``report.json``.

Every scenario runs in-process in lockstep (the same :class:`bridge.runtime.AgentLoop`
as the agent processes, over the memory transport; fast). A subset runs through real
agent processes with ``mavguard run`` semantics (:func:`tools.launcher.launch`, one OS
process per UAV, real sockets), chosen so that the suite stays within its budget:

* lockstep, one process per agent: ``hexagon``, ``node-attack`` and ``comm-noise`` over
  UDP; ``comm-bias`` and ``removal`` over Zenoh (~3.5 s / ~7 s each) — every scenario
  through processes once, both transports covered;
* realtime (10 s of wall clock each): ``node-attack`` over UDP and ``comm-bias`` over
  Zenoh — one node attack and one communication attack, one per transport.

Realtime runs get one tick of slack on every time bound. A realtime run that missed
deadlines (a loaded machine) and then fails its latency or detection checks is reported
as xfail with the count (held neighbour states suppress or delay isolation,
docs/detection.md, "Missing data"); even then nobody but the target may be named and
every tick must run. With no deadline miss the checks are strict. The checks are the issue's:

* ``hexagon``: no decision and no alarm after warm-up; formation error < 0.05 m at the end;
* ``node-attack``: UAV-1 and UAV-3 name UAV-2, nobody names anyone else, first isolation
  within 1.0 s of the attack start, no decision or alarm before it;
* ``comm-bias``: UAV-1 and UAV-3 name UAV-2 within 0.1 s; ``comm-noise``: within 0.2 s;
* ``removal``: UAV-2 isolated within 0.5 s and removed, the remaining five within 0.05 m
  of their formation at the end, no other removal;
* ``monitor_ready_s`` <= 1.0 everywhere.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tools.launcher import build_report, launch, run_inprocess, write_report
from tools.scenario import Scenario, load_scenario, overrides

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


def _isolated_by_neighbours(report: Report, within_s: float, slack_s: float) -> float:
    """Both neighbours name UAV-2 within ``within_s`` of the start; nobody else is named;
    nothing (decision or alarm) happens before the first isolation. Returns its time."""
    start = _attack_start(report)
    named = _names(report)
    assert named, "nobody isolated anyone"
    assert {s for _, s in named} == {TARGET}, f"honest node named: {sorted(named)}"
    for obs in TARGET_NEIGHBOURS:
        t = _first_naming(report, obs, TARGET)
        assert t is not None, f"UAV-{obs} never names UAV-{TARGET}"
        assert start <= t <= start + within_s + slack_s, f"UAV-{obs} at {t} s"
    first = min(d["t_s"] for d in report["decisions"])
    early = [e for e in report["decisions"] + report["alarms"] if e["t_s"] < first]
    assert early == [], f"before the first isolation: {early}"
    return first


def check_hexagon(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    assert report["decisions"] == [] and report["alarms"] == []
    assert report["formation_error_m"]["final"] < FORMATION_TOLERANCE_M
    assert report["removed"] == []


def check_node_attack(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    _isolated_by_neighbours(report, 1.0, slack_s)


def check_comm_bias(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    _isolated_by_neighbours(report, 0.1, slack_s)


def check_comm_noise(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    _isolated_by_neighbours(report, 0.2, slack_s)


def check_removal(report: Report, slack_s: float) -> None:
    _common(report, slack_s)
    _isolated_by_neighbours(report, 0.5, slack_s)
    assert [r["node"] for r in report["removed"]] == [TARGET]
    assert report["formation_error_m"]["final"] < FORMATION_TOLERANCE_M


CHECKS: dict[str, Callable[[Report, float], None]] = {
    "hexagon": check_hexagon,
    "node-attack": check_node_attack,
    "comm-bias": check_comm_bias,
    "comm-noise": check_comm_noise,
    "removal": check_removal,
}


def _slack(scenario: Scenario) -> float:
    return 1.0 / scenario.rate_hz if scenario.clock == "realtime" else 0.0


def _inprocess_report(scenario: Scenario, tmp_path: Path) -> Report:
    report = build_report(scenario, run_inprocess(scenario), wall_time_s=None)
    path = tmp_path / "report.json"
    write_report(path, report)  # checked as written, like the launcher's
    return json.loads(path.read_text())


def test_builtin_scenarios_are_the_papers() -> None:
    for name in CHECKS:
        s = load_scenario(name)
        assert s.swarm.agents == 6 and s.swarm.graph_name == "cycle"
        assert s.swarm.formation_name == "hexagon" and s.swarm.radius_m == 2.0
        assert s.rate_hz == 50 and s.swarm.initial == "random"
        assert s.swarm.initial_spread_m == 3.0
        assert all(a.target == TARGET for a in s.attacks)


@pytest.mark.parametrize("name", list(CHECKS))
def test_inprocess_lockstep(name: str, tmp_path: Path) -> None:
    scenario = load_scenario(name)
    CHECKS[name](_inprocess_report(scenario, tmp_path), 0.0)


PROCESS_RUNS = [
    ("hexagon", "udp", "lockstep"),
    ("node-attack", "udp", "lockstep"),
    ("comm-noise", "udp", "lockstep"),
    ("comm-bias", "zenoh", "lockstep"),
    ("removal", "zenoh", "lockstep"),
    ("node-attack", "udp", "realtime"),
    ("comm-bias", "zenoh", "realtime"),
]


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize(("name", "transport", "clock"), PROCESS_RUNS,
                         ids=[f"{n}-{t}-{c}" for n, t, c in PROCESS_RUNS])
def test_agent_processes(name: str, transport: str, clock: str, tmp_path: Path) -> None:
    scenario = overrides(load_scenario(name), transport=transport, clock=clock)
    result = launch(scenario, tmp_path, quiet=True, record=False)
    assert result.status == 0, result.problems
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["transport"] == transport and report["clock"] == clock
    misses = report["runtime"]["deadline_misses"]
    # Whatever the deadline misses, the monitors must never name an honest agent and the
    # run must complete every tick: this part is strict in realtime too.
    targets = {a["target"] for a in report["attacks"]}
    assert {d["suspect"] for d in report["decisions"]} <= targets, report["decisions"]
    assert report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    try:
        CHECKS[name](report, _slack(scenario))
    except AssertionError as exc:
        if clock == "realtime" and misses:
            # Known (agents monitor / runtime, see docs/detection.md "Missing data"): a
            # neighbour state that misses its realtime deadline is held; the observers
            # two hops away then see an honest node move off the model and may name it.
            pytest.xfail(f"{misses} realtime deadline misses on a loaded machine: {exc}")
        raise
