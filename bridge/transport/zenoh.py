"""Zenoh transport: one Zenoh session per agent, one key expression per sender.

Key expressions (one function builds each)::

    mavguard/{run_id}/uav/{sysid}/tx     every frame agent sysid sends   (keyexpr)
    mavguard/{run_id}/uav/*/tx           what every agent subscribes to  (subscription_keyexpr)
    mavguard/{run_id}/uav/{sysid}/wide   its swarm-wide frames again     (wide_keyexpr)
    mavguard/{run_id}/alive/{sysid}      liveliness token of an agent    (liveliness_keyexpr)

With ``neighbours`` given (realtime agents), an agent subscribes to its neighbours'
``tx`` keys only (and those of the senders in ``also``, such as a ground-station
relay), plus ``uav/*/wide`` for the accusations and graph changes of
everybody else (samples of its neighbours on ``wide`` are dropped: they came on
``tx``); the runtime then puts a tick's swarm-wide frames on ``wide`` too
(:meth:`ZenohTransport.use_wide`). Each receiver still sees an in-order
subsequence of a sender's frames.

Session configuration (:func:`zenoh_config`): ``mode`` (peer by default),
explicit ``listen/endpoints`` and ``connect/endpoints``,
``scouting/multicast/enabled = false`` (loopback only, nothing leaks to the
LAN), ``scouting/gossip/enabled = true`` and ``scouting/delay = 0`` (the
default 500 ms of scouting at open is useless with explicit endpoints and made
a router open in 0.5 s instead of 5 ms). Publications use congestion control
BLOCK (the default DROP loses frames under load) and are not express.

Meshing N peers through one hub endpoint (measured with zenoh 1.10.2, see
``tests/test_bridge_transport.py``): the hub is either a router
(:func:`open_router`, a Python session with ``mode = "router"``) or any peer
listening on a fixed endpoint ``tcp/127.0.0.1:PORT``. Every other peer
connects to the hub AND listens itself (``tcp/127.0.0.1:0`` is enough: the OS
picks the port and gossip advertises the real one). Gossip then tells every
peer about the others and they connect directly: a full mesh. A peer that does
not listen can only reach the hub (peer hub) or, through a router, nobody at
all; so a peer with an empty ``listen`` list listens on ``tcp/127.0.0.1:0``.
Clients (``mode = "client"``) connected to a router also work (the router
forwards everything).

A Zenoh subscriber DOES receive its own session's publications by default; an
agent's publishers are declared with ``allowed_destination = Locality.REMOTE``
(and the sparse subscribers with ``allowed_origin = Locality.REMOTE``) so an
agent never gets its own frames back.

Receive path (measured with ``tools/bench/zenoh.py``): with the wildcard
subscription (lockstep) samples go into a zenoh ``FifoChannel`` that ``recv``
drains from the calling thread (``try_recv``), blocking in the channel's
``recv()`` when there is nothing yet. Zenoh's threads then never run Python
nor wait for the GIL: a Python callback runs on a thread of zenoh-python's
own per sample (its GIL hand-offs: 19-20 context switches per process and
lockstep tick, against 6-8). The channel's ``recv()`` has no timeout: a small
timer thread (:class:`ReceiveTimer`) puts an empty sample on a session-local key
matching the subscription (``uav/wake/tx``, never sent to other sessions)
when an armed deadline passes; empty samples carry no frame and are dropped
(so is an empty ``send``). The timer sleeps towards the earliest armed
deadline and is only notified when a new deadline is earlier than that, so
back-to-back ticks do not wake it. Sparse subscriptions (one subscriber per
neighbour, realtime) keep Python callbacks into a deque (several channels
cannot be waited on at once).

Zenoh's own threads (:data:`ZENOH_RUNTIME`): in a process whose first session
is a lockstep transport, every zenoh runtime is handed over to one worker
thread, unless ``ZENOH_RUNTIME`` is set in the environment (zenoh's default:
rx 2 threads, tx, app, acceptor, net one each; the wake-ups between them were
the cost). Realtime agents keep the default (a loaded machine showed no clear
difference in deadline misses, so nothing changed there).

Measured on 2 shared cores, old -> new, interleaved: the 6-process lockstep
exchange alone 320 [302-365] -> 169 [159-174] us CPU per agent-tick (one
runtime thread alone: 185 [180-202]); lockstep hexagon agents (60 s) 834-963
-> 719-794 us, of which zenoh's threads 316-379 -> 248-282 and the callback
thread 59-69 -> 0-9. Tried and dropped: the unicast ``lowlatency`` transport
(30-40 threads, ``put`` writes the sockets on the caller: more CPU; hangs with
one runtime thread), tx batching off (hangs with one runtime thread), qos
off, shared memory off, express publishers, ``Callback(indirect=False)``
(runs on zenoh's thread but waits for the GIL): no gain beyond the noise.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import zenoh

from agents.errors import ConfigError, TransportError
from bridge.transport.base import TransportBase

KEY_ROOT = "mavguard"
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"
ZENOH_RUNTIME = ("(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
                 "acc: (handover: app), net: (handover: app))")
"""``ZENOH_RUNTIME`` (RON, read by zenoh when it first starts its runtimes in a
process) of lockstep agents: every runtime handed over to one worker thread."""
FIFO_CAPACITY = 1 << 22
"""Samples the lockstep receive channel holds. Memory is taken as samples queue, not up
front. A full channel blocks zenoh's thread, and a publisher blocked that long has its
link closed by zenoh: frames are lost. With 65 536 a burst of 100 000 undrained frames
lost a third of them; lockstep agents drain every tick, but a slow consumer must not lose
frames silently, hence the margin (a 200 000-frame burst: 146 MB resident, all delivered)."""
WAKE_SYSID = "wake"
"""Sender field of the session-local key the receive timer puts empty samples on."""
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_run_id(run_id: str) -> str:
    if not _RUN_ID.match(run_id):
        raise ConfigError(f"run id must be letters, digits, '_', '.', '-': got {run_id!r}")
    return run_id


def keyexpr(run_id: str, sysid: int) -> str:
    """Key expression agent ``sysid`` publishes its frames on."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/uav/{int(sysid)}/tx"


