"""``mavguard agent``: one UAV in its own process (internal; started by ``mavguard run``).

Start-up handshake on stdin/stdout (line based, so the launcher starts every
agent's first tick together and can show progress):

* the agent prints ``ready`` once its transport is open and its core built;
* the launcher answers ``go EPOCH_NS`` (wall time of tick 0, ``time.time_ns``);
* during the run the agent prints ``tick K`` once a second of scenario time
  and ``done K`` at the end, after its onboard log is closed and its summary
  ``DIR/uav-N.json`` written.

SIGTERM / SIGINT: the current tick finishes, the onboard MCAP log is
finished, the summary written, exit 0 (130 when interrupted before the run).
End of stdin (the launcher went away) ends the run at the next check.
"""

from __future__ import annotations

import argparse
import gc
import os
import select
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

PEER_TIMEOUT_S = 30.0
START = time.perf_counter()


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "agent", help="(internal) run one UAV; started by `mavguard run`",
        description="Run one UAV agent process: emulator, controller, monitor and MAVLink "
                    "endpoint. Started by `mavguard run`; not meant to be run by hand.")
    p.add_argument("--scenario", required=True, help="scenario TOML file (or built-in name)")
    p.add_argument("--id", type=int, required=True, help="agent id = MAVLink sysid")
    p.add_argument("--out", required=True, help="directory for uav-ID.mcap / .json")
    p.add_argument("--transport", choices=("zenoh", "udp"), default=None)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--run-id", default="run", help="namespace of the run on the mesh")
    p.add_argument("--endpoints", default="",
                   help="udp: HOST:PORT of every agent, comma separated, in id order "
                        "(plus extra peers after them); zenoh: listen=EP;connect=EP,...")
    p.add_argument("--no-record", action="store_true", help="do not write the onboard log")
    p.add_argument("--no-handshake", action="store_true",
                   help="start at once instead of waiting for `go` on stdin")
    return p


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _wait_go(stop: threading.Event, timeout_s: float = 900.0) -> int | None:
    """Read ``go EPOCH`` from stdin; None on EOF (launcher gone), stop or timeout."""
    end = time.monotonic() + timeout_s
    buf = b""
    fd = sys.stdin.fileno()
    while not stop.is_set() and time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if not ready:
            continue
        chunk = os.read(fd, 256)
        if not chunk:
            return None
        buf += chunk
        if b"\n" in buf:
            words = buf.split(b"\n", 1)[0].split()
            if len(words) == 2 and words[0] == b"go":
                return int(words[1])
            return None
    return None


