"""A run's results: the agents' summaries, the capture merge, ``report.json`` and the
summary printed at the end of a run."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from bridge.live_merge import LiveMerge
from tools.scenario import Scenario

if TYPE_CHECKING:  # the launcher itself never loads the agent core
    from tools.mesh import GcsRelay


def read_summaries(out: Path, ids: Sequence[int]) -> dict[int, dict[str, Any]]:
    """The per-agent summaries that exist in ``out`` (``uav-N.json``)."""
    found = {}
    for i in ids:
        path = out / f"uav-{i}.json"
        with contextlib.suppress(OSError, ValueError):
            found[i] = json.loads(path.read_text())
    return found


def merge_metadata(scenario: Scenario) -> dict[str, dict[str, str]]:
    """The merged capture's metadata records (scenario, versions, how the agents ran)."""
    from bridge.protocol import monitor_lag_for
    from bridge.provenance import capture_metadata

    run = {"clock": scenario.clock, "transport": scenario.transport,
           "monitor_lag": str(monitor_lag_for(scenario.clock))}
    return capture_metadata(scenario.name, scenario.toml(), run)


def scene_config_of(scenario: Scenario) -> Any:
    from tools.foxglove_live import scene_config

    return scene_config(scenario)


def merge_capture(out: Path, scenario: Scenario, problems: list[str],
           live: LiveMerge | None = None, scene: bool = False) -> dict[str, Any] | None:
    """capture.mcap from the agents' onboard logs: the rest of the live merge (which then
    merges afresh if the live copy went wrong), or the whole merge now; with ``scene``
    the Foxglove scene, log and location channels are added to it."""
    how = "at the end"
    scene_info: dict[str, Any] | None = None
    try:
        if live is not None:
            result = live.finish()
            how = live.how
            if live.scene_added is not None:
                added = live.scene_added
                scene_info = {"scenes": added.scenes, "logs": added.logs,
                              "locations": added.locations}
            elif live.scene_error:
                problems.append(live.scene_error)
        else:
            from bridge.merge import merge, onboard_logs

            logs = onboard_logs(out)
            if not logs:
                return None

            result = merge(logs, out / "capture.mcap", metadata=merge_metadata(scenario))
            if scene:
                from bridge.scene_capture import add_scene_channels

                try:
                    added = add_scene_channels(out / "capture.mcap", scene_config_of(scenario))
                    scene_info = {"scenes": added.scenes, "logs": added.logs,
                                  "locations": added.locations}
                except Exception as exc:  # noqa: BLE001 - the merged capture stays as it is
                    problems.append(f"scene channels not added: {exc!r}")
    except Exception as exc:  # noqa: BLE001 - a broken log must not lose the report
        problems.append(f"capture merge failed: {exc}")
        return None
    total = result.messages + (sum(scene_info.values()) if scene_info else 0)
    info: dict[str, Any] = {"path": "capture.mcap", "messages": total,  # scene included
                            "inputs": result.inputs,
                            "truncated": [Path(p).name for p in result.truncated],  # logs cut
                            "merged": how, "scene": scene_info}  # fmt: skip
    return info


def relay_counts(relay: GcsRelay | None) -> dict[str, int] | None:
    if relay is None:
        return None
    return {"to_gcs": relay.to_gcs, "from_gcs": relay.from_gcs,
            "markers_kept": relay.markers_kept}


def write_report(path: Path, report: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, path)


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


SHOWN_DECISIONS = 6
"""Decisions listed one per line in the end-of-run summary (the rest are counted)."""


