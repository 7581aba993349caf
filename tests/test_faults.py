"""Faults survived (issue 16): a UAV process that dies does not end the flight.

An unplanned ``kill -9`` of one agent process in a realtime UDP hexagon: the five
survivors run every tick, name the silent agent (missing data) and remove it, the
formation reforms without it, the launcher exits 1 with a complete report and capture
for the survivors, and the capture replays to the same decisions.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KILLED = 4

SCENARIO = """\
name = "hex-kill"
duration_s = 12.0
rate_hz = 50
seed = 1
clock = "realtime"
transport = "udp"

[swarm]
agents = 6
graph = "cycle"
formation = "hexagon"
radius_m = 2.0
initial = "random"
initial_spread_m = 3.0

[monitor]
remove = true
"""


def _launch(scenario: Path, out: Path) -> subprocess.Popen[bytes]:
    """``mavguard run SCENARIO`` as a child, one process per UAV (so one can be killed)."""
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", str(scenario), "--out", str(out), "--quiet",
         "--agents-per-process", "1"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _agent_pid(launcher: int, agent: int) -> int | None:
    """The PID of the launcher's child that runs ``agent`` alone (``--ids N``)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            # a forked host (tools.prefork) shows its arguments as one string
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").split()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != launcher:
            continue
        if b"--ids" in cmd and cmd[cmd.index(b"--ids") + 1] == str(agent).encode():
            return int(entry)
    return None


@pytest.fixture(scope="module")
def realtime_faults_run(tmp_path_factory: pytest.TempPathFactory):
    """The realtime run of every fault kind (:data:`REALTIME_FAULTS`), started in the
    background by the first test that asks for it (the unplanned kill, so the two realtime
    swarms fly at the same time: suite time) and awaited by the test that checks it."""
    tmp = tmp_path_factory.mktemp("realtime-faults")
    scenario = tmp / "oct-faults.toml"
    scenario.write_text(REALTIME_FAULTS)
    out = tmp / "run"
    proc = _launch(scenario, out)
    try:
        yield proc, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_an_unplanned_kill_leaves_the_survivors_flying(tmp_path: Path,
                                                       realtime_faults_run: tuple) -> None:
    del realtime_faults_run  # flying beside this one (the fixture)
    scenario = tmp_path / "hex-kill.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    launcher = _launch(scenario, out)
    try:
        deadline = time.monotonic() + 60
        pid = None
        while time.monotonic() < deadline:  # wait until the agents fly (their logs grow)
            logs = list(out.glob("uav-*.mcap"))
            pid = _agent_pid(launcher.pid, KILLED)
            if pid and len(logs) == 6 and all(p.stat().st_size > 60_000 for p in logs):
                break
            time.sleep(0.1)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 1, err  # an unplanned death, but the run completed
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is True, report["problems"]
    assert report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    (fault,) = report["faults"]
    assert fault["agents"] == [KILLED] and fault["kind"] == "crash" and not fault["planned"]
    # its neighbours name it from missing data (in realtime the second one may see the
    # removal that the first one's accusation brought before its own decision is due);
    # removed within 0.5 s of its last frame
    assert fault["named_by"] and set(fault["named_by"]) <= {KILLED - 1, KILLED + 1}
    assert fault["removed_s"] is not None
    assert fault["removed_s"] - fault["last_frame_s"] <= 0.5, fault
    assert {d["suspect"] for d in report["decisions"]} == {KILLED}
    assert [r["node"] for r in report["removed"]] == [KILLED]
    assert report["formation_error_m"]["final"] <= 0.05, (fault, report["formation_error_m"])
    assert sorted(report["frames"]["per_agent"]) == ["1", "2", "3", "5", "6"]
    # the capture holds the survivors' whole flight and replays to the same decisions
    assert report["capture"]["merged"] == "live"
    replayed = subprocess.run(
        [sys.executable, "-m", "tools.cli", "replay", str(out / "capture.mcap"), "--out",
         str(tmp_path / "replay")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    rep = json.loads((tmp_path / "replay" / "report.json").read_text())

    def key(r: dict) -> list:
        return sorted((d["observer"], d["suspect"], d["tick"]) for d in r["decisions"])

    assert key(rep) == key(report)


FAULTS = (SCENARIO.replace('name = "hex-kill"', 'name = "hex-faults"')
          .replace("duration_s = 12.0", "duration_s = 8.0")
          .replace('clock = "realtime"', 'clock = "lockstep"')
          .replace("[monitor]\nremove = true\n", "[signing]\nenabled = true\n") + """
[[fault]]
kind = "restart"
agent = 6
at_s = 0.8
duration_s = 0.1

[[fault]]
kind = "hang"
agent = 2
at_s = 2.0
duration_s = 0.5

[[fault]]
kind = "silence"
agent = 5
at_s = 3.0
duration_s = 1.0

[[fault]]
kind = "crash"
agent = 4
at_s = 5.0
""")


def _run_faults(scenario: Path, per_process: int) -> tuple[dict, dict[int, dict]]:
    out = scenario.parent / f"k{per_process}"
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", str(scenario), "--out", str(out), "--quiet",
         "--agents-per-process", str(per_process)],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]  # every fault was planned
    report = json.loads((out / "report.json").read_text())
    agents = {i: json.loads((out / f"uav-{i}.json").read_text())
              for i in report["agents"] if (out / f"uav-{i}.json").exists()}
    return report, agents


