"""Zenoh transport benchmark: CPU per agent-tick of a lockstep exchange; prints figures.

N worker processes (default 6, pinned round robin to the usable cores like
lockstep agents) play the lockstep barrier alone, without the agent step: per
tick each one puts one sample of ``--size`` bytes and waits until it holds
tick ``k`` from every other worker. Each worker reports its process CPU
(``getrusage``: every thread, zenoh's included) per tick over the ticks after
a warm-up; the figure per round is the mean over workers.

Variants (``--variants``, comma separated, run interleaved A B A B ...):

* ``transport:ROOT`` -- ``bridge.transport.zenoh.ZenohTransport`` imported from
  the code tree ``ROOT`` (e.g. ``.`` against an old ``git worktree``);
* ``cb`` -- raw zenoh, a plain Python callable (zenoh runs it on a thread of its
  own, indirect), deque + Condition;
* ``direct`` -- raw zenoh, ``handlers.Callback(fn, indirect=False)`` (run on the
  zenoh rx thread), deque + Condition;
* ``fifo`` -- raw zenoh, ``FifoChannel``; the main thread drains with
  ``try_recv`` and blocks in ``recv()`` (no timeout: benchmark only);
* ``udp`` -- UDP sockets (the reference figure).

A raw variant takes options after ``+`` (router included): ``lowlat`` (unicast
lowlatency transport, qos off), ``nobatch`` (tx batching off), ``noshm``
(shared memory off), ``noqos`` (unicast qos off), ``express`` (express
publisher), ``rt1`` (``ZENOH_RUNTIME``: every zenoh runtime handed over
to one worker thread), ``rt1rx`` (rx/acc/net handed over to app, tx kept), e.g.
``direct+lowlat+rt1``. ``rt1``/``rt1rx`` apply to ``transport:`` variants too.

``--swarm ROOT,ROOT,...`` instead runs the real thing, interleaved: ``mavguard
run hexagon --transport zenoh --clock lockstep`` (no capture) through the
launcher of each code tree, and prints the report's CPU per agent-tick and the
steady-state speed (scenario seconds per second of the run phase).

Usage::

    python -m tools.bench.zenoh [--variants transport:.,cb,direct,fifo,udp]
        [--rounds 3] [--ticks 1500] [--agents 6] [--size 200]
    python -m tools.bench.zenoh --swarm ../old,. [--rounds 4]
        [--scenario hexagon] [--transport zenoh]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
WARMUP = 50


RUNTIMES = {
    "rt1": "(rx: (handover: app), tx: (handover: app), acc: (handover: app), "
           "net: (handover: app), app: (worker_threads: 1))",
    "rt1rx": "(rx: (handover: app), acc: (handover: app), net: (handover: app), "
             "app: (worker_threads: 1))",
}


def _options(variant: str) -> tuple[str, list[str]]:
    base, *opts = variant.split("+")
    return base, opts


def _config(mode: str, listen: list[str], connect: list[str], opts: list[str]) -> Any:
    sys.path.insert(0, str(ROOT))
    from bridge.transport.zenoh import zenoh_config

    conf = zenoh_config(mode, listen, connect)
    if "lowlat" in opts:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if "nobatch" in opts:
        conf.insert_json5("transport/link/tx/queue/batching/enabled", "false")
    if "noqos" in opts:
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if "noshm" in opts:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def _pin(index: int) -> None:
    try:
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) < 2:
            return
        core = cores[index % len(cores)]
        for tid in os.listdir("/proc/self/task"):
            os.sched_setaffinity(int(tid), {core})
    except (OSError, AttributeError, ValueError):
        pass


def _main_cpu() -> float:
    return time.thread_time()


def _cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def _ctx() -> int:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_nvcsw + u.ru_nivcsw


class _Raw:
    """Raw zenoh endpoint with one of the receive variants."""

    def __init__(self, variant: str, run: str, sysid: int, hub: str) -> None:
        import zenoh

        variant, opts = _options(variant)
        self.zenoh = zenoh
        self.session = zenoh.open(_config("peer", ["tcp/127.0.0.1:0"], [hub], opts))
        remote = zenoh.Locality.REMOTE
        block = zenoh.CongestionControl.BLOCK
        self.pub = self.session.declare_publisher(f"b/{run}/{sysid}", congestion_control=block,
                                                  express="express" in opts)
        self.variant = variant
        self.q: deque[bytes] = deque()
        self.cond = threading.Condition()
        self.waiting = False
        self.want = 1
        key = f"b/{run}/*"
        self.sub: Any
        if variant == "cb":
            self.sub = self.session.declare_subscriber(key, self._on, allowed_origin=remote)
        elif variant == "direct":
            cb = zenoh.handlers.Callback(self._on, indirect=False)
            self.sub = self.session.declare_subscriber(key, cb, allowed_origin=remote)
        elif variant == "fifo":
            self.sub = self.session.declare_subscriber(
                key, zenoh.handlers.FifoChannel(4096), allowed_origin=remote)
        else:
            raise SystemExit(f"unknown variant {variant}")
        liv = self.session.liveliness()
        self.alive: set[int] = set()
        self.liv_sub = liv.declare_subscriber(f"b/{run}/alive/*", self._on_alive, history=True)
        self.token = liv.declare_token(f"b/{run}/alive/{sysid}")

    def _on_alive(self, sample: Any) -> None:
        self.alive.add(int(str(sample.key_expr).rsplit("/", 1)[1]))

    def _on(self, sample: Any) -> None:
        q = self.q
        q.append(sample.payload.to_bytes())
        if self.waiting and len(q) >= self.want:
            with self.cond:
                self.cond.notify()

    def send(self, data: bytes) -> None:
        self.pub.put(data)

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        if self.variant == "fifo":
            sub = self.sub
            out = []
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                out.append(s.payload.to_bytes())
            if not out:
                out.append(sub.recv().payload.to_bytes())
            return out
        q = self.q
        if not q and timeout_s > 0:
            with self.cond:
                self.want = max(1, want)
                self.waiting = True
                if len(q) < self.want:
                    self.cond.wait(timeout_s)
                self.waiting = False
        popleft = q.popleft
        return [popleft() for _ in range(len(q))]

    def wait_for_peers(self, ids: set[int], timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while not ids <= self.alive and time.monotonic() < end:
            time.sleep(0.01)

    def close(self) -> None:
        self.session.close()


class _Udp:
    def __init__(self, sysid: int, ports: list[int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", ports[sysid - 1]))
        self.peers = [("127.0.0.1", p) for i, p in enumerate(ports) if i != sysid - 1]

    def send(self, data: bytes) -> None:
        for p in self.peers:
            self.sock.sendto(data, p)

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        self.sock.settimeout(timeout_s)
        try:
            out = [self.sock.recv(65536)]
        except TimeoutError:
            return []
        self.sock.setblocking(False)
        while True:
            try:
                out.append(self.sock.recv(65536))
            except BlockingIOError:
                return out

    def wait_for_peers(self, ids: set[int], timeout_s: float) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


def _worker(args: argparse.Namespace) -> None:
    sysid, n, ticks = args.sysid, args.agents, args.ticks
    variant = args.variant
    if variant.startswith("transport:"):
        sys.path.insert(0, _options(variant)[0].split(":", 1)[1])
        from bridge.transport.zenoh import ZenohTransport

        ep: Any = ZenohTransport(args.run, sysid, connect=[args.hub])
    elif variant == "udp":
        ep = _Udp(sysid, [int(p) for p in args.hub.split(",")])
    else:
        ep = _Raw(variant, args.run, sysid, args.hub)
    others = set(range(1, n + 1)) - {sysid}
    ep.wait_for_peers(others, 10.0)
    time.sleep(0.3)  # subscriptions spread
    _pin(sysid - 1)
    body = b"x" * max(0, args.size - 6)
    # seen[k] = senders of tick k heard so far
    seen: dict[int, set[int]] = {}
    misses = 0
    cpu0 = ctx0 = wall0 = main0 = send_cpu = 0.0
    # tick 0 is resent until everyone's is in (start-up: a sample may precede a route)
    for tick in range(ticks):
        if tick == WARMUP:
            cpu0, ctx0, wall0, main0 = _cpu(), _ctx(), time.perf_counter(), _main_cpu()
        msg = bytes((sysid,)) + tick.to_bytes(4, "little") + b"\0" + body
        t_send = time.thread_time()
        ep.send(msg)
        if tick >= WARMUP:
            send_cpu += time.thread_time() - t_send
        got = seen.setdefault(tick, set())
        start = time.monotonic()
        last_send = start
        while len(got) < len(others):
            now = time.monotonic()
            if now - start > 5.0:
                misses += 1
                break
            if tick == 0 and now - last_send > 0.2:
                ep.send(msg)
                last_send = now
            for item in ep.recv(0.05, len(others) - len(got)):
                k = int.from_bytes(item[1:5], "little")
                if k >= tick:
                    seen.setdefault(k, set()).add(item[0])
        seen.pop(tick, None)
    cpu, ctx, wall = _cpu() - cpu0, _ctx() - ctx0, time.perf_counter() - wall0
    main_cpu = _main_cpu() - main0
    done = ticks - WARMUP
    # keep answering until the others are through their last tick (they need ours)
    time.sleep(0.5)
    print(json.dumps({"cpu_ms": 1000 * cpu / done, "main_ms": 1000 * main_cpu / done,
                      "send_ms": 1000 * send_cpu / done,
                      "ctx": ctx / done, "wall_ms": 1000 * wall / done,
                      "misses": misses, "threads": len(os.listdir("/proc/self/task"))}),
          flush=True)
    ep.close()


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _round(variant: str, args: argparse.Namespace) -> dict[str, float]:
    router = None
    if variant == "udp":
        hub = ",".join(str(_free_port(socket.SOCK_DGRAM)) for _ in range(args.agents))
    else:
        import zenoh

        hub = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        opts = [] if variant.startswith("transport:") else _options(variant)[1]
        router = zenoh.open(_config("router", [hub], [], opts))
    run = uuid.uuid4().hex[:8]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    for opt in _options(variant)[1]:
        if opt in RUNTIMES:
            env["ZENOH_RUNTIME"] = RUNTIMES[opt]
    procs = [subprocess.Popen([sys.executable, "-m", "tools.bench.zenoh", "--worker",
                               "--variant", variant,
                               "--sysid", str(i), "--agents", str(args.agents), "--ticks",
                               str(args.ticks), "--size", str(args.size), "--hub", hub,
                               "--run", run], stdout=subprocess.PIPE, env=env)
             for i in range(1, args.agents + 1)]
    rows = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=max(60.0, args.ticks * 0.02))
            rows.append(json.loads(out.decode().strip().splitlines()[-1]))
    except (subprocess.TimeoutExpired, IndexError, ValueError):
        return {"cpu_ms": float("nan"), "main_ms": float("nan"), "send_ms": float("nan"),
                "wall_ms": float("nan"),
                "ctx": float("nan"),
                "misses": float("nan"), "threads": float("nan")}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if router is not None:
            router.close()
    return {k: statistics.fmean(r[k] for r in rows) for k in rows[0]}


_SWARM = """
import json, sys, tempfile
sys.path.insert(0, {root!r})
from tools.launcher import launch
from tools.scenario import load_scenario, overrides
sc = overrides(load_scenario({scenario!r}), transport={transport!r}, clock="lockstep")
with tempfile.TemporaryDirectory() as tmp:
    res = launch(sc, tmp, quiet=True, record=False)