def _stdin_open() -> bool:
    """False once the launcher closed our stdin (it exited or was killed)."""
    try:
        ready, _, _ = select.select([sys.stdin.fileno()], [], [], 0)
        if ready:
            return bool(os.read(sys.stdin.fileno(), 256))
    except (OSError, ValueError):
        return False
    return True


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    from tools.launcher import (
        attack_placement,
        open_agent_transport,
        udp_audience,
        zenoh_audience,
    )
    from tools.scenario import load_scenario, overrides

    scenario = overrides(load_scenario(args.scenario), transport=args.transport, clock=args.clock)
    agent_id = int(args.id)
    if agent_id not in scenario.swarm.ids:
        from agents.errors import ConfigError

        raise ConfigError(f"--id must be in 1..{scenario.swarm.agents}, got {agent_id}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the mesh forms (Zenoh gossip) while this process imports the core and designs its monitor
    t_open = time.perf_counter()
    # realtime: Zenoh delivers only the neighbours' frames (and everybody's swarm-wide
    # ones); lockstep's barrier needs every agent's tick markers
    if scenario.clock == "realtime":
        from agents.formation import swarm_graph

        neighbours: tuple[int, ...] | None = swarm_graph(scenario.swarm).neighbours(agent_id)
    else:
        neighbours = None
    transport = open_agent_transport(scenario.transport, agent_id, args.run_id, args.endpoints,
                                     neighbours=neighbours)
    t_core = time.perf_counter()
    recorder = None
    loop = None
    ticks = 0
    wall_s = 0.0
    try:
        from bridge.clock import make_clock
        from bridge.recorder import Recorder, capture_metadata
        from bridge.runtime import AgentLoop, AgentPlan, monitor_lag_for, run_agent

        plan = AgentPlan.from_scenario(scenario, agent_id)
        if not args.no_record:
            recorder = Recorder(out / f"uav-{agent_id}.mcap",
                                metadata=capture_metadata(scenario.name, scenario.toml(),
                                                          {"run_id": args.run_id,
                                                           "agent": str(agent_id),
                                                           "transport": scenario.transport,
                                                           "clock": scenario.clock,
                                                           "monitor_lag": str(
                                                               monitor_lag_for(scenario.clock))}))
        loop = AgentLoop(plan, transport=transport, clock=make_clock("lockstep", plan.period_ns),
                         attacks=attack_placement(scenario)(agent_id), recorder=recorder,
                         audience=(udp_audience(transport, agent_id, args.endpoints,
                                                scenario.swarm.agents)
                                   or zenoh_audience(transport)),
                         monitor_lag=monitor_lag_for(scenario.clock))
        t_peers = time.perf_counter()
        wait_for_peers = getattr(transport, "wait_for_peers", None)
        if wait_for_peers is not None:  # zenoh: the mesh is up before we say ready
            missing = wait_for_peers(scenario.swarm.ids, PEER_TIMEOUT_S)
            if missing:
                print(f"agent {agent_id}: peers {sorted(missing)} not seen after "
                      f"{PEER_TIMEOUT_S:g} s", file=sys.stderr, flush=True)
        now = time.perf_counter()
        print(f"agent {agent_id}: ready {now - START:.2f} s after start (imports "
              f"{t_open - START:.2f}, transport {t_core - t_open:.2f}, core "
              f"{t_peers - t_core:.2f}, peers {now - t_peers:.2f})", file=sys.stderr, flush=True)
        gc.collect()
        gc.freeze()  # the core's design matrices never become garbage: keep GC passes short
        if args.no_handshake:
            epoch: int | None = time.time_ns()
        else:
            _say("ready")
            epoch = _wait_go(stop)
        if epoch is None:
            return 130 if stop.is_set() else 1
        loop.clock = make_clock(scenario.clock, plan.period_ns, epoch)
        if scenario.clock == "realtime":
            loop.niceness = _raise_priority()
        elif not os.environ.get("MAVGUARD_NO_PIN"):  # lockstep
            loop.cpu = _pin_to_core(agent_id)
        started = time.perf_counter()
        ticks = run_agent(loop, stop=stop, progress=lambda k: _say(f"tick {k}"),
                          progress_every=scenario.rate_hz,
                          alive=None if args.no_handshake else _stdin_open)
        wall_s = time.perf_counter() - started
    finally:
        summary = loop.summary(wall_time_s=wall_s) if loop is not None else None
        if recorder is not None:
            recorder.close()
        transport.close()
        if summary is not None:
            from bridge.runtime import write_summary

            summary["transport"] = scenario.transport
            summary["clock"] = scenario.clock
            write_summary(out / f"uav-{agent_id}.json", summary)
    _say(f"done {ticks}")
    return 0


REALTIME_NICE = -10
"""Niceness a realtime agent asks for: a larger CPU share and quicker wake-ups than
other jobs on the machine (6 agents next to a test run: 0.2-0.5 % of inputs late at
nice 0, 0-0.2 % at -10). Needs root or CAP_SYS_NICE; without it the agent stays as it is."""


def _thread_ids() -> list[int]:
    """Ids of this process's threads (Linux ``/proc``); ``[0]`` (the caller) elsewhere."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return [0]


def _pin_to_core(agent_id: int) -> int | None:
    """Lockstep: pin this agent process (every thread) to one usable core, round robin.

    The barrier wakes every agent at once; left alone, the scheduler tends to put the
    woken agents on the waker's core while another one idles. Measured on 2 cores next
    to other jobs: 6 agents over UDP 35 % less run time (median of 4). Realtime agents
    are not pinned: on a quiet machine pinned ones had more late inputs (median 21
    against 13 of 2400 over 6 runs each; next to other jobs it went the other way).
    ``MAVGUARD_NO_PIN=1`` turns it off. Returns the core, or None when pinning is not
    possible (one core, no affinity API)."""
    try:
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) < 2:
            return None
        core = cores[(agent_id - 1) % len(cores)]
        for tid in _thread_ids():  # Zenoh's threads too
            os.sched_setaffinity(tid, {core})
        return core
    except (OSError, AttributeError, ValueError):
        return None


def _raise_priority() -> int:
    """Lower this process's niceness to :data:`REALTIME_NICE` if allowed, on every thread
    (Linux keeps a niceness per thread: Zenoh's I/O threads need it as much as the main
    one); returns the niceness the main thread runs at (recorded in the agent summary)."""
    for tid in _thread_ids():
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) > REALTIME_NICE:
                os.setpriority(os.PRIO_PROCESS, tid, REALTIME_NICE)
        except (OSError, AttributeError):  # not permitted, gone, or not a POSIX system
            pass
    try:
        return os.getpriority(os.PRIO_PROCESS, 0)
    except (OSError, AttributeError):
        return 0
