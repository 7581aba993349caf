"""Link.encode's own frame builder gives pymavlink's bytes exactly (the fast path of the loop)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from agents.errors import CodecError
from bridge import codec
from bridge.link import Link
from bridge.signing import ScenarioTimestamp
from tests.loop_sink import Sink, duo_plan

KEY = bytes(range(32))
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


def _messages(tick: int, xs: list[float], zeros: bool) -> list:
    state = np.array([0.0] * 4 if zeros else xs[:4])
    residuals = [(2, xs[0], 3.5), (6, float("nan"), 3.5)] if not zeros else []
    return [
        codec.state_message(state, 2, tick, 50),
        codec.state_message(np.array(xs[:6]), 3, tick, 50),
        codec.tick_message(tick),
        codec.tick_message(0),
        codec.monitor_message(tick, "isolated", 2, True, residuals),
        codec.accusation_message(tick, 1, 2, "node"),
        codec.graph_message(tick, 2, 1),
        codec.held_message(tick, xs[:2]),
        codec.heartbeat_message(),
        *codec.statustext_messages("UAV-1: attack isolated at UAV-2 (node)"),
        *codec.statustext_messages(""),
    ]


def _reference(sysid: int, compid: int, signing: SigningConfig | None) -> object:
    """pymavlink's own packer, with the signing state Link sets per frame."""
    mav = codec.new_mavlink(sysid, compid)
    if signing is not None:
        mav.signing.secret_key = signing.key
        mav.signing.link_id = signing.link_id
        mav.signing.sign_outgoing = True
    return mav


@settings(max_examples=60, deadline=None)
@given(tick=st.integers(0, 400_000), xs=st.lists(f32, min_size=6, max_size=6),
       zeros=st.booleans(), signed=st.booleans(), sysid=st.integers(1, 255),
       link_id=st.integers(0, 255))
def test_encode_matches_pymavlink_pack(tick: int, xs: list[float], zeros: bool, signed: bool,
                                       sysid: int, link_id: int) -> None:
    signing = SigningConfig(enabled=True, key=KEY, link_id=link_id) if signed else None
    link = Link(sysid, 3, signing=signing)
    ref = _reference(sysid, 3, signing)
    stamps = ScenarioTimestamp()
    last = -1
    for n, (mine, theirs) in enumerate(zip(_messages(tick, xs, zeros),
                                           _messages(tick, xs, zeros), strict=True)):
        t_ns = tick * 20_000_000
        ref.seq = n & 0xFF
        if signing is not None:
            ts = max(stamps(t_ns), last + 1)
            last = ref.signing.timestamp = ts
        expected = theirs.pack(ref)
        assert link.encode(mine, t_ns) == expected, theirs.get_type()
        assert link.seq == (n + 1) & 0xFF
        assert "_pack" not in mine.__dict__


def test_encode_errors_are_codec_errors() -> None:
    link = Link(1)
    msg = codec.tick_message(1)
    msg.tick = -1  # does not fit uint32
    with pytest.raises(CodecError):
        link.encode(msg, 0)
    assert "_pack" not in msg.__dict__
    with pytest.raises(CodecError):
        link.encode(object(), 0)
    assert link.seq == 0 and link.sent == 0
    assert link.encode(codec.tick_message(1), 0) == codec.tick_message(1).pack(
        codec.new_mavlink(1, 1))


def _state_reference(state: np.ndarray, axes: int, tick: int) -> tuple:
    """The fields codec.state_message gave before its in-range fast path: every value
    through codec._f32 (float32 overflow saturates to +-inf, NaN and inf kept)."""
    vals = [codec._f32(v, "state") for v in np.asarray(state, dtype=np.float64).tolist()]
    z, vz = (vals[4], vals[5]) if axes == 3 else (0.0, 0.0)
    return (codec.ms_from_tick(tick, 50), vals[0], vals[2], z, vals[1], vals[3], vz)


wide = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                 st.sampled_from([3.5e38, -3.5e38, 3.4028234663852886e38, 1e300, -1e300]))


@settings(max_examples=300, deadline=None)
@given(axes=st.sampled_from([2, 3]), data=st.data(), tick=st.integers(0, 10**6))
def test_state_message_fields_match_the_per_value_reference(axes: int, data, tick: int) -> None:
    state = np.array(data.draw(st.lists(wide, min_size=2 * axes, max_size=2 * axes)))
    msg = codec.state_message(state, axes, tick, 50)
    got = (msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    want = _state_reference(state, axes, tick)
    assert repr(got) == repr(want)  # repr: NaN equals NaN, -0.0 differs from 0.0


stat = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True), wide)


@settings(max_examples=200, deadline=None)
@given(axes=st.sampled_from([2, 3]), data=st.data(), tick=st.integers(0, 10**6),
       outcome=st.sampled_from(codec.OUTCOMES), candidate=st.integers(0, 255),
       ready=st.booleans(), signed=st.booleans(),
       residuals=st.lists(st.tuples(st.integers(0, 255), stat, stat), max_size=16))
def test_packed_messages_give_their_messages_frames(axes: int, data, tick: int, outcome: str,
                                                    candidate: int, ready: bool, signed: bool,
                                                    residuals: list) -> None:
    """What the loop sends every tick, packed without a message object (codec.Packed), is
    the very frame of the message: state and monitor, unsigned and signed."""
    state = np.array(data.draw(st.lists(wide, min_size=2 * axes, max_size=2 * axes)))
    signing = SigningConfig(enabled=True, key=KEY, link_id=3) if signed else None
    packed, plain = Link(7, signing=signing), Link(7, signing=signing)
    t_ns = tick * 20_000_000
    pairs = [(codec.state_packed(state, axes, tick, 50),
              codec.state_message(state, axes, tick, 50)),
             (codec.monitor_packed(tick, outcome, candidate, ready, residuals),
              codec.monitor_message(tick, outcome, candidate, ready, residuals)),
             (codec.tick_packed(tick), codec.tick_message(tick))]
    for mine, theirs in pairs:
        assert packed.encode(mine, t_ns) == plain.encode(theirs, t_ns)
    assert packed.seq == plain.seq == 3


def test_packed_messages_refuse_what_their_messages_refuse() -> None:
    for call in (lambda f: f(np.zeros(3), 2, 0, 50), lambda f: f(np.zeros(4), 2, -1, 50)):
        for fn in (codec.state_packed, codec.state_message):
            with pytest.raises(CodecError):
                call(fn)
    for tick_fn in (codec.tick_packed, codec.tick_message):
        for bad in (-1, 2**32):
            with pytest.raises(CodecError):
                tick_fn(bad)
    for fn in (codec.monitor_packed, codec.monitor_message):
        with pytest.raises(CodecError):
            fn(1, "bogus", 0, True)
        with pytest.raises(CodecError):
            fn(1, "none", 0, True, [(256, 0.0, 0.0)])


def test_marker_frames_are_fresh_tick_messages_encoded() -> None:
    from bridge.clock import LockstepClock
    from bridge.runtime import AgentLoop

    loop = AgentLoop(duo_plan(), transport=Sink(), clock=LockstepClock(20_000_000))
    ref = Link(1)
    for tick in (0, 1, 255, 256, 70_000, 3):
        loop.link._seq = ref._seq
        frame = loop._marker_frame(tick)
        assert frame == ref.encode(codec.tick_message(tick), tick * 20_000_000)
    with pytest.raises(CodecError):
        loop._marker_frame(-1)
