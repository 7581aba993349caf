"""An agent's results: the per-agent summary the launcher builds its report from.

:func:`agent_summary` reads a finished (or stopped) :class:`bridge.runtime.AgentLoop`:
frame counters (every frame in exactly one counter), runtime figures (barrier timeouts,
deadline misses, latency quantiles, CPU and memory of its process), the monitor's
decisions, alarms, accusations and removals, and its truth (:class:`TruthTrack`).
:func:`write_summary` writes one atomically for the launcher to read after the agent's
process exits.
"""

from __future__ import annotations

import json
import os
import resource
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bridge.recorder import uav_topic


class TruthTrack:
    """The truth an agent's emulator went through, one row per tick, in one preallocated
    float64 array: no Python object per tick for the garbage collector to walk in a long
    run (a host of 50 agents flying for minutes would hold hundreds of thousands)."""

    def __init__(self, first: Any, ticks: int) -> None:
        row = np.asarray(first, dtype=np.float64)
        self._rows = np.empty((max(ticks, 0) + 1, row.size))
        self._rows[0] = row
        self._n = 1

    def append(self, row: Any) -> None:
        if self._n == len(self._rows):  # more ticks than planned: grow
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
        self._rows[self._n] = row
        self._n += 1

    def last(self) -> list[float]:
        return [float(v) for v in self._rows[self._n - 1].tolist()]

    def tolist(self) -> list[list[float]]:
        return self._rows[: self._n].tolist()


def agent_summary(loop: Any, wall_time_s: float | None = None) -> dict[str, Any]:
    """Per-agent results (JSON-able) of ``loop`` (a :class:`bridge.runtime.AgentLoop`)."""
    c = loop.link.counters
    link = c.as_dict()
    frames = {"sent": loop.counters.sent, **link,
              "received": (link["received"] + loop.counters.unchecked + loop.radio_lost
                           + loop.queue_dropped),
              "radio_lost": loop.radio_lost,
              "queue_dropped": loop.queue_dropped,
              "checked": link["received"], "unchecked": loop.counters.unchecked,
              "rejected": c.rejected, "own_sysid_ignored": loop.counters.own_sysid,
              "bad_content": loop.assembler.bad_content}
    ticks = loop.ticks_done
    t_end_ns = ticks * loop.plan.period_ns
    if loop.recorder is not None and not getattr(loop.recorder, "closed", False):
        loop.recorder.json(uav_topic(loop.id, "summary"),
                           {"agent": loop.id, "tick": ticks, "t_s": t_end_ns / 1e9,
                            "frames": {k: int(v) for k, v in frames.items()}}, t_end_ns)
    sup = loop.core.supervisor
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "agent": loop.id,
        "scenario": loop.plan.scenario_name,
        "ticks": ticks,
        "ticks_planned": loop.plan.ticks,
        "start_tick": loop.start_tick,
        "rate_hz": loop.plan.rate_hz,
        "frames": frames,
        "frames_from": {str(k): v for k, v in sorted(loop.frames_from.items())},
        "runtime": {
            "barrier_timeouts": loop.counters.barrier_timeouts,
            "deadline_misses": loop.counters.deadline_misses,
            "missing_inputs": loop.counters.missing_inputs,
            # re-announced tick markers (AgentLoop.send_marker), in neither frames.sent nor
            # frames.received: wall-time effects, so the frame counters stay lockstep's
            "marker_resends": loop.counters.marker_resends,
            "markers_repeated": loop.counters.markers_repeated,
            "busy_waits": loop.counters.busy_waits,
            "busy_markers_sent": loop.counters.busy_markers_sent,
            "behind_markers_sent": loop.counters.behind_markers_sent,
            "late_ticks": loop.counters.late_ticks,
            "monitor_lag_ticks": loop.monitor_lag,
            "monitor_missing": loop.lagged.missing if loop.lagged else None,
            "missing_excused": sup.excused if loop.lagged else None,
            "held_sent": loop.counters.held_sent,
            "held_corrections": loop.lagged.corrected if loop.lagged else None,
            "held_uncorrected": loop.lagged.uncorrected if loop.lagged else None,
            "late_corrections": loop.assembler.late_corrections,
            "latency_p50_ms": loop.latency.quantile_ms(0.50),
            "latency_p95_ms": loop.latency.quantile_ms(0.95),
            "latency_p99_ms": loop.latency.quantile_ms(0.99),
            "latency_samples": int(loop.latency.counts.sum()),
            "niceness": loop.niceness,
            "cpu": loop.cpu,
            "forked": loop.forked,
            "agents_in_process": loop.hosted,
            "host_markers_rejected": loop.counters.host_markers_rejected,
            "late_wait_ms": loop.counters.late_wait_ms,
            **(loop.gc_pauses.as_dict() if loop.gc_pauses is not None else {}),
        },
        "decisions": loop.decisions,
        "alarms": loop.alarms,
        "accusations": loop.accusations,
        "removals": loop.removals,
        "missing": loop.missing,
        "gcs": loop.gcs.counters.as_dict() if loop.gcs is not None else None,
        "removed": sorted(int(i) for i in sup.removed),
        # the newest state tick received from each sender (a dead neighbour's last frame)
        "last_state_tick": {str(j): t for j in loop.others
                            if (t := loop.assembler.state_tick(j)) is not None},
        "ready_tick": loop.ready_tick,
        "crashed_tick": loop.crashed_tick,
        "truth": loop.truth.tolist(),
        "final_truth": loop.truth.last(),
        "final_believed": _vec(loop.core.believed),
        "wall_time_s": wall_time_s,
        "max_rss_mb": usage.ru_maxrss / 1024.0,
        "pss_mb": loop.pss_mb,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "cpu_run_s": (usage.ru_utime + usage.ru_stime - loop.cpu_at_start
                      if loop.cpu_at_start is not None else None),
        # times the process slept (waiting for frames) / was preempted during the run
        "switches_run": ([usage.ru_nvcsw - loop.switches_at_start[0],
                          usage.ru_nivcsw - loop.switches_at_start[1]]
                         if loop.switches_at_start is not None else None),
    }


def _vec(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a).tolist()]


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> None:
    """Write a per-agent summary atomically (the launcher reads it after exit)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(summary, separators=(",", ":")))
    os.replace(tmp, path)


def pss_mb() -> float | None:
    """This process's proportional set size now, MB (``/proc/self/smaps_rollup``; None where
    there is none): its pages shared with other processes (a forked host's with its
    launcher and the other forks) counted in proportion, where ``ru_maxrss`` counts them
    whole in every process."""
    try:
        with open("/proc/self/smaps_rollup", "rb") as rollup:
            for line in rollup:
                if line.startswith(b"Pss:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None
