"""Real agent processes over real UDP sockets and real Zenoh sessions (``mavguard run``).

Each run starts one OS process per agent through the launcher, exactly as a
user does; the assertions read ``report.json`` and the per-agent summaries.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEXAGON = (ROOT / "tools" / "scenarios" / "hexagon.toml").read_text()

pytestmark = pytest.mark.slow


def _scenario(tmp: Path, name: str, *, signed: bool = False, duration: float = 10.0,
              agents: int = 6) -> Path:
    text = HEXAGON.replace('name = "hexagon"', f'name = "{name}"')
    text = text.replace("duration_s = 10.0", f"duration_s = {duration}")
    if agents != 6:
        text = text.replace("agents = 6", f"agents = {agents}")
        text = text.replace('graph = "cycle"', 'graph = "complete"')
        text = text.replace('formation = "hexagon"', 'formation = "line"')
    if signed:
        text += '\n[signing]\nenabled = true\nkey = "correct horse battery staple"\n'
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def _run(scenario: Path, out: Path, *extra: str, timeout: float = 90.0,
         env: dict[str, str] | None = None) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", str(scenario), "--out", str(out), "--quiet",
         *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        env=None if env is None else {**os.environ, **env})
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "report.json").read_text())


def _truths(out: Path, n: int) -> list:
    return [json.loads((out / f"uav-{i}.json").read_text())["truth"] for i in range(1, n + 1)]


def _check_frames(report: dict, signed: bool) -> None:
    fr = report["frames"]
    n = len(report["agents"])
    assert fr["sent"] > 0
    if n <= 3:  # a complete graph: every frame reached every other agent
        assert fr["received"] == (n - 1) * fr["sent"]
    else:  # sparse fan-out on a cycle: the two neighbours get every frame; with no
        # swarm-wide frame (attack-free lockstep) the others get nothing, not even markers:
        # the host markers stand for them (bridge.barrier)
        assert fr["received"] == 2 * fr["sent"]
    assert fr["detail"]["accepted"] + fr["detail"]["unchecked"] == fr["received"]
    assert fr["detail"]["accepted"] > 0
    assert fr["rejected"] == 0 and fr["malformed"] == 0
    assert report["signing"] is signed


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("lockstep")
    runs = {}
    # "exec": every host a fresh interpreter (MAVGUARD_FORK=0), the others forked from the
    # launcher (tools.prefork): the same flight
    for key, transport, signed in (("zenoh", "zenoh", False), ("zenoh-signed", "zenoh", True),
                                   ("udp-signed", "udp", True),
                                   ("zenoh-signed-exec", "zenoh", True)):
        out = tmp / key
        env = {"MAVGUARD_FORK": "0"} if key.endswith("exec") else None
        runs[key] = (_run(_scenario(tmp, "hex", signed=signed), out, "--transport", transport,
                          env=env), out)
    return runs


def test_lockstep_hexagon_forms_on_both_transports(lockstep_runs: dict) -> None:
    for key, (report, _) in lockstep_runs.items():
        assert report["transport"] == key.split("-")[0] and report["clock"] == "lockstep"
        assert report["complete"] and report["problems"] == []
        fe = report["formation_error_m"]
        assert fe["max"] > 1.0 and fe["final"] < 0.05, key
        assert report["decisions"] == [] and report["alarms"] == [] and report["removed"] == []
        assert report["runtime"]["barrier_timeouts"] == 0
        _check_frames(report, signed="signed" in key)
        forked = 0 if key.endswith("exec") else report["runtime"]["processes"]
        assert report["runtime"]["forked_processes"] == forked, key
        assert (lockstep_runs[key][1] / "capture.mcap").stat().st_size > 0
        # each host process pinned itself to one core, round robin over the hosts
        cores = sorted(os.sched_getaffinity(0))
        sums = [json.loads((lockstep_runs[key][1] / f"uav-{i}.json").read_text())
                for i in range(1, 7)]
        hosts = sorted({s["host"] for s in sums})
        assert len(hosts) == report["runtime"]["processes"]
        assert [s["runtime"]["cpu"] for s in sums] == (
            [cores[hosts.index(s["host"]) % len(cores)] for s in sums] if len(cores) > 1
            else [None] * 6)


def test_lockstep_is_deterministic_across_runs_transports_and_signing(lockstep_runs: dict) -> None:
    (first, first_dir), *others = lockstep_runs.values()
    for report, out in others:
        for key in ("decisions", "alarms", "removed", "formation_error_m", "final_truth",
                    "monitor_ready_s"):
            assert report[key] == first[key], key
        assert _truths(out, 6) == _truths(first_dir, 6)


@pytest.mark.parametrize(("transport", "signed"), [("udp", False), ("zenoh", True)])
def test_two_agent_processes_exchange_frames(tmp_path: Path, transport: str, signed: bool) -> None:
    report = _run(_scenario(tmp_path, "pair", signed=signed, duration=2.0, agents=2),
                  tmp_path / "out", "--transport", transport)
    assert report["agents"] == [1, 2]
    _check_frames(report, signed)
    assert report["runtime"]["ticks"] == 100


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                kids.append(int(entry))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _interrupt_running_swarm(tmp_path: Path, name: str, transport: str,
                             hit: Callable[[subprocess.Popen[bytes], list[int]], None],
                             per_process: int = 1, duration: float = 60.0
                             ) -> tuple[int, str, list[int], list[int], Path]:
    """Launch a realtime hexagon (``per_process`` agents per process), wait until its 6
    agents are flying, ``hit`` it.

    The run is planned for 60 s so that the hit lands mid-flight even on a loaded machine
    (a 10 s run could finish before a late hit and exit 0).

    Returns the launcher's exit status, its stderr, the agent PIDs, those of them still
    alive once the launcher exited, and the out dir.
    """
    out = tmp_path / "out"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run",
         str(_scenario(tmp_path, name, duration=duration)),
         "--out", str(out), "--clock", "realtime", "--transport", transport, "--quiet",
         "--agents-per-process", str(per_process)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    processes = -(-6 // per_process)
    try:
        deadline = time.monotonic() + 60
        kids: list[int] = []
        while time.monotonic() < deadline:
            kids = _children(launcher.pid)
            logs = list(out.glob("uav-*.mcap"))
            if (len(kids) == processes and len(logs) == 6
                    and all(p.stat().st_size > 4096 for p in logs)):
                break
            time.sleep(0.1)
        assert len(kids) == processes
        _CMDLINES[name] = [_cmdline(k) for k in kids]
        hit(launcher, kids)
        _, err = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    left = [k for k in kids if _alive(k)]
    return launcher.returncode, err.decode(errors="replace"), kids, left, out


_CMDLINES: dict[str, list[list[bytes]]] = {}
"""Run name -> its hosts' command lines, read while they flew."""


