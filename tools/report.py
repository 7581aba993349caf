"""The paper's figures and a short Markdown summary from a run directory.

``make_report(run_dir)`` reads ``run_dir/capture.mcap`` (ground truth, residuals,
graph changes) and ``run_dir/report.json`` (decisions, alarms, removals, frame
counters) and writes:

* ``formation_xy.png`` — x–y trajectories per agent, start markers, end markers,
  the formation offsets, removed nodes marked where they were removed (paper
  Figs. 3, 4, 6a, 10);
* ``x_error.png`` — x-position error over time per agent,
  ``e_i = (p_x,i - h~_x,i) - mean_j (p_x,j - h~_x,j)`` over the agents still in
  the formation, attack windows shaded (paper Figs. 5a, 8a, 9b);
* ``residuals_uav{N}.png`` — residual statistic per suspect at observer N
  (default 1) with its threshold, log scale, attack windows shaded (Figs. 5b,
  6c, 8b, 9a);
* ``summary.md`` — decisions, latencies against attack start, alarms,
  removals, frame counters.

matplotlib is imported here only, with the non-interactive Agg backend.
"""

from __future__ import annotations

import json
import tomllib
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.errors import ConfigError
from bridge.mcap_format import CaptureError
from bridge.mcap_reader import CaptureContents, read_capture
from bridge.recorder import topic_agent, topic_family

RESIDUAL_FLOOR = 1e-6
"""Lower clip of residual statistics on the log axis (zero would vanish)."""


@dataclass
class CaptureSeries:
    """Time series pulled out of a capture for plotting (times in scenario seconds).

    ``truth[i]`` : (T_i, 1 + n) array of ``[t_s, x, vx, y, vy(, z, vz)]`` per agent;
    ``residuals[observer][suspect]`` : (T, 3) array of ``[t_s, statistic, threshold]``.
    """

    truth: dict[int, NDArray[np.float64]] = field(default_factory=dict)
    residuals: dict[int, dict[int, NDArray[np.float64]]] = field(default_factory=dict)
    graph_changes: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = True
    error: str = ""


def load_series(capture: Path) -> CaptureSeries:
    """Ground truth, residuals and graph changes of ``capture`` (tolerates a truncated file)."""
    info = CaptureContents(capture)
    truth: dict[int, list[list[float]]] = defaultdict(list)
    res: dict[int, dict[int, list[list[float]]]] = defaultdict(lambda: defaultdict(list))
    graph: list[dict[str, Any]] = []
    for msg in read_capture(capture, info):
        try:
            family = topic_family(msg.topic)
        except CaptureError:  # a channel not of SPEC §4 (the Foxglove scene): not plotted
            continue
        if family == "truth":
            body = json.loads(msg.data)
            row = [body["t_s"], body["x"], body["vx"], body["y"], body["vy"]]
            if "z" in body:
                row += [body["z"], body["vz"]]
            truth[int(body["agent"])].append(row)
        elif family == "residual":
            body = json.loads(msg.data)
            observer = topic_agent(msg.topic) or int(body["observer"])
            res[observer][int(body["suspect"])].append(
                [body["t_s"], body["statistic"], body["threshold"]]
            )
        elif family == "graph":
            graph.append(json.loads(msg.data))
    return CaptureSeries(
        truth={i: np.asarray(v, dtype=float) for i, v in sorted(truth.items())},
        residuals={
            o: {s: np.asarray(v, dtype=float) for s, v in sorted(d.items())}
            for o, d in sorted(res.items())
        },
        graph_changes=graph,
        metadata=info.metadata,
        complete=info.complete,
        error=info.error,
    )


def formation_offsets(metadata: Mapping[str, Mapping[str, str]]) -> dict[int, NDArray[np.float64]]:
    """Offsets h~_i per agent from the scenario TOML stored in the capture metadata."""
    from tools.scenario import scenario_from_dict

    toml_text = metadata.get("scenario", {}).get("toml", "")
    if not toml_text:
        return {}
    scenario = scenario_from_dict(tomllib.loads(toml_text))
    return {i + 1: np.asarray(off, dtype=float) for i, off in enumerate(scenario.swarm.offsets)}


