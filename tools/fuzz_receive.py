"""Fuzz the receive path of a live agent: ``python -m tools.fuzz_receive``.

A swarm runs with :func:`tools.launcher.launch` (a built-in scenario, signing on) while
this process sends hostile frames into one agent (the *victim*): over UDP to its
socket, over Zenoh on a neighbour's ``mavguard/{run_id}/uav/{N}/tx`` key (the key the
victim subscribes to; the attacker is a separate Zenoh session). The same scenario
first flies clean; the two reports are compared.

Hostile classes (:data:`tools.fuzz_frames.CLASSES`, made there; one *unit* is one
hostile frame, or one datagram for ``oversized``): ``random`` bytes, ``truncated``
frames, ``bitflip`` (1-4 bits of a frame), ``garbage_payload`` (random payload of a
dialect message with the right CRC extra, unsigned or with a random signature block),
``wrong_length`` (length byte changed, or a valid-CRC payload longer than the message),
``mavlink1`` (0xFE frames), ``wrong_key`` (a neighbour's sysid, signed with another
key), ``replay`` (a neighbour's frames signed with the swarm key at timestamps of the
first half of the time before the flood starts: what a recorder of the link replays),
``future`` (a neighbour's frames with timestamp 2^48-1 and a garbage signature:
pymavlink's poisoning), ``oversized`` (datagrams of 281 to 65 507 bytes made of the
other classes and random filler; one per ``--oversized-every`` rounds of the other
classes). Units travel ``--per-datagram`` to a datagram (frames the runtime splits
again, as it splits its own batched ticks). Spoofing classes never carry a tick marker
unless ``--forge-markers`` (the runtime takes a marker's tick for its barrier before any
check).

How the harness finds the victim: the launcher runs in this process, so the agents are
its child processes; their command lines (``/proc/PID/cmdline``: ``--ids``,
``--endpoints``, ``--run-id``) give the victim's UDP address or the Zenoh hub and run
id. The swarm's progress comes from the launcher's own progress line (a stream that
says it is a terminal). UDP pacing: the harness watches the victim socket's receive
queues (the agent's socket and its strangers' socket) in ``/proc/net/udp`` and keeps
them under :data:`UDP_QUEUE_LIMIT` bytes together; ``--rate`` caps the units per second
(needed for Zenoh, which shows no queue: its default there is :data:`ZENOH_DEFAULT_RATE`).
``--zenoh-key stranger`` floods on the attacker sysid's own key (no member's) instead of
the spoofed neighbour's. ``--control`` adds a run where the same flood at the same rate
goes into a socket (UDP) or key (Zenoh, a subscriber of this process that drops every
sample) nobody in the swarm reads: the attacker's own CPU use is then in both that run
and the flood run, and their latencies compare the victim's cost alone.

Accounting (every frame sent in exactly one counter): the victim's onboard log holds
every piece it delivered to its checks, in order (``/uav/{V}/rx``). The harness
re-counts that stream with a fresh :class:`bridge.link.Link` under the runtime's rule
(markers and unused non-neighbour frames ``unchecked``, the rest through
``Link.receive``) and requires the victim's ``frames`` counters to be exactly that
recount; hostile pieces are recognised by content and attributed to their class.
Then per class: pieces sent = delivered + own-sysid (dropped by the runtime before
its checks, ``own_sysid_ignored``) + lost (UDP: the kernel's drops; pieces still
queued at the end; datagrams or samples the victim dropped over a limit). UDP, per
datagram, and Zenoh with ``--zenoh-key stranger``, per sample: sent = taken from a
stranger (``frames.stranger_datagrams``) + dropped over the strangers' limit (unsplit,
``frames.stranger_datagrams_dropped``: ``bridge.transport.udp``, the kernel drops them,
and ``bridge.transport.zenoh_host``, 4 a tick unless ``--stranger-limit``) + the kernel's
drops on the agent's own socket (``frames.udp_kernel_drops``). Zenoh on a member's key:
over the key's budget samples are dropped uncopied (``frames.zenoh_samples_dropped``);
the genuine member's samples share the key, so only the pieces are checked.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import SigningConfig
from agents.errors import ConfigError
from bridge import codec
from bridge.link import Link
from bridge.protocol import marker_tick, uses_frame
from tools.fuzz_frames import CLASSES, Attacker, Target
from tools.scenario import Scenario, load_scenario, overrides, signing_key

UDP_QUEUE_LIMIT = 1 << 20
"""Bytes (kernel accounting) the victim's socket may hold queued before the harness waits."""
ZENOH_DEFAULT_RATE = 10_000.0
"""Units per second sent over Zenoh when ``--rate`` is not given."""
COUNTERS = ("accepted", "bad_crc", "bad_signature", "stale_timestamp", "unsigned",
            "malformed", "own_sysid")