@pytest.mark.slow
def test_planned_faults_are_deterministic_whatever_the_packing(tmp_path: Path) -> None:
    """A restart, a hang, a radio silence and a crash from the scenario's [[fault]] tables,
    lockstep, signed: no barrier timeout (the barrier knows the plan), the same run for
    every packing; the crash kills a process of its own (its records die with it) and
    stops a hosted one; the restart is a fresh process (alone) or a fresh loop (hosted)
    that rejoins at its tick and is used again by its neighbours (its signing timestamps
    did not go back). The in-process runner flies the same table to the same results."""
    scenario = tmp_path / "hex-faults.toml"
    scenario.write_text(FAULTS)
    with ThreadPoolExecutor(max_workers=2) as pool:  # both at once (lockstep: deterministic)
        runs = [pool.submit(_run_faults, scenario, k) for k in (1, 3)]
        (alone, alone_agents), (hosted, hosted_agents) = (r.result() for r in runs)
    for report in (alone, hosted):
        assert report["complete"] and report["problems"] == []
        assert report["runtime"]["barrier_timeouts"] == 0
        kinds = {(f["kind"], tuple(f["agents"])): f for f in report["faults"]}
        assert set(kinds) == {("restart", (6,)), ("hang", (2,)), ("silence", (5,)),
                              ("crash", (4,))}
        assert all(f["planned"] for f in report["faults"])
        # the neighbours of the hung agent name it from missing data
        assert kinds[("hang", (2,))]["named_by"] == [1, 3]
        # the restarted agent is back before it was named: used again to the end
        restart = kinds[("restart", (6,))]
        assert restart["rejoined_s"] == 0.9 and restart["removed_s"] is None
        assert report["frames"]["detail"]["stale_timestamp"] == 0
        assert report["frames"]["detail"]["bad_signature"] == 0
    assert alone["faults"][0]["status"] == -signal.SIGKILL  # its first process died
    assert (tmp_path / "k1" / "uav-6.rejoined-45.mcap").exists()
    assert 4 not in alone_agents and hosted_agents[4]["crashed_tick"] == 250
    assert hosted_agents[5]["frames"]["radio_lost"] > 0
    ticks = alone["runtime"]["ticks_planned"]
    for agents in (alone_agents, hosted_agents):
        assert agents[6]["start_tick"] == 45 and len(agents[6]["truth"]) == ticks - 45 + 1
        assert agents[1]["last_state_tick"]["6"] == ticks - 1
    # the in-process runner carries the table out as a host of all six does
    from tools.launcher import run_inprocess
    from tools.scenario import load_scenario

    logs = tmp_path / "inproc"
    logs.mkdir()
    inproc = run_inprocess(load_scenario(str(scenario)), logs)
    assert inproc[4]["crashed_tick"] == 250 and inproc[6]["start_tick"] == 45
    assert (logs / "uav-6.rejoined-45.mcap").exists() and inproc[5]["frames"]["radio_lost"] > 0
    survivors = [1, 2, 3, 5, 6]
    for i in survivors:  # the crashed agent's own records aside, the same run
        for key in ("truth", "decisions", "alarms", "removals", "missing"):
            assert alone_agents[i][key] == hosted_agents[i][key], (i, key)
            assert inproc[i][key] == hosted_agents[i][key], ("in process", i, key)


