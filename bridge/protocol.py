"""The per-tick protocol of one agent, pure: what a tick consumes and produces.

No socket, no clock: the live loop (:class:`bridge.runtime.AgentLoop`) and replay
(:mod:`bridge.replay`) both drive these.

* which frames an agent checks (:func:`uses_frame`), the barrier marker's tick
  (:func:`marker_tick`);
* :class:`InputAssembler`: the newest state per neighbour, reports, accusations, held
  and saturation corrections, collected per tick (:class:`Collected`);
* :class:`LaggedMonitor`: the realtime monitor :data:`REALTIME_MONITOR_LAG` ticks behind the
  control, with the exact effect of held data (docs/design.md, "Held data");
* :func:`outbound_messages`: what an agent broadcasts in a tick;
* the rows of an agent's summary (decisions, alarms, accusations, removals).

The frame header itself is :mod:`bridge.framing`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.config import SwarmConfig, VehicleConfig
from agents.core import MonitorInputs
from agents.errors import CodecError
from agents.events import Accusation
from agents.held import HeldLedger
from bridge import codec
from bridge.dialect.table import MSGID
from bridge.framing import frame_msgid, payload_u32

MSGID_TICK = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_TICK
MSGID_STATE = codec.dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSGID_MONITOR = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_MONITOR
MSGID_HELD = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_HELD
SWARM_WIDE_MSGIDS = frozenset({codec.dialect.MAVLINK_MSG_ID_MAVGUARD_ACCUSATION,
                               codec.dialect.MAVLINK_MSG_ID_MAVGUARD_GRAPH,
                               codec.dialect.MAVLINK_MSG_ID_MAVGUARD_HELD,
                               codec.dialect.MAVLINK_MSG_ID_MAVGUARD_SATURATION})
"""Messages every agent decodes from every sender (the rest only from its neighbours)."""
FANOUT_ALL_MSGIDS = SWARM_WIDE_MSGIDS | {MSGID_TICK}
"""What a sparse fan-out sends to agents that are not neighbours in a tick with swarm-wide
messages: those messages and the tick's marker after them (so the receiver knows the
tick's frames are complete). In a tick without any, non-neighbours get nothing from the
agent: its host's marker (:mod:`bridge.barrier`) tells them it has passed the tick."""
GCS_ONLY_MESSAGES = ("GLOBAL_POSITION_INT", "ATTITUDE", "GPS_RAW_INT", "SYS_STATUS",
                     "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "PARAM_VALUE", "COMMAND_ACK",
                     "AUTOPILOT_VERSION", "MESSAGE_INTERVAL", "MISSION_COUNT",
                     "FILE_TRANSFER_PROTOCOL")
"""Messages an agent sends only for a ground station (:mod:`bridge.gcs`: the telemetry
streams, :data:`bridge.telemetry.STREAMS`, and the answers): the other agents neither
check nor decode them (:func:`uses_frame`). By name, so that an agent without a ground
station does not import the whole dialect (``bridge.dialect.table``)."""
GCS_ONLY_MSGIDS = frozenset(MSGID[name] for name in GCS_ONLY_MESSAGES)
""":data:`GCS_ONLY_MESSAGES` by id."""
MAX_BATCH_BYTES = 32 * 1024
"""Largest transport message the runtime builds from a tick's frames."""


# --------------------------------------------------------------------------- frame peeking


def uses_frame(frame: bytes, members: frozenset[int], neighbours: frozenset[int]) -> bool:
    """Whether an agent checks and decodes this delivered (non-marker) frame.

    The state/report/alert frames of swarm ``members`` that are not
    ``neighbours`` carry nothing the step uses; accusations and graph changes
    (:data:`SWARM_WIDE_MSGIDS`) are used from every sender; what members send only
    for a ground station (:data:`GCS_ONLY_MSGIDS`) from none. Bytes that
    are no v2 header are used (the link counts them as malformed). The live runtime
    and replay share this rule.
    """
    msgid = frame_msgid(frame)
    if msgid < 0:
        return True
    sysid = frame[5]
    if sysid not in members:
        return True
    return (sysid in neighbours and msgid not in GCS_ONLY_MSGIDS) or msgid in SWARM_WIDE_MSGIDS