"""The link's counters (``received`` is their sum)."""
_STATE_ID = codec.dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED


def udp_socket_states(port: int) -> dict[int, tuple[int, int]]:
    """Inode -> ``(rx_queue bytes, drops)`` of every IPv4 UDP socket bound to
    127.0.0.1:``port`` (an agent's socket and, with a strangers' limit, its strangers'
    socket: ``bridge.transport.udp``); empty when there is none (``/proc/net/udp``)."""
    want = f"0100007F:{port:04X}"
    out = {}
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                parts = line.split()
                if parts[1] == want:
                    out[int(parts[9])] = (int(parts[4].split(":")[1], 16), int(parts[-1]))
    except OSError:
        return {}
    return out


@dataclass(frozen=True)
class AgentProcess:
    """An agent (host) process started by the launcher in this process."""

    pid: int
    agent_ids: tuple[int, ...]
    """The agents it runs (``--ids``; one or several per process)."""
    run_id: str
    endpoints: str


def agent_processes() -> list[AgentProcess]:
    """The launcher's agent processes among this process's children (their command
    lines: ``python -m tools.cli agent ... --ids 1-3 --run-id R --endpoints E``)."""
    from tools.agent_ids import parse_ids

    me = os.getpid()
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
            if int(stat.rsplit(")", 1)[1].split()[1]) != me:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as fb:
                argv = fb.read().decode(errors="replace").split("\0")
        except (OSError, ValueError, IndexError):
            continue
        if "agent" not in argv or not {"--ids", "--id"} & set(argv):
            continue

        def opt(name: str, argv: list[str] = argv) -> str:
            return argv[argv.index(name) + 1] if name in argv else ""

        try:
            ids = tuple(parse_ids(opt("--ids") or opt("--id")))
        except (ValueError, ConfigError):
            continue
        out.append(AgentProcess(int(entry), ids, opt("--run-id"), opt("--endpoints")))
    return out


class Progress:
    """A stream for :func:`tools.launcher.launch` that says it is a terminal, so the
    launcher writes its ``tick K/N`` progress line here; :attr:`tick` is the last K."""

    def __init__(self, echo: Any = None) -> None:
        self.tick = -1
        self.text: list[str] = []
        self._echo = echo

    def isatty(self) -> bool:
        return True

    def write(self, text: str) -> int:
        for part in text.replace("\r", "\n").split("\n"):
            words = part.replace("\x1b[K", "").split()
            if len(words) >= 3 and words[1] == "tick" and "/" in words[2]:
                try:
                    self.tick = int(words[2].split("/")[0])
                except ValueError:
                    pass
            elif part.strip():
                self.text.append(part)
        return len(text)

    def flush(self) -> None:
        pass


