"""``mavguard replay CAPTURE``: re-run fresh monitors on a capture, optionally republish it.

The scenario is read from the capture's metadata; every agent gets a fresh
``Supervisor`` and ``Link`` and is fed its recorded ``/uav/{id}/rx`` frames
through the same ``InputAssembler`` as the live agent (``bridge.replay``).
``DIR/report.json`` has the schema of ``mavguard run``.

``--rate X`` also republishes the raw frames (``/uav/*/tx`` unless ``--topics``
says otherwise) to ``--publish udp:HOST:PORT`` (default udp:127.0.0.1:14550,
the usual ground-station port) or ``--publish zenoh:KEY`` (frames of agent N on
``KEY/uav/N/tx``; ``zenoh:KEY@tcp/HOST:PORT`` connects to that peer or router,
plain ``zenoh:KEY`` listens on a free loopback port), paced at X times real
time, so MAVLink tools can watch. ``--publish`` and ``--topics`` need ``--rate``.

``--foxglove [HOST:PORT]`` (default 127.0.0.1:8765) serves the replay to Foxglove
(``tools.foxglove_live``: scene, log, locations, residuals, decisions from the
recorded ``/uav/*/tx`` frames) paced at ``--rate`` (default 1); the frames then go to
``--publish`` only when it is given.

User mistakes are a :class:`agents.errors.ConfigError` (one line, exit 2) before
anything is replayed: a capture that is missing or a directory, a ``--publish``
URI whose port is out of range or whose host does not resolve, ``--jobs`` < 1, a
``--scenario`` whose agents, rate or axes differ from the capture's own scenario.
A republishing that fails while replaying stops the replay with a
:class:`agents.errors.TransportError` (exit 1), never reported as a corrupt capture.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

DEFAULT_PUBLISH = "udp:127.0.0.1:14550"
DEFAULT_TOPICS = "/uav/*/tx"
MATCH_WAIT_S = 2.0
"""Zenoh: how long the first publisher waits for a matching subscriber."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "replay",
        help="re-run the monitors on a capture and write report.json",
        description=(
            "Feed the frames recorded in CAPTURE (delivered to each agent) through fresh "
            "monitors exactly as the live agents consumed them, and write OUT/report.json "
            "(decisions identical to the run for lockstep captures). A truncated capture "
            "replays up to its cut with a warning."
        ),
    )
    p.add_argument("capture", metavar="CAPTURE", help="capture.mcap written by `mavguard run`")
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="output directory (default: replay/ next to the capture)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="SCENARIO",
        help="replay with this scenario (built-in name or .toml) instead of the one stored "
        "in the capture, e.g. to try other monitor settings on the same frames (its "
        "agents, rate_hz and axes must be the capture's)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="X",
        help="also republish the frames, paced at X times real time",
    )
    p.add_argument(
        "--publish",
        default=None,
        metavar="URI",
        help=f"udp:HOST:PORT or zenoh:KEY[@tcp/HOST:PORT] for --rate (default {DEFAULT_PUBLISH})",
    )
    p.add_argument(
        "--topics",
        default=None,
        metavar="GLOB,...",
        help=f"raw frame topics republished with --rate (default {DEFAULT_TOPICS}; "
        "JSON topics such as /uav/1/state are never republished)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="",
        default=None,
        metavar="HOST:PORT",
        help="serve the replay to Foxglove (WebSocket, default 127.0.0.1:8765), paced at "
        "--rate X (default 1); no viewer is waited for",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="worker processes, at least 1 (agents are independent; default: the CPU "
        "count, max 4; 1 with --rate)",
    )
    p.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress bar on stderr (auto: when stderr is a terminal)",
    )
    return p