def removal_times(report: Mapping[str, Any]) -> dict[int, float]:
    """Earliest removal time per removed node, from report.json."""
    out: dict[int, float] = {}
    for entry in report.get("removed", []):
        node, t_s = int(entry["node"]), float(entry["t_s"])
        out[node] = min(t_s, out.get(node, t_s))
    return out


def x_position_error(
    truth: Mapping[int, NDArray[np.float64]],
    offsets: Mapping[int, NDArray[np.float64]],
    removed: Mapping[int, float],
) -> tuple[NDArray[np.float64], dict[int, NDArray[np.float64]]]:
    """x-position error per agent on the common time grid.

    Returns ``(t, {agent: e})`` with ``t : (T,)`` and ``e : (T,)``;
    ``e_i = (x_i - h~_x,i) - mean over agents in formation``, NaN once i is removed.
    """
    if not truth:
        return np.zeros(0), {}
    agents = sorted(truth)
    length = min(len(truth[i]) for i in agents)
    t = truth[agents[0]][:length, 0]
    rel = np.vstack(
        [truth[i][:length, 1] - (offsets[i][0] if i in offsets else 0.0) for i in agents]
    )
    active = np.vstack([t < removed.get(i, np.inf) for i in agents])
    count = np.maximum(active.sum(axis=0), 1)
    mean = np.where(active, rel, 0.0).sum(axis=0) / count
    errors = {i: np.where(active[k], rel[k] - mean, np.nan) for k, i in enumerate(agents)}
    return t, errors


def _attack_windows(report: Mapping[str, Any], end_s: float) -> list[tuple[float, float, str]]:
    out = []
    for a in report.get("attacks", []):
        stop = a.get("stop_s")
        out.append(
            (
                float(a["start_s"]),
                end_s if stop is None else float(stop),
                f"{a['kind']}→{a['target']}",
            )
        )
    return out


LEGEND_INSIDE_MAX = 12
"""Legends with more entries (a large swarm's agents) go beside the plot, not over it."""


def _legend(ax: Any, **inside: Any) -> None:
    """The legend, inside the axes (``inside``: its options) unless it has more than
    :data:`LEGEND_INSIDE_MAX` entries: then beside them, in columns of at most 20."""
    n = len(ax.get_legend_handles_labels()[1])
    if n <= LEGEND_INSIDE_MAX:
        ax.legend(**inside)
    else:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=-(-n // 20),
                  borderaxespad=0.0)  # fmt: skip