class Flood(threading.Thread):
    """The attacker thread: waits for the swarm, floods the victim, watches its socket."""

    def __init__(self, scenario: Scenario, attacker: Attacker, progress: Progress, *,
                 frames: int, start_tick: int, stop_tick: int, rate: float,
                 sink: bool = False) -> None:
        super().__init__(name="fuzz-flood", daemon=True)
        self.scenario = scenario
        self.attacker = attacker
        self.progress = progress
        self.frames = frames
        self.start_tick = start_tick
        self.stop_tick = stop_tick
        self.rate = rate
        """Units per second at most (0: as fast as the victim's UDP queue takes them)."""
        self.sink = sink
        self.stranger_key = False
        """Zenoh: publish on the attacker's own sysid's key (no member's) instead of the
        spoofed neighbour's."""
        """The control: the same datagrams at the same rate into a socket (UDP) or a key
        (Zenoh) of this process that nobody reads, not into the victim."""
        self.done = threading.Event()
        self.finished = threading.Event()
        self.error: str = ""
        self.victim_pid: int | None = None
        self.victim_agents: tuple[int, ...] = ()
        """The agents of the victim's process (the launcher may host several in one)."""
        self.udp_drops = 0
        """Kernel drops seen on the victim's port, summed over its sockets."""
        self._drops_by_socket: dict[int, int] = {}
        self.udp_port: int | None = None
        self.waits = 0
        self.max_rss_kb = 0
        self.ticks: tuple[int, int] = (-1, -1)
        """Swarm ticks (launcher progress) when the flood began and ended."""

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - reported, the launch goes on
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.finished.set()

    def _find_victim(self) -> AgentProcess:
        victim = self.attacker.target.victim
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not self.done.is_set():
            for p in agent_processes():
                if victim in p.agent_ids:
                    return p
            time.sleep(0.05)
        raise RuntimeError(f"agent {victim} did not start")

    def _wait_tick(self, tick: int) -> bool:
        while self.progress.tick < tick:
            if self.done.is_set():
                return False
            time.sleep(0.01)
        return True

    def _rss(self) -> None:
        try:
            with open(f"/proc/{self.victim_pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        self.max_rss_kb = max(self.max_rss_kb, int(line.split()[1]))
        except (OSError, ValueError):
            pass

    def _run(self) -> None:
        proc = self._find_victim()
        self.victim_pid = proc.pid
        self.victim_agents = proc.agent_ids
        if self.scenario.transport == "udp":
            addrs = [a for a in proc.endpoints.split(",") if a]
            host, port = addrs[self.attacker.target.victim - 1].rsplit(":", 1)
            sink = None
            if self.sink:
                sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sink.bind(("127.0.0.1", 0))
                host, port = sink.getsockname()
            self.udp_port = int(port)
            send, udp_close = self._udp_sender((host, int(port)))

            def close() -> None:
                udp_close()
                if sink is not None:
                    sink.close()
        else:
            send, close = self._zenoh_sender(proc)
        try:
            if not self._wait_tick(self.start_tick):
                return
            first = self.progress.tick
            try:
                self._flood(send)
            finally:
                self.ticks = (first, self.progress.tick)
        finally:
            close()
        while not self.done.is_set():  # the socket's drop counter until it closes
            self._watch_udp()
            self._rss()
            time.sleep(0.05)

    def _watch_udp(self) -> int:
        if self.udp_port is None:
            return 0
        states = udp_socket_states(self.udp_port)
        seen = self._drops_by_socket
        for inode, (_, drops) in states.items():
            seen[inode] = max(seen.get(inode, 0), drops)
        self.udp_drops = sum(seen.values())
        return sum(rx for rx, _ in states.values())

    def _udp_sender(self, addr: tuple[str, int]) -> tuple[Callable[[bytes], None],
                                                          Callable[[], None]]:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)

        def send(data: bytes) -> None:
            sock.sendto(data, addr)

        return send, sock.close

    def _zenoh_sender(self, proc: AgentProcess) -> tuple[Callable[[bytes], None],
                                                         Callable[[], None]]:
        import zenoh

        from bridge.transport.zenoh import keyexpr, open_session, zenoh_config

        fields = dict(p.split("=", 1) for p in proc.endpoints.split(";") if "=" in p)
        connect = [e for e in fields.get("connect", "").split(",") if e]
        session = open_session(zenoh_config("peer", ["tcp/127.0.0.1:0"], connect))
        target = self.attacker.target
        key = keyexpr(proc.run_id, target.attacker if self.stranger_key else target.neighbour)
        sink_session = sink_sub = None
        if self.sink:  # a session of this process subscribes and drops every sample
            key = keyexpr(f"{proc.run_id}-sink", target.neighbour)
            sink_session = open_session(zenoh_config("peer", ["tcp/127.0.0.1:0"], connect))
            sink_sub = sink_session.declare_subscriber(key, lambda sample: None)
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        express=False)
        time.sleep(1.0)  # let gossip connect the attacker to the victim's session

        def close() -> None:
            pub.undeclare()
            session.close()
            if sink_session is not None:
                sink_sub.undeclare()  # type: ignore[union-attr]
                sink_session.close()

        return pub.put, close

    def _flood(self, send: Callable[[bytes], None]) -> None:
        attacker = self.attacker
        udp = self.udp_port is not None
        started = time.monotonic()
        burst = 0
        while attacker.units < self.frames and self.progress.tick < self.stop_tick:
            if self.done.is_set():
                return
            cls, data = attacker.datagram()
            send(data)
            attacker.sent(cls, data)
            burst += 1
            if burst >= 64:
                burst = 0
                self._rss()
                if udp:
                    while self._watch_udp() > UDP_QUEUE_LIMIT:
                        self.waits += 1
                        if self.done.is_set() or self.progress.tick >= self.stop_tick:
                            return
                        time.sleep(0.002)
                if self.rate > 0:
                    ahead = attacker.units / self.rate - (time.monotonic() - started)
                    if ahead > 0:
                        time.sleep(ahead)


