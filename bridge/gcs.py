"""One agent's ground-station services: telemetry, parameters, commands (sans-IO).

:class:`GcsServices` puts :mod:`bridge.telemetry`, :mod:`bridge.params` and
:mod:`bridge.commands` behind two calls for the agent loop: :meth:`~GcsServices.receive_frame`
(or :meth:`~GcsServices.handle` for a decoded message) takes what a ground station
sent, :meth:`~GcsServices.outbound` gives the tick's telemetry and the queued answers
for the next broadcast. Accepted parameter writes wait in :meth:`~GcsServices.drain_writes`
for the runtime to apply (:func:`bridge.params.apply_write`) and record.

Authority. With signing on (``signing_required``), a ``PARAM_SET`` or a command is obeyed
only when its frame carried a valid, fresh signature of the swarm key
(:class:`bridge.signing.Verifier`: a replayed frame's timestamp is stale); any other one
(unsigned, badly signed, replayed) is counted in ``refused_unsigned``, answered as
refused (``PARAM_VALUE`` with the current value and a ``STATUSTEXT``; ``COMMAND_ACK``
``MAV_RESULT_DENIED``) and changes nothing. Parameter reads (list and read) need the
signature too: an unsigned one is counted in ``refused_unsigned`` and not answered (the
swarm's tunables are its business; ``mavguard audit`` checks that a hostile request gets
no answer). The mission list and FTP are answered either way (empty and NAK: they only
stop a client's retries). Without signing, the first write or command is preceded by one
``STATUSTEXT`` saying that commands are open.

Addressing: a message whose ``target_system`` is neither 0 nor this agent, or whose
``target_component`` is neither 0 nor its component (1), is not for it (``ignored``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.errors import CodecError
from bridge import codec
from bridge.commands import DENIED, Command, CommandService, vehicle_uid
from bridge.dialect import mavguard as dialect
from bridge.params import ParamTable, ParamWrite, agent_params, name_of
from bridge.signing import Verdict, Verifier
from bridge.telemetry import GeoPoint, Telemetry

MAX_PENDING = 512
"""Answers queued for the next broadcast at most (a flood of requests is cut here and
counted in ``dropped``)."""


@dataclass
class GcsCounters:
    """What the services did with ground-station frames."""

    frames: int = 0
    """Frames handed to :meth:`GcsServices.receive_frame`."""
    undecodable: int = 0
    handled: int = 0
    ignored: int = 0
    """Messages not addressed to this agent, or of a type it does not serve."""
    refused_unsigned: int = 0
    refused_values: int = 0
    writes: int = 0
    dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class GcsServices:
    """The ground-station side of one agent (module docstring).

    Parameters
    ----------
    agent_id : int
    telemetry : Telemetry
    params : ParamTable
    commands : CommandService
    signing_key : bytes, optional
        The swarm key when the scenario signs (writes then need a valid signature).
    compid : int
        This agent's component id.
    """

    def __init__(self, agent_id: int, telemetry: Telemetry, params: ParamTable,
                 commands: CommandService, *, signing_key: bytes | None = None,
                 compid: int = 1) -> None:
        self.agent_id = agent_id
        self.compid = compid
        self.telemetry = telemetry
        self.params = params
        self.commands = commands
        self.signing_required = signing_key is not None
        self._verifier = Verifier(signing_key) if signing_key is not None else None
        self.counters = GcsCounters()
        self._pending: list[Any] = []
        self._writes: list[ParamWrite] = []
        self._open_said = False
        self._text_id = 0
        self._handlers = {
            "PARAM_REQUEST_LIST": self._param_list,
            "PARAM_REQUEST_READ": self._param_read,
            "PARAM_SET": self._param_set,
            "COMMAND_LONG": self._command,
            "COMMAND_INT": self._command,
            "MISSION_REQUEST_LIST": self._mission_list,
            "FILE_TRANSFER_PROTOCOL": self._ftp,
        }

    @classmethod
    def for_agent(cls, plan: Any, run_id: str, version: str = "0.0.0") -> GcsServices:
        """The services of a ``bridge.runtime.AgentPlan`` (duck-typed: ``agent_id``,
        ``swarm``, ``vehicle``, ``monitor``, ``signing``, ``rate_hz``) in run ``run_id``."""
        me = plan.agent_id
        telemetry = Telemetry(me, plan.rate_hz, plan.swarm.axes, GeoPoint(*plan.swarm.origin),
                              plan.vehicle.sensor_noise_m)
        params = ParamTable(me, agent_params(me, plan.swarm, plan.vehicle, plan.monitor,
                                             plan.signing, plan.rate_hz))
        commands = CommandService(me, telemetry, vehicle_uid(run_id, me), version)
        key = plan.signing.key if plan.signing.enabled else None
        return cls(me, telemetry, params, commands, signing_key=key)

    # -- in
    def receive_frame(self, frame: bytes, t_ns: int) -> None:
        """Take one frame a ground station sent (its signature checked when signing is
        on); never raises: an undecodable frame is counted."""
        self.counters.frames += 1
        try:
            msg = codec.decode_frame(frame)
        except CodecError:
            self.counters.undecodable += 1
            return
        signed = (self._verifier is not None
                  and self._verifier.verify(bytes(frame), t_ns) is Verdict.OK)
        self.handle(msg, signed, t_ns)

    def handle(self, msg: Any, signed: bool, t_ns: int) -> None:
        """Take one decoded message; ``signed``: its signature was verified with the
        swarm key. Answers are queued for :meth:`outbound`."""
        handler = self._handlers.get(msg.get_type())
        if handler is None or not self._addressed(msg):
            self.counters.ignored += 1
            return
        self.counters.handled += 1
        handler(msg, signed, t_ns)

    def _addressed(self, msg: Any) -> bool:
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return system in (0, self.agent_id) and component in (0, self.compid)

    # -- out
    def outbound(self, tick: int, t_ns: int, believed: NDArray[np.floating]) -> list[Any]:
        """Tick ``tick``'s telemetry (:meth:`Telemetry.messages`) and every queued answer.
        SYS_STATUS reads the link's counters through ``telemetry.link_counts``."""
        out = self.telemetry.messages(tick, t_ns, believed)
        if self._pending:
            out.extend(self._pending)
            self._pending = []
        return out

    def drain_writes(self) -> list[ParamWrite]:
        """Accepted parameter writes since the last call, in arrival order."""
        out, self._writes = self._writes, []
        return out

    def _queue(self, msgs: Sequence[Any]) -> None:
        room = MAX_PENDING - len(self._pending)
        if len(msgs) > room:
            self.counters.dropped += len(msgs) - max(room, 0)
            msgs = msgs[:max(room, 0)]
        self._pending.extend(msgs)

    def _say(self, text: str, severity: int = dialect.MAV_SEVERITY_WARNING) -> None:
        text = f"UAV-{self.agent_id}: {text}"
        self._text_id = self._text_id % 0xFFFF + 1
        self._queue(codec.statustext_messages(text, severity, self._text_id))

    def _authorised(self, signed: bool) -> bool:
        """Whether a write or command may be obeyed (and the one-time open notice)."""
        if self.signing_required:
            if not signed:
                self.counters.refused_unsigned += 1
                return False
            return True
        if not self._open_said:
            self._open_said = True
            self._say("commands are open: the swarm does not sign",
                      dialect.MAV_SEVERITY_NOTICE)
        return True

    def _readable(self, signed: bool) -> bool:
        """Whether a parameter read may be answered (with signing on: signed only)."""
        if self.signing_required and not signed:
            self.counters.refused_unsigned += 1
            return False
        return True

    # -- parameter microservice
    def _param_list(self, msg: Any, signed: bool, t_ns: int) -> None:
        if self._readable(signed):
            self._queue(self.params.all_messages())

    def _param_read(self, msg: Any, signed: bool, t_ns: int) -> None:
        if not self._readable(signed):
            return
        answer, reason = self.params.read(name_of(msg.param_id), int(msg.param_index))
        self._queue(answer)
        if reason is not None:
            self._say(reason)

    def _param_set(self, msg: Any, signed: bool, t_ns: int) -> None:
        name = name_of(msg.param_id)
        index = self.params.index_of(name)
        if not self._authorised(signed):
            if index is not None:
                self._queue([self.params.value_message(index)])
            self._say(f"{name} not set: unsigned write (the swarm signs)")
            return
        value = float(msg.param_value)
        reason = self.params.check(name, value)
        if reason is not None:
            self.counters.refused_values += 1
            if index is not None:
                self._queue([self.params.value_message(index)])
            self._say(reason)
            return
        assert index is not None  # check() refuses unknown names
        old = self.params.set(name, value)
        self.counters.writes += 1
        self._writes.append(ParamWrite(name, old, self.params.value(name), t_ns,
                                       msg.get_srcSystem(), msg.get_srcComponent(), signed))
        self._queue([self.params.value_message(index)])

    # -- commands, mission, FTP
    def _command(self, msg: Any, signed: bool, t_ns: int) -> None:
        cmd = Command.of(msg)
        if not self._authorised(signed):
            self._queue([CommandService.ack(cmd, DENIED)])
            return
        self._queue(self.commands.command(cmd))

    def _mission_list(self, msg: Any, signed: bool, t_ns: int) -> None:
        self._queue([CommandService.mission_count(msg)])

    def _ftp(self, msg: Any, signed: bool, t_ns: int) -> None:
        self._queue([CommandService.ftp_nak(msg)])
