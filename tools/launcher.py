"""The swarm launcher behind ``mavguard run``: one OS process per UAV.

:func:`launch` picks the mesh endpoints (free UDP ports by binding port 0;
for Zenoh a router session in this process as the hub that every agent peer
connects to), gives the run a unique ``run_id`` (parallel runs never share a
key space or a port), starts ``python -m tools.cli agent ...`` per agent,
starts them together (``ready`` / ``go EPOCH`` handshake), shows progress on
a terminal, waits, merges the onboard logs into ``DIR/capture.mcap`` and
writes ``DIR/report.json`` (SPEC §4). On Ctrl-C or a crashed agent every child
it started is stopped by PID (SIGTERM, then SIGKILL after a grace period) and
what exists is still merged and reported.

It also holds the two pieces the agent process and the in-process runner
share: :func:`attack_placement` (which stage sits on which chain of which
agent) and :func:`open_agent_transport`.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from agents.errors import ConfigError
from bridge.live_merge import LiveMerge
from tools.scenario import Scenario

if TYPE_CHECKING:  # the launcher itself never loads the agent core
    from bridge.runtime import AgentAttacks

STARTUP_TIMEOUT_S = 30.0
STARTUP_PER_AGENT_S = 2.0
"""Start-up allowance: 30 s plus 2 s per agent (agents import and design on shared cores)."""
GRACE_S = 3.0
GCS_SYSID = 255


# --------------------------------------------------------------------------- attacks


def _stage_seed(scenario_seed: int, index: int, agent_id: int) -> int:
    return (scenario_seed * 1_000_003 + index * 7919 + agent_id) & 0x7FFFFFFF


def attack_placement(scenario: Scenario) -> Callable[[int], AgentAttacks]:
    """``agent_id -> AgentAttacks``: where each attack of the scenario sits.

    * ``via = "outbound"`` (bias, noise, replay, delay/drop outbound) and
      ``"mesh"`` (spoof: the injector observes the target's broadcast and
      adds forged frames to the mesh) — the target's outbound chain;
    * ``node`` via ``"inbound"`` — the target's inbound chain (compromised receiver);
    * delay/drop with ``direction = "inbound"`` — the inbound chain of every
      other agent, filtering the target's frames (one seeded stage per receiver);
    * ``node`` via ``"emulator"`` — the target's emulator disturbance.
    """
    specs = scenario.attacks

    def place(agent_id: int) -> AgentAttacks:
        from bridge.runtime import AgentAttacks

        if not specs:
            return AgentAttacks()
        from attacks.base import build_stage
        from attacks.node import disturbance_for

        outbound: list[Any] = []
        inbound: list[Any] = []
        emulator = []
        for index, spec in enumerate(specs):
            def stage(spec: Any = spec, index: int = index) -> Any:
                return build_stage(spec, signing=scenario.signing, rate_hz=scenario.rate_hz,
                                   seed=_stage_seed(scenario.seed, index, agent_id))

            mine = spec.target == agent_id
            if spec.kind == "node" and spec.via == "emulator":
                if mine:
                    emulator.append(spec)
            elif spec.kind == "node":
                if mine:
                    inbound.append(stage())
            elif spec.via == "inbound":
                if not mine:
                    inbound.append(stage())
            elif mine:
                outbound.append(stage())
        axes = scenario.swarm.axes
        disturbance = None
        if emulator:
            import numpy as np

            def disturbance(t_ns: int) -> Any:
                parts = [d for s in emulator if (d := disturbance_for(s, t_ns, axes)) is not None]
                return np.sum(parts, axis=0) if parts else None

        return AgentAttacks(outbound=outbound, inbound=inbound, disturbance=disturbance,
                            emulator_specs=tuple(emulator))

    return place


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
    from bridge.replay import design_all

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


# --------------------------------------------------------------------------- transports


def free_udp_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct UDP ports that were free a moment ago (bind port 0)."""
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def open_agent_transport(kind: str, agent_id: int, run_id: str, endpoints: str,
                         neighbours: Sequence[int] | None = None) -> Any:
    """The transport of one agent process from the launcher's ``--endpoints`` string.

    udp: ``HOST:PORT,HOST:PORT,...`` — entry ``agent_id - 1`` is this agent's
    bind address, every other entry a peer. zenoh: ``listen=EP;connect=EP,EP``;
    with ``neighbours`` (realtime) it subscribes to those agents' frames only, plus
    everybody's swarm-wide ones.
    """
    if kind == "udp":
        from bridge.transport.udp import UdpTransport

        addrs = [hostport(a) for a in endpoints.split(",") if a]
        if len(addrs) < agent_id:
            raise ConfigError(f"--endpoints lists {len(addrs)} addresses, "
                              f"need one for agent {agent_id}")
        bind = addrs[agent_id - 1]
        peers = [a for i, a in enumerate(addrs) if i != agent_id - 1]
        return UdpTransport(bind=bind, peers=peers)
    if kind == "zenoh":
        from bridge.transport.zenoh import ZenohTransport

        fields = dict(part.split("=", 1) for part in endpoints.split(";") if "=" in part)
        listen = [e for e in fields.get("listen", "").split(",") if e]
        connect = [e for e in fields.get("connect", "").split(",") if e]
        return ZenohTransport(run_id, agent_id, listen=listen, connect=connect,
                              neighbours=neighbours, also=(GCS_SYSID,))
    raise ConfigError(f"unknown transport {kind!r} (zenoh | udp)")


