"""Benchmark of capture, merge and replay (prints figures; not a test).

1. Capture overhead on a lockstep run: the in-process swarm
   (``tools.launcher.run_inprocess``: the agents' own AgentLoop code, all agents
   in one thread) with and without the per-agent Recorders, plus the merge
   into ``capture.mcap``; best of ``--repeat`` runs each. The in-process run
   serialises every agent on one core, so the ratio is the CPU share of
   recording. ``--processes`` also times ``mavguard run`` (real agent
   processes, Zenoh) with and without ``--no-capture``. Target: <= 10 %.
2. Replay speed of the 6-agent, 10 s capture (``bridge.replay.replay_capture``),
   end to end and split into its parts (reading the capture, building the
   Supervisors, Link decode, the rest). Target: >= 50x real time.
3. Merge speed (messages/s) and raw Recorder write / read speed.

Usage: ``python -m tools.bench_capture [--scenario node-attack] [--repeat 3] [--processes]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

CPU: dict[str, float] = {}
"""Best CPU time (this process) of the last ``_best`` call per label."""


def _best(fn: Any, repeat: int, label: str = "") -> float:
    """Best wall time of ``repeat`` calls; the best CPU time goes to ``CPU[label]``.

    CPU time is printed too: on a loaded 2-core machine it is the steadier figure.
    """
    best = cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    CPU[label] = cpu
    return best


def bench_overhead(scenario: Any, repeat: int, work: Path) -> Path:
    from bridge.recorder import capture_metadata, merge
    from tools.launcher import run_inprocess

    def plain() -> None:
        run_inprocess(scenario, None)

    out = work / "run"

    def recorded() -> None:
        out.mkdir(exist_ok=True)
        for p in out.glob("*.mcap"):
            p.unlink()
        run_inprocess(scenario, out)

    plain()  # warm-up: imports, caches
    t_plain = _best(plain, repeat, "plain")
    t_rec = _best(recorded, repeat, "recorded")
    logs = sorted(out.glob("uav-*.mcap"))
    meta = capture_metadata(scenario.name, scenario.source.read_text())
    t_merge = _best(lambda: merge(logs, out / "capture.mcap", metadata=meta), repeat, "merge")
    result = merge(logs, out / "capture.mcap", metadata=meta)
    size = (out / "capture.mcap").stat().st_size
    print(
        f"== capture overhead, {scenario.name} ({scenario.swarm.agents} agents, "
        f"{scenario.duration_s:g} s, lockstep in-process, best of {repeat})"
    )
    c_plain, c_rec, c_merge = CPU["plain"], CPU["recorded"], CPU["merge"]
    print("                            wall s    cpu s")
    print(f"  run without capture      {t_plain:7.3f}  {c_plain:7.3f}")
    print(
        f"  run with onboard logs    {t_rec:7.3f}  {c_rec:7.3f}   (cpu +"
        f"{100 * (c_rec / c_plain - 1):5.1f} %, wall +{100 * (t_rec / t_plain - 1):5.1f} %)"
    )
    print(
        f"  merge                    {t_merge:7.3f}  {c_merge:7.3f}   ({result.messages} "
        f"messages, {result.messages / c_merge:,.0f} msg/s cpu, {size / 1e6:.2f} MB)"
    )
    alone = _rerecord(logs, work, repeat)
    print(
        f"  Recorder alone on this run's {result.messages} messages: {alone:.3f} s cpu "
        f"({1e6 * alone / result.messages:.2f} us/msg, {100 * alone / c_plain:.1f} % of the "
        "run's cpu)"
    )
    inside = _recorder_share(scenario, work)
    print(
        f"  recorder's own time in a recorded run: {inside[0]:.3f} s of {inside[1]:.3f} s "
        f"({100 * inside[0] / inside[1]:.1f} %; timed per call, same run: robust to load)"
    )
    print(f"  merge / run without capture: {100 * t_merge / t_plain:.1f} % wall")
    total = (c_rec + c_merge) / c_plain - 1
    wall_total = (t_rec + t_merge) / t_plain - 1
    print(
        f"  capture overhead total   cpu {100 * total:5.1f} %, wall {100 * wall_total:5.1f} %"
        "   (target <= 10 %)"
    )
    return out / "capture.mcap"


def _rerecord(logs: list[Path], work: Path, repeat: int) -> float:
    """Best CPU time to record the onboard logs' messages again (JSON bodies pre-parsed)."""
    import json

    from bridge.recorder import Recorder, read_capture

    per_log = []
    for p in logs:
        rows = []
        for m in read_capture(p):
            raw = m.topic.endswith(("/tx", "/rx"))
            body: Any = m.data if raw else json.loads(m.data)
            rows.append((raw, m.topic, body, m.log_time_ns))
        per_log.append(rows)

    def record() -> None:
        for i, rows in enumerate(per_log):
            with Recorder(work / f"again-{i}.mcap", metadata={"scenario": {"name": "x"}}) as r:
                for raw, topic, payload, t_ns in rows:
                    if raw:
                        r.frame(topic, payload, t_ns, t_ns)
                    else:
                        r.json(topic, payload, t_ns, t_ns)

    _best(record, repeat, "rerecord")
    return CPU["rerecord"]


