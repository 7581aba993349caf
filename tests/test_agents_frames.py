"""Designs shared between identical neighbourhoods (agents.monitor.observer_frame).

The bank of observer i is designed in its frame (the rotation or reflection of the ring that
makes i node 1, when the ring's symmetries map the graph onto itself) and shared by
reference with every observer of the same frame problem. These tests pin: which frames the
rule picks; that the frame
problem is the observer's own problem with its nodes relabelled (model, selection and
noise matrices entry for entry; the covariances built by products to rounding: their sums
run in another node order); that the banks share one design by reference; and that a bank
on the shared design gives what a bank on the observer's own, unshared design gives.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents import filters as filt
from agents import monitor as mon
from agents.bank import Bank
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.formation import swarm_graph
from agents.graph import circulant, cycle, from_edges
from agents.isolation import classify
from agents.model import axis_model, initial_states
from agents.noise import noise_model

RATE = 50.0


@pytest.fixture(autouse=True)
def _fresh_memo() -> Any:
    mon.design_bank.cache_clear()
    yield
    mon.design_bank.cache_clear()


def test_the_frames_follow_the_graphs_symmetries() -> None:
    g = circulant(10, [1, 3])
    assert mon.observer_frame(4, g) == {j: (j - 4) % 10 + 1 for j in g.nodes}
    assert mon.observer_frame(1, g) == {j: j for j in g.nodes}
    chord = from_edges(6, [(i, i % 6 + 1) for i in range(1, 7)] + [(1, 3)])
    # only the reflection about node 2 maps it onto itself: 1 and 3 share
    assert (mon._frame_graph(chord, mon.observer_frame(1, chord))
            == mon._frame_graph(chord, mon.observer_frame(3, chord)))
    # (1, 4) on a 6-cycle: the rotation by 3 and two reflections map it onto itself, so
    # 1 and 4 share one frame problem, 2, 3, 5 and 6 another
    diameter = from_edges(6, [(i, i % 6 + 1) for i in range(1, 7)] + [(1, 4)])
    problems = {i: mon._frame_graph(diameter, mon.observer_frame(i, diameter))
                for i in diameter.nodes}
    assert problems[1] == problems[4] != problems[2]
    assert problems[2] == problems[3] == problems[5] == problems[6]
    # after a removal: the reflection about the removed node maps the graph onto itself,
    # so mirrored observers share a frame problem (and the one opposite has its own)
    removed = cycle(6).without(3)
    frames = {i: mon._frame_graph(removed, mon.observer_frame(i, removed, 6))
              for i in removed.nodes}
    assert all(mon.observer_frame(i, removed, 6)[i] == 1 for i in removed.nodes)
    assert frames[2] == frames[4] and frames[1] == frames[5]
    assert len({(f.nodes, f.edges) for f in frames.values()}) == 3
    assert mon.observer_frame(5, removed, 6) in (
        {j: (5 - j) % 6 + 1 for j in removed.nodes}, {j: (j - 5) % 6 + 1 for j in removed.nodes})
    lopsided = from_edges(7, [(i, i % 7 + 1) for i in range(1, 8)] + [(1, 3), (1, 4)])
    assert mon.observer_frame(5, lopsided) == {j: j for j in lopsided.nodes}  # no symmetry


def _problem(observer: int, graph: Any, swarm: SwarmConfig, frame: dict[int, int],
             ) -> filt.FilterProblem:
    vehicle, monitor = VehicleConfig(), MonitorConfig()
    relabelled = mon._frame_graph(graph, frame)
    key = (frame[observer], relabelled, swarm.axes, noise_model(swarm, vehicle), vehicle,
           monitor, RATE, filt.MAX_TABLE_BYTES)
    return filt.prepare(key, {p: j for j, p in frame.items()})


@pytest.mark.parametrize(("graph_name", "agents", "observer", "removed"),
                         [("cycle", 6, 4, None), ("circulant:1,2", 9, 7, None),
                          ("circulant:1,3", 10, 2, None), ("circulant:1,2", 9, 4, 6)])
def test_the_frame_problem_is_the_own_problem_relabelled_exactly(
    graph_name: str, agents: int, observer: int, removed: int | None,
) -> None:
    swarm = SwarmConfig(agents=agents, graph_name=graph_name, formation_name="circle")
    graph = swarm_graph(swarm)
    if removed is not None:
        graph = graph.without(removed)
    frame = mon.observer_frame(observer, graph, agents)
    assert frame[observer] == 1
    own = _problem(observer, graph, swarm, {j: j for j in graph.nodes})
    shared = _problem(observer, graph, swarm, frame)
    assert shared.observer == 1
    assert (shared.graph == graph) == (removed is None)
    # frame filter of each own filter, and each frame state row's own row
    back = {p: j for j, p in frame.items()}
    to_frame = [shared.suspects.index(frame[k]) for k in own.suspects]
    row_of = np.array([2 * graph.index(back[p]) + c for p in shared.graph.nodes for c in (0, 1)])
    assert np.array_equal(shared.phi, own.phi[np.ix_(row_of, row_of)])  # relabelled
    for f, g in enumerate(to_frame):
        # reduced rows: frame rows -> own rows -> positions among the own reduced rows
        red = np.searchsorted(own.reduced_rows[f], row_of[shared.reduced_rows[g]])
        meas = [list(own.meas_rows[f]).index(r) for r in row_of[shared.meas_rows[g]]]
        assert shared.a[g].tobytes() == own.a[f][np.ix_(red, red)].tobytes()
        # Q = G R G^T + ..., P1 = A P0 A^T + ...: products summed in another node order,
        # the same numbers to rounding
        for name in ("q", "p1"):
            got, want = getattr(shared, name)[g], getattr(own, name)[f][np.ix_(red, red)]
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14 * np.abs(want).max())
        assert shared.c[g].tobytes() == own.c[f][np.ix_(meas, red)].tobytes()
        assert shared.r[g].tobytes() == own.r[f][np.ix_(meas, meas)].tobytes()
        assert shared.mx[g].tobytes() == own.mx[f][np.ix_(red, meas)].tobytes()
        assert shared.structure is not None and own.structure is not None
        nodes = red[0::2] // 2
        ln_rr = own.structure[3][f][np.ix_(nodes, nodes)]
        assert shared.structure[3][g].tobytes() == ln_rr.tobytes()
    assert shared.thresholds.tobytes() == own.thresholds.tobytes()


def test_banks_share_one_design_by_reference() -> None:
    swarm = SwarmConfig(agents=12, graph_name="circulant:1,2", formation_name="circle")
    graph = swarm_graph(swarm)
    args = (graph, swarm, VehicleConfig(), MonitorConfig(), RATE)
    banks = mon.design_banks(graph.nodes, *args)
    assert len({id(d.filters) for d in banks.values()}) == 1
    for i in graph.nodes:
        assert mon.design_bank(i, *args) is banks[i]
        assert banks[i].suspects == graph.neighbours(i)
        assert sorted(banks[i].frame_nodes) == list(graph.nodes)
        assert banks[i].frame_nodes[0] == i  # the observer first
    # each bank's own known input: the offsets, relabelled into its frame
    for i in (1, 5):
        d = banks[i]
        w = axis_model(graph, VehicleConfig(), RATE, d.offsets).w
        assert np.array_equal(d.w[d.rows(graph.nodes)], w)
    # a removal leaves the reflection about the removed node: mirrored banks share
    smaller = graph.without(3)
    after = mon.design_banks(smaller.nodes, smaller, *args[1:])
    assert len({id(d.filters) for d in after.values()}) == 6
    assert after[2].filters is after[4].filters and after[8].filters is after[10].filters
    assert after[2].filters is not after[1].filters


def _trajectory(swarm: SwarmConfig, ticks: int) -> np.ndarray:
    """(ticks, N, n) attack-free closed loop, float32-rounded like broadcasts."""
    graph = swarm_graph(swarm)
    from agents.formation import swarm_offsets

    model = axis_model(graph, VehicleConfig(), RATE, swarm_offsets(swarm))
    x0 = initial_states(swarm, 1)
    n, axes = swarm.agents, swarm.axes
    xa = np.stack([x0[:, 2 * a : 2 * a + 2].reshape(-1) for a in range(axes)], axis=1)
    out = np.empty((ticks, n, 2 * axes))
    for t in range(ticks):
        out[t] = xa.reshape(n, 2, axes).transpose(0, 2, 1).reshape(n, 2 * axes)
        xa = model.phi @ xa + model.w
    return out.astype(np.float32).astype(np.float64)


def test_a_bank_on_the_shared_design_gives_what_its_own_design_gives(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Observer 3 of a 9-circulant on the shared (rotated) design and on its own design in
    its own node order: the same statistics up to rounding once the filters are warm, the
    same outcomes every tick, through a drift on UAV-1's broadcast from tick 120. (The
    first ticks, with the large start-up prior, are ill-conditioned: there two roundings
    differ by up to a few per cent. Later the filters' slow formation mode, |z| ~ 0.998,
    accumulates rounding: ~1e-4 relative on statistics far below their threshold; a wrong
    frame, input or order would differ by O(1).)"""
    swarm = SwarmConfig(agents=9, graph_name="circulant:1,2", formation_name="circle")
    graph = swarm_graph(swarm)
    args = (graph, swarm, VehicleConfig(), MonitorConfig(), RATE)
    shared = mon.design_bank(3, *args)
    assert shared.frame_nodes[0] == 3 and shared.order.tolist() != list(range(4))
    mon.design_bank.cache_clear()
    monkeypatch.setattr(mon, "observer_frame", lambda i, g, n=0: {j: j for j in g.nodes})
    own = mon.design_bank(3, *args)
    monkeypatch.undo()
    assert own.frame_nodes == graph.nodes and own.filters is not shared.filters
    assert own.suspects == shared.suspects and own.measured != shared.measured
    ticks = 300
    traj = _trajectory(swarm, ticks)
    traj[120:, 0, 0] += 0.02 * np.arange(ticks - 120)  # UAV-1's broadcast drifts
    banks = (Bank(shared), Bank(own))
    nbrs = shared.suspects
    for t in range(ticks):
        states = {j: traj[t, j - 1] for j in nbrs}
        fresh = {j: True for j in nbrs}
        a, b = (bank.step(traj[t, 2], states, fresh) for bank in banks)
        if t >= shared.warmup_ticks:
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-6 * shared.thresholds[0])
            assert (classify(nbrs, a, shared.thresholds, banks[0].warm)
                    == classify(nbrs, b, own.thresholds, banks[1].warm)), t
        assert banks[0].warm.tolist() == banks[1].warm.tolist()
        assert banks[0].seq_index.tolist() == banks[1].seq_index.tolist()
    # back in the graph's node order, the estimates agree too (far nodes are weakly
    # observed: their estimates carry the early ticks' rounding, ~3e-4 m after 6 s)
    x_shared = banks[0].x_hat[shared.order][:, shared.rows(graph.nodes)]
    np.testing.assert_allclose(x_shared, banks[1].x_hat, rtol=0, atol=1e-3)