def zenoh_audience(transport: Any) -> Callable[[Sequence[int], bool], None] | None:
    """For a Zenoh agent with neighbour-only subscriptions: ``(ids, relay) -> None`` that
    puts the next sends on the ``tx`` key (neighbours, relay) or the ``wide`` key (the
    rest: swarm-wide frames only). None otherwise."""
    if getattr(transport, "neighbours", None) is None or not hasattr(transport, "use_wide"):
        return None

    def audience(ids: Sequence[int], relay: bool) -> None:
        transport.use_wide(not relay)

    return audience


def udp_audience(transport: Any, agent_id: int, endpoints: str,
                 agents: int) -> Callable[[Sequence[int], bool], None] | None:
    """For a UDP agent: ``(ids, relay) -> None`` that points the socket at agents ``ids``.

    Entries of ``endpoints`` beyond the swarm (a GCS relay) are added when
    ``relay`` is true. Peer lists are resolved once per distinct request.
    None for other transports (Zenoh fans out by subscription).
    """
    if not hasattr(transport, "set_peers"):
        return None
    addrs = [hostport(a) for a in endpoints.split(",") if a]
    table = {i: addrs[i - 1] for i in range(1, agents + 1) if i <= len(addrs) and i != agent_id}
    extra = addrs[agents:]
    resolved: dict[tuple[tuple[int, ...], bool], tuple[tuple[str, int], ...]] = {}

    def audience(ids: Sequence[int], relay: bool) -> None:
        key = (tuple(ids), bool(relay))
        peers = resolved.get(key)
        if peers is None:
            transport.set_peers([table[i] for i in ids if i in table] + (extra if relay else []))
            peers = resolved[key] = transport.peers
        else:
            transport.use_peers(peers)

    return audience


def hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"bad endpoint {text!r} (want HOST:PORT)")
    return host, int(port)


@dataclass
class _Mesh:
    """Endpoints of one run and what the launcher holds open for it."""

    kind: str
    agent_endpoints: dict[int, str]
    hub: Any = None
    gcs_endpoint: Any = None
    host_endpoints: str = ""
    """udp: every host's barrier socket, in host order (:mod:`bridge.barrier`)."""
    zenoh_config: Path | None = None
    """zenoh with --connect: the hosts' session configuration file."""
    session: Any = None
    """zenoh with --connect: the launcher's own session (the rendezvous)."""

    def close(self) -> None:
        for thing in (self.gcs_endpoint, self.hub, self.session):
            if thing is not None:
                with contextlib.suppress(Exception):
                    thing.close()


def _open_mesh(kind: str, n: int, run_id: str, gcs: bool, hosts: int = 0) -> _Mesh:
    if kind == "udp":
        ports = free_udp_ports(n + (1 if gcs else 0) + hosts)
        host_ports, ports = ports[len(ports) - hosts:], ports[:len(ports) - hosts]
        table = ",".join(f"127.0.0.1:{p}" for p in ports)
        mesh = _Mesh("udp", {i: table for i in range(1, n + 1)},
                     host_endpoints=",".join(f"127.0.0.1:{p}" for p in host_ports))
        if gcs:
            from bridge.transport.udp import UdpTransport

            addrs = [("127.0.0.1", p) for p in ports]
            mesh.gcs_endpoint = UdpTransport(bind=addrs[-1], peers=addrs[:-1])
        return mesh
    if kind == "zenoh":
        from bridge.transport.zenoh import ZenohTransport, open_router

        hub_port = free_tcp_port()
        hub_ep = f"tcp/127.0.0.1:{hub_port}"
        hub = open_router([hub_ep])
        # each agent peer listens on tcp/127.0.0.1:0 (the transport's default) and
        # connects to the hub; gossip then meshes the peers directly
        eps = {i: f"connect={hub_ep}" for i in range(1, n + 1)}
        mesh = _Mesh("zenoh", eps, hub=hub)
        if gcs:
            mesh.gcs_endpoint = ZenohTransport(run_id, GCS_SYSID, listen=[], connect=[hub_ep])
        return mesh
    raise ConfigError(f"unknown transport {kind!r} (zenoh | udp)")


