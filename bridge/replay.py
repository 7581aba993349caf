"""Re-run fresh monitors on a capture: same inputs as the live agents, same decisions.

For every agent id of the scenario a fresh :class:`agents.supervisor.Supervisor`
and a fresh :class:`bridge.link.Link` (with the scenario's signing key) are
built. The capture is read sequentially in file (= log-time) order; per agent
and tick the recorded ``/uav/{id}/rx`` frames go through ``Link.receive`` and
the same :class:`bridge.protocol.InputAssembler` as live, and the agent's own
believed state comes from ``/uav/{id}/state`` (recorded at the tick's log
time, the value the live supervisor used). A tick is stepped once the log
time moves past it. A truncated capture replays up to its cut (the last,
possibly partial tick is dropped when its state message is missing).

Speed (the same results either way, ``tests/test_replay_chunks.py``): a chunk
located through its message indexes is taken whole (:class:`_ChunkLoop`): the rx
frames an agent does not check are told apart with numpy and never reach Python,
the chunk's states are parsed together; the frames go through
``Link.receive_views`` (field views instead of full pymavlink messages, same
checks and counters), and a frame's view and monitor report are shared, within a
tick, by the agents of one job that receive it (:class:`_TickMemo`).

Nothing here opens a socket or reads a clock: ``on_frame`` (republishing) and
``progress`` are callbacks supplied by the caller (``tools/cmd_replay.py``).
"""

from __future__ import annotations

import gc
import json
import os
import pickle
import re
import signal
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from agents.config import MonitorConfig, SigningConfig, SwarmConfig, VehicleConfig
from bridge.codec import HEADER_LEN as _HEADER_LEN
from bridge.codec import STX, report_from_message
from bridge.framing import VIEW_DECODERS
from bridge.gcs import GCS_ONLY_MSGIDS
from bridge.mcap_dispatch import Handler, dispatch_selected
from bridge.mcap_format import CaptureError
from bridge.mcap_reader import CaptureContents, read_capture
from bridge.protocol import (
    MSGID_TICK,
    SWARM_WIDE_MSGIDS,
    accusation_row,
    alarm_row,
    decision_row,
    removal_row,
    uses_frame,
)
from bridge.recorder import state_from_json, topic_agent, topic_family


class ReplayScenario(Protocol):
    """What replay needs of a scenario (``tools.scenario.Scenario`` satisfies it)."""

    @property
    def name(self) -> str: ...

    @property
    def duration_s(self) -> float: ...

    @property
    def rate_hz(self) -> int: ...

    @property
    def seed(self) -> int: ...

    @property
    def swarm(self) -> SwarmConfig: ...

    @property
    def vehicle(self) -> VehicleConfig: ...

    @property
    def monitor(self) -> MonitorConfig: ...

    @property
    def signing(self) -> SigningConfig: ...

    @property
    def attacks(self) -> Sequence[Any]: ...


@dataclass(frozen=True)
class ReplayResult:
    """What replay collected; ``tools.run_report.build_report`` turns it into report.json.

    ``summaries[i]`` has the keys of the live ``AgentLoop.summary()`` that the
    report uses: ``decisions``, ``alarms``, ``accusations``, ``removals``
    (dicts with ``tick`` and ``t_s``), ``ready_tick``, ``frames`` (the replay
    Link's counters; ``sent`` = frames recorded on ``/uav/{id}/tx``), ``ticks``,
    ``truth`` (list of (n,) ground-truth states: initial state, then one per
    tick, from ``/uav/{id}/truth``) and ``final_truth``.
    """

    scenario: str
    rate_hz: int
    summaries: Mapping[int, Mapping[str, Any]]
    ticks: int
    complete: bool
    error: str
    messages: int
    frames_republished: int = 0

    @property
    def decisions(self) -> list[Mapping[str, Any]]:
        """All decisions, sorted by (tick, observer, suspect)."""
        out = [d for s in self.summaries.values() for d in s["decisions"]]
        return sorted(out, key=lambda d: (d["tick"], d["observer"], d["suspect"]))

    @property
    def alarms(self) -> list[Mapping[str, Any]]:
        """All alarms, sorted by (tick, observer)."""
        out = [a for s in self.summaries.values() for a in s["alarms"]]
        return sorted(out, key=lambda a: (a["tick"], a["observer"]))


