"""bridge.link: sans-IO Link encode/receive, hostile input, counters, reencode for attacks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from agents.errors import CodecError
from bridge import codec
from bridge.link import FrameCounters, Link, ReceivedMessage, reencode
from bridge.signing import MAX_TIMESTAMP, Signer, attach_signature, signature_fields

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
TICK_NS = 20_000_000


def _state(k: int):
    return codec.state_message(np.array([float(k), 1.0, 2.0, 3.0]), 2, k, 50)


def _x(r: ReceivedMessage) -> float:
    return float(codec.state_from_message(r.msg, 2)[0])


def _check_sum(c: FrameCounters) -> None:
    parts = c.accepted + c.bad_crc + c.bad_signature + c.stale_timestamp
    parts += c.unsigned + c.malformed + c.own_sysid
    assert c.received == parts, c


def test_seq_advances_per_sender_and_wraps() -> None:
    a, b, rx = Link(1), Link(2), Link(9)
    seqs = []
    for k in range(300):
        for r in rx.receive(a.encode(_state(k), 0) + (b.encode(_state(k), 0) if k < 3 else b""), 0):
            seqs.append((r.sysid, r.msg.get_seq()))
    assert [s for i, s in seqs if i == 1] == [k % 256 for k in range(300)]
    assert [s for i, s in seqs if i == 2] == [0, 1, 2]
    assert a.seq == 300 % 256 and a.sent == 300


def test_received_message_fields() -> None:
    tx, rx = Link(4, 7, signing=SIGNING), Link(5, signing=SIGNING)
    raw = tx.encode(_state(3), 0)
    (r,) = rx.receive(raw, 0)
    assert (r.raw, r.sysid, r.compid, r.signed) == (raw, 4, 7, True)
    assert r.msg.get_signed() and r.msg.get_link_id() == 0
    (u,) = Link(5).receive(raw, 0)  # signing off: signed frames accepted unchecked
    assert u.signed is False
    assert Link(5).counters.as_dict() == dict.fromkeys(
        [
            "received",
            "accepted",
            "bad_crc",
            "bad_signature",
            "stale_timestamp",
            "unsigned",
            "malformed",
            "own_sysid",
        ],
        0,
    )


def test_encode_errors_are_codec_errors() -> None:
    with pytest.raises(CodecError):
        Link(1).encode(codec.dialect.MAVLink_mavguard_tick_message(-1), 0)


@pytest.mark.parametrize("signing", [None, SIGNING], ids=["unsigned", "signed"])
def test_every_hostile_input_lands_in_its_own_counter(signing) -> None:
    genuine = Link(2, signing=signing)
    rx = Link(1, signing=signing)
    t = 0

    def feed(data: bytes) -> list[ReceivedMessage]:
        got = rx.receive(data, t)
        _check_sum(rx.counters)
        return got

    first = genuine.encode(_state(0), t)
    assert [_x(r) for r in feed(first)] == [0.0]
    snapshots = [rx.counters]

    def delta() -> dict[str, int]:
        now, before = rx.counters.as_dict(), snapshots[-1].as_dict()
        snapshots.append(rx.counters)
        return {k: now[k] - before[k] for k in now if now[k] != before[k]}

    rng = np.random.default_rng(5)
    feed(bytes(rng.integers(0, 256, 300, dtype=np.uint8).tolist()).replace(b"\xfd", b"\x00"))
    assert delta() == {"received": 1, "malformed": 1}

    second = genuine.encode(_state(1), t)
    feed(second[: len(second) // 2])  # truncated, then the next genuine frame
    third = genuine.encode(_state(2), t)
    assert [_x(r) for r in feed(third)] == [2.0]
    assert delta() == {"received": 2, "malformed": 1, "accepted": 1}

    bad_crc = bytearray(genuine.encode(_state(3), t))
    bad_crc[12] ^= 0x40
    feed(bytes(bad_crc))
    assert delta() == {"received": 1, "bad_crc": 1}

    feed(Link(1, signing=signing).encode(_state(4), t))
    assert delta() == {"received": 1, "own_sysid": 1}

    if signing is not None:
        fresh = genuine.encode(_state(5), t)
        feed(fresh[:-1] + bytes([fresh[-1] ^ 1]))
        assert delta() == {"received": 1, "bad_signature": 1}

        feed(third)  # replayed
        assert delta() == {"received": 1, "stale_timestamp": 1}

        far = attach_signature(fresh, 0, MAX_TIMESTAMP, b"garbag")
        feed(far)  # far-future timestamp, forged signature
        assert delta() == {"received": 1, "bad_signature": 1}

        keyed_old = Signer(KEY, 0).sign(fresh, 0, timestamp=signature_fields(third)[1])
        feed(keyed_old)  # correctly signed but not newer than the stream
        assert delta() == {"received": 1, "stale_timestamp": 1}

        feed(Link(2).encode(_state(6), t))
        assert delta() == {"received": 1, "unsigned": 1}

    final = genuine.encode(_state(7), t)
    assert [_x(r) for r in feed(final)] == [7.0]
    assert delta() == {"received": 1, "accepted": 1}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(noise=st.binary(max_size=600), signing=st.sampled_from([None, SIGNING]))
def test_random_bytes_never_raise_and_genuine_sender_survives(noise: bytes, signing) -> None:
    genuine = Link(2, signing=signing)
    rx = Link(1, signing=signing)
    rx.receive(noise, 0)
    rx.receive(noise + genuine.encode(_state(1), 0)[:7], 0)
    _check_sum(rx.counters)
    # whatever came before, a few genuine frames get through (resynchronisation)
    got = []
    for k in range(2, 6):
        got += rx.receive(genuine.encode(_state(k), k * TICK_NS), k * TICK_NS)
    assert [_x(r) for r in got][-3:] == [3.0, 4.0, 5.0]
    _check_sum(rx.counters)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mutated_frames_never_raise(data) -> None:
    tx = Link(2, signing=SIGNING)
    rx = Link(1, signing=SIGNING)
    frames = [
        tx.encode(m, 0)
        for m in (
            _state(1),
            codec.heartbeat_message(),
            codec.monitor_message(1, "none", 0, True, [(2, 1.0, 2.0)]),
        )
    ]
    stream = bytearray(b"".join(frames))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(stream) - 1))
        stream[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(stream)))
    rx.receive(bytes(stream[:cut]), 0)
    rx.receive(bytes(stream[cut:]), 0)
    rx.flush(0)
    _check_sum(rx.counters)
    assert rx.counters.accepted <= 3


def test_flush_counts_a_held_back_partial_frame() -> None:
    rx = Link(1)
    raw = Link(2).encode(_state(1), 0)
    assert rx.receive(raw[:20], 0) == []
    assert rx.counters.received == 0
    rx.flush(0)
    assert rx.counters == FrameCounters(received=1, malformed=1)


# ----------------------------------------------------------------- reencode


def _add_bias(msg):
    msg.x += 0.5


@pytest.mark.parametrize("keep_timestamp", [True, False])
def test_reencode_keyed_attacker_resigns(keep_timestamp: bool) -> None:
    tx, rx = Link(2, signing=SIGNING), Link(1, signing=SIGNING)
    frame = tx.encode(_state(1), 0)
    forged = reencode(
        frame, _add_bias, signer=Signer(KEY, 0), t_ns=TICK_NS, keep_timestamp=keep_timestamp
    )
    assert forged[:10] == frame[:10]  # same header: seq, sysid, compid, msgid
    (r,) = rx.receive(forged, TICK_NS)
    assert _x(r) == 1.5 and r.signed
    same_ts = signature_fields(forged)[1] == signature_fields(frame)[1]
    assert same_ts is keep_timestamp


def test_reencode_keyless_attacker_cannot_sign() -> None:
    tx, rx = Link(2, signing=SIGNING), Link(1, signing=SIGNING)
    forged = reencode(tx.encode(_state(1), 0), _add_bias)
    assert rx.receive(forged, 0) == []
    assert rx.counters.bad_signature == 1 and rx.counters.bad_crc == 0
    # without signing on the links the fixed CRC is all it takes
    plain = reencode(Link(2).encode(_state(1), 0), _add_bias)
    (r,) = Link(1).receive(plain, 0)
    assert _x(r) == 1.5


def test_reencode_without_crc_fix_shows_as_crc_error() -> None:
    rx = Link(1)
    forged = reencode(Link(2).encode(_state(1), 0), _add_bias, fix_crc=False)
    assert rx.receive(forged, 0) == []
    assert rx.counters.bad_crc == 1


def test_reencode_replacement_message_and_errors() -> None:
    frame = Link(2).encode(_state(1), 0)
    out = reencode(frame, lambda m: codec.tick_message(99))
    (r,) = Link(1).receive(out, 0)
    assert codec.tick_from_message(r.msg) == 99 and r.sysid == 2
    with pytest.raises(CodecError):
        reencode(frame[:-1], _add_bias)


def test_a_truncated_unit_does_not_take_the_next_units_frame() -> None:
    """A stranger's signed frame cut after its first CRC byte, alone in its datagram, then a
    neighbour's datagram. As one byte stream the next datagram's STX completes the CRC (a
    stranger's payload whose CRC ends in 0xFD: hypothesis found such a case for
    tests/test_receive_properties.py), the genuine frame's first bytes become the cut
    frame's signature, and the genuine frame is lost while the stranger's is accepted. As
    units (``unit=True``, how agents and replay take a datagram's pieces) the cut frame is
    counted malformed at once and the genuine one is accepted."""
    other = SigningConfig(enabled=True, key=bytes(32), link_id=0)
    for k in range(5000):  # a stranger's state whose CRC's second byte is 0xFD (STX)
        signed = Link(66, signing=other).encode(_state(k), TICK_NS)
        end = 10 + signed[1]  # header and payload: the CRC's two bytes follow
        if signed[end + 1] == codec.STX:
            break
    else:
        pytest.fail("no such payload found")
    cut = signed[:end + 1]
    genuine = Link(2).encode(_state(2), TICK_NS)
    stream, units = Link(1), Link(1)
    assert stream.receive_views(cut, TICK_NS) == []
    assert [(r.sysid, _x(r)) for r in stream.receive_views(genuine, TICK_NS)] == [(66, k)]
    assert units.receive_views(cut, TICK_NS, unit=True) == []
    assert units.counters.malformed == 1 and units.counters.received == 1
    assert [(r.sysid, _x(r)) for r in units.receive_views(genuine, TICK_NS, unit=True)] == [
        (2, 2.0)]
    assert units.counters.accepted == 1
    _check_sum(units.counters)
    _check_sum(stream.counters)