def _join_mesh(scenario: Scenario, join: Join, out: Path, stream: IO[str],
               quiet: bool) -> tuple[_Mesh, Any]:
    """The mesh of a launcher that runs part of a swarm: its hosts are Zenoh clients of
    the routers at ``join.connect``; its own session meets the other launchers."""
    from bridge.transport.zenoh_config import client_config, open_configured
    from tools.rendezvous import Rendezvous, scenario_sha

    conf = client_config(list(join.connect), tls=join.tls, auth=join.auth,
                         connect_timeout_s=5.0)
    on_disk = json.loads(json.dumps(conf))
    usrpwd = on_disk.get("transport", {}).get("auth", {}).get("usrpwd", {})
    usrpwd.pop("password", None)  # the hosts get it in their environment (ZENOH_PASSWORD_ENV)
    path = out / "zenoh-client.json"  # TLS paths and the user, never a password
    path.write_text(json.dumps(on_disk, indent=1))
    try:
        session = open_configured(conf)
    except Exception as exc:  # a refused TLS handshake, no router there
        raise ConfigError(f"cannot join the mesh at {', '.join(join.connect)}: {exc}") from None
    mesh = _Mesh("zenoh", {i: "" for i in join.only}, zenoh_config=path, session=session)
    if not quiet:
        stream.write(f"{scenario.name}: agents {format_ids(join.only)} of run {join.run_id}, "
                     f"waiting up to {join.wait_s:g} s for the other launchers\n")
        stream.flush()
    return mesh, Rendezvous(session, join.run_id, join.only, scenario_sha(scenario.toml()))


# --------------------------------------------------------------------------- GCS relay


class _GcsRelay:
    """Forward every mesh frame to a ground station over UDP and its frames back; the
    barrier's tick markers (``MAVGUARD_TICK``, the mesh's own clockwork) stay on the mesh."""

    def __init__(self, mesh_endpoint: Any, address: tuple[str, int] | None,
                 fox: Any = None) -> None:
        self.mesh = mesh_endpoint
        self.address = address
        self.fox = fox
        """A :class:`tools.foxglove_live.FoxgloveLive` fed every mesh message, or None."""
        self.sock: socket.socket | None = None
        if address is not None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1" if address[0] in ("127.0.0.1", "localhost")
                            else "0.0.0.0", 0))
            self.sock.setblocking(False)
        self.to_gcs = 0
        self.from_gcs = 0
        self.markers_kept = 0
        from bridge.protocol import MSGID_TICK, split_frames

        self._tick_id = MSGID_TICK.to_bytes(3, "little")
        self._split = split_frames
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        fox = self.fox
        while not self._stop.is_set():
            for message in self.mesh.recv(0.02):  # a tick's frames travel together
                if fox is not None:
                    fox.feed_frame(message, time.time_ns())
                if self.sock is None or self.address is None:
                    continue
                frames = self._split(message)
                kept = [f for f in frames if f[7:10] != self._tick_id or f[:1] != b"\xfd"]
                self.markers_kept += len(frames) - len(kept)
                if not kept:
                    continue
                frame = kept[0] if len(kept) == len(frames) == 1 else b"".join(kept)
                with contextlib.suppress(OSError):
                    self.sock.sendto(frame, self.address)
                    self.to_gcs += 1
            while self.sock is not None:
                try:
                    data = self.sock.recv(65535)
                except (BlockingIOError, OSError):
                    break
                self.mesh.send(data)
                self.from_gcs += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self.sock is not None:
            self.sock.close()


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
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    buf: bytes = b""
    ready: bool = False
    tick: int = 0
    done: bool = False
    returncode: int | None = None

    @property
    def name(self) -> str:
        """``agent N`` (one agent) or ``host of agents A-B``, for messages."""
        ids = self.agent_ids
        return f"agent {ids[0]}" if len(ids) == 1 else f"host of agents {format_ids(ids)}"

    @property
    def log_name(self) -> str:
        return f"logs/{host_log_name(self.agent_ids)}"


