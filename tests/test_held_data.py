"""The exact model of held data (docs/design.md, "Held data"): a realtime agent that
controlled on a late neighbour state broadcasts the command difference (MAVGUARD_HELD),
the monitors add it to their prediction and run a few ticks behind, so late data cost
no detection."""

from __future__ import annotations

import numpy as np
import pytest

from agents.formation import consensus_input, gain_matrix, offset_state, swarm_offsets
from agents.held import HeldLedger
from agents.supervisor import Supervisor
from bridge import codec
from bridge.inprocess import run_swarm_inprocess
from bridge.link import Link
from bridge.protocol import REALTIME_MONITOR_LAG, InputAssembler, LaggedMonitor, uses_frame
from tools.launcher import late_table
from tools.placement import attack_placement
from tools.scenario import load_scenario, overrides

RATE = 50


def _hexagon():
    return overrides(load_scenario("hexagon"), clock="lockstep")


def test_held_message_round_trip_and_decoded_from_every_sender() -> None:
    frame = Link(4).encode(codec.held_message(123, [1e-3, -2.5e-4]), 0)
    (rm,) = Link(1).receive(frame, 0)
    info = codec.held_from_message(rm.msg, 2)
    assert info.tick == 123
    assert info.du == (np.float32(1e-3), np.float32(-2.5e-4))
    # a swarm-wide message: decoded from a sender that is not a neighbour
    assert uses_frame(frame, frozenset({2, 3, 4, 5, 6}), frozenset({2, 6}))


def test_ledger_gives_the_exact_command_difference() -> None:
    sc = _hexagon()
    ledger = HeldLedger(1, sc.swarm, sc.vehicle)
    believed = np.array([2.0, 0.1, 0.05, -0.02])
    old2, new2 = np.array([1.0, 0.2, 1.7, 0.1]), np.array([1.004, 0.2, 1.702, 0.1])
    x6 = np.array([1.0, 0.0, -1.7, 0.0])
    ledger.controlled(10, believed, {2: old2, 6: x6}, {2: False, 6: True}, (2, 6))
    ledger.controlled(11, believed, {2: new2, 6: x6}, {2: True, 6: True}, (2, 6))
    assert ledger.pending == (10,)
    assert ledger.resolve(lambda j, t: None) == []  # the late state is not in yet
    (got,) = ledger.resolve(lambda j, t: new2 if (j, t) == (2, 10) else None)
    gain = gain_matrix(sc.vehicle, 2)
    offsets = swarm_offsets(sc.swarm)
    h = {j: offset_state(offsets[j - 1]) for j in sc.swarm.ids}
    want = consensus_input(gain, believed, h[1], {2: old2, 6: x6}, h) - consensus_input(
        gain, believed, h[1], {2: new2, 6: x6}, h
    )
    assert got[0] == 10 and np.array_equal(got[1], want) and np.abs(want).max() > 1e-4
    assert ledger.take(10) is not None and ledger.take(10) is None
    # a held value equal to the fresh one costs nothing: no correction
    ledger.controlled(12, believed, {2: new2, 6: x6}, {2: False, 6: True}, (2, 6))
    assert ledger.resolve(lambda j, t: new2) == []
    # a hold whose data do not come in time is given up (the agent flags it instead)
    ledger.controlled(13, believed, {2: new2, 6: x6}, {2: False, 6: True}, (2, 6))
    assert ledger.expire(14) == [(13, (2,))] and ledger.pending == ()


def test_assembler_keeps_stamped_states_and_corrections() -> None:
    asm = InputAssembler(1, rate_hz=RATE, axes=2, history=4)
    rx = Link(1)

    def feed(sender: int, msgs: list, consumed: int) -> None:
        tx = Link(sender)
        for m in msgs:
            asm.add(rx.receive(tx.encode(m, 0), 0), consumed)

    for tick in range(6):
        feed(2, [codec.state_message(np.full(4, float(tick)), 2, tick, RATE)], tick)
    states, fresh = asm.states_at(3, (2, 6))
    assert fresh == {2: True, 6: False} and states[2][0] == 3.0 and 6 not in states
    feed(6, [codec.state_message(np.full(4, 9.0), 2, 1, RATE)], 5)
    states, fresh = asm.states_at(3, (2, 6))
    assert not fresh[6] and states[6][0] == 9.0  # newest older value, not fresh
    feed(4, [codec.held_message(4, [0.5, 0.25])], 5)
    corr, late = asm.corrections(4)
    assert set(corr) == {4} and corr[4].tolist() == [0.5, 0.25] and late == ()
    feed(5, [codec.held_message(3, [0.5, 0.25])], 6)  # after tick 4 was corrected: late
    corr, late = asm.corrections(5)
    assert corr == {} and late == (5,) and asm.late_corrections == 1


