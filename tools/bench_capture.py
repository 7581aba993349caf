"""Benchmark of capture, merge and replay (prints figures; not a test).

Targets (issue 5): capture adds <= 10 % to a lockstep run's wall time; replay of
the 6-agent 10 s capture runs >= 50x real time. Every figure says what it
measures; CPU seconds are printed next to wall seconds because on the shared
2-core machine they are the steadier figure.

1. Capture overhead, in process (``tools.launcher.run_inprocess``: the agents'
   own AgentLoop code, all agents round-robin in one thread): runs without
   capture, with a do-nothing recorder (the runtime's side of recording) and
   with the real onboard logs, interleaved, best of ``--repeat``; then the
   merge into ``capture.mcap``, and the Recorder alone re-playing the exact
   recorder calls of that run (its intrinsic cost, per kind of call).
2. ``--processes``: real ``mavguard run`` launches (one process per agent,
   lockstep ``hexagon``), UDP and Zenoh, ``--proc-repeat`` rounds of one run without
   and one with capture (the order alternating: whichever runs second on this VM
   tends to do worse), medians: the whole wall time of ``launch()`` (start-up, run,
   the rest of the live merge, report), the run phase (ready/go to the last agent's
   exit), the agents' CPU per agent-tick in the run phase, the merge's rest after the
   run; and the wall-time overhead of capture: of the medians, per round, and of the
   means with a 95 % bootstrap interval over the paired rounds, which decides the target
   only when the whole interval lies on one side of +10 % (single rounds on this VM
   spread by +-30 %: use 40 rounds or more). ``--only-processes`` runs this section
   alone, ``--transports udp`` (or ``zenoh``) one transport.
3. Replay of the recorded capture (``bridge.replay.replay_capture``):
   * steady state, in this process, interpreter start-up and imports excluded:
     *cold* = the monitor designs computed (``agents.monitor.design_bank``
     cache cleared first, as in a fresh ``mavguard replay``), *warm* = designs
     memoised (a second replay in the same process); 1 and 2 jobs;
   * end to end: ``mavguard replay CAPTURE --out DIR`` as a subprocess, wall
     time including interpreter start-up, imports, designs and report.json;
   * where one replay's time goes (one process, warm): reading, Link.receive,
     InputAssembler, Supervisor.step, the rest.
4. Raw Recorder write / reader speed.

Usage: ``python -m tools.bench_capture [--scenario node-attack] [--repeat 5] [--processes]
[--only-processes] [--proc-repeat 16] [--transports udp,zenoh] [--capture CAPTURE]
[--no-replay]`` (``--capture``: section 3 on that capture, nothing
recorded; ``--no-replay``: without section 3)
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _timed(fn: Callable[[], Any]) -> tuple[float, float]:
    """(wall s, CPU s of this process) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def _interleaved(fns: dict[str, Callable[[], Any]], repeat: int) -> dict[str, tuple[float, float]]:
    """Best (wall, CPU) of each function over ``repeat`` interleaved rounds (load hits all)."""
    best = {k: (float("inf"), float("inf")) for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            w, c = _timed(fn)
            best[k] = (min(best[k][0], w), min(best[k][1], c))
    return best


# --------------------------------------------------------------------------- 1. in process


def bench_overhead(scenario: Any, repeat: int, work: Path) -> Path:
    import bridge.recorder as recorder
    from bridge.merge import merge
    from bridge.provenance import capture_metadata
    from tools.launcher import run_inprocess

    out = work / "run"
    out.mkdir(exist_ok=True)

    class NullRecorder:
        """Takes every call and does nothing: what recording costs the runtime itself."""

        closed = False

        def __init__(self, *a: Any, **k: Any) -> None:
            pass

        def _nothing(self, *a: Any, **k: Any) -> None:
            pass

        frame = frames = json = state = residuals = _nothing

        def close(self) -> None:
            pass

    real = recorder.Recorder

    def plain() -> None:
        run_inprocess(scenario, None)

    def null() -> None:
        recorder.Recorder = NullRecorder  # type: ignore[misc,assignment]
        try:
            run_inprocess(scenario, out)
        finally:
            recorder.Recorder = real  # type: ignore[misc]

    def recorded() -> None:
        for p in out.glob("*.mcap"):
            p.unlink()
        run_inprocess(scenario, out)

    plain()  # warm-up: imports, designs
    best = _interleaved({"plain": plain, "null": null, "recorded": recorded}, repeat)
    recorded()
    logs = sorted(out.glob("uav-*.mcap"))
    meta = capture_metadata(scenario.name, scenario.toml())
    capture = out / "capture.mcap"
    m = _interleaved({"merge": lambda: merge(logs, capture, metadata=meta)}, repeat)["merge"]
    result = merge(logs, capture, metadata=meta)
    n = scenario.ticks * scenario.swarm.agents
    (w0, c0), (wn, cn), (wr, cr) = best["plain"], best["null"], best["recorded"]
    print(
        f"== 1. capture overhead in process: {scenario.name}, {scenario.swarm.agents} agents, "
        f"{scenario.duration_s:g} s lockstep, all agents in one thread (best of {repeat})"
    )
    print("                                   wall s   cpu s   cpu us/agent-tick")
    print(f"  run, no capture                 {w0:7.3f} {c0:7.3f}   {1e6 * c0 / n:6.0f}")
    print(
        f"  run, do-nothing recorder        {wn:7.3f} {cn:7.3f}   {1e6 * cn / n:6.0f}"
        f"   (cpu {100 * (cn / c0 - 1):+5.1f} %)"
    )
    print(
        f"  run, onboard logs               {wr:7.3f} {cr:7.3f}   {1e6 * cr / n:6.0f}"
        f"   (cpu {100 * (cr / c0 - 1):+5.1f} %, wall {100 * (wr / w0 - 1):+5.1f} %)"
    )
    size = capture.stat().st_size
    print(
        f"  merge into capture.mcap         {m[0]:7.3f} {m[1]:7.3f}            ({result.messages} "
        f"messages, {result.messages / m[1]:,.0f} msg/s cpu, {size / 1e6:.2f} MB)"
    )
    print(
        f"  logs + merge, all serial        cpu {100 * ((cr + m[1]) / c0 - 1):+5.1f} %, wall "
        f"{100 * ((wr + m[0]) / w0 - 1):+5.1f} %   (one thread for six agents: an upper "
        "bound; `mavguard run` merges live, see 2.)"
    )
    _recorder_alone(scenario, out, work, repeat, n, c0)
    return capture


def _recorder_alone(
    scenario: Any, out: Path, work: Path, repeat: int, n: int, c_plain: float
) -> None:
    """Record the calls of one recorded run, then time a fresh Recorder re-playing them."""
    import bridge.recorder as recorder
    from tools.launcher import run_inprocess

    real = recorder.Recorder
    logs: list[list[tuple[str, tuple[Any, ...]]]] = []

    class Tap(real):  # type: ignore[valid-type,misc]
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self.calls: list[tuple[str, tuple[Any, ...]]] = []
            logs.append(self.calls)

        def frame(self, *a: Any) -> None:
            self.calls.append(("frame", a))
            super().frame(*a)

        def frames(self, topic: str, frames: Any, *a: Any) -> None:
            self.calls.append(("frames", (topic, list(frames), *a)))
            super().frames(topic, frames, *a)

        def json(self, *a: Any) -> None:
            self.calls.append(("json", a))
            super().json(*a)

        def state(self, *a: Any) -> None:
            self.calls.append(("state", a))
            super().state(*a)

        def residuals(self, topic: str, observer: int, tick: int, t_ns: int, rs: Any,
                      *a: Any) -> None:  # fmt: skip
            self.calls.append(("residuals", (topic, observer, tick, t_ns, list(rs), *a)))
            super().residuals(topic, observer, tick, t_ns, rs, *a)

    recorder.Recorder = Tap  # type: ignore[misc]
    try:
        run_inprocess(scenario, out)
    finally:
        recorder.Recorder = real  # type: ignore[misc]

    def again(kinds: frozenset[str] | None) -> Callable[[], None]:
        def run() -> None:
            for i, calls in enumerate(logs):
                with real(work / f"again-{i}.mcap", metadata={}) as rec:
                    for name, args in calls:
                        if kinds is None or name in kinds:
                            getattr(rec, name)(*args)

        return run

    groups = {
        "all": None,
        "frames (tx, rx)": frozenset({"frame", "frames"}),
        "state + truth": frozenset({"state"}),
        "residuals": frozenset({"residuals"}),
    }
    best = _interleaved({k: again(v) for k, v in groups.items()}, repeat)
    counts: dict[str, int] = {}
    for calls in logs:
        for name, args in calls:
            items = len(args[1]) if name == "frames" else len(args[4]) if name == "residuals" else 1
            counts[name] = counts.get(name, 0) + items
    print(
        "  Recorder alone, re-playing that run's calls into fresh files "
        f"({', '.join(f'{v} {k}' for k, v in sorted(counts.items()))} items):"
    )
    for k, (_w, c) in best.items():
        print(
            f"    {k:18s} {c:6.3f} s cpu  {1e6 * c / n:5.1f} us/agent-tick  "
            f"({100 * c / c_plain:4.1f} % of the run without capture)"
        )


# --------------------------------------------------------------------------- 2. processes


def overhead_interval(off: list[float], on: list[float], *, resamples: int = 10_000,
                      seed: int = 0) -> tuple[float, float, float]:
    """Capture's overhead ``mean(on) / mean(off) - 1`` of paired rounds and its 95 %
    bootstrap interval (rounds resampled as pairs, so a slow phase of the machine hits
    both sides of a round alike): ``(estimate, low, high)``, fractions."""
    import numpy as np

    a, b = np.asarray(off, float), np.asarray(on, float)
    pick = np.random.default_rng(seed).integers(0, len(a), size=(resamples, len(a)))
    ratios = b[pick].mean(axis=1) / a[pick].mean(axis=1) - 1
    low, high = np.quantile(ratios, [0.025, 0.975])
    return float(b.mean() / a.mean() - 1), float(low), float(high)


def bench_processes(repeats: int, work: Path, transports: tuple[str, ...] = ("udp", "zenoh")
                    ) -> None:
    import shutil

    from tools.launcher import launch
    from tools.scenario import load_scenario, overrides

    base = load_scenario("hexagon")
    print(
        f"== 2. capture overhead in real processes: mavguard run hexagon ({base.swarm.agents} "
        f"agents, {base.duration_s:g} s lockstep), {repeats} rounds (a run without and one "
        "with capture each, the order alternating), medians"
    )
    print("  wall = launch() from start to report.json: start-up, run, the merge's rest "
          "(capture.mcap is merged live, on idle CPU, while the agents fly)")
    print("  transport capture  wall s  run phase s  cpu ms/agent-tick  merge rest s")
    for transport in transports:
        scenario = overrides(base, transport=transport, clock="lockstep")
        runs: dict[bool, list[dict[str, float]]] = {False: [], True: []}
        merged: list[str] = []
        for r in range(repeats):
            for record in ((False, True) if r % 2 == 0 else (True, False)):
                t0 = time.perf_counter()
                res = launch(scenario, work / f"p-{transport}-{record}-{r}", quiet=True,
                             record=record)  # fmt: skip
                wall = time.perf_counter() - t0
                shutil.rmtree(res.out_dir, ignore_errors=True)  # ~10 MB a run
                if res.status != 0:
                    raise SystemExit(f"run failed: {res.problems}")
                rep = res.report
                if record:
                    merged.append((rep.get("capture") or {}).get("merged", "?"))
                runs[record].append(
                    {
                        "wall": wall,
                        "run": rep["timing"]["run_s"],
                        "cpu": rep["runtime"].get("cpu_ms_per_agent_tick") or float("nan"),
                        "merge": rep["timing"].get("merge_s", 0.0),
                    }
                )
        rows = {rec: {k: statistics.median(x[k] for x in runs[rec]) for k in runs[rec][0]}
                for rec in (False, True)}  # fmt: skip
        for record in (False, True):
            row = rows[record]
            print(f"  {transport:>9} {record!s:>7}  {row['wall']:6.3f}  {row['run']:11.3f}  "
                  f"{row['cpu']:17.3f}  {row['merge']:12.3f}")
        off, on = rows[False], rows[True]
        pairs = sorted(100 * (b["wall"] / a["wall"] - 1)
                       for a, b in zip(runs[False], runs[True], strict=True))  # fmt: skip
        live = sum(m == "live" for m in merged)
        print(f"  {transport:>9} capture adds: wall {100 * (on['wall'] / off['wall'] - 1):+5.1f} % "
              f"of the medians (target <= +10 %); per round median "
              f"{statistics.median(pairs):+5.1f} %, {pairs[0]:+.0f} to {pairs[-1]:+.0f} %; "
              f"run phase {100 * (on['run'] / off['run'] - 1):+5.1f} %, agents' cpu "
              f"{100 * (on['cpu'] / off['cpu'] - 1):+5.1f} %; merged live in {live} of "
              f"{len(merged)}")
        est, low, high = overhead_interval([x["wall"] for x in runs[False]],
                                           [x["wall"] for x in runs[True]])  # fmt: skip
        verdict = ("target met" if high <= 0.10 else
                   "target missed" if low > 0.10 else "not decided by these rounds")  # fmt: skip
        print(f"  {transport:>9} capture adds: wall {100 * est:+5.1f} % of the means, 95 % "
              f"interval {100 * low:+.1f} to {100 * high:+.1f} % (bootstrap over the "
              f"{len(pairs)} rounds): {verdict}")


# --------------------------------------------------------------------------- 3. replay


def bench_replay(scenario: Any, capture: Path, repeat: int, work: Path) -> None:
    import agents.monitor as monitor
    from bridge.replay import replay_capture

    sim_s = scenario.duration_s

    memo = {"all": False}  # every design of the capture memoised in this process

    def clear() -> None:
        monitor.design_bank.cache_clear()
        memo["all"] = False

    def prime() -> None:
        # a worker's designs die with it: after a cold 2-job replay this process holds
        # only its own agents' designs, so warm runs first replay once in one process
        if not memo["all"]:
            replay_capture(capture, scenario)
            memo["all"] = True

    def replay(jobs: int) -> Callable[[], Any]:
        return lambda: replay_capture(capture, scenario, jobs=jobs)

    replay_capture(capture, scenario)  # imports
    runs = {"cold 1": (clear, 1), "cold 2": (clear, 2), "warm 1": (prime, 1), "warm 2": (prime, 2)}
    best = {k: (float("inf"), float("inf"), float("inf")) for k in runs}
    for _ in range(repeat):
        for k, (prepare, jobs) in runs.items():
            prepare()
            fn = replay(jobs)
            kids = resource.getrusage(resource.RUSAGE_CHILDREN)
            w, c = _timed(fn)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            worker = (after.ru_utime + after.ru_stime) - (kids.ru_utime + kids.ru_stime)
            b = best[k]
            best[k] = (min(b[0], w), min(b[1], c), min(b[2], worker))
    print(
        f"== 3. replay of {capture.name} ({sim_s:g} s of scenario, {scenario.swarm.agents} "
        f"agents; target >= 50x real time)"
    )
    print(f"  steady state in this process (start-up and imports excluded), best of {repeat}:")
    for k, (w, c, worker) in best.items():
        what = "designs computed" if k.startswith("cold") else "designs memoised"
        n_jobs = k.split()[1]
        cpu = f"cpu {c:.3f} s" + (f" + worker {worker:.3f} s" if n_jobs != "1" else "")
        print(
            f"    {n_jobs} job{'s' if n_jobs != '1' else ' '} {what:17s} wall {w:6.3f} s = "
            f"{sim_s / w:5.1f}x real time;  {cpu} -> {sim_s / max(c, worker):5.1f}x if each "
            "job had a core"
        )
    from tools.launcher import precompile_project

    precompile_project()  # no compilation in the figures (the replay does it too)
    e2e = {}
    for jobs in (1, 2):
        walls = []
        for _ in range(max(1, min(repeat, 3))):
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "tools.cli", "replay", str(capture), "--out",
                 str(work / "replay-e2e"), "--jobs", str(jobs), "--progress", "off"],
                check=True, timeout=300, stdout=subprocess.DEVNULL,
            )  # fmt: skip
            walls.append(time.perf_counter() - t0)
        e2e[jobs] = min(walls)
    print("  end to end, `mavguard replay CAPTURE --out DIR` (a new interpreter: start-up,")
    print("  imports, designs, reading, replay, report.json), best of 3:")
    for jobs, w in e2e.items():
        print(f"    --jobs {jobs}   wall {w:6.3f} s = {sim_s / w:5.1f}x real time")
    _replay_parts(scenario, capture, repeat)


