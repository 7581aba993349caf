"""The mesh of a run: endpoints and transports of the agent hosts, the packing of agents
into host processes, several launchers' mesh (``--only``), the ground-station relay."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from agents.errors import ConfigError, TransportError
from tools.agent_ids import format_ids
from tools.scenario import Scenario

if TYPE_CHECKING:  # the launcher itself never loads the agent core
    pass

GCS_SYSID = 255


# --------------------------------------------------------------------------- transports


def bind_udp_ports(count: int, host: str = "127.0.0.1") -> list[socket.socket]:
    """``count`` UDP sockets bound to distinct free ports of ``host`` (port 0), held open:
    a port is never free between its choice and its use (:meth:`Mesh.handover`)."""
    from bridge.transport.udp import bound_socket

    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            socks.append(bound_socket((host, 0)))
    except Exception:
        for s in socks:
            s.close()
        raise
    return socks


def parse_fds(text: str, flag: str) -> dict[int, int]:
    """``ID=FD,ID=FD`` (``--agent-fds``) as ``{id: fd}``; ConfigError naming ``flag``."""
    out: dict[int, int] = {}
    for part in (p for p in text.split(",") if p):
        key, sep, fd = part.partition("=")
        if not sep or not key.isdigit() or not fd.isdigit():
            raise ConfigError(f"{flag}: bad entry {part!r} (want ID=FD)")
        out[int(key)] = int(fd)
    return out


def udp_endpoint(address: tuple[str, int], fd: int | None,
                 peers: Sequence[tuple[str, int]]) -> Any:
    """A host's :class:`~bridge.transport.udp.UdpTransport` at ``address``: the socket the
    launcher bound and handed over as ``fd`` (``pass_fds``), or, without one (endpoints
    given by hand), a socket bound to ``address`` now. ConfigError when the inherited
    socket is not bound to ``address``."""
    from bridge.transport.udp import UdpTransport

    if fd is None:
        return UdpTransport(bind=address, peers=peers)
    transport = UdpTransport.inherit(fd, peers=peers)
    host, port = address
    if transport.address != (socket.gethostbyname(host), int(port)):
        got = transport.address
        transport.close()
        raise ConfigError(f"the socket handed over as fd {fd} is bound to "
                          f"{got[0]}:{got[1]}, not {host}:{port}")
    return transport


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


HUB_TRIES = 5
"""Ports tried for the launcher's Zenoh hub. A port found free is bound a moment later by
the router, and another process may take it meanwhile (the router cannot be handed a
bound socket, nor report the port it got for port 0): then the next free port is tried."""


def open_hub(host: str = "127.0.0.1") -> tuple[Any, str]:
    """The launcher's Zenoh hub (a router session) on a free TCP port of ``host``, and its
    endpoint ``tcp/HOST:PORT``; :class:`agents.errors.TransportError` after
    :data:`HUB_TRIES` ports were taken first."""
    from bridge.transport.zenoh import open_router

    tries = 0
    while True:
        tries += 1
        endpoint = f"tcp/{host}:{free_tcp_port(host)}"
        try:
            return open_router([endpoint]), endpoint
        except TransportError as exc:
            if "in use" not in str(exc) or tries >= HUB_TRIES:
                raise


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
class Mesh:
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
    agent_sockets: dict[int, socket.socket] = field(default_factory=dict)
    """udp: agent id -> its bound socket, held until handed over (:meth:`handover`)."""
    host_sockets: dict[int, socket.socket] = field(default_factory=dict)
    """udp: host slot -> its bound barrier socket, likewise."""

    def handover(self, ids: Sequence[int], slot: int) -> tuple[list[str], tuple[int, ...]]:
        """The ``mavguard agent`` arguments and the ``pass_fds`` that give the host of
        agents ``ids`` at ``slot`` its bound sockets (none held: no arguments, the host
        binds its endpoints itself)."""
        agents = {a: self.agent_sockets[a].fileno() for a in ids if a in self.agent_sockets}
        args: list[str] = []
        if agents:
            args += ["--agent-fds", ",".join(f"{a}={fd}" for a, fd in agents.items())]
        fds = list(agents.values())
        channel = self.host_sockets.get(slot)
        if channel is not None:
            args += ["--host-fd", str(channel.fileno())]
            fds.append(channel.fileno())
        return args, tuple(fds)

    def release(self, ids: Sequence[int], slot: int) -> None:
        """Close the launcher's copies of the sockets of ``ids`` and ``slot`` (handed
        over: the host's are now the only ones, a host's death closes them)."""
        for a in ids:
            sock = self.agent_sockets.pop(a, None)
            if sock is not None:
                sock.close()
        sock = self.host_sockets.pop(slot, None)
        if sock is not None:
            sock.close()

    def close(self) -> None:
        for sock in [*self.agent_sockets.values(), *self.host_sockets.values()]:
            sock.close()
        self.agent_sockets.clear()
        self.host_sockets.clear()
        for thing in (self.gcs_endpoint, self.hub, self.session):
            if thing is not None:
                with contextlib.suppress(Exception):
                    thing.close()


def open_mesh(kind: str, n: int, run_id: str, gcs: bool, hosts: int = 0) -> Mesh:
    if kind == "udp":
        # bound here and held until each host has its own (Mesh.handover): no port is
        # free between its choice and its use, whatever runs beside this one
        socks = bind_udp_ports(n + (1 if gcs else 0) + hosts)
        host_socks, socks = socks[len(socks) - hosts:], socks[:len(socks) - hosts]
        addrs = [s.getsockname()[:2] for s in socks]
        table = ",".join(f"{h}:{p}" for h, p in addrs)
        mesh = Mesh("udp", {i: table for i in range(1, n + 1)},
                     host_endpoints=",".join(f"{h}:{p}" for h, p in
                                             (s.getsockname()[:2] for s in host_socks)),
                     agent_sockets={i: socks[i - 1] for i in range(1, n + 1)},
                     host_sockets=dict(enumerate(host_socks)))
        if gcs:
            from bridge.transport.udp import UdpTransport

            mesh.gcs_endpoint = UdpTransport(peers=addrs[:-1], sock=socks[-1])
        return mesh
    if kind == "zenoh":
        from bridge.transport.zenoh import ZenohTransport

        hub, hub_ep = open_hub()
        # each agent peer listens on tcp/127.0.0.1:0 (the transport's default) and
        # connects to the hub; gossip then meshes the peers directly
        eps = {i: f"connect={hub_ep}" for i in range(1, n + 1)}
        mesh = Mesh("zenoh", eps, hub=hub)
        if gcs:
            mesh.gcs_endpoint = ZenohTransport(run_id, GCS_SYSID, listen=[], connect=[hub_ep])
        return mesh
    raise ConfigError(f"unknown transport {kind!r} (zenoh | udp)")


def join_mesh(scenario: Scenario, join: Join, out: Path, stream: IO[str],
               quiet: bool) -> tuple[Mesh, Any]:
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
    mesh = Mesh("zenoh", {i: "" for i in join.only}, zenoh_config=path, session=session)
    if not quiet:
        stream.write(f"{scenario.name}: agents {format_ids(join.only)} of run {join.run_id}, "
                     f"waiting up to {join.wait_s:g} s for the other launchers\n")
        stream.flush()
    return mesh, Rendezvous(session, join.run_id, join.only, scenario_sha(scenario.toml()))


# --------------------------------------------------------------------------- GCS relay


class GcsRelay:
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
        from bridge.framing import frame_msgid, split_frames
        from bridge.protocol import MSGID_TICK

        self._tick_id = MSGID_TICK
        self._msgid = frame_msgid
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
                msgid, tick_id = self._msgid, self._tick_id
                kept = [f for f in frames if msgid(f) != tick_id]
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


def host_log_name(ids: Sequence[int]) -> str:
    """The log file of a host process: ``uav-N.log`` for one agent, ``host-A-B.log``."""
    return f"uav-{ids[0]}.log" if len(ids) == 1 else f"host-{format_ids(ids).replace(',', '_')}.log"


CLOCK_BOUND_MS = 5.0
"""With --only: a clock offset to the leading launcher known no better than this is a
problem of the run (realtime agents of two launchers tick that far apart)."""
AUTO_MIN_PER_PROCESS = 6
"""``--agents-per-process auto`` starts a second process only for more agents than this
(a third for more than twice this, ... up to one per core). A host has a fixed cost per
tick (its barrier with the other hosts, their wake-ups, a Zenoh session's traffic between
processes) that few agents do not amortise. Measured on 2 cores (session 21, lockstep,
forked hosts, one host of 6 against two of 3, alternated):