class _Publisher:
    """Paced republishing of raw frames to UDP or Zenoh (the only I/O of replay).

    A send that fails is remembered in ``error`` and raised as a TransportError, which
    the capture reader lets through (the caller's errors are never taken for a corrupt
    capture): :func:`run` reports the failure and stops.
    """

    def __init__(self, uri: str, rate: float, patterns: list[str]) -> None:
        from agents.errors import ConfigError

        if not rate > 0:  # NaN too
            raise ConfigError(f"--rate must be > 0, got {rate}")
        self.uri = uri
        self.rate = rate
        self.patterns = patterns
        self.sent = 0
        self.error = ""
        """The first send's failure (``Type: message``), empty while all is well."""
        self._t0_wall: float | None = None
        self._t0_log = 0
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._sock: socket.socket | None = None
        scheme, _, rest = uri.partition(":")
        if scheme == "udp":
            from bridge.udp_uri import resolve_udp

            family, self._addr = resolve_udp(uri, "--publish")
            self._sock = socket.socket(family, socket.SOCK_DGRAM)
        elif scheme == "zenoh":
            key, _, endpoint = rest.partition("@")
            if not key:
                raise ConfigError(f"--publish zenoh needs a key prefix, got {uri!r}")
            from bridge.transport.zenoh import open_session, zenoh_config

            conf = zenoh_config(
                "peer",
                listen=() if endpoint else ("tcp/127.0.0.1:0",),
                connect=(endpoint,) if endpoint else (),
            )
            self._session = open_session(conf)
            self._prefix = key.rstrip("/")
        else:
            raise ConfigError(f"--publish must be udp:HOST:PORT or zenoh:KEY, got {uri!r}")

    def wanted(self, topic: str) -> bool:
        return any(fnmatch.fnmatchcase(topic, p) for p in self.patterns)

    def __call__(self, topic: str, data: bytes, log_time_ns: int) -> None:
        if not self.wanted(topic):
            return
        now = time.monotonic()
        if self._t0_wall is None:
            self._t0_wall, self._t0_log = now, log_time_ns
        due = self._t0_wall + (log_time_ns - self._t0_log) / 1e9 / self.rate
        if due > now:
            time.sleep(due - now)
        try:
            if self._sock is not None:
                self._sock.sendto(data, self._addr)
            else:
                pub = self._pubs.get(topic)
                if pub is None:
                    pub = self._declare(topic)
                pub.put(data)
        except Exception as exc:  # OSError, zenoh.ZError: remembered, raised to stop the replay
            from agents.errors import TransportError

            self.error = f"{type(exc).__name__}: {exc}"
            raise TransportError(self.error) from exc
        self.sent += 1

    def _declare(self, topic: str) -> Any:
        import zenoh

        pub = self._session.declare_publisher(
            f"{self._prefix}{topic}", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pubs[topic] = pub
        if len(self._pubs) == 1:  # give a connected subscriber's interest time to arrive
            deadline = time.monotonic() + MATCH_WAIT_S
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.005)
        return pub

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        for pub in self._pubs.values():
            pub.undeclare()
        if self._session is not None:
            self._session.close()


class _Progress:
    """The progress bar on stderr: percent of ``end_ns``, the last tick's log time."""

    def __init__(self, end_ns: int) -> None:
        self.end_ns = max(1, end_ns)
        self.last = -1

    def __call__(self, log_time_ns: int) -> None:
        pct = min(100, int(100 * log_time_ns / self.end_ns))
        if pct != self.last:
            self.last = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\rreplay [{bar:<25}] {pct:3d}% {log_time_ns / 1e9:7.2f} s")
            sys.stderr.flush()

    def finish(self, log_time_ns: int) -> None:
        """The replay is over: the bar at 100 % (at the last log time replayed), a newline."""
        self.last = -1
        self.end_ns = max(1, log_time_ns)
        self(self.end_ns)
        sys.stderr.write("\n")


def _warn(text: str) -> None:
    print(f"mavguard: warning: {text}", file=sys.stderr)


def _check_capture_path(capture: Path) -> None:
    from agents.errors import ConfigError

    if capture.is_dir():
        hint = capture / "capture.mcap"
        raise ConfigError(
            f"capture {capture} is a directory"
            + (f" (did you mean {hint}?)" if hint.is_file() else "")
        )
    if not capture.exists():
        raise ConfigError(f"capture not found: {capture}")


