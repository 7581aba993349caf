"""Replay's lean receive path gives what the live one gives.

``Link.receive_views`` (replay) against ``Link.receive`` (live agents): the same
counters, verdicts and stream timestamps on any byte stream, and
``bridge.framing.VIEW_DECODERS`` views with the field values of the full pymavlink
messages; an ``InputAssembler`` fed the views ends in the same state as one fed the
messages (states, reports, accusations, graph changes, alerts, corrections,
bad content), and ``codec.report_from_message`` equals the report built from
``codec.monitor_from_message``.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from agents.errors import CodecError
from agents.events import Report, Residual
from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.framing import DECODERS, VIEW_DECODERS, frame_crc, message_class, pack_header
from bridge.link import Link
from bridge.payload import MessageView
from bridge.protocol import InputAssembler
from bridge.signing import MAX_TIMESTAMP, Signer, attach_signature, sign_frame

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
RATE = 50
USED = ("LOCAL_POSITION_NED", "MAVGUARD_HELD", "MAVGUARD_MONITOR", "MAVGUARD_ACCUSATION",
        "MAVGUARD_GRAPH", "STATUSTEXT", "MAVGUARD_TICK", "HEARTBEAT")


def _frame(msgid: int, payload: bytes, *, seq: int = 7, sysid: int = 3) -> bytes:
    payload = payload.rstrip(b"\0")
    body = pack_header(len(payload), 0, seq, sysid, 1, msgid) + payload
    return body + frame_crc(body, codec.crc_extra(msgid) or 0).to_bytes(2, "little")


def _same(a: object, b: object) -> bool:
    """Equal values, NaN equal to NaN, list vs list (not tuple), same types."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def test_views_carry_the_fields_of_the_full_messages() -> None:
    rnd = random.Random(11)
    views = 0
    for msgid, cls in sorted(dialect.mavlink_map.items()):
        size = cls.unpacker.size
        for trial in range(5):
            n = size if trial == 0 else rnd.randrange(0, size + 1)
            raw = _frame(msgid, bytes(rnd.randrange(256) for _ in range(n)), seq=trial)
            args = (raw, raw[1], raw[2], raw[4], raw[5], raw[6])
            full, view = DECODERS[msgid](*args), VIEW_DECODERS[msgid](*args)
            assert view.get_type() == full.get_type() == cls.msgname
            if not isinstance(view, MessageView):  # the classes a view cannot stand for
                assert type(view) is message_class(msgid)  # core's for a host's messages
                continue
            views += 1
            assert view.get_msgId() == msgid and len(view) == len(cls.fieldnames)
            for name in cls.fieldnames:
                assert _same(getattr(view, name), getattr(full, name)), (cls.msgname, name)
    assert views > 100
    for name in USED:  # what the assembler reads: views but for STATUSTEXT (char array)
        msgid = getattr(dialect, f"MAVLINK_MSG_ID_{name}")
        assert (VIEW_DECODERS[msgid] is DECODERS[msgid]) == (name == "STATUSTEXT")


def _messages(rnd: random.Random, k: int) -> list:
    """A mix of every message the assembler uses, hostile fields included."""
    d = dialect
    out = [
        codec.state_message(np.array([k, 0.5, -k, 1.5]), 2, k, RATE),
        codec.monitor_message(k, rnd.choice(codec.OUTCOMES), rnd.randrange(7), k > 3,
                              [(j, rnd.random() * 40, 30.0) for j in range(rnd.randrange(4))]),
        codec.heartbeat_message(),
        codec.tick_message(k),
        codec.held_message(max(k - 1, 0), [rnd.random(), -rnd.random()]),
        d.MAVLink_mavguard_monitor_message(k, 200, 0, 1, 0, [0] * 16, [0.0] * 16, [0.0] * 16),
        d.MAVLink_mavguard_monitor_message(k, 1, 0, 1, 99, [0] * 16, [0.0] * 16, [0.0] * 16),
        d.MAVLink_mavguard_accusation_message(k, 2, 3, rnd.choice((1, 2, 77))),
        d.MAVLink_local_position_ned_message(k * 20, float("nan"), 0, 0, 0, 0, 0),
    ]
    if k % 3 == 0:
        out.append(codec.accusation_message(k, 4, 2, "node"))
        out.append(codec.graph_message(k, 2, 1))
        out.extend(codec.statustext_messages(f"UAV-4 isolated UAV-2 at tick {k}"))
    return out


