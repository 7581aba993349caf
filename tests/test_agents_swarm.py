"""Six AgentCores stepped together in-process (lockstep, no sockets): the paper's cases.

The helper plays the runtime of docs/design.md: at tick k every agent broadcasts its
believed state (an outbound bias attack is added to what the *neighbours* receive), its
report of tick k-1 and its new accusations; every agent then steps on the tick-k data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.core import AgentCore, TickInputs, TickOutputs
from agents.events import Accusation, Report
from agents.formation import formation_error, swarm_offsets
from agents.graph import is_connected
from agents.supervisor import Supervisor

RATE = 50
ATTACKED = 2


@dataclass
class Run:
    cores: dict[int, AgentCore]
    history: list[dict[int, TickOutputs]] = field(default_factory=list)
    sent: list[dict[int, np.ndarray]] = field(default_factory=list)
    """Per tick, what each agent broadcast (after an outbound attack)."""

    def decisions(self) -> list[tuple[int, int, int, str]]:
        return [
            (
                o.supervisor_output.decision.observer,
                o.supervisor_output.decision.suspect,
                o.supervisor_output.decision.tick,
                o.supervisor_output.decision.cls,
            )
            for step in self.history
            for o in step.values()
            if o.supervisor_output.decision is not None
        ]

    def alarms(self) -> list[tuple[int, int, str]]:
        return [
            (a.observer, a.tick, a.kind)
            for step in self.history
            for o in step.values()
            if (a := o.supervisor_output.alarm) is not None
        ]

    def outputs(self, agent: int) -> list:  # type: ignore[type-arg]
        return [step[agent].supervisor_output for step in self.history]


def lockstep(
    ticks: int,
    *,
    swarm: SwarmConfig | None = None,
    vehicle: VehicleConfig | None = None,
    monitor: MonitorConfig | None = None,
    seed: int = 1,
    node_attack: tuple[int, int, int, float] | None = None,
    bias: tuple[int, int, float] | None = None,
    stale: Callable[[int, int, int], bool] | None = None,
) -> Run:
    """Step all agents for ``ticks`` ticks.

    node_attack : (target, start_tick, stop_tick, m/s^2 on x).
    bias : (target, start_tick, metres added to the broadcast x).
    stale : (tick, receiver, sender) -> True to deliver the previous value as not fresh.
    """
    swarm = swarm or SwarmConfig()
    vehicle = vehicle or VehicleConfig()
    monitor = monitor or MonitorConfig()
    cores = {i: AgentCore(i, swarm, vehicle, monitor, RATE, seed) for i in swarm.ids}
    run = Run(cores)
    reports: dict[int, Report] = {}
    older_reports: dict[int, Report] = {}
    accusations: list[Accusation] = []
    previous: dict[int, np.ndarray] = {}
    for tick in range(ticks):
        sent = {}
        for i, core in cores.items():
            value = core.believed.copy()
            if bias is not None and i == bias[0] and tick >= bias[1]:
                value[0] += bias[2]
            sent[i] = value
        outs: dict[int, TickOutputs] = {}
        new_acc: list[Accusation] = []
        for i, core in cores.items():
            nbrs = core.supervisor.neighbours
            states, fresh = {}, {}
            got_reports = {j: reports[j] for j in nbrs if j in reports}
            for j in nbrs:
                if stale is not None and stale(tick, i, j) and j in previous:
                    # late frames: the held state and, with it, the sender's older report
                    states[j], fresh[j] = previous[j], False
                    if j in older_reports:
                        got_reports[j] = older_reports[j]
                    else:
                        got_reports.pop(j, None)
                else:
                    states[j], fresh[j] = sent[j], True
            dist = None
            if node_attack is not None and i == node_attack[0]:
                if node_attack[1] <= tick < node_attack[2]:
                    dist = np.array([node_attack[3], 0.0])
            out = core.step(
                TickInputs(
                    tick,
                    states,
                    fresh,
                    got_reports,
                    list(accusations),
                    dist,
                )
            )
            outs[i] = out
            if out.supervisor_output.accusation is not None:
                new_acc.append(out.supervisor_output.accusation)
        previous = sent
        run.sent.append(sent)
        older_reports = reports
        reports = {i: o.supervisor_output.report for i, o in outs.items()}
        accusations = new_acc
        run.history.append(outs)
    return run


# ------------------------------------------------------------------ attack-free


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_attack_free_names_nobody(seed: int) -> None:
    run = lockstep(6 * RATE, seed=seed)
    assert run.decisions() == [] and run.alarms() == []
    for i in run.cores:
        outs = run.outputs(i)
        ready = next(t for t, o in enumerate(outs) if o.ready)
        assert ready < RATE  # monitor ready within 1 s
        ratios = [r.statistic / r.threshold for o in outs[ready:] for r in o.residuals]
        assert max(ratios) < 0.1


def test_deterministic_for_a_seed() -> None:
    a = lockstep(60, seed=4, node_attack=(2, 30, 60, 1.0))
    b = lockstep(60, seed=4, node_attack=(2, 30, 60, 1.0))
    for sa, sb in zip(a.history, b.history, strict=True):
        for i in sa:
            assert np.array_equal(sa[i].believed, sb[i].believed)
            assert sa[i].supervisor_output == sb[i].supervisor_output or all(
                np.isnan(x.statistic) and np.isnan(y.statistic) or x == y
                for x, y in zip(
                    sa[i].supervisor_output.residuals,
                    sb[i].supervisor_output.residuals,
                    strict=True,
                )
            )


def test_missing_inputs_raise_no_alarm() -> None:
    """Replay UAV-1's inputs of an attack-free run into a fresh Supervisor with UAV-2's value
    held (fresh=False) every 7th tick: predict-only, re-initialise, no false alarm."""
    run = lockstep(5 * RATE)
    sup = Supervisor(1, SwarmConfig(), VehicleConfig(), MonitorConfig(), RATE)
    held = None
    tested = 0
    for tick, sent in enumerate(run.sent):
        own = sent[1]
        states = {j: sent[j] for j in (2, 6)}
        fresh = {2: True, 6: True}
        if tick % 7 == 3 and held is not None:
            states[2], fresh[2] = held, False
        held = sent[2]
        out = sup.step(tick, own, states, fresh, {}, [])
        assert out.decision is None and out.alarm is None
        tested += sum(np.isfinite(r.statistic) for r in out.residuals)
        if tick % 7 == 3 and tick > 10:
            assert all(np.isnan(r.statistic) for r in out.residuals if r.suspect == 6)
    assert tested > 300


def test_control_on_held_values_names_nobody() -> None:
    """A receiver that controls on a held value leaves the model: it flags itself in its report,
    the agents restart their filters as the wave passes, and nobody is named."""
    for period in (7, 3):
        run = lockstep(5 * RATE, stale=lambda t, i, j, p=period: i == 1 and j == 2 and t % p == 3)
        assert run.decisions() == [] and run.alarms() == []


@pytest.mark.parametrize(("rate", "seed"), [(0.01, 1), (0.01, 3), (0.05, 2)])
def test_random_late_frames_name_nobody(rate: float, seed: int) -> None:
    """Realtime-like deadline misses: each (tick, receiver, sender) late with probability
    ``rate`` (held state, and the sender's older report). No decision, no alarm."""
    late = np.random.default_rng(seed).random((6 * RATE, 7, 7)) < rate
    run = lockstep(6 * RATE, seed=seed, stale=lambda t, i, j: bool(late[t, i, j]))
    assert run.decisions() == [] and run.alarms() == []


def test_missing_neighbour_isolated_as_comm_and_removed() -> None:
    """UAV-2's states stop arriving anywhere (frames rejected / jammed) from 2 s."""
    start = 2 * RATE
    run = lockstep(4 * RATE, stale=lambda t, i, j: j == ATTACKED and t >= start)
    dec = run.decisions()
    assert {(o, s) for o, s, _, _ in dec} == {(1, ATTACKED), (3, ATTACKED)}
    timeout = round(MonitorConfig().missing_timeout_s * RATE)
    for _, _, t, cls in dec:
        assert cls == "comm" and t == start + timeout - 1 + MonitorConfig().persistence_ticks - 1
    for core in run.cores.values():
        assert core.supervisor.removed == frozenset({ATTACKED})


# ------------------------------------------------------------------ paper attacks


def _raw_runs(outs: list, candidate: int) -> int:  # type: ignore[type-arg]
    best = cur = 0
    for o in outs:
        cur = cur + 1 if (o.report.outcome == "isolated" and o.candidate == candidate) else 0
        best = max(best, cur)
    return best


def test_node_attack_isolated_by_uav1() -> None:
    start, stop = int(0.5 * RATE), 4 * RATE
    run = lockstep(
        5 * RATE, monitor=MonitorConfig(remove=False), node_attack=(ATTACKED, start, stop, 1.0)
    )
    dec = run.decisions()
    by_observer = {(o, s): (t, c) for o, s, t, c in dec}
    assert set(by_observer) == {(1, ATTACKED), (3, ATTACKED)}  # nobody else is ever named
    t1, cls = by_observer[(1, ATTACKED)]
    assert cls == "node" and start < t1 <= start + 3
    # UAV-1's residuals: decoupled filter at the floor, the other far above, during the attack
    outs = run.outputs(1)
    during = outs[start + 2 : stop]
    dec_ratio = max(o.residuals[0].statistic / o.residuals[0].threshold for o in during)
    other = min(o.residuals[1].statistic / o.residuals[1].threshold for o in during)
    assert dec_ratio < 0.1 and other > 100
    # node 4 (two hops) does not name UAV-3 ...
    assert not any(o == 4 and s == 3 for o, s, _, _ in dec)
    # ... although its raw pattern does, for longer than the persistence window: the
    # suspect-consistency rule is what keeps it from a false isolation
    assert _raw_runs(run.outputs(4), 3) >= MonitorConfig().persistence_ticks


def test_outbound_bias_isolated_as_comm() -> None:
    start = 4 * RATE
    run = lockstep(5 * RATE, monitor=MonitorConfig(remove=False), bias=(ATTACKED, start, 0.5))
    dec = run.decisions()
    assert {(o, s) for o, s, _, _ in dec} == {(1, ATTACKED), (3, ATTACKED)}
    for _, _, t, cls in dec:
        assert cls == "comm" and start <= t <= start + 3
    assert all(t >= start for _, t, _ in run.alarms())
    assert _raw_runs(run.outputs(4), 3) >= MonitorConfig().persistence_ticks


def test_removal_keeps_formation_and_accuses_nobody_else() -> None:
    start = 4 * RATE
    total = 12 * RATE
    run = lockstep(total, node_attack=(ATTACKED, start, total, 1.0))
    accs = [
        o.supervisor_output.accusation
        for step in run.history
        for o in step.values()
        if o.supervisor_output.accusation is not None
    ]
    assert {a.suspect for a in accs} == {ATTACKED}
    assert {a.accuser for a in accs} == {1, 3}
    changes = [
        (i, o.supervisor_output.graph_change)
        for step in run.history
        for i, o in step.items()
        if o.supervisor_output.graph_change is not None
    ]
    assert len(changes) == 6  # every agent, once
    ticks = {c.tick for _, c in changes}
    assert len(ticks) == 1  # all models change on the same tick
    removal_tick = ticks.pop()
    assert removal_tick == min(a.tick for a in accs) + 2
    for core in run.cores.values():
        assert core.supervisor.removed == frozenset({ATTACKED})
        assert is_connected(core.supervisor.graph)
    # after the redesign: the removed node's neighbours (1, 3) take over the exact estimate
    # of their filter decoupled from it and are ready at once, the others warm up again;
    # then no decision or alarm from the five
    after = [d for d in run.decisions() if d[2] > removal_tick]
    assert after == []
    assert [a for a in run.alarms() if a[1] > removal_tick and a[0] != ATTACKED] == []
    for i in (1, 3, 4, 5, 6):
        outs = run.outputs(i)
        assert outs[removal_tick].ready == (i in (1, 3))
        assert outs[removal_tick + RATE].ready
    offsets = swarm_offsets(SwarmConfig())
    pos = np.array([run.history[-1][i].truth[0::2] for i in sorted(run.cores)])
    assert formation_error(pos, offsets, active=[1, 3, 4, 5, 6]) < 0.05
    # the removed node holds its position (station keeping), it does not follow the swarm
    held = run.history[-1][ATTACKED].truth[0::2]
    earlier = run.history[removal_tick + 5 * RATE][ATTACKED].truth[0::2]
    assert np.allclose(held, earlier, atol=1e-2)
