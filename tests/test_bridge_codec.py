"""bridge.codec: message helpers, framing scanner and decoder (pure, no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.errors import CodecError
from agents.events import Outcome, Report, Residual
from bridge import codec
from bridge.dialect import mavguard
from bridge.link import Link

F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
F32_ANY = st.floats(width=32, allow_nan=False, allow_infinity=True)
SYSID = st.integers(1, 255)


def _roundtrip(msg):
    """Encode with one link and receive with another; return the received message."""
    tx, rx = Link(7), Link(8)
    got = rx.receive(tx.encode(msg, 0), 0)
    assert rx.counters.accepted == 1, rx.counters
    return got[0].msg


@settings(max_examples=300, deadline=None)
@given(tick=st.integers(0, 10**7), rate=st.floats(0.01, 1000.0))
def test_tick_ms_roundtrip(tick: int, rate: float) -> None:
    assert codec.tick_from_ms(codec.ms_from_tick(tick, rate), rate) == tick


def test_ms_from_tick_design_values() -> None:
    assert codec.ms_from_tick(7, 50) == 140
    assert codec.tick_from_ms(140, 50) == 7
    with pytest.raises(CodecError):
        codec.ms_from_tick(1, 2000)


@settings(max_examples=100, deadline=None)
@given(axes=st.sampled_from([2, 3]), data=st.data(), tick=st.integers(0, 10**6))
def test_state_roundtrip_is_exact_in_float32(axes: int, data, tick: int) -> None:
    values = data.draw(st.lists(F32, min_size=2 * axes, max_size=2 * axes))
    state = np.array(values, dtype=np.float64)
    msg = _roundtrip(codec.state_message(state, axes, tick, 50))
    assert msg.get_type() == "LOCAL_POSITION_NED"
    assert codec.tick_from_ms(msg.time_boot_ms, 50) == tick
    np.testing.assert_array_equal(codec.state_from_message(msg, axes), state)
    bad = state.copy()
    bad[data.draw(st.integers(0, 2 * axes - 1))] = data.draw(
        st.sampled_from([math.inf, -math.inf, math.nan]))
    with pytest.raises(CodecError, match="non-finite"):
        codec.state_from_message(_roundtrip(codec.state_message(bad, axes, tick, 50)), axes)
    if axes == 2:
        assert msg.z == 0.0 and msg.vz == 0.0


def test_state_is_rounded_to_float32() -> None:
    state = np.array([0.1, 0.2, 0.3, 0.4])
    got = codec.state_from_message(_roundtrip(codec.state_message(state, 2, 0, 50)), 2)
    np.testing.assert_array_equal(got, state.astype(np.float32).astype(np.float64))
    assert not np.array_equal(got, state)


def test_state_shape_and_axes_errors() -> None:
    with pytest.raises(CodecError, match="shape"):
        codec.state_message(np.zeros(6), 2, 0, 50)
    with pytest.raises(CodecError, match="axes"):
        codec.state_message(np.zeros(2), 1, 0, 50)
    with pytest.raises(CodecError, match="LOCAL_POSITION_NED"):
        codec.state_from_message(codec.tick_message(1), 2)


def test_heartbeat_is_a_generic_quadrotor() -> None:
    msg = _roundtrip(codec.heartbeat_message())
    assert msg.type == codec.dialect.MAV_TYPE_QUADROTOR
    assert msg.autopilot == codec.dialect.MAV_AUTOPILOT_GENERIC
    assert msg.mavlink_version == 3


def test_outcome_enum_is_the_dialects() -> None:
    """agents.events.Outcome has exactly the MAVGUARD_OUTCOME entries, and the codec sends
    each as its entry's value (read from the generated dialect, not from the codec)."""
    entries = {
        e.name.removeprefix("MAVGUARD_OUTCOME_"): value
        for value, e in codec.dialect.enums["MAVGUARD_OUTCOME"].items()
        if not e.name.endswith("_ENUM_END")
    }
    assert {o.name: codec.OUTCOME_WIRE[o] for o in Outcome} == entries
    assert [codec.OUTCOMES[v] for v in sorted(entries.values())] == [
        Outcome[name] for name, _ in sorted(entries.items(), key=lambda e: e[1])
    ]
    for o in Outcome:
        msg = _roundtrip(codec.monitor_message(1, o, 0, True))
        assert msg.outcome == entries[o.name]
        assert codec.monitor_from_message(msg).outcome is o


@settings(max_examples=100, deadline=None)
@given(
    tick=st.integers(0, 2**32 - 1),
    outcome=st.sampled_from(codec.OUTCOMES),
    candidate=st.integers(0, 255),
    ready=st.booleans(),
    residuals=st.lists(st.tuples(SYSID, F32_ANY, F32_ANY), max_size=16),
)
def test_monitor_roundtrip(tick, outcome, candidate, ready, residuals) -> None:
    msg = _roundtrip(codec.monitor_message(tick, outcome, candidate, ready, residuals))
    report = codec.monitor_from_message(msg)
    # the wire forms of the disturbance flags (sender 7: _roundtrip's link)
    held = outcome == "isolated" and candidate == 7
    relay = candidate if outcome == "ambiguous" else 0
    if held or relay:
        want = codec.MonitorFields(tick, Outcome.WARMING, 0, ready, tuple(residuals), held,
                                   relay)
    else:
        want = codec.MonitorFields(tick, outcome, candidate, ready, tuple(residuals))
    assert report == want


