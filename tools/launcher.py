"""The swarm launcher behind ``mavguard run``: the agent host processes of a run.

:func:`launch` picks the mesh endpoints (UDP: sockets it binds to port 0 and hands to
the host processes, ``pass_fds``, so no port is free between its choice and its use;
for Zenoh a router session in this process as the hub that every agent peer
connects to), gives the run a unique ``run_id`` (parallel runs never share a
key space or a port), starts ``python -m tools.cli agent ...`` per agent,
starts them together (``ready`` / ``go EPOCH`` handshake), shows progress on
a terminal, waits, merges the onboard logs into ``DIR/capture.mcap`` and
writes ``DIR/report.json`` (SPEC §4). A host process that dies mid-run does not end
it (the others fly on; a planned ``restart`` fault of an agent alone in its process is
a process death too, after which the launcher starts its fresh process, ``mavguard
agent --rejoin TICK``, started with the others as a standby that imports and waits, and
hands it the run's epoch once the first one is dead). On Ctrl-C every child it started
is stopped by PID (SIGTERM, then SIGKILL after a grace period) and what exists is still
merged and reported.

Its parts live by job: :mod:`tools.placement` (which attack stage sits where),
:mod:`tools.mesh` (endpoints, packing, several launchers, the ground-station relay),
:mod:`tools.run_report` (summaries, the capture merge, ``report.json``); this module
starts, watches and stops the processes (the parent side of the ``mavguard agent``
line protocol, whose child side is :mod:`tools.commands.agent`).
"""

from __future__ import annotations

import contextlib
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from agents.errors import ConfigError
from bridge.live_merge import LiveMerge
from tools import child_protocol, prefork
from tools.agent_ids import format_ids
from tools.mesh import (
    CLOCK_BOUND_MS,
    GcsRelay,
    Join,
    host_log_name,
    join_mesh,
    open_mesh,
    packing,
)
from tools.placement import attack_placement
from tools.run_report import (
    build_report,
    merge_capture,
    merge_metadata,
    print_summary,
    read_summaries,
    relay_counts,
    run_warnings,
    scene_config_of,
    write_report,
)
from tools.scenario import Scenario

if TYPE_CHECKING:  # the launcher itself never loads the agent core
    pass

STARTUP_TIMEOUT_S = 30.0
STARTUP_PER_AGENT_S = 2.0
"""Start-up allowance: 30 s plus 2 s per agent (agents import and design on shared cores)."""
GRACE_S = 3.0
GCS_SYSID = 255


def run_inprocess(scenario: Scenario, out_dir: str | Path | None = None, *,
                  late: float = 0.0, late_seed: int = 0,
                  monitor_lag: int | None = None) -> dict[int, dict[str, Any]]:
    """The whole swarm in this process over the memory transport (lockstep), with attacks.

    ``late`` > 0 emulates realtime deadline misses deterministically: each (receiver,
    sender, tick) delivery comes a tick late with that probability (:func:`late_table`,
    seeded by ``late_seed``), and the monitors run with ``monitor_lag`` (default: the
    realtime lag with late deliveries, else 0).
    """
    from bridge.inprocess import run_swarm_inprocess
    from bridge.protocol import REALTIME_MONITOR_LAG
    from bridge.replay_agent import design_all

    # the agents' designs computed together into the memo their Supervisors read
    design_all(scenario, range(1, scenario.swarm.agents + 1))
    if monitor_lag is None:
        monitor_lag = REALTIME_MONITOR_LAG if late > 0 else 0
    is_late = None
    if late > 0:
        table = late_table(scenario.swarm.agents, scenario.ticks, late, late_seed)

        def is_late(receiver: int, sender: int, tick: int) -> bool:
            return bool(table[receiver, sender, tick])

    return run_swarm_inprocess(scenario, attacks=attack_placement(scenario), out_dir=out_dir,
                               late=is_late, monitor_lag=monitor_lag)


def late_table(n_agents: int, ticks: int, rate: float, seed: int) -> Any:
    """(receiver, sender, tick) -> late, a numpy bool array, ids 1-based (index 0 unused)."""
    import numpy as np

    rng = np.random.default_rng([seed, int(rate * 1e6)])
    return rng.random((n_agents + 1, n_agents + 1, ticks)) < rate