def format_ids(ids: Sequence[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``1-3,7``."""
    parts = []
    ids = sorted(ids)
    start = prev = ids[0]
    for i in [*ids[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ",".join(parts)


def host_log_name(ids: Sequence[int]) -> str:
    """The log file of a host process: ``uav-N.log`` for one agent, ``host-A-B.log``."""
    return f"uav-{ids[0]}.log" if len(ids) == 1 else f"host-{format_ids(ids).replace(',', '_')}.log"


CLOCK_BOUND_MS = 5.0
"""With --only: a clock offset to the leading launcher known no better than this is a
problem of the run (realtime agents of two launchers tick that far apart)."""
AUTO_MAX_PER_PROCESS = 64
"""``--agents-per-process auto`` puts at most this many agents in one process."""


def packing(n: int | Sequence[int], per_process: int | str = "auto",
            cores: int | None = None) -> list[tuple[int, ...]]:
    """The agents of each host process: ids 1..n (or the ids given) in consecutive groups.

    ``per_process`` K gives groups of K (the last may be smaller). ``auto``: one process per
    core (``os.cpu_count()``), agents spread evenly over them (groups differ by at most
    one), and at most :data:`AUTO_MAX_PER_PROCESS` per process; with at least as many
    cores as agents that is one process per agent. Measured on 2 cores (README,
    Performance): fewer processes than cores leave a core idle, more make the agents
    wait for each other's wake-ups.
    """
    ids = list(range(1, n + 1)) if isinstance(n, int) else sorted(n)
    n = len(ids)
    if per_process == "auto":
        cores = cores or os.cpu_count() or 1
        processes = min(n, max(cores, -(-n // AUTO_MAX_PER_PROCESS)))
        base, extra = divmod(n, processes)
        sizes = [base + (1 if h < extra else 0) for h in range(processes)]
    else:
        k = int(per_process)
        if k < 1:
            raise ConfigError(f"--agents-per-process must be >= 1 or auto, got {k}")
        sizes = [min(k, n - start) for start in range(0, n, k)]
    groups = []
    first = 0
    for size in sizes:
        groups.append(tuple(ids[first:first + size]))
        first += size
    return groups


@dataclass(frozen=True)
class Join:
    """This launcher runs part of a swarm whose other parts other launchers run
    (``mavguard run --only IDS --connect EP``, :mod:`tools.rendezvous`)."""

    only: tuple[int, ...]
    connect: tuple[str, ...]
    run_id: str
    wait_s: float = 60.0
    tls: Any = None
    """A :class:`bridge.transport.zenoh_config.Tls`, or None."""
    auth: Any = None
    """A :class:`bridge.transport.zenoh_config.UserPassword` (user and password), or None."""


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
           scene: bool = True, join: Join | None = None) -> LaunchResult:
    """Run ``scenario`` in agent host processes (:func:`packing` of
    ``agents_per_process``: 1 is one process per agent); see the module docstring.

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
                       foxglove=foxglove, scene=scene, join=join)  # fmt: skip
    except KeyboardInterrupt:
        if end.active:  # abandoned while winding up: leave no agent behind
            _kill_children(end.children)
        raise
    finally:
        end.close()


def _launch(scenario: Scenario, out_dir: str | Path | None, *, gcs: str | None, quiet: bool,
            record: bool, stream: IO[str], end: _EndPhase,
            agents_per_process: int | str = "auto", foxglove: str | None = None,
            scene: bool = True, join: Join | None = None) -> LaunchResult:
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
    packing(mine, agents_per_process)  # a bad value fails before any file
    gcs_addr = None
    if gcs:
        from attacks.endpoints import resolve_udp

        gcs_addr = resolve_udp(gcs, "--gcs", socket.AF_INET)[1]  # the relay's socket is IPv4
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
    started = time.perf_counter()
    children: list[_Child] = end.children
    problems: list[str] = []
    timing: dict[str, float] = {}
    faults: list[dict[str, Any]] = []
    planned_crashes = {f.agent for f in scenario.faults if f.kind == "crash"}
    status = 0
    groups = packing(mine, agents_per_process)
    timing["processes"] = len(groups)
    relayed = gcs_addr is not None or fox is not None
    rdv = None
    launcher_info: dict[str, Any] | None = None
    if join is None:
        mesh = _open_mesh(scenario.transport, n, run_id, relayed, len(groups))
    else:
        mesh, rdv = _join_mesh(scenario, join, out, stream, quiet)
        launcher_info = {"only": list(mine), "run_id": run_id}
    relay = _GcsRelay(mesh.gcs_endpoint, gcs_addr, fox) if relayed else None
    sel = selectors.DefaultSelector()
    live: LiveMerge | None = None
    try:
        if rdv is not None:  # every agent of the swarm has a launcher, with this scenario
            launchers = rdv.wait_for_all(scenario.swarm.ids, join.wait_s)  # type: ignore[union-attr]
            launcher_info["launchers"] = [format_ids(ids) for ids in sorted(launchers)]  # type: ignore[index]
            if rdv.leader:
                rdv.serve_clock()
        for host, ids in enumerate(groups):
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
            log = open(out / "logs" / host_log_name(ids), "wb")  # noqa: SIM115
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=log, cwd=_project_root(),
                                    env=_child_env(join.auth if join is not None else None))
            child = _Child(ids, proc, log)
            children.append(child)
            os.set_blocking(proc.stdout.fileno(), False)  # type: ignore[union-attr]
            sel.register(proc.stdout, selectors.EVENT_READ, child)  # type: ignore[arg-type]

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
                words = line.decode(errors="replace").split()
                if not words:
                    continue
                if words[0] == "ready":
                    child.ready = True
                elif words[0] == "tick" and len(words) == 2:
                    child.tick = int(words[1])
                elif words[0] == "done":
                    child.done = True
                    child.tick = int(words[1]) if len(words) == 2 else child.tick
            return True

        def pump(timeout: float) -> None:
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
        if record:  # capture.mcap is merged while the agents fly, on the CPU they leave idle
            live = LiveMerge([out / f"uav-{i}.mcap" for i in mine],
                             out / "capture.mcap", metadata=lambda: _merge_metadata(scenario),
                             scene=_scene_config(scenario) if scene else None)
        for c in children:
            assert c.proc.stdin is not None
            c.proc.stdin.write(f"go {epoch}\n".encode())
            c.proc.stdin.flush()
        total = scenario.ticks
        last_shown = -1
        while not all(c.returncode is not None for c in children):
            pump(0.1)
            for c in check_exits():  # a host died mid-run: the others fly on
                fault = _unplanned_fault(c, scenario, epoch)
                if set(c.agent_ids) <= planned_crashes:
                    fault.update(planned=True)  # a [[fault]] crash: the process killed itself
                else:
                    problems.extend(_AgentFailed([c]).describe())
                faults.append(fault)
            if show:
                flying = [c.tick for c in children if c.returncode is None or c.done]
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
    died = {a for f in faults for a in f["agents"]}
    for c in children:
        if (c.returncode not in (0, None) and status == 0
                and not set(c.agent_ids) <= planned_crashes):
            status = 1
            if not died & set(c.agent_ids):
                problems.append(f"{c.name} exited with status {c.returncode}")
    # the planned faults, the process deaths among them as the launcher saw them
    seen = {a: f for f in faults if f["planned"] for a in f["agents"]}
    for spec in scenario.faults:
        row = {"kind": spec.kind, "agents": [spec.agent], "planned": True, "at_s": spec.at_s,
               "duration_s": spec.duration_s if spec.kind != "crash" else None,
               "noticed_s": None}
        if spec.agent in seen:
            row.update(status=seen[spec.agent].get("status"),
                       noticed_s=seen[spec.agent].get("noticed_s"))
        faults.append(row)
    faults[:] = [f for f in faults if not (f["planned"] and "duration_s" not in f)]
    summaries = read_summaries(out, mine)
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
    capture = _merge(out, scenario, problems, live, scene) if record else None
    timing["merge_s"] = time.perf_counter() - merge_started
    report = build_report(scenario, summaries, wall_time_s=wall, run_id=run_id,
                          complete=complete, problems=problems,
                          capture=capture, gcs=_relay_counts(relay), faults=faults)
    report["timing"] = {k: round(v, 3) for k, v in timing.items()}
    if launcher_info is not None:
        report["launcher"] = launcher_info
    for warning in run_warnings(scenario, report):
        report["problems"].append(warning)
        problems.append(warning)
    write_report(out / "report.json", report)
    if not quiet:
        _print_summary(report, out, stream)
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