def marker_tick(frame: bytes) -> int | None:
    """Tick of a MAVGUARD_TICK frame, None for any other frame."""
    return payload_u32(frame) if frame_msgid(frame) == MSGID_TICK else None


# --------------------------------------------------------------------------- input assembly


@dataclass(frozen=True)
class Collected:
    """What :meth:`InputAssembler.collect` hands to ``AgentCore.step`` for one tick.

    Attributes
    ----------
    tick : int
    neighbour_states : {sysid: (n,) float64}
        Newest state of each neighbour consumed by this tick (held if not fresh).
    fresh : {sysid: bool}
        True when that state is the neighbour's tick-``tick`` state.
    neighbour_reports : {sysid: agents.events.Report}
        Newest monitor report of each neighbour.
    accusations : tuple of agents.events.Accusation
        Accusations consumed since the previous collect, sorted (tick, accuser, suspect).
    missing : tuple of int
        Neighbours with no fresh state this tick.
    """

    tick: int
    neighbour_states: Mapping[int, NDArray[np.float64]]
    fresh: Mapping[int, bool]
    neighbour_reports: Mapping[int, Any]
    accusations: tuple[Any, ...]
    missing: tuple[int, ...]


_new = object.__new__
_set = object.__setattr__

MAX_PENDING_CORRECTION_TICKS = 64
"""Ticks of received MAVGUARD_HELD kept ahead of the lagged monitor (a few are real; more
are junk, and the furthest ones are dropped)."""


class PendingDu:
    """Received command differences (``MAVGUARD_HELD`` or ``MAVGUARD_SATURATION``) by tick
    and sender, until the monitor step that takes them: one for a tick already taken is
    late; at most :data:`MAX_PENDING_CORRECTION_TICKS` ticks ahead, the furthest dropped."""

    def __init__(self) -> None:
        self._by_tick: dict[int, dict[int, NDArray[np.float64]]] = {}
        self.done = -1
        """The newest tick taken."""

    def __len__(self) -> int:
        return len(self._by_tick)

    def put(self, tick: int, sysid: int, du: Sequence[float]) -> bool:
        """Keep ``du`` of ``sysid`` for ``tick``; False (not kept) when that tick is taken."""
        if tick <= self.done:
            return False
        by_tick = self._by_tick
        by_tick.setdefault(tick, {})[sysid] = np.array(du)
        if len(by_tick) > MAX_PENDING_CORRECTION_TICKS:  # junk far in the future
            del by_tick[max(by_tick)]
        return True

    def take(self, tick: int) -> dict[int, NDArray[np.float64]]:
        """``du`` per sender for ``tick``; the older ones are dropped, later ones for
        ``tick`` or before are late."""
        self.done = max(self.done, tick)
        by_tick = self._by_tick
        if not by_tick:  # the common case
            return {}
        got = by_tick.pop(tick, {})
        for t in [t for t in by_tick if t < tick]:
            del by_tick[t]
        return got


MAX_SHARED_REPORTS = 1024
"""Reports :data:`_SHARED_REPORTS` holds at most (then it starts again, empty)."""
_SHARED_REPORTS: dict[bytes, Any] = {}
"""Accepted MAVGUARD_MONITOR frame -> its Report (:func:`bridge.codec.report_from_frame`),
shared by the assemblers of one process: each neighbour of a sender gets the same frame,
decoded once for the agents a process hosts (in-process swarms, hosts of several agents).
A Report is frozen and a pure function of the frame's bytes; a frame that fails to decode
is not kept (each receiver counts it)."""
_SHARED_HELD: dict[bytes, Any] = {}
"""``MAVGUARD_HELD`` frame -> its decode (:func:`bridge.codec.held_from_frame`), shared as
:data:`_SHARED_REPORTS` is: a held correction goes to every agent of the swarm, so each
host receives it once per hosted agent, byte for byte the same (at most
:data:`MAX_SHARED_REPORTS` kept, then it starts again, empty)."""


