"""The parameter microservice (bridge.params, bridge.gcs) against a pymavlink station."""

from __future__ import annotations

import math

import pytest

from agents.core import AgentCore
from agents.events import Accusation
from bridge.dialect import mavguard as dialect
from bridge.params import PARAM_NAME_LEN, ParamWrite, apply_write
from tests.gcs_station import GCS_SYSID, Station, plan_of, texts

PARAM_KINDS = ("PARAM_VALUE",)


def _download(st: Station) -> dict[int, object]:
    got = st.ask(st.mav.param_request_list_encode(st.plan.agent_id, 1), PARAM_KINDS)
    return {m.param_index: m for m in got}


def test_download_is_complete_with_count_and_index():
    st = Station(plan_of(agent_id=3))
    got = _download(st)
    count = {m.param_count for m in got.values()}
    assert len(count) == 1
    n = count.pop()
    assert n == len(st.services.params) and n >= 15
    assert sorted(got) == list(range(n))  # no index missing, none twice
    names = [m.param_id for m in got.values()]
    assert len(set(names)) == n and all(1 <= len(x) <= PARAM_NAME_LEN for x in names)
    by_name = {m.param_id: m for m in got.values()}
    plan = st.plan
    assert by_name["MAV_SYS_ID"].param_value == 3
    assert by_name["FORM_K_POS"].param_value == pytest.approx(plan.vehicle.k_pos)
    assert by_name["FORM_K_VEL"].param_value == pytest.approx(plan.vehicle.k_vel)
    assert by_name["MON_PFA"].param_value == pytest.approx(
        plan.monitor.false_alarm_probability, rel=1e-6)
    assert by_name["MON_PERSIST"].param_value == plan.monitor.persistence_ticks
    assert by_name["MON_QUORUM"].param_value == plan.monitor.quorum
    assert by_name["MON_REMOVE"].param_value == int(plan.monitor.remove)
    assert by_name["MON_QUORUM"].param_type == dialect.MAV_PARAM_TYPE_INT32
    assert by_name["FORM_K_POS"].param_type == dialect.MAV_PARAM_TYPE_REAL32


def test_broadcast_target_is_answered_another_system_is_not():
    st = Station(plan_of(agent_id=2))
    assert len(st.ask(st.mav.param_request_list_encode(0, 0), PARAM_KINDS)) == len(
        st.services.params)
    assert st.ask(st.mav.param_request_list_encode(4, 1)) == []
    assert st.ask(st.mav.param_request_list_encode(2, 77)) == []
    assert st.services.counters.ignored == 2


def test_read_by_name_and_by_index():
    st = Station(plan_of())
    (by_name,) = st.ask(st.mav.param_request_read_encode(1, 1, b"MON_QUORUM", -1))
    assert by_name.param_id == "MON_QUORUM"
    (by_index,) = st.ask(st.mav.param_request_read_encode(1, 1, b"", by_name.param_index))
    assert by_index.param_id == "MON_QUORUM" and by_index.param_index == by_name.param_index
    unknown = st.ask(st.mav.param_request_read_encode(1, 1, b"NO_SUCH", -1))
    assert [m.get_type() for m in unknown] == ["STATUSTEXT"] and "NO_SUCH" in unknown[0].text
    beyond = st.ask(st.mav.param_request_read_encode(1, 1, b"", 999))
    assert [m.get_type() for m in beyond] == ["STATUSTEXT"]


def test_write_a_writable_parameter_and_read_it_back():
    st = Station(plan_of())
    got = st.ask(st.mav.param_set_encode(1, 1, b"MON_QUORUM", 2.0,
                                         dialect.MAV_PARAM_TYPE_INT32))
    values = [m for m in got if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value) for m in values] == [("MON_QUORUM", 2.0)]
    assert any("commands are open" in t for t in texts(got))  # no signing: said once
    (back,) = st.ask(st.mav.param_request_read_encode(1, 1, b"MON_QUORUM", -1))
    assert back.param_value == 2.0
    (write,) = st.services.drain_writes()
    assert (write.name, write.old, write.new, write.sysid, write.signed) == (
        "MON_QUORUM", 1.0, 2.0, GCS_SYSID, False)
    again = st.ask(st.mav.param_set_encode(1, 1, b"MON_REMOVE", 0.0,
                                           dialect.MAV_PARAM_TYPE_INT32))
    assert texts(again) == []  # the open-commands notice came once
    assert [w.name for w in st.services.drain_writes()] == ["MON_REMOVE"]


