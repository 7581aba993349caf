"""Attacks through the real proxy over UDP loopback (and Zenoh), received by our Link.

The proxy runs in a thread with a clock the test steps (scenario time is
then exact), between two plain sockets of the test; frames are made by the
bridge Link (signed when the test says so) or by pymavlink directly.
"""

from __future__ import annotations

import hashlib
import io
import math
import socket
import statistics
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agents.config import SigningConfig
from attacks.proxy import Proxy, ProxyConfig
from attacks.spec import AttackSpec, parse_attack_cli
from bridge.link import Link

KEY = hashlib.sha256(b"mavguard-loopback-key").digest()
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
S = 1_000_000_000
MS = 1_000_000


class StepClock:
    """Scenario clock the test moves (the proxy reads it; only the test writes it)."""

    def __init__(self) -> None:
        self.t_ns = 0

    def __call__(self) -> int:
        return self.t_ns


def f32(v: float) -> float:
    return float(np.float32(v))


class Harness:
    """client socket -> proxy (listen) ... proxy (forward) -> server socket, and back."""

    def __init__(self, specs: Sequence[AttackSpec], *, signing: SigningConfig | None = None,
                 real_clock: bool = False) -> None:
        self.server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.server.bind(("127.0.0.1", 0))
        self.clock = StepClock()
        config = ProxyConfig(listen="udp:127.0.0.1:0",
                             forward=f"udp:127.0.0.1:{self.server.getsockname()[1]}",
                             attacks=tuple(specs), signing=signing, quiet=True)
        kw: dict[str, Any] = {} if real_clock else {"clock_ns": self.clock}
        self.proxy = Proxy(config, out=io.StringIO(), **kw)
        self.client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client.bind(("127.0.0.1", 0))
        self.proxy_addr = self.proxy.listen.address  # type: ignore[union-attr]
        self.thread = threading.Thread(target=self.proxy.run, daemon=True)
        self.thread.start()
        assert self.proxy.ready.wait(5)
        self.sent = 0
        self.inbox: dict[socket.socket, list[bytes]] = {self.server: [], self.client: []}

    def _drain(self) -> None:
        for sock, box in self.inbox.items():
            sock.setblocking(False)
            try:
                while True:
                    box.append(sock.recvfrom(65535)[0])
            except BlockingIOError:
                pass
            finally:
                sock.setblocking(True)

    def at(self, t_ns: int) -> None:
        self.clock.t_ns = t_ns

    def send(self, frame: bytes, t_ns: int | None = None) -> None:
        """Send one datagram and wait until the proxy has taken it in."""
        if t_ns is not None:
            self.at(t_ns)
        self.client.sendto(frame, self.proxy_addr)
        self.sent += 1
        deadline = time.monotonic() + 5
        while self.proxy.counters["up_in"] < self.sent:
            assert time.monotonic() < deadline, "proxy did not take the datagram"
            time.sleep(0.0002)
        if self.sent % 32 == 0:
            self._drain()  # keep the socket buffers from overflowing

    def recv(self, sock: socket.socket | None = None, timeout: float = 0.3,
             count: int | None = None) -> list[bytes]:
        """Datagrams until ``count`` arrived or nothing came for ``timeout`` s."""
        sock = sock or self.server
        out = self.inbox[sock]
        self.inbox[sock] = []
        sock.settimeout(timeout)
        while count is None or len(out) < count:
            try:
                out.append(sock.recvfrom(65535)[0])
            except TimeoutError:
                break
        return out

    def close(self) -> None:
        self.proxy.stop()
        self.thread.join(5)
        self.proxy.close()
        self.client.close()
        self.server.close()


@pytest.fixture
def harness() -> Iterator[Any]:
    made: list[Harness] = []

    def make(specs: Sequence[AttackSpec], **kw: Any) -> Harness:
        h = Harness(specs, **kw)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def lpn(link: Link, t_ns: int, x: float = 1.0, y: float = 2.0) -> bytes:
    msg = mavlink.MAVLink_local_position_ned_message(t_ns // MS, x, y, 0.0, 0.1, -0.2, 0.0)
    return link.encode(msg, t_ns)


def heartbeat(link: Link, t_ns: int) -> bytes:
    return link.encode(mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3), t_ns)