def _check_matches(given: Any, recorded: Any, source: str, run: dict[str, str]) -> None:
    """ConfigError when the ``--scenario`` ``given`` cannot replay the frames of a capture
    recorded with the scenario ``recorded``: other agents, rate or axes.

    Another graph is allowed; one with edges the recorded graph lacks gets a warning when
    the agents heard only their neighbours (UDP, or Zenoh with the realtime clock; ``run``
    is the capture's ``run`` metadata, the recorded scenario says when it has none).
    """
    from agents.errors import ConfigError

    for key, mine, theirs in (
        ("swarm.agents", given.swarm.agents, recorded.swarm.agents),
        ("rate_hz", given.rate_hz, recorded.rate_hz),
        ("swarm.axes", given.swarm.axes, recorded.swarm.axes),
    ):
        if mine != theirs:
            raise ConfigError(
                f"--scenario {source} does not fit the capture: {key} = {mine}, but the "
                f"capture was recorded with {key} = {theirs}"
            )
    extra = sorted(set(given.swarm.edges) - set(recorded.swarm.edges))
    transport = run.get("transport", recorded.transport)
    clock = run.get("clock", recorded.clock)
    if extra and (transport == "udp" or clock == "realtime"):
        how = "over UDP" if transport == "udp" else f"over {transport} in realtime"
        a, b = extra[0]
        _warn(
            f"--scenario {source} has a graph ({given.swarm.graph_name}) with {len(extra)} "
            f"edge(s) the capture's ({recorded.swarm.graph_name}) lacks, e.g. {a}-{b}; the "
            f"capture was recorded {how}, where an agent hears only its neighbours: frames "
            "between agents that were not neighbours are missing"
        )


def _check_topics(patterns: Sequence[str], ids: Sequence[int], topics: str) -> None:
    """Warn when ``--topics`` matches no raw frame topic the capture can hold."""
    from bridge.recorder import ATTACK_TOPIC, GRAPH_TOPIC, JSON_FAMILIES, uav_topic

    def matches(topic: str) -> bool:
        return any(fnmatch.fnmatchcase(topic, p) for p in patterns)

    if any(matches(uav_topic(i, f)) for i in ids for f in ("tx", "rx")):
        return
    json_topics = [GRAPH_TOPIC, ATTACK_TOPIC] + [
        uav_topic(i, f) for i in ids for f in JSON_FAMILIES if f not in ("graph", "attack")
    ]
    note = (
        " (JSON topics such as /uav/1/state are never republished, only the raw frames "
        "/uav/N/tx and /uav/N/rx)"
        if any(matches(t) for t in json_topics)
        else ""
    )
    _warn(f"no topic of the capture matches --topics {topics}: nothing is republished{note}")