STALE_OUTPUTS = ("uav-*.json", "uav-*.mcap", "summary.md", "formation_xy.png", "x_error.png",
                 "residuals_uav*.png", "capture.mcap.part")
"""What an earlier run (or ``mavguard report``) left in an out dir that a new run makes
stale; ``capture.mcap`` too when the new run records none (else it is replaced)."""


def prepare_out_dir(out: Path, scenario: Scenario, record: bool) -> Path:
    """Create ``out`` and ``out/logs``, remove what an earlier run left there
    (:data:`STALE_OUTPUTS`) and write the scenario the agents read; its path.

    Raises
    ------
    ConfigError
        When ``out`` cannot be created or written (a file of that name, no permission).
    """
    from tools.outdir import unwritable, writable_dir

    writable_dir(out)
    try:
        (out / "logs").mkdir(exist_ok=True)
        stale = [p for pattern in STALE_OUTPUTS for p in out.glob(pattern)]
        if not record:
            stale += [p for p in (out / "capture.mcap",) if p.exists()]
        for path in stale:
            path.unlink()
        scenario_file = out / "scenario.toml"
        scenario_file.write_text(scenario.toml())  # the agents read exactly this scenario
    except OSError as exc:  # a stale file that cannot be removed, say
        raise unwritable(out, exc) from None
    return scenario_file


# --------------------------------------------------------------------------- the run


@dataclass
class _Child:
    agent_ids: tuple[int, ...]
    proc: subprocess.Popen[bytes] | prefork.Forked
    log: IO[bytes]
    buf: bytes = b""
    ready: bool = False
    tick: int = 0
    done: bool = False
    returncode: int | None = None
    started: bool = False
    """It was sent ``go``."""
    rejoin: int | None = None
    """The tick a restarted agent's fresh process starts at (a ``restart`` fault)."""
    wanted: bool = True
    """False for a restarted agent's fresh process until its first one died (a standby:
    it has imported and waits for ``go``; stopped at the end if never wanted)."""
    host: int = 0

    @property
    def name(self) -> str:
        """``agent N`` (one agent) or ``host of agents A-B``, for messages."""
        ids = self.agent_ids
        return f"agent {ids[0]}" if len(ids) == 1 else f"host of agents {format_ids(ids)}"

    @property
    def log_name(self) -> str:
        return f"logs/{host_log_name(self.agent_ids)}"


@dataclass
class LaunchResult:
    """What :func:`launch` did: exit status, report written, output directory."""

    status: int
    report: dict[str, Any]
    out_dir: Path
    problems: list[str] = field(default_factory=list)


def default_out_dir(scenario: Scenario) -> Path:
    return Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"


PACKAGES = ("agents", "bridge", "attacks", "tools")


def precompile_project() -> bool:
    """Write the bytecode of mavguard's own modules once, when imports will not.

    With ``PYTHONDONTWRITEBYTECODE`` set (some environments set it globally) and an
    editable install, every agent process would compile the project again at start-up
    (the generated dialect alone is 17 000 lines: ~0.4 s per agent). ``compileall``
    writes the caches regardless and is a no-op once they are fresh. Returns True when
    it ran; a read-only tree is left as it is.
    """
    if not sys.dont_write_bytecode:
        return False  # imports write their own caches
    import compileall

    root = Path(__file__).resolve().parent.parent
    for name in PACKAGES:
        if (root / name).is_dir():
            try:
                compileall.compile_dir(str(root / name), quiet=2)
            except OSError:
                pass
    return True


def launch(scenario: Scenario, out_dir: str | Path | None = None, *,
           gcs: str | None = None, quiet: bool = False, record: bool = True,
           stream: IO[str] | None = None,
           agents_per_process: int | str = "auto", foxglove: str | None = None,
           scene: bool = True, join: Join | None = None, fork: bool = False) -> LaunchResult:
    """Run ``scenario`` in agent host processes (:func:`packing` of
    ``agents_per_process``: 1 is one process per agent); see the module docstring.
    ``fork``: fork the hosts from this process when it may (:mod:`tools.prefork`: one
    OS thread), else start each as a fresh ``python -m tools.cli agent``.

    Once the run ends (completed, failed or interrupted), a Ctrl-C or SIGTERM does not
    stop the winding up (agents stopped, capture finished, report written): the first
    is acknowledged on ``stream``, the next abandons it (the agents still running are
    killed, by PID, and KeyboardInterrupt propagates).

    Returns
    -------
    LaunchResult
        ``status`` 0 for a completed run, 130 after Ctrl-C, 1 when an agent failed.
    """
    stream = stream or sys.stderr
    end = _EndPhase(stream, record)
    try:
        return _launch(scenario, out_dir, gcs=gcs, quiet=quiet, record=record, stream=stream,
                       end=end, agents_per_process=agents_per_process,
                       foxglove=foxglove, scene=scene, join=join, fork=fork)  # fmt: skip
    except KeyboardInterrupt:
        if end.active:  # abandoned while winding up: leave no agent behind
            _kill_children(end.children)
        raise
    finally:
        end.close()


