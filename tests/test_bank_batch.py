"""Banks stepped as one (agents/bank_batch.py) leave every output and state bit for bit as
the same banks stepped one by one."""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import pytest

from agents import bank_batch
from agents.bank import Bank
from agents.bank_batch import BankStep, step_banks
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.formation import swarm_graph, swarm_offsets
from agents.monitor import design_bank

RATE = 50.0


def _banks(swarm: SwarmConfig, monitor: MonitorConfig) -> tuple[list[Bank], list[Bank]]:
    graph = swarm_graph(swarm)
    designs = [design_bank(i, graph, swarm, VehicleConfig(), monitor, RATE)
               for i in graph.nodes]
    return [Bank(d) for d in designs], [Bank(d) for d in designs]


def _state(b: Bank) -> list[Any]:
    seq, var = b._seq, b._seq_var
    return [b.x_hat.copy(), b.previous_estimates(), b.last_chi2.copy(),
            b.last_sequential.copy(), b.evidence.copy(), b.seq_index.copy(), b.ticks,
            b.last_ready, b.all_warm, b._uniform, b._steady,
            None if b._undecided is None else b._undecided.copy(),
            None if seq is None else (seq._sums.copy(), seq._pos, seq.count.copy(),
                                      seq.last.copy()),
            None if var is None else (var._g.copy(), var.last.copy())]


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and np.array_equal(a, b, equal_nan=True))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _ring(agents: int, graph: str, radius_m: float) -> SwarmConfig:
    return SwarmConfig(agents=agents, graph_name=graph, formation_name="circle",
                       radius_m=radius_m)


CASES = [
    ("cycle-8", _ring(8, "cycle", 3.0), MonitorConfig(), None),
    ("circulant-10", _ring(10, "circulant:1,2", 3.5), MonitorConfig(), None),
    ("cycle-8 one-shot", _ring(8, "cycle", 3.0), MonitorConfig(sequential=False), None),
    # Phi X over Phi's blocks (agents.blocked: N >= 48 on a cycle), in the time-varying phase
    ("cycle-48 blocked", _ring(48, "cycle", 16.0), MonitorConfig(), 160),
]


@pytest.mark.parametrize(("label", "swarm", "monitor", "ticks"), CASES, ids=[c[0] for c in CASES])
def test_stacked_steps_equal_one_by_one(label: str, swarm: SwarmConfig,
                                        monitor: MonitorConfig, ticks: int | None) -> None:
    """A flight of noisy states through the gain sequence into the steady state (or
    ``ticks`` of it), then held data, corrections and restarts: every statistic and every
    piece of bank state, every tick, as one by one; and the steps between went through the
    stacked path."""
    alone, stacked = _banks(swarm, monitor)
    if label.endswith("blocked"):
        assert stacked[0]._blocked_fast is not None  # the case's premise
    t_len = alone[0].design.filters.gain_table.shape[0]
    offsets = swarm_offsets(swarm)
    rng = np.random.default_rng(3)
    if ticks is None:
        ticks = t_len + 100  # through the time-varying phase into the steady state
    grouped = 0
    real = bank_batch._step_group

    def counting(banks: list[Bank], values: list[list[np.ndarray]]) -> Any:
        nonlocal grouped
        got = real(banks, values)
        grouped += 0 if got is None else len(banks)
        return got

    bank_batch._step_group = counting  # type: ignore[assignment]
    try:
        for t in range(ticks):
            states = {j: np.array([offsets[j - 1][0], 0.0, offsets[j - 1][1], 0.0])
                      + rng.normal(0.0, 0.01, 4) for j in swarm.ids}
            requests = []
            for a, b in zip(alone, stacked, strict=True):
                d = a.design
                # the last 40 ticks: held data, corrections and a restart here and there
                late = t >= ticks - 40
                stale = [d.suspects[0]] if late and (t + d.observer) % 7 == 0 else []
                corr = ({d.suspects[-1]: np.full(2, 0.01)}
                        if late and (t + d.observer) % 5 == 0 else None)
                if late and t % 13 == 7 and d.observer == 2:
                    a.reinitialise()
                    b.reinitialise()
                vals = [states[d.observer]] + [states[k] for k in d.suspects]
                want = a.step_values(list(vals), list(stale), corr)
                requests.append((want, BankStep(b, list(vals), list(stale), corr)))
            got = step_banks([r for _, r in requests])
            for (want, _), stats, a, b in zip(requests, got, alone, stacked, strict=True):
                assert _equal(want, stats), (label, t, a.design.observer)
                assert _equal(_state(a), _state(b)), (label, t, a.design.observer)
    finally:
        bank_batch._step_group = real  # type: ignore[assignment]
    # every tick from the first after the start (the warm-up and the sequential sums'
    # filling included) on to the perturbations
    assert grouped >= (ticks - 40 - 1) * len(alone), grouped


def test_a_group_that_does_not_stack_exactly_goes_one_by_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Where this numpy and BLAS would not give the same bits stacked, nothing is stacked."""
    swarm = SwarmConfig(agents=8, graph_name="cycle", formation_name="circle", radius_m=3.0)
    alone, stacked = _banks(swarm, MonitorConfig())
    monkeypatch.setattr(bank_batch, "_EXACT", {})
    monkeypatch.setattr(bank_batch, "_stacks_exactly", lambda bank, k: False)
    calls: list[int] = []
    monkeypatch.setattr(bank_batch, "_step_group",
                        lambda banks, values: calls.append(len(banks)))
    offsets = swarm_offsets(swarm)
    for _ in range(3):
        states = {j: np.array([offsets[j - 1][0], 0.0, offsets[j - 1][1], 0.0])
                  for j in swarm.ids}
        reqs = [BankStep(b, [states[b.design.observer]] + [states[k]
                                                         for k in b.design.suspects], [],
                         None) for b in stacked]
        want = [a.step_values(list(r.values), [], None) for a, r in zip(alone, reqs,
                                                                         strict=True)]
        got = step_banks(reqs)
        assert all(_equal(w, g) for w, g in zip(want, got, strict=True))
    assert calls == []


def test_the_exactness_check_holds_here() -> None:
    """On this machine's numpy and BLAS the stacked products are the one-by-one bits (if
    this fails, nothing is stacked here: correct, but the batching is lost)."""
    banks, _ = _banks(_ring(24, "circulant:1,2", 8.0), MonitorConfig())
    assert bank_batch._stacks_exactly(banks[0], 12)


def test_the_exactness_check_of_a_dead_design_is_not_taken_for_a_new_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The check is kept per design object: a new design at the address of a dead one (whose
    check said no) is checked afresh."""
    banks, _ = _banks(_ring(8, "cycle", 3.0), MonitorConfig())
    fd = banks[0].design.filters

    class Gone:
        pass

    dead = Gone()
    ref = weakref.ref(dead)
    del dead
    monkeypatch.setattr(bank_batch, "_EXACT", {id(fd): (ref, {len(banks): False})})
    calls: list[int] = []
    monkeypatch.setattr(bank_batch, "_stacks_exactly",
                        lambda bank, k: calls.append(k) is None)
    assert bank_batch._exact(banks[0], len(banks)) and calls == [len(banks)]
    assert bank_batch._exact(banks[0], len(banks)) and calls == [len(banks)]  # kept