rep = res.report
print(json.dumps({{"status": res.status, "cpu_ms": rep["runtime"]["cpu_ms_per_agent_tick"],
                  "speed_x": sc.duration_s / rep["timing"]["run_s"]}}))
"""


def _swarm(args: argparse.Namespace) -> int:
    roots = args.swarm.split(",")
    print(f"lockstep {args.scenario} over {args.transport}, no capture; machine load "
          f"{os.getloadavg()[0]:.2f}")
    results: dict[str, list[dict[str, float]]] = {r: [] for r in roots}
    for n in range(args.rounds):
        for root in roots:
            code = _SWARM.format(root=root, scenario=args.scenario, transport=args.transport)
            out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                                 text=True, timeout=300)
            try:
                res = json.loads(out.stdout.strip().splitlines()[-1])
            except (IndexError, ValueError):
                print(f"  round {n} {root}: failed\n{out.stderr[-2000:]}")
                continue
            results[root].append(res)
            print(f"  round {n} {root:>24}: {res['cpu_ms'] * 1000:7.1f} us CPU/agent-tick, "
                  f"{res['speed_x']:5.1f}x real time, status {res['status']}", flush=True)
    print("\nsummary: median [min-max]")
    for root, rows in results.items():
        if not rows:
            continue
        c = [r["cpu_ms"] * 1000 for r in rows]
        x = [r["speed_x"] for r in rows]
        print(f"{root:>24}: {statistics.median(c):7.1f} us CPU/agent-tick [{min(c):.1f}-"
              f"{max(c):.1f}], {statistics.median(x):5.1f}x real time [{min(x):.1f}-{max(x):.1f}]")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=f"transport:{ROOT},cb,direct,fifo,udp")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--agents", type=int, default=6)
    ap.add_argument("--size", type=int, default=200)
    ap.add_argument("--swarm", default=None, metavar="ROOT,ROOT",
                    help="run the real lockstep swarm from each code tree instead")
    ap.add_argument("--scenario", default="hexagon", help="--swarm: scenario name")
    ap.add_argument("--transport", default="zenoh", help="--swarm: transport")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument("--sysid", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--hub", help=argparse.SUPPRESS)
    ap.add_argument("--run", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args)
        return 0
    if args.swarm:
        return _swarm(args)
    variants = args.variants.split(",")
    print(f"lockstep exchange: {args.agents} processes, {args.ticks} ticks "
          f"({WARMUP} warm-up), {args.size} B per put; machine load "
          f"{os.getloadavg()[0]:.2f}; per round the mean over processes")
    results: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    for r in range(args.rounds):
        for v in variants:
            res = _round(v, args)
            results[v].append(res)
            print(f"  round {r} {v:>40}: {res['cpu_ms'] * 1000:7.1f} us CPU/agent-tick "
                  f"({res['main_ms'] * 1000:5.1f} main thread, {res['send_ms'] * 1000:5.1f} "
                  "in send), "
                  f"{res['wall_ms'] * 1000:7.1f} us/tick wall, {res['ctx']:5.1f} ctx sw/tick, "
                  f"{res['threads']:.0f} threads, misses {res['misses']:.0f}", flush=True)
    print("\nsummary: CPU us per agent-tick, median [min-max]")
    for v, rows in results.items():
        c = [row["cpu_ms"] * 1000 for row in rows if row["cpu_ms"] == row["cpu_ms"]]
        if not c:
            print(f"{v:>40}: failed (hung or crashed)")
            continue
        print(f"{v:>40}: {statistics.median(c):7.1f} [{min(c):.1f}-{max(c):.1f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