def xs(receiver: Link, frames: list[bytes], t_ns: int = 0) -> list[tuple[int, float]]:
    out = []
    for f in frames:
        for m in receiver.receive(f, t_ns):
            if m.msg.get_type() == "LOCAL_POSITION_NED":
                out.append((m.sysid, m.msg.x))
    return out


def pymavlink_xs(frames: list[bytes]) -> list[tuple[int, int, float]]:
    """(wire version, sysid, x) of each LOCAL_POSITION_NED, decoded by pymavlink (v1 or v2)."""
    out = []
    for f in frames:
        for m in mavlink.MAVLink(None, 255, 1).parse_buffer(f) or []:
            if m.get_type() == "LOCAL_POSITION_NED":
                out.append((1 if f[0] == 0xFE else 2, m.get_srcSystem(), m.x))
    return out


def attack(text: str, target: int | None = 2) -> AttackSpec:
    return parse_attack_cli(text, target=target)


def test_bias_window_and_sysid_filter(harness: Any) -> None:
    h = harness([attack("bias:axis=x,magnitude=0.5,start_s=1,stop_s=2")])
    uav2, uav3, gcs = Link(2), Link(3), Link(255)
    expected = []
    for t in (0, S // 2, S, 3 * S // 2, 2 * S - 1, 2 * S, 3 * S):
        h.send(lpn(uav2, t), t)
        h.send(lpn(uav3, t), t)
        h.send(heartbeat(uav2, t), t)
        inside = S <= t < 2 * S
        expected += [(2, f32(1.5) if inside else 1.0), (3, 1.0)]
    got = h.recv(count=21)
    assert len(got) == 21
    assert xs(gcs, got) == expected
    assert gcs.counters.accepted == 21 and gcs.counters.rejected == 0


def test_keyless_bias_rejected_keyed_accepted(harness: Any) -> None:
    for keyed in (False, True):
        h = harness([attack(f"bias:magnitude=0.5,keyed={str(keyed).lower()}")], signing=SIGNING)
        uav2, gcs = Link(2, signing=SIGNING), Link(255, signing=SIGNING)
        n = 40
        for k in range(n):
            t = k * 20 * MS
            h.send(lpn(uav2, t), t)
            h.send(heartbeat(uav2, t), t)
        got = h.recv(count=2 * n)
        assert len(got) == 2 * n
        positions = xs(gcs, got, n * 20 * MS)
        c = gcs.counters
        if keyed:
            assert positions == [(2, f32(1.5))] * n
            assert c.accepted == 2 * n and c.rejected == 0
        else:
            assert positions == []
            assert c.bad_signature == n and c.accepted == n  # heartbeats pass
            assert c.rejected == n and c.bad_crc == 0


def test_drop_rate_binomial(harness: Any) -> None:
    p, n = 0.3, 2000
    h = harness([attack("drop:probability=0.3,seed=5")])
    uav2, uav4 = Link(2), Link(4)
    for k in range(n):
        h.send(lpn(uav2, k * MS), k * MS)
    h.send(lpn(uav4, n * MS), n * MS)  # other sender: never dropped
    got = h.recv(timeout=0.5)
    from_2 = sum(1 for f in got if f[5] == 2)
    assert sum(1 for f in got if f[5] == 4) == 1
    sigma = math.sqrt(n * p * (1 - p))
    assert abs((n - from_2) - n * p) < 4.5 * sigma


def test_delay_exact_in_scenario_time(harness: Any) -> None:
    h = harness([attack("delay:delay_s=0.1,start_s=1")])
    uav2 = Link(2)
    early = lpn(uav2, 0)
    h.send(early, 0)
    assert h.recv(count=1) == [early]  # before the window: no delay
    frame = lpn(uav2, S)
    h.send(frame, S)
    assert h.recv(timeout=0.2) == []
    h.at(S + 100 * MS - 1)
    assert h.recv(timeout=0.15) == []
    h.at(S + 100 * MS)
    assert h.recv(count=1, timeout=2) == [frame]


def test_delay_latency_real_clock(harness: Any) -> None:
    h = harness([attack("delay:delay_s=0.1")], real_clock=True)
    uav2 = Link(2)
    lat = []
    for k in range(5):
        t0 = time.monotonic()
        h.client.sendto(lpn(uav2, k * 20 * MS), h.proxy_addr)
        got = h.recv(count=1, timeout=2)
        lat.append(time.monotonic() - t0)
        assert len(got) == 1
    assert 0.1 <= min(lat) and statistics.median(lat) < 0.13


def test_replay_repeats_recorded_content(harness: Any) -> None:
    h = harness([attack("replay:start_s=1,stop_s=2,record_s=0.2")])
    uav2, gcs = Link(2), Link(255)
    for k in range(50):  # 0..0.98 s, x = k
        h.send(lpn(uav2, k * 20 * MS, x=float(k)), k * 20 * MS)
    before = xs(gcs, h.recv(count=50))
    assert [x for _, x in before] == [float(k) for k in range(50)]
    for k in range(50, 80):
        h.send(lpn(uav2, k * 20 * MS, x=float(k)), k * 20 * MS)
    got = h.recv(count=30)
    msgs = [m.msg for f in got for m in gcs.receive(f, 0)]
    assert [m.x for m in msgs] == [float(40 + i % 10) for i in range(30)]
    assert [m.time_boot_ms for m in msgs] == [k * 20 for k in range(50, 80)]
    h.send(lpn(uav2, 2 * S, x=99.0), 2 * S)
    assert xs(gcs, h.recv(count=1)) == [(2, 99.0)]


def test_noise_statistics(harness: Any) -> None:
    n, std = 1500, 0.2
    h = harness([attack(f"noise:axis=y,magnitude={std},seed=9")])
    uav2, gcs = Link(2), Link(255)
    for k in range(n):
        h.send(lpn(uav2, k * MS, x=1.0, y=2.0), k * MS)
    msgs = [m.msg for f in h.recv(count=n) for m in gcs.receive(f, 0)]
    assert len(msgs) == n
    dy = [m.y - 2.0 for m in msgs]
    assert all(m.x == 1.0 for m in msgs)
    assert abs(statistics.fmean(dy)) < 4 * std / math.sqrt(n)
    assert abs(statistics.stdev(dy) / std - 1) < 0.08


def test_node_inbound_alters_neighbour_states_only(harness: Any) -> None:
    h = harness([attack("node:via=inbound,magnitude=-0.25")])
    gcs = Link(255)
    for sysid in (1, 2, 3):
        h.send(lpn(Link(sysid), 0), 0)
    assert sorted(xs(gcs, h.recv(count=3))) == [(1, 0.75), (2, 1.0), (3, 0.75)]


def test_poisoning_spoofer_rejected_genuine_accepted(harness: Any) -> None:
    h = harness([attack("spoof:poison_timestamp=true,magnitude=3")], signing=SIGNING)
    uav2, gcs = Link(2, signing=SIGNING), Link(1, signing=SIGNING)
    got: list[bytes] = []
    for k in range(25):
        t = k * 20 * MS
        h.send(lpn(uav2, t), t)
        got += h.recv(count=2, timeout=0.1)
    got += h.recv(timeout=0.2)
    forged = [f for f in got if f[-12:-6] == b"\xff" * 6]
    assert len(forged) >= 10 and all(f[5] == 2 for f in forged)
    positions = xs(gcs, got, 25 * 20 * MS)
    assert positions == [(2, 1.0)] * 25  # every genuine frame accepted, no forgery
    assert gcs.counters.bad_signature == len(forged)
    assert gcs.counters.stale_timestamp == 0


def test_keyed_spoof_accepted_with_offset(harness: Any) -> None:
    h = harness([attack("spoof:keyed=true,magnitude=3")], signing=SIGNING)
    uav2, gcs = Link(2, signing=SIGNING), Link(1, signing=SIGNING)
    got: list[bytes] = []
    for k in range(10):
        t = k * 20 * MS
        h.send(lpn(uav2, t), t)
        got += h.recv(count=2, timeout=0.1)
    positions = xs(gcs, got, 10 * 20 * MS)
    assert positions.count((2, 1.0)) == 10 and positions.count((2, 4.0)) >= 5
    assert gcs.counters.rejected == 0


def test_replies_flow_back_through_the_down_chain(harness: Any) -> None:
    h = harness([attack("bias:magnitude=0.5")])
    h.send(lpn(Link(3), 0), 0)
    (first,) = h.recv(count=1)
    h.server.settimeout(1)
    h.client.sendto(lpn(Link(2), 0), h.proxy_addr)
    data, proxy_forward_addr = h.server.recvfrom(65535)
    h.server.sendto(lpn(Link(2), 0, x=7.0), proxy_forward_addr)
    h.server.sendto(lpn(Link(5), 0, x=7.0), proxy_forward_addr)
    back = h.recv(h.client, count=2, timeout=2)
    assert xs(Link(255), back) == [(2, 7.5), (5, 7.0)]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_mavutil_clients_on_both_sides(harness: Any) -> None:
    from pymavlink import mavutil

    h = harness([attack("bias:axis=x,magnitude=0.5")])
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{h.proxy_addr[1]}",
                                        source_system=2, dialect="common")
    try:
        client.mav.local_position_ned_send(100, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)
        (out,) = h.recv(count=1, timeout=2)  # mavutil speaks MAVLink 1 by default
        assert pymavlink_xs([out]) == [(1, 2, 1.5)]
        h.server.settimeout(1)
        client.mav.local_position_ned_send(120, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)
        _, forward_addr = h.server.recvfrom(65535)
        h.server.sendto(lpn(Link(2), 0, x=-1.0), forward_addr)
        msg = client.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=3)
        assert msg is not None and msg.get_srcSystem() == 2 and msg.x == -0.5
    finally:
        client.close()