# --------------------------------------------------------------------------- accounting


def neighbours_of(scenario: Scenario, agent: int) -> frozenset[int]:
    return frozenset(b if a == agent else a for a, b in scenario.swarm.edges if agent in (a, b))


@dataclass
class Recount:
    """The victim's delivered stream counted again (see the module docstring)."""

    pieces: int = 0
    totals: Counter[str] = field(default_factory=Counter)
    held_bytes: int = 0


def recount(log: Path, scenario: Scenario, victim: int, attacker: Attacker | None) -> Recount:
    """Count the pieces the victim delivered to its checks (``/uav/{victim}/rx`` of its
    onboard log) as its runtime does (markers and what :func:`bridge.protocol.uses_frame`
    leaves out are ``unchecked``), attributing hostile pieces to their class."""
    from bridge.mcap_reader import read_capture

    link = Link(victim, signing=scenario.signing)
    members = frozenset(i for i in scenario.swarm.ids if i != victim)
    neighbours = neighbours_of(scenario, victim)
    figures = attacker.figures if attacker is not None else {}
    out = Recount()
    names = ("received",) + COUNTERS
    for msg in read_capture(log, topics=[f"/uav/{victim}/rx"]):
        piece = msg.data
        out.pieces += 1
        cls = attacker.take(piece) if attacker is not None else None
        fig = figures.get(cls) if cls is not None else None
        if fig is not None:
            fig.delivered += 1
        if marker_tick(piece) is not None or not uses_frame(piece, members, neighbours):
            delta = Counter({"unchecked": 1})
        else:
            before = link.counters.as_dict()
            link.receive(piece, msg.log_time_ns, unit=True)  # as the agent took it
            after = link.counters.as_dict()
            delta = Counter({k: after[k] - before[k] for k in names if after[k] != before[k]})
        out.totals.update(delta)
        if fig is not None:
            fig.counters.update(delta)
    out.held_bytes = link.pending
    return out


def consume_latency(out_dir: Path, scenario: Scenario, victim: int) -> dict[str, Any]:
    """Send-to-consume latency of the neighbours' genuine state frames at the victim.

    From the onboard logs: a neighbour's ``/uav/{n}/tx`` records each frame with the wall
    time of its broadcast, the victim's ``/uav/{victim}/rx`` with the wall time of the
    consume that took it (both ``time.time_ns`` in realtime). Only frames found byte for
    byte in a neighbour's ``tx`` count, so hostile frames never enter the figures (the
    runtime's own ``latency_*`` take every state-shaped frame before the checks)."""
    from bridge.framing import frame_msgid
    from bridge.mcap_reader import read_capture

    sent: dict[bytes, int] = {}
    for n in sorted(neighbours_of(scenario, victim)):
        for msg in read_capture(out_dir / f"uav-{n}.mcap", topics=[f"/uav/{n}/tx"]):
            if frame_msgid(msg.data) == _STATE_ID:
                sent[msg.data] = msg.publish_time_ns
    lat = [msg.publish_time_ns - sent[msg.data]
           for msg in read_capture(out_dir / f"uav-{victim}.mcap", topics=[f"/uav/{victim}/rx"])
           if msg.data in sent]
    if not lat:
        return {"samples": 0}
    ms = np.asarray(lat, dtype=np.float64) / 1e6
    period_ms = 1e3 / scenario.rate_hz
    p50, p99 = (float(np.percentile(ms, q)) for q in (50, 99))
    return {"samples": len(lat), "p50_ms": round(p50, 3), "p99_ms": round(p99, 3),
            "max_ms": round(float(ms.max()), 3), "p99_ticks": round(p99 / period_ms, 2),
            "frames_sent_by_neighbours": len(sent)}


# --------------------------------------------------------------------------- runs