def _launch(scenario: Scenario, out_dir: str | Path | None, *, gcs: str | None, quiet: bool,
            record: bool, stream: IO[str], end: _EndPhase,
            agents_per_process: int | str = "auto", foxglove: str | None = None,
            scene: bool = True, join: Join | None = None, fork: bool = False) -> LaunchResult:
    mine = tuple(scenario.swarm.ids) if join is None else join.only
    if join is not None:
        if scenario.transport != "zenoh":
            raise ConfigError("--only/--connect join launchers over Zenoh routers: "
                              "use --transport zenoh")
        bad = [i for i in mine if i not in scenario.swarm.ids]
        if bad or not mine:
            raise ConfigError(f"--only must name agents of 1..{scenario.swarm.agents}"
                              + (f", got {bad[0]}" if bad else ""))
        if gcs or foxglove is not None:
            raise ConfigError("--gcs and --foxglove are not available with --only")
    groups = packing(mine, agents_per_process)  # a bad value fails before any file
    from bridge.transport.udp import stranger_limit

    stranger_limit()  # the agents' environment too
    gcs_addr = None
    if gcs:
        from bridge.udp_uri import resolve_udp

        gcs_addr = resolve_udp(gcs, "--gcs", socket.AF_INET)[1]  # the relay's socket is IPv4
    restarts: dict[int, list[int]] = {}
    """Agent -> the rejoin ticks of its restart faults, in order."""
    for f in sorted(scenario.faults, key=lambda f: f.at_s):
        if f.kind == "restart":
            restarts.setdefault(f.agent, []).append(f.end_tick(scenario.rate_hz))
    # the hosts forked before any thread (Foxglove) or transport opens (tools.prefork), the
    # standbys of restarts too; the monitors' designs first, so that every fork inherits
    # them (one solve or cache load a run instead of one a host)
    started = time.perf_counter()  # start-up: from here (the designs, the forks) to go
    waiting: list[prefork.Spare] = []
    if fork and prefork.can_fork():
        from bridge.replay_agent import design_all

        design_all(scenario, mine)
        waiting = prefork.spares(len(groups) + sum(
            1 for ids in groups if len(ids) == 1 and ids[0] in restarts))
    try:  # (the spares, if it fails before their hosts start: discarded)
        fox = None
        if foxglove is not None:  # the server is up (or its port refused) before any agent
            from tools.foxglove_live import FoxgloveLive, parse_hostport

            fox = FoxgloveLive(*parse_hostport(foxglove or None), scenario)
            if not quiet:
                stream.write(f"{scenario.name}: Foxglove at {fox.url}\n")
                stream.flush()
        # absolute: the agents run in the project's directory, not in the caller's
        out = (Path(out_dir) if out_dir is not None else default_out_dir(scenario)).absolute()
        scenario_file = prepare_out_dir(out, scenario, record)
        precompile_project()
        run_id = f"{scenario.name}-{uuid.uuid4().hex[:12]}" if join is None else join.run_id
        n = scenario.swarm.agents
        show = (not quiet) and stream.isatty()
        children: list[_Child] = end.children
        problems: list[str] = []
        timing: dict[str, float] = {}
        faults: list[dict[str, Any]] = []
        planned_crashes = {f.agent for f in scenario.faults if f.kind == "crash"}
        planned_deaths: dict[int, dict[str, Any]] = {}
        """Agents whose planned crash the launcher saw as a process death: agent -> what it saw."""
        planned_exits: list[_Child] = []
        """The processes that died of a planned crash or restart (not a problem of the run)."""
        status = 0
        timing["processes"] = len(groups)
        relayed = gcs_addr is not None or fox is not None
        rdv = None
        launcher_info: dict[str, Any] | None = None
        if join is None:
            mesh = open_mesh(scenario.transport, n, run_id, relayed, len(groups))
        else:
            mesh, rdv = join_mesh(scenario, join, out, stream, quiet)
            launcher_info = {"only": list(mine), "run_id": run_id}
        relay = GcsRelay(mesh.gcs_endpoint, gcs_addr, fox) if relayed else None
    except BaseException:
        for spare in waiting:
            spare.discard()
        raise
    sel = selectors.DefaultSelector()
    live: LiveMerge | None = None
    try:
        if rdv is not None:  # every agent of the swarm has a launcher, with this scenario
            launchers = rdv.wait_for_all(scenario.swarm.ids, join.wait_s)  # type: ignore[union-attr]
            launcher_info["launchers"] = [format_ids(ids) for ids in sorted(launchers)]  # type: ignore[index]
            if rdv.leader:
                rdv.serve_clock()
        def start_child(host: int, ids: tuple[int, ...], rejoin: int | None = None) -> _Child:
            cmd = [sys.executable, "-m", "tools.cli", "agent", "--scenario", str(scenario_file),
                   "--ids", format_ids(ids), "--host", str(ids[0] - 1), "--slot", str(host),
                   "--out", str(out),
                   "--transport", scenario.transport, "--clock", scenario.clock,
                   "--run-id", run_id, "--endpoints", mesh.agent_endpoints[ids[0]],
                   "--host-endpoints", mesh.host_endpoints]
            if mesh.zenoh_config is not None:
                cmd += ["--zenoh-config", str(mesh.zenoh_config)]
            if not record:
                cmd.append("--no-record")
            if gcs_addr is not None:
                cmd.append("--gcs")
            inherit, fds = mesh.handover(ids, host)
            cmd += inherit
            name = host_log_name(ids)
            if rejoin is not None:
                cmd += ["--rejoin", str(rejoin)]
                name = name.replace(".log", f".rejoined-{rejoin}.log")
            log = open(out / "logs" / name, "wb")  # noqa: SIM115
            proc = prefork.start(waiting.pop(0) if waiting else None, cmd,
                                 env=_child_env(join.auth if join is not None else None),
                                 cwd=_project_root(), stderr=log, pass_fds=fds)
            child = _Child(ids, proc, log, rejoin=rejoin, host=host)
            children.append(child)
            os.set_blocking(proc.stdout.fileno(), False)  # type: ignore[union-attr]
            sel.register(proc.stdout, selectors.EVENT_READ, child)  # type: ignore[arg-type]
            return child

        def go(child: _Child) -> None:
            assert child.proc.stdin is not None
            child.proc.stdin.write(child_protocol.go_line(epoch))
            child.proc.stdin.flush()
            child.started = True

        standbys: dict[tuple[int, int], _Child] = {}
        """(agent, rejoin tick) -> the fresh process of that restart, waiting for ``go``."""

        def standby(host: int, ids: tuple[int, ...], rejoin: int) -> None:
            child = start_child(host, ids, rejoin)
            child.wanted = False
            standbys[ids[0], rejoin] = child

        for host, ids in enumerate(groups):
            start_child(host, ids)
        for host, ids in enumerate(groups):  # a restart of an agent alone in its process
            if len(ids) == 1 and ids[0] in restarts:
                standby(host, ids, restarts[ids[0]][0])
            else:  # handed over for good: the host's death closes them
                mesh.release(ids, host)
        # (a restarted agent's sockets stay held here too, for its later fresh processes)

        def read_child(child: _Child) -> bool:
            """Take what the child printed; False at end of its output."""
            try:
                chunk = os.read(child.proc.stdout.fileno(), 65536)  # type: ignore[union-attr]
            except BlockingIOError:
                return True
            except (OSError, ValueError):
                chunk = b""
            if not chunk:
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(child.proc.stdout)  # type: ignore[arg-type]
                return False
            child.buf += chunk
            *lines, child.buf = child.buf.split(b"\n")
            for line in lines:
                got = child_protocol.parse(line)
                if got is None:
                    continue
                if got.kind == child_protocol.READY:
                    child.ready = True
                    continue
                child.done = child.done or got.kind == child_protocol.DONE
                if got.tick is not None:
                    child.tick = got.tick
            return True

        def pump(timeout: float) -> None:
            if not sel.get_map():  # every child's output has ended: only their exits to see
                time.sleep(min(timeout, EXIT_POLL_S))  # (a select on nothing sleeps it all)
                return
            for key, _ in sel.select(timeout):
                read_child(key.data)

        def check_exits() -> list[_Child]:
            """Children that exited since the last call without finishing their run."""
            dead = []
            for c in children:
                if c.returncode is None and c.proc.poll() is not None:
                    for _ in range(1000):  # its last lines ("done") are still in the pipe
                        if not read_child(c):
                            break
                    c.returncode = c.proc.returncode
                    if c.returncode != 0 or not c.done:
                        dead.append(c)
            return dead

        # capture.mcap merged while the agents fly (a restarted agent's fresh log is not
        # known yet: at the end); the scene's set-up (its imports, ~30 ms) while the
        # children start, not between their ready and their go
        live_merge = record and not restarts
        scene_cfg = scene_config_of(scenario) if live_merge and scene else None
        if show:
            stream.write(f"{scenario.name}: starting {n} agents in {len(groups)} processes "
                         f"({scenario.transport}, {scenario.clock}) ...")
            stream.flush()
        deadline = time.monotonic() + STARTUP_TIMEOUT_S + STARTUP_PER_AGENT_S * n
        while not all(c.ready for c in children):
            pump(0.05)
            failed = check_exits()
            if failed:
                raise _AgentFailed(failed)
            if time.monotonic() > deadline:
                raise _AgentFailed([c for c in children if not c.ready], "did not start")
        timing["startup_s"] = time.perf_counter() - started
        if rdv is None:
            epoch = time.time_ns() + (200_000_000 if scenario.clock == "realtime" else 0)
        else:  # the leader's epoch, on this machine's clock
            offset = None if rdv.leader else rdv.measure_clock()
            epoch = rdv.start(len(launcher_info["launchers"]),  # type: ignore[index]
                              scenario.clock == "realtime", join.wait_s)  # type: ignore[union-attr]
            if offset is not None:
                epoch -= round(offset.offset_ms * 1e6)
                launcher_info.update(clock_offset_ms=round(offset.offset_ms, 3),  # type: ignore[union-attr]
                                     clock_rtt_ms=round(offset.rtt_ms, 3))
                if offset.rtt_ms / 2 > CLOCK_BOUND_MS:
                    problems.append(f"clock offset to the leading launcher known only to "
                                    f"{offset.rtt_ms / 2:.1f} ms")
            launcher_info["leader"] = rdv.leader  # type: ignore[index]
            if offset is None and rdv.leader:  # the reference clock of the run
                launcher_info.update(clock_offset_ms=0.0, clock_rtt_ms=0.0)  # type: ignore[union-attr]
            timing["startup_s"] = time.perf_counter() - started
        if live_merge:  # on the CPU the agents leave idle
            live = LiveMerge([out / f"uav-{i}.mcap" for i in mine],
                             out / "capture.mcap", metadata=lambda: merge_metadata(scenario),
                             scene=scene_cfg)
        for c in children:
            if c.wanted:
                go(c)
        total = scenario.ticks
        last_shown = -1
        while not all(c.returncode is not None or not c.wanted for c in children):
            pump(0.1)
            for c in check_exits():  # a host died mid-run: the others fly on
                fault = _death_fault(c, scenario, epoch)
                ids = c.agent_ids
                # a restart fault of an agent alone in its process: it killed itself
                rejoin = next((t for t in restarts.get(ids[0], ()) if t > (c.rejoin or 0)),
                              None) if len(ids) == 1 and c.returncode == -signal.SIGKILL else None
                if set(ids) <= planned_crashes or rejoin is not None:  # a planned death
                    planned_deaths.update(dict.fromkeys(ids, fault))
                    planned_exits.append(c)
                    if rejoin is not None:  # its fresh process flies (go below)
                        fresh = standbys.pop((ids[0], rejoin), None)
                        if fresh is None:
                            fresh = start_child(c.host, ids, rejoin)
                        fresh.wanted = True
                        later = [t for t in restarts[ids[0]] if t > rejoin]
                        if later:  # the next restart's fresh process
                            standby(c.host, ids, later[0])
                else:
                    problems.extend(_AgentFailed([c]).describe())
                    faults.append(fault)
            for c in children:
                if c.ready and c.wanted and not c.started and c.returncode is None:
                    go(c)
            if show:
                flying = [c.tick for c in children
                          if c.wanted and (c.returncode is None or c.done)]
                done = min(flying) if flying else 0
                if done != last_shown:
                    last_shown = done
                    pct = 100 * done // max(total, 1)
                    # \x1b[K: clear the rest of the longer "starting ..." line (a terminal)
                    stream.write(f"\r{scenario.name}: tick {done}/{total} ({pct}%)\x1b[K")
                    stream.flush()
        if show:
            stream.write("\n")
        timing["run_s"] = time.perf_counter() - started - timing["startup_s"]
    except KeyboardInterrupt as exc:
        status = 130
        problems.append("terminated (SIGTERM)" if isinstance(exc, Terminated)
                        else "interrupted (Ctrl-C)")  # fmt: skip
    except _AgentFailed as exc:
        status = 1
        problems.extend(exc.describe())
    finally:
        for spare in waiting:  # forks not needed (a host that failed to start)
            spare.discard()
        end.begin(None if status != 130 else
                  f"stopping the agents, finishing {out}/capture.mcap and report.json" if record
                  else f"stopping the agents, writing {out}/report.json")  # fmt: skip
        _stop_children(children)
        if live is not None:
            live.signal_ended()  # every agent is gone: what their logs hold now is all
        sel.close()
        if relay is not None:
            relay.close()
        if fox is not None:
            fox.close()
        if rdv is not None:
            rdv.close()
        mesh.close()
        for c in children:
            c.log.close()
            with contextlib.suppress(OSError):
                if c.proc.stdin is not None:
                    c.proc.stdin.close()
                if c.proc.stdout is not None:
                    c.proc.stdout.close()
    wall = time.perf_counter() - started
    died = {a for f in faults for a in f["agents"]} | set(planned_deaths)
    for c in children:
        if (c.returncode not in (0, None) and status == 0 and c.wanted
                and c not in planned_exits):
            status = 1
            if not died & set(c.agent_ids):
                problems.append(f"{c.name} exited with status {c.returncode}")
    # the planned faults, with what the launcher saw of those that were process deaths
    for spec in scenario.faults:
        row = {"kind": spec.kind, "agents": [spec.agent], "planned": True, "at_s": spec.at_s,
               "duration_s": spec.duration_s if spec.kind != "crash" else None,
               "noticed_s": None}
        seen = planned_deaths.get(spec.agent)
        if seen is not None:
            row.update(status=seen["status"], noticed_s=seen["noticed_s"])
        faults.append(row)
    summaries = read_summaries(out, mine)
    for agent in restarts:
        if agent in planned_deaths and agent not in summaries and status != 130:
            problems.append(f"agent {agent} did not rejoin after its restart (its fresh "
                            f"process was not ready before the run ended)")
    missing = [i for i in mine if i not in summaries and i not in died]
    if missing:
        problems.append(f"no summary from agent(s) {', '.join(map(str, missing))}")
        if status == 0:
            status = 1
    for i, summary in sorted(summaries.items()):
        if summary.get("log_error"):
            problems.append(f"agent {i}'s onboard log stopped ({summary['log_error']}): the "
                            "capture lacks what it recorded after that; the agent flew on")
    # complete: not interrupted, and every agent that did not die ran every tick
    complete = status != 130 and not missing and all(
        s.get("ticks") == scenario.ticks or s.get("crashed_tick") is not None
        for s in summaries.values())
    merge_started = time.perf_counter()
    capture = merge_capture(out, scenario, problems, live, scene) if record else None
    timing["merge_s"] = time.perf_counter() - merge_started
    report = build_report(scenario, summaries, wall_time_s=wall, run_id=run_id,
                          complete=complete, problems=problems,
                          capture=capture, gcs=relay_counts(relay), faults=faults)
    report["timing"] = {k: round(v, 3) for k, v in timing.items()}
    if launcher_info is not None:
        report["launcher"] = launcher_info
    for warning in run_warnings(scenario, report):
        report["problems"].append(warning)
        problems.append(warning)
    write_report(out / "report.json", report)
    if not quiet:
        print_summary(report, out, stream)
    return LaunchResult(status, report, out, problems)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised by ``mavguard run``'s handler: the same clean stop as Ctrl-C."""