def read_metadata(capture: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a capture (``scenario``, ``run``, ...), by name.

    They come first in a capture: only the file's head is read.

    Raises
    ------
    CaptureError
        When the file cannot be opened or is not an MCAP file at all.
    """
    info = CaptureContents(Path(capture))
    reader = read_capture(capture, info)
    for _ in reader:  # metadata records come first: one message is enough
        break
    reader.close()
    return info.metadata


def read_scenario_toml(capture: str | Path) -> tuple[str, str]:
    """``(name, toml_text)`` of the scenario stored in a capture's metadata.

    Raises
    ------
    CaptureError
        When the file is not a readable capture, or has no ``scenario`` metadata
        record with a ``toml`` key.
    """
    scenario = read_metadata(capture).get("scenario", {})
    if not scenario.get("toml", "").strip():
        raise CaptureError(f"{capture} has no scenario metadata (not a mavguard capture?)")
    return scenario.get("name", "?"), scenario["toml"]


class _AgentReplayer:
    """One agent's monitor re-run: fresh Link + InputAssembler + Supervisor.

    Mirrors ``bridge.runtime.AgentLoop.consume_and_step``: every frame recorded
    on ``/uav/{id}/rx`` at tick k that the live agent checked (not a barrier
    marker, and :func:`bridge.protocol.uses_frame`) goes through
    ``Link.receive_views(frame, t_ns)`` and ``InputAssembler.feed(..., k)`` as
    :func:`_replay_group` reads it (the supervisor has stepped tick k-1, so its
    neighbours are those of the live consume of tick k); the rest is counted
    ``unchecked`` (the rx channel's count minus ``checked``). Once the log time
    moves past k: ``collect(k,
    supervisor.neighbours)`` and ``Supervisor.step`` with the recorded believed
    state of tick k.
    """

    def __init__(
        self,
        agent_id: int,
        scenario: ReplayScenario,
        monitor_lag: int = 0,
    ) -> None:
        from agents.supervisor import Supervisor
        from bridge.link import Link
        from bridge.protocol import monitor_inputs

        self.agent_id = agent_id
        self.rate_hz = scenario.rate_hz
        self.link = Link(agent_id, signing=scenario.signing)
        self.supervisor = Supervisor(
            agent_id,
            scenario.swarm,
            scenario.vehicle,
            scenario.monitor,
            scenario.rate_hz,
            monitor_lag,
        )
        self.assembler, self.lagged = monitor_inputs(
            agent_id, scenario.swarm, scenario.vehicle, scenario.rate_hz, monitor_lag
        )
        self.receive: Callable[[bytes, int], list[Any]] = self.link.receive_views
        self.feed = self.assembler.feed
        self.neighbours = frozenset(self.supervisor.neighbours)
        self._heard: tuple[int, ...] | None = None
        self.state: list[float] | None = None
        self.state_tick = -1
        self.sent = 0
        self.unchecked = 0
        self.checked = 0
        """rx frames that went through ``Link.receive`` (the others are ``unchecked``)"""
        self.members = frozenset(i for i in scenario.swarm.ids if i != agent_id)
        self.member_ids = np.array(sorted(self.members), dtype=np.int64)
        self.ready_tick: int | None = None
        self.decisions: list[dict[str, Any]] = []
        self.alarms: list[dict[str, Any]] = []
        self.accusations: list[dict[str, Any]] = []
        self.removals: list[dict[str, Any]] = []
        self.truth_bodies: list[bytes] = []
        """The ``/uav/{id}/truth`` bodies, parsed together by :meth:`summary`."""
        self.ticks = 0
        self._scenario = scenario
        self.gcs: Any | None = None
        """Ground-station services, made at the first non-member frame on rx: the same
        frames at the same ticks give the same parameter writes as live."""

    def to_gcs(self, frame: bytes, t_ns: int) -> None:
        """A recorded frame of a non-member (a ground station) to the GCS services, as
        ``AgentLoop._to_gcs``."""
        if len(frame) < _HEADER_LEN + 2 or frame[0] != STX:
            return
        if self.gcs is None:
            from types import SimpleNamespace

            from bridge.gcs import GcsServices

            sc = self._scenario
            plan = SimpleNamespace(agent_id=self.agent_id, swarm=sc.swarm, vehicle=sc.vehicle,
                                   monitor=sc.monitor, signing=sc.signing, rate_hz=sc.rate_hz)
            self.gcs = GcsServices.for_agent(plan, "replay")
        self.gcs.receive_frame(frame, t_ns)

    def step(self) -> None:
        """Step the supervisor on the tick whose believed state was recorded."""
        if self.state is None:
            return  # cut inside this tick, or an agent that stopped: nothing to step
        tick, own = self.state_tick, np.asarray(self.state, dtype=float)
        self.state = None
        sup = self.supervisor
        if self.gcs is not None:  # AgentLoop._apply_gcs_writes
            from bridge.params import apply_write

            for write in self.gcs.drain_writes():
                apply_write(sup, write)
        got = self.assembler.collect(tick, sup.neighbours)
        self.ticks = tick + 1
        out: Any
        if self.lagged is None:
            out = sup.step(
                tick, own, got.neighbour_states, got.fresh, got.neighbour_reports, got.accusations
            )
        else:  # as AgentLoop.consume_and_step with a monitor lag (realtime captures)
            from agents.core import step_monitor

            mon, _ = self.lagged.inputs(tick, got, self.assembler, sup.monitored)
            out = step_monitor(sup, mon) if mon is not None else None
            self.lagged.controlled(tick, own, got, sup.neighbours, sup.is_removed)
        heard = sup.heard  # the next tick's checks use these, as live (AgentLoop._heard_set)
        if heard is not self._heard:
            self._heard = heard
            self.neighbours = frozenset(heard)
        if out is None:
            return
        tick = out.tick  # a lagged step is about an older tick
        rate = self.rate_hz
        if out.ready and self.ready_tick is None:
            self.ready_tick = tick
        if out.decision is not None:
            self.decisions.append(decision_row(self.agent_id, out.decision, rate))
        if out.alarm is not None:
            self.alarms.append(alarm_row(self.agent_id, out.alarm, rate))
        if out.accusation is not None:
            self.accusations.append(accusation_row(out.accusation, rate))
        if out.graph_change is not None:
            self.removals.append(removal_row(self.agent_id, out.graph_change, rate))

    def summary(self) -> dict[str, Any]:
        truth = _states_of(self.truth_bodies)
        c = self.link.counters
        link = c.as_dict()
        frames = {
            "sent": self.sent,
            **link,
            "received": link["received"] + self.unchecked,
            "checked": link["received"],
            "unchecked": self.unchecked,
            "rejected": c.rejected,
            "bad_content": self.assembler.bad_content,
        }
        return {
            "agent": self.agent_id,
            "ticks": self.ticks,
            "rate_hz": self.rate_hz,
            "frames": frames,
            "decisions": self.decisions,
            "alarms": self.alarms,
            "accusations": self.accusations,
            "removals": self.removals,
            "removed": sorted(int(i) for i in self.supervisor.removed),
            "ready_tick": self.ready_tick,
            "truth": truth,
            "final_truth": truth[-1] if truth else None,
        }


def replay_capture(
    capture: str | Path,
    scenario: ReplayScenario,
    *,
    on_frame: Callable[[str, bytes, int], None] | None = None,
    progress: Callable[[int], None] | None = None,
    jobs: int = 1,
    monitor_lag: int | None = None,
) -> ReplayResult:
    """Replay ``capture`` through fresh monitors built from ``scenario``.

    Parameters
    ----------
    on_frame : called ``(topic, data, log_time_ns)`` for every raw frame (tx and rx)
        in log-time order, before it is consumed (republishing, pacing).
    progress : called with the log time (ns) whenever it advances.
    jobs : agents are independent in replay; with ``jobs > 1`` (and no ``on_frame``)
        they are split over that many forked worker processes, each reading the
        capture and replaying its share. Same result as ``jobs = 1``.
    monitor_lag : ticks the live monitors ran behind their control
        (``bridge.runtime.AgentLoop.monitor_lag``); None: the capture's ``run``
        metadata record says (``monitor_lag``; 0 when absent, as in lockstep).

    Raises
    ------
    CaptureError
        When the file is not a readable capture. A truncated capture is not an
        error: ``ReplayResult.complete`` is False and ``error`` says why.
    """
    ids = tuple(scenario.swarm.ids)
    jobs = max(1, min(jobs, len(ids)))
    # The objects that exist now (modules, the caller's data: ~45k after the imports of
    # `mavguard replay`) are kept out of the collector while replaying: a full collection
    # traversing them cost ~16 ms per replay, and in a forked worker each one would also
    # copy the pages it touches. Not done if the caller freezes objects itself.
    freeze = gc.get_freeze_count() == 0
    if freeze:
        gc.freeze()
    try:
        if jobs > 1 and on_frame is None and hasattr(os, "fork"):
            groups = [ids[k::jobs] for k in range(jobs)]
            workers = [_Worker(Path(capture), scenario, g, monitor_lag) for g in groups[1:]]
            try:
                parts = [
                    _replay_group(Path(capture), scenario, groups[0], None, progress, monitor_lag)
                ]
                initial = _initial_states(scenario)  # while the workers finish theirs
                parts += [w.result() for w in workers]
            finally:
                for w in workers:
                    w.close()
        else:
            parts = [_replay_group(Path(capture), scenario, ids, on_frame, progress, monitor_lag)]
            initial = _initial_states(scenario)
    finally:
        if freeze:
            gc.unfreeze()
    summaries = {i: dict(part.summaries[i]) for part in parts for i in part.summaries}
    for i, summary in summaries.items():
        truth = summary["truth"]
        truth.insert(0, [float(v) for v in initial[i - 1]])
        summary["final_truth"] = truth[-1]
    first = parts[0]
    return ReplayResult(
        scenario=scenario.name,
        rate_hz=scenario.rate_hz,
        summaries={i: summaries[i] for i in ids},
        ticks=max(p.ticks for p in parts),
        complete=first.complete,
        error=first.error,
        messages=first.messages,
    )


def _initial_states(scenario: ReplayScenario) -> Any:
    """The initial states that head the truth series: computed in the parent, after any
    fork (the workers need neither them nor the import of numpy.random)."""
    from agents.model import initial_states

    return initial_states(scenario.swarm, scenario.seed)


def design_all(scenario: ReplayScenario, ids: Sequence[int]) -> None:
    """The monitor designs of agents ``ids`` on the scenario's graph, computed together
    (:func:`agents.monitor.design_banks`: the Riccati sequences batched, the same designs
    to the last bit) into the per-process memo the agents' Supervisors then read."""
    if not scenario.monitor.enabled:
        return
    from agents.formation import swarm_graph
    from agents.monitor import design_banks

    swarm = scenario.swarm
    try:
        design_banks(ids, swarm_graph(swarm), swarm, scenario.vehicle, scenario.monitor,
                     scenario.rate_hz)
    except Exception:  # noqa: BLE001 - a prefetch: what failed, the Supervisors redo and raise
        return


def capture_monitor_lag(info: CaptureContents) -> int:
    """The monitor lag a capture was recorded with (its ``run`` metadata; 0 if absent)."""
    value = info.metadata.get("run", {}).get("monitor_lag", "0")
    try:
        return max(0, int(value))
    except (TypeError, ValueError):
        raise CaptureError(f"{info.path}: bad monitor_lag {value!r} in the run metadata") from None


class _Worker:
    """One forked process replaying a group of agents; its result comes back pickled
    through a pipe (a bare fork: a multiprocessing pool costs ~10 ms more to start)."""

    def __init__(
        self,
        capture: Path,
        scenario: ReplayScenario,
        ids: Sequence[int],
        monitor_lag: int | None,
    ) -> None:
        read_fd, write_fd = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child: replay, send the result (or the error), never return
            status = 1
            try:
                os.close(read_fd)
                try:
                    out: tuple[bool, Any] = (
                        True,
                        _replay_group(capture, scenario, ids, None, None, monitor_lag),
                    )
                except Exception as exc:  # re-raised in the parent
                    out = (False, exc)
                with os.fdopen(write_fd, "wb") as pipe:
                    pipe.write(pickle.dumps(out))
                status = 0
            finally:
                os._exit(status)
        os.close(write_fd)
        self._pipe: IO[bytes] | None = os.fdopen(read_fd, "rb")

    def result(self) -> ReplayResult:
        """Wait for the worker; its ReplayResult, or its exception raised here."""
        assert self._pipe is not None
        data = self._pipe.read()  # until the child closes its end
        self._pipe.close()
        self._pipe = None
        os.waitpid(self.pid, 0)
        if not data:
            raise CaptureError("a replay worker process died without a result")
        ok, value = pickle.loads(data)
        if not ok:
            raise value
        result: ReplayResult = value
        return result

    def close(self) -> None:
        """Stop and reap a worker whose result was not taken (the parent failed)."""
        if self._pipe is None:
            return
        self._pipe.close()
        self._pipe = None
        os.kill(self.pid, signal.SIGKILL)
        os.waitpid(self.pid, 0)


_NUMBER = rb"(-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?)"
_STATE_BODY = re.compile(
    rb'\{"agent":-?[0-9]+,"tick":(-?[0-9]+),"t_s":' + _NUMBER.replace(b"(", b"(?:", 1)
    + rb',"x":' + _NUMBER + rb',"vx":' + _NUMBER + rb',"y":' + _NUMBER + rb',"vy":' + _NUMBER
    + rb'(?:,"z":' + _NUMBER + rb',"vz":' + _NUMBER + rb")?\}\Z"
)  # fmt: skip
"""A state/truth body exactly as the recorder writes it (``Recorder.state``)."""


def _state_of(data: bytes) -> tuple[int, list[float]]:
    """``(tick, [x, vx, y, vy(, z, vz)])`` of a state/truth message body.

    The recorder's own layout is matched by a regular expression (twice as fast as
    ``json.loads``; ``float`` of a JSON number is what ``json`` gives); anything else
    (another writer's layout, extra fields) goes through ``json.loads``.
    """
    m = _STATE_BODY.match(data)
    if m is not None:
        g = m.groups()
        z = g[5]
        values = [float(g[1]), float(g[2]), float(g[3]), float(g[4])]
        if z is not None:
            values += (float(z), float(g[6]))
        return int(g[0]), values
    body = json.loads(data)
    return int(body["tick"]), state_from_json(body)


_STATE_LINES = re.compile(rb"(?m)^" + _STATE_BODY.pattern.removesuffix(rb"\Z") + rb"$")
""":data:`_STATE_BODY` on every line of bodies joined by newlines."""


def _states_of(bodies: Sequence[bytes]) -> list[list[float]]:
    """``[_state_of(b)[1] for b in bodies]`` (through :func:`_states_with_ticks`)."""
    return [values for _, values in _states_with_ticks(bodies)]


_RX, _TX, _STATE, _TRUTH = range(4)
_KINDS = {"rx": _RX, "tx": _TX, "state": _STATE, "truth": _TRUTH}
_TICK_ID = MSGID_TICK.to_bytes(3, "little")
"""Bytes 7-9 (the message id) of a MAVGUARD_TICK frame."""


def _states_with_ticks(bodies: Sequence[bytes]) -> list[tuple[int, list[float]]]:
    """``[_state_of(b) for b in bodies]``: bodies all in the recorder's layout are matched in
    one pass over them joined (half the time of one match each); else one by one."""
    joined = b"\n".join(bodies)
    if bodies and joined.count(b"\n") == len(bodies) - 1:
        found = _STATE_LINES.findall(joined)
        if len(found) == len(bodies):  # every line, hence every body, matched whole
            return [
                (int(g[0]), [float(g[1]), float(g[2]), float(g[3]), float(g[4])]
                 + ([float(g[5]), float(g[6])] if g[5] else []))
                for g in found
            ]
    return [_state_of(b) for b in bodies]


def _replay_group(
    capture: Path,
    scenario: ReplayScenario,
    ids: Sequence[int],
    on_frame: Callable[[str, bytes, int], None] | None,
    progress: Callable[[int], None] | None,
    monitor_lag: int | None = None,
) -> ReplayResult:
    """Replay the agents ``ids`` of ``capture`` (one process); the summaries' ``truth``
    without the initial state (:func:`replay_capture` puts it first).

    Only the channels this needs are sliced out of the chunks
    (:func:`bridge.mcap_dispatch.dispatch_selected`): ``/uav/{id}/rx``, ``state`` and ``truth``
    of these agents (and every raw channel with ``on_frame``); the ``tx`` frames are
    only counted. Every message that is used first steps all agents when the log time
    moves past the current tick, so the order of events is that of one loop over the
    file in log-time order. Without ``on_frame``, a chunk located through its indexes
    is taken whole (:meth:`_ChunkLoop.run`): the frames an agent does not check (barrier
    markers, :func:`bridge.protocol.uses_frame`) are told apart with numpy and never
    reach Python, the states are parsed together; other chunks go through the
    per-message handlers, which do the same one message at a time.
    """
    period_ns = int(round(1e9 / scenario.rate_hz))
    info = CaptureContents(Path(capture))
    agents: dict[int, _AgentReplayer] = {}

    def build() -> None:
        # the metadata records come first in a capture: read by the time the first
        # channel is, which is when the replayers are needed
        lag = capture_monitor_lag(info) if monitor_lag is None else monitor_lag
        design_all(scenario, ids)
        agents.update({i: _AgentReplayer(i, scenario, lag) for i in ids})
        for each in agents.values():
            each.assembler.report_of = memo.report_of
            each.receive = each.link.receive_with(decoders)

    tx_channels: dict[int, _AgentReplayer] = {}
    rx_channels: dict[int, _AgentReplayer] = {}
    now = _Now()

    memo = _TickMemo()
    decoders = memo.decoders

    def advance(log_ns: int) -> None:
        """The log time moved past the current tick: step every agent on it."""
        memo.clear()
        if now.log_ns >= 0:
            for each in agents.values():
                each.step()
        now.log_ns = log_ns
        now.tick = int(round(log_ns / period_ns))
        if progress is not None:
            progress(log_ns)

    now.advance = advance

    def raw_handler(topic: str) -> Handler:  # a raw channel wanted only for on_frame
        def on_raw(log_ns: int, data: bytes) -> None:
            if log_ns > now.log_ns:
                advance(log_ns)
            if on_frame is not None:
                on_frame(topic, data, log_ns)

        return on_raw

    def rx_handler(agent: _AgentReplayer, topic: str) -> Handler:
        receive, feed, members = agent.receive, agent.feed, agent.members
        publish = on_frame

        if publish is not None:

            def on_rx_published(log_ns: int, data: bytes) -> None:
                if log_ns > now.log_ns:
                    advance(log_ns)
                publish(topic, data, log_ns)
                consume(log_ns, data)

        def consume(log_ns: int, data: bytes) -> None:
            # AgentLoop._deliver: barrier markers are recorded but never checked, and
            # only the frames the step uses are (uses_frame); frame_msgid inlined (a
            # slice of 3 bytes only when the frame has a full header). The frames not
            # checked are counted at the end (the channel's count minus the checked).
            if log_ns > now.log_ns:
                advance(log_ns)
            if (data[7:10] == _TICK_ID and data[0] == STX) or not uses_frame(
                data, members, agent.neighbours
            ):
                return
            agent.checked += 1
            tick = now.tick
            if len(data) >= _HEADER_LEN and data[5] not in members:  # a ground station's
                agent.to_gcs(data, log_ns)
            for rm in receive(data, log_ns):
                feed(rm.sysid, rm.msg, tick)

        return consume if publish is None else on_rx_published

    def state_handler(agent: _AgentReplayer) -> Handler:
        def on_state(log_ns: int, data: bytes) -> None:
            if log_ns > now.log_ns:
                advance(log_ns)
            agent.state_tick, agent.state = _state_of(data)

        return on_state

    def truth_handler(agent: _AgentReplayer) -> Handler:
        truth = agent.truth_bodies.append  # parsed at the end (agents.summary)

        def on_truth(log_ns: int, data: bytes) -> None:
            if log_ns > now.log_ns:
                advance(log_ns)
            truth(data)

        return on_truth

    loop = _ChunkLoop(now)

    def select(channel: Any) -> Handler | None:
        if not agents:
            build()
        try:
            kind = _KINDS.get(topic_family(channel.topic), -1)
        except CaptureError:
            return None  # a topic of a newer mavguard: not needed here
        agent = agents.get(topic_agent(channel.topic) or 0)
        if kind == _TX and agent is not None:
            tx_channels[channel.id] = agent
        if agent is not None:
            handler = None
            if kind == _RX:
                rx_channels[channel.id] = agent
                handler = rx_handler(agent, channel.topic)
            elif kind == _STATE:
                handler = state_handler(agent)
            elif kind == _TRUTH:
                handler = truth_handler(agent)
            if handler is not None:
                loop.add(channel.id, kind, agent, handler)
                return handler
        if kind in (_RX, _TX) and on_frame is not None:
            return raw_handler(channel.topic)
        return None

    dispatch_selected(capture, info, select, None if on_frame is not None else loop.run)
    if not agents:
        build()  # a capture without channels
    # a cut inside the last tick leaves agents without their state: they are not stepped
    for each in agents.values():
        each.step()
    for tx_cid, sender in tx_channels.items():
        sender.sent += info.counts.get(tx_cid, 0)
    for rx_cid, receiver in rx_channels.items():
        receiver.unchecked += info.counts.get(rx_cid, 0)
    for each in agents.values():
        each.unchecked -= each.checked
    summaries = {i: a.summary() for i, a in agents.items()}
    return ReplayResult(
        scenario=scenario.name,
        rate_hz=scenario.rate_hz,
        summaries=summaries,
        ticks=max((a.ticks for a in agents.values()), default=0),
        complete=info.complete,
        error=info.error,
        messages=info.messages,
    )


class _TickMemo:
    """Decoded frames and monitor reports shared by the agents of one replay job within a
    tick: in a lockstep capture a sender's frame reaches several receivers byte for byte
    the same, and its view (:data:`bridge.framing.VIEW_DECODERS`) and report are pure
    functions of those bytes. Cleared whenever the log time moves on.

    ``decoders`` is the table for ``Link.receive_views``; ``report_of`` the one for
    ``InputAssembler.report_of``. Nothing raised is memoised (it is raised again).
    """

    def __init__(self) -> None:
        self.frames: dict[bytes, Any] = {}
        self.reports: dict[int, tuple[Any, int, Any]] = {}
        self.decoders: Mapping[int, Callable[..., Any]] = _MemoDecoders(self._memo)

    def _memo(self, msgid: int) -> Callable[..., Any]:
        decode = VIEW_DECODERS[msgid]  # KeyError for an id not in the dialect
        frames = self.frames

        def memo(raw: bytes, plen: int, flags: int, seq: int, sysid: int, compid: int) -> Any:
            msg = frames.get(raw)
            if msg is None:  # (every argument is a byte of raw)
                msg = frames[raw] = decode(raw, plen, flags, seq, sysid, compid)
            return msg

        return memo

    def report_of(self, sender: int, msg: Any) -> Any:
        hit = self.reports.get(id(msg))
        if hit is not None and hit[0] is msg and hit[1] == sender:
            return hit[2]
        report = report_from_message(sender, msg)
        self.reports[id(msg)] = (msg, sender, report)
        return report

    def clear(self) -> None:
        self.frames.clear()
        self.reports.clear()


class _MemoDecoders(dict[int, Callable[..., Any]]):
    """``msgid -> memoised view decoder``, made when first asked for."""

    def __init__(self, make: Callable[[int], Callable[..., Any]]) -> None:
        super().__init__()
        self._make = make

    def __missing__(self, msgid: int) -> Callable[..., Any]:
        fn = self[msgid] = self._make(msgid)
        return fn


class _Now:
    """The replay's current log time and tick, and the call that steps every agent when
    the log time moves on (shared by the handlers and :class:`_ChunkLoop`)."""

    __slots__ = ("log_ns", "tick", "advance")

    def __init__(self) -> None:
        self.log_ns = -1
        self.tick = -1
        self.advance: Callable[[int], None] = lambda log_ns: None


_WIDE = np.array(sorted(SWARM_WIDE_MSGIDS), dtype=np.int64)
_GCS_ONLY = np.array(sorted(GCS_ONLY_MSGIDS), dtype=np.int64)


class _ChunkLoop:
    """One chunk's selected messages at once (:func:`bridge.mcap_dispatch.dispatch_selected`'s
    ``on_chunk``), with the effect of the per-message handlers of :func:`_replay_group`.

    The header bytes of every rx frame are read with numpy; a frame is *used* by its
    agent unless it is a barrier marker or :func:`bridge.protocol.uses_frame` says no for
    the agent's current neighbours. Only the used frames and the states are visited in
    Python, in file order; the truth bodies are appended at once (they are only parsed
    at the end). When a step changes an agent's neighbours (a removal), the rest of the
    chunk is sorted again with the new ones.
    """

    def __init__(self, now: _Now) -> None:
        self.now = now
        self.slots: dict[int, tuple[int, _AgentReplayer]] = {}
        """channel id -> (kind, agent)"""
        self.handlers: dict[int, Handler] = {}
        """channel id -> its per-message handler (for a chunk with odd log times)"""
        self.agents: list[_AgentReplayer] = []
        self._lut = np.full(0, -1, np.int64)

    def add(self, channel_id: int, kind: int, agent: _AgentReplayer, handler: Handler) -> None:
        self.handlers[channel_id] = handler
        if agent not in self.agents:
            self.agents.append(agent)
        self.slots[channel_id] = (kind, agent)
        self._lut = np.full(0, -1, np.int64)  # rebuilt for the next chunk

    def _codes(self, cids: NDArray[np.int64]) -> NDArray[np.int64]:
        """Per message: ``kind * n_agents + agent index`` (-1 for a channel not listed)."""
        top = int(cids.max()) + 1 if len(cids) else 0
        if len(self._lut) < top:
            lut = np.full(max(top, max(self.slots, default=0) + 1), -1, np.int64)
            n = len(self.agents)
            for cid, (kind, agent) in self.slots.items():
                lut[cid] = kind * n + self.agents.index(agent)
            self._lut = lut
        return self._lut[cids]

    def run(self, buf: bytes, cids: Any, logs: Any, starts: Any, stops: Any) -> None:
        if not len(cids):
            return
        now = self.now
        agents = self.agents
        n = len(agents)
        codes = self._codes(cids)
        is_state = (codes >= _STATE * n) & (codes < _TRUTH * n)
        at = np.flatnonzero(is_state)
        try:
            if int(logs.max()) >= 1 << 63:
                raise ValueError("log time beyond int64")
            parsed = _states_with_ticks([buf[s:e] for s, e in zip(
                starts[at].tolist(), stops[at].tolist(), strict=True)])
        except ValueError:  # not a mavguard capture: one message at a time, as the handlers
            for cid, log_ns, start, stop in zip(cids.tolist(), logs.tolist(), starts.tolist(),
                                                stops.tolist(), strict=True):
                self.handlers[cid](log_ns, buf[start:stop])
            return
        state_index = np.cumsum(is_state) - 1  # message -> its entry of parsed
        logs = logs.astype(np.int64)
        # the messages that step the agents first: a log time later than all before
        runmax = np.maximum.accumulate(logs)
        moves = logs > np.concatenate(([now.log_ns], runmax[:-1]))
        u8 = np.frombuffer(buf, np.uint8)
        full = stops - starts >= _HEADER_LEN
        head = np.where(full, starts, 0)
        sysid = u8[head + 5].astype(np.int64)
        msgid = (u8[head + 7].astype(np.int64) | (u8[head + 8].astype(np.int64) << 8)
                 | (u8[head + 9].astype(np.int64) << 16))
        v2 = full & (u8[head] == STX)
        marker = v2 & (msgid == MSGID_TICK)
        always = ~v2 | np.isin(msgid, _WIDE)  # used whatever the neighbours
        for_gcs = v2 & np.isin(msgid, _GCS_ONLY)  # a member's: used by no agent
        rx_of = [(codes == _RX * n + a) & ~marker for a in range(n)]
        for a, agent in enumerate(agents):  # the truth bodies, in file order
            at = np.flatnonzero(codes == _TRUTH * n + a)
            if len(at):
                agent.truth_bodies.extend(
                    buf[s:e] for s, e in zip(starts[at].tolist(), stops[at].tolist(),
                                             strict=True))
        begin = 0
        while True:
            heard = [agent.neighbours for agent in agents]
            used = np.zeros(len(codes), bool)  # rx frames their agent checks
            for a, agent in enumerate(agents):
                near = np.isin(sysid, np.fromiter(heard[a], np.int64, len(heard[a]))) & ~for_gcs
                used |= rx_of[a] & (always | ~np.isin(sysid, agent.member_ids) | near)
            at = np.flatnonzero((used | moves | is_state)[begin:]) + begin
            begin = -1
            for k, log_ns, code, start, stop, si, checked in zip(
                at.tolist(), logs[at].tolist(), codes[at].tolist(), starts[at].tolist(),
                stops[at].tolist(), state_index[at].tolist(), used[at].tolist(), strict=True
            ):
                if log_ns > now.log_ns:
                    now.advance(log_ns)
                    if any(a.neighbours != h for a, h in zip(agents, heard, strict=True)):
                        begin = k  # a removal: the rest is sorted with the new neighbours
                        break
                if checked:  # an rx frame its agent checks
                    agent = agents[code]
                    agent.checked += 1
                    tick = now.tick
                    feed = agent.feed
                    frame = buf[start:stop]
                    if stop - start >= _HEADER_LEN and frame[5] not in agent.members:
                        agent.to_gcs(frame, log_ns)  # a ground station's frame
                    for rm in agent.receive(frame, log_ns):
                        feed(rm.sysid, rm.msg, tick)
                elif _STATE * n <= code < _TRUTH * n:
                    agent = agents[code - _STATE * n]
                    agent.state_tick, agent.state = parsed[si]
            if begin < 0:
                return