@pytest.mark.parametrize("signing", [None, SIGNING])
@pytest.mark.parametrize("history", [0, 9])
def test_an_assembler_fed_views_ends_as_one_fed_messages(signing, history) -> None:
    rnd = random.Random(3)
    senders = {s: Link(s, signing=signing) for s in (2, 3, 4)}
    rx_full, rx_view = Link(1, signing=signing), Link(1, signing=signing)
    full = InputAssembler(1, rate_hz=RATE, axes=2, history=history)
    view = InputAssembler(1, rate_hz=RATE, axes=2, history=history)
    for k in range(40):
        t_ns = k * 20_000_000
        for s, tx in senders.items():
            for msg in _messages(rnd, k):
                raw = tx.encode(msg, t_ns)
                got_full = rx_full.receive(raw, t_ns)
                got_view = rx_view.receive_views(raw, t_ns)
                assert [(r.raw, r.sysid, r.compid, r.signed) for r in got_full] == [
                    (r.raw, r.sysid, r.compid, r.signed) for r in got_view]
                full.add(got_full, k)
                view.add(got_view, k)
            assert full.state_tick(s) == view.state_tick(s)
        neighbours = (2, 3) if k < 20 else (3, 4)
        a, b = full.collect(k, neighbours), view.collect(k, neighbours)
        assert a.fresh == b.fresh and a.missing == b.missing
        assert {j: v.tolist() for j, v in a.neighbour_states.items()} == {
            j: v.tolist() for j, v in b.neighbour_states.items()}
        assert a.neighbour_reports == b.neighbour_reports and a.accusations == b.accusations
        if history:
            assert [x.tolist() for x in full.states_at(k - 2, neighbours)[0].values()] == [
                x.tolist() for x in view.states_at(k - 2, neighbours)[0].values()]
            ca, cb = full.corrections(k - 1), view.corrections(k - 1)
            assert {j: v.tolist() for j, v in ca[0].items()} == {
                j: v.tolist() for j, v in cb[0].items()} and ca[1] == cb[1]
    assert rx_full.counters == rx_view.counters
    assert full.bad_content == view.bad_content > 0
    assert full.statustext == view.statustext and full.statustext
    assert full.graph_changes == view.graph_changes and full.graph_changes
    assert full.late_corrections == view.late_corrections


def test_report_from_message_is_the_report_of_monitor_from_message() -> None:
    rnd = random.Random(8)
    tx, rx = Link(2), Link(1)
    for k in range(200):
        count = rnd.randrange(18)
        msg = dialect.MAVLink_mavguard_monitor_message(
            k, rnd.randrange(7), rnd.randrange(256), rnd.randrange(2), count,
            [rnd.randrange(256) for _ in range(16)], [rnd.uniform(-1e3, 1e3) for _ in range(16)],
            [rnd.choice((30.0, float("nan"), float("inf"))) for _ in range(16)])
        raw = tx.encode(msg, 0)
        for decoded in (rx.receive(raw, 0)[0].msg, rx.receive_views(raw, 0)[0].msg):
            try:
                info = codec.monitor_from_message(decoded, 2)
            except CodecError:
                with pytest.raises(CodecError):
                    codec.report_from_message(2, decoded)
                continue
            want = Report(2, info.tick, info.outcome, info.candidate, info.ready,
                          tuple(Residual(*r) for r in info.residuals), info.held_source,
                          info.relay_of)
            got = codec.report_from_message(2, decoded)
            assert repr(got) == repr(want) and type(got) is Report
            assert [type(v) for v in vars(got).values()] == [type(v) for v in vars(want).values()]
    with pytest.raises(CodecError):
        codec.report_from_message(2, codec.tick_message(3))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_views_and_messages_count_alike_on_hostile_streams(data) -> None:
    """Junk, cuts, bad CRCs, forged and replayed signatures: one code path, same counters
    and stream timestamps for either decoder table."""
    signing = data.draw(st.sampled_from([None, SIGNING]))
    tx = Link(2, signing=signing)
    frames = [tx.encode(m, k * 1000) for k, m in enumerate(_messages(random.Random(1), 3))]
    frames.append(attach_signature(frames[0], 0, MAX_TIMESTAMP, b"garbag"))
    frames.append(frames[1])  # replayed
    frames.append(sign_frame(frames[2], KEY, 0, 5))  # correctly signed, stale
    frames.append(Signer(KEY, 0).sign(Link(1).encode(codec.tick_message(1), 0), 0))  # own
    stream = bytearray(b"".join(data.draw(st.permutations(frames))))
    for _ in range(data.draw(st.integers(0, 6))):
        i = data.draw(st.integers(0, len(stream) - 1))
        stream[i] = data.draw(st.integers(0, 255))
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=4)))
    pieces = [bytes(stream[a:b]) for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    whole = data.draw(st.booleans())  # as the runtime delivers: each frame alone
    if whole:
        pieces = frames
    a, b = Link(1, signing=signing), Link(1, signing=signing)
    for piece in pieces:
        ra, rb = a.receive(piece, 10**9), b.receive_views(piece, 10**9)
        assert [(r.raw, r.sysid, r.signed) for r in ra] == [(r.raw, r.sysid, r.signed) for r in rb]
        for x, y in zip(ra, rb, strict=True):
            assert x.msg.get_type() == y.msg.get_type()
            for name in x.msg.get_fieldnames():
                assert _same(getattr(x.msg, name), getattr(y.msg, name))
    a.flush(10**9)
    b.flush(10**9)
    assert a.counters == b.counters
    if signing is not None:
        assert dict(a.verifier.stream_timestamps) == dict(b.verifier.stream_timestamps)