def _decision_lines(report: Mapping[str, Any]) -> list[str]:
    """``UAV-1 isolates UAV-2 at 0.54 s (node)`` per decision, then removals, in time order."""
    decisions = sorted(report.get("decisions", []), key=lambda d: (d["t_s"], d["observer"]))
    lines = [f"    UAV-{d['observer']} isolates UAV-{d['suspect']} at {d['t_s']:.2f} s "
             f"({d.get('class', '?')})" for d in decisions[:SHOWN_DECISIONS]]
    if len(decisions) > SHOWN_DECISIONS:
        lines.append(f"    ... {len(decisions) - SHOWN_DECISIONS} more in report.json")
    for r in report.get("removed", []):
        t = r.get("t_s")
        lines.append(f"    UAV-{r['node']} removed from the formation"
                     + (f" at {t:.2f} s" if isinstance(t, int | float) else ""))
    return lines


LATE_WARNING = 0.5
"""Share of late agent-ticks (``runtime.late_ticks``) from which a realtime run's summary
says the machine did not keep up: a run that holds has a few late ticks (its start, a
stall: 2-24 % at 100 agents on this 2-core VM), one that has fallen behind for good nearly
all (69-99 %)."""


def _realtime_lines(report: Mapping[str, Any]) -> list[str]:
    """Deadline misses and what the lagged monitor made of them (realtime runs)."""
    rt = report.get("runtime", {})
    if report.get("clock") != "realtime" or "deadline_misses" not in rt:
        return []
    rate = rt.get("deadline_miss_rate")
    lines = [f"  realtime: {rt['deadline_misses']} late inputs"
             + (f" ({rate:.1%})" if isinstance(rate, float) else "")
             + f", {rt.get('held_sent', 0)} held-data corrections sent, "
             f"{rt.get('beyond_lag', 0)} beyond the "
             f"{rt.get('monitor_lag_ticks', 0)}-tick monitor lag"
             + (f"; state latency p99 {p99:.1f} ms"
                if isinstance(p99 := rt.get("latency_p99_ms_max"), float) else "")]
    agent_ticks = int(rt.get("ticks_planned") or 0) * len(report.get("agents", ()))
    late = int(rt.get("late_ticks") or 0)
    if agent_ticks and late >= LATE_WARNING * agent_ticks:
        lines.append(f"  realtime: {late / agent_ticks:.0%} of the agent-ticks started more "
                     "than half a period late: this machine did not hold the swarm in real "
                     "time (fewer agents, a lower rate_hz, or --clock lockstep)")
    excused = int(rt.get("missing_excused") or 0)
    if excused:
        lines.append(f"  realtime: {excused} missing-data ticks not held against their agents: "
                     "their hosts declared themselves behind (MAVGUARD_TICK.late_ms)")
    return lines


def run_warnings(scenario: Scenario, report: Mapping[str, Any]) -> list[str]:
    """What makes a completed run's results doubtful, for ``problems``: a lockstep run
    whose barrier timed out (an agent stepped without some tick's inputs, so the run is
    not deterministic, and a missing input can look like an attack)."""
    rt = report.get("runtime") or {}
    timeouts = int(rt.get("barrier_timeouts") or 0)
    if scenario.clock != "lockstep" or not timeouts:
        return []
    return [f"{timeouts} lockstep barrier timeouts (lockstep_timeout_s = "
            f"{scenario.lockstep_timeout_s:g} s) and {rt.get('missing_inputs', 0)} missing "
            "inputs: the run is not deterministic and its decisions may be false"]


def print_summary(report: Mapping[str, Any], out: Path, stream: IO[str]) -> None:
    fe = report.get("formation_error_m", {})
    fr = report.get("frames", {})
    lines = [
        f"{report['scenario']}: {len(report['agents'])} agents, {report['transport']}/"
        f"{report['clock']}, {report['wall_time_s']:.2f} s wall",
        f"  decisions {len(report['decisions'])}, alarms {len(report['alarms'])}, "
        f"removed {[r['node'] for r in report['removed']]}, "
        f"monitor ready at {report['monitor_ready_s']} s"
        if report.get("monitor_ready_s") is not None else "monitor not ready (off or cut short)",
        *_decision_lines(report),
        f"  formation error final {_num(fe.get('final'))} m, max {_num(fe.get('max'))} m",
        f"  frames sent {fr.get('sent')}, received {fr.get('received')}, "
        f"rejected {fr.get('rejected')}, malformed {fr.get('malformed')}",
        *_realtime_lines(report),
        f"  wrote {out / 'report.json'}" + (f" and {out / 'capture.mcap'}"
                                            if (out / "capture.mcap").exists() else ""),
    ]
    for p in report.get("problems", []):
        lines.append(f"  problem: {p}")
    stream.write("\n".join(lines) + "\n")
    stream.flush()