def _recorder_share(scenario: Any, work: Path) -> tuple[float, float]:
    """(seconds inside Recorder calls, wall of the run) for one recorded in-process run."""
    import bridge.recorder as recorder
    from tools.launcher import run_inprocess

    spent = [0]
    clock = time.perf_counter_ns

    class TimedRecorder(recorder.Recorder):
        def frame(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().frame(*a, **k)
            spent[0] += clock() - t0

        def json(self, *a: Any, **k: Any) -> None:
            t0 = clock()
            super().json(*a, **k)
            spent[0] += clock() - t0

        def close(self) -> None:
            t0 = clock()
            super().close()
            spent[0] += clock() - t0

    original = recorder.Recorder
    out = work / "timed"
    out.mkdir(exist_ok=True)
    recorder.Recorder = TimedRecorder  # type: ignore[misc]
    try:
        t0 = time.perf_counter()
        run_inprocess(scenario, out)
        wall = time.perf_counter() - t0
    finally:
        recorder.Recorder = original  # type: ignore[misc]
    return spent[0] / 1e9, wall


def bench_processes(scenario: Any, work: Path) -> None:
    def run(*extra: str) -> float:
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "tools.cli",
                "run",
                str(scenario.source),
                "--out",
                str(work / f"proc{len(extra)}"),
                "--quiet",
                *extra,
            ],
            check=True,
            timeout=600,
        )
        return time.perf_counter() - t0

    t_plain = run("--no-capture")
    t_rec = run()
    print(f"== mavguard run (processes), {scenario.name}")
    print(f"  --no-capture             {t_plain:7.3f} s")
    print(f"  with capture + merge     {t_rec:7.3f} s   (+{100 * (t_rec / t_plain - 1):5.1f} %)")


def bench_replay(scenario: Any, capture: Path, repeat: int) -> None:
    from agents.supervisor import Supervisor
    from bridge.link import Link
    from bridge.recorder import read_capture, topic_agent, topic_family
    from bridge.replay import replay_capture

    sim_s = scenario.duration_s
    _best(lambda: replay_capture(capture, scenario), repeat, "replay")
    msgs: list[Any] = []
    _best(lambda: msgs.__setitem__(slice(None), list(read_capture(capture))), repeat, "read")
    _best(
        lambda: [
            Supervisor(i, scenario.swarm, scenario.vehicle, scenario.monitor, scenario.rate_hz)
            for i in scenario.swarm.ids
        ],
        repeat,
        "build",
    )
    t_replay, t_read, t_build = CPU["replay"], CPU["read"], CPU["build"]
    wall_1 = _best(lambda: replay_capture(capture, scenario, jobs=1), repeat, "wall1")
    wall_2 = _best(lambda: replay_capture(capture, scenario, jobs=2), repeat, "wall2")
    rx = [
        (topic_agent(m.topic), m.data, m.log_time_ns) for m in msgs if topic_family(m.topic) == "rx"
    ]

    def decode() -> None:
        links = {i: Link(i, signing=scenario.signing) for i in scenario.swarm.ids}
        for agent, data, t_ns in rx:
            links[agent].receive(data, t_ns)

    _best(decode, repeat, "link")
    t_link = CPU["link"]
    print(
        f"== replay, {capture.name}: {len(msgs)} messages, {len(rx)} rx frames, "
        f"{sim_s:g} s of scenario (best of {repeat}, CPU seconds)"
    )
    print(
        f"  replay, cpu              {t_replay:7.3f} s   = {sim_s / t_replay:6.1f}x real time"
        "   (target >= 50x)"
    )
    print(f"  replay, wall, 1 process  {wall_1:7.3f} s   = {sim_s / wall_1:6.1f}x real time")
    print(f"  replay, wall, 2 processes{wall_2:7.3f} s   = {sim_s / wall_2:6.1f}x real time")
    steady = t_replay - t_build
    print(f"  cpu without the design   {steady:7.3f} s   = {sim_s / steady:6.1f}x real time")
    print(f"    read capture           {t_read:7.3f} s   ({len(msgs) / t_read:,.0f} msg/s)")
    print(f"    Supervisor design x{scenario.swarm.agents}   {t_build:7.3f} s")
    print(
        f"    ticks: checks, Link, assembler, Supervisor.step {steady - t_read:7.3f} s "
        f"({1e6 * (steady - t_read) / (scenario.ticks * scenario.swarm.agents):.0f} "
        "us per agent-tick)"
    )
    print(
        f"    (Link.receive on all {len(rx)} rx frames would be {t_link:.3f} s, "
        f"{1e6 * t_link / max(len(rx), 1):.1f} us/frame)"
    )


def bench_recorder(work: Path, n: int) -> None:
    from bridge.codec import new_mavlink, state_message
    from bridge.link import Link
    from bridge.recorder import Recorder, read_capture, state_json

    link = Link(1)
    frame = link.encode(state_message(__import__("numpy").zeros(4), 2, 7, 50), 0)
    del new_mavlink
    path = work / "raw.mcap"
    t0 = time.perf_counter()
    with Recorder(path, metadata={}) as rec:
        for k in range(n):
            t_ns = (k // 10) * 20_000_000
            if k % 2:
                rec.frame("/uav/1/rx", frame, t_ns, t_ns)
            else:
                rec.json("/uav/1/state", state_json(1, k, t_ns, [0.1, 0.2, 0.3, 0.4]), t_ns)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    count = sum(1 for _ in read_capture(path))
    t_read = time.perf_counter() - t0
    print(f"== Recorder, {n} messages (half raw frames, half JSON state)")
    print(
        f"  write {n / t_write:,.0f} msg/s ({1e6 * t_write / n:.1f} us/msg), "
        f"read {count / t_read:,.0f} msg/s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="node-attack")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--processes", action="store_true", help="also time `mavguard run` with and without capture"
    )
    parser.add_argument("--messages", type=int, default=200_000)
    args = parser.parse_args(argv)
    from tools.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory(prefix="bench-capture-") as tmp:
        work = Path(tmp)
        capture = bench_overhead(scenario, args.repeat, work)
        bench_replay(scenario, capture, args.repeat)
        bench_recorder(work, args.messages)
        if args.processes:
            bench_processes(scenario, work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
