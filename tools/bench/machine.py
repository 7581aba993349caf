"""What this machine can hold in real time, without mavguard: prints figures.

Issue 3 asks for the largest swarm that holds 50 Hz with < 1 % deadline misses
(target >= 50 agents) and a p99 state-to-neighbour latency <= 5 ms. This
script measures the floor under those figures that no agent code can go below:
``N`` bare processes, one UDP socket each on loopback, ticking at ``rate`` Hz
from a common start time. At tick *k* a process sleeps until the tick starts,
sends a small datagram (its id, *k*) to its two ring neighbours (the paper's
cycle graph), burns ``W`` µs of CPU (a stand-in for the agent's step), and at
3/4 of the period, the realtime agents' consume point, looks for both
neighbours' tick-*k* datagrams: one missing is a deadline miss, counted as
the agents count theirs (per neighbour input). Printed per (N, W):

* wake-up lateness (actual wake - tick start), p50 / p99 / max, ms;
* state-to-neighbour latency (the receiver's clock when it drained the
  datagram - the sender's tick start; drained at every wake-up, so it is an
  upper bound), p50 / p99, ms;
* deadline misses, % of neighbour inputs;
* CPU per process-tick (getrusage of the children), ms.

Then, per ``W``, the largest ``N`` under 1 % misses. Compare ``W`` with the
CPU an agent spends per realtime tick (``runtime.cpu_ms_per_agent_tick`` in a
realtime ``report.json``).

Usage::

    python -m tools.bench.machine [--sizes 6,12,24,50] [--work-us 0,300,1000]
                                  [--duration 4] [--rate 50]

Children lower their niceness to -10 when allowed, as realtime agents do. Run
it on a quiet machine: other load shows in every figure.

``--lockstep`` measures the floor under the lockstep target instead (issue 3:
steady state >= 20x real time): ``N`` bare processes, pinned round robin to the
cores as lockstep agents pin themselves, run a barrier as fast as they can. At
tick *k* a process sends one datagram to each of its ``fan-out`` peers (the
broadcast with its marker), blocks until it holds the tick-*k* datagram of
every peer it waits for (the barrier), then burns ``W`` µs of CPU (the step,
whose result the next tick broadcasts): the order of an agent's tick.
``all``: every other process (what mavguard's lockstep does today: every agent
waits for every live agent's marker); ``ring``: its two cycle-graph neighbours
only. Printed per (N, fan-out, W): ticks per second of the slowest process, the
speed-up over real time at ``rate`` Hz, CPU per process-tick and the context
switches per process-tick. Compare ``W`` with the
step cost of one agent in one process (``bench_swarm``'s in-process figure,
about 0.14 ms)::

    python -m tools.bench.machine --lockstep [--sizes 6] [--work-us 0,140,250]
                                  [--fanout all,ring] [--ticks 2000]
"""

from __future__ import annotations

import argparse
import os
import resource
import select
import socket
import statistics
import time
from multiprocessing import get_context
from typing import Any

REALTIME_NICE = -10


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def _loopback_sockets(n: int) -> tuple[list[socket.socket], list[int]]:
    """``n`` UDP sockets bound to ports the system picks on 127.0.0.1, and the ports."""
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    return socks, [s.getsockname()[1] for s in socks]


