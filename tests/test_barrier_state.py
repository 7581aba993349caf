"""bridge.barrier.Barrier: one agent's side of the tick barrier, pure."""

from __future__ import annotations

from bridge.barrier import Barrier


def test_lockstep_waits_for_members_without_marker_or_coverage() -> None:
    b = Barrier([2, 3, 4, 5])
    assert b.waiting_for(0) == [2, 3, 4, 5]
    b.markers[3] = 0
    b.host_mark(0, [4])
    assert b.waiting_for(0) == [2, 5]
    assert b.waiting_for(1) == [2, 3, 4, 5]  # a marker of 0 and coverage of 0 say nothing of 1
    b.markers[2] = 7  # a later marker passes every earlier tick
    assert b.waiting_for(0) == [5]
    b.release(0)
    assert b.covered == {}


def test_given_up_senders_leave_the_barrier_until_covered_again() -> None:
    b = Barrier([2, 3])
    b.give_up([3])
    assert b.waiting_for(4) == [2]
    assert b.waiting_among(4, (2, 3)) == [2]
    b.host_mark(5, [3])  # its host speaks for it again
    assert 3 not in b.silent


def test_planned_gaps_are_not_waited_for_and_noted_once() -> None:
    b = Barrier([2, 3])
    b.gaps = {3: [(10, 20)]}
    assert b.waiting_for(9) == [2, 3]
    assert b.waiting_for(10) == [2] and b.waiting_for(10) == [2]
    assert b.waiting_for(19) == [2] and b.waiting_for(20) == [2, 3]
    assert b.gap_starts == [(3, 10)]


def test_take_put_back_and_drop_by_due_tick() -> None:
    b = Barrier([2])
    q = b.queues[2]
    q.extend([(b"a", 1, -1, 3), (b"b", 1, -1, 4), (b"c", 1, -1, 5)])
    taken = b.take(2)
    assert not q and [e[0] for e in taken] == [b"a", b"b", b"c"]
    b.put_back(2, taken[1:])
    q.appendleft(taken[0])
    assert [e[0] for e in q] == [b"a", b"b", b"c"]
    assert b.drop_through(4) == 2 and [e[0] for e in q] == [b"c"]
