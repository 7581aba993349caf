"""The receive path that reads states and reports straight from the payload: the same
values, the same errors and the same link counters as decoding the message."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from agents.errors import CodecError
from bridge import codec, protocol
from bridge.framing import HEADER_LEN
from bridge.link import Link
from bridge.protocol import MSGID_MONITOR, MSGID_STATE, InputAssembler

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
FLOATS = st.floats(width=32, allow_nan=True, allow_infinity=True)


def _message_of(frame: bytes):
    (rm,) = Link(2 if frame[5] == 1 else 1).receive(frame, 0)
    return rm.msg


@settings(max_examples=60, deadline=None)
@given(st.lists(FLOATS, min_size=6, max_size=6), st.integers(0, 10_000), st.sampled_from([2, 3]))
def test_state_from_frame_is_state_from_message(vals, tick, axes) -> None:
    state = np.array(vals[: 2 * axes])
    if not all(map(math.isfinite, state)):  # sent as they are: a hostile sender's NaN
        msg = codec.dialect.MAVLink_local_position_ned_message(
            codec.ms_from_tick(tick, 50), *vals)
        frame = Link(3).encode(msg, 0)
    else:
        frame = Link(3).encode(codec.state_packed(state, axes, tick, 50), 0)
    msg = _message_of(frame)
    try:
        want = (msg.time_boot_ms, codec.state_from_message(msg, axes))
    except CodecError as exc:
        with pytest.raises(CodecError, match=str(exc).split(":")[0]):
            codec.state_from_frame(frame, axes)
        return
    ms, got = codec.state_from_frame(frame, axes)
    assert ms == want[0] and got.dtype == want[1].dtype
    assert got.tobytes() == want[1].tobytes()


def test_state_from_frame_reads_a_stripped_payload() -> None:
    """Trailing zero bytes stripped (MAVLink 2): a zero state is a 4-byte payload."""
    frame = Link(3).encode(codec.state_packed(np.zeros(4), 2, 5, 50), 0)
    assert frame[1] < 28
    ms, state = codec.state_from_frame(frame, 2)
    assert ms == codec.ms_from_tick(5, 50) and state.tolist() == [0.0] * 4


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(list(codec.OUTCOMES)), st.integers(0, 255),
       st.booleans(), st.lists(st.tuples(st.integers(0, 255), FLOATS, FLOATS), max_size=16),
       st.integers(1, 255), st.integers(0, 20))
def test_report_from_frame_is_report_from_message(tick, outcome, candidate, ready, residuals,
                                                  sender, count) -> None:
    msg = codec.dialect.MAVLink_mavguard_monitor_message(*codec._monitor_fields(
        tick, outcome, candidate, ready, residuals))
    msg.count = count if count > 16 else msg.count  # out of range too
    frame = Link(sender).encode(msg, 0)
    decoded = _message_of(frame)
    try:
        want = codec.report_from_message(sender, decoded)
    except CodecError:
        with pytest.raises(CodecError):
            codec.report_from_frame(sender, frame)
        return
    assert repr(codec.report_from_frame(sender, frame)) == repr(want)


def _frames() -> list[bytes]:
    """Good, own-sysid, bad-CRC, unsigned, wrongly signed and replayed state frames."""
    good = Link(3, signing=SIGNING)
    frames = [good.encode(codec.state_packed(np.ones(4), 2, k, 50), k) for k in range(3)]
    own = Link(9, signing=SIGNING).encode(codec.state_packed(np.ones(4), 2, 1, 50), 0)
    bad = bytearray(frames[1])
    bad[12] ^= 0xFF
    unsigned = Link(4).encode(codec.state_packed(np.ones(4), 2, 1, 50), 0)
    wrong = Link(5, signing=SigningConfig(enabled=True, key=bytes(32), link_id=0)).encode(
        codec.state_packed(np.ones(4), 2, 1, 50), 0)
    return [frames[0], frames[2], frames[1], own, bytes(bad), unsigned, wrong]


@pytest.mark.parametrize("signing", [None, SIGNING])
def test_accept_whole_counts_as_receive(signing) -> None:
    direct, full = Link(9, signing=signing), Link(9, signing=signing)
    verdicts = []
    for frame in _frames():
        ok = direct.accept_whole(frame, MSGID_STATE, 0)
        if ok is None:  # not one valid frame: receive decides (the runtime does the same)
            ok = bool(direct.receive(frame, 0))
        verdicts.append(ok)
        assert ok == bool(full.receive(frame, 0))
    assert direct.counters == full.counters
    assert verdicts.count(True) == full.counters.accepted > 0
    assert direct.accept_whole(_frames()[0], MSGID_MONITOR, 0) is None  # another id


def test_frame_takers_feed_as_messages() -> None:
    """The assembler fed frames directly collects what it collects fed their messages."""
    by_frame = InputAssembler(9, (3, 4), rate_hz=50, axes=2)
    by_msg = InputAssembler(9, (3, 4), rate_hz=50, axes=2)
    takers = by_frame.frame_takers()
    for sender in (3, 4, 9):
        link = Link(sender)
        for k in range(3):
            frames = [link.encode(codec.state_packed(np.arange(4.0) * k + sender, 2, k, 50), 0),
                      link.encode(codec.monitor_packed(k, "warming", 0, k > 1,
                                                       [(1, 0.5 * k, 2.0)]), 0)]
            bad = link.encode(codec.dialect.MAVLink_local_position_ned_message(
                0, math.nan, 0, 0, 0, 0, 0), 0)
            for frame in [*frames, bad]:
                takers[frame[7] | frame[8] << 8 | frame[9] << 16](sender, frame, k)
                by_msg.feed(sender, _message_of(frame), k)
    assert repr(by_frame.collect(2)) == repr(by_msg.collect(2))
    assert by_frame.bad_content == by_msg.bad_content == 6  # senders 3, 4; 9 is the agent itself


def test_reports_are_decoded_once_per_process() -> None:
    """The receivers of one report frame get one Report (the memo), equal to decoding it;
    frames that fail are counted by each receiver and never kept."""
    protocol._SHARED_REPORTS.clear()
    link = Link(3)
    frame = link.encode(codec.monitor_packed(7, "warming", 0, True, [(1, 0.25, 2.0)]), 0)
    bad = bytearray(link.encode(codec.monitor_packed(8, "warming", 0, True), 0))
    assemblers = [InputAssembler(i, (3,), rate_hz=50, axes=2) for i in (1, 2)]
    for a in assemblers:
        a.frame_takers()[MSGID_MONITOR](3, frame, 7)
    got = [a.collect(7).neighbour_reports[3] for a in assemblers]
    assert got[0] is got[1]
    assert repr(got[0]) == repr(codec.report_from_message(3, _message_of(frame)))
    bad[HEADER_LEN + 4 + 64 + 64] = 200  # outcome out of range (the CRC is not the point)
    for a in assemblers:
        a.frame_takers()[MSGID_MONITOR](3, bytes(bad), 8)
    assert [a.bad_content for a in assemblers] == [1, 1]
    assert bytes(bad) not in protocol._SHARED_REPORTS and frame in protocol._SHARED_REPORTS


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(FLOATS, min_size=3, max_size=3),
       st.sampled_from([2, 3]))
def test_held_from_frame_is_held_from_message(tick, du, axes) -> None:
    """A held correction read from its payload: the same tick and floats (all three read,
    the receiver takes its axes), the same error on a non-finite one; zeros stripped."""
    frame = Link(3).encode(codec.dialect.MAVLink_mavguard_held_message(tick, *du), 0)
    msg = _message_of(frame)
    try:
        want = codec.held_from_message(msg, axes)
    except CodecError:
        with pytest.raises(CodecError, match="non-finite"):
            codec.held_from_frame(frame)
        return
    got = codec.held_from_frame(frame)
    assert got.tick == want.tick and got.du[:axes] == want.du
    assert [math.copysign(1.0, v) for v in got.du[:axes]] == [
        math.copysign(1.0, v) for v in want.du]


def test_held_corrections_taken_from_frames_as_from_messages() -> None:
    """A lagged monitor's assembler fed held frames directly holds and counts what it holds
    fed their messages (in time, late, malformed, its own); one decode per process."""
    protocol._SHARED_HELD.clear()
    by_frame = InputAssembler(9, (3, 4), rate_hz=50, axes=2, history=8)
    by_msg = InputAssembler(9, (3, 4), rate_hz=50, axes=2, history=8)
    plain = InputAssembler(9, (3, 4), rate_hz=50, axes=2)  # no lag: held frames unused
    takers = by_frame.frame_takers()
    msgid = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_HELD
    for sender in (3, 4, 9):
        link = Link(sender)
        for k in range(4):
            frames = [link.encode(codec.held_message(k, (0.25 * k, -0.5)), 0),
                      link.encode(codec.held_message(0, (1.0, 2.0)), 0),  # late, after k = 0
                      link.encode(codec.dialect.MAVLink_mavguard_held_message(
                          k, math.inf, 0, 0), 0)]
            for frame in frames:
                takers[msgid](sender, frame, k)
                by_msg.feed(sender, _message_of(frame), k)
                plain.frame_takers()[msgid](sender, frame, k)
            for a in (by_frame, by_msg):
                a._held.take(k)
    assert (by_frame.late_corrections, by_frame.bad_content, list(by_frame._late_du)) == (
        by_msg.late_corrections, by_msg.bad_content, list(by_msg._late_du))
    assert by_frame.bad_content == 8 and by_frame.late_corrections > 0
    assert plain.bad_content == 0 and plain.late_corrections == 0
    shared = protocol._SHARED_HELD
    assert shared and all(v.du == codec.held_from_frame(f).du for f, v in shared.items())
