"""InputAssembler: pure, deterministic step inputs from decoded messages."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.events import Accusation
from bridge import codec
from bridge.framing import frame_msgid, frame_sysid, split_frames, split_tagged
from bridge.link import Link
from bridge.protocol import MSGID_STATE, InputAssembler, marker_tick

RATE = 50


def _frames(sender: int, tick: int, state: list[float], *, report: bool = False,
            accuse: int = 0) -> list[bytes]:
    link = Link(sender)
    t_ns = tick * 20_000_000
    msgs = [codec.state_message(np.array(state), 2, tick, RATE)]
    if report:
        msgs.append(codec.monitor_message(tick - 1, "isolated", 3, True, [(3, 12.5, 4.0)]))
    if accuse:
        msgs.append(codec.accusation_message(tick - 1, sender, accuse, "node"))
    msgs.append(codec.tick_message(tick))
    return [link.encode(m, t_ns) for m in msgs]


def _feed(asm: InputAssembler, frames: list[bytes], consumed: int) -> None:
    rx = Link(asm.agent_id)
    for f in frames:
        asm.add(rx.receive(f, consumed * 20_000_000), consumed)


def test_newest_state_per_neighbour_and_freshness() -> None:
    asm = InputAssembler(1, (2, 6), rate_hz=RATE, axes=2)
    _feed(asm, _frames(2, 0, [1.0, 0.5, 2.0, -0.5]), 0)
    _feed(asm, _frames(6, 0, [3.0, 0.0, 4.0, 0.0]), 0)
    got = asm.collect(0)
    assert got.fresh == {2: True, 6: True} and got.missing == ()
    np.testing.assert_array_equal(got.neighbour_states[2], [1.0, 0.5, 2.0, -0.5])
    # tick 1: only agent 2 speaks; 6 is held (same value) and not fresh
    _feed(asm, _frames(2, 1, [1.25, 0.5, 2.0, -0.5]), 1)
    got = asm.collect(1)
    assert got.fresh == {2: True, 6: False} and got.missing == (6,)
    np.testing.assert_array_equal(got.neighbour_states[6], [3.0, 0.0, 4.0, 0.0])
    assert got.neighbour_states[2][0] == 1.25


def test_an_older_stamp_never_replaces_a_newer_state() -> None:
    asm = InputAssembler(1, (2,), rate_hz=RATE, axes=2)
    _feed(asm, _frames(2, 5, [5.0, 0, 0, 0]), 5)
    _feed(asm, _frames(2, 3, [3.0, 0, 0, 0]), 5)  # delayed frame arrives late
    got = asm.collect(5)
    assert got.neighbour_states[2][0] == 5.0 and got.fresh[2]
    assert asm.state_tick(2) == 5


def test_float32_values_come_back_exactly() -> None:
    asm = InputAssembler(1, (2,), rate_hz=RATE, axes=2)
    value = 0.1  # not representable in float32
    _feed(asm, _frames(2, 0, [value, 0, 0, 0]), 0)
    assert asm.collect(0).neighbour_states[2][0] == float(np.float32(value))


def test_reports_and_accusations() -> None:
    asm = InputAssembler(4, (3, 5), rate_hz=RATE, axes=2)
    _feed(asm, _frames(5, 2, [0, 0, 0, 0], report=True, accuse=3), 2)
    _feed(asm, _frames(3, 2, [0, 0, 0, 0], report=True), 2)
    got = asm.collect(2)
    rep = got.neighbour_reports[5]
    assert (rep.sender, rep.tick, rep.outcome, rep.candidate, rep.ready) == (
        5, 1, "isolated", 3, True)
    assert rep.residuals[0].suspect == 3 and rep.residuals[0].statistic == 12.5
    assert got.accusations == (Accusation(accuser=5, suspect=3, tick=1),)
    # accusations are handed over once
    assert asm.collect(3).accusations == ()
    assert 3 in asm.collect(3).neighbour_reports
    assert asm.collect(3, neighbours=(5,)).neighbour_reports.keys() == {5}


def test_accusations_sorted_whatever_the_arrival_order() -> None:
    a = InputAssembler(1, (2, 3), rate_hz=RATE, axes=2)
    b = InputAssembler(1, (2, 3), rate_hz=RATE, axes=2)
    f2 = _frames(2, 4, [0, 0, 0, 0], accuse=6)
    f3 = _frames(3, 4, [0, 0, 0, 0], accuse=6)
    _feed(a, f2 + f3, 4)
    _feed(b, f3 + f2, 4)
    ga, gb = a.collect(4), b.collect(4)
    assert ga.accusations == gb.accusations
    assert [x.accuser for x in ga.accusations] == [2, 3]


def test_own_frames_are_ignored() -> None:
    asm = InputAssembler(2, (1, 3), rate_hz=RATE, axes=2)
    for f in _frames(2, 1, [9.0, 0, 0, 0], accuse=1):
        asm.feed(2, codec.decode_frame(f), 0)
    got = asm.collect(1)
    assert got.neighbour_states == {} and got.accusations == ()
    assert got.missing == (1, 3)


def test_frame_peeking() -> None:
    frames = _frames(7, 300, [0, 0, 0, 0])
    assert [frame_sysid(f) for f in frames] == [7, 7]
    assert frame_msgid(frames[0]) == 32
    assert marker_tick(frames[-1]) == 300 and marker_tick(frames[0]) is None
    zero = Link(7).encode(codec.tick_message(0), 0)  # payload truncated to 1 byte
    assert marker_tick(zero) == 0
    assert frame_sysid(b"\x00junk") == 0 and frame_msgid(b"") == -1


def test_split_frames_of_one_transport_message() -> None:
    frames = _frames(4, 9, [1.0, 2.0, 3.0, 4.0], report=True, accuse=2)
    signed = Link(5, signing=__import__("agents.config").config.SigningConfig(
        enabled=True, key=b"k" * 32)).encode(codec.tick_message(9), 0)
    assert split_frames(b"".join(frames) + signed) == [*frames, signed]
    assert split_frames(frames[0]) == [frames[0]]
    # a cut frame at the end comes out as one chunk, nothing is lost
    blob = frames[0] + frames[1][:7]
    assert split_frames(blob) == [frames[0], frames[1][:7]]
    assert split_frames(b"junk" + frames[0]) == [b"junk" + frames[0]]
    assert split_frames(b"") == []


def _reference_split(data: bytes) -> list[bytes]:
    """The splitting rule written out plainly (not framing's code): whole v2 frames by
    their header's length, then whatever is left as one chunk."""
    out, off = [], 0
    while off < len(data):
        rest = data[off:]
        if len(rest) >= 12 and rest[0] == 0xFD:
            total = 12 + rest[1] + (13 if rest[2] & 1 else 0)
            if total <= len(rest):
                out.append(rest[:total])
                off += total
                continue
        out.append(rest)
        break
    return out


@settings(max_examples=200, deadline=None)
@given(cuts=st.lists(st.integers(0, 80), max_size=6), junk=st.binary(max_size=24),
       head=st.booleans())
def test_split_tagged_tags_are_the_peeks_of_each_piece(cuts: list[int], junk: bytes,
                                                      head: bool) -> None:
    frames = _frames(4, 9, [1.0, 2.0, 3.0, 4.0], report=True, accuse=2)
    blob = b"".join(frames)
    for cut in cuts:  # truncations and junk anywhere
        blob = blob[: len(blob) - cut] + junk if cut % 2 else junk + blob
    data = (b"\xfd" + blob) if head else blob
    tagged = split_tagged(data)
    assert [f for f, _, _ in tagged] == _reference_split(data)
    assert b"".join(f for f, _, _ in tagged) == data
    for frame, sysid, msgid in tagged:
        assert (sysid, msgid) == (frame_sysid(frame), frame_msgid(frame))


def test_out_of_range_fields_are_counted_not_raised() -> None:
    """CRC-valid frames with fields that do not exist (a faulty or hostile sender) must not
    crash the receiver: counted in ``bad_content``, ignored, the next genuine frame used."""
    d = codec.dialect
    bad = [
        d.MAVLink_mavguard_monitor_message(5, 200, 0, 1, 0, [0] * 16, [0.0] * 16, [0.0] * 16),
        d.MAVLink_mavguard_monitor_message(5, 1, 0, 1, 99, [0] * 16, [0.0] * 16, [0.0] * 16),
        d.MAVLink_mavguard_accusation_message(5, 2, 3, 77),
    ]
    asm = InputAssembler(1, rate_hz=RATE, axes=2, history=4)
    tx, rx = Link(2), Link(1)
    for msg in bad:
        asm.add(rx.receive(tx.encode(msg, 0), 0), 5)
    assert asm.bad_content == 3
    good = codec.monitor_message(6, "none", 0, True, [(1, 0.5, 30.0)])
    asm.add(rx.receive(tx.encode(good, 0), 0), 6)
    got = asm.collect(6, (2,))
    assert got.neighbour_reports[2].tick == 6 and got.accusations == ()


def test_non_finite_states_and_corrections_are_refused() -> None:
    """One NaN state would make every filter and the control law of the receivers NaN for
    good: refused and counted like any out-of-range field."""
    asm = InputAssembler(1, rate_hz=RATE, axes=2, history=4)
    tx, rx = Link(2), Link(1)
    asm.add(rx.receive(tx.encode(codec.state_message(np.ones(4), 2, 4, RATE), 0), 0), 4)
    for value in (float("nan"), float("inf")):
        nan = codec.state_message(np.array([value, 0.0, 1.0, 0.0]), 2, 5, RATE)
        asm.add(rx.receive(tx.encode(nan, 0), 0), 5)
    asm.add(rx.receive(tx.encode(codec.held_message(4, [float("nan"), 0.0]), 0), 0), 5)
    assert asm.bad_content == 3
    got = asm.collect(5, (2,))
    assert got.neighbour_states[2].tolist() == [1.0] * 4 and not got.fresh[2]
    assert asm.corrections(4) == ({}, ())


def test_a_nan_broadcast_leaves_the_swarm_flying() -> None:
    """A sender whose broadcast x becomes NaN (keyed re-encoding, CRC fixed) from 2 s on:
    its neighbours refuse those states, see it as missing and isolate it; the swarm's
    states stay finite."""
    import math

    from bridge.inprocess import run_swarm_inprocess
    from bridge.link import reencode
    from bridge.runtime import AgentAttacks
    from tools.scenario import load_scenario

    class NanStage:
        name = "nan-x"

        def process(self, frame: bytes, t_ns: int) -> list[bytes]:
            if t_ns < 2_000_000_000 or frame_msgid(frame) != MSGID_STATE:
                return [frame]

            def poison(msg):  # type: ignore[no-untyped-def]
                msg.x = float("nan")

            return [reencode(frame, poison)]

        def poll(self, t_ns: int) -> list[bytes]:
            return []

        def drain_events(self) -> list:  # type: ignore[type-arg]
            return []

    sc = load_scenario("hexagon")
    out = run_swarm_inprocess(
        sc, attacks=lambda i: AgentAttacks(outbound=[NanStage()] if i == 2 else []))
    for i, s in out.items():
        assert all(math.isfinite(v) for v in s["final_truth"]), i
    assert out[1]["frames"]["bad_content"] > 0 and out[3]["frames"]["bad_content"] > 0
    named = {(d["observer"], d["suspect"]) for s in out.values() for d in s["decisions"]}
    assert named and all(k == 2 for _, k in named)