def _mark_removals(ax: Any, report: Mapping[str, Any]) -> None:
    for k, (node, t_s) in enumerate(sorted(removal_times(report).items())):
        ax.axvline(t_s, color="k", lw=1.0, ls="--", label="removal" if k == 0 else None)
        lo, hi = ax.get_xlim()
        left = t_s > lo + 0.8 * (hi - lo)  # near the right edge: the label left of the line
        ax.annotate(
            f"UAV-{node} removed",
            (t_s, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(-3 if left else 3, -12),
            textcoords="offset points",
            ha="right" if left else "left",
            fontsize=8,
        )


def _shade(ax: Any, windows: Sequence[tuple[float, float, str]]) -> None:
    for k, (start, stop, label) in enumerate(windows):
        ax.axvspan(
            start, stop, color="tab:red", alpha=0.12, label=f"attack {label}" if k < 3 else None
        )


def plot_formation(series: CaptureSeries, report: Mapping[str, Any], out: Path) -> Path:
    """x–y trajectories with start (o) and end (square) markers; removed nodes marked (X)."""
    import matplotlib.pyplot as plt

    offsets = formation_offsets(series.metadata)
    removed = removal_times(report)
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    for i, data in series.truth.items():
        cut = len(data)
        if i in removed:
            cut = min(int(np.searchsorted(data[:, 0], removed[i])) + 1, len(data))
        (line,) = ax.plot(data[:cut, 1], data[:cut, 3], lw=1.2, label=f"UAV-{i}")
        color = line.get_color()
        ax.plot(data[0, 1], data[0, 3], "o", color=color, ms=6, mfc="none")
        if i in removed:
            k = cut - 1
            ax.plot(data[k:, 1], data[k:, 3], ":", color=color, lw=1.0, alpha=0.6)
            ax.plot(data[k, 1], data[k, 3], "X", color="k", ms=12)
            ax.annotate(
                f"UAV-{i} removed at {removed[i]:.2f} s",
                (data[k, 1], data[k, 3]),
                textcoords="offset points",
                xytext=(10, -14),
                fontsize=8,
                annotation_clip=True,
            )
        else:
            ax.plot(data[-1, 1], data[-1, 3], "s", color=color, ms=6)
    if offsets and series.truth:
        # the formation shape placed at the final centroid of the agents still flying
        kept = [i for i in series.truth if i not in removed and i in offsets]
        if kept:
            centre = np.mean([series.truth[i][-1, [1, 3]] - offsets[i][:2] for i in kept], axis=0)
            shape = np.array([offsets[i][:2] + centre for i in sorted(offsets)])
            ax.plot(*np.vstack([shape, shape[:1]]).T, ":", color="0.5", lw=1, label="formation")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize=8, loc="best")
    ax.set_title(f"{report.get('scenario', '')}: formation x–y (o start, ■ end)", pad=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_x_error(series: CaptureSeries, report: Mapping[str, Any], out: Path) -> Path:
    """x-position error over time per agent, attack windows shaded."""
    import matplotlib.pyplot as plt

    t, errors = x_position_error(
        series.truth, formation_offsets(series.metadata), removal_times(report)
    )
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=110)
    for i, e in errors.items():
        ax.plot(t, e, lw=1.2, label=f"UAV-{i}")
    _shade(ax, _attack_windows(report, float(t[-1]) if len(t) else 0.0))
    _mark_removals(ax, report)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("x-position error (m)")
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize=8, ncol=2)
    ax.set_title(f"{report.get('scenario', '')}: x-position error")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_residuals(
    series: CaptureSeries, report: Mapping[str, Any], out: Path, observer: int = 1
) -> Path:
    """Residual statistic per suspect at ``observer`` with thresholds (log scale)."""
    import matplotlib.pyplot as plt

    banks = series.residuals.get(observer)
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=110)
    if not banks:  # a run cut short before the monitors were ready, or monitors off
        ax.text(0.5, 0.5, f"no residuals recorded at UAV-{observer}\n(monitor off, or the run "
                "ended before it was ready)", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{report.get('scenario', '')}: residuals at UAV-{observer}")
        ax.set_axis_off()
        fig.savefig(out)
        plt.close(fig)
        return out
    end_s = 0.0
    for suspect, data in banks.items():
        (line,) = ax.plot(
            data[:, 0], np.maximum(data[:, 1], RESIDUAL_FLOOR), lw=1.2, label=f"UIO UAV-{suspect}"
        )
        ax.plot(data[:, 0], data[:, 2], "--", color=line.get_color(), lw=0.9, alpha=0.8)
        end_s = max(end_s, float(data[-1, 0]))
    ax.plot([], [], "--", color="0.3", label="threshold")
    _shade(ax, _attack_windows(report, end_s))
    _mark_removals(ax, report)
    for d in report.get("decisions", []):
        if int(d["observer"]) == observer:
            ax.axvline(float(d["t_s"]), color="k", lw=0.8, ls="-.")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("residual statistic (chi-square)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(f"{report.get('scenario', '')}: residuals at UAV-{observer}")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


_FRAME_TOTALS = ("sent", "received", "rejected", "malformed")
"""The frame counters of SPEC §4, in the order they are printed."""
_FRAME_COLUMNS = ("sent", "received", "checked", "unchecked", "accepted", "rejected", "malformed")
"""Per-agent columns always shown (where the report has them); any other counter, a kind
of rejection (``bad_crc``, ``bad_signature``, ``stale_timestamp``, ...), is shown where
some agent has it non-zero."""


def _frames_markdown(frames: Mapping[str, Any]) -> list[str]:
    """The swarm's frame counters on one line, the kinds of rejection seen on another,
    then a table of the counters per agent (:data:`_FRAME_COLUMNS` and the kinds seen)."""
    totals = [f"{k}: {frames[k]}" for k in _FRAME_TOTALS if k in frames]
    if not totals:
        return ["not recorded"]
    lines = ["- " + ", ".join(totals)]
    detail = frames.get("detail")
    if isinstance(detail, Mapping):
        kinds = [f"{k} {v}" for k, v in detail.items() if k not in _FRAME_COLUMNS and v]
        if kinds:
            lines.append("- not accepted: " + ", ".join(kinds))
    per_agent = frames.get("per_agent")
    if not isinstance(per_agent, Mapping) or not per_agent:
        return lines
    rows = sorted(per_agent.items(), key=lambda kv: (len(kv[0]), kv[0]))  # "2" before "10"
    columns = [c for c in _FRAME_COLUMNS if any(c in counts for _, counts in rows)]
    columns += sorted({k for _, counts in rows for k, v in counts.items()
                       if k not in _FRAME_COLUMNS and v})  # fmt: skip
    lines += ["", "| agent | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for agent, counts in rows:
        lines.append(f"| UAV-{agent} | " + " | ".join(str(counts.get(c, "—")) for c in columns)
                     + " |")  # fmt: skip
    return lines


def summary_markdown(
    report: Mapping[str, Any], series: CaptureSeries | None = None, observer: int = 1
) -> str:
    """Short Markdown summary: attacks, decisions with latencies, alarms, removals, frames."""
    replay = report.get("replay")
    if isinstance(replay, Mapping):
        lines = [f"# mavguard replay: {report.get('scenario', '?')}", "",
                 f"- replayed: {replay.get('capture', '?')} (the figures are its live "
                 "recording: states, residuals and thresholds as the run had them)"]  # fmt: skip
    else:
        lines = [f"# mavguard run: {report.get('scenario', '?')}", ""]
    agents = report.get("agents", [])
    lines.append(f"- agents: {', '.join(str(a) for a in agents)}")
    if report.get("monitor_ready_s") is not None:
        lines.append(f"- monitors ready at {float(report['monitor_ready_s']):.2f} s")
    fe = report.get("formation_error_m") or {}
    if fe:
        lines.append(
            "- formation error: "
            + ", ".join(f"{k} {float(v):.4f} m" for k, v in fe.items() if v is not None)
        )
    if series is not None and not series.complete:
        lines.append(f"- **capture incomplete** ({series.error}): figures stop at the cut")
    problems = [str(p) for p in report.get("problems") or []]
    if report.get("complete") is False or problems:
        lines.append("- **" + ("incomplete" if report.get("complete") is False else "problems")
                     + "**: " + ("; ".join(problems) or "see report.json"))  # fmt: skip
    attacks = report.get("attacks", [])
    lines += ["", "## Attacks", ""]
    if not attacks:
        lines.append("none")
    for a in attacks:
        stop = a.get("stop_s")
        window = f"{a['start_s']}–{stop} s" if stop is not None else f"from {a['start_s']} s"
        lines.append(f"- {a['kind']} on UAV-{a['target']}, {window}")
    decisions = report.get("decisions", [])
    lines += ["", "## Decisions (isolations)", ""]
    if decisions:
        lines += ["| observer | suspect | t (s) | class | latency (s) |", "|---|---|---|---|---|"]
        for d in sorted(decisions, key=lambda d: (float(d["t_s"]), int(d["observer"]))):
            starts = [float(a["start_s"]) for a in attacks if int(a["target"]) == int(d["suspect"])]
            before = [s for s in starts if s <= float(d["t_s"])]
            latency = f"{float(d['t_s']) - max(before):.3f}" if before else "— (no attack)"
            lines.append(
                f"| UAV-{d['observer']} | UAV-{d['suspect']} | {float(d['t_s']):.3f} "
                f"| {d.get('class', '')} | {latency} |"
            )
    else:
        lines.append("none")
    alarms = report.get("alarms", [])
    lines += ["", "## Alarms (no suspect isolated)", ""]
    if alarms:
        counts: dict[tuple[int, str], list[float]] = defaultdict(list)
        for a in alarms:
            counts[(int(a["observer"]), str(a["kind"]))].append(float(a["t_s"]))
        for (obs, kind), times in sorted(counts.items()):
            lines.append(f"- UAV-{obs} {kind}: {len(times)}× from {min(times):.3f} s")
    else:
        lines.append("none")
    lines += ["", "## Removals", ""]
    removed = removal_times(report)
    lines += [f"- UAV-{n} at {t:.3f} s" for n, t in sorted(removed.items())] or ["none"]
    lines += ["", "## Frames", ""]
    lines += _frames_markdown(report.get("frames") or {})
    lines += [
        "",
        "## Figures",
        "",
        "- formation_xy.png",
        "- x_error.png",
        f"- residuals_uav{observer}.png",
        "",
    ]
    return "\n".join(lines)


@dataclass(frozen=True)
class ReportFiles:
    """Paths written by :func:`make_report`."""

    formation_xy: Path
    x_error: Path
    residuals: Path
    summary: Path


def run_capture(run_dir: Path, report: Mapping[str, Any]) -> Path:
    """The capture of a run directory: ``DIR/capture.mcap`` (``mavguard run``), else the
    capture a replay read (``report.json``'s ``replay.capture``: ``mavguard replay``
    writes no capture of its own; its figures are those of the capture, its decisions
    and counters its own).

    Raises
    ------
    ConfigError
        When neither exists.
    """
    own = run_dir / "capture.mcap"
    if own.is_file():
        return own
    replay = report.get("replay")
    replayed = replay.get("capture") if isinstance(replay, Mapping) else None
    if not replayed:
        raise ConfigError(f"{own} not found (run `mavguard run SCENARIO --out {run_dir}` first)")
    if not Path(replayed).is_file():
        raise ConfigError(f"{own} not found, nor the capture this replay read ({replayed})")
    return Path(replayed)


def make_report(
    run_dir: str | Path, *, observer: int = 1, out_dir: str | Path | None = None
) -> ReportFiles:
    """Draw the three figures and write summary.md for the run in ``run_dir``.

    Raises
    ------
    ConfigError
        When capture.mcap or report.json is missing or unreadable, or ``observer`` is not
        an agent of the run.
    """
    import matplotlib

    matplotlib.use("Agg")
    src = Path(run_dir)
    dst = Path(out_dir) if out_dir is not None else src
    if src.is_file():
        raise ConfigError(f"{src} is a file: give the directory of the run (or replay)")
    report_path = src / "report.json"
    if not report_path.is_file():
        raise ConfigError(f"{report_path} not found (run `mavguard run SCENARIO --out {src}` "
                          f"or `mavguard replay CAPTURE --out {src}` first)")
    try:
        report = json.loads(report_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{report_path}: not valid JSON ({exc})") from None
    if not isinstance(report, dict):
        raise ConfigError(f"{report_path}: not a mavguard report (a JSON object expected)")
    agents = [int(a) for a in report.get("agents", []) if isinstance(a, int)]
    if agents and observer not in agents:
        raise ConfigError(f"--observer {observer}: not an agent of this run (agents "
                          f"{', '.join(map(str, agents))})")
    capture = run_capture(src, report)
    series = load_series(capture)
    if not series.truth:
        raise ConfigError(f"{capture} has no ground-truth messages to plot")
    from tools.outdir import writable_dir

    writable_dir(dst)
    files = ReportFiles(
        formation_xy=plot_formation(series, report, dst / "formation_xy.png"),
        x_error=plot_x_error(series, report, dst / "x_error.png"),
        residuals=plot_residuals(series, report, dst / f"residuals_uav{observer}.png", observer),
        summary=dst / "summary.md",
    )
    files.summary.write_text(summary_markdown(report, series, observer))
    return files