@settings(max_examples=100, deadline=None)
@given(
    sender=SYSID,
    outcome=st.sampled_from(codec.OUTCOMES),
    candidate=st.integers(0, 255),
    flag=st.sampled_from(["none", "held", "relay"]),
    relay_of=SYSID,
)
def test_report_flags_roundtrip(sender, outcome, candidate, flag, relay_of) -> None:
    """A Report's disturbance flag goes on the wire as the verdict form report_wire says
    and comes back as the same Report: held_source as ISOLATED naming the sender, relay_of
    as AMBIGUOUS naming the source; a verdict (not of those forms) as itself."""
    if flag == "none":
        if (outcome == "isolated" and candidate == sender) or (
                outcome == "ambiguous" and candidate != 0):
            candidate = 0  # no verdict has a flag's form
        report = Report(sender, 5, outcome, candidate, True, (Residual(3, 0.5, 2.0),))
    else:
        report = Report(sender, 5, Outcome.WARMING, 0, True, (Residual(3, 0.5, 2.0),),
                        held_source=flag == "held", relay_of=relay_of if flag == "relay" else 0)
    wire = codec.report_wire(report)
    if flag == "held":
        assert wire == ("isolated", sender)
    elif flag == "relay":
        assert wire == ("ambiguous", relay_of)
    else:
        assert wire == (outcome, candidate)
    tx, rx = Link(sender), Link(250 if sender != 250 else 251)
    got = rx.receive(tx.encode(codec.monitor_message(5, *wire, True, [(3, 0.5, 2.0)]), 0), 0)
    assert codec.report_from_message(sender, got[0].msg) == report
    info = codec.monitor_from_message(got[0].msg)
    assert (info.outcome, info.candidate, info.held_source, info.relay_of) == (
        report.outcome, report.candidate, report.held_source, report.relay_of)


def test_monitor_saturates_beyond_float32_and_rejects_bad_values() -> None:
    msg = _roundtrip(codec.monitor_message(1, "outside", 0, True, [(2, 1e300, -1e300)]))
    assert codec.monitor_from_message(msg).residuals == ((2, float("inf"), float("-inf")),)
    with pytest.raises(CodecError, match="outcome"):
        codec.monitor_message(1, "bogus", 0, True)
    with pytest.raises(CodecError, match="16"):
        codec.monitor_message(1, "none", 0, True, [(1, 0.0, 0.0)] * 17)
    with pytest.raises(CodecError, match="suspect"):
        codec.monitor_message(1, "none", 0, True, [(256, 0.0, 0.0)])


@given(
    tick=st.integers(0, 2**32 - 1),
    accuser=SYSID,
    suspect=SYSID,
    cls=st.sampled_from(codec.ATTACK_CLASSES),
)
@settings(max_examples=50, deadline=None)
def test_accusation_graph_tick_roundtrip(tick, accuser, suspect, cls) -> None:
    acc = codec.accusation_from_message(
        _roundtrip(codec.accusation_message(tick, accuser, suspect, cls))
    )
    assert acc == codec.AccusationInfo(tick, accuser, suspect, cls)
    graph = codec.graph_from_message(_roundtrip(codec.graph_message(tick, suspect, accuser)))
    assert graph == codec.GraphInfo(tick, suspect, accuser)
    assert codec.tick_from_message(_roundtrip(codec.tick_message(tick))) == tick


@settings(max_examples=100, deadline=None)
@given(
    text=st.text(st.characters(exclude_characters="\x00", exclude_categories=["Cs"]), max_size=400),
    severity=st.integers(0, 7),
)
def test_statustext_roundtrip_with_chunking(text: str, severity: int) -> None:
    msgs = codec.statustext_messages(text, severity, text_id=9)
    got = [_roundtrip(m) for m in msgs]
    assert all(m.severity == severity for m in got)
    assert codec.statustext_from_messages(got) == text
    if len(text.encode()) <= 50:
        assert len(msgs) == 1 and msgs[0].id == 0


def test_statustext_refuses_nul() -> None:
    with pytest.raises(CodecError, match="NUL"):
        codec.statustext_messages("a\x00b")


def _sample_messages() -> list:
    return [
        codec.state_message(np.array([1.0, -2.0, 3.5, 4.25]), 2, 12, 50),
        codec.heartbeat_message(),
        codec.tick_message(12),
        codec.monitor_message(11, "isolated", 2, True, [(2, 0.5, 3.0), (3, 9.0, 3.0)]),
        codec.accusation_message(11, 1, 2, "node"),
        codec.graph_message(13, 2, 1),
        *codec.statustext_messages("UAV-1 isolated UAV-2 (node)"),
    ]