# --------------------------------------------------------------------------- report.json

_FRAME_DETAIL = ("received", "checked", "unchecked", "accepted", "bad_crc", "bad_signature",
                 "stale_timestamp", "unsigned", "malformed", "own_sysid", "own_sysid_ignored",
                 "bad_content", "radio_lost", "queue_dropped", "stranger_datagrams",
                 "stranger_datagrams_dropped")


def build_report(scenario: Scenario, summaries: Mapping[int, Mapping[str, Any]], *,
                 wall_time_s: float | None, run_id: str = "", complete: bool = True,
                 problems: Sequence[str] = (), capture: Mapping[str, Any] | None = None,
                 gcs: Mapping[str, int] | None = None,
                 faults: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """``report.json`` (SPEC §4) from the per-agent summaries (missing agents tolerated:
    the formation error is then over the agents that have one, ``faults`` says who died)."""
    import numpy as np

    from agents.formation import formation_error

    rate = scenario.rate_hz
    decisions = sorted((dict(d) for s in summaries.values() for d in s.get("decisions", [])),
                       key=lambda d: (d["tick"], d["observer"], d["suspect"]))
    alarms = sorted((dict(a) for s in summaries.values() for a in s.get("alarms", [])),
                    key=lambda a: (a["tick"], a["observer"]))
    first_removal: dict[int, dict[str, Any]] = {}
    for s in summaries.values():
        for r in s.get("removals", []):
            node = int(r["node"])
            held = first_removal.get(node)
            if held is None or r["tick"] < held["tick"]:
                first_removal[node] = {"node": node, "tick": int(r["tick"]),
                                       "t_s": r["tick"] / rate, "by": []}
    for s in summaries.values():
        for r in s.get("removals", []):
            first_removal[int(r["node"])]["by"].append(int(r["observer"]))
    removed = [dict(first_removal[n], by=sorted(set(first_removal[n]["by"])))
               for n in sorted(first_removal)]

    ready_ticks = [s.get("ready_tick") for s in summaries.values()]
    all_ready = bool(ready_ticks) and all(r is not None for r in ready_ticks)
    ready_tick = max(int(r) for r in ready_ticks if r is not None) if all_ready else 0
    monitor_ready_s = ready_tick / rate if all_ready else None

    # formation error per tick over the agents still in the formation
    offsets = np.asarray(scenario.swarm.offsets, dtype=float)
    ids = sorted(summaries)
    errors: list[float] = []
    if ids:
        # an agent is in the formation while it has a truth record: a crashed hosted
        # agent's ends at its crash, a restarted agent's summary is its fresh life's, from
        # its start tick on; agents without a summary (dead) have none
        starts = {i: int(summaries[i].get("start_tick") or 0) for i in ids}
        ends = {i: starts[i] + len(summaries[i]["truth"]) for i in ids}
        horizon = max(ends.values())
        width = len(summaries[ids[0]]["truth"][0])
        truth = np.full((scenario.swarm.agents, horizon, width), np.nan)  # (N, T+1, n)
        for i in ids:
            truth[i - 1, starts[i]:ends[i]] = summaries[i]["truth"]
        for t in range(horizon):
            active = [i for i in ids if starts[i] <= t < ends[i] and not (
                i in first_removal and first_removal[i]["tick"] < t)]
            if active:  # else nobody is left: the error stops where the last one left
                errors.append(formation_error(truth[:, t, 0::2], offsets, active))
    fe: dict[str, Any] = {
        "final": errors[-1] if errors else None,
        "max": max(errors) if errors else None,
        "max_after_ready": (max(errors[ready_tick:]) if errors[ready_tick:] else None),
    }

    frames_total: dict[str, int] = {k: 0 for k in ("sent", *_FRAME_DETAIL, "rejected")}
    per_agent = {}
    for i in ids:
        f = summaries[i].get("frames", {})
        per_agent[str(i)] = f
        for k, v in f.items():
            frames_total[k] = frames_total.get(k, 0) + int(v)
    frames = {"sent": frames_total["sent"], "received": frames_total["received"],
              "rejected": frames_total["rejected"], "malformed": frames_total["malformed"],
              "detail": {k: frames_total[k] for k in frames_total
                         if k not in ("sent", "received", "rejected", "malformed")},
              "per_agent": per_agent}

    runtime_keys = ("barrier_timeouts", "deadline_misses", "missing_inputs", "late_ticks",
                    "marker_resends", "markers_repeated", "busy_waits", "held_sent",
                    "held_uncorrected", "late_corrections", "monitor_missing",
                    "missing_excused")
    runtime: dict[str, Any] = {k: sum(int(s.get("runtime", {}).get(k) or 0)
                                      for s in summaries.values()) for k in runtime_keys}
    # late inputs the lagged monitor could not correct (docs/design.md, "Held data")
    runtime["beyond_lag"] = (runtime["monitor_missing"] + runtime["held_uncorrected"]
                             + runtime["late_corrections"])
    runtime["monitor_lag_ticks"] = max((int(s.get("runtime", {}).get("monitor_lag_ticks") or 0)
                                        for s in summaries.values()), default=0)
    lat = [float(s["runtime"]["latency_p99_ms"]) for s in summaries.values()
           if s.get("runtime", {}).get("latency_p99_ms") is not None]
    runtime["latency_p99_ms_max"] = max(lat) if lat else None
    pauses = [float(s["runtime"]["gc_pause_max_ms"]) for s in summaries.values()
              if s.get("runtime", {}).get("gc_pause_max_ms") is not None]
    runtime["gc_pause_max_ms"] = max(pauses) if pauses else None
    # idle waits for late neighbours (bridge.host): a host's figure, on each of its agents
    runtime["late_wait_ms_max"] = max((int(s.get("runtime", {}).get("late_wait_ms") or 0)
                                       for s in summaries.values()), default=0)
    rss = [float(s["max_rss_mb"]) for s in summaries.values() if s.get("max_rss_mb")]
    runtime["max_rss_mb"] = max(rss) if rss else None
    hosted = {i: max(1, int(s.get("runtime", {}).get("agents_in_process") or 1))
              for i, s in summaries.items()}
    host_of = {i: (s.get("host"), hosted[i]) if s.get("host") is not None else ("agent", i)
               for i, s in summaries.items()}
    hosts = set(host_of.values())
    runtime["processes"] = len(hosts) if summaries else None
    runtime["agents_per_process"] = max(hosted.values(), default=None)
    # hosts forked from the launcher (tools.prefork), the others started as fresh interpreters
    runtime["forked_processes"] = len({host_of[i] for i, s in summaries.items()
                                       if s.get("runtime", {}).get("forked")})
    per_agent_rss = [float(s["max_rss_mb"]) / hosted[i] for i, s in summaries.items()
                     if s.get("max_rss_mb")]
    runtime["rss_mb_per_agent"] = max(per_agent_rss) if per_agent_rss else None
    # the same in proportional set size (pages shared between processes counted in shares:
    # forked hosts share their launcher's), at the end of each host's run
    per_agent_pss = [float(s["pss_mb"]) / hosted[i] for i, s in summaries.items()
                     if s.get("pss_mb")]
    runtime["pss_mb_per_agent"] = max(per_agent_pss) if per_agent_pss else None
    nice = [s["runtime"]["niceness"] for s in summaries.values()
            if s.get("runtime", {}).get("niceness") is not None]
    runtime["niceness"] = max(nice) if nice else None  # the least favoured agent
    # a host's CPU is shared by its agents (every hosted agent reports the process's)
    cpu = [s["cpu_run_s"] / max(s.get("ticks", 0), 1) / hosted[i] for i, s in summaries.items()
           if s.get("cpu_run_s") is not None]
    runtime["cpu_ms_per_agent_tick"] = 1000 * sum(cpu) / len(cpu) if cpu else None
    # the ticks every agent that did not crash (next to others in a host) finished
    ticks_done = [s.get("ticks", 0) for s in summaries.values()
                  if s.get("crashed_tick") is None] or [0]
    runtime["ticks"] = min(ticks_done) if ticks_done else 0
    runtime["ticks_planned"] = scenario.ticks
    expected = scenario.ticks * max(len(ids), 1)
    if scenario.clock == "realtime" and expected:
        runtime["deadline_miss_rate"] = runtime["deadline_misses"] / (
            expected * max(1, _mean_degree(scenario)))

    report: dict[str, Any] = {
        "scenario": scenario.name,
        "agents": list(scenario.swarm.ids),
        "attacks": [a.as_dict() for a in scenario.attacks],
        "decisions": decisions,
        "alarms": alarms,
        "removed": removed,
        "monitor_ready_s": monitor_ready_s,
        "formation_error_m": fe,
        "frames": frames,
        "wall_time_s": wall_time_s,
        "transport": scenario.transport,
        "clock": scenario.clock,
        "rate_hz": rate,
        "duration_s": scenario.duration_s,
        "seed": scenario.seed,
        "signing": scenario.signing.enabled,
        "run_id": run_id,
        "complete": complete,
        "runtime": runtime,
        "final_truth": {str(i): summaries[i].get("final_truth") for i in ids},
        "problems": list(problems),
    }
    report["faults"] = [_fault_row(dict(f), report, summaries, rate) for f in faults]
    if capture is not None:
        report["capture"] = dict(capture)
    if gcs is not None:
        report["gcs"] = dict(gcs)
        # what the agents' ground-station services did, summed (bridge.gcs.GcsCounters)
        served = [s["gcs"] for s in summaries.values() if s.get("gcs")]
        if served:
            report["gcs"]["services"] = {k: sum(int(c.get(k, 0)) for c in served)
                                         for k in served[0]}
    return report


def _fault_row(fault: dict[str, Any], report: Mapping[str, Any],
               summaries: Mapping[int, Mapping[str, Any]], rate: float) -> dict[str, Any]:
    """A fault of ``report.json``: what, which agents, when planned (``at_s``) and noticed
    by the launcher, the newest state of it any survivor got (``last_frame_s``), when a
    survivor's lockstep barrier first gave up on it (``seen_s``), who named it and when
    it was removed; for a restart when the fresh agent rejoined (``rejoined_s``)."""
    agents = set(fault["agents"])
    seen = [m["tick"] for s in summaries.values() for m in s.get("missing", [])
            if m["agent"] in agents]
    fault["seen_s"] = min(seen) / rate if seen else None
    last = [t for s in summaries.values() for a in agents
            if (t := s.get("last_state_tick", {}).get(str(a))) is not None]
    fault["last_frame_s"] = max(last) / rate if last else None
    named = [d for d in report["decisions"] if d["suspect"] in agents]
    fault["named_by"] = sorted({d["observer"] for d in named})
    fault["named_s"] = min(d["t_s"] for d in named) if named else None
    removed = [r for r in report["removed"] if r["node"] in agents]
    fault["removed_s"] = min(r["t_s"] for r in removed) if removed else None
    if fault["kind"] == "restart":  # when the fresh agent took part again
        starts = [int(s["start_tick"]) for a in agents
                  if (s := summaries.get(a)) is not None and s.get("start_tick")]
        fault["rejoined_s"] = max(starts) / rate if starts else None
    return fault


def _mean_degree(scenario: Scenario) -> float:
    return 2 * len(scenario.swarm.edges) / scenario.swarm.agents