def run(args: argparse.Namespace) -> int:
    if "numpy" not in sys.modules:
        # one BLAS thread, as the live agents run (tools.launcher sets it for them): the
        # monitors' matrices are far below OpenBLAS's threading sizes, and starting its
        # thread pool costs ~70 ms of CPU at the import of numpy, a quarter of a replay
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from tools.launcher import precompile_project
    from tools.run_report import build_report, write_report

    # with PYTHONDONTWRITEBYTECODE, a module edited since its bytecode was written would
    # be compiled again by every replay (the dialect alone: ~0.4 s); ~1.5 ms when fresh
    precompile_project()
    import tomllib

    from agents.errors import ConfigError, TransportError
    from bridge.mcap_format import CaptureError
    from bridge.replay import read_metadata, replay_capture
    from tools.scenario import scenario_from_dict

    capture = Path(args.capture)
    out = Path(args.out) if args.out else capture.parent / "replay"
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {args.jobs}")
    if args.rate is None:
        for option, value in (("--publish", args.publish), ("--topics", args.topics)):
            if value is not None:
                raise ConfigError(
                    f"{option} needs --rate X (republishing at X times real time, "
                    "e.g. --rate 1)"
                )
    _check_capture_path(capture)
    fox_at = None
    if args.foxglove is not None:
        from tools.foxglove_live import parse_hostport

        fox_at = parse_hostport(args.foxglove)
    from tools.outdir import writable_dir

    writable_dir(out)  # before the work, not after it
    try:
        metadata = read_metadata(capture)
    except CaptureError as exc:
        raise ConfigError(str(exc)) from None
    stored = metadata.get("scenario", {})
    toml_text = stored.get("toml", "")
    recorded = None
    if toml_text.strip():
        try:
            recorded = scenario_from_dict(tomllib.loads(toml_text))
        except (tomllib.TOMLDecodeError, ConfigError) as exc:
            if args.scenario is None:
                raise ConfigError(
                    f"the scenario stored in {capture} does not load ({exc}); "
                    "give one with --scenario"
                ) from None
    if args.scenario is not None:
        from tools.scenario import load_scenario

        scenario = load_scenario(args.scenario)
        name = scenario.name
        if recorded is not None:
            _check_matches(scenario, recorded, args.scenario, metadata.get("run", {}))
    elif recorded is None:
        raise ConfigError(
            f"{capture} has no scenario metadata (not a mavguard capture?); "
            "give one with --scenario"
        )
    else:
        scenario = recorded
        name = stored.get("name", scenario.name)
    planned = (recorded or scenario).ticks  # the ticks the recorded run was to fly
    fox = on_frame = None
    rate = args.rate if args.rate is not None else 1.0
    if fox_at is not None:
        from tools.foxglove_live import FoxgloveLive

        if not rate > 0:  # NaN too
            raise ConfigError(f"--rate must be > 0, got {rate}")
        fox = FoxgloveLive(fox_at[0], fox_at[1], scenario)  # before any other socket
        print(f"mavguard: serving Foxglove on {fox.url} (replay at {rate:g}x)", file=sys.stderr)
    publisher = None
    if args.rate is not None and (fox is None or args.publish or args.topics):
        topics = args.topics if args.topics is not None else DEFAULT_TOPICS
        patterns = [p.strip() for p in topics.split(",") if p.strip()]
        try:
            publisher = _Publisher(args.publish or DEFAULT_PUBLISH, args.rate, patterns)
        except BaseException:
            if fox is not None:
                fox.close()
            raise
        _check_topics(patterns, scenario.swarm.ids, topics)
    if fox is not None:
        from tools.foxglove_live import PacedFeed

        on_frame = PacedFeed(fox, rate, then=publisher)
    show = args.progress == "on" or (args.progress == "auto" and sys.stderr.isatty())
    progress = _Progress((planned - 1) * scenario.period_ns) if show else None
    started = time.perf_counter()
    try:
        paced = on_frame or publisher
        jobs = args.jobs or (1 if paced is not None else min(os.cpu_count() or 1, 4))
        result = replay_capture(capture, scenario, on_frame=paced, progress=progress, jobs=jobs)
    except CaptureError as exc:
        raise ConfigError(str(exc)) from None
    except TransportError:
        if publisher is None or not publisher.error:
            raise
        if progress is not None:
            sys.stderr.write("\n")
        raise TransportError(
            f"republishing to {publisher.uri} failed after {publisher.sent} frames "
            f"({publisher.error}); replay stopped"
        ) from None
    finally:
        if publisher is not None:
            publisher.close()
        if fox is not None:
            fox.close()
    if progress is not None:
        progress.finish(max(0, result.ticks - 1) * scenario.period_ns)
    wall = time.perf_counter() - started
    problems = []
    if not result.complete:
        problems.append(f"capture incomplete ({result.error}); replayed up to the cut")
        _warn(
            f"capture {capture} is incomplete ({result.error}); "
            f"replayed {result.ticks} of {planned} planned ticks up to the cut"
        )
    elif result.ticks < planned:
        short = (f"the capture holds {result.ticks} of {planned} planned ticks "
                 "(the run was cut short)")
        problems.append(short)
        _warn(f"{capture}: {short}")
    out.mkdir(parents=True, exist_ok=True)
    report = build_report(
        scenario, result.summaries, wall_time_s=wall, complete=not problems, problems=problems
    )
    report["replay"] = {
        "capture": str(Path(capture).absolute()),  # found again by `mavguard report`
        "complete": result.complete,
        "error": result.error,
        "ticks": result.ticks,
        "planned_ticks": planned,
        "messages": result.messages,
        "republished": publisher.sent if publisher is not None else 0,
        "foxglove_messages": fox.published if fox is not None else 0,
        "speed_x": (result.ticks / scenario.rate_hz) / wall if wall > 0 else None,
    }
    write_report(out / "report.json", report)
    print(
        f"replayed {name}: {result.ticks} ticks in {wall:.2f} s, "
        f"{len(result.decisions)} decisions, {len(result.alarms)} alarms, "
        f"removed {[r['node'] for r in report['removed']]} -> {out / 'report.json'}"
        + (f"; republished {publisher.sent} frames" if publisher is not None else "")
        + (f"; {fox.published} Foxglove messages served" if fox is not None else "")
    )
    return 0