@pytest.mark.parametrize(("name", "value", "why"), [
    (b"FORM_K_POS", -3.0, "read-only"),
    (b"MON_QUORUM", 0.0, "1..5"),
    (b"MON_QUORUM", 1.5, "integer"),
    (b"MON_QUORUM", math.nan, "not a number"),
    (b"MON_REMOVE", 2.0, "0..1"),
])
def test_a_bad_write_is_refused_with_the_old_value_and_a_reason(name, value, why):
    st = Station(plan_of())
    before = {m.param_id: m.param_value for m in _download(st).values()}
    got = st.ask(st.mav.param_set_encode(1, 1, name, value, dialect.MAV_PARAM_TYPE_REAL32))
    values = [m for m in got if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value) for m in values] == [(name.decode(),
                                                               before[name.decode()])]
    assert any(why in t for t in texts(got))
    assert st.services.drain_writes() == []
    assert st.services.counters.refused_values == 1
    after = {m.param_id: m.param_value for m in _download(st).values()}
    assert after == before


def test_unknown_parameter_write_gets_a_reason_only():
    st = Station(plan_of())
    got = st.ask(st.mav.param_set_encode(1, 1, b"NOPE", 1.0, dialect.MAV_PARAM_TYPE_REAL32))
    assert [m.get_type() for m in got if m.get_type() != "STATUSTEXT"] == []
    assert any("NOPE" in t for t in texts(got))


def test_with_signing_only_signed_writes_are_obeyed():
    plan = plan_of(signing=True)
    unsigned = Station(plan)
    got = unsigned.ask(unsigned.mav.param_set_encode(1, 1, b"MON_QUORUM", 2.0,
                                                     dialect.MAV_PARAM_TYPE_INT32))
    assert [(m.param_id, m.param_value) for m in got if m.get_type() == "PARAM_VALUE"] == [
        ("MON_QUORUM", 1.0)]
    assert any("unsigned" in t for t in texts(got))
    assert unsigned.services.counters.refused_unsigned == 1
    assert unsigned.services.drain_writes() == []
    # reads need the signature too: an unsigned read gets no answer
    assert _download(unsigned) == {}
    assert unsigned.services.counters.refused_unsigned > 1

    wrong = Station(plan, key=bytes(32))  # signed, but not with the swarm key
    wrong.ask(wrong.mav.param_set_encode(1, 1, b"MON_QUORUM", 2.0,
                                         dialect.MAV_PARAM_TYPE_INT32))
    assert wrong.services.counters.refused_unsigned == 1 and not wrong.services.drain_writes()

    signed = Station(plan, key=plan.signing.key)
    got = signed.ask(signed.mav.param_set_encode(1, 1, b"MON_QUORUM", 2.0,
                                                 dialect.MAV_PARAM_TYPE_INT32))
    assert [(m.param_id, m.param_value) for m in got if m.get_type() == "PARAM_VALUE"] == [
        ("MON_QUORUM", 2.0)]
    assert texts(got) == []  # signed swarm: no open-commands notice
    (write,) = signed.services.drain_writes()
    assert write.signed


def test_apply_write_changes_the_supervisor():
    plan = plan_of(agent_id=1)
    core = AgentCore(1, plan.swarm, plan.vehicle, plan.monitor, plan.rate_hz, plan.seed)
    sup = core.supervisor
    sup.book.add(Accusation(accuser=2, suspect=3, tick=5))  # 2 is a neighbour of 3 (cycle)
    assert sup.book.completion_tick(3, sup.graph) == 5
    apply_write(sup, ParamWrite("MON_QUORUM", 1.0, 2.0, 0, 255, 190, False))
    assert sup.book.quorum == 2 and sup.monitor_config.quorum == 2
    assert sup.book.completion_tick(3, sup.graph) is None  # one accuser is no longer enough
    apply_write(sup, ParamWrite("MON_REMOVE", 1.0, 0.0, 0, 255, 190, False))
    assert sup.monitor_config.remove is False
    with pytest.raises(ValueError):
        apply_write(sup, ParamWrite("FORM_K_POS", -2.0, -3.0, 0, 255, 190, False))


def test_a_replayed_signed_write_is_refused():
    plan = plan_of(signing=True)
    st = Station(plan, key=plan.signing.key)
    frame = bytes(st.mav.param_set_encode(1, 1, b"MON_QUORUM", 2.0,
                                          dialect.MAV_PARAM_TYPE_INT32).pack(st.mav))
    st.services.receive_frame(frame, st.t_ns)
    st.services.receive_frame(frame, st.t_ns)  # the same bytes again: a stale timestamp
    (write,) = st.services.drain_writes()
    assert write.signed and st.services.counters.refused_unsigned == 1
