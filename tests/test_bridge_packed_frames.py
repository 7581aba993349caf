"""The send path that packs payloads straight into their struct and frames them from the
link's own state: the same bytes, seq, signing timestamps and errors as the messages."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from agents.errors import CodecError
from bridge import codec
from bridge.link import Link

SIGNING = SigningConfig(enabled=True, key=bytes(range(32)), link_id=3)
STATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                  st.sampled_from([math.nan, 3.5e38, -3.5e38, 1e39, 0.0]))


@settings(max_examples=150, deadline=None)
@given(st.integers(-1, 2**32), st.sampled_from([*codec.OUTCOMES, "nonsense"]),
       st.integers(-1, 256), st.booleans(),
       st.lists(st.tuples(st.integers(-1, 256), STATS, STATS), max_size=17))
def test_monitor_packed_frames_as_monitor_message(tick, outcome, candidate, ready,
                                                  residuals) -> None:
    try:
        msg = codec.monitor_message(tick, outcome, candidate, ready, residuals)
    except CodecError as exc:
        with pytest.raises(CodecError) as got:
            codec.monitor_packed(tick, outcome, candidate, ready, residuals)
        assert str(got.value) == str(exc)
        return
    packed = codec.monitor_packed(tick, outcome, candidate, ready, residuals)
    assert Link(4).encode(packed, 0) == Link(4).encode(msg, 0)


@pytest.mark.parametrize("signing", [None, SIGNING])
def test_encode_payload_is_encode(signing) -> None:
    """Frames interleaved from both paths: the same bytes, seq and timestamps as a link
    that encodes every one as a message."""
    fast, slow = Link(7, 2, signing=signing), Link(7, 2, signing=signing)
    for k in range(300):  # seq wraps
        t_ns = (k // 3) * 20_000_000
        if k % 3 == 0:
            frame = fast.encode_payload(codec.TICK_ID, codec.TICK_CRC_EXTRA,
                                        codec.tick_payload(k, k % 7), t_ns)
        elif k % 3 == 1:
            frame = fast.encode(codec.tick_packed(k, 0), t_ns)
        else:
            frame = fast.encode(codec.heartbeat_message(), t_ns)
        want = slow.encode(codec.tick_message(k, k % 7 if k % 3 == 0 else 0)
                           if k % 3 != 2 else codec.heartbeat_message(), t_ns)
        assert frame == want
    assert (fast.seq, fast.sent) == (slow.seq, slow.sent) == (300 % 256, 300)