def _cmdline(pid: int) -> list[bytes]:
    """A process's command line, split at spaces too (a forked host's is one string)."""
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").split()


def _second_ctrl_c(launcher: subprocess.Popen[bytes], kids: list[int]) -> None:
    """Ctrl-C, and a hurried second one while the launcher winds up."""
    launcher.send_signal(signal.SIGINT)
    assert launcher.stderr is not None
    ready, _, _ = select.select([launcher.stderr], [], [], 20)
    assert ready, "no acknowledgement of the interrupt"
    assert launcher.stderr.readline().startswith(b"mavguard: interrupted: stopping")
    launcher.send_signal(signal.SIGINT)  # while it winds up


# name: (transport, hit, agents per process, planned duration)
HITS: dict[str, tuple[str, Callable[[subprocess.Popen[bytes], list[int]], None], int, float]] = {
    "hex-int": ("udp", lambda launcher, kids: launcher.send_signal(signal.SIGINT), 3, 60.0),
    "hex-int2": ("zenoh", _second_ctrl_c, 1, 60.0),
    "hex-crash": ("zenoh", lambda launcher, kids: os.kill(kids[2], signal.SIGKILL), 1, 4.0),
    "hex-crash-host": ("udp", lambda launcher, kids: os.kill(kids[1], signal.SIGKILL), 3, 4.0),
}