def fuzz_scenario(name: str, transport: str, clock: str, duration_s: float) -> Scenario:
    """The built-in (or file) scenario with signing on, the transport, clock and length."""
    base = overrides(load_scenario(name), transport=transport, clock=clock)
    signing = base.signing if base.signing.enabled else SigningConfig(
        True, signing_key(None, base.seed), base.signing.link_id)
    return dataclasses.replace(base, signing=signing, duration_s=duration_s,
                               name=f"{base.name}-fuzz")


def _launch(scenario: Scenario, out: Path, progress: Progress, per_process: str) -> Any:
    from tools.launcher import launch

    return launch(scenario, out, stream=progress,  # type: ignore[arg-type]
                  agents_per_process=per_process)


def _launch_beside(flood: Flood, scenario: Scenario, out: Path, progress: Progress,
                   per_process: str) -> Any:
    """:func:`_launch` with ``flood`` sending from its own thread for the run."""
    flood.start()
    try:
        return _launch(scenario, out, progress, per_process)
    finally:
        flood.done.set()
        flood.join(10)


def _agent_row(summary: Mapping[str, Any]) -> dict[str, Any]:
    rt = summary.get("runtime", {})
    row: dict[str, Any] = {"ticks": summary.get("ticks"), "frames": summary.get("frames", {}),
                           "max_rss_mb": summary.get("max_rss_mb")}
    for key in ("latency_p50_ms", "latency_p99_ms", "deadline_misses", "missing_inputs",
                "barrier_timeouts", "late_ticks"):
        row[key] = rt.get(key)
    return row


def _decisions(report: Mapping[str, Any]) -> dict[str, Any]:
    return {k: report.get(k) for k in ("decisions", "alarms", "removed")}


def _swarm_row(report: Mapping[str, Any]) -> dict[str, Any]:
    """The swarm-wide runtime figures of a report (``runtime``) and the formation error."""
    rt = report.get("runtime", {})
    keys = ("deadline_misses", "missing_inputs", "late_ticks", "latency_p99_ms_max",
            "barrier_timeouts", "cpu_ms_per_agent_tick")
    return {**{k: rt.get(k) for k in keys}, "formation_error_m": report.get("formation_error_m")}