def _held_of(sysid: int, frame: bytes) -> Any:
    """:func:`bridge.codec.held_from_frame` as :meth:`InputAssembler._shared` calls it."""
    return codec.held_from_frame(frame)


class InputAssembler:
    """Pure bookkeeping of what one agent received, tick by tick.

    Feed it decoded messages with the tick they were consumed in (live runtime
    and replay alike); :meth:`collect` returns the step inputs. Nothing here
    reads a clock or depends on arrival timing beyond the ``consumed_tick``
    given, so the same feed gives the same inputs.

    Parameters
    ----------
    agent_id : int
        The receiving agent (its own frames are ignored).
    neighbours : sequence of int, optional
        Default neighbours of :meth:`collect` (the caller passes the current
        ones after a graph change).
    rate_hz : float
        Control rate (maps ``time_boot_ms`` back to ticks).
    axes : int
        2 or 3.
    history : int
        Ticks of stamped states kept per sender (a lagged monitor); 0: newest only.
    report_of : callable, optional
        ``(sender, MAVGUARD_MONITOR message) -> agents.events.Report``; default
        :func:`bridge.codec.report_from_message` (replay passes it memoised).
    """

    def __init__(self, agent_id: int, neighbours: Iterable[int] = (), *, rate_hz: float,
                 axes: int, history: int = 0,
                 report_of: Callable[[int, Any], Any] = codec.report_from_message) -> None:
        self.agent_id = agent_id
        self.report_of = report_of
        """How a MAVGUARD_MONITOR becomes a Report (see ``report_of``; may be replaced)."""
        self.neighbours = tuple(neighbours)
        self.rate_hz = rate_hz
        self.axes = axes
        self.history = history
        """Ticks of states kept per sender for :meth:`state_at` (0: newest only)."""
        self._state: dict[int, tuple[int, NDArray[np.float64]]] = {}
        self._hist: dict[int, dict[int, NDArray[np.float64]]] = {}
        self._held = PendingDu()
        self._late_du: list[int] = []
        self.late_corrections = 0
        """MAVGUARD_HELD and MAVGUARD_SATURATION messages that arrived after their tick had
        been corrected."""
        self._saturated = PendingDu()
        self.bad_content = 0
        """Accepted frames whose fields were out of range (see :meth:`feed`)."""
        self._reports: dict[int, Any] = {}
        self._accusations: list[Any] = []
        self._late_ms: dict[int, int] = {}
        """Sender -> the lateness its newest barrier marker declared (MAVGUARD_TICK.late_ms)."""
        self.statustext: list[tuple[int, int, str]] = []
        """(consumed tick, sender, text) of received STATUSTEXT alerts."""
        self.graph_changes: list[tuple[int, int, int]] = []
        """(consumed tick, sender, removed node) of received MAVGUARD_GRAPH messages."""
        try:
            codec.tick_from_ms(0, rate_hz)  # the rate check, once
            self._rate_ok = True
        except CodecError:
            self._rate_ok = False
        self._takers: dict[str, Callable[[int, Any, int], None]] = {
            "LOCAL_POSITION_NED": self._take_state,
            "MAVGUARD_HELD": self._take_held,
            "MAVGUARD_SATURATION": self._take_saturation,
            "MAVGUARD_MONITOR": self._take_monitor,
            "MAVGUARD_ACCUSATION": self._take_accusation,
            "MAVGUARD_GRAPH": self._take_graph,
            "STATUSTEXT": self._take_statustext,
        }
        """Message type -> what :meth:`feed` does with it (the others are not used)."""
        self._frame_takers: dict[int, Callable[[int, bytes, int], None]] = {
            MSGID_STATE: self._state_frame, MSGID_MONITOR: self._monitor_frame,
            MSGID_HELD: self._held_frame}

    def feed(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        """Take one decoded message from sender ``sysid`` consumed in ``consumed_tick``.

        ``msg`` is a pymavlink message or a :class:`bridge.payload.MessageView` (only
        its fields and ``get_type()`` are read). A message whose fields are out of range
        (an outcome or class that does not exist, more residuals than the message holds:
        a CRC-valid frame from a faulty or hostile sender) is counted in
        ``bad_content`` and ignored, never raised.
        """
        if sysid == self.agent_id or sysid == 0:
            return
        take = self._takers.get(msg.get_type())
        if take is None:
            return  # a message the step does not use
        try:
            take(sysid, msg, consumed_tick)
        except CodecError:
            self.bad_content += 1

    def frame_takers(self) -> Mapping[int, Callable[[int, bytes, int], None]]:
        """``msgid -> take(sysid, frame, consumed_tick)``: :meth:`feed` of one whole frame
        the link accepted (:meth:`bridge.link.Link.accept_whole`), read straight from its
        payload, for the messages an agent takes every tick (state; monitor report with
        the default ``report_of``) and the held-data corrections every agent takes from
        every sender. The same effect as feeding the frame's message."""
        if self.report_of is codec.report_from_message:
            return self._frame_takers
        return {MSGID_STATE: self._state_frame, MSGID_HELD: self._held_frame}

    def _state_frame(self, sysid: int, frame: bytes, consumed_tick: int) -> None:
        if sysid == self.agent_id or sysid == 0:
            return
        try:
            ms, state = codec.state_from_frame(frame, self.axes)
            self._put_state(sysid, ms, state, consumed_tick)
        except CodecError:
            self.bad_content += 1

    def _monitor_frame(self, sysid: int, frame: bytes, consumed_tick: int) -> None:
        if sysid == self.agent_id or sysid == 0:
            return
        report = self._shared(_SHARED_REPORTS, codec.report_from_frame, sysid, frame)
        if report is not None:
            self._put_report(sysid, report)

    def _held_frame(self, sysid: int, frame: bytes, consumed_tick: int) -> None:
        if sysid == self.agent_id or sysid == 0 or not self.history:
            return  # (only a lagged monitor uses them: nothing decoded, as _take_held)
        info = self._shared(_SHARED_HELD, _held_of, sysid, frame)
        if info is not None:
            self._put_held(sysid, info.tick, info.du[:self.axes])

    def _shared(self, memo: dict[bytes, Any], decode: Callable[[int, bytes], Any],
                sysid: int, frame: bytes) -> Any:
        """``decode(sysid, frame)``, kept in the process-wide ``memo`` when the frame is
        its sender's (its bytes the key); None, counted in ``bad_content``, when it fails
        (never kept: each receiver counts it)."""
        shared = sysid == frame[5]  # (the sender of the frame: the memo's key is the frame)
        got = memo.get(frame) if shared else None
        if got is None:
            try:
                got = decode(sysid, frame)
            except CodecError:
                self.bad_content += 1
                return None
            if shared:
                if len(memo) >= MAX_SHARED_REPORTS:
                    memo.clear()
                memo[frame] = got
        return got

    def _take_state(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        self._put_state(sysid, msg.time_boot_ms, codec.state_from_message(msg, self.axes),
                        consumed_tick)

    def _put_state(self, sysid: int, ms: int, state: NDArray[np.float64],
                   consumed_tick: int) -> None:
        if self._rate_ok:  # codec.tick_from_ms without its per-call rate check
            tick = round(ms * self.rate_hz / 1000)
        else:  # a rate tick_from_ms refuses: it raises (counted in bad_content)
            tick = codec.tick_from_ms(ms, self.rate_hz)
        stored = self._state.get(sysid)
        if stored is None or tick >= stored[0]:  # newest by stamp; a tie: the later frame
            self._state[sysid] = (tick, state)
        if self.history:
            hist = self._hist.setdefault(sysid, {})
            hist[tick] = state
            if len(hist) > 2 * self.history:
                # kept: the last ``history`` ticks before the sender's newest stamp or, for
                # a sender ahead of this agent (its host behind the clock, catching up),
                # before this agent's own tick: the ticks its lagged monitor still asks for
                newest = max(hist)
                if 0 <= consumed_tick < newest:
                    newest = consumed_tick
                for old in [t for t in hist if t < newest - self.history]:
                    del hist[old]
                if len(hist) > MAX_HISTORY:  # bounded whatever the stamps (forged ones)
                    for old in sorted(hist)[:len(hist) - MAX_HISTORY]:
                        del hist[old]

    def _take_held(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        if not self.history:  # only a lagged monitor uses them
            return
        info_h = codec.held_from_message(msg, self.axes)
        self._put_held(sysid, info_h.tick, info_h.du)

    def _put_held(self, sysid: int, tick: int, du: tuple[float, ...]) -> None:
        if not self._held.put(tick, sysid, du):
            self.late_corrections += 1
            self._late_du.append(sysid)

    def _take_saturation(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        info_s = codec.saturation_from_message(msg, self.axes)
        if not self._saturated.put(info_s.tick, sysid, info_s.du):
            self.late_corrections += 1
            if self.history:  # a lagged monitor restarts on it (Supervisor uncorrected)
                self._late_du.append(sysid)

    def _take_monitor(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        self._put_report(sysid, self.report_of(sysid, msg))

    def _put_report(self, sysid: int, report: Any) -> None:
        """Keep ``report`` as ``sysid``'s unless a newer one is kept already."""
        stored = self._reports.get(sysid)
        if stored is None or report.tick >= stored.tick:
            self._reports[sysid] = report

    def _take_accusation(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        info = codec.accusation_from_message(msg)
        # the sender is the sysid of the frame (MAVLink has no other identity)
        self._accusations.append(Accusation(accuser=sysid, suspect=info.suspect,
                                            tick=info.tick))

    def _take_graph(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        info_g = codec.graph_from_message(msg)
        self.graph_changes.append((consumed_tick, sysid, info_g.removed))

    def _take_statustext(self, sysid: int, msg: Any, consumed_tick: int) -> None:
        self.statustext.append((consumed_tick, sysid, codec.statustext_from_messages([msg])))

    def add(self, received: Iterable[Any], consumed_tick: int = -1) -> None:
        """Feed ``bridge.link.ReceivedMessage`` items (``.sysid``, ``.msg``)."""
        for rm in received:
            self.feed(rm.sysid, rm.msg, consumed_tick)

    def state_tick(self, sysid: int) -> int | None:
        """Stamp (tick) of the newest state stored for ``sysid``."""
        newest = self._state.get(sysid)
        return None if newest is None else newest[0]

    def state_at(self, sysid: int, tick: int) -> NDArray[np.float64] | None:
        """State of ``sysid`` stamped ``tick`` (needs ``history``), or None."""
        hist = self._hist.get(sysid)
        return None if hist is None else hist.get(tick)

    def take_marker(self, sysid: int, frame: bytes) -> None:
        """Sender ``sysid``'s barrier marker consumed now (one the swarm key signed, with
        signing): the lateness it declares for its host (``MAVGUARD_TICK.late_ms``; a
        marker without it is on time, and ends an earlier declaration)."""
        late_ms = codec.tick_late_ms(frame)
        if late_ms:
            self._late_ms[sysid] = late_ms
        else:
            self._late_ms.pop(sysid, None)

    def behind(self, neighbours: Iterable[int], ticks: int) -> tuple[int, ...]:
        """The ``neighbours`` whose newest marker declared their host at least ``ticks``
        periods late."""
        if not self._late_ms:
            return ()
        limit = ticks * 1000.0 / self.rate_hz
        late = self._late_ms
        return tuple(j for j in sorted(neighbours) if late.get(j, 0) >= limit)

    def states_at(self, tick: int, neighbours: Iterable[int]
                  ) -> tuple[dict[int, NDArray[np.float64]], dict[int, bool]]:
        """The neighbours' states stamped ``tick`` (fresh) or, where that one never came,
        the newest older one (not fresh); see :class:`agents.core.MonitorInputs`."""
        states: dict[int, NDArray[np.float64]] = {}
        fresh: dict[int, bool] = {}
        for j in sorted(neighbours):
            hist = self._hist.get(j, {})
            value = hist.get(tick)
            fresh[j] = value is not None
            if value is None:
                older = [t for t in hist if t < tick]
                if older:
                    value = hist[max(older)]
            if value is not None:
                states[j] = value
        return states, fresh

    def corrections(self, tick: int) -> tuple[dict[int, NDArray[np.float64]], tuple[int, ...]]:
        """``du`` per sender for tick ``tick`` (MAVGUARD_HELD), and the senders whose
        ``du`` came too late since the last call; later ones for ``tick`` or before count
        as late."""
        got = self._held.take(tick)
        late = tuple(sorted(set(self._late_du)))
        self._late_du = []
        return got, late

    def saturation(self, tick: int) -> dict[int, NDArray[np.float64]]:
        """``du`` per sender for tick ``tick`` (MAVGUARD_SATURATION; lockstep and lagged
        monitors alike: the step of tick ``tick + 1`` asks); later ones for ``tick`` or
        before count as late (:meth:`corrections`)."""
        return self._saturated.take(tick)

    def collect(self, tick: int, neighbours: Iterable[int] | None = None) -> Collected:
        """Step inputs of ``tick`` for the current ``neighbours``; drains the accusations."""
        if neighbours is None:
            neighbours = self.neighbours
        states: dict[int, NDArray[np.float64]] = {}
        fresh: dict[int, bool] = {}
        missing: list[int] = []
        reports: dict[int, Any] = {}
        newest_state, newest_report = self._state.get, self._reports.get
        for j in sorted(neighbours):
            newest = newest_state(j)
            if newest is None:
                fresh[j] = False
                missing.append(j)
            else:
                states[j] = newest[1]
                is_fresh = fresh[j] = newest[0] == tick
                if not is_fresh:
                    missing.append(j)
            report = newest_report(j)
            if report is not None:
                reports[j] = report
        if self._accusations:
            accusations = tuple(sorted(self._accusations,
                                       key=lambda a: (a.tick, a.accuser, a.suspect)))
            self._accusations = []
        else:
            accusations = ()
        # Collected(...) without the frozen dataclass's per-field object.__setattr__
        got = _new(Collected)
        _set(got, "__dict__", {"tick": tick, "neighbour_states": states, "fresh": fresh,
                               "neighbour_reports": reports, "accusations": accusations,
                               "missing": tuple(missing)})
        return got


# --------------------------------------------------------------------------- monitor lag

REALTIME_MONITOR_LAG = 6
"""Ticks a realtime agent's monitor runs behind its control (docs/design.md, "Held data").
A neighbour's tick-m state is monitored if it comes by tick ``m + lag`` (~6.75 periods
late). Measured on the 2-core VM, realtime state-to-neighbour latency has p99 45-70 ms
(2-3.5 periods) and the held inputs are that tail, so a shorter lag leaves many holds
uncorrected. Decisions keep the time of the data they are about; removal reaches the
control ``lag`` ticks later."""
HELD_MARGIN = 2
"""Ticks a ``MAVGUARD_HELD`` may itself come late: an agent corrects a hold of tick t only
if the late states are in by tick ``t + lag - margin``, so that its ``MAVGUARD_HELD``
(sent the tick after) reaches every monitor before it processes tick t+1 (at
``t + 1 + lag``) even ``margin`` ticks late."""


def monitor_lag_for(clock: str) -> int:
    """The monitor lag of a clock by name: :data:`REALTIME_MONITOR_LAG` or 0 (lockstep)."""
    return REALTIME_MONITOR_LAG if clock == "realtime" else 0


HISTORY_BEYOND_LAG = 3
"""Ticks of stamped states an assembler keeps beyond the monitor lag (a lagged monitor
asks for tick ``k - lag``, its ledger for the held ticks since)."""


MAX_HISTORY = 512
"""Most stamped states an assembler keeps per sender (ahead of its own tick: a host
10 s behind at 50 Hz)."""


def monitor_inputs(agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig, rate_hz: float,
                   lag: int) -> tuple[InputAssembler, LaggedMonitor | None]:
    """The input side of one agent's step for a monitor lag (0: lockstep, no
    :class:`LaggedMonitor`); the live runtime and replay build theirs here."""
    assembler = InputAssembler(agent_id, rate_hz=rate_hz, axes=swarm.axes,
                               history=lag + HISTORY_BEYOND_LAG if lag else 0)
    return assembler, (LaggedMonitor(agent_id, swarm, vehicle, lag) if lag else None)


class LaggedMonitor:
    """The lagged monitor inputs of one agent, shared by the runtime and replay.

    At tick ``k`` the control steps on the newest data (``InputAssembler.collect``), and
    the supervisor on the data of tick ``m = k - lag``: the neighbours' states stamped
    ``m`` (late ones included), the reports and accusations consumed by now, and the
    ``du`` corrections of tick ``m - 1`` (others' ``MAVGUARD_HELD`` and its own,
    :class:`agents.held.HeldLedger`). The agent's own ticks controlled on held data are
    resolved as soon as the late states come in; :meth:`inputs` returns them for the
    next broadcast.
    """

    def __init__(self, agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig,
                 lag: int, margin: int = HELD_MARGIN) -> None:
        if lag < 1:
            raise ValueError(f"monitor lag must be >= 1, got {lag}")
        self.agent_id = agent_id
        self.lag = lag
        self.margin = max(1, min(margin, lag))
        self._uncorrected: dict[int, tuple[int, ...]] = {}
        self.ledger = HeldLedger(agent_id, swarm, vehicle)
        self._believed: dict[int, NDArray[np.float64]] = {}
        self.missing = 0
        """Neighbour states that never came within the lag (monitored as missing)."""
        self.corrected = 0
        """``du`` corrections applied (own and received)."""
        self.uncorrected = 0
        """Own ticks controlled on held data that could not be corrected in time."""

    def inputs(self, tick: int, got: Collected, assembler: InputAssembler,
               neighbours: Iterable[int]) -> tuple[MonitorInputs | None,
                                                   list[tuple[int, NDArray[np.float64]]]]:
        """Monitor inputs of data tick ``tick - lag`` (None before the first) and the own
        ``(tick, du)`` newly resolved, to broadcast."""
        m = tick - self.lag
        # a hold of tick t is corrected if resolved by t + lag - margin (HELD_MARGIN)
        expired = self.ledger.expire(m + self.margin, assembler.state_at)
        self.uncorrected += len(expired)
        self._uncorrected.update(expired)
        resolved = self.ledger.resolve(assembler.state_at)
        if m < 0:
            return None, resolved
        own = self._believed.pop(m, None)
        if own is None:  # nothing recorded for that tick (a replay cut): nothing to step
            return None, resolved
        states, fresh = assembler.states_at(m, neighbours)
        self.missing += sum(1 for v in fresh.values() if not v)
        saturation = assembler.saturation(m - 1)
        corrections, late = assembler.corrections(m - 1)
        du = self.ledger.take(m - 1)
        if du is not None:
            corrections[self.agent_id] = du
        self.corrected += len(corrections)
        # a neighbour whose host is behind by more than the corrections' margin: its late
        # states are the machine's, not a jammed radio (MAVGUARD_TICK.late_ms)
        behind = assembler.behind(neighbours, self.lag - self.margin)
        mon = MonitorInputs(tick=m, own_state=own, neighbour_states=states, fresh=fresh,
                            neighbour_reports=got.neighbour_reports,
                            accusations=got.accusations, corrections=corrections,
                            uncorrected=late, held=self._uncorrected.pop(m, ()),
                            saturation=saturation, behind=behind)
        for t in [t for t in self._uncorrected if t < m]:
            del self._uncorrected[t]
        return mon, resolved

    def controlled(self, tick: int, believed: NDArray[np.float64], got: Collected,
                   neighbours: Iterable[int], removed: bool) -> None:
        """Note tick ``tick``'s control (after its supervisor step: ``neighbours`` and
        ``removed`` as the control law saw them)."""
        for t in [t for t in self._believed if t <= tick - self.lag]:
            del self._believed[t]
        self._believed[tick] = np.array(believed, dtype=float)
        if not removed:
            self.ledger.controlled(tick, believed, got.neighbour_states, got.fresh, neighbours)


# --------------------------------------------------------------------------- outbound messages


def outbound_messages(agent_id: int, tick: int, believed: NDArray[np.floating], axes: int,
                      rate_hz: int, last: Any | None, removed_count: int = 0,
                      held: Sequence[tuple[int, NDArray[np.floating]]] = (),
                      system_status: int = codec.dialect.MAV_STATE_ACTIVE,
                      saturation: tuple[int, NDArray[np.floating]] | None = None) -> list[Any]:
    """The messages of tick ``tick`` (protocol step 1), in sending order.

    Parameters
    ----------
    believed : (2 * axes,)
        Own believed state of tick ``tick``.
    last : agents.events.SupervisorOutput or None
        Monitor output of tick ``tick - 1`` (None at tick 0 or with the monitor off).
    removed_count : int
        Nodes removed from the graph so far (MAVGUARD_GRAPH.count).
    held : sequence of (tick, du (axes,))
        Own ticks controlled on held data whose ``du`` became known since the last
        broadcast (MAVGUARD_HELD, :class:`LaggedMonitor`).
    system_status : int
        ``HEARTBEAT.system_status`` (:func:`bridge.codec.system_status`).
    saturation : (tick, du (axes,)) or None
        Own command of the previous tick limited by ``max_accel``: applied minus computed
        (MAVGUARD_SATURATION, :meth:`agents.core.AgentCore.saturation_of`); None when it
        did not saturate (no frame: the frames of a run without saturation are unchanged).
    """
    msgs: list[Any] = [codec.state_packed(believed, axes, tick, rate_hz)]
    for held_tick, du in held:
        msgs.append(codec.held_message(held_tick, [float(v) for v in du]))
    if saturation is not None:
        msgs.append(codec.saturation_message(saturation[0], [float(v) for v in saturation[1]]))
    if last is not None:
        rep = last.report
        residuals = [(r.suspect, r.statistic, r.threshold) for r in rep.residuals]
        outcome, candidate = codec.report_wire(rep)
        msgs.append(codec.monitor_packed(rep.tick, outcome, candidate or 0,
                                         bool(rep.ready), residuals[: codec.MAX_SUSPECTS]))
        if last.accusation is not None:
            a = last.accusation
            cls = last.decision.cls if last.decision is not None else "unknown"
            msgs.append(codec.accusation_message(a.tick, a.accuser, a.suspect, cls))
        if last.graph_change is not None:
            g = last.graph_change
            msgs.append(codec.graph_message(g.tick, g.removed_node, removed_count))
        for text in _alerts(agent_id, last):
            msgs.extend(codec.statustext_messages(text))
    if tick % rate_hz == 0:
        msgs.append(codec.heartbeat_message(system_status))
    return msgs


def _alerts(agent_id: int, out: Any) -> list[str]:
    texts = []
    if out.decision is not None:
        d = out.decision
        texts.append(f"UAV-{agent_id}: attack isolated at UAV-{d.suspect} ({d.cls})")
    if out.alarm is not None:
        texts.append(f"UAV-{agent_id}: attack detected ({out.alarm.kind})")
    if out.graph_change is not None:
        texts.append(f"UAV-{agent_id}: removed UAV-{out.graph_change.removed_node}")
    return texts


# --------------------------------------------------------------------------- summary rows


def decision_row(observer: int, d: Any, rate_hz: int) -> dict[str, Any]:
    """Summary row of an ``agents.events.Decision`` (live summary and replay alike)."""
    return {"observer": observer, "suspect": int(d.suspect), "tick": int(d.tick),
            "t_s": d.tick / rate_hz, "class": d.cls}


def alarm_row(observer: int, a: Any, rate_hz: int) -> dict[str, Any]:
    """Summary row of an alarm."""
    return {"observer": observer, "tick": int(a.tick), "t_s": a.tick / rate_hz, "kind": a.kind}


def accusation_row(ac: Any, rate_hz: int) -> dict[str, Any]:
    """Summary row of an ``agents.events.Accusation``."""
    return {"accuser": int(ac.accuser), "suspect": int(ac.suspect), "tick": int(ac.tick),
            "t_s": ac.tick / rate_hz}


def removal_row(observer: int, g: Any, rate_hz: int) -> dict[str, Any]:
    """Summary row of a graph change (one removed node)."""
    return {"observer": observer, "node": int(g.removed_node), "tick": int(g.tick),
            "t_s": g.tick / rate_hz}