def _replay_parts(scenario: Any, capture: Path, repeat: int) -> None:
    """Where one warm single-process replay spends its time (timed per call, same run)."""
    from agents.supervisor import Supervisor
    from bridge.link import Link
    from bridge.mcap_dispatch import dispatch_selected
    from bridge.mcap_reader import CaptureContents
    from bridge.protocol import InputAssembler
    from bridge.recorder import topic_family
    from bridge.replay import replay_capture

    clock = time.perf_counter_ns
    spent: dict[str, int] = {}
    calls: dict[str, int] = {}
    patched: list[tuple[Any, str, Any]] = []

    def wrap(cls: Any, name: str, label: str) -> None:
        f = getattr(cls, name)
        spent[label] = 0
        calls[label] = 0

        def timed(*a: Any, **k: Any) -> Any:
            t0 = clock()
            out = f(*a, **k)
            spent[label] += clock() - t0
            calls[label] += 1
            return out

        patched.append((cls, name, f))
        setattr(cls, name, timed)

    def read_only() -> None:  # the walk replay makes, each message to a handler doing nothing
        def nothing(log_ns: int, data: bytes) -> None:
            pass

        info = CaptureContents(capture)
        dispatch_selected(
            capture,
            info,
            lambda ch: nothing if topic_family(ch.topic) in ("rx", "state", "truth") else None,
        )

    t_read = _interleaved({"read": read_only}, repeat)["read"][1]
    total = _interleaved({"replay": lambda: replay_capture(capture, scenario)}, repeat)["replay"]
    # replay calls Link._receive (through receive_with) and InputAssembler.feed
    wrap(Link, "_receive", "Link._receive")
    wrap(InputAssembler, "feed", "InputAssembler.feed")
    wrap(InputAssembler, "collect", "InputAssembler.collect")
    wrap(Supervisor, "step", "Supervisor.step")
    try:
        t0 = clock()
        replay_capture(capture, scenario)
        timed_total = (clock() - t0) / 1e9
    finally:
        for cls, name, f in patched:
            setattr(cls, name, f)
    n = scenario.ticks * scenario.swarm.agents
    print(
        f"  one warm 1-job replay: {total[0]:.3f} s wall; with per-call timers "
        f"{timed_total:.3f} s, of which ({n} agent-ticks):"
    )
    rest = timed_total - t_read
    for label, ns in spent.items():
        rest -= ns / 1e9
        print(
            f"    {label:24s} {ns / 1e9:6.3f} s  {ns / 1e3 / n:5.1f} us/agent-tick  "
            f"({calls[label]} calls, {ns / 1e3 / max(calls[label], 1):4.1f} us each)"
        )
    print(f"    {'reading (alone)':24s} {t_read:6.3f} s  {1e6 * t_read / n:5.1f} us/agent-tick")
    print(f"    {'the rest (chunk loop, JSON)':24s} {rest:6.3f} s  "
          f"{1e6 * rest / n:5.1f} us/agent-tick")