def subscription_keyexpr(run_id: str) -> str:
    """Key expression every agent of run ``run_id`` subscribes to."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/uav/*/tx"


def keyexpr_wake(run_id: str) -> str:
    """Session-local key the receive timer wakes ``recv`` on (matches
    :func:`subscription_keyexpr`; its publisher never reaches other sessions)."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/uav/{WAKE_SYSID}/tx"


def wide_keyexpr(run_id: str, sysid: int | str = "*") -> str:
    """Key expression of agent ``sysid``'s swarm-wide frames (``*``: everybody's)."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/uav/{sysid}/wide"


def liveliness_keyexpr(run_id: str, sysid: int | str = "*") -> str:
    """Liveliness token of agent ``sysid`` (``*``: all agents of the run)."""
    return f"{KEY_ROOT}/{check_run_id(run_id)}/alive/{sysid}"


def zenoh_config(
    mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> zenoh.Config:
    """Session configuration: mode, explicit endpoints, multicast scouting off, gossip on."""
    if mode not in ("peer", "router", "client"):
        raise ConfigError(f"zenoh mode must be peer, router or client, got {mode!r}")
    for ep in (*listen, *connect):
        if "/" not in ep:
            raise ConfigError(f"zenoh endpoint must look like tcp/HOST:PORT, got {ep!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    # no time set aside for scouting at open: the endpoints are explicit (500 ms otherwise)
    conf.insert_json5("scouting/delay", "0")
    return conf


def put(publisher: Any, data: bytes) -> None:
    """``publisher.put(data)`` with zenoh's errors as :class:`TransportError`."""
    try:
        publisher.put(data)
    except Exception as exc:
        raise TransportError(f"Zenoh put failed: {exc}") from exc


