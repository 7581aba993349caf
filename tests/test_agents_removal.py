"""Removal: accusation book, quorum, timing, refusal of a disconnecting removal."""

from __future__ import annotations

import numpy as np
import pytest
from test_agents_swarm import RATE, lockstep

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.events import Accusation
from agents.graph import cycle, path
from agents.removal import REMOVAL_DELAY_TICKS, RemovalBook, removal_disconnects

PATH_EDGES = ((1, 2), (2, 3), (3, 4), (4, 5), (5, 6))


def test_quorum_one_removes_two_ticks_after_the_accusation() -> None:
    book = RemovalBook(quorum=1)
    book.add(Accusation(1, 2, 100))
    g = cycle(6)
    assert book.next_due(g, 100 + REMOVAL_DELAY_TICKS - 1) is None
    assert book.next_due(g, 100 + REMOVAL_DELAY_TICKS) == 2


def test_quorum_counts_distinct_current_neighbours() -> None:
    g = cycle(6)
    book = RemovalBook(quorum=2)
    book.add(Accusation(1, 2, 100))
    book.add(Accusation(1, 2, 101))  # same accuser twice
    book.add(Accusation(5, 2, 101))  # not a neighbour of 2
    assert book.completion_tick(2, g) is None
    book.add(Accusation(3, 2, 104))
    assert book.completion_tick(2, g) == 104
    assert book.next_due(g, 106) == 2
    # the accuser must still be a neighbour in the current graph
    assert book.completion_tick(2, g.without(3)) is None


def test_late_accusation_applies_at_once() -> None:
    book = RemovalBook(quorum=1)
    book.add(Accusation(3, 2, 50))  # learnt only at tick 80
    assert book.next_due(cycle(6), 80) == 2


def test_disconnecting_removal_detected() -> None:
    assert removal_disconnects(path(6), 3)
    assert not removal_disconnects(path(6), 1)
    assert not removal_disconnects(cycle(6), 2)


def test_removal_that_disconnects_is_refused_and_recorded() -> None:
    swarm = SwarmConfig(edges=PATH_EDGES, graph_name="edges")
    start = 2 * RATE
    run = lockstep(3 * RATE, swarm=swarm, node_attack=(3, start, 3 * RATE, 1.0))
    named = {(o, s) for o, s, _, _ in run.decisions()}
    assert named == {(2, 3), (4, 3)}
    refusals = [
        (i, o.supervisor_output.removal_refused)
        for step in run.history
        for i, o in step.items()
        if o.supervisor_output.removal_refused is not None
    ]
    assert {i for i, _ in refusals} == set(swarm.ids)  # every agent records it, once
    assert len(refusals) == 6 and all(r.node == 3 for _, r in refusals)
    for core in run.cores.values():
        assert core.supervisor.removed == frozenset()
        assert core.supervisor.graph.edges == PATH_EDGES


def test_quorum_two_needs_both_neighbours() -> None:
    run = lockstep(
        5 * RATE, monitor=MonitorConfig(quorum=2), node_attack=(2, 2 * RATE, 5 * RATE, 1.0)
    )
    accusers = {
        o.supervisor_output.accusation.accuser
        for step in run.history
        for o in step.values()
        if o.supervisor_output.accusation is not None
    }
    assert accusers == {1, 3}
    for core in run.cores.values():
        assert core.supervisor.removed == frozenset({2})


def test_the_banks_after_a_removal_are_designed_with_the_bounded_table(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A removal breaks the symmetry (every observer its own design), so the redesign keeps
    its gain table within REDESIGN_TABLE_BYTES (shrunk here so that the hexagon's reaches
    it): a shorter sequence, held from there. The start-up designs are not bounded by it."""
    from agents import supervisor as sup_mod
    from agents.filters import MAX_TABLE_BYTES
    from agents.monitor import design_bank
    from agents.supervisor import Supervisor

    swarm = SwarmConfig()
    vehicle, monitor = VehicleConfig(), MonitorConfig(quorum=1)
    monkeypatch.setattr(sup_mod, "REDESIGN_TABLE_BYTES", 40 * 900)  # ~40 ticks here
    design_bank.cache_clear()
    try:
        sup = Supervisor(1, swarm, vehicle, monitor, RATE)
        assert sup.bank is not None
        start = sup.bank.design
        assert start.sequence_ticks > 40
        x = np.zeros(4)
        for tick in range(REMOVAL_DELAY_TICKS + 2):
            acc = [Accusation(2, 3, 0)] if tick == 0 else []
            sup.step(tick, x, {2: x, 6: x}, {2: True, 6: True}, {}, acc)
        assert sup.removed == {3}
        after = sup.bank.design
        assert after.graph == cycle(6).without(3)
        assert after.filters.gain_table.nbytes <= 40 * 900 < start.filters.gain_table.nbytes
        assert not after.converged
        own = design_bank(1, after.graph, swarm, vehicle, monitor, RATE,
                          table_bytes=MAX_TABLE_BYTES)
        assert own.sequence_ticks > after.sequence_ticks  # what the bound cut
        # the bounded sequence is the unbounded one's start, to the bit
        assert (after.filters.gain_table.tobytes()
                == own.filters.gain_table[: after.sequence_ticks].tobytes())
    finally:
        design_bank.cache_clear()
