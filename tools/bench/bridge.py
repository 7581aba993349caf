"""Benchmark of the MAVLink wire layer against raw pymavlink, raw UDP and raw Zenoh.

Prints, side by side in one run on this machine:

* codec: per-frame cost of raw pymavlink (``msg.pack`` + ``MAVLink.parse_buffer``)
  vs our ``Link.encode`` + ``Link.receive`` (CRC, sender and signature checks,
  counters), unsigned and signed, and the ratio (target <= 1.3x);
* transports: throughput (msgs/s, one 60-byte frame per message) and
  round-trip time median for raw UDP sockets vs
  :class:`~bridge.transport.udp.UdpTransport` and raw Zenoh sessions vs
  :class:`~bridge.transport.zenoh.ZenohTransport`. The raw Zenoh echo answers
  inside the callback; ours goes through ``recv``/``send`` in a thread, as an
  agent does (two extra thread hand-offs). Our subscription is a wildcard
  (``uav/*/tx``), which costs Zenoh itself throughput: the extra raw row shows it.

Usage: ``python -m tools.bench.bridge [--quick]``. Not a test: it only prints.
"""

from __future__ import annotations

import argparse
import queue
import socket
import statistics
import threading
import time

import numpy as np
import zenoh

from agents.config import SigningConfig
from bridge import codec
from bridge.link import Link
from bridge.transport.udp import UdpTransport
from bridge.transport.zenoh import ZenohTransport, zenoh_config
from tools.mesh import free_tcp_port

KEY = bytes(range(32))


# ---------------------------------------------------------------------- codec


def _messages() -> list:
    return [codec.state_message(np.array([1.5, -0.25, 2.0, 0.125]), 2, k, 50) for k in range(64)]


def bench_raw_pymavlink(n: int, signed: bool) -> float:
    """Seconds per frame: pack + advance seq + parse_buffer with pymavlink alone."""
    msgs = _messages()
    tx = codec.MAVLink(None, 1, 1)
    rx = codec.MAVLink(None, 2, 1)
    if signed:
        tx.signing.secret_key = KEY
        tx.signing.sign_outgoing = True
        tx.signing.timestamp = 1
        rx.signing.secret_key = KEY
    got = 0
    t0 = time.perf_counter()
    for k in range(n):
        raw = msgs[k & 63].pack(tx)
        tx.seq = (tx.seq + 1) & 0xFF
        out = rx.parse_buffer(raw)
        if out:
            got += len(out)
    dt = time.perf_counter() - t0
    assert got == n, got
    return dt / n


def bench_link(n: int, signed: bool) -> float:
    """Seconds per frame: our Link.encode + Link.receive."""
    msgs = _messages()
    cfg = SigningConfig(enabled=True, key=KEY) if signed else None
    tx, rx = Link(1, signing=cfg), Link(2, signing=cfg)
    got = 0
    t0 = time.perf_counter()
    for k in range(n):
        t_ns = k * 1_000_000
        got += len(rx.receive(tx.encode(msgs[k & 63], t_ns), t_ns))
    dt = time.perf_counter() - t0
    assert got == n and rx.counters.accepted == n, rx.counters
    return dt / n


# ------------------------------------------------------------------ transports

FRAME = bytes(60)


def _udp_pair() -> tuple[socket.socket, socket.socket]:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
    return a, b


def raw_udp_throughput(n: int, batch: int = 256) -> float:
    a, b = _udp_pair()
    dest = b.getsockname()
    b.settimeout(2.0)
    t0 = time.perf_counter()
    sent = 0
    while sent < n:
        for _ in range(batch):
            a.sendto(FRAME, dest)
        for _ in range(batch):
            b.recv(65535)
        sent += batch
    dt = time.perf_counter() - t0
    a.close()
    b.close()
    return sent / dt


def udp_transport_throughput(n: int, batch: int = 256) -> float:
    with UdpTransport() as a, UdpTransport() as b:
        a.set_peers([b.address])
        t0 = time.perf_counter()
        sent = 0
        while sent < n:
            for _ in range(batch):
                a.send(FRAME)
            got = 0
            while got < batch:
                got += len(b.recv(2.0))
            sent += batch
        return sent / (time.perf_counter() - t0)


