"""One run of a battery: the scenario run in lockstep in this process, and its score.

Each run of a :class:`tools.battery.Battery` is a scenario run in lockstep by the
in-process runner (:func:`tools.launcher.run_inprocess`: the agents' own
:class:`bridge.runtime.AgentLoop`, real MAVLink 2 frames over the memory transport, the
attack stages of the scenario) and scored on its ``report.json`` (SPEC §5):

``isolated``
    every neighbour of the target names the target, nobody names anyone else
    (after the attack start; anything before it is a false alarm).
``honest_named``
    some decision names an agent other than the target (wrong isolation).
``partial``
    the target is named, by some but not all of its neighbours, nobody else is named.
``detected``
    a decision or an alarm at or after the attack start.
``prevented``
    no decision and no alarm, and receivers rejected frames (bad signature, CRC,
    stale timestamp): the attack never reached the monitors (e.g. a keyless spoofer or
    replayer against a signed swarm).
``missed``
    nothing at all: no monitor event, nothing rejected.

Detection latency = first decision naming the target minus the attack start (SPEC §5);
isolation latency = the time the last neighbour names it. False alarms = decisions or
alarms after warm-up in attack-free runs and before the attack start in attack runs;
their exposure is the flight time between ``monitor_ready_s`` and the end (free runs)
or the attack start. Drop and delay remove or age the target's data: the monitors skip
the tests that need it (``fresh = False``), so they are *observed* as missing inputs
(``missing_inputs`` of the runtime), not isolated; for them the score that matters is
``honest_named`` (is an honest node blamed for the missing data?).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from tools.battery import RunSpec

__all__ = ["error_result", "neighbours_of", "run_one", "run_or_error", "score"]


def neighbours_of(edges: Iterable[Sequence[int]], node: int) -> set[int]:
    return {b if a == node else a for a, b in edges if node in (a, b)}


def score(run: RunSpec, report: Mapping[str, Any],
          edges: Sequence[Sequence[int]]) -> dict[str, Any]:
    """Score one report (see the module docstring); JSON-able."""
    ready = report.get("monitor_ready_s")
    decisions = report["decisions"]
    alarms = report["alarms"]
    duration = float(report["duration_s"])
    free = run.kind == "free"
    start = duration if free else run.start_s
    ready_s = float(ready) if ready is not None else duration
    exposure = max(0.0, start - ready_s)
    false_alarms = [e for e in decisions + alarms if e["t_s"] < start]
    out: dict[str, Any] = {
        "index": run.index, "family": run.family, "kind": run.kind, "sweep": run.sweep,
        "value": run.value, "swarm": run.swarm_label, "noise": list(run.noise),
        "default_noise": run.default_noise, "target": run.target, "seed": run.seed,
        "signing": run.signing, "ready_s": ready, "exposure_s": exposure,
        "false_alarms": len(false_alarms),
        "false_alarm_events": [dict(e) for e in false_alarms][:5],
        "missing_inputs": int(report["runtime"].get("missing_inputs", 0)),
        "rejected": int(report["frames"]["rejected"]),
    }
    if free:
        return out
    after_d = [d for d in decisions if d["t_s"] >= start]
    after_a = [a for a in alarms if a["t_s"] >= start]
    nbrs = neighbours_of(edges, run.target)
    namers = {d["observer"] for d in after_d if d["suspect"] == run.target}
    wrong = sorted({(d["observer"], d["suspect"]) for d in after_d if d["suspect"] != run.target})
    named_t = [d["t_s"] for d in after_d if d["suspect"] == run.target]
    isolated = bool(nbrs) and nbrs <= namers and not wrong
    last = None
    if nbrs <= namers:
        last = max(min(d["t_s"] for d in after_d if d["suspect"] == run.target
                       and d["observer"] == o) for o in nbrs)
    detected = bool(after_d or after_a)
    out.update({
        "isolated": isolated,
        "honest_named": bool(wrong),
        "wrong": [list(w) for w in wrong][:6],
        "partial": bool(namers) and not (nbrs <= namers) and not wrong,
        "detected": detected,
        "prevented": not detected and out["rejected"] > 0,
        "missed": not detected and out["rejected"] == 0,
        "latency_s": (min(named_t) - start) if named_t else None,
        "isolation_latency_s": (last - start) if last is not None else None,
        "first_event_s": (min(e["t_s"] for e in after_d + after_a) - start) if detected else None,
        "classes": sorted({d["class"] for d in after_d if d["suspect"] == run.target}),
    })
    return out


def run_one(run: RunSpec, late: float = 0.0) -> dict[str, Any]:
    """Run and score one battery entry in this process (lockstep, in-process); ``late``:
    emulated realtime deadline misses (:func:`tools.launcher.run_inprocess`, seeded by
    the run's seed)."""
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict

    started = time.perf_counter()
    cpu = time.process_time()
    scenario = scenario_from_dict(run.scenario)
    summaries = run_inprocess(scenario, late=late, late_seed=run.seed)
    report = build_report(scenario, summaries, wall_time_s=None)
    out = score(run, report, scenario.swarm.edges)
    out["wall_s"] = time.perf_counter() - started
    out["cpu_s"] = time.process_time() - cpu
    return out


def error_result(run: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The result recorded for a run that failed with ``exc`` (``error`` names it)."""
    return {"index": run.index, "family": run.family, "kind": run.kind, "value": run.value,
            "swarm": run.swarm_label, "error": f"{type(exc).__name__}: {exc}"}


def run_or_error(run: RunSpec, late: float = 0.0) -> dict[str, Any]:
    """:func:`run_one`, or :func:`error_result` if it raised (what workers run)."""
    try:
        return run_one(run, late)
    except Exception as exc:  # noqa: BLE001 - one broken run must not lose the battery
        return error_result(run, exc)
