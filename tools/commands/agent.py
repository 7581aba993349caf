"""``mavguard agent``: an agent host, one or several UAVs in one process (internal; started
by ``mavguard run``, :mod:`bridge.host`).

Start-up handshake and progress on stdin/stdout (line based, so the launcher starts every
agent's first tick together and can show progress): :mod:`tools.child_protocol`
(``ready``, ``go EPOCH_NS``, ``tick K``, ``done K``; ``done`` once the onboard logs are
closed and the summaries ``DIR/uav-N.json`` written).

``--rejoin TICK`` (a ``restart`` fault, :mod:`bridge.faults`): the process is the fresh
agent that the launcher starts after the first one died; it starts at ``TICK`` (realtime:
at the first tick it can still make once it has ``go``, if that is later) and writes its
onboard log to ``uav-N.rejoined-TICK.mcap``.

SIGTERM / SIGINT: the current tick finishes, the onboard MCAP log is
finished, the summary written, exit 0 (130 when interrupted before the run).
End of stdin (the launcher went away) ends the run at the next check.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tools import child_protocol, prefork

PEER_TIMEOUT_S = 30.0
START = time.perf_counter()


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "agent", help="(internal) run one or several UAVs; started by `mavguard run`",
        description="Run an agent host process: one or several UAV agents (emulator, "
                    "controller, monitor and MAVLink endpoint each). Started by `mavguard "
                    "run`; to start agents by hand, see README 'Transports'.")
    p.add_argument("--scenario", required=True, help="scenario TOML file (or built-in name)")
    p.add_argument("--id", type=int, default=None, help="one agent id = MAVLink sysid")
    p.add_argument("--ids", default=None,
                   help="several agent ids, e.g. 1-3,7 (one host process runs them all)")
    p.add_argument("--host", type=int, default=None,
                   help="this host's index among the run's hosts, unique in the run "
                        "(default: first id - 1)")
    p.add_argument("--slot", type=int, default=None,
                   help="lockstep: pin to the usable core of this index, round robin "
                        "(default: the host index)")
    p.add_argument("--out", required=True, help="directory for uav-ID.mcap / .json")
    p.add_argument("--transport", choices=("zenoh", "udp"), default=None)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--run-id", default="run", help="namespace of the run on the mesh")
    p.add_argument("--endpoints", default="",
                   help="udp: HOST:PORT of every agent, comma separated, in id order "
                        "(plus extra peers after them); zenoh: listen=EP;connect=EP,...")
    p.add_argument("--host-endpoints", default="",
                   help="udp: HOST:PORT of every host's barrier socket, in host order")
    p.add_argument("--agent-fds", default="", metavar="ID=FD,...",
                   help="udp: the hosted agents' sockets, bound by the launcher and "
                        "inherited (default: bind the --endpoints addresses)")
    p.add_argument("--host-fd", type=int, default=None, metavar="FD",
                   help="udp: this host's barrier socket, bound by the launcher and inherited")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="zenoh: the session's configuration (JSON, "
                        "bridge.transport.zenoh_config) instead of --endpoints")
    p.add_argument("--no-record", action="store_true", help="do not write the onboard log")
    p.add_argument("--gcs", action="store_true",
                   help="serve a ground station (telemetry, parameters, commands; bridge.gcs)")
    p.add_argument("--rejoin", type=int, default=None, metavar="TICK",
                   help="(a restart fault) the fresh agent of a restarted process, "
                        "starting at this tick; one agent only")
    p.add_argument("--no-handshake", action="store_true",
                   help="start at once instead of waiting for `go` on stdin")
    return p


def _gcs_services(plan: Any, run_id: str) -> Any:
    """The agent's ground-station services (``--gcs``), AUTOPILOT_VERSION carrying the
    installed mavguard version."""
    from bridge.gcs import GcsServices
    from tools.cli import mavguard_version

    return GcsServices.for_agent(plan, run_id, mavguard_version())


def _go(args: argparse.Namespace, stop: threading.Event) -> int | None:
    """The run's epoch: "ready" to the launcher, then its "go" (None: stopped or no go);
    now, without the handshake."""
    if args.no_handshake:
        return time.time_ns()
    child_protocol.say_ready()
    return child_protocol.wait_go(stop)


def _host_io(scenario: Any, ids: list[int], host: int, args: argparse.Namespace) -> Any:
    """The host's I/O (:class:`bridge.host.HostIO`) with one transport per hosted agent
    (``io.endpoints``)."""
    from agents.errors import ConfigError
    from agents.formation import swarm_graph
    from tools.mesh import GCS_SYSID, hostport, parse_fds, udp_endpoint

    if scenario.transport == "udp":
        from bridge.host import UdpHostIO

        addrs = [hostport(a) for a in args.endpoints.split(",") if a]
        if len(addrs) < max(ids):
            raise ConfigError(f"--endpoints lists {len(addrs)} addresses, "
                              f"need one for agent {max(ids)}")
        hosts = [hostport(a) for a in args.host_endpoints.split(",") if a]
        slot = host if args.slot is None else args.slot  # this host's place in the list
        if slot >= len(hosts):
            raise ConfigError(f"--host-endpoints lists {len(hosts)} addresses, "
                              f"need one for host {slot}")
        fds = parse_fds(args.agent_fds, "--agent-fds")  # the launcher's bound sockets
        transports: dict[int, Any] = {}
        try:
            for a in ids:
                transports[a] = udp_endpoint(addrs[a - 1], fds.get(a),
                                             [x for i, x in enumerate(addrs) if i != a - 1])
            channel = udp_endpoint(hosts[slot], args.host_fd,
                                   [x for i, x in enumerate(hosts) if i != slot])
        except Exception:
            for t in transports.values():
                t.close()
            raise
        if args.rejoin is not None:  # inherited before the first process died: what
            for t in [*transports.values(), channel]:  # reached them is not this one's
                t.discard_queued()
        from bridge.transport.udp import stranger_limit

        limit = stranger_limit()
        for t in transports.values():  # a flood from elsewhere: sorted out by the kernel
            # (udp.py); no limit: every stranger's datagram taken, and still counted
            t.limit_strangers(addrs, limit, 1 / scenario.rate_hz)
        io = UdpHostIO(channel, transports)
        io.endpoints = transports  # type: ignore[attr-defined]
        return io
    if scenario.transport == "zenoh":
        from bridge.transport.zenoh_host import ZenohHost

        fields = dict(part.split("=", 1) for part in args.endpoints.split(";") if "=" in part)
        graph = swarm_graph(scenario.swarm)
        config = None
        if args.zenoh_config:
            import json

            from tools.launcher import ZENOH_PASSWORD_ENV

            try:
                config = json.loads(Path(args.zenoh_config).read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"--zenoh-config {args.zenoh_config}: {exc}") from None
            usrpwd = config.get("transport", {}).get("auth", {}).get("usrpwd")
            if usrpwd is not None and ZENOH_PASSWORD_ENV in os.environ:
                usrpwd["password"] = os.environ[ZENOH_PASSWORD_ENV]
        zh = ZenohHost(args.run_id, host, {a: graph.neighbours(a) for a in ids},
                       scenario.swarm.ids,
                       listen=[e for e in fields.get("listen", "").split(",") if e],
                       connect=[e for e in fields.get("connect", "").split(",") if e],
                       lockstep=scenario.clock == "lockstep", config=config,
                       relays=(GCS_SYSID,) if args.gcs else ())
        from bridge.transport.udp import stranger_limit
        from bridge.transport.zenoh_host import agent_budget

        # a flood: bounded per key (zenoh_host.py); MAVGUARD_STRANGERS_PER_TICK=off: none
        signed = scenario.signing.enabled
        if stranger_limit() is not None:
            per_key, strangers = agent_budget(lockstep=scenario.clock == "lockstep",
                                              signed=signed)
            zh.limit_samples(per_key, 1 / scenario.rate_hz, strangers,
                             scenario.signing.key if signed else None)
        return zh
    raise ConfigError(f"unknown transport {scenario.transport!r} (zenoh | udp)")


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if args.rejoin is not None and args.clock == "realtime":
        # a fresh process starts while the swarm flies (its agents at REALTIME_NICE): it
        # imports and builds at their priority, or the start can take longer than the run
        _raise_priority()
    if hasattr(signal, "SIGXFSZ"):  # a file size limit fails the log's writes (EFBIG), it
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # does not kill the UAVs

    from agents.errors import ConfigError
    from tools.agent_ids import parse_ids
    from tools.mesh import udp_audience, zenoh_audience
    from tools.placement import attack_placement
    from tools.scenario import load_scenario, overrides

    scenario = overrides(load_scenario(args.scenario), transport=args.transport, clock=args.clock)
    if (args.id is None) == (args.ids is None):
        raise ConfigError("give exactly one of --id N and --ids LIST")
    ids = [int(args.id)] if args.id is not None else parse_ids(args.ids)
    bad = [a for a in ids if a not in scenario.swarm.ids]
    if bad:
        raise ConfigError(f"agent ids must be in 1..{scenario.swarm.agents}, got {bad[0]}")
    host = ids[0] - 1 if args.host is None else int(args.host)
    if host < 0:
        raise ConfigError(f"--host must be >= 0, got {host}")
    name = f"agent {ids[0]}" if len(ids) == 1 else f"host {host} (agents {args.ids})"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the mesh forms (Zenoh gossip) while this process imports the core and designs monitors
    t_open = time.perf_counter()
    # a restart's fresh process (a standby): its endpoint opens after go, once the
    # launcher saw the first process die (its socket is free then; an inherited one is
    # taken then, what the first process left in it discarded)
    standby = args.rejoin is not None
    io: Any = None if standby else _host_io(scenario, ids, host, args)
    t_core = time.perf_counter()
    recorders: dict[int, Any] = {}
    loops: list[Any] = []
    ticks = 0
    wall_s = 0.0
    try:
        from bridge.clock import make_clock
        from bridge.host import run_host
        from bridge.protocol import monitor_lag_for
        from bridge.provenance import capture_metadata
        from bridge.recorder import Recorder
        from bridge.runtime import AgentLoop, AgentPlan

        place = attack_placement(scenario)
        toml_text = scenario.toml()

        def build(agent_id: int, start_tick: int = 0) -> Any:
            """Agent ``agent_id``'s loop (and its recorder), fresh from ``start_tick``."""
            plan = AgentPlan.from_scenario(scenario, agent_id)
            transport = io.endpoints[agent_id]
            if not args.no_record:
                log = (f"uav-{agent_id}.mcap" if not start_tick
                       else f"uav-{agent_id}.rejoined-{start_tick}.mcap")
                recorders[agent_id] = rec = Recorder(
                    out / log,
                    metadata=capture_metadata(scenario.name, toml_text,
                                              {"run_id": args.run_id, "agent": str(agent_id),
                                               "transport": scenario.transport,
                                               "clock": scenario.clock,
                                               "monitor_lag": str(
                                                   monitor_lag_for(scenario.clock))}))
                rec.on_write_error(
                    lambda why, a=agent_id: print(f"agent {a}: onboard log stopped ({why}); "
                                                  "flying on without it", file=sys.stderr,
                                                  flush=True))
            return AgentLoop(
                plan, transport=transport, clock=make_clock("lockstep", plan.period_ns),
                attacks=place(agent_id), recorder=recorders.get(agent_id),
                audience=(udp_audience(transport, agent_id, args.endpoints,
                                       scenario.swarm.agents)
                          or zenoh_audience(transport)),
                monitor_lag=monitor_lag_for(scenario.clock),
                gcs=_gcs_services(plan, args.run_id) if args.gcs else None,
                start_tick=start_tick)

        def restart(old: Any, tick: int) -> Any:
            """A hosted agent's ``restart`` fault: its log finished, a fresh loop."""
            rec = recorders.pop(old.id, None)
            if rec is not None:
                rec.close()
            fresh = build(old.id, tick)
            fresh.clock, fresh.niceness, fresh.cpu = old.clock, old.niceness, old.cpu
            loops[loops.index(old)] = fresh
            return fresh

        rejoin = args.rejoin
        if rejoin is not None and (len(ids) != 1 or not 0 < rejoin < scenario.ticks):
            raise ConfigError(f"--rejoin needs one agent and a tick of 1..{scenario.ticks - 1}")
        epoch: int | None = None
        # a forked host starts when its command line came (it imported nothing); else at import
        came = prefork.started_at()
        begin, first = (START, "imports") if came is None else (came, "set-up")
        if standby:  # imported: wait for go, then open the endpoint and build
            print(f"{name}: standby {time.perf_counter() - begin:.2f} s after start",
                  file=sys.stderr, flush=True)
            epoch = _go(args, stop)
            if epoch is None:
                return 130 if stop.is_set() else 1
            t_open = time.perf_counter()
            io = _host_io(scenario, ids, host, args)
            t_core = time.perf_counter()
        loops.extend(build(agent_id, rejoin or 0) for agent_id in ids)
        t_peers = time.perf_counter()
        wait_for_peers = getattr(io, "wait_for_peers", None)
        if wait_for_peers is not None:  # zenoh: the mesh is up before we say ready
            missing = wait_for_peers(scenario.swarm.ids, PEER_TIMEOUT_S)
            if missing:
                print(f"{name}: peers {sorted(missing)} not seen after "
                      f"{PEER_TIMEOUT_S:g} s", file=sys.stderr, flush=True)
        now = time.perf_counter()
        print(f"{name}: ready {now - begin:.2f} s after start ({first} "
              f"{t_open - begin:.2f}, transport {t_core - t_open:.2f}, core "
              f"{t_peers - t_core:.2f}, peers {now - t_peers:.2f})", file=sys.stderr, flush=True)
        gc.collect()
        gc.freeze()  # the cores' design matrices never become garbage: keep GC passes short
        if not standby:  # (a standby had its go before it opened the endpoint)
            epoch = _go(args, stop)
        if epoch is None:
            return 130 if stop.is_set() else 1
        period_ns = loops[0].plan.period_ns
        if rejoin is not None and scenario.clock == "realtime":
            # a realtime rejoin starts at the first tick still ahead (the start took longer)
            rejoin = max(rejoin, (time.time_ns() - epoch) // period_ns + 1)
            if rejoin >= scenario.ticks:  # a planned fault still: no summary, no failure
                print(f"{name}: started too late to rejoin before the run ended",
                      file=sys.stderr, flush=True)
                loops.clear()
                child_protocol.say_done(0)
                return 0
            (fresh,) = loops
            fresh.start_tick = fresh.now_tick = fresh.core.tick = rejoin
            fresh.ticks_done = rejoin - 1
        clock = make_clock(scenario.clock, period_ns, epoch)
        niceness = cpu = None
        if scenario.clock == "realtime":
            niceness = _raise_priority()
        elif not os.environ.get("MAVGUARD_NO_PIN"):  # lockstep
            cpu = _pin_to_core(host if args.slot is None else args.slot)
        for loop in loops:
            loop.clock = clock
            loop.niceness, loop.cpu, loop.forked = niceness, cpu, came is not None
        recipients = ({a: tuple(sorted(io.endpoints[a].neighbours)) for a in ids}
                      if scenario.transport == "zenoh" else None)
        profile_dir = os.environ.get("MAVGUARD_PROFILE")
        profiler = None
        if profile_dir:  # a developer's view of where a host's run phase goes
            import cProfile

            profiler = cProfile.Profile()
            profiler.enable()
        started = time.perf_counter()
        ticks = run_host(loops, io, host=host,
                         key=scenario.signing.key if scenario.signing.enabled else b"",
                         recipients=recipients, faults=scenario.faults,
                         restart=restart, start=rejoin or 0, stop=stop,
                         progress=child_protocol.say_tick,
                         progress_every=scenario.rate_hz,
                         alive=None if args.no_handshake else child_protocol.stdin_open)
        wall_s = time.perf_counter() - started
        if profiler is not None:
            profiler.disable()
            os.makedirs(profile_dir or ".", exist_ok=True)
            profiler.dump_stats(os.path.join(profile_dir or ".", f"host-{host}.prof"))
    finally:
        from bridge.summary import pss_mb

        pss = pss_mb()  # once for the host (the other hosts still up: their shares as flown)
        for loop in loops:
            loop.pss_mb = pss
        summaries = [loop.summary(wall_time_s=wall_s) for loop in loops]
        for rec in recorders.values():
            rec.close()
        for loop in loops:
            loop.transport.close()
        if io is not None:
            io.close()
        if summaries:
            from bridge.summary import write_summary

            for loop, summary in zip(loops, summaries, strict=True):
                summary["transport"] = scenario.transport
                summary["clock"] = scenario.clock
                summary["host"] = host
                rec = recorders.get(summary["agent"])
                summary["log_error"] = rec.write_error if rec is not None else ""
                # datagrams (udp) or samples (zenoh hosts) from strangers: taken (their
                # frames are in the other counters) and dropped unsplit over the limit
                summary["frames"]["stranger_datagrams"] = getattr(loop.transport,
                                                                  "strangers_taken", 0)
                summary["frames"]["stranger_datagrams_dropped"] = getattr(
                    loop.transport, "strangers_dropped", 0)
                summary["frames"]["udp_kernel_drops"] = getattr(loop.transport,
                                                                "kernel_drops", 0)
                summary["frames"]["zenoh_samples_dropped"] = getattr(loop.transport,
                                                                     "samples_dropped", 0)
                write_summary(out / f"uav-{summary['agent']}.json", summary)
    child_protocol.say_done(ticks)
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


def _pin_to_core(host: int) -> int | None:
    """Lockstep: pin this host process (every thread) to one usable core, round robin
    by host index (one agent per process: by agent id).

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
        core = cores[host % len(cores)]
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
