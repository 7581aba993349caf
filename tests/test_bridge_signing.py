"""bridge.signing: MAVLink 2 signing, verify-before-advance, the pymavlink lock-out bug."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import SigningConfig
from agents.errors import CodecError, ConfigError
from bridge import codec
from bridge.link import Link
from bridge.signing import (
    MAX_TIMESTAMP,
    NEW_STREAM_WINDOW,
    ScenarioTimestamp,
    Signer,
    Verdict,
    Verifier,
    attach_signature,
    signature_fields,
    timestamp_from_unix_ns,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=3)
TICK_NS = 20_000_000


def _state(k: int):
    return codec.state_message(np.array([float(k), 0.0, 0.0, 0.0]), 2, k, 50)


def test_timestamp_units_and_epoch() -> None:
    assert timestamp_from_unix_ns(1_420_070_400 * 10**9) == 0
    assert timestamp_from_unix_ns(1_420_070_401 * 10**9) == 100_000
    assert ScenarioTimestamp(5)(TICK_NS) == 5 + 2000


def test_key_must_be_32_bytes() -> None:
    with pytest.raises(ConfigError, match="32 bytes"):
        Signer(b"short")
    with pytest.raises(ConfigError, match="32 bytes"):
        Link(1, signing=SigningConfig(enabled=True, key=b""))


def test_signer_timestamps_are_deterministic_and_strictly_increasing() -> None:
    stamps = []
    for _ in range(2):
        s = Signer(KEY, 0, ScenarioTimestamp(1000))
        stamps.append([s.next_timestamp(t) for t in (0, 0, 0, TICK_NS, TICK_NS, 0)])
    assert stamps[0] == stamps[1] == [1000, 1001, 1002, 3000, 3001, 3002]
    s = Signer(KEY, 0, lambda t: MAX_TIMESTAMP)
    s.next_timestamp(0)
    with pytest.raises(CodecError, match="48-bit"):
        s.next_timestamp(0)


def test_our_signed_frames_equal_pymavlinks_and_pymavlink_accepts_them() -> None:
    link = Link(2, signing=SIGNING, timestamp_source=ScenarioTimestamp(777))
    ours = link.encode(_state(1), 0)
    mav = codec.new_mavlink(2, 1)
    mav.signing.secret_key = KEY
    mav.signing.link_id = 3
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = 777
    assert ours == _state(1).pack(mav)
    assert signature_fields(ours) == (3, 777)
    # Signer.sign on the unsigned frame gives the same bytes
    unsigned = Link(2).encode(_state(1), 0)
    assert Signer(KEY, 3).sign(unsigned, 0, timestamp=777) == ours
    rx = codec.new_mavlink(9, 1)
    rx.signing.secret_key = KEY
    (msg,) = rx.parse_buffer(ours)
    assert msg.get_signed() and rx.signing.goodsig_count == 1


def test_verifier_checks_in_spec_order() -> None:
    tx = Link(2, signing=SIGNING)
    v = Verifier(KEY)
    f1, f2 = tx.encode(_state(1), 0), tx.encode(_state(2), 0)
    assert v.verify(Link(2).encode(_state(1), 0), 0) is Verdict.UNSIGNED
    assert v.verify(f2, 0) is Verdict.OK
    assert v.verify(f1, 0) is Verdict.STALE_TIMESTAMP  # older than the stream's last
    assert v.verify(f2, 0) is Verdict.STALE_TIMESTAMP  # replayed: equal is not newer
    wrong = Link(2, signing=SigningConfig(True, OTHER_KEY, 3)).encode(_state(3), TICK_NS)
    assert v.verify(wrong, 0) is Verdict.BAD_SIGNATURE
    assert v.stream_timestamps == {(2, 1, 3): signature_fields(f2)[1]}


def test_new_stream_window_is_one_minute_behind_the_receivers_clock() -> None:
    base = 10 * NEW_STREAM_WINDOW
    now = ScenarioTimestamp(base)
    old_ok = Link(2, signing=SIGNING, timestamp_source=ScenarioTimestamp(base - NEW_STREAM_WINDOW))
    too_old = Link(
        3, signing=SIGNING, timestamp_source=ScenarioTimestamp(base - NEW_STREAM_WINDOW - 1)
    )
    v = Verifier(KEY, now)
    assert v.verify(old_ok.encode(_state(1), 0), 0) is Verdict.OK
    assert v.verify(too_old.encode(_state(1), 0), 0) is Verdict.STALE_TIMESTAMP
    # an established stream is judged by its own last timestamp only
    assert v.verify(old_ok.encode(_state(2), 0), 0) is Verdict.OK


def _poison(genuine: bytes) -> bytes:
    """A forged frame: the genuine sender's ids, timestamp 2^48-1, garbage signature."""
    link_id, _ = signature_fields(genuine)
    return attach_signature(genuine, link_id, MAX_TIMESTAMP, b"\xde\xad\xbe\xef\x00\x01")


def test_forged_max_timestamp_locks_out_pymavlink_but_not_our_verifier() -> None:
    """THE pymavlink signing bug: check_signature stores the timestamp before verifying."""
    tx = Link(2, signing=SIGNING)
    frames = [tx.encode(_state(k), k * TICK_NS) for k in range(6)]
    poison = _poison(frames[0])

    # pymavlink, signing set up as documented: genuine frames are accepted ...
    theirs = codec.new_mavlink(9, 1)
    theirs.signing.secret_key = KEY
    theirs.robust_parsing = True
    assert [m.get_type() for m in theirs.parse_buffer(frames[0])] == ["LOCAL_POSITION_NED"]
    # ... until one forged frame, after which every genuine frame is refused.
    assert [m.get_type() for m in theirs.parse_buffer(poison)] == ["BAD_DATA"]
    after = [m for f in frames[1:] for m in theirs.parse_buffer(f)]
    assert [m.get_type() for m in after] == ["BAD_DATA"] * 5
    assert theirs.signing.stream_timestamps[(3, 2, 1)] == MAX_TIMESTAMP

    # ours: the forged frame is a bad signature and the genuine sender keeps flowing
    rx = Link(9, signing=SIGNING)
    assert len(rx.receive(frames[0], 0)) == 1
    assert rx.receive(poison, 0) == []
    got = [r for k, f in enumerate(frames[1:], 1) for r in rx.receive(f, k * TICK_NS)]
    assert [codec.state_from_message(r.msg, 2)[0] for r in got] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert all(r.signed for r in got)
    c = rx.counters
    assert (c.accepted, c.bad_signature, c.stale_timestamp) == (6, 1, 0)
    assert rx.verifier is not None
    assert rx.verifier.stream_timestamps[(2, 1, 3)] == signature_fields(frames[-1])[1]


def test_forged_frame_on_a_new_stream_does_not_claim_it() -> None:
    """Even before the genuine sender's first frame, a forgery leaves no stream state."""
    tx = Link(2, signing=SIGNING)
    genuine = tx.encode(_state(0), 0)
    rx = Link(9, signing=SIGNING)
    assert rx.receive(_poison(genuine), 0) == []
    assert rx.verifier is not None and dict(rx.verifier.stream_timestamps) == {}
    assert len(rx.receive(genuine, 0)) == 1
