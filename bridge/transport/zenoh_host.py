"""Zenoh for an agent host: one session per host process, one endpoint per hosted agent.

Each hosted agent has its own publishers (``uav/{id}/tx`` for every frame it sends,
``uav/{id}/wide`` for its swarm-wide frames again, :mod:`bridge.transport.zenoh` key
expressions) and its own receive queue; the host holds the session and **one**
subscriber on ``mavguard/{run_id}/**`` whose samples its thread drains from a zenoh
``FifoChannel`` (zenoh's threads never run Python) and sorts by key:

* ``uav/{j}/tx`` goes to the hosted agents that have ``j`` as a neighbour in the
  scenario's graph (the agents' subscriptions; they do not change with removals), and to
  every hosted agent when ``j`` is no agent of the swarm (a ground-station relay, a
  stranger: the receivers count what they get);
* ``uav/{j}/wide`` goes to the hosted agents that do not have ``j`` as a neighbour (the
  others got those frames on ``tx``);
* ``host/{h}/tick`` are host markers (:mod:`bridge.barrier`), handed to the host;
* the session-local wake key of the receive timer carries nothing.

Publications reach the host's own subscriber too (``allowed_destination`` is not
restricted), so two agents of one host exchange their frames through Zenoh like any
others; an agent's own frames are not queued for it. Liveliness: one token per hosted
agent (``alive/{id}``), so :meth:`ZenohHost.wait_for_peers` works as with one agent per
process.

A flood (:meth:`ZenohHost.limit_samples`): a sample's sender is known only from its key
(zenoh authenticates no publisher of a key: a sample's ``source_info`` and ``timestamp``
are empty unless the publisher sets them, to anything it likes), so the bound is per key
expression and window (an agent's tick): a swarm member's ``tx``, ``wide`` and
host-marker keys may bring at most ``per_key`` samples a window (an agent sends one to
three a tick, each on its own key), the keys of no member (a ground-station relay,
strangers) ``strangers`` between them. A sample over its key's budget is dropped,
counted in ``samples_dropped`` (members' keys) or ``strangers_dropped`` of every hosted
agent it would have gone to (host markers: in the host's
:attr:`ZenohHost.markers_dropped`); ``strangers_taken`` counts the strangers' samples
taken. With the swarm key (``key``) one sample over a member's budget is still taken:
one that ends with that member's tick marker (every message an agent sends does),
signed with the swarm key, of a tick newer than any taken so over the budget on that key
(:func:`ends_with_marker`): the member's genuine samples then get through a flood that
uses the budget up, and a replayed one at most once. Anything else over the budget costs
this host a dictionary update (and, when its last bytes look like a marker, one
HMAC). Without the key the genuine member's samples compete with the flood's for the
budget (lost ones show as missing data).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import zenoh

from agents.errors import TransportError
from bridge.framing import CRC_LEN, HEADER_LEN, SIGNATURE_LEN, frame_msgid, frame_sysid, payload_u32
from bridge.protocol import MSGID_TICK
from bridge.signing import signed_by
from bridge.transport.base import TransportBase
from bridge.transport.zenoh import (
    DEFAULT_PEER_LISTEN,
    FIFO_CAPACITY,
    KEY_ROOT,
    ZENOH_RUNTIME,
    AliveSet,
    ReceiveTimer,
    check_run_id,
    keyexpr,
    keyexpr_wake,
    liveliness_keyexpr,
    open_session,
    put,
    undeclare,
    wide_keyexpr,
    zenoh_config,
)

MARKER_OVERHEAD = HEADER_LEN + CRC_LEN + SIGNATURE_LEN
MAX_POLL_SAMPLES = 1 << 16
"""Samples one :meth:`ZenohHost.poll` sorts into the agents' queues at most."""
SAMPLES_PER_KEY_PER_TICK = 8
"""The budget ``mavguard agent`` sets on a realtime signed swarm's hosts
(:meth:`ZenohHost.limit_samples`, :func:`agent_budget`): samples per member's key
expression and tick (an agent sends one a tick on each key, more only for a tick of over
:data:`bridge.protocol.MAX_BATCH_BYTES`; over it its signed markers still pass)."""
UNSIGNED_SAMPLES_PER_KEY_PER_TICK = 64
"""The same without signing (no marker to tell a member's messages by): room for a
host that stalled over a second and drains the ticks it missed."""
RELAY_SAMPLES_PER_TICK = UNSIGNED_SAMPLES_PER_KEY_PER_TICK
"""Samples per tick on a ground-station relay's key (``relays``: an endpoint of the run,
not a member; a ground station's requests come in bursts, one per vehicle, and carry no
swarm tick marker)."""
STRANGER_SAMPLES_PER_TICK = 4
"""Samples per tick on the keys of no member together (a ground-station relay sends a
few a second), as :data:`bridge.transport.udp.STRANGER_DATAGRAMS_PER_TICK`."""
_STRANGERS = "*"


