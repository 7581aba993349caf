"""Receive path under hostile input (hypothesis): scanner, Link.receive, AgentLoop.pump.

Every byte handed to the scanner comes out in exactly one item; ``Link.receive`` never
raises and counts each item once (``received == accepted + rejections``); the runtime's
receive loop (``AgentLoop.pump``) files the pieces of ``bridge.framing.split_frames`` by sender;
and a hostile datagram between genuine ones takes nothing from the genuine senders.
The hostile units are those of the live fuzz harness (``tools.fuzz_frames``).
"""

from __future__ import annotations

from collections import Counter
from functools import cache

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from bridge import codec
from bridge.clock import LockstepClock
from bridge.framing import FrameScanner, FrameStatus, split_frames
from bridge.link import Link
from bridge.runtime import AgentLoop, AgentPlan
from tools.fuzz_frames import CLASSES, SPOOF_CLASSES, Hostile, Target, piece_sysid
from tools.fuzz_receive import COUNTERS
from tools.scenario import scenario_from_dict

KEY = bytes(range(32))
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
PERIOD = 20_000_000
FAST = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@cache
def _hostile(seed: int) -> Hostile:
    return Hostile(Target(victim=1, neighbour=2, attacker=66, key=KEY), seed)


def _units(data: st.DataObject, most: int = 6, spoof: bool = True) -> list[bytes]:
    """Hostile units of drawn classes (without the neighbour-sysid ones unless ``spoof``),
    arbitrary bytes and a small oversized mix."""
    gen = _hostile(data.draw(st.integers(0, 3)))
    gen.rng.seed(data.draw(st.integers(0, 2**32)))
    kinds = st.sampled_from([c for c in CLASSES if c != "oversized"
                             and (spoof or c not in SPOOF_CLASSES)] + ["bytes", "big"])
    out = []
    for kind in data.draw(st.lists(kinds, min_size=1, max_size=most)):
        if kind == "bytes":
            out.append(data.draw(st.binary(max_size=300)))
        elif kind == "big":  # oversized, kept small enough for a fast test
            out.append(b"".join(gen.unit(c) for c in CLASSES[:-1]
                                if spoof or c not in SPOOF_CLASSES) * 3)
        else:
            out.append(gen.unit(kind))
    return out


def _state(sysid: int, tick: int) -> object:
    return codec.state_message(np.array([float(sysid), 0.0, 1.0, 0.0]), 2, tick, 50)


def _chunks(data: st.DataObject, stream: bytes) -> list[bytes]:
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    return [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]


def _check_sum(link: Link) -> None:
    c = link.counters.as_dict()
    assert c["received"] == sum(c[k] for k in COUNTERS), c


@FAST
@given(data=st.data())
def test_every_byte_lands_in_exactly_one_scanned_item(data: st.DataObject) -> None:
    stream = b"".join(_units(data))
    scanner = FrameScanner()
    items = []
    for chunk in _chunks(data, stream):
        items += scanner.feed(chunk)
        assert scanner.pending < 2 * codec.MAX_FRAME_LEN
    items += scanner.flush()
    assert b"".join(it.raw for it in items) == stream
    assert all(it.raw for it in items)  # no empty item counted


@FAST
@given(data=st.data(), signing=st.sampled_from([None, SIGNING]))
def test_link_counts_each_item_once_whatever_the_chunking(data: st.DataObject,
                                                          signing: SigningConfig | None) -> None:
    stream = b"".join(_units(data))
    chunks = _chunks(data, stream)
    rx, oracle = Link(1, signing=signing), FrameScanner()
    items = []
    for chunk in chunks:
        rx.receive(chunk, 10**9)
        items += oracle.feed(chunk)
        _check_sum(rx)
        assert rx.pending == oracle.pending
    rx.flush(10**9)
    items += oracle.flush()
    _check_sum(rx)
    c = rx.counters
    assert c.received == len(items)
    valid = sum(it.status is FrameStatus.VALID for it in items)
    assert c.accepted + c.bad_signature + c.stale_timestamp + c.unsigned + c.own_sysid <= valid
    if signing is not None:  # nobody but the replay class holds the key
        replays = set(_hostile(0)._replay) | {f for s in range(1, 4) for f in _hostile(s)._replay}
        accepted = [it.raw for it in items if it.status is FrameStatus.VALID
                    and it.raw in replays]
        assert c.accepted <= len(accepted)