@pytest.fixture(scope="module")
def hit_runs(tmp_path_factory: pytest.TempPathFactory):
    """The four realtime hexagons that are interrupted or lose a process (:data:`HITS`),
    flown at the same time (each mostly asleep between its ticks, and none is about its
    timing: suite time), started by the first test that asks. name -> the future of
    :func:`_interrupt_running_swarm`."""
    with ThreadPoolExecutor(max_workers=len(HITS)) as pool:
        futures: dict[str, Future] = {}
        for name, (transport, hit, per_process, duration) in HITS.items():
            tmp = tmp_path_factory.mktemp(name)
            futures[name] = pool.submit(_interrupt_running_swarm, tmp, name, transport, hit,
                                        per_process=per_process, duration=duration)
        yield futures


def test_ctrl_c_stops_every_child_and_still_reports(hit_runs: dict[str, Future]) -> None:
    status, err, kids, left, out = hit_runs["hex-int"].result()  # two hosts of 3 agents
    assert status == 130, err
    assert kids and not left
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is False
    assert any("interrupted" in p for p in report["problems"])
    assert 0 < report["runtime"]["ticks"] < report["runtime"]["ticks_planned"]
    assert (out / "capture.mcap").exists() and report["capture"]["merged"] == "live"


def test_forked_hosts_are_the_launchers_children_with_their_own_command_line(
        hit_runs: dict[str, Future]) -> None:
    """``mavguard run`` forks its hosts (tools.prefork): each a child of the launcher (the
    hit runs found them by their parent PID) that shows its ``mavguard agent`` command line,
    and the report counts them."""
    _, _, kids, _, out = hit_runs["hex-int"].result()
    assert len(kids) == 2
    lines = _CMDLINES["hex-int"]
    assert all(line[1:4] == [b"-m", b"tools.cli", b"agent"] for line in lines), lines
    assert sorted(line[line.index(b"--ids") + 1] for line in lines) == [b"1-3", b"4-6"]
    runtime = json.loads((out / "report.json").read_text())["runtime"]
    assert runtime["processes"] == runtime["forked_processes"] == 2