def _collect(procs: list[Any], pipes: list[Any], socks: list[socket.socket],
             deadline: float) -> list[Any]:
    """What each child sent by ``deadline`` (monotonic s); every child joined (killed when
    still running: only these, by their handles), the sockets closed."""
    results = []
    for p, pipe in zip(procs, pipes, strict=True):
        if pipe.poll(max(0.1, deadline - time.monotonic())):
            results.append(pipe.recv())
        p.join(timeout=max(0.1, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(timeout=2)
    for s in socks:
        s.close()
    return results


def _child(idx: int, n: int, sock: socket.socket, ports: list[int], start_ns: int,
           ticks: int, period_ns: int, work_ns: int, conn: Any) -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, REALTIME_NICE)
    except OSError:
        pass
    peers = [("127.0.0.1", ports[(idx - 1) % n]), ("127.0.0.1", ports[(idx + 1) % n])]
    got: dict[int, set[int]] = {}
    wake_late: list[float] = []
    latency: list[float] = []
    misses = 0
    now = time.monotonic_ns

    def drain() -> None:
        t = now()
        while True:
            try:
                data = sock.recv(64)
            except BlockingIOError:
                return
            sender, tick = int.from_bytes(data[:2], "little"), int.from_bytes(data[2:6], "little")
            got.setdefault(tick, set()).add(sender)
            latency.append((t - (start_ns + tick * period_ns)) / 1e6)

    def sleep_until(t_ns: int) -> None:
        while True:
            left = t_ns - now()
            if left <= 0:
                return
            select.select([sock], [], [], left / 1e9)
            drain()

    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    for k in range(ticks):
        t_k = start_ns + k * period_ns
        sleep_until(t_k)
        wake_late.append((now() - t_k) / 1e6)
        msg = idx.to_bytes(2, "little") + k.to_bytes(4, "little")
        for peer in peers:
            sock.sendto(msg, peer)
        end = now() + work_ns
        while now() < end:
            pass
        sleep_until(t_k + period_ns * 3 // 4)
        drain()
        heard = got.pop(k, set())
        misses += 2 - len(heard & {(idx - 1) % n, (idx + 1) % n})
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    conn.send((wake_late, latency, misses, cpu))
    conn.close()


def run_size(n: int, work_us: float, duration_s: float, rate_hz: float) -> dict[str, Any]:
    """One swarm of ``n`` bare processes; its figures."""
    ctx = get_context("fork")
    socks, ports = _loopback_sockets(n)
    for s in socks:
        s.setblocking(False)
    period_ns = int(1e9 / rate_hz)
    ticks = int(duration_s * rate_hz)
    start_ns = time.monotonic_ns() + int(0.3e9 + 0.01e9 * n)
    procs, pipes = [], []
    for i, s in enumerate(socks):
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_child, args=(i, n, s, ports, start_ns, ticks, period_ns,
                                             int(work_us * 1000), child), daemon=True)
        p.start()
        procs.append(p)
        pipes.append(parent)
    wake, lat, misses, cpus = [], [], 0, []
    deadline = time.monotonic() + duration_s + 10 + 0.05 * n
    for w, la, m, c in _collect(procs, pipes, socks, deadline):
        wake += w
        lat += la
        misses += m
        cpus.append(c)
    inputs = 2 * ticks * len(cpus)
    return {
        "n": n, "work_us": work_us, "done": len(cpus),
        "wake_p50": _pct(wake, 0.5), "wake_p99": _pct(wake, 0.99),
        "wake_max": max(wake) if wake else float("nan"),
        "lat_p50": _pct(lat, 0.5), "lat_p99": _pct(lat, 0.99),
        "miss_pct": 100.0 * misses / inputs if inputs else float("nan"),
        "cpu_ms": 1000 * statistics.fmean(cpus) / ticks if cpus else float("nan"),
    }


def _lockstep_child(idx: int, n: int, sock: socket.socket, ports: list[int], ring: bool,
                    ticks: int, work_ns: int, conn: Any) -> None:
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) > 1:
        os.sched_setaffinity(0, {cores[idx % len(cores)]})
    peers = [(idx - 1) % n, (idx + 1) % n] if ring else [j for j in range(n) if j != idx]
    addrs = [("127.0.0.1", ports[j]) for j in peers]
    want = len(peers)
    sock.setblocking(True)
    sock.settimeout(5.0)
    early: dict[int, int] = {}
    now = time.perf_counter_ns
    conn.recv()  # go
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = now()
    for k in range(ticks):
        msg = idx.to_bytes(2, "little") + k.to_bytes(4, "little")
        for a in addrs:
            sock.sendto(msg, a)
        have = early.pop(k, 0)
        while have < want:
            data = sock.recv(64)
            tick = int.from_bytes(data[2:6], "little")
            if tick == k:
                have += 1
            else:
                early[tick] = early.get(tick, 0) + 1
        end = now() + work_ns
        while now() < end:
            pass
    wall = (now() - t0) / 1e9
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    switches = (usage1.ru_nvcsw - usage0.ru_nvcsw) + (usage1.ru_nivcsw - usage0.ru_nivcsw)
    conn.send((wall, cpu, switches))
    conn.close()