def _trio_loop(signed: bool = True) -> tuple[AgentLoop, list[bytes]]:
    scenario = scenario_from_dict({"name": "trio", "duration_s": 1.0,
                                   "swarm": {"agents": 3, "graph": "complete",
                                             "formation": "circle"},
                                   "signing": {"enabled": signed, "key": KEY.hex()}})
    inbox: list[bytes] = []

    class Inbox:
        def send(self, data: bytes) -> None:
            pass

        def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
            out = inbox[:]
            inbox.clear()
            return out

        def close(self) -> None:
            pass

    plan = AgentPlan.from_scenario(scenario, 1)
    return AgentLoop(plan, transport=Inbox(), clock=LockstepClock(PERIOD)), inbox


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), signed=st.booleans())
def test_agent_loop_pieces_and_counters_under_hostile_datagrams(data: st.DataObject,
                                                                signed: bool) -> None:
    """Unsigned, the swarm cannot tell a neighbour's forged frames from its own: then only
    the classes with a stranger's sysid (66) and arbitrary bytes are sent."""
    loop, inbox = _trio_loop(signed)
    clean, clean_inbox = _trio_loop(signed)
    signing = SIGNING if signed else None
    senders = {2: Link(2, signing=signing), 3: Link(3, signing=signing)}
    sent: list[bytes] = []
    for tick in range(4):
        # the senders sign at 1 s + tick (later than every replayed frame); from tick 1 the
        # genuine streams exist (a replay before a stream's first frame opens the stream,
        # as MAVLink signing specifies)
        t_ns = 10**9 + tick * PERIOD
        genuine = [senders[s].encode(_state(s, tick), t_ns) + senders[s].encode(
            codec.tick_message(tick), t_ns) for s in (2, 3)]
        hostile = _units(data, most=4, spoof=signed) if tick else []
        if len(hostile) > 1 and data.draw(st.booleans()):  # several units in one datagram
            hostile = [b"".join(hostile)]
        batch = hostile + genuine
        order = data.draw(st.permutations(range(len(batch))))
        datagrams = [batch[i] for i in order]
        inbox.extend(datagrams)
        clean_inbox.extend(genuine)
        sent += datagrams
        for agent in (loop, clean):
            agent.broadcast(tick)
            agent.pump(0.0)
            assert agent.waiting_for(tick) == []
            agent.consume_and_step(tick)
        assert loop.assembler.state_tick(2) == tick and loop.assembler.state_tick(3) == tick
        np.testing.assert_array_equal(loop.core.truth, clean.core.truth)
    summary, clean_summary = loop.summary(), clean.summary()
    frames = summary["frames"]
    assert frames["received"] == frames["checked"] + frames["unchecked"]
    assert frames["checked"] == sum(frames[k] for k in COUNTERS)
    if signed:  # nothing hostile is accepted (unsigned, a stranger's CRC-valid frame is)
        assert frames["accepted"] == clean_summary["frames"]["accepted"]
    # pump files split_frames' pieces by their sysid
    pieces = [p for d in sent for p in split_frames(d)]
    by_sysid = Counter(piece_sysid(p) for p in pieces)
    assert frames["own_sysid_ignored"] == by_sysid.pop(1, 0)
    assert {int(k): v for k, v in summary["frames_from"].items()} == dict(by_sysid)
    for key in ("decisions", "alarms", "accusations", "removals"):
        assert summary[key] == clean_summary[key]


def test_a_signed_frame_cut_in_its_signature_does_not_take_the_next_senders_frame() -> None:
    """Found by tools.fuzz_receive: the CRC does not cover the signature block, so a
    signed frame cut inside it (one hostile datagram, held back by the scanner) used to
    be completed by the first 1-13 bytes of the next datagram: the next sender's frame
    was lost (counted bad_signature + malformed)."""
    other_key = SigningConfig(enabled=True, key=bytes(32), link_id=0)
    forged = Link(66, signing=other_key).encode(codec.heartbeat_message(), 0)
    genuine = Link(2, signing=SIGNING).encode(_state(2, 1), 10**9)
    for cut in range(len(forged) - codec.SIGNATURE_LEN, len(forged)):
        rx = Link(1, signing=SIGNING)
        assert rx.receive(forged[:cut], 10**9) == []
        (got,) = rx.receive(genuine, 10**9)
        assert got.raw == genuine
        c = rx.counters
        assert (c.received, c.accepted, c.malformed) == (2, 1, 1)


def test_a_forged_tick_marker_does_not_move_the_barrier() -> None:
    """Found by ``tools.fuzz_receive --forge-markers``: a neighbour's MAVGUARD_TICK signed
    with a wrong key dropped that neighbour from the barrier for every tick up to the
    forged one (a lockstep flood then changed decisions). With signing, only a marker
    signed with the swarm key counts for the barrier."""
    loop, inbox = _trio_loop()
    forger = Link(2, signing=SigningConfig(enabled=True, key=bytes(32), link_id=0))
    inbox.append(forger.encode(codec.tick_message(10**6), 10**9))
    loop.broadcast(0)
    loop.pump(0.0)
    assert loop.waiting_for(0) == [2, 3]