def test_a_second_ctrl_c_while_winding_up_does_not_lose_the_capture(
        hit_runs: dict[str, Future]) -> None:
    """The hurried second Ctrl-C lands while the launcher stops the agents and finishes the
    capture: acknowledged, and the capture and report are still written whole."""
    status, err, kids, left, out = hit_runs["hex-int2"].result()
    assert status == 130, err
    assert "still finishing the capture and report.json; interrupt once more" in err
    assert kids and not left
    report = json.loads((out / "report.json").read_text())
    assert any("interrupted" in p for p in report["problems"])
    assert report["capture"]["merged"] == "live" and report["capture"]["truncated"] == []
    assert not (out / "capture.mcap.part").exists()
    from mcap.reader import make_reader

    with (out / "capture.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == report["capture"]["messages"]


def test_gcs_relay_forwards_both_ways(tmp_path: Path, hit_runs: dict[str, Future]) -> None:
    from bridge import codec
    from bridge.link import Link

    # flown alone: its checks of who hears whom presume no swarm-wide frames, which a
    # machine loaded by the other swarms (missing data, decisions) would bring
    wait(hit_runs.values())

    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    port = gcs.getsockname()[1]
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run",
         str(_scenario(tmp_path, "hex-gcs", duration=3.0)),
         "--out", str(out), "--clock", "realtime", "--transport", "zenoh", "--quiet",
         "--gcs", f"udp:127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen: set[int] = set()
    msgids: set[int] = set()
    link = Link(255, 190)
    try:
        deadline = time.monotonic() + 60
        sent = 0
        while time.monotonic() < deadline and (len(seen) < 6 or sent < 5):
            try:
                data, addr = gcs.recvfrom(65535)
            except TimeoutError:
                continue
            for rm in Link(254).receive(data, 0):
                seen.add(rm.sysid)
                msgids.add(rm.msg.get_msgId())
            if sent < 5:
                gcs.sendto(link.encode(codec.heartbeat_message(), 0), addr)
                sent += 1
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        gcs.close()
    assert proc.returncode == 0, err
    assert seen == {1, 2, 3, 4, 5, 6}
    report = json.loads((out / "report.json").read_text())
    assert report["gcs"]["to_gcs"] > 0 and report["gcs"]["from_gcs"] == 5
    # the barrier's tick markers are the mesh's own: the ground station gets none
    assert codec.dialect.MAVLINK_MSG_ID_MAVGUARD_TICK not in msgids
    assert report["gcs"]["markers_kept"] > 0
    assert codec.dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED in msgids
    # every agent heard the ground station's frames; in realtime over Zenoh an agent
    # subscribes to its neighbours' (6-cycle) and the ground station's frames, and
    # hears only the swarm-wide ones of the others (no attack here: MAVGUARD_HELD)
    summaries = {i: json.loads((out / f"uav-{i}.json").read_text()) for i in range(1, 7)}
    for i, s in summaries.items():
        assert s["frames_from"]["255"] == 5
        neighbours = {(i % 6) + 1, ((i - 2) % 6) + 1}
        for j in neighbours:
            assert s["frames_from"][str(j)] >= summaries[j]["ticks"]
        for j in set(range(1, 7)) - neighbours - {i}:
            # each MAVGUARD_HELD, and the tick's marker after the tick's last one (a loaded
            # machine has late data, hence held corrections)
            assert s["frames_from"].get(str(j), 0) <= 2 * summaries[j]["runtime"]["held_sent"]


def test_a_crashed_agent_leaves_the_others_flying_with_a_report(
        hit_runs: dict[str, Future]) -> None:
    status, err, kids, left, out = hit_runs["hex-crash"].result()
    assert status == 1, err  # an unplanned death
    assert kids and not left
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is True  # the five others ran every tick
    assert report["runtime"]["ticks"] == report["runtime"]["ticks_planned"]
    assert any("exited with status -9" in p for p in report["problems"]), report["problems"]
    assert len(report["frames"]["per_agent"]) == 5  # the killed agent left no summary
    # the capture was merged while the swarm flew and keeps the killed agent's log up
    # to its cut (at most its open chunk is lost)
    from bridge.mcap_reader import CaptureContents, read_capture

    killed = next(int(p.split()[1]) for p in report["problems"] if "status -9" in p)
    assert report["capture"]["merged"] == "live", report["capture"]
    assert f"uav-{killed}.mcap" in report["capture"]["truncated"]
    info = CaptureContents(out / "capture.mcap")
    topics = {m.topic for m in read_capture(out / "capture.mcap", info)}
    assert info.complete and {f"/uav/{killed}/tx", f"/uav/{killed}/rx"} <= topics


def test_router_command_runs_and_stops(tmp_path: Path) -> None:
    from tools.mesh import free_tcp_port

    port = free_tcp_port()
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "router", "--listen",
                           f"tcp/127.0.0.1:{port}", "--duration", "0.5"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert f"tcp/127.0.0.1:{port}" in proc.stdout
    bad = subprocess.run([sys.executable, "-m", "tools.cli", "router", "--listen", "7447"],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "--listen must look like" in bad.stderr


def test_a_crashed_host_takes_exactly_its_own_agents(hit_runs: dict[str, Future]) -> None:
    status, err, kids, left, out = hit_runs["hex-crash-host"].result()
    assert status == 1, err
    assert kids and not left
    report = json.loads((out / "report.json").read_text())
    assert any("host of agents 4-6 exited with status -9" in p
               for p in report["problems"]), report["problems"]
    assert sorted(report["frames"]["per_agent"]) == ["1", "2", "3"]  # the other host's