def test_our_decoder_agrees_with_pymavlink_parse_buffer() -> None:
    tx = Link(3)
    stream = b"".join(tx.encode(m, 0) for m in _sample_messages())
    theirs = codec.MAVLink(None, 9, 1).parse_buffer(stream)
    ours = [codec.decode_frame(it.raw) for it in codec.parse_frames(stream)]
    assert len(ours) == len(theirs) == len(_sample_messages())
    for a, b in zip(ours, theirs, strict=True):
        assert a == b
        assert a.to_dict() == b.to_dict()
        assert a.get_seq() == b.get_seq() and a.get_srcSystem() == 3


def test_parse_frames_classifies_junk_bad_crc_unknown_and_truncated() -> None:
    tx = Link(3)
    good = tx.encode(codec.tick_message(1), 0)
    bad = bytearray(tx.encode(codec.tick_message(2), 0))
    bad[10] ^= 0xFF
    unknown = codec.pack_header(2, 0, 0, 3, 1, 0x00BEEF) + b"\x01\x02" + b"\x00\x00"
    truncated = good[:8]
    items = codec.parse_frames(b"\x00\x01" + good + bytes(bad) + unknown + truncated + good)
    statuses = [it.status for it in items]
    S = codec.FrameStatus
    assert statuses == [S.JUNK, S.VALID, S.BAD_CRC, S.UNKNOWN, S.JUNK, S.VALID]
    assert items[0].raw == b"\x00\x01" and items[4].raw == truncated
    assert items[3].msgid == 0xBEEF


def test_scanner_does_not_let_a_forged_length_hold_back_genuine_frames() -> None:
    tx = Link(3)
    genuine = tx.encode(codec.tick_message(1), 0)
    forged_head = bytes([codec.STX, 255, 0, 0, 0, 3, 1, 0xF8, 0xA7, 0])  # claims 255 bytes
    scanner = codec.FrameScanner()
    items = scanner.feed(forged_head + genuine)
    assert [it.status for it in items] == [codec.FrameStatus.JUNK, codec.FrameStatus.VALID]
    assert scanner.pending == 0


def test_a_bad_frame_hiding_a_long_candidate_does_not_hold_back_the_next_frame() -> None:
    tx = Link(3)
    bad = bytearray(tx.encode(codec.monitor_message(1, "none", 0, True, [(2, 1.0, 2.0)]), 0))
    bad[20:23] = bytes([codec.STX, 255, 0])  # an inner candidate claiming 255 bytes
    genuine = tx.encode(codec.tick_message(2), 0)
    scanner = codec.FrameScanner()
    items = scanner.feed(bytes(bad) + genuine)
    assert [it.status for it in items] == [codec.FrameStatus.BAD_CRC, codec.FrameStatus.VALID]
    assert items[1].raw == genuine and scanner.pending == 0


def test_decode_frame_errors() -> None:
    good = Link(3).encode(codec.tick_message(1), 0)
    with pytest.raises(CodecError, match="truncated"):
        codec.decode_frame(good[:-1])
    with pytest.raises(CodecError, match="trailing"):
        codec.decode_frame(good + b"\x00")
    with pytest.raises(CodecError, match="CRC"):
        codec.decode_frame(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(CodecError, match="not a MAVLink"):
        codec.decode_frame(b"\x00" + good)


@settings(max_examples=200, deadline=None)
@given(
    kinds=st.lists(st.integers(0, len(_sample_messages()) - 1), min_size=1, max_size=30),
    cuts=st.lists(st.integers(0, 4000), max_size=40),
)
def test_arbitrary_chunking_of_a_frame_stream(kinds: list[int], cuts: list[int]) -> None:
    samples = _sample_messages()
    tx, rx = Link(4), Link(5)
    frames = [tx.encode(samples[k], 1000 * i) for i, k in enumerate(kinds)]
    stream = b"".join(frames)
    points = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    got = []
    for a, b in zip(points, points[1:], strict=False):
        got += rx.receive(stream[a:b], 0)
    assert [g.raw for g in got] == frames
    assert [g.msg.get_seq() for g in got] == list(range(len(frames)))
    c = rx.counters
    assert c.received == c.accepted == len(frames) and c.malformed == 0


def test_our_decoder_agrees_with_pymavlink_on_every_message_of_the_dialect() -> None:
    """Random payload bytes for every message id, decoded by us and by pymavlink."""
    rng = np.random.default_rng(42)
    theirs = mavguard.MAVLink(None, 9, 1)
    for msgid, cls in sorted(mavguard.mavlink_map.items()):
        for trial in range(3):
            size = cls.unpacker.size
            payload = bytes(rng.integers(0, 256, size, dtype=np.uint8).tolist())
            payload = payload[: max(1, size - trial * 3)]  # also MAVLink 2 truncated payloads
            head = codec.pack_header(len(payload), 0, trial, 3, 1, msgid) + payload
            frame = head + codec.frame_crc(head, cls.crc_extra).to_bytes(2, "little")
            ours = codec.decode_frame(frame)
            (ref,) = theirs.parse_buffer(frame)
            assert ours.get_type() == ref.get_type() == cls.msgname
            assert repr(ours.to_dict()) == repr(ref.to_dict()), cls.msgname