* CPU per agent-tick, always lower with one host: 0.17-0.26 against 0.30-0.45 ms over
  Zenoh, 0.17-0.27 against 0.25-0.35 ms over UDP (hexagon 10 rounds, node-attack 4).
* Wall: about the same. The hexagon over Zenoh took 0.90-1.18 s (median 0.99) against
  1.01-1.30 s (1.20) in 6 rounds, 0.91-1.21 (1.05) against 0.93-1.37 (1.03) in 4 more;
  over UDP 0.97 / 1.08 s and 1.03 / 1.04 s (medians). The run phase over UDP alone is
  faster with two hosts (node-attack 0.57 against 0.73 s, median of 4): two cores.
* Realtime: node-attack over Zenoh p99 latency 2.4-2.8 against 3.3-3.9 ms; the removal
  cell over UDP 0 deadline misses against 19-23 (the whole swarm waits for the one host's
  redesign, p99 58 against 12-30 ms).

With 8 agents (``circulant:1,2``, 2 rounds) two hosts were faster over UDP (0.97-1.10 s
against 1.29-1.36 s) and as fast over Zenoh."""
AUTO_MAX_PER_PROCESS = 128
"""``--agents-per-process auto`` puts at most this many agents in one process (one UDP
socket each: it bounds a host's descriptors). Measured on 2 cores (session 18, 200
agents, cycle, a 5 s flight, 3 alternated lockstep rounds): the run phase of two hosts of
100 took 9.5-12.9 s against 10.8-13.9 s for four of 50 (the cap was 64); in realtime, both
behind the clock, 9.7 / 11.0 s against 10.1 / 12.4 s (2 rounds)."""


def packing(n: int | Sequence[int], per_process: int | str = "auto",
            cores: int | None = None) -> list[tuple[int, ...]]:
    """The agents of each host process: ids 1..n (or the ids given) in consecutive groups.

    ``per_process`` K gives groups of K (the last may be smaller). ``auto``: one process per
    core (``os.cpu_count()``), but a second one only for more than
    :data:`AUTO_MIN_PER_PROCESS` agents, a third for more than twice that, ... (a swarm of
    at most that many is one host), agents spread evenly over them (groups
    differ by at most one), and at most :data:`AUTO_MAX_PER_PROCESS` per process.
    Measured on 2 cores (README, Performance): fewer processes than cores leave a core
    idle, more make the agents wait for each other's wake-ups, and a host of a few agents
    costs more than it gives.
    """
    ids = list(range(1, n + 1)) if isinstance(n, int) else sorted(n)
    n = len(ids)
    if per_process == "auto":
        cores = cores or os.cpu_count() or 1
        wanted = min(cores, -(-n // AUTO_MIN_PER_PROCESS))
        processes = min(n, max(wanted, -(-n // AUTO_MAX_PER_PROCESS)))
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