def agent_budget(*, lockstep: bool, signed: bool) -> tuple[int | None, int]:
    """``(per_key, strangers)`` of :meth:`ZenohHost.limit_samples` for an agent host:
    lockstep has no member budget (its ticks are not wall time: a window would hold any
    number of them), realtime :data:`SAMPLES_PER_KEY_PER_TICK` (signed) or
    :data:`UNSIGNED_SAMPLES_PER_KEY_PER_TICK`; strangers :data:`STRANGER_SAMPLES_PER_TICK`."""
    if lockstep:
        return None, STRANGER_SAMPLES_PER_TICK
    return (SAMPLES_PER_KEY_PER_TICK if signed else UNSIGNED_SAMPLES_PER_KEY_PER_TICK,
            STRANGER_SAMPLES_PER_TICK)


def ends_with_marker(payload: bytes, sysid: int, key: bytes) -> int | None:
    """The tick of the MAVGUARD_TICK frame that ends ``payload`` when it is ``sysid``'s
    and signed with ``key`` (the HMAC alone), None otherwise. Only the last 26-29 bytes
    are looked at (a signed marker: 25 bytes and a 1-4 byte payload)."""
    n = len(payload)
    for plen in range(1, 5):
        start = n - MARKER_OVERHEAD - plen
        if start < 0:
            break
        frame = payload[start:]  # a wrong start cannot carry the key's signature
        if (frame_msgid(frame) == MSGID_TICK and frame_sysid(frame) == sysid
                and signed_by(frame, key)):
            return payload_u32(frame)
    return None


