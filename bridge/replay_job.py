"""One process's share of a replay: the capture read once, its messages to the agents.

:func:`replay_job` replays a group of agents (:class:`bridge.replay_agent.AgentReplayer`)
on the channels it selects of one capture (:func:`bridge.mcap_dispatch.dispatch_selected`),
stepping every agent when the log time moves past a tick; a chunk located through its
message indexes is taken whole by :class:`_ChunkLoop` (numpy tells the frames an agent
does not check apart), other chunks go through per-message handlers with the same effect.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.bank_batch import drive_all
from bridge import gcpolicy
from bridge.framing import frame_msgid, frame_sysid, header_arrays
from bridge.mcap_dispatch import Handler, dispatch_selected
from bridge.mcap_format import CaptureError
from bridge.mcap_reader import CaptureContents
from bridge.protocol import GCS_ONLY_MSGIDS, MSGID_TICK, SWARM_WIDE_MSGIDS, uses_frame
from bridge.recorder import topic_agent, topic_family
from bridge.replay_agent import (
    AgentReplayer,
    ReplayResult,
    ReplayScenario,
    design_all,
    state_of,
    states_with_ticks,
)

__all__ = ["capture_monitor_lag", "replay_job"]

_RX, _TX, _STATE, _TRUTH = range(4)
_KINDS = {"rx": _RX, "tx": _TX, "state": _STATE, "truth": _TRUTH}


def capture_monitor_lag(info: CaptureContents) -> int:
    """The monitor lag a capture was recorded with (its ``run`` metadata; 0 if absent)."""
    value = info.metadata.get("run", {}).get("monitor_lag", "0")
    try:
        return max(0, int(value))
    except (TypeError, ValueError):
        raise CaptureError(f"{info.path}: bad monitor_lag {value!r} in the run metadata") from None



def replay_job(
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
    agents: dict[int, AgentReplayer] = {}

    def build() -> None:
        # the metadata records come first in a capture: read by the time the first
        # channel is, which is when the replayers are needed
        lag = capture_monitor_lag(info) if monitor_lag is None else monitor_lag
        design_all(scenario, ids)
        agents.update({i: AgentReplayer(i, scenario, lag) for i in ids})

    tx_channels: dict[int, AgentReplayer] = {}
    rx_channels: dict[int, AgentReplayer] = {}
    now = _Now()

    def step_all() -> None:
        """Step every agent on the current tick, their banks together."""
        drive_all([each.steps() for each in agents.values()])

    def advance(log_ns: int) -> None:
        """The log time moved past the current tick: step every agent on it."""
        if now.log_ns >= 0:
            step_all()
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

    def rx_handler(agent: AgentReplayer, topic: str) -> Handler:
        take, members = agent.take, agent.members
        publish = on_frame

        if publish is not None:

            def on_rx_published(log_ns: int, data: bytes) -> None:
                if log_ns > now.log_ns:
                    advance(log_ns)
                publish(topic, data, log_ns)
                consume(log_ns, data)

        def consume(log_ns: int, data: bytes) -> None:
            # AgentLoop._deliver: barrier markers are recorded but never checked, and
            # only the frames the step uses are (uses_frame). The frames not checked
            # are counted at the end (the channel's count minus the checked).
            if log_ns > now.log_ns:
                advance(log_ns)
            if frame_msgid(data) == MSGID_TICK:
                agent.marker(data)
                return
            if not uses_frame(data, members, agent.neighbours):
                return
            if frame_sysid(data) not in members:  # a ground station's
                agent.to_gcs(data, log_ns)
            take(data, log_ns, now.tick)

        return consume if publish is None else on_rx_published

    def state_handler(agent: AgentReplayer) -> Handler:
        def on_state(log_ns: int, data: bytes) -> None:
            if log_ns > now.log_ns:
                advance(log_ns)
            agent.state_tick, agent.state = state_of(data)

        return on_state

    def truth_handler(agent: AgentReplayer) -> Handler:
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

    with gcpolicy.stepping():
        dispatch_selected(capture, info, select, None if on_frame is not None else loop.run)
        if not agents:
            build()  # a capture without channels
        # a cut inside the last tick leaves agents without their state: they are not stepped
        step_all()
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
    ``on_chunk``), with the effect of the per-message handlers of :func:`replay_job`.

    The header bytes of every rx frame are read with numpy; a frame is *used* by its
    agent unless it is a barrier marker or :func:`bridge.protocol.uses_frame` says no for
    the agent's current neighbours. Only the used frames and the states are visited in
    Python, in file order; the truth bodies are appended at once (they are only parsed
    at the end). When a step changes an agent's neighbours (a removal), the rest of the
    chunk is sorted again with the new ones.
    """

    def __init__(self, now: _Now) -> None:
        self.now = now
        self.slots: dict[int, tuple[int, AgentReplayer]] = {}
        """channel id -> (kind, agent)"""
        self.handlers: dict[int, Handler] = {}
        """channel id -> its per-message handler (for a chunk with odd log times)"""
        self.agents: list[AgentReplayer] = []
        self._lut = np.full(0, -1, np.int64)
        self._late: set[tuple[int, int]] = set()
        """(code, sender) of the rx markers whose newest one declared its host late."""

    def add(self, channel_id: int, kind: int, agent: AgentReplayer, handler: Handler) -> None:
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
            parsed = states_with_ticks([buf[s:e] for s, e in zip(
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
        v2, sysid, msgid = header_arrays(buf, starts, stops)
        marker = v2 & (msgid == MSGID_TICK)
        # the markers an agent's lagged monitor takes (AgentLoop.consume_and_step): one that
        # declares its host late (a payload longer than the tick), and the next one from
        # that sender (its host on time again); the others change nothing
        late_marker = np.zeros(len(codes), bool)
        lagged_rx = {_RX * n + a for a, agent in enumerate(agents) if agent.lagged is not None}
        if lagged_rx:
            late = self._late
            mk = np.flatnonzero(marker)
            for i, code, sender, start in zip(mk.tolist(), codes[mk].tolist(),
                                               sysid[mk].tolist(), starts[mk].tolist(),
                                               strict=True):
                if code not in lagged_rx:
                    continue
                key = (code, sender)
                if buf[start + 1] > 4:
                    late_marker[i] = True
                    late.add(key)
                elif key in late:
                    late_marker[i] = True
                    late.discard(key)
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
            at = np.flatnonzero((used | moves | is_state | late_marker)[begin:]) + begin
            begin = -1
            for k, log_ns, code, start, stop, si, checked, late in zip(
                at.tolist(), logs[at].tolist(), codes[at].tolist(), starts[at].tolist(),
                stops[at].tolist(), state_index[at].tolist(), used[at].tolist(),
                late_marker[at].tolist(), strict=True
            ):
                if log_ns > now.log_ns:
                    now.advance(log_ns)
                    if any(a.neighbours != h for a, h in zip(agents, heard, strict=True)):
                        begin = k  # a removal: the rest is sorted with the new neighbours
                        break
                if late:  # a marker declaring its host late
                    agents[code].marker(buf[start:stop])
                elif checked:  # an rx frame its agent checks
                    agent = agents[code]
                    frame = buf[start:stop]
                    if frame_sysid(frame) not in agent.members:
                        agent.to_gcs(frame, log_ns)  # a ground station's frame
                    agent.take(frame, log_ns, now.tick)
                elif _STATE * n <= code < _TRUTH * n:
                    agent = agents[code - _STATE * n]
                    agent.state_tick, agent.state = parsed[si]
            if begin < 0:
                return
