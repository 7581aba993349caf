"""Command, mission and FTP answers of one agent to a ground station (sans-IO).

``COMMAND_LONG`` and ``COMMAND_INT`` are answered with ``COMMAND_ACK`` (addressed to
the sender). Supported commands:

==========================================  =============================================
command                                     answer
==========================================  =============================================
``MAV_CMD_REQUEST_MESSAGE`` (512)           ACCEPTED, then the message: AUTOPILOT_VERSION
                                            or a telemetry stream (``bridge.telemetry``);
                                            DENIED for another message id
``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES``  ACCEPTED, then AUTOPILOT_VERSION
``MAV_CMD_SET_MESSAGE_INTERVAL`` (511)      ACCEPTED (a telemetry stream's interval set)
                                            or DENIED (no such stream, bad interval)
``MAV_CMD_GET_MESSAGE_INTERVAL`` (510)      ACCEPTED, then MESSAGE_INTERVAL (0: not sent)
``MAV_CMD_REQUEST_PROTOCOL_VERSION`` (519)  ACCEPTED, then PROTOCOL_VERSION (MAVLink 2.0;
                                            id 300, in our dialect as the standard
                                            defines it: pymavlink 2.4.50's common.xml
                                            lacks it); also for REQUEST_MESSAGE(300)
anything else                               UNSUPPORTED
==========================================  =============================================

``AUTOPILOT_VERSION`` carries a ``uid`` unique per agent and run (:func:`vehicle_uid`:
SHA-256 of the run id and the agent id), so a ground station tells apart two runs'
vehicles of the same sysid. ``MISSION_REQUEST_LIST`` is answered with ``MISSION_COUNT``
0 (no mission), any ``FILE_TRANSFER_PROTOCOL`` request with a NAK ``UnknownCommand``
(no FTP server; clients fall back to the parameter protocol and stop retrying).
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from typing import Any

from bridge.dialect import mavguard as dialect
from bridge.telemetry import Telemetry

CAPABILITIES = (dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | dialect.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | dialect.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | dialect.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | dialect.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
"""What ``AUTOPILOT_VERSION.capabilities`` announces (no FTP, no mission upload)."""

ACCEPTED = int(dialect.MAV_RESULT_ACCEPTED)
DENIED = int(dialect.MAV_RESULT_DENIED)
UNSUPPORTED = int(dialect.MAV_RESULT_UNSUPPORTED)

MSGID_AUTOPILOT_VERSION = dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSGID_PROTOCOL_VERSION = dialect.MAVLINK_MSG_ID_PROTOCOL_VERSION
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_HEADER = struct.Struct("<HBBBBBBI")
"""seq, session, opcode, size, req_opcode, burst_complete, padding, offset."""
FTP_PAYLOAD_LEN = 251


def protocol_version() -> Any:
    """``PROTOCOL_VERSION``: MAVLink 2.0 only (no spec or library hash to give)."""
    return dialect.MAVLink_protocol_version_message(200, 200, 200, [0] * 8, [0] * 8)


def vehicle_uid(run_id: str, agent_id: int) -> int:
    """``AUTOPILOT_VERSION.uid`` of agent ``agent_id`` in run ``run_id``: the first 8
    bytes of SHA-256 of both (never 0, which means "no uid")."""
    digest = hashlib.sha256(f"mavguard:{run_id}:{agent_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") or 1


def software_version(version: str) -> int:
    """``flight_sw_version`` of a ``MAJOR.MINOR.PATCH`` string: one byte each, then 255
    (FIRMWARE_VERSION_TYPE_OFFICIAL); unparsable parts count 0."""
    parts = (version.split("+", 1)[0].split(".") + ["0", "0", "0"])[:3]
    nums = [int(p) if p.isdigit() else 0 for p in parts]
    return ((nums[0] & 0xFF) << 24 | (nums[1] & 0xFF) << 16 | (nums[2] & 0xFF) << 8
            | dialect.FIRMWARE_VERSION_TYPE_OFFICIAL)


@dataclass(frozen=True)
class Command:
    """A ``COMMAND_LONG`` or ``COMMAND_INT`` as this service reads it."""

    command: int
    param1: float
    param2: float
    sysid: int
    compid: int

    @classmethod
    def of(cls, msg: Any) -> Command:
        return cls(int(msg.command), float(msg.param1), float(msg.param2),
                   msg.get_srcSystem(), msg.get_srcComponent())


class CommandService:
    """Answers of one agent to commands, mission list requests and FTP requests.

    Parameters
    ----------
    agent_id : int
    telemetry : bridge.telemetry.Telemetry
        The agent's streams (requested messages, intervals).
    uid : int
        ``AUTOPILOT_VERSION.uid`` (:func:`vehicle_uid`).
    version : str
        The software version (``flight_sw_version``).
    """

    def __init__(self, agent_id: int, telemetry: Telemetry, uid: int,
                 version: str = "0.0.0") -> None:
        self.agent_id = agent_id
        self.telemetry = telemetry
        self.uid = uid
        self.sw_version = software_version(version)

    def autopilot_version(self) -> Any:
        uid2 = hashlib.sha256(self.uid.to_bytes(8, "little")).digest()[:18]
        return dialect.MAVLink_autopilot_version_message(
            CAPABILITIES, self.sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
            self.uid, list(uid2))

    @staticmethod
    def ack(cmd: Command, result: int) -> Any:
        """``COMMAND_ACK`` of ``cmd`` with ``result``, addressed to its sender."""
        return dialect.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.sysid,
                                                   cmd.compid)

    def command(self, cmd: Command) -> list[Any]:
        """The answer to an obeyed command: its ``COMMAND_ACK`` and what it asked for."""
        c = cmd.command
        if c == dialect.MAV_CMD_REQUEST_MESSAGE:
            msgid = int(cmd.param1)
            if msgid == MSGID_AUTOPILOT_VERSION:
                return [self.ack(cmd, ACCEPTED), self.autopilot_version()]
            if msgid == MSGID_PROTOCOL_VERSION:
                return [self.ack(cmd, ACCEPTED), protocol_version()]
            msg = self.telemetry.message_now(msgid) if msgid == cmd.param1 else None
            if msg is None:
                return [self.ack(cmd, DENIED)]
            return [self.ack(cmd, ACCEPTED), msg]
        if c == dialect.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return [self.ack(cmd, ACCEPTED), protocol_version()]
        if c == dialect.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [self.ack(cmd, ACCEPTED), self.autopilot_version()]
        if c == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            msgid = int(cmd.param1)
            done = msgid == cmd.param1 and self.telemetry.set_interval(msgid, cmd.param2)
            return [self.ack(cmd, ACCEPTED if done else DENIED)]
        if c == dialect.MAV_CMD_GET_MESSAGE_INTERVAL:
            msgid = int(cmd.param1)
            ticks = self.telemetry.interval.get(msgid) if msgid == cmd.param1 else None
            if ticks is None:
                return [self.ack(cmd, DENIED)]
            interval_us = round(ticks * 1e6 / self.telemetry.rate_hz) if ticks else -1
            return [self.ack(cmd, ACCEPTED),
                    dialect.MAVLink_message_interval_message(msgid, interval_us)]
        return [self.ack(cmd, UNSUPPORTED)]

    @staticmethod
    def mission_count(msg: Any) -> Any:
        """``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT`` 0 of the same mission type."""
        return dialect.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0,
            int(getattr(msg, "mission_type", 0)))

    @staticmethod
    def ftp_nak(msg: Any) -> Any:
        """A ``FILE_TRANSFER_PROTOCOL`` request -> NAK ``UnknownCommand`` (sequence + 1,
        same session, ``req_opcode`` the request's opcode)."""
        payload = bytes(msg.payload)[:_FTP_HEADER.size].ljust(_FTP_HEADER.size, b"\0")
        seq, session, opcode, _, _, _, _, offset = _FTP_HEADER.unpack(payload)
        head = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_OP_NAK, 1, opcode, 0, 0,
                                offset)
        body = (head + bytes([FTP_ERR_UNKNOWN_COMMAND])).ljust(FTP_PAYLOAD_LEN, b"\0")
        return dialect.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(body))