def _unplanned_fault(child: _Child, scenario: Scenario, epoch_ns: int) -> dict[str, Any]:
    """A ``report.json`` fault for a host process that exited mid-run (completed by
    :func:`build_report` with who saw, named and removed its agents)."""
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
    # One BLAS thread per agent: N agents on a few cores must not each spin a
    # thread pool (under load an eigenvalue call took 0.34 s instead of 3 ms).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def read_summaries(out: Path, ids: Sequence[int]) -> dict[int, dict[str, Any]]:
    """The per-agent summaries that exist in ``out`` (``uav-N.json``)."""
    found = {}
    for i in ids:
        path = out / f"uav-{i}.json"
        with contextlib.suppress(OSError, ValueError):
            found[i] = json.loads(path.read_text())
    return found


def _merge_metadata(scenario: Scenario) -> dict[str, dict[str, str]]:
    """The merged capture's metadata records (scenario, versions, how the agents ran)."""
    from bridge.protocol import monitor_lag_for
    from bridge.recorder import capture_metadata

    run = {"clock": scenario.clock, "transport": scenario.transport,
           "monitor_lag": str(monitor_lag_for(scenario.clock))}
    return capture_metadata(scenario.name, scenario.toml(), run)


def _scene_config(scenario: Scenario) -> Any:
    from tools.foxglove_live import scene_config

    return scene_config(scenario)


