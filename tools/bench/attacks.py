"""Benchmark of the attack stages and the proxy (prints figures; not a test).

1. Per-frame cost of each stage on real LOCAL_POSITION_NED frames: the time
   of ``stage.process`` (+ ``poll`` for delay and spoof) minus that of an
   empty pass-through stage, for target frames inside the window (unsigned
   and signed, keyed attacker) and for frames of other senders.
   Target: <= 20 us/frame added.
2. Throughput of ``mavguard proxy`` (a real OS process) with a bias stage
   between two UDP loopback sockets of this script, with a bounded number
   of frames in flight so no socket buffer overflows. Target: >= 20,000
   frames/s. The same between two Zenoh keys (peer sessions on loopback).

Usage: ``python -m tools.bench.attacks [--frames N] [--proxy-frames N]``
"""

from __future__ import annotations

import argparse
import hashlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from agents.config import SigningConfig
from attacks import build_stage, parse_attack_table
from bridge.signing import Signer

KEY = hashlib.sha256(b"bench").digest()
SIGNING = SigningConfig(enabled=True, key=KEY)
AGENTS = (1, 2, 3, 4, 5, 6)
STAGES: dict[str, dict[str, Any]] = {
    "bias": {"kind": "bias", "magnitude": 0.5},
    "noise": {"kind": "noise", "magnitude": 0.2, "seed": 1},
    "drop": {"kind": "drop", "probability": 0.3, "seed": 1},
    "delay": {"kind": "delay", "delay_s": 0.1, "jitter_s": 0.01, "seed": 1},
    "replay": {"kind": "replay", "start_s": 1.0, "record_s": 1.0},
    "spoof": {"kind": "spoof", "magnitude": 1.0, "poison_timestamp": True},
    "node-inbound": {"kind": "node", "via": "inbound", "magnitude": 0.5},
}
PERIOD_NS = 20_000_000


def frames(n: int, sysid: int, *, signed: bool) -> list[bytes]:
    mav = mavlink.MAVLink(None, sysid, 1)
    signer = Signer(KEY) if signed else None
    out = []
    for k in range(n):
        mav.seq = k & 0xFF
        raw = mavlink.MAVLink_local_position_ned_message(
            k * 20, 1.0 + k * 1e-3, 2.0, 0.0, 0.1, 0.2, 0.0).pack(mav)
        out.append(signer.sign(raw, k * PERIOD_NS) if signer else raw)
    return out


class PassThrough:
    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        return [frame]

    def poll(self, t_ns: int) -> list[bytes]:
        return []


def time_stage(stage: Any, data: list[bytes], t0_ns: int, polls: bool) -> float:
    """Seconds per frame of process (+ poll) over ``data``."""
    process, poll = stage.process, stage.poll
    start = time.perf_counter()
    t = t0_ns
    if polls:
        for f in data:
            process(f, t)
            poll(t)
            t += PERIOD_NS
    else:
        for f in data:
            process(f, t)
            t += PERIOD_NS
    return (time.perf_counter() - start) / len(data)


def bench_stages(n: int) -> None:
    print(f"per-frame cost added by each stage ({n} frames, best of 3, us/frame)")
    print(f"  {'stage':<14}{'target':>10}{'target+sig':>12}{'other sysid':>13}")
    data = {False: frames(n, 2, signed=False), True: frames(n, 2, signed=True)}
    other = frames(n, 3, signed=False)
    base = min(time_stage(PassThrough(), data[False], 0, True) for _ in range(3))
    worst = 0.0
    for name, table in STAGES.items():
        spec = parse_attack_table({"target": 2, **table}, agents=AGENTS, duration_s=1e6)
        polls = spec.kind in ("delay", "spoof")
        t0 = 2_000_000_000  # inside every window (replay records before 1 s)
        row = []
        for sample, signed in ((data[False], False), (data[True], True), (other, False)):
            best = float("inf")
            for _ in range(3):
                stage = build_stage(spec, signing=SIGNING if signed else None, seed=1)
                if spec.kind == "replay":  # fill the recording first (0..1 s)
                    for k, f in enumerate(sample[:50]):
                        stage.process(f, k * PERIOD_NS)
                best = min(best, time_stage(stage, sample, t0, polls))
            row.append((best - base) * 1e6)
        worst = max(worst, *row)
        print(f"  {name:<14}{row[0]:>10.2f}{row[1]:>12.2f}{row[2]:>13.2f}")
    verdict = "OK" if worst <= 20.0 else "OVER TARGET"
    print(f"  worst: {worst:.2f} us/frame (target <= 20): {verdict}")