class _EndPhase:
    """The winding up of a run (:func:`launch`): SIGINT and SIGTERM deferred.

    A user who pressed Ctrl-C and sees the launcher still busy (stopping the agents takes
    up to ``GRACE_S``) tends to press it again; that used to abort the capture's last
    copy and the report. Now the first such signal is acknowledged and the work goes on;
    the next raises KeyboardInterrupt. Handlers are only changed in the main thread (a
    launch from another thread keeps Python's default behaviour).
    """

    def __init__(self, stream: IO[str], record: bool) -> None:
        self.stream = stream
        self.record = record
        self.children: list[_Child] = []
        self.active = False
        self._signals = 0
        self._saved: dict[int, Any] = {}

    def begin(self, interrupted: str | None) -> None:
        """The run is over; ``interrupted``: what is done now, when it was interrupted."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._saved[sig] = signal.signal(sig, self._on_signal)
        self.active = True
        if interrupted is not None:
            self._say(f"interrupted: {interrupted}")

    def _on_signal(self, signum: int, frame: object) -> None:
        self._signals += 1
        if self._signals > 1:
            raise KeyboardInterrupt
        self._say("still finishing the capture and report.json; interrupt once more to "
                  "abandon them (`mavguard merge DIR` rebuilds the capture from the onboard "
                  "logs)" if self.record else "still writing report.json; interrupt once "
                  "more to abandon it")

    def _say(self, text: str) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.stream.write(f"mavguard: {text}\n")
            self.stream.flush()

    def close(self) -> None:
        """Restore the handlers that :meth:`begin` replaced."""
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved.clear()
        self.active = False


class _AgentFailed(Exception):
    def __init__(self, children: Sequence[_Child], what: str = "") -> None:
        super().__init__(what)
        self.children = list(children)
        self.what = what

    def describe(self) -> list[str]:
        out = []
        for c in self.children:
            code = c.proc.poll()
            why = self.what or (f"exited with status {code}" if code is not None else "failed")
            out.append(f"{c.name} {why} (log: {c.log_name})")
        return out


def _death_fault(child: _Child, scenario: Scenario, epoch_ns: int) -> dict[str, Any]:
    """A ``report.json`` fault for a host process that exited mid-run (completed by
    :func:`tools.run_report.build_report` with who saw, named and removed its agents)."""
    code = child.proc.poll()
    fault: dict[str, Any] = {"kind": "crash" if code is not None and code < 0 else "exit",
                             "agents": list(child.agent_ids), "planned": False,
                             "status": code, "at_s": None}
    if scenario.clock == "realtime":  # scenario time of the launcher's noticing it
        fault["noticed_s"] = round(max(0, time.time_ns() - epoch_ns) / 1e9, 3)
    else:  # lockstep: the last whole second of scenario time the host reported
        fault["noticed_s"] = child.tick / scenario.rate_hz
    return fault


def _kill_children(children: Sequence[_Child]) -> None:
    """SIGKILL every child still running (by PID), without waiting."""
    for c in children:
        if c.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                c.proc.kill()


EXIT_POLL_S = 0.002
"""How often the launcher looks for its children's exits once all their output has ended
(a child closes its output an instant before it exits: waiting out the 0.1 s progress poll
cost a `hexagon` run up to 0.12 s)."""


def _stop_children(children: Sequence[_Child]) -> None:
    """SIGTERM every child still running (by PID), SIGKILL after the grace period."""
    alive = [c for c in children if c.proc.poll() is None]
    for c in alive:
        with contextlib.suppress(ProcessLookupError):
            c.proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + GRACE_S
    for c in alive:
        remaining = max(0.0, end - time.monotonic())
        try:
            c.proc.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                c.proc.kill()
            c.proc.wait(timeout=5.0)
    for c in children:
        if c.returncode is None:
            c.returncode = c.proc.poll()


def _project_root() -> str:
    return str(Path(__file__).resolve().parent.parent)


ZENOH_PASSWORD_ENV = "MAVGUARD_ZENOH_PASSWORD"
"""How a launcher hands its hosts the Zenoh password (never on a command line or on disk)."""


def _child_env(auth: Any = None) -> dict[str, str]:
    env = dict(os.environ)
    if auth is not None and auth.password is not None:
        env[ZENOH_PASSWORD_ENV] = auth.password
    root = _project_root()
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    prefork.one_blas_thread(env)
    return env