@pytest.mark.slow
def test_a_log_that_cannot_be_written_does_not_stop_the_uav(tmp_path: Path) -> None:
    """RLIMIT_FSIZE on one agent process (its writes then fail with EFBIG): the agent flies
    on, says so once in its log, and the report and capture mark what is missing."""
    import resource

    scenario = tmp_path / "hex-efbig.toml"
    scenario.write_text(SCENARIO.replace('name = "hex-kill"', 'name = "hex-efbig"')
                        .replace("duration_s = 12.0", "duration_s = 4.0"))
    out = tmp_path / "run"
    launcher = _launch(scenario, out)
    try:
        deadline = time.monotonic() + 60
        pid = None
        while time.monotonic() < deadline and pid is None:
            pid = _agent_pid(launcher.pid, KILLED)
            time.sleep(0.05)
        assert pid is not None
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (200_000, 200_000))
        _, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] and report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    assert report["decisions"] == [] and report["faults"] == []  # nothing else happened
    agent = json.loads((out / f"uav-{KILLED}.json").read_text())
    assert agent["ticks"] == agent["ticks_planned"] and "File too large" in agent["log_error"]
    assert any(f"agent {KILLED}'s onboard log stopped" in p for p in report["problems"])
    log = (out / "logs" / f"uav-{KILLED}.log").read_text()
    assert log.count("onboard log stopped") == 1
    assert (out / f"uav-{KILLED}.mcap").stat().st_size <= 200_000
    assert f"uav-{KILLED}.mcap" in report["capture"]["truncated"]


REALTIME_FAULTS = """\
name = "oct-faults"
duration_s = 8.0
rate_hz = 25
seed = 2
clock = "realtime"
transport = "udp"

[swarm]
agents = 8
graph = "circulant:1,2"
formation = "circle"
radius_m = 3.0
initial = "random"
initial_spread_m = 2.0

[monitor]
remove = true
quorum = 2

[[fault]]
kind = "restart"
agent = 1
at_s = 1.0
duration_s = 1.0

[[fault]]
kind = "crash"
agent = 3
at_s = 2.5

[[fault]]
kind = "hang"
agent = 5
at_s = 4.0
duration_s = 1.0

[[fault]]
kind = "silence"
agent = 7
at_s = 5.5
duration_s = 1.0
"""


@pytest.mark.slow
def test_every_fault_kind_from_a_table_in_a_realtime_run(realtime_faults_run: tuple) -> None:
    """Realtime over UDP, one process per UAV: a restart, a crash, a hang and a radio
    silence, one after the other, each named by its neighbours and removed (a removed
    agent stays removed when it comes back); the four survivors run every tick and end
    in formation; exit 0 (every fault was planned)."""
    proc, out = realtime_faults_run
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:].decode(errors="replace")
    report = json.loads((out / "report.json").read_text())
    assert report["complete"], report["problems"]
    assert report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    faults = {f["kind"]: f for f in report["faults"]}
    assert sorted(faults) == ["crash", "hang", "restart", "silence"]
    neighbours = {1: {2, 7, 8}, 3: {2, 4, 5}, 5: {4, 6}, 7: {6, 8}}  # those left each time
    # named 0.18-0.22 s after each fault on a quiet machine (the missing-data rule's 0.2 s);
    # this swarm flies beside another realtime one and the other worker's tests, and on a
    # 2-core machine its hosts then fall behind the clock: a neighbour that declared its host
    # late is excused for a while (the late wait), and a hang was once named 0.52 s after it
    bound_s = 1.0
    for fault in faults.values():
        (agent,) = fault["agents"]
        assert fault["planned"] and neighbours[agent] <= set(fault["named_by"]), fault
        assert fault["named_s"] is not None and fault["named_s"] - fault["at_s"] <= bound_s, fault
        assert fault["removed_s"] is not None and fault["removed_s"] >= fault["named_s"], fault
    assert faults["restart"]["status"] == faults["crash"]["status"] == -signal.SIGKILL
    assert faults["restart"]["rejoined_s"] is not None  # a fresh process, still removed
    assert sorted(r["node"] for r in report["removed"]) == [1, 3, 5, 7]
    assert report["formation_error_m"]["final"] <= 0.05, report["formation_error_m"]
    survivors = [2, 4, 6, 8]
    for i in survivors:
        agent = json.loads((out / f"uav-{i}.json").read_text())
        assert agent["ticks"] == agent["ticks_planned"] and agent["removed"] == [1, 3, 5, 7]
