"""What the ground-station services cost an agent; prints figures.

Runs a scenario's swarm in this process, lockstep over the memory transport (the agent
loop of the processes, :class:`bridge.runtime.AgentLoop`, no sockets), with and without
:class:`bridge.gcs.GcsServices` and a silent ground station on the hub, and prints per
agent-tick: process CPU (median of the repeats), frames and bytes sent, frames the
receivers checked and decoded. The issue asks for less than 10 % of an agent-tick.

Usage::

    python -m tools.bench_gcs [--scenario node-attack] [--duration 10] [--repeats 5]
                              [--signing]

Run it on a quiet machine: the CPU figures are the machine's as much as the code's.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

GCS_SYSID = 255


def run_lockstep(scenario: Any, *, services: bool, write: bytes | None = None,
                 write_tick: int = 0, out: Path | None = None) -> dict[str, Any]:
    """Run ``scenario`` lockstep over a memory hub with a ground station (sysid 255) on it.

    ``services``: every agent gets its :class:`bridge.gcs.GcsServices`. The station sends
    ``write`` (frame bytes) before tick ``write_tick``. With ``out`` the agents record and
    ``out/capture.mcap`` is their merged capture. Returns ``summaries`` (per agent id),
    ``heard`` (the transport messages the station got), the ``loops`` and ``cpu_s``, the
    process CPU of the ticks (set-up and monitor design left out).
    """
    from bridge.clock import LockstepClock
    from bridge.gcs import GcsServices
    from bridge.merge import merge
    from bridge.provenance import capture_metadata
    from bridge.recorder import Recorder
    from bridge.runtime import AgentLoop, AgentPlan
    from bridge.transport.memory import MemoryHub
    from tools.placement import attack_placement

    metadata = capture_metadata(scenario.name, scenario.toml())
    recorders = ({i: Recorder(out / f"uav-{i}.mcap", metadata=metadata)
                  for i in scenario.swarm.ids} if out is not None else {})
    hub = MemoryHub()
    station = hub.endpoint(GCS_SYSID)
    period_ns = int(round(1e9 / scenario.rate_hz))
    place = attack_placement(scenario)
    loops = []
    for i in scenario.swarm.ids:
        plan = AgentPlan.from_scenario(scenario, i)
        loops.append(AgentLoop(plan, transport=hub.endpoint(i), clock=LockstepClock(period_ns),
                               attacks=place(i), recorder=recorders.get(i),
                               gcs=GcsServices.for_agent(plan, "bench") if services else None))
    heard: list[bytes] = []
    try:
        started = time.process_time()
        for tick in range(scenario.ticks):
            if write is not None and tick == write_tick:
                station.send(write)
            for loop in loops:
                loop.broadcast(tick)
            heard.extend(station.recv(0.0))
            for loop in loops:
                loop.pump(0.0)
                waiting = loop.waiting_for(tick)
                if waiting:
                    loop.give_up_on(waiting, tick)
                loop.consume_and_step(tick)
        cpu_s = time.process_time() - started
        summaries = {loop.id: loop.summary() for loop in loops}
    finally:
        for rec in recorders.values():
            rec.close()
        for loop in loops:
            loop.transport.close()
        station.close()
    if out is not None:
        merge(sorted(out.glob("uav-*.mcap")), out / "capture.mcap", metadata=metadata)
    return {"summaries": summaries, "heard": heard, "loops": loops, "cpu_s": cpu_s}


def _figures(scenario: Any, services: bool) -> dict[str, float]:
    run = run_lockstep(scenario, services=services)
    cpu = run["cpu_s"]
    s = run["summaries"]
    ticks = scenario.ticks * len(s)
    return {"cpu_us": 1e6 * cpu / ticks,
            "sent": sum(v["frames"]["sent"] for v in s.values()) / ticks,
            "bytes": sum(map(len, run["heard"])) / ticks,
            "checked": sum(v["frames"]["checked"] for v in s.values()) / ticks}


def main(argv: list[str] | None = None) -> int:
    from tools.scenario import load_scenario, scenario_from_dict, scenario_table

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="node-attack")
    ap.add_argument("--duration", type=float, default=10.0, help="scenario seconds")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--signing", action="store_true", help="sign every frame")
    args = ap.parse_args(argv)
    table = scenario_table(load_scenario(args.scenario))
    table["duration_s"] = args.duration
    if args.signing:
        table["signing"] = {"enabled": True}
    scenario = scenario_from_dict(table)
    rows: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    _figures(scenario, True)  # warm-up (imports, first allocations), not counted
    for _ in range(max(1, args.repeats)):
        for services in (False, True):  # interleaved: a load change hits both alike
            rows[services].append(_figures(scenario, services))
    med = {k: {f: statistics.median(r[f] for r in v) for f in v[0]} for k, v in rows.items()}
    print(f"{scenario.name}: {len(scenario.swarm.ids)} agents x {scenario.ticks} ticks, "
          f"lockstep in process, signing {'on' if args.signing else 'off'}, "
          f"{args.repeats} repeats (medians per agent-tick)")
    print(f"{'':>16} {'CPU us':>9} {'frames sent':>12} {'bytes heard':>12} {'checked':>8}")
    for services in (False, True):
        m = med[services]
        print(f"{'with GCS' if services else 'without':>16} {m['cpu_us']:9.1f} "
              f"{m['sent']:12.3f} {m['bytes']:12.1f} {m['checked']:8.3f}")
    extra = med[True]["cpu_us"] / med[False]["cpu_us"] - 1.0
    print(f"GCS services: {100 * extra:+.1f} % CPU per agent-tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
