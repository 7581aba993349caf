"""Commands, mission list and FTP answers (bridge.commands, bridge.gcs) to a pymavlink
station."""

from __future__ import annotations

import struct

import pytest

from bridge.commands import CAPABILITIES, vehicle_uid
from bridge.dialect import mavguard as dialect
from tests.gcs_station import GCS_COMPID, GCS_SYSID, Station, plan_of, texts

ACK = ("COMMAND_ACK",)


def _long(st: Station, command: int, *params: float, target: int = 1) -> object:
    p = list(params) + [0.0] * (7 - len(params))
    return st.mav.command_long_encode(target, 1, command, 0, *p)


def test_request_autopilot_version():
    st = Station(plan_of(agent_id=4), run_id="run-a")
    got = st.ask(_long(st, dialect.MAV_CMD_REQUEST_MESSAGE,
                       dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=4))
    types = [m.get_type() for m in got if m.get_type() != "STATUSTEXT"]
    assert types == ["COMMAND_ACK", "AUTOPILOT_VERSION"]  # the ack first
    ack, version = (m for m in got if m.get_type() != "STATUSTEXT")
    assert ack.command == dialect.MAV_CMD_REQUEST_MESSAGE
    assert ack.result == dialect.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (GCS_SYSID, GCS_COMPID)
    assert version.uid == vehicle_uid("run-a", 4) != 0
    assert version.capabilities == CAPABILITIES
    assert version.capabilities & dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.flight_sw_version == (0 << 24 | 1 << 16 | 0 << 8 | 255)


def test_uid_differs_per_agent_and_per_run():
    uids = {vehicle_uid(run, agent) for run in ("r1", "r2") for agent in range(1, 7)}
    assert len(uids) == 12 and 0 not in uids
    assert vehicle_uid("r1", 3) == vehicle_uid("r1", 3)


def test_autopilot_capabilities_command_and_a_telemetry_message_by_command_int():
    st = Station(plan_of())
    got = st.ask(_long(st, dialect.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0),
                 ("COMMAND_ACK", "AUTOPILOT_VERSION"))
    assert [m.get_type() for m in got] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    st.step()  # tick 1: no position stream due, so only the requested one comes
    req = st.mav.command_int_encode(1, 1, 0, dialect.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                    float(dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
                                    0, 0, 0, 0, 0, 0)
    got = st.ask(req, ("COMMAND_ACK", "GLOBAL_POSITION_INT"))
    assert [m.get_type() for m in got] == ["COMMAND_ACK", "GLOBAL_POSITION_INT"]
    assert got[0].result == dialect.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize(("command", "params", "result"), [
    (dialect.MAV_CMD_NAV_TAKEOFF, (), dialect.MAV_RESULT_UNSUPPORTED),
    (dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), dialect.MAV_RESULT_UNSUPPORTED),
    (dialect.MAV_CMD_REQUEST_MESSAGE, (999.0,), dialect.MAV_RESULT_DENIED),
    (dialect.MAV_CMD_SET_MESSAGE_INTERVAL, (0.0, 1e6), dialect.MAV_RESULT_DENIED),
])
def test_unsupported_and_refused_commands(command, params, result):
    st = Station(plan_of())
    got = st.ask(_long(st, command, *params), ACK)
    assert [(m.command, m.result) for m in got] == [(command, result)]


@pytest.mark.parametrize(("command", "params"), [
    (dialect.MAV_CMD_REQUEST_PROTOCOL_VERSION, (1.0,)),
    (dialect.MAV_CMD_REQUEST_MESSAGE, (300.0,)),
])
def test_protocol_version_is_mavlink_2(command, params):
    from bridge.dialect import mavguard

    st = Station(plan_of())
    # PROTOCOL_VERSION is in the MAVLink standard but not in pymavlink 2.4.50's common.xml:
    # a station that knows it (ours; MAVProxy's ardupilotmega) reads the answer
    st.mav = mavguard.MAVLink(None, 255, 190)
    got = st.ask(_long(st, command, *params), ("COMMAND_ACK", "PROTOCOL_VERSION"))
    assert [m.get_type() for m in got] == ["COMMAND_ACK", "PROTOCOL_VERSION"]
    assert got[0].result == dialect.MAV_RESULT_ACCEPTED
    assert (got[1].version, got[1].min_version, got[1].max_version) == (200, 200, 200)