def host_keyexpr(run_id: str, host: int | str = "*") -> str:
    """Key expression of host ``host``'s markers (``*``: every host's)."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/host/{host}/tick"


class ZenohEndpoint(TransportBase):
    """One hosted agent's transport: its publishers and its receive queue.

    ``recv`` never blocks: the host waits for the whole host (:meth:`ZenohHost.poll`) and
    fills the queues."""

    def __init__(self, host: ZenohHost, sysid: int, neighbours: frozenset[int]) -> None:
        super().__init__()
        self.sysid = sysid
        self.neighbours = neighbours
        self.queue: deque[bytes] = deque()
        self.samples_dropped = 0
        """Samples on members' keys for this agent dropped over their key's budget
        (:meth:`ZenohHost.limit_samples`)."""
        self.strangers_taken = 0
        """Samples on keys of no member taken for this agent (within their budget)."""
        self.strangers_dropped = 0
        """Samples on keys of no member dropped over their budget."""
        block = zenoh.CongestionControl.BLOCK
        session = host.session
        self._tx_pub = session.declare_publisher(keyexpr(host.run_id, sysid),
                                                 congestion_control=block, express=False)
        self._wide_pub = session.declare_publisher(wide_keyexpr(host.run_id, sysid),
                                                   congestion_control=block, express=False)
        self._publisher = self._tx_pub
        self._token = session.liveliness().declare_token(liveliness_keyexpr(host.run_id, sysid))

    def use_wide(self, wide: bool) -> None:
        """Send the next frames on the ``wide`` key (True) or the ``tx`` key (False)."""
        self._publisher = self._wide_pub if wide else self._tx_pub

    def send(self, data: bytes) -> None:
        if self.closed:
            raise TransportError("send on a closed Zenoh endpoint")
        put(self._publisher, data)
        self.frames_sent += 1

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        if self.closed:
            raise TransportError("recv on a closed Zenoh endpoint")
        q = self.queue
        popleft = q.popleft
        out = [popleft() for _ in range(len(q))]
        self.frames_received += len(out)
        return out

    def close(self) -> None:
        if not self.closed:
            super().close()
            for entity in (self._token, self._tx_pub, self._wide_pub):
                undeclare(entity)


class ZenohHost:
    """The Zenoh session of one agent host (see the module docstring).

    Parameters
    ----------
    run_id
        The run's key space.
    host
        This host's index (its marker key).
    agents
        Hosted agent id -> its neighbours in the scenario's graph.
    members
        Every agent id of the swarm.
    listen, connect, mode
        As :class:`bridge.transport.zenoh.ZenohTransport`.
    config
        Instead of those: a :func:`bridge.transport.zenoh_config.client_config` dict
        (several launchers: a client of the routers, TLS).
    lockstep
        Zenoh's runtimes on one thread (:data:`bridge.transport.zenoh.ZENOH_RUNTIME`), as
        a lockstep agent process.
    relays
        Sysids of the run's endpoints that are no members (the ``--gcs`` relay): their
        samples go to every hosted agent, within :data:`RELAY_SAMPLES_PER_TICK` of a
        budget (:meth:`limit_samples`), not the strangers'.
    """

    def __init__(self, run_id: str, host: int, agents: Mapping[int, Iterable[int]],
                 members: Sequence[int], *, listen: Sequence[str] = (),
                 connect: Sequence[str] = (), mode: str = "peer",
                 lockstep: bool = True, config: Mapping[str, Any] | None = None,
                 relays: Sequence[int] = ()) -> None:
        self.run_id = check_run_id(run_id)
        self.host = int(host)
        if config is not None:  # a deployment's (bridge.transport.zenoh_config): TLS, client
            from bridge.transport.zenoh_config import to_zenoh

            conf = to_zenoh(config)
        else:
            if mode == "peer" and not listen:
                listen = [DEFAULT_PEER_LISTEN]
            conf = zenoh_config(mode, listen, connect)
        self.session = open_session(conf, ZENOH_RUNTIME if lockstep else None)
        self.endpoints: dict[int, ZenohEndpoint] = {}
        self._alive = AliveSet()
        self._markers: list[bytes] = []
        self._closed = False
        self._per_key = 0
        self._strangers = 0
        self._window_ns = 0
        self._window_end = 0
        self._counts: dict[str, int] | None = None
        self._key: bytes | None = None
        self._newest: dict[str, int] = {}  # key expression -> newest marker tick over budget
        self._sysid_of: dict[str, int] = {}
        self.markers_dropped = 0
        """Host-marker samples dropped over their key's budget."""
        self._waker: ReceiveTimer | None = None
        try:
            self._fifo = self.session.declare_subscriber(
                f"{KEY_ROOT}/{self.run_id}/**", zenoh.handlers.FifoChannel(FIFO_CAPACITY))
            self._wake_pub = self.session.declare_publisher(
                keyexpr_wake(run_id), allowed_destination=zenoh.Locality.SESSION_LOCAL)
            self._waker = ReceiveTimer(self._wake_pub)
            self._marker_pub = self.session.declare_publisher(
                host_keyexpr(run_id, self.host), congestion_control=zenoh.CongestionControl.BLOCK,
                express=False, allowed_destination=zenoh.Locality.REMOTE)
            self._alive_sub = self.session.liveliness().declare_subscriber(
                liveliness_keyexpr(run_id), self._alive.on_sample, history=True)
            nbrs = {int(a): frozenset(int(j) for j in n) for a, n in agents.items()}
            for a in sorted(nbrs):
                self.endpoints[a] = ZenohEndpoint(self, a, nbrs[a])
        except Exception as exc:
            self.close()
            raise TransportError(f"cannot declare Zenoh entities: {exc}") from exc
        # routing tables: key expression -> the queues (and agent ids) a sample goes to
        self._routes: dict[str, tuple[tuple[deque[bytes], ...], tuple[int, ...]]] = {}
        for j in members:
            tx = [a for a in nbrs if j in nbrs[a] and a != j]
            wide = [a for a in nbrs if j not in nbrs[a] and a != j]
            self._routes[keyexpr(run_id, j)] = self._route(tx)
            self._routes[wide_keyexpr(run_id, j)] = self._route(wide)
            self._sysid_of[keyexpr(run_id, j)] = self._sysid_of[wide_keyexpr(run_id, j)] = j
        self._routes[keyexpr_wake(run_id)] = ((), ())
        self._everyone = self._route(list(nbrs))
        self._relay_keys = frozenset(keyexpr(run_id, r) for r in relays)
        """Keys of the run's relays: routed to everyone, their own budget, no marker (a
        ground station's frames carry none)."""
        for key in self._relay_keys:
            self._routes[key] = self._everyone
        self._limit: dict[str, int] = {}
        """Each routed key's budget this run (:meth:`limit_samples`)."""
        self._tx_prefix = f"{KEY_ROOT}/{self.run_id}/uav/"
        self._host_prefix = f"{KEY_ROOT}/{self.run_id}/host/"

    def _route(self, agents: Sequence[int]) -> tuple[tuple[deque[bytes], ...], tuple[int, ...]]:
        return (tuple(self.endpoints[a].queue for a in agents), tuple(agents))

    def limit_samples(self, per_key: int | None, window_s: float,
                      strangers: int | None = None, key: bytes | None = None) -> None:
        """At most ``per_key`` samples per ``window_s`` on each member's key expression,
        ``strangers`` on the other keys together; the rest dropped and counted but, with
        the swarm's signing ``key``, a member's newest signed tick (module docstring).
        None: no limit (both None: none at all)."""
        self._key = key
        self._newest = {}
        if per_key is None and strangers is None:
            self._counts = None
            return
        self._per_key = 1 << 62 if per_key is None else max(0, int(per_key))
        relay = max(self._per_key, RELAY_SAMPLES_PER_TICK)
        self._limit = {key: relay for key in self._relay_keys}
        self._strangers = 1 << 62 if strangers is None else max(0, int(strangers))
        self._window_ns = max(1, int(window_s * 1e9))
        self._window_end = 0
        self._counts = {}

    def _next_window(self) -> None:
        now = time.monotonic_ns()
        if now >= self._window_end:
            self._window_end = now + self._window_ns
            self._counts.clear()  # type: ignore[union-attr]

    def _admit(self, sample: Any, key: str, route: Any, stranger: bool) -> bytes | None:
        """``sample``'s payload, counted in ``key``'s budget of this window; None (and
        counted dropped) when it is over and no member's newest signed tick."""
        counts = self._counts
        if counts is None:
            return sample.payload.to_bytes()
        slot = _STRANGERS if stranger else key
        n = counts.get(slot, 0) + 1
        counts[slot] = n
        limit = self._strangers if stranger else self._limit.get(key, self._per_key)
        if n <= limit:
            return sample.payload.to_bytes()
        sysid = self._sysid_of.get(key)  # a member's key: its signed marker may still pass
        if self._key is not None and route is not None and sysid is not None:
            payload = sample.payload.to_bytes()
            tick = ends_with_marker(payload, sysid, self._key)
            if tick is not None and tick > self._newest.get(key, -1):
                self._newest[key] = tick
                return payload
        if route is None:  # a host marker
            self.markers_dropped += 1
        elif stranger:
            for a in route[1]:
                self.endpoints[a].strangers_dropped += 1
        else:
            for a in route[1]:
                self.endpoints[a].samples_dropped += 1
        return None

    def wait_for_peers(self, sysids: Iterable[int], timeout_s: float) -> frozenset[int]:
        """Wait until every agent in ``sysids`` is alive (hosted ones included); returns
        those still missing."""
        return self._alive.wait_for(sysids, timeout_s)

    def send_marker(self, data: bytes) -> None:
        put(self._marker_pub, data)

    def _take(self, sample: Any, ready: set[int]) -> None:
        key = str(sample.key_expr)
        route = self._routes.get(key)
        stranger = False
        if route is None:
            if key.startswith(self._host_prefix):
                if payload := self._admit(sample, key, None, False):
                    self._markers.append(payload)
                return
            if not (key.startswith(self._tx_prefix) and key.endswith("/tx")):
                return  # a key of the run this host has no use for
            route = self._everyone  # a sender that is no agent of the swarm
            stranger = True
        queues, agents = route
        if not queues:  # the timer's wake key, or a key nobody here listens to
            return
        payload = self._admit(sample, key, route, stranger)
        if not payload:
            return
        if stranger:
            for a in agents:
                self.endpoints[a].strangers_taken += 1
        for q in queues:
            q.append(payload)
        ready.update(agents)

    def poll(self, timeout_s: float) -> tuple[Sequence[int], list[bytes]]:
        """Sort what arrived into the endpoints' queues, waiting up to ``timeout_s`` for the
        first sample; returns the agents that got frames and the host markers."""
        sub = self._fifo
        try_recv = sub.try_recv
        ready: set[int] = set()
        taken = 0
        if self._counts is not None:
            self._next_window()
        # at most MAX_POLL_SAMPLES a call: a flood waits in zenoh's bounded channel instead
        # of growing this host's queues between two consumes
        while taken < MAX_POLL_SAMPLES and (sample := try_recv()) is not None:
            self._take(sample, ready)
            taken += 1
        if not ready and not self._markers and timeout_s > 0 and self._waker is not None:
            deadline = time.monotonic() + timeout_s
            self._waker.arm(deadline)
            try:
                while not ready and not self._markers:
                    try:
                        sample = sub.recv()
                    except Exception:  # the subscriber went away (closed session)
                        break
                    if self._counts is not None:
                        self._next_window()
                    self._take(sample, ready)
                    while taken < MAX_POLL_SAMPLES and (sample := try_recv()) is not None:
                        self._take(sample, ready)
                        taken += 1
                    if time.monotonic() >= deadline:
                        break
            finally:
                self._waker.disarm()
        markers, self._markers = self._markers, []
        return sorted(ready), markers

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._waker is not None:
            self._waker.stop()
        for ep in self.endpoints.values():
            ep.close()
        for name in ("_alive_sub", "_marker_pub", "_wake_pub", "_fifo"):
            entity = getattr(self, name, None)
            if entity is not None:
                undeclare(entity)
        self.session.close()