def test_mavutil_udpin_on_the_forward_side() -> None:
    from pymavlink import mavutil

    port = free_port()
    server = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    config = ProxyConfig(listen="udp:127.0.0.1:0", forward=f"udp:127.0.0.1:{port}",
                         attacks=(attack("bias:axis=y,magnitude=-1"),), quiet=True)
    proxy = Proxy(config, out=io.StringIO())
    thread = threading.Thread(target=proxy.run, daemon=True)
    thread.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sender.sendto(lpn(Link(2), 0, y=2.0), proxy.listen.address)  # type: ignore[union-attr]
        msg = server.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=3)
        assert msg is not None and msg.y == 1.0 and msg.x == 1.0
    finally:
        proxy.stop()
        thread.join(5)
        proxy.close()
        sender.close()
        server.close()


def test_zenoh_to_zenoh_proxy() -> None:
    import zenoh

    from attacks.endpoints import zenoh_config_json

    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    config = ProxyConfig(listen="zenoh:mgtest/in", forward="zenoh:mgtest/out",
                         attacks=(attack("bias:magnitude=0.5"),), zenoh_listen=(endpoint,),
                         quiet=True)
    proxy = Proxy(config, out=io.StringIO())
    thread = threading.Thread(target=proxy.run, daemon=True)
    thread.start()
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample: Any) -> None:
        got.append(sample.payload.to_bytes())
        arrived.set()

    session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=(endpoint,))))
    try:
        sub = session.declare_subscriber("mgtest/out", on_sample)
        pub = session.declare_publisher("mgtest/in")
        frame = lpn(Link(2), 0)
        deadline = time.monotonic() + 10
        while not arrived.is_set() and time.monotonic() < deadline:
            pub.put(frame)
            arrived.wait(0.1)
        assert got, "nothing came through the Zenoh proxy"
        assert xs(Link(255), got[:1]) == [(2, 1.5)]
        sub.undeclare()
        pub.undeclare()
    finally:
        session.close()
        proxy.stop()
        thread.join(5)
        proxy.close()