def raw_udp_rtt(n: int) -> float:
    a, b = _udp_pair()
    stop = threading.Event()

    def echo() -> None:
        b.settimeout(0.2)
        while not stop.is_set():
            try:
                data, addr = b.recvfrom(65535)
            except TimeoutError:
                continue
            b.sendto(data, addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    a.settimeout(2.0)
    rtts = []
    dest = b.getsockname()
    for _ in range(n):
        t0 = time.perf_counter()
        a.sendto(FRAME, dest)
        a.recv(65535)
        rtts.append(time.perf_counter() - t0)
    stop.set()
    th.join()
    a.close()
    b.close()
    return statistics.median(rtts)


def _transport_rtt(a, b, n: int) -> float:
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            for data in b.recv(0.2):
                b.send(data)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    rtts = []
    for _ in range(n):
        t0 = time.perf_counter()
        a.send(FRAME)
        got: list[bytes] = []
        while not got:
            got = a.recv(2.0)
        rtts.append(time.perf_counter() - t0)
    stop.set()
    th.join()
    return statistics.median(rtts)


def udp_transport_rtt(n: int) -> float:
    with UdpTransport() as a, UdpTransport() as b:
        a.set_peers([b.address])
        b.set_peers([a.address])
        return _transport_rtt(a, b, n)


def _raw_zenoh_pair() -> tuple[zenoh.Session, zenoh.Session]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = zenoh.open(zenoh_config("peer", [ep], []))
    b = zenoh.open(zenoh_config("peer", ["tcp/127.0.0.1:0"], [ep]))
    return a, b


def _matching(status: object) -> bool:
    return bool(getattr(status, "matching", status))


def _wait_matching(pub: zenoh.Publisher) -> None:
    deadline = time.monotonic() + 5.0
    # the stub says bool, zenoh 1.10.2 returns a MatchingStatus with .matching
    while not _matching(pub.matching_status) and time.monotonic() < deadline:
        time.sleep(0.005)


def raw_zenoh_throughput(n: int, wildcard: bool = False) -> float:
    """Raw publisher -> callback subscriber; ``wildcard`` subscribes like our transport."""
    sub_key, pub_key = ("bench/uav/*/tx", "bench/uav/1/tx") if wildcard else ("bench/raw",) * 2
    a, b = _raw_zenoh_pair()
    done = threading.Event()
    count = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()
        count[0] += 1
        if count[0] == n:
            done.set()

    sub = b.declare_subscriber(sub_key, on_sample)
    pub = a.declare_publisher(pub_key, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(pub)
    time.sleep(0.05)
    t0 = time.perf_counter()
    for _ in range(n):
        pub.put(FRAME)
    done.wait(30.0)
    dt = time.perf_counter() - t0
    got = count[0]
    sub.undeclare()
    pub.undeclare()
    a.close()
    b.close()
    return got / dt


def raw_zenoh_rtt(n: int) -> float:
    a, b = _raw_zenoh_pair()
    back: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    pong = b.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
    ping_sub = b.declare_subscriber("bench/ping", lambda s: pong.put(s.payload.to_bytes()))
    pong_sub = a.declare_subscriber("bench/pong", lambda s: back.put(s.payload.to_bytes()))
    ping = a.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(ping)
    _wait_matching(pong)
    rtts = []
    for _ in range(n):
        t0 = time.perf_counter()
        ping.put(FRAME)
        back.get(timeout=2.0)
        rtts.append(time.perf_counter() - t0)
    for e in (ping_sub, pong_sub, ping, pong):
        e.undeclare()
    a.close()
    b.close()
    return statistics.median(rtts)


def _zenoh_transports(run: str) -> tuple[ZenohTransport, ZenohTransport]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohTransport(run, 1, listen=[ep])
    b = ZenohTransport(run, 2, connect=[ep])
    a.wait_for_peers([2], 5.0)
    b.wait_for_peers([1], 5.0)
    time.sleep(0.05)
    return a, b


def zenoh_transport_throughput(n: int) -> float:
    a, b = _zenoh_transports("bench-tput")
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            a.send(FRAME)
        got = 0
        deadline = time.monotonic() + 30.0
        while got < n and time.monotonic() < deadline:
            got += len(b.recv(1.0))
        return got / (time.perf_counter() - t0)
    finally:
        a.close()
        b.close()


def zenoh_transport_rtt(n: int) -> float:
    a, b = _zenoh_transports("bench-rtt")
    try:
        return _transport_rtt(a, b, n)
    finally:
        a.close()
        b.close()


# ------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer iterations")
    args = p.parse_args(argv)
    n = 20_000 if args.quick else 100_000
    repeats = 3 if args.quick else 5
    rtt_n = 500 if args.quick else 2000

    print(f"codec + link, per frame (LOCAL_POSITION_NED, best of {repeats} x {n} frames)")
    print(f"{'':10s} {'raw pymavlink':>14s} {'our Link':>10s} {'ratio':>7s}")
    for signed in (False, True):
        # interleaved, best of each: a load spike from other processes hits both alike
        raws, ourss = [], []
        for _ in range(repeats):
            raws.append(bench_raw_pymavlink(n, signed))
            ourss.append(bench_link(n, signed))
        raw, ours = min(raws), min(ourss)
        label = "signed" if signed else "unsigned"
        print(f"{label:10s} {raw * 1e6:11.2f} us {ours * 1e6:7.2f} us {ours / raw:6.2f}x")

    tn = 50_000 if args.quick else 200_000
    print(f"\ntransports: throughput ({tn} msgs of {len(FRAME)} B) and RTT median ({rtt_n} pings)")
    print(f"{'':24s} {'msgs/s':>10s} {'RTT':>10s}")
    rows = [
        ("raw UDP socket", raw_udp_throughput, raw_udp_rtt),
        ("UdpTransport", udp_transport_throughput, udp_transport_rtt),
        ("raw Zenoh session", raw_zenoh_throughput, raw_zenoh_rtt),
        ("raw Zenoh, uav/*/tx sub", lambda k: raw_zenoh_throughput(k, True), None),
        ("ZenohTransport", zenoh_transport_throughput, zenoh_transport_rtt),
    ]
    for name, tput, rtt in rows:
        rate = max(tput(tn) for _ in range(2))
        r = f"{rtt(rtt_n) * 1e6:7.0f} us" if rtt is not None else ""
        print(f"{name:24s} {rate:10,.0f} {r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
