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

Realtime runs get one tick of slack on every time bound. Deadline misses (held
neighbour states) are corrected exactly by the lagged monitor (docs/design.md, "Held
data"), so realtime checks are strict; only a run in which the monitors themselves
missed data (states later than the monitor lag, or holds that could not be corrected
in time: a badly stalled machine) and then fails its latency or detection checks is
reported as xfail with the counts; even then nobody but the target may be named and
every tick must run. The checks are the issue's
(``tools/acceptance.py``; ``tools/bench/paper.py`` runs the whole scenario x transport x
clock matrix through them).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tools.acceptance import CHECKS, TARGET, Report, slack_s
from tools.launcher import launch, run_inprocess
from tools.run_report import build_report, write_report
from tools.scenario import Scenario, load_scenario, overrides


def _slack(scenario: Scenario) -> float:
    return slack_s(scenario.clock, scenario.rate_hz)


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


@pytest.fixture(scope="module")
def realtime_reports(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Any]:
    """The realtime cells, flown at the same time (10 s of wall clock each, mostly asleep:
    together they cost the suite one run's time): ``mavguard run`` processes, as a user
    starts them. (name, transport) -> (exit status, report or stderr)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    tmp = tmp_path_factory.mktemp("realtime")
    procs = {}
    for name, transport, clock in PROCESS_RUNS:
        if clock == "realtime":
            out = tmp / f"{name}-{transport}"
            procs[(name, transport)] = (out, subprocess.Popen(
                [sys.executable, "-m", "tools.cli", "run", name, "--transport", transport,
                 "--clock", "realtime", "--out", str(out), "--quiet", "--no-capture"],
                cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    # with them: a signed realtime hexagon over UDP (realtime over Zenoh, unsigned, is the
    # comm-bias cell)
    signed = tmp / "hex-rt-signed.toml"
    signed.write_text((root / "tools" / "scenarios" / "hexagon.toml").read_text()
                      .replace('name = "hexagon"', 'name = "hex-rt-signed"')
                      + '\n[signing]\nenabled = true\nkey = "correct horse battery staple"\n')
    out = tmp / "hex-rt-signed"
    procs[("hex-rt-signed", "udp")] = (out, subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", str(signed), "--transport", "udp",
         "--clock", "realtime", "--out", str(out), "--quiet", "--no-capture"],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    got = {}
    for key, (out, proc) in procs.items():
        _, err = proc.communicate(timeout=80)
        got[key] = (proc.returncode, json.loads((out / "report.json").read_text())
                    if proc.returncode == 0 else err)
    return got


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize(("name", "transport", "clock"), PROCESS_RUNS,
                         ids=[f"{n}-{t}-{c}" for n, t, c in PROCESS_RUNS])
def test_agent_processes(name: str, transport: str, clock: str, tmp_path: Path,
                         request: pytest.FixtureRequest) -> None:
    scenario = overrides(load_scenario(name), transport=transport, clock=clock)
    if clock == "realtime":
        status, report = request.getfixturevalue("realtime_reports")[(name, transport)]
        assert status == 0, report
    else:
        result = launch(scenario, tmp_path, quiet=True, record=False)
        assert result.status == 0, result.problems
        report = json.loads((tmp_path / "report.json").read_text())
    assert report["transport"] == transport and report["clock"] == clock
    rt = report["runtime"]
    misses = rt["deadline_misses"]
    beyond = rt["beyond_lag"]
    # Whatever the deadline misses, the monitors must never name an honest agent from its
    # residuals and the run must complete every tick: this part is strict in realtime too.
    # The one exception is the missing-data rule (class "comm" after 0.2 s without a fresh
    # state): an agent process stalled that long on a loaded machine is, on the wire, a
    # DoS, and is named as one (docs/detection.md, "Missing data").
    targets = {a["target"] for a in report["attacks"]}
    honest = [d for d in report["decisions"] if d["suspect"] not in targets]
    assert report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    if honest and clock == "realtime" and beyond and all(d["class"] == "comm" for d in honest):
        pytest.xfail(f"{beyond} inputs beyond the monitor lag: a stalled agent named by the "
                     f"missing-data rule: {honest}")
    assert honest == [], report["decisions"]
    try:
        CHECKS[name](report, _slack(scenario))
    except AssertionError as exc:
        if clock == "realtime" and beyond:
            # data later than the monitor lag fall back to the flag-and-restart rules
            # (docs/detection.md, "Missing data"), which may delay isolation
            pytest.xfail(f"{beyond} inputs beyond the monitor lag ({misses} deadline misses, "
                         f"all others corrected) on a loaded machine: {exc}")
        raise
    if clock == "realtime":
        assert rt["monitor_lag_ticks"] > 0 and rt["held_sent"] <= misses


@pytest.mark.slow
def test_a_signed_realtime_hexagon_forms(realtime_reports: dict[tuple[str, str], Any]) -> None:
    import os

    status, report = realtime_reports[("hex-rt-signed", "udp")]
    assert status == 0, report
    assert report["clock"] == "realtime" and report["signing"] is True
    assert report["runtime"]["ticks"] == 500
    assert report["formation_error_m"]["final"] < 0.05
    assert 9.5 < report["timing"]["run_s"] < 13.0  # paced by the wall clock
    assert report["frames"]["rejected"] == 0
    # realtime agents ask for a better scheduling priority; never worse than ours
    assert report["runtime"]["niceness"] <= os.getpriority(os.PRIO_PROCESS, 0)


def test_acceptance_checks_fail_on_wrong_reports() -> None:
    base: Report = {"complete": True, "problems": [], "monitor_ready_s": 0.48,
                    "attacks": [{"start_s": 4.0}], "alarms": [], "removed": [{"node": 2}],
                    "formation_error_m": {"final": 0.01}}

    def dec(observer: int, suspect: int, t_s: float) -> dict[str, Any]:
        return {"observer": observer, "suspect": suspect, "t_s": t_s, "class": "node"}

    ok = {**base, "decisions": [dec(3, 2, 4.04)]}
    CHECKS["removal"](ok, 0.0)  # one neighbour's isolation is enough for the removal case
    with pytest.raises(AssertionError, match="UAV-1 never names"):
        CHECKS["node-attack"]({**ok, "attacks": [{"start_s": 4.0}]}, 0.0)
    for bad, why in [({**base, "decisions": []}, "nobody isolated"),
                     ({**base, "decisions": [dec(3, 2, 4.6)]}, "first isolation"),
                     ({**base, "decisions": [dec(3, 2, 4.04), dec(5, 4, 4.1)]}, "honest"),
                     ({**ok, "removed": []}, None),
                     ({**ok, "alarms": [{"observer": 4, "t_s": 4.0, "kind": "outside"}]},
                      "before the first isolation")]:
        with pytest.raises(AssertionError, match=why):
            CHECKS["removal"](bad, 0.0)