def open_session(conf: zenoh.Config, runtime: str | None = None) -> zenoh.Session:
    """``zenoh.open`` with errors as :class:`TransportError`.

    ``runtime``: the ``ZENOH_RUNTIME`` value (RON) the session is opened with, unless
    the environment sets one; zenoh reads it once, when the first session of the
    process starts its runtimes, so it only matters for that one. The environment
    is restored afterwards (child processes do not inherit it)."""
    if runtime is None or "ZENOH_RUNTIME" in os.environ:
        return _open(conf)
    os.environ["ZENOH_RUNTIME"] = runtime
    try:
        return _open(conf)
    finally:
        del os.environ["ZENOH_RUNTIME"]


def _open(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError and friends
        raise TransportError(f"cannot open Zenoh session: {exc}") from exc


def open_router(listen: Sequence[str]) -> zenoh.Session:
    """A Zenoh router (Python session in router mode) listening on ``listen``; close() it."""
    if not listen:
        raise ConfigError("a router needs at least one listen endpoint")
    return open_session(zenoh_config("router", listen, ()))


class AliveSet:
    """The agents of a run whose liveliness tokens (``alive/{sysid}``) are up: the
    callback of a liveliness subscriber (``history=True``) and a bounded wait."""

    def __init__(self) -> None:
        self._alive: set[int] = set()
        self._changed = threading.Condition()

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            sysid = int(str(sample.key_expr).rsplit("/", 1)[1])
        except ValueError:
            return
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(sysid)
            else:
                self._alive.discard(sysid)
            self._changed.notify_all()

    def snapshot(self) -> frozenset[int]:
        with self._changed:
            return frozenset(self._alive)

    def wait_for(self, wanted: Iterable[int], timeout_s: float) -> frozenset[int]:
        """Wait until every sysid in ``wanted`` is alive; returns those still missing."""
        wanted = set(wanted)
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not wanted <= self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            return frozenset(wanted - self._alive)


class ZenohTransport(TransportBase):
    """One agent's Zenoh session: publishes on ``keyexpr(run_id, sysid)``, hears the rest.

    Parameters
    ----------
    run_id
        Separates concurrent runs on one Zenoh network.
    sysid
        The agent's MAVLink system id (its key expression; the sender identity
        receivers use is still the sysid inside each frame).
    listen, connect
        Explicit endpoints such as ``tcp/127.0.0.1:7447``. An empty ``listen``
        in peer mode becomes ``[tcp/127.0.0.1:0]`` (see the module docstring).
    mode
        ``"peer"`` (default) or ``"client"`` (needs a router in ``connect``).
    """

    def __init__(
        self,
        run_id: str,
        sysid: int,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        mode: str = "peer",
        neighbours: Sequence[int] | None = None,
        also: Sequence[int] = (),
    ) -> None:
        super().__init__()
        self.run_id = check_run_id(run_id)
        self.sysid = int(sysid)
        self.key = keyexpr(run_id, sysid)
        if mode == "peer" and not listen:
            listen = [DEFAULT_PEER_LISTEN]
        # sparse subscriptions: zenoh's callback thread appends, recv() pops; the
        # condition is only touched when recv() is actually waiting
        self._queue: deque[bytes] = deque()
        self._waiting = False
        self._want = 1
        self._arrived = threading.Condition()
        self._alive = AliveSet()
        self.neighbours = None if neighbours is None else frozenset(int(k) for k in neighbours)
        self._nbrs = self.neighbours or frozenset()
        # lockstep (wildcard subscription): zenoh's runtimes on one thread (module docstring)
        self.session = open_session(zenoh_config(mode, listen, connect),
                                    ZENOH_RUNTIME if self.neighbours is None else None)
        remote = zenoh.Locality.REMOTE
        block = zenoh.CongestionControl.BLOCK
        self._subs: list[Any] = []
        self._wide_pub: Any = None
        self._fifo: Any = None
        self._wake_pub: Any = None
        self._waker: ReceiveTimer | None = None
        try:
            if self.neighbours is None:
                # one channel drained by recv(); local samples are the timer's wakes only
                # (this session's frames are published to remote sessions alone)
                self._fifo = self.session.declare_subscriber(
                    subscription_keyexpr(run_id), zenoh.handlers.FifoChannel(FIFO_CAPACITY))
                self._subs.append(self._fifo)
                self._wake_pub = self.session.declare_publisher(
                    keyexpr_wake(run_id), allowed_destination=zenoh.Locality.SESSION_LOCAL)
                self._waker = ReceiveTimer(self._wake_pub)
            else:
                for k in sorted(self.neighbours | {int(j) for j in also}):
                    self._subs.append(self.session.declare_subscriber(
                        keyexpr(run_id, k), self._on_sample, allowed_origin=remote))
                self._subs.append(self.session.declare_subscriber(
                    wide_keyexpr(run_id), self._on_wide, allowed_origin=remote))
                self._wide_pub = self.session.declare_publisher(
                    wide_keyexpr(run_id, self.sysid), congestion_control=block, express=False,
                    allowed_destination=remote)
            self._publisher = self.session.declare_publisher(
                self.key, congestion_control=block, express=False, allowed_destination=remote
            )
            self._tx_pub = self._publisher
            liveliness = self.session.liveliness()
            self._alive_sub = liveliness.declare_subscriber(
                liveliness_keyexpr(run_id), self._alive.on_sample, history=True
            )
            self._token = liveliness.declare_token(liveliness_keyexpr(run_id, self.sysid))
        except Exception as exc:
            if self._waker is not None:
                self._waker.stop()
            self.session.close()
            raise TransportError(f"cannot declare Zenoh entities: {exc}") from exc

    # zenoh callbacks run on zenoh's threads: keep them tiny
    def _on_sample(self, sample: zenoh.Sample) -> None:
        q = self._queue
        q.append(sample.payload.to_bytes())
        if self._waiting and len(q) >= self._want:
            with self._arrived:
                self._arrived.notify()

    def _on_wide(self, sample: zenoh.Sample) -> None:
        try:
            sender = int(str(sample.key_expr).rsplit("/", 2)[-2])
        except ValueError:
            return
        if sender not in self._nbrs:  # a neighbour's swarm-wide frames came on tx
            self._on_sample(sample)

    def use_wide(self, wide: bool) -> None:
        """Send the next frames on this agent's ``wide`` key (True) or ``tx`` key (False).

        Only with ``neighbours`` (sparse subscriptions); otherwise a no-op."""
        if self._wide_pub is not None:
            self._publisher = self._wide_pub if wide else self._tx_pub

    @property
    def alive_peers(self) -> frozenset[int]:
        """Sysids of the other agents of this run whose sessions are up (liveliness)."""
        return self._alive.snapshot() - {self.sysid}

    def wait_for_peers(self, sysids: Iterable[int], timeout_s: float) -> frozenset[int]:
        """Wait until every sysid in ``sysids`` is alive; returns those still missing."""
        return self._alive.wait_for(set(sysids) - {self.sysid}, timeout_s)

    def send(self, data: bytes) -> None:
        if self.closed:
            raise TransportError("send on a closed Zenoh transport")
        put(self._publisher, data)
        self.frames_sent += 1

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        """All frames queued, waiting up to ``timeout_s`` for the first one, or for
        ``want`` of them (this thread wakes once per arrival burst, not per sample)."""
        if self.closed:
            raise TransportError("recv on a closed Zenoh transport")
        need = max(1, want)
        if self._fifo is not None:
            return self._recv_fifo(timeout_s, need)
        q = self._queue
        # (fewer than want queued, say the first of a burst arrived before this call:
        # wait for the rest too, not only while the queue is empty)
        if len(q) < need and timeout_s > 0:
            deadline = time.monotonic() + timeout_s
            with self._arrived:
                self._want = need
                self._waiting = True  # set before looking at q: no lost wake-up
                # a wake-up meant for an earlier call (a sample's callback that saw that
                # call's smaller want and took the lock late) must not end this wait
                while len(q) < need and (left := deadline - time.monotonic()) > 0:
                    self._arrived.wait(left)
                self._waiting = False
        popleft = q.popleft
        out = [popleft() for _ in range(len(q))]
        self.frames_received += len(out)
        return out

    def _recv_fifo(self, timeout_s: float, want: int) -> list[bytes]:
        sub = self._fifo
        try_recv = sub.try_recv
        out: list[bytes] = []
        append = out.append
        while (sample := try_recv()) is not None:
            if payload := sample.payload.to_bytes():  # empty: a timer wake, no frame
                append(payload)
        if len(out) < want and timeout_s > 0:  # (the first of a burst may be in already)
            waker = self._waker
            assert waker is not None
            deadline = time.monotonic() + timeout_s
            waker.arm(deadline)
            try:
                while True:
                    try:
                        sample = sub.recv()
                    except Exception:  # the subscriber went away (closed session)
                        break
                    if payload := sample.payload.to_bytes():
                        append(payload)
                    while (sample := try_recv()) is not None:
                        if payload := sample.payload.to_bytes():
                            append(payload)
                    if len(out) >= want or time.monotonic() >= deadline:
                        break
            finally:
                waker.disarm()
        self.frames_received += len(out)
        return out

    def close(self) -> None:
        if self.closed:
            return
        super().close()
        if self._waker is not None:
            self._waker.stop()
        for entity in (self._token, self._alive_sub, self._tx_pub, self._wide_pub,
                       self._wake_pub, *self._subs):
            if entity is not None:
                undeclare(entity)
        self.session.close()


class ReceiveTimer:
    """Timer thread of the FIFO receive path: puts an empty sample on ``publisher``
    (session-local, matched by the receive subscription) once an armed deadline
    has passed, so a ``recv()`` blocked in the channel returns.

    The thread sleeps towards the earliest deadline it knows of; :meth:`arm` only
    notifies it when the new deadline is earlier than that (or it sleeps with
    none), so a receiver arming a later deadline every tick costs a lock, not a
    wake-up. A wake that comes late (the receiver already returned) is an empty
    sample the next ``recv`` drops.
    """

    def __init__(self, publisher: Any) -> None:
        self._publisher = publisher
        self._cond = threading.Condition(threading.Lock())
        self._deadline: float | None = None  # armed by the receiver (monotonic s)
        self._sleeping_until: float | None = None  # None: waiting for an arm
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="zenoh-recv-timer", daemon=True)
        self._thread.start()

    def arm(self, deadline: float) -> None:
        with self._cond:
            self._deadline = deadline
            until = self._sleeping_until
            if until is None or deadline < until:
                self._cond.notify()

    def disarm(self) -> None:
        self._deadline = None  # a plain store: the thread re-reads it under the lock

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        cond = self._cond
        cond.acquire()
        try:
            while not self._stopped:
                deadline = self._deadline
                if deadline is None:
                    self._sleeping_until = None
                    cond.wait()
                    continue
                left = deadline - time.monotonic()
                if left > 0:
                    self._sleeping_until = deadline
                    cond.wait(left)
                    continue
                self._deadline = None
                self._sleeping_until = None
                cond.release()  # never hold the lock inside zenoh
                try:
                    self._publisher.put(b"")
                except Exception:  # session closing
                    return
                finally:
                    cond.acquire()
        finally:
            cond.release()


def undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:  # already gone with the session
        pass