def run_lockstep(n: int, ring: bool, work_us: float, ticks: int) -> dict[str, Any]:
    """One barrier of ``n`` bare processes; its figures (only ``done`` when one failed)."""
    ctx = get_context("fork")
    socks, ports = _loopback_sockets(n)
    for s in socks:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    procs, pipes = [], []
    for i, s in enumerate(socks):
        parent, child = ctx.Pipe(duplex=True)
        p = ctx.Process(target=_lockstep_child,
                        args=(i, n, s, ports, ring, ticks, int(work_us * 1000), child),
                        daemon=True)
        p.start()
        procs.append(p)
        pipes.append(parent)
    time.sleep(0.2 + 0.01 * n)
    for pipe in pipes:
        pipe.send("go")
    results = _collect(procs, pipes, socks, time.monotonic() + 30 + 0.01 * n * ticks / 100)
    if len(results) < n:
        return {"done": len(results)}
    wall = max(r[0] for r in results)
    return {
        "done": n, "ticks_per_s": ticks / wall,
        "cpu_ms": 1000 * statistics.fmean(r[1] for r in results) / ticks,
        "switches": statistics.fmean(r[2] for r in results) / ticks,
    }


def main_lockstep(args: argparse.Namespace) -> int:
    sizes = [int(x) for x in args.sizes.split(",")]
    works = [float(x) for x in args.work_us.split(",")]
    fanouts = args.fanout.split(",")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"lockstep barrier, {args.ticks} ticks, speed-up at {args.rate:g} Hz")
    print(f"{'N':>4} {'fan-out':>8} {'work us':>8} {'ticks/s':>9} {'x real':>7} "
          f"{'CPU ms/tick':>12} {'switches/tick':>14}")
    for n in sizes:
        for fan in fanouts:
            for w in works:
                r = run_lockstep(n, fan == "ring", w, args.ticks)
                if r["done"] < n:
                    print(f"{n:>4} {fan:>8} {w:>8.0f}  ({n - r['done']} processes did not report)")
                    continue
                print(f"{n:>4} {fan:>8} {w:>8.0f} {r['ticks_per_s']:>9.0f} "
                      f"{r['ticks_per_s'] / args.rate:>7.1f} {r['cpu_ms']:>12.3f} "
                      f"{r['switches']:>14.2f}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--sizes", default="6,12,24,50")
    ap.add_argument("--work-us", default="0,300,1000",
                    help="CPU burnt per tick per process, µs (comma list)")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per swarm")
    ap.add_argument("--rate", type=float, default=50.0, help="tick rate, Hz")
    ap.add_argument("--lockstep", action="store_true",
                    help="measure a lockstep barrier's speed instead (see the docstring)")
    ap.add_argument("--fanout", default="all,ring", help="lockstep: all and/or ring")
    ap.add_argument("--ticks", type=int, default=2000, help="lockstep: ticks per run")
    args = ap.parse_args(argv)
    if args.lockstep:
        if args.sizes == ap.get_default("sizes"):
            args.sizes = "6"
        if args.work_us == ap.get_default("work_us"):
            args.work_us = "0,140,250"
        return main_lockstep(args)
    sizes = [int(x) for x in args.sizes.split(",")]
    works = [float(x) for x in args.work_us.split(",")]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"{args.rate:g} Hz, {args.duration:g} s per swarm, consume at 3/4 of the period")
    print(f"{'N':>4} {'work us':>8} {'wake p50':>9} {'p99':>7} {'max':>7} "
          f"{'lat p50':>8} {'p99':>7} {'miss %':>7} {'CPU ms/tick':>12}")
    best: dict[float, int | None] = {}
    for w in works:
        best[w] = None
        for n in sizes:
            r = run_size(n, w, args.duration, args.rate)
            print(f"{n:>4} {w:>8.0f} {r['wake_p50']:>9.2f} {r['wake_p99']:>7.2f} "
                  f"{r['wake_max']:>7.1f} {r['lat_p50']:>8.2f} {r['lat_p99']:>7.2f} "
                  f"{r['miss_pct']:>7.2f} {r['cpu_ms']:>12.3f}"
                  + ("" if r["done"] == n else f"  ({n - r['done']} processes did not report)"),
                  flush=True)
            if r["done"] == n and r["miss_pct"] < 1.0:
                best[w] = n
    for w, top in best.items():
        print(f"work {w:.0f} us per tick: largest swarm under 1 % misses: "
              + (f"{top} processes" if top else "none of the sizes tried"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