def _merge(out: Path, scenario: Scenario, problems: list[str],
           live: LiveMerge | None = None, scene: bool = False) -> dict[str, Any] | None:
    """capture.mcap from the agents' onboard logs: the rest of the live merge (which then
    merges afresh if the live copy went wrong), or the whole merge now; with ``scene``
    the Foxglove scene, log and location channels are added to it."""
    how = "at the end"
    scene_info: dict[str, Any] | None = None
    try:
        if live is not None:
            result = live.finish()
            how = live.how
            if live.scene_added is not None:
                added = live.scene_added
                scene_info = {"scenes": added.scenes, "logs": added.logs,
                              "locations": added.locations}
            elif live.scene_error:
                problems.append(live.scene_error)
        else:
            from bridge.recorder import merge, onboard_logs

            logs = onboard_logs(out)
            if not logs:
                return None

            result = merge(logs, out / "capture.mcap", metadata=_merge_metadata(scenario))
            if scene:
                from bridge.scene_capture import add_scene_channels

                try:
                    added = add_scene_channels(out / "capture.mcap", _scene_config(scenario))
                    scene_info = {"scenes": added.scenes, "logs": added.logs,
                                  "locations": added.locations}
                except Exception as exc:  # noqa: BLE001 - the merged capture stays as it is
                    problems.append(f"scene channels not added: {exc!r}")
    except Exception as exc:  # noqa: BLE001 - a broken log must not lose the report
        problems.append(f"capture merge failed: {exc}")
        return None
    total = result.messages + (sum(scene_info.values()) if scene_info else 0)
    info: dict[str, Any] = {"path": "capture.mcap", "messages": total,  # scene included
                            "inputs": result.inputs,
                            "truncated": [Path(p).name for p in result.truncated],  # logs cut
                            "merged": how, "scene": scene_info}  # fmt: skip
    return info


def _relay_counts(relay: _GcsRelay | None) -> dict[str, int] | None:
    if relay is None:
        return None
    return {"to_gcs": relay.to_gcs, "from_gcs": relay.from_gcs,
            "markers_kept": relay.markers_kept}


def write_report(path: Path, report: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, path)


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


SHOWN_DECISIONS = 6
"""Decisions listed one per line in the end-of-run summary (the rest are counted)."""


def _decision_lines(report: Mapping[str, Any]) -> list[str]:
    """``UAV-1 isolates UAV-2 at 0.54 s (node)`` per decision, then removals, in time order."""
    decisions = sorted(report.get("decisions", []), key=lambda d: (d["t_s"], d["observer"]))
    lines = [f"    UAV-{d['observer']} isolates UAV-{d['suspect']} at {d['t_s']:.2f} s "
             f"({d.get('class', '?')})" for d in decisions[:SHOWN_DECISIONS]]
    if len(decisions) > SHOWN_DECISIONS:
        lines.append(f"    ... {len(decisions) - SHOWN_DECISIONS} more in report.json")
    for r in report.get("removed", []):
        t = r.get("t_s")
        lines.append(f"    UAV-{r['node']} removed from the formation"
                     + (f" at {t:.2f} s" if isinstance(t, int | float) else ""))
    return lines


def _realtime_lines(report: Mapping[str, Any]) -> list[str]:
    """Deadline misses and what the lagged monitor made of them (realtime runs)."""
    rt = report.get("runtime", {})
    if report.get("clock") != "realtime" or "deadline_misses" not in rt:
        return []
    rate = rt.get("deadline_miss_rate")
    return [f"  realtime: {rt['deadline_misses']} late inputs"
            + (f" ({rate:.1%})" if isinstance(rate, float) else "")
            + f", {rt.get('held_sent', 0)} held-data corrections sent, "
            f"{rt.get('beyond_lag', 0)} beyond the "
            f"{rt.get('monitor_lag_ticks', 0)}-tick monitor lag"
            + (f"; state latency p99 {p99:.1f} ms"
               if isinstance(p99 := rt.get("latency_p99_ms_max"), float) else "")]


def run_warnings(scenario: Scenario, report: Mapping[str, Any]) -> list[str]:
    """What makes a completed run's results doubtful, for ``problems``: a lockstep run
    whose barrier timed out (an agent stepped without some tick's inputs, so the run is
    not deterministic, and a missing input can look like an attack)."""
    rt = report.get("runtime") or {}
    timeouts = int(rt.get("barrier_timeouts") or 0)
    if scenario.clock != "lockstep" or not timeouts:
        return []
    return [f"{timeouts} lockstep barrier timeouts (lockstep_timeout_s = "
            f"{scenario.lockstep_timeout_s:g} s) and {rt.get('missing_inputs', 0)} missing "
            "inputs: the run is not deterministic and its decisions may be false"]


def _print_summary(report: Mapping[str, Any], out: Path, stream: IO[str]) -> None:
    fe = report.get("formation_error_m", {})
    fr = report.get("frames", {})
    lines = [
        f"{report['scenario']}: {len(report['agents'])} agents, {report['transport']}/"
        f"{report['clock']}, {report['wall_time_s']:.2f} s wall",
        f"  decisions {len(report['decisions'])}, alarms {len(report['alarms'])}, "
        f"removed {[r['node'] for r in report['removed']]}, "
        f"monitor ready at {report['monitor_ready_s']} s"
        if report.get("monitor_ready_s") is not None else "monitor not ready (off or cut short)",
        *_decision_lines(report),
        f"  formation error final {_num(fe.get('final'))} m, max {_num(fe.get('max'))} m",
        f"  frames sent {fr.get('sent')}, received {fr.get('received')}, "
        f"rejected {fr.get('rejected')}, malformed {fr.get('malformed')}",
        *_realtime_lines(report),
        f"  wrote {out / 'report.json'}" + (f" and {out / 'capture.mcap'}"
                                            if (out / "capture.mcap").exists() else ""),
    ]
    for p in report.get("problems", []):
        lines.append(f"  problem: {p}")
    stream.write("\n".join(lines) + "\n")
    stream.flush()