def check_accounting(summary: Mapping[str, Any], rc: Recount) -> list[str]:
    """Differences between the victim's counters and the recount (empty: they agree)."""
    frames = summary["frames"]
    problems = []
    want = {"checked": rc.totals["received"], "unchecked": rc.totals["unchecked"],
            **{k: rc.totals[k] for k in COUNTERS}}
    for key, value in want.items():
        if frames.get(key) != value:
            problems.append(f"{key}: agent {frames.get(key)}, recount {value}")
    parts = sum(frames[k] for k in COUNTERS)
    if frames["checked"] != parts:
        problems.append(f"checked {frames['checked']} != sum of link counters {parts}")
    if frames["received"] != frames["checked"] + frames["unchecked"]:
        problems.append("received != checked + unchecked")
    return problems


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Clean run, flood run, accounting and comparison; returns the result table."""
    scenario = fuzz_scenario(args.scenario, args.transport, args.clock, args.duration_s)
    victim = args.victim
    if victim not in scenario.swarm.ids:
        raise ConfigError(f"--victim {victim} is not an agent of {scenario.name}")
    nbrs = sorted(neighbours_of(scenario, victim))
    if not nbrs:
        raise ConfigError(f"agent {victim} has no neighbour to spoof")
    if args.attacker_sysid in scenario.swarm.ids or not 1 <= args.attacker_sysid <= 254:
        raise ConfigError("--attacker-sysid must be 1..254 and not a swarm member")
    classes = args.classes.split(",") if args.classes else list(CLASSES)
    bad = [c for c in classes if c not in CLASSES]
    if bad:
        raise ConfigError(f"unknown class {bad[0]!r} (one of {', '.join(CLASSES)})")
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"scenario": scenario.name, "transport": scenario.transport,
                              "clock": scenario.clock, "victim": victim}
    clean = None
    if not args.no_clean:
        _say(args, "clean run ...")
        clean = _launch(scenario, out / "clean", Progress(), args.agents_per_process)
        result["clean"] = {"status": clean.status, **_decisions(clean.report),
                           "swarm": _swarm_row(clean.report),
                           "genuine_latency": _latency(clean.out_dir, scenario, victim),
                           "victim": _agent_row(_summary(clean.out_dir, victim))}
    target = Target(victim=victim, neighbour=nbrs[0], attacker=args.attacker_sysid,
                    key=scenario.signing.key, link_id=scenario.signing.link_id,
                    axes=scenario.swarm.axes, rate_hz=scenario.rate_hz,
                    replay_before_ns=int(args.start_s * 1e9) // 2,
                    forge_markers=args.forge_markers)
    attacker = Attacker(target, classes, args.per_datagram, args.seed, args.oversized_every)
    rate = args.rate if args.rate is not None else (
        0.0 if scenario.transport == "udp" else ZENOH_DEFAULT_RATE)
    start_tick = max(int(args.start_s * scenario.rate_hz), 1)
    stop_tick = scenario.ticks - max(int(args.margin_s * scenario.rate_hz), 1)
    if args.control:
        _say(args, "control run: the same flood into a sink nobody reads ...")
        progress = Progress()
        sink = Flood(scenario, Attacker(target, classes, args.per_datagram, args.seed,
                                        args.oversized_every), progress, frames=args.frames,
                     start_tick=start_tick, stop_tick=stop_tick, rate=rate, sink=True)
        control = _launch_beside(sink, scenario, out / "control", progress,
                                 args.agents_per_process)
        result["control"] = {"status": control.status, **_decisions(control.report),
                             "swarm": _swarm_row(control.report),
                             "genuine_latency": _latency(control.out_dir, scenario, victim),
                             "victim": _agent_row(_summary(control.out_dir, victim)),
                             "frames_sent": sink.attacker.units, "attacker_error": sink.error,
                             "flood_ticks": list(sink.ticks)}
    progress = Progress()
    flood = Flood(scenario, attacker, progress, frames=args.frames, start_tick=start_tick,
                  stop_tick=stop_tick, rate=rate)
    flood.stranger_key = args.zenoh_key == "stranger"
    _say(args, f"flood run: {args.frames} frames into agent {victim} over {scenario.transport} ...")
    fuzzed = _launch_beside(flood, scenario, out / "flood", progress, args.agents_per_process)
    summaries = {i: _summary(fuzzed.out_dir, i) for i in scenario.swarm.ids}
    vs = summaries[victim]
    rc = recount(fuzzed.out_dir / f"uav-{victim}.mcap", scenario, victim, attacker)
    pumped = sum(vs.get("frames_from", {}).values()) + vs["frames"].get("own_sysid_ignored", 0)
    classes_out = {}
    for cls, fig in attacker.figures.items():
        lost = fig.pieces - fig.delivered - fig.own_sysid
        classes_out[cls] = {"units": fig.units, "datagrams": fig.datagrams, "bytes": fig.bytes,
                            "pieces": fig.pieces, "delivered": fig.delivered,
                            "own_sysid_ignored": fig.own_sysid, "not_delivered": lost,
                            "counted": dict(sorted(fig.counters.items()))}
    hostile_own = sum(f.own_sysid for f in attacker.figures.values())
    result["flood"] = {
        "status": fuzzed.status, "problems": fuzzed.problems, **_decisions(fuzzed.report),
        "swarm": _swarm_row(fuzzed.report),
        "genuine_latency": _latency(fuzzed.out_dir, scenario, victim),
        "attacker_error": flood.error, "frames_sent": attacker.units,
        "datagrams_sent": sum(f.datagrams for f in attacker.figures.values()),
        "udp_kernel_drops": flood.udp_drops if flood.udp_port is not None else None,
        "pacing_waits": flood.waits, "flood_ticks": list(flood.ticks), "rate": rate,
        "victim_process": {"agents": list(flood.victim_agents),
                           "max_rss_kb_seen": flood.max_rss_kb},
        "classes": classes_out,
        "victim": _agent_row(vs),
        "victim_pieces": {"pumped": pumped, "delivered_to_checks": rc.pieces,
                          "queued_at_end": pumped - vs["frames"].get("own_sysid_ignored", 0)
                          - rc.pieces,
                          "own_sysid_ignored": vs["frames"].get("own_sysid_ignored", 0),
                          "own_sysid_sent": hostile_own,
                          "scanner_held_bytes_at_end": rc.held_bytes},
        "recount": dict(sorted(rc.totals.items())),
        "accounting_problems": check_accounting(vs, rc) + check_datagrams(vs, flood, attacker),
        "agents_completed": {i: s.get("ticks") == s.get("ticks_planned")
                             for i, s in summaries.items()},
    }
    crashes = [i for i, s in summaries.items() if not s] + [
        p for p in fuzzed.problems if "exited" in p or "no summary" in p]
    result["flood"]["crashes"] = crashes
    if clean is not None:
        result["decisions_equal"] = _decisions(clean.report) == _decisions(fuzzed.report)
        clean_truth = {i: _summary(clean.out_dir, i).get("truth") for i in scenario.swarm.ids}
        result["trajectories_equal"] = all(clean_truth[i] == summaries[i].get("truth")
                                           for i in scenario.swarm.ids)
        result["accepted_equal"] = (result["clean"]["victim"]["frames"].get("accepted")
                                    == vs["frames"].get("accepted"))
    return result


def check_datagrams(summary: Mapping[str, Any], flood: Flood, attacker: Attacker) -> list[str]:
    """UDP: every hostile datagram sent is one the victim took from a stranger, dropped
    over its strangers' limit (unsplit, in no frame counter: the kernel's drops on the
    strangers' socket and what it held at close) or the kernel dropped on the agent's own
    socket (``frames.udp_kernel_drops``; the attacker is the only stranger of the run);
    empty when they agree."""
    if flood.sink or (flood.udp_port is None and not flood.stranger_key):
        return []  # zenoh on a member's key: the genuine samples share it
    frames = summary.get("frames", {})
    sent = sum(f.datagrams for f in attacker.figures.values())
    taken = int(frames.get("stranger_datagrams", 0))
    dropped = int(frames.get("stranger_datagrams_dropped", 0))
    kernel = int(frames.get("udp_kernel_drops", 0))
    if sent != taken + dropped + kernel:
        return [f"datagrams sent {sent} != taken {taken} + dropped over the strangers' limit "
                f"{dropped} + kernel drops on the agent's socket {kernel}"]
    return []


def _latency(out: Path, scenario: Scenario, victim: int) -> dict[str, Any] | None:
    return consume_latency(out, scenario, victim) if scenario.clock == "realtime" else None


def _summary(out: Path, agent: int) -> dict[str, Any]:
    try:
        return dict(json.loads((out / f"uav-{agent}.json").read_text()))
    except (OSError, ValueError):
        return {}


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(f"fuzz_receive: {text}", file=sys.stderr, flush=True)


def print_table(result: Mapping[str, Any], stream: Any = sys.stdout) -> None:
    """The per-class figures and the comparison, as text."""
    fl = result["flood"]
    w = stream.write
    w(f"{result['scenario']} {result['transport']} {result['clock']}, victim {result['victim']}:"
      f" {fl['frames_sent']} hostile frames in {fl['datagrams_sent']} datagrams\n")
    w(f"{'class':16} {'units':>8} {'dgrams':>7} {'pieces':>8} {'deliv':>8} {'own':>5} "
      f"{'lost':>5}  counted (a frame cut short is counted with its own piece)\n")
    for cls, c in fl["classes"].items():
        counted = " ".join(f"{k}={v}" for k, v in c["counted"].items())
        w(f"{cls:16} {c['units']:8} {c['datagrams']:7} {c['pieces']:8} {c['delivered']:8} "
          f"{c['own_sysid_ignored']:5} {c['not_delivered']:5}  {counted}\n")
    w(f"victim frames: {json.dumps(fl['victim']['frames'])}\n")
    w(f"victim pieces: {json.dumps(fl['victim_pieces'])}\n")
    w(f"flood during ticks {fl['flood_ticks'][0]}-{fl['flood_ticks'][1]}; udp kernel drops "
      f"(the port's sockets): {fl['udp_kernel_drops']}, pacing waits: {fl['pacing_waits']}\n")
    w(f"accounting: {'exact' if not fl['accounting_problems'] else fl['accounting_problems']}\n")
    w(f"crashes: {len(fl['crashes'])} {fl['crashes'] or ''}; attacker error: "
      f"{fl['attacker_error'] or 'none'}; status {fl['status']}\n")
    for name in ("clean", "control", "flood"):
        if name in result:
            r = result[name]
            v = r["victim"]
            w(f"{name:5}: decisions {len(r['decisions'] or [])} alarms {len(r['alarms'] or [])} "
              f"removed {r['removed']} | victim latency p50 {v['latency_p50_ms']} p99 "
              f"{v['latency_p99_ms']} ms, deadline misses {v['deadline_misses']}, "
              f"missing inputs {v['missing_inputs']}, late ticks {v['late_ticks']}, accepted "
              f"{v['frames'].get('accepted')} | swarm {json.dumps(r['swarm'])} | genuine "
              f"state frames send-to-consume {json.dumps(r['genuine_latency'])}\n")
    if "decisions_equal" in result:
        w(f"equal to the clean run: decisions {result['decisions_equal']}, every agent's "
          f"trajectory {result['trajectories_equal']}, victim's accepted frames "
          f"{result['accepted_equal']}\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.fuzz_receive", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transport", choices=("udp", "zenoh"), default="udp")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--scenario", default="hexagon", help="built-in name or file")
    p.add_argument("--frames", type=int, default=1_000_000, help="hostile units to send")
    p.add_argument("--duration-s", type=float, default=60.0, help="scenario length")
    p.add_argument("--victim", type=int, default=1)
    p.add_argument("--agents-per-process", default="auto",
                   help="as mavguard run's (K or auto)")
    p.add_argument("--attacker-sysid", type=int, default=66)
    p.add_argument("--classes", default="", help="comma-separated subset of the classes")
    p.add_argument("--per-datagram", type=int, default=4, help="units per datagram")
    p.add_argument("--oversized-every", type=int, default=10,
                   help="one oversized datagram per this many rounds of the other classes")
    p.add_argument("--start-s", type=float, default=1.0, help="flood from this scenario time")
    p.add_argument("--margin-s", type=float, default=2.0,
                   help="stop sending this long before the end")
    p.add_argument("--rate", type=float, default=None,
                   help="units per second at most (default: udp as fast as the victim's "
                        f"socket queue allows, zenoh {ZENOH_DEFAULT_RATE:g})")
    p.add_argument("--forge-markers", action="store_true",
                   help="spoofing classes also forge the neighbour's tick markers")
    p.add_argument("--stranger-limit", default=None, metavar="N|off",
                   help="UDP: hostile datagrams per tick the victim takes from a stranger's "
                        "address (default: the agents' own limit, 4; 'off': every one "
                        "goes through the checks, and no Zenoh budget either)")
    p.add_argument("--zenoh-key", choices=("neighbour", "stranger"), default="neighbour",
                   help="zenoh: flood on the spoofed neighbour's tx key or on the attacker "
                        "sysid's own (no member's: the strangers' budget)")
    p.add_argument("--no-clean", action="store_true", help="skip the clean run")
    p.add_argument("--control", action="store_true",
                   help="also a control run: the same flood at the same rate into a socket "
                        "(UDP) or key (Zenoh) of this process that nobody reads, so the "
                        "attacker's own CPU use is in both it and the flood run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/fuzz")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")
    return p


@contextlib.contextmanager
def _stranger_limit(value: str | None) -> Iterator[None]:
    """The victim's strangers' limit for the runs (the agents read it from their
    environment, :func:`bridge.transport.udp.stranger_limit`); the environment as it was after."""
    if value is None:
        yield
        return
    from bridge.transport.udp import STRANGERS_ENV, stranger_limit

    before = os.environ.get(STRANGERS_ENV)
    os.environ[STRANGERS_ENV] = value
    try:
        stranger_limit()  # a bad value fails here, before any run
        yield
    finally:
        if before is None:
            del os.environ[STRANGERS_ENV]
        else:
            os.environ[STRANGERS_ENV] = before


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if min(args.frames, args.per_datagram, args.oversized_every) < 1 or args.duration_s <= 0:
            raise ConfigError("--frames, --per-datagram, --oversized-every and --duration-s "
                              "must be positive")
        if args.start_s < 0.02 or args.margin_s < 0:
            raise ConfigError("--start-s must be at least 0.02, --margin-s 0 or more")
        if args.rate is not None and args.rate < 0:
            raise ConfigError("--rate must be 0 or more")
        with _stranger_limit(args.stranger_limit):
            result = run(args)
    except ConfigError as exc:
        print(f"fuzz_receive: {exc}", file=sys.stderr)
        return 2
    (Path(args.out) / "fuzz.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print_table(result)
    fl = result["flood"]
    ok = not fl["crashes"] and not fl["accounting_problems"] and not fl["attacker_error"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