def test_message_interval_set_and_get():
    st = Station(plan_of())
    pos = dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    (ack,) = st.ask(_long(st, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, pos, 40_000.0), ACK)
    assert ack.result == dialect.MAV_RESULT_ACCEPTED
    got = st.ask(_long(st, dialect.MAV_CMD_GET_MESSAGE_INTERVAL, pos),
                 ("COMMAND_ACK", "MESSAGE_INTERVAL"))
    assert got[1].message_id == pos and got[1].interval_us == 40_000
    count = sum(m.get_type() == "GLOBAL_POSITION_INT" for _ in range(50) for m in st.step())
    assert count == 25  # 25 Hz


def test_mission_list_is_empty():
    st = Station(plan_of())
    got = st.ask(st.mav.mission_request_list_encode(1, 1, dialect.MAV_MISSION_TYPE_FENCE))
    assert [m.get_type() for m in got] == ["MISSION_COUNT"]
    assert (got[0].count, got[0].mission_type) == (0, dialect.MAV_MISSION_TYPE_FENCE)
    assert (got[0].target_system, got[0].target_component) == (GCS_SYSID, GCS_COMPID)


def test_ftp_request_gets_a_nak():
    st = Station(plan_of())
    path = b"@PARAM/param.pck"
    head = struct.pack("<HBBBBBBI", 41, 0, 4, len(path), 0, 0, 0, 0)  # OpenFileRO, seq 41
    payload = list((head + path).ljust(251, b"\0"))
    got = st.ask(st.mav.file_transfer_protocol_encode(0, 1, 1, payload))
    assert [m.get_type() for m in got] == ["FILE_TRANSFER_PROTOCOL"]
    raw = bytes(got[0].payload)
    seq, session, opcode, size, req_opcode, *_ = struct.unpack("<HBBBBBBI", raw[:12])
    assert (seq, opcode, size, req_opcode, raw[12]) == (42, 129, 1, 4, 7)  # NAK UnknownCommand
    assert got[0].target_system == GCS_SYSID


def test_with_signing_an_unsigned_command_is_denied_and_counted():
    plan = plan_of(signing=True)
    st = Station(plan)
    got = st.ask(_long(st, dialect.MAV_CMD_REQUEST_MESSAGE,
                       dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert [(m.get_type(), m.result) for m in got if m.get_type() == "COMMAND_ACK"] == [
        ("COMMAND_ACK", dialect.MAV_RESULT_DENIED)]
    assert not [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
    assert st.services.counters.refused_unsigned == 1
    signed = Station(plan, key=plan.signing.key)
    got = signed.ask(_long(signed, dialect.MAV_CMD_REQUEST_MESSAGE,
                           dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert [m.get_type() for m in got] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert texts(got) == []


def test_junk_and_strangers_messages_are_counted_not_raised():
    st = Station(plan_of())
    st.services.receive_frame(b"\xfd\x05junk", 0)
    st.send(st.mav.heartbeat_encode(6, 8, 0, 0, 4))  # a GCS heartbeat: nothing to answer
    assert st.step() is not None
    c = st.services.counters
    assert (c.frames, c.undecodable, c.ignored, c.handled) == (2, 1, 1, 0)


def test_a_request_flood_is_cut_and_counted():
    st = Station(plan_of())
    for _ in range(40):  # 40 x 18 PARAM_VALUE > MAX_PENDING
        st.send(st.mav.param_request_list_encode(1, 1))
    got = st.step()
    from bridge.gcs import MAX_PENDING

    assert sum(m.get_type() == "PARAM_VALUE" for m in got) == MAX_PENDING
    assert st.services.counters.dropped == 40 * len(st.services.params) - MAX_PENDING
