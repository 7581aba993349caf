"""Bounded per-stream state on the receive path: an identity flood costs a Link bounded
memory and never evicts, nor locks out, a live genuine stream."""

from __future__ import annotations

import tracemalloc

import numpy as np

from agents.config import SigningConfig
from bridge import codec
from bridge.framing import pack_header
from bridge.link import Link
from bridge.signing import (
    MAX_STREAMS,
    NEW_STREAM_WINDOW,
    TIMESTAMP_UNIT_NS,
    ScenarioTimestamp,
    Verdict,
    Verifier,
    compute_signature,
)

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
BASE = ScenarioTimestamp()(0)
TICK_NS = 20_000_000
FLOOD = 20_000
"""Identities per flood here (more than MAX_STREAMS); the README gives a 100 000 run."""
_HEARTBEAT = codec.dialect.MAVLINK_MSG_ID_HEARTBEAT
_PAYLOAD = bytes(codec.heartbeat_message().pack(codec.new_mavlink(9, 1)))[10:-2]
_EXTRA = codec.crc_extra(_HEARTBEAT)


def _identity(i: int) -> tuple[int, int, int]:
    """The i-th (sysid, compid, link_id) triple of the flood (sysids 10..250)."""
    return 10 + i % 241, (i // 241) % 256, (i // (241 * 256)) % 256


def _heartbeat(sysid: int, compid: int, link: int, ts: int, key: bytes | None) -> bytes:
    """A signed HEARTBEAT of (sysid, compid) on ``link`` at ``ts``; the signature is the
    key's when ``key`` is given, else six zero bytes (no key made it)."""
    body = pack_header(len(_PAYLOAD), codec.IFLAG_SIGNED, 0, sysid, compid,
                       _HEARTBEAT) + _PAYLOAD
    assert _EXTRA is not None
    frame = body + codec.frame_crc(body, _EXTRA).to_bytes(2, "little")
    frame += bytes((link,)) + ts.to_bytes(6, "little")
    return frame + (compute_signature(key, frame) if key is not None else bytes(6))


def _genuine_sender() -> Link:
    return Link(7, signing=SIGNING, timestamp_source=ScenarioTimestamp())


def _state(k: int):
    return codec.state_message(np.array([float(k), 0.0, 0.0, 0.0]), 2, k, 50)


def _flood_memory(key: bytes | None) -> tuple[int, Link, list[bool]]:
    """Grow of traced memory of a receiving Link over a flood of FLOOD identities
    (signed with ``key``, or forged), with a genuine stream's frame every 1000."""
    rx = Link(1, signing=SIGNING)
    tx = _genuine_sender()
    assert rx.receive(tx.encode(_state(0), 0), 0)
    genuine: list[bool] = []
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(FLOOD):
            t_ns = i * 50_000  # the flood spans 1 s of scenario time
            sysid, compid, link = _identity(i)
            rx.receive(_heartbeat(sysid, compid, link, BASE + i + 1, key), t_ns)
            if i % 1000 == 999:
                genuine.append(bool(rx.receive(tx.encode(_state(i), t_ns), t_ns)))
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    return grown, rx, genuine


def test_a_forged_identity_flood_adds_no_stream_state() -> None:
    grown, rx, genuine = _flood_memory(None)
    assert rx.verifier is not None
    assert list(rx.verifier.stream_timestamps) == [(7, 1, 0)]
    assert rx.counters.bad_signature == FLOOD
    assert all(genuine) and len(genuine) == FLOOD // 1000
    assert grown < 64 * 1024, grown


def test_a_keyed_identity_flood_is_bounded_and_keeps_the_genuine_stream() -> None:
    grown, rx, genuine = _flood_memory(KEY)
    assert rx.verifier is not None
    streams = rx.verifier.stream_timestamps
    assert len(streams) == MAX_STREAMS
    assert (7, 1, 0) in streams  # the live genuine stream was never evicted
    assert all(genuine) and len(genuine) == FLOOD // 1000
    assert rx.verifier.refused_full == FLOOD - (MAX_STREAMS - 1)
    c = rx.counters
    assert c.received == c.accepted + c.rejected + c.malformed + c.own_sysid
    assert grown < 2 * 1024 * 1024, grown  # MAX_STREAMS entries: well under 2 MB


def test_only_idle_streams_are_evicted_and_their_replays_stay_refused() -> None:
    v = Verifier(KEY, max_streams=3)
    old = _heartbeat(20, 1, 0, BASE, KEY)
    assert v.verify(old, 0) is Verdict.OK
    assert v.verify(_heartbeat(21, 1, 0, BASE, KEY), 0) is Verdict.OK
    live_t = (NEW_STREAM_WINDOW + 10) * TIMESTAMP_UNIT_NS
    live_ts = ScenarioTimestamp()(live_t)
    assert v.verify(_heartbeat(22, 1, 0, live_ts, KEY), live_t) is Verdict.OK
    # full; 20 and 21 are idle for more than the window, 22 is live
    t = live_t + TICK_NS
    assert v.verify(_heartbeat(23, 1, 0, live_ts + 1, KEY), t) is Verdict.OK
    assert set(v.stream_timestamps) == {(22, 1, 0), (23, 1, 0)} and v.evicted == 2
    # the evicted stream's recorded frame is refused as a too-old new stream
    assert v.verify(old, t) is Verdict.STALE_TIMESTAMP
    assert v.verify(_heartbeat(24, 1, 0, live_ts + 2, KEY), t) is Verdict.OK
    # full of live streams: a new one is refused, the live ones keep going
    assert v.verify(_heartbeat(25, 1, 0, live_ts + 3, KEY), t) is Verdict.STALE_TIMESTAMP
    assert v.refused_full == 1
    assert v.verify(_heartbeat(22, 1, 0, live_ts + 4, KEY), t) is Verdict.OK