# --------------------------------------------------------------------------- 4. raw speed


def bench_recorder(work: Path, n: int) -> None:
    import numpy as np

    from bridge.codec import state_message
    from bridge.link import Link
    from bridge.mcap_reader import read_capture
    from bridge.recorder import Recorder

    link = Link(1)
    frame = link.encode(state_message(np.zeros(4), 2, 7, 50), 0)
    path = work / "raw.mcap"
    state = np.array([0.123456789, -1.5, 2.25, 0.0625])
    t0 = time.perf_counter()
    with Recorder(path, metadata={}) as rec:
        for k in range(n):
            t_ns = (k // 10) * 20_000_000
            if k % 2:
                rec.frame("/uav/1/rx", frame, t_ns, t_ns)
            else:
                rec.state("/uav/1/state", 1, k, t_ns, state, t_ns)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    count = sum(1 for _ in read_capture(path))
    t_read = time.perf_counter() - t0
    print(f"== 4. Recorder, {n} messages (half raw frames, half JSON state)")
    print(
        f"  write {n / t_write:,.0f} msg/s ({1e6 * t_write / n:.2f} us/msg), "
        f"read_capture {count / t_read:,.0f} msg/s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="node-attack")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument(
        "--processes", action="store_true", help="also time `mavguard run` with and without capture"
    )
    parser.add_argument("--proc-repeat", type=int, default=16)
    parser.add_argument(
        "--only-processes", action="store_true", help="section 2 only (implies --processes)"
    )
    parser.add_argument("--transports", default="udp,zenoh", help="for section 2 (udp,zenoh)")
    parser.add_argument("--messages", type=int, default=200_000)
    parser.add_argument(
        "--no-replay", action="store_true", help="skip section 3 (replay), the longest"
    )
    parser.add_argument(
        "--capture",
        type=Path,
        default=None,
        help="replay this capture (scenario from its metadata) instead of recording one: "
        "sections 1 and 2 are skipped",
    )
    args = parser.parse_args(argv)
    from tools.scenario import load_scenario

    if args.capture is not None:
        import tomllib

        from bridge.replay import read_scenario_toml
        from tools.scenario import scenario_from_dict

        scenario = scenario_from_dict(tomllib.loads(read_scenario_toml(args.capture)[1]))
    else:
        scenario = load_scenario(args.scenario)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    transports = tuple(t for t in args.transports.split(",") if t)
    if not set(transports) <= {"udp", "zenoh"}:
        parser.error(f"--transports: udp and/or zenoh, not {args.transports!r}")
    with tempfile.TemporaryDirectory(prefix="bench-capture-") as tmp:
        work = Path(tmp)
        if args.only_processes:
            bench_processes(args.proc_repeat, work, transports)
            print(f"load average at the end {os.getloadavg()[0]:.2f}")
            return 0
        if args.capture is not None:
            capture = args.capture
        else:
            capture = bench_overhead(scenario, args.repeat, work)
        if args.processes and args.capture is None:
            bench_processes(args.proc_repeat, work, transports)
        if not args.no_replay:
            bench_replay(scenario, capture, args.repeat, work)
        bench_recorder(work, args.messages)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