def bench_proxy(n: int, window: int) -> None:
    root = Path(__file__).resolve().parents[2]
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    server.bind(("127.0.0.1", 0))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "proxy", "--listen", "udp:127.0.0.1:0",
         "--forward", f"udp:127.0.0.1:{server.getsockname()[1]}",
         "--attack", "bias:axis=x,magnitude=0.5", "--target", "2"],
        cwd=root, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
        text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        port = int(first.split()[1].rsplit(":", 1)[1])
        addr = ("127.0.0.1", port)
        data = frames(1000, 2, signed=False)
        client.sendto(data[0], addr)  # warm up: the proxy is up and forwarding
        server.settimeout(5)
        server.recvfrom(65535)
        server.setblocking(False)
        sent = received = 0
        start = time.perf_counter()
        deadline = start + 60
        while received < n and time.perf_counter() < deadline:
            while sent < n and sent - received < window:
                client.sendto(data[sent % 1000], addr)
                sent += 1
            try:
                while True:
                    server.recvfrom(65535)
                    received += 1
            except BlockingIOError:
                if sent - received >= window:
                    time.sleep(0)
        elapsed = time.perf_counter() - start
        print(f"proxy throughput with bias (UDP loopback, process, {window} in flight): "
              f"{received / elapsed:,.0f} frames/s ({received}/{n} frames in {elapsed:.2f} s)"
              f" (target >= 20,000): {'OK' if received / elapsed >= 20_000 else 'UNDER'}")
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
        client.close()
        server.close()


def bench_proxy_zenoh(n: int, window: int) -> None:
    import threading

    import zenoh

    from attacks.endpoints import zenoh_config_json

    root = Path(__file__).resolve().parents[2]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "proxy", "--listen", "zenoh:mgbench/in",
         "--forward", "zenoh:mgbench/out", "--zenoh-listen", endpoint,
         "--attack", "bias:axis=x,magnitude=0.5", "--target", "2"],
        cwd=root, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
        text=True)
    received = 0
    cond = threading.Condition()

    def on_sample(sample: Any) -> None:
        nonlocal received
        with cond:
            received += 1
            cond.notify()

    try:
        assert proc.stdout is not None
        proc.stdout.readline()
        session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=(endpoint,))))
        sub = session.declare_subscriber("mgbench/out", on_sample)
        pub = session.declare_publisher("mgbench/in",
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        data = frames(1000, 2, signed=False)
        deadline = time.monotonic() + 20
        while received == 0 and time.monotonic() < deadline:  # until the route is up
            pub.put(data[0])
            with cond:
                cond.wait(0.05)
        with cond:
            base = received
        sent = 0
        start = time.perf_counter()
        while sent < n and time.perf_counter() < start + 60:
            with cond:
                while sent - (received - base) >= window:
                    if not cond.wait(2):
                        break
            pub.put(data[sent % 1000])
            sent += 1
        with cond:
            cond.wait_for(lambda: received - base >= n, timeout=5)
            got = received - base
        elapsed = time.perf_counter() - start
        print(f"proxy throughput with bias (Zenoh peer, process, {window} in flight): "
              f"{got / elapsed:,.0f} frames/s ({got}/{n} frames in {elapsed:.2f} s)")
        sub.undeclare()
        pub.undeclare()
        session.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_000, help="frames per stage timing")
    parser.add_argument("--proxy-frames", type=int, default=200_000)
    parser.add_argument("--window", type=int, default=64, help="frames in flight (proxy)")
    args = parser.parse_args(argv)
    bench_stages(args.frames)
    bench_proxy(args.proxy_frames, args.window)
    bench_proxy_zenoh(args.proxy_frames // 4, args.window)
    return 0


if __name__ == "__main__":
    sys.exit(main())