# --------------------------------------------------------------------------- report.json

_FRAME_DETAIL = ("received", "checked", "unchecked", "accepted", "bad_crc", "bad_signature",
                 "stale_timestamp", "unsigned", "malformed", "own_sysid", "own_sysid_ignored",
                 "bad_content", "radio_lost", "queue_dropped")


def build_report(scenario: Scenario, summaries: Mapping[int, Mapping[str, Any]], *,
                 wall_time_s: float | None, run_id: str = "", complete: bool = True,
                 problems: Sequence[str] = (), capture: Mapping[str, Any] | None = None,
                 gcs: Mapping[str, int] | None = None,
                 faults: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """``report.json`` (SPEC §4) from the per-agent summaries (missing agents tolerated:
    the formation error is then over the agents that have one, ``faults`` says who died)."""
    import numpy as np

    from agents.formation import formation_error

    rate = scenario.rate_hz
    decisions = sorted((dict(d) for s in summaries.values() for d in s.get("decisions", [])),
                       key=lambda d: (d["tick"], d["observer"], d["suspect"]))
    alarms = sorted((dict(a) for s in summaries.values() for a in s.get("alarms", [])),
                    key=lambda a: (a["tick"], a["observer"]))
    first_removal: dict[int, dict[str, Any]] = {}
    for s in summaries.values():
        for r in s.get("removals", []):
            node = int(r["node"])
            held = first_removal.get(node)
            if held is None or r["tick"] < held["tick"]:
                first_removal[node] = {"node": node, "tick": int(r["tick"]),
                                       "t_s": r["tick"] / rate, "by": []}
    for s in summaries.values():
        for r in s.get("removals", []):
            first_removal[int(r["node"])]["by"].append(int(r["observer"]))
    removed = [dict(first_removal[n], by=sorted(set(first_removal[n]["by"])))
               for n in sorted(first_removal)]

    ready_ticks = [s.get("ready_tick") for s in summaries.values()]
    all_ready = bool(ready_ticks) and all(r is not None for r in ready_ticks)
    ready_tick = max(int(r) for r in ready_ticks if r is not None) if all_ready else 0
    monitor_ready_s = ready_tick / rate if all_ready else None

    # formation error per tick over the agents still in the formation
    offsets = np.asarray(scenario.swarm.offsets, dtype=float)
    ids = sorted(summaries)
    errors: list[float] = []
    if ids:
        horizon = min(len(summaries[i]["truth"]) for i in ids)
        have = np.array([summaries[i]["truth"][:horizon] for i in ids])  # (M, T+1, n)
        truth = np.full((scenario.swarm.agents, *have.shape[1:]), np.nan)  # (N, T+1, n)
        truth[np.asarray(ids) - 1] = have  # agents without a summary (dead) stay NaN, unused
        for t in range(horizon):
            active = [i for i in ids if not (i in first_removal
                                              and first_removal[i]["tick"] < t)]
            errors.append(formation_error(truth[:, t, 0::2], offsets, active))
    fe: dict[str, Any] = {
        "final": errors[-1] if errors else None,
        "max": max(errors) if errors else None,
        "max_after_ready": (max(errors[ready_tick:]) if errors[ready_tick:] else None),
    }

    frames_total: dict[str, int] = {k: 0 for k in ("sent", *_FRAME_DETAIL, "rejected")}
    per_agent = {}
    for i in ids:
        f = summaries[i].get("frames", {})
        per_agent[str(i)] = f
        for k, v in f.items():
            frames_total[k] = frames_total.get(k, 0) + int(v)
    frames = {"sent": frames_total["sent"], "received": frames_total["received"],
              "rejected": frames_total["rejected"], "malformed": frames_total["malformed"],
              "detail": {k: frames_total[k] for k in frames_total
                         if k not in ("sent", "received", "rejected", "malformed")},
              "per_agent": per_agent}

    runtime_keys = ("barrier_timeouts", "deadline_misses", "missing_inputs", "late_ticks",
                    "marker_resends", "held_sent", "held_uncorrected", "late_corrections",
                    "monitor_missing")
    runtime: dict[str, Any] = {k: sum(int(s.get("runtime", {}).get(k) or 0)
                                      for s in summaries.values()) for k in runtime_keys}
    # late inputs the lagged monitor could not correct (docs/design.md, "Held data")
    runtime["beyond_lag"] = (runtime["monitor_missing"] + runtime["held_uncorrected"]
                             + runtime["late_corrections"])
    runtime["monitor_lag_ticks"] = max((int(s.get("runtime", {}).get("monitor_lag_ticks") or 0)
                                        for s in summaries.values()), default=0)
    lat = [float(s["runtime"]["latency_p99_ms"]) for s in summaries.values()
           if s.get("runtime", {}).get("latency_p99_ms") is not None]
    runtime["latency_p99_ms_max"] = max(lat) if lat else None
    rss = [float(s["max_rss_mb"]) for s in summaries.values() if s.get("max_rss_mb")]
    runtime["max_rss_mb"] = max(rss) if rss else None
    hosted = {i: max(1, int(s.get("runtime", {}).get("agents_in_process") or 1))
              for i, s in summaries.items()}
    hosts = {(s.get("host"), hosted[i]) if s.get("host") is not None else ("agent", i)
             for i, s in summaries.items()}
    runtime["processes"] = len(hosts) if summaries else None
    runtime["agents_per_process"] = max(hosted.values(), default=None)
    per_agent_rss = [float(s["max_rss_mb"]) / hosted[i] for i, s in summaries.items()
                     if s.get("max_rss_mb")]
    runtime["rss_mb_per_agent"] = max(per_agent_rss) if per_agent_rss else None
    nice = [s["runtime"]["niceness"] for s in summaries.values()
            if s.get("runtime", {}).get("niceness") is not None]
    runtime["niceness"] = max(nice) if nice else None  # the least favoured agent
    # a host's CPU is shared by its agents (every hosted agent reports the process's)
    cpu = [s["cpu_run_s"] / max(s.get("ticks", 0), 1) / hosted[i] for i, s in summaries.items()
           if s.get("cpu_run_s") is not None]
    runtime["cpu_ms_per_agent_tick"] = 1000 * sum(cpu) / len(cpu) if cpu else None
    ticks_done = [s.get("ticks", 0) for s in summaries.values()]
    runtime["ticks"] = min(ticks_done) if ticks_done else 0
    runtime["ticks_planned"] = scenario.ticks
    expected = scenario.ticks * max(len(ids), 1)
    if scenario.clock == "realtime" and expected:
        runtime["deadline_miss_rate"] = runtime["deadline_misses"] / (
            expected * max(1, _mean_degree(scenario)))

    report: dict[str, Any] = {
        "scenario": scenario.name,
        "agents": list(scenario.swarm.ids),
        "attacks": [a.as_dict() for a in scenario.attacks],
        "decisions": decisions,
        "alarms": alarms,
        "removed": removed,
        "monitor_ready_s": monitor_ready_s,
        "formation_error_m": fe,
        "frames": frames,
        "wall_time_s": wall_time_s,
        "transport": scenario.transport,
        "clock": scenario.clock,
        "rate_hz": rate,
        "duration_s": scenario.duration_s,
        "seed": scenario.seed,
        "signing": scenario.signing.enabled,
        "run_id": run_id,
        "complete": complete,
        "runtime": runtime,
        "final_truth": {str(i): summaries[i].get("final_truth") for i in ids},
        "problems": list(problems),
    }
    report["faults"] = [_fault_row(dict(f), report, summaries, rate) for f in faults]
    if capture is not None:
        report["capture"] = dict(capture)
    if gcs is not None:
        report["gcs"] = dict(gcs)
        # what the agents' ground-station services did, summed (bridge.gcs.GcsCounters)
        served = [s["gcs"] for s in summaries.values() if s.get("gcs")]
        if served:
            report["gcs"]["services"] = {k: sum(int(c.get(k, 0)) for c in served)
                                         for k in served[0]}
    return report


def _fault_row(fault: dict[str, Any], report: Mapping[str, Any],
               summaries: Mapping[int, Mapping[str, Any]], rate: float) -> dict[str, Any]:
    """A fault of ``report.json``: what, which agents, when planned (``at_s``) and noticed
    by the launcher, the newest state of it any survivor got (``last_frame_s``), when a
    survivor's lockstep barrier first gave up on it (``seen_s``), who named it and when
    it was removed."""
    agents = set(fault["agents"])
    seen = [m["tick"] for s in summaries.values() for m in s.get("missing", [])
            if m["agent"] in agents]
    fault["seen_s"] = min(seen) / rate if seen else None
    last = [t for s in summaries.values() for a in agents
            if (t := s.get("last_state_tick", {}).get(str(a))) is not None]
    fault["last_frame_s"] = max(last) / rate if last else None
    named = [d for d in report["decisions"] if d["suspect"] in agents]
    fault["named_by"] = sorted({d["observer"] for d in named})
    fault["named_s"] = min(d["t_s"] for d in named) if named else None
    removed = [r for r in report["removed"] if r["node"] in agents]
    fault["removed_s"] = min(r["t_s"] for r in removed) if removed else None
    return fault


def _mean_degree(scenario: Scenario) -> float:
    return 2 * len(scenario.swarm.edges) / scenario.swarm.agents