def test_a_late_correction_restarts_the_filters_it_touches() -> None:
    sc = _hexagon()
    sup = Supervisor(1, sc.swarm, sc.vehicle, sc.monitor, RATE)
    bank = sup.bank
    assert bank is not None and bank.design.suspects == (2, 6)
    lm = LaggedMonitor(1, sc.swarm, sc.vehicle, 1)
    assert lm.lag == 1
    x = np.zeros(4)
    states = {2: x, 6: x}
    fresh = {2: True, 6: True}
    for tick in range(3):
        sup.step(tick, x, states, fresh, {}, [])
    assert (bank.seq_index >= 0).all()
    sup.step(3, x, states, fresh, {}, [], uncorrected=(2,))
    # the filter decoupled from UAV-2 keeps running; the other one restarted
    assert bank.seq_index[bank.design.suspects.index(2)] >= 3
    assert bank.seq_index[bank.design.suspects.index(6)] == 0


def _decisions(summaries: dict) -> list[tuple[int, int, int]]:
    return sorted((d["observer"], d["suspect"], d["tick"])
                  for s in summaries.values() for d in s["decisions"])


def _alarms(summaries: dict) -> list[tuple[int, int, str]]:
    return sorted((a["observer"], a["tick"], a["kind"])
                  for s in summaries.values() for a in s["alarms"])


@pytest.mark.parametrize("name", ["comm-bias", "hexagon"])
def test_late_inputs_cost_no_detection_with_the_lagged_monitor(name: str) -> None:
    """2 % of (receiver, sender, tick) deliveries come a tick late, deterministically:
    the lagged monitor with corrections makes the same decisions as lockstep without
    late data; the monitor on held data (lag 0, the flag-and-restart rules) does not."""
    sc = overrides(load_scenario(name), clock="lockstep")
    table = late_table(sc.swarm.agents, sc.ticks, 0.02, 0)

    def late(receiver: int, sender: int, tick: int) -> bool:
        return bool(table[receiver, sender, tick])

    attacks = attack_placement(sc)
    clean = run_swarm_inprocess(sc, attacks=attacks)
    lagged = run_swarm_inprocess(sc, attacks=attacks, late=late,
                                 monitor_lag=REALTIME_MONITOR_LAG)
    held = sum(s["runtime"]["missing_inputs"] for s in lagged.values())
    assert held > 100  # the emulation did hold data
    assert sum(s["runtime"]["held_sent"] for s in lagged.values()) > 0.8 * held
    assert all(s["runtime"]["held_uncorrected"] == 0 for s in lagged.values())
    assert _decisions(lagged) == _decisions(clean)
    assert _alarms(lagged) == _alarms(clean)
    if name == "hexagon":
        assert _decisions(clean) == [] and _alarms(clean) == []
    if name == "comm-bias":
        assert {o for o, k, _ in _decisions(clean) if k == 2} == {1, 3}
        unlagged = run_swarm_inprocess(sc, attacks=attacks, late=late, monitor_lag=0)
        assert _decisions(unlagged) != _decisions(clean)


def test_held_messages_are_ignored_without_a_lag_and_bounded_with_one() -> None:
    rx = Link(1)
    tx = Link(4)
    lockstep = InputAssembler(1, rate_hz=RATE, axes=2)
    lockstep.add(rx.receive(tx.encode(codec.held_message(3, [0.5, 0.25]), 0), 0), 0)
    assert lockstep.corrections(3) == ({}, ())
    lagged = InputAssembler(1, rate_hz=RATE, axes=2, history=9)
    for tick in range(1000, 1200):  # a flood of future ticks (junk)
        lagged.add(rx.receive(tx.encode(codec.held_message(tick, [0.5, 0.25]), 0), 0), 0)
    lagged.add(rx.receive(tx.encode(codec.held_message(7, [0.5, 0.25]), 0), 0), 0)
    assert len(lagged._held) <= 64
    corr, _ = lagged.corrections(7)
    assert set(corr) == {4}
