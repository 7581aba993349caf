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
time, so MAVLink tools can watch.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

DEFAULT_PUBLISH = "udp:127.0.0.1:14550"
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
        "in the capture, e.g. to try other monitor settings on the same frames",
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
        default=DEFAULT_PUBLISH,
        metavar="URI",
        help=f"udp:HOST:PORT or zenoh:KEY[@tcp/HOST:PORT] for --rate (default {DEFAULT_PUBLISH})",
    )
    p.add_argument(
        "--topics",
        default="/uav/*/tx",
        metavar="GLOB,...",
        help="topics republished with --rate (default /uav/*/tx)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=0,
        metavar="N",
        help="worker processes (agents are independent; default: the CPU count, max 4; "
        "1 with --rate)",
    )
    p.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress bar on stderr (auto: when stderr is a terminal)",
    )
    return p


class _Publisher:
    """Paced republishing of raw frames to UDP or Zenoh (the only I/O of replay)."""

    def __init__(self, uri: str, rate: float, patterns: list[str]) -> None:
        from agents.errors import ConfigError

        if rate <= 0:
            raise ConfigError(f"--rate must be > 0, got {rate}")
        self.rate = rate
        self.patterns = patterns
        self.sent = 0
        self._t0_wall: float | None = None
        self._t0_log = 0
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._sock: socket.socket | None = None
        scheme, _, rest = uri.partition(":")
        if scheme == "udp":
            host, _, port = rest.rpartition(":")
            if not host or not port.isdigit():
                raise ConfigError(f"--publish udp needs HOST:PORT, got {uri!r}")
            self._addr = (host, int(port))
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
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
        if self._sock is not None:
            self._sock.sendto(data, self._addr)
        else:
            pub = self._pubs.get(topic)
            if pub is None:
                pub = self._declare(topic)
            pub.put(data)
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


def _progress_printer(enabled: bool, end_ns: int) -> Callable[[int], None] | None:
    if not enabled or end_ns <= 0:
        return None
    last = [-1]

    def show(log_time_ns: int) -> None:
        pct = min(100, int(100 * log_time_ns / end_ns))
        if pct != last[0]:
            last[0] = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\rreplay [{bar:<25}] {pct:3d}% {log_time_ns / 1e9:7.2f} s")
            sys.stderr.flush()

    return show


def run(args: argparse.Namespace) -> int:
    if "numpy" not in sys.modules:
        # one BLAS thread, as the live agents run (tools.launcher sets it for them): the
        # monitors' matrices are far below OpenBLAS's threading sizes, and starting its
        # thread pool costs ~70 ms of CPU at the import of numpy, a quarter of a replay
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from tools.launcher import build_report, precompile_project, write_report

    # with PYTHONDONTWRITEBYTECODE, a module edited since its bytecode was written would
    # be compiled again by every replay (the dialect alone: ~0.4 s); ~1.5 ms when fresh
    precompile_project()
    from agents.errors import ConfigError
    from bridge.recorder import CaptureError
    from bridge.replay import read_scenario_toml, replay_capture
    from tools.scenario import scenario_from_dict

    capture = Path(args.capture)
    out = Path(args.out) if args.out else capture.parent / "replay"
    if args.scenario is not None:
        from tools.scenario import load_scenario

        scenario = load_scenario(args.scenario)
        name = scenario.name
    else:
        try:
            name, toml_text = read_scenario_toml(capture)
        except CaptureError as exc:
            raise ConfigError(f"{exc}; give one with --scenario") from None
        import tomllib

        scenario = scenario_from_dict(tomllib.loads(toml_text))
    publisher = None
    if args.rate is not None:
        patterns = [p.strip() for p in args.topics.split(",") if p.strip()]
        publisher = _Publisher(args.publish, args.rate, patterns)
    show = args.progress == "on" or (args.progress == "auto" and sys.stderr.isatty())
    progress = _progress_printer(show, int(scenario.duration_s * 1e9))
    started = time.perf_counter()
    try:
        jobs = args.jobs or (1 if publisher is not None else min(os.cpu_count() or 1, 4))
        result = replay_capture(capture, scenario, on_frame=publisher, progress=progress, jobs=jobs)
    except CaptureError as exc:
        raise ConfigError(str(exc)) from None
    finally:
        if publisher is not None:
            publisher.close()
        if progress is not None:
            sys.stderr.write("\n")
    wall = time.perf_counter() - started
    problems = []
    if not result.complete:
        problems.append(f"capture incomplete ({result.error}); replayed up to the cut")
        print(
            f"mavguard: warning: capture {capture} is incomplete ({result.error}); "
            f"replayed {result.ticks} ticks up to the cut",
            file=sys.stderr,
        )
    out.mkdir(parents=True, exist_ok=True)
    report = build_report(
        scenario, result.summaries, wall_time_s=wall, complete=result.complete, problems=problems
    )
    report["replay"] = {
        "capture": str(Path(capture).absolute()),  # found again by `mavguard report`
        "complete": result.complete,
        "error": result.error,
        "ticks": result.ticks,
        "messages": result.messages,
        "republished": publisher.sent if publisher is not None else 0,
        "speed_x": (result.ticks / scenario.rate_hz) / wall if wall > 0 else None,
    }
    write_report(out / "report.json", report)
    print(
        f"replayed {name}: {result.ticks} ticks in {wall:.2f} s, "
        f"{len(result.decisions)} decisions, {len(result.alarms)} alarms, "
        f"removed {[r['node'] for r in report['removed']]} -> {out / 'report.json'}"
        + (f"; republished {publisher.sent} frames" if publisher is not None else "")
    )
    return 0
