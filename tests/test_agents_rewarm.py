"""No blind window after a removal (issue 17 B): the new bank starts from the exact estimate
of the filter decoupled from the removed node (its neighbours) or from the estimates at the
anomaly's start with their error covariance (the others, agents.rewarm), and anomalies of
the old graph do not leak into the new graph's onset rules. In-process lockstep runs (real
frames, memory transport)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents.onset import OnsetTracker

BIAS_2 = {"kind": "bias", "target": 2, "start_s": 3.0, "axis": "x", "magnitude": 0.5}
"""The first attacker: UAV-2 is removed at 3.06 s (quorum 2, 8/circulant:1,2)."""
REMOVAL_S = 3.06


def scenario(attacks: list[dict[str, Any]], agents: int = 8, graph: str = "circulant:1,2",
             duration_s: float = 5.0) -> dict[str, Any]:
    """The issue's setting: quorum 2, process noise 0.01 m/s^2, sensor noise 0.005 m."""
    return {
        "name": "rewarm", "duration_s": duration_s, "rate_hz": 50, "seed": 1,
        "clock": "lockstep", "transport": "zenoh",
        "swarm": {"agents": agents, "graph": graph, "formation": "circle", "radius_m": 2.0,
                  "initial": "random", "initial_spread_m": 3.0, "axes": 2},
        "vehicle": {"alpha": 0.0, "beta": 0.0, "k_pos": -2.0, "k_vel": -2.5,
                    "process_noise": 0.01, "sensor_noise_m": 0.005},
        "monitor": {"enabled": True, "remove": True, "quorum": 2},
        "attack": attacks,
    }


def run(table: dict[str, Any]) -> dict[str, Any]:
    from tools.launcher import run_inprocess
    from tools.run_report import build_report
    from tools.scenario import scenario_from_dict

    sc = scenario_from_dict(table)
    return build_report(sc, run_inprocess(sc), wall_time_s=None)


def named(report: dict[str, Any], suspect: int) -> dict[int, float]:
    """Observer -> first time it named ``suspect``."""
    out: dict[int, float] = {}
    for d in report["decisions"]:
        if d["suspect"] == suspect:
            out.setdefault(d["observer"], d["t_s"])
    return out


def test_onset_tracker_ignores_reports_from_before_the_graph_change() -> None:
    tracker = OnsetTracker(rate_hz=50, since=153)
    tracker.observe_report(4, 152, "isolated", 2)  # the old graph's anomaly
    tracker.observe_report(4, 201, "isolated", 6)
    assert tracker.named_by_neighbours(6) == 0  # 4 first named 6, not 2
    old = OnsetTracker(rate_hz=50)
    old.observe_report(4, 152, "isolated", 2)
    old.observe_report(4, 201, "isolated", 6)
    assert old.named_by_neighbours(6) == 2


def test_an_anomaly_on_the_first_tested_tick_is_censored() -> None:
    tracker = OnsetTracker(rate_hz=50)
    tracker.observe_report(2, 23, "warming")
    tracker.observe_report(2, 24, "outside")  # two hops from the suspect, first tested tick
    tracker.own.fresh = True  # as the Supervisor does when its bank starts
    tracker.own.update(24, "isolated")  # the observer's first tested tick as well
    assert tracker.own.censored and tracker.reported[2].censored
    assert not tracker.detected_before_me([2])  # no order between censored onsets
    later = OnsetTracker(rate_hz=50)
    later.observe_report(2, 23, "none")
    later.observe_report(2, 24, "outside")
    later.own.fresh = True
    later.own.quiet(23)  # a tested tick before: the onset is seen
    later.own.update(24, "isolated")
    assert not later.own.censored and later.detected_before_me([2])


@pytest.mark.parametrize(("kind", "start_s"), [("node", 4.0), ("node", REMOVAL_S),
                                                ("bias", 3.08)])
def test_attack_after_a_removal_is_isolated_at_the_usual_latency(kind: str,
                                                                  start_s: float) -> None:
    second: dict[str, Any] = {"kind": kind, "target": 6, "start_s": start_s, "axis": "x",
                              "magnitude": 1.0 if kind == "node" else 0.5}
    if kind == "node":
        second["via"] = "emulator"
    report = run(scenario([BIAS_2, second]))
    assert [r["node"] for r in report["removed"]] == [2, 6]
    assert set(named(report, 2)) == {1, 3, 4, 8}
    by = named(report, 6)
    # the neighbours of both (4, 8) start warm: named within the families' 2 ticks
    assert min(by.values()) - start_s <= 0.04 + 1e-9
    assert {4, 8} <= set(by)
    assert all(d["suspect"] in (2, 6) for d in report["decisions"])


def test_the_removed_nodes_neighbours_are_ready_first() -> None:
    """The removed node's neighbours hand over the estimate of their filter decoupled from
    it (exact whatever it did) with that filter's error covariance (agents.rewarm.
    seeded_prior): ready after the warm-up of the sequence from that prior, the removal
    tick included (before: at once, at the end of the standard sequence); the others start
    from their predictions at the anomaly's start or the removal (their filters model the
    removed node's dynamics, so their estimates may carry its attack) with a larger prior,
    and are ready later. The paper's removal cell is the case where handing the others'
    estimates over exactly named an honest agent."""
    from agents.supervisor import Supervisor
    from tools.launcher import run_inprocess
    from tools.scenario import scenario_from_dict

    sc = scenario_from_dict(scenario([BIAS_2], duration_s=3.2))
    ready_at: dict[int, int] = {}
    warmup: dict[int, int] = {}
    tick = round(REMOVAL_S * sc.rate_hz)
    original = Supervisor.steps  # (Supervisor.step drives it: every step goes through it)

    def step(self: Supervisor, t: int, *args: Any, **kwargs: Any) -> Any:
        out = yield from original(self, t, *args, **kwargs)
        if t == tick:
            assert out.graph_change is not None
            if self.bank is not None:
                warmup[self.agent_id] = self.bank.design.warmup_ticks
        if t >= tick and out.ready:
            ready_at.setdefault(self.agent_id, t)
        return out

    try:
        Supervisor.steps = step  # type: ignore[method-assign]
        run_inprocess(sc)
    finally:
        Supervisor.steps = original  # type: ignore[method-assign]
    first = {1, 3, 4, 8}
    assert {a: ready_at[a] for a in first} == {a: tick + warmup[a] - 1 for a in first}
    assert max(warmup[a] for a in first) <= 2
    assert min(t for a, t in ready_at.items() if a not in first) > max(ready_at[a]
                                                                      for a in first)
    assert 2 not in ready_at


def test_warm_start_takes_the_exact_estimate() -> None:
    """Bank.start_from: the handed-over rows land in every filter, warm ones at the end of
    their sequence (ready at once), cold ones restart."""
    from agents.bank import Bank
    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.graph import circulant
    from agents.monitor import design_bank

    swarm = SwarmConfig(agents=8, graph_name="circulant:1,2")
    g = circulant(8, (1, 2)).without(2)
    design = design_bank(4, g, swarm, VehicleConfig(), MonitorConfig(), 50.0)
    bank = Bank(design)
    est = {j: np.full((2, 2), float(j)) for j in g.nodes}
    warm = set(design.suspects[:1])
    bank.start_from({k: est for k in design.suspects}, warm)
    assert bank.warm.tolist() == [k in warm for k in design.suspects]
    for pos, k in enumerate(design.suspects):
        xf = bank.x_hat[int(design.order[pos])]
        for j, p in design.frame_index.items():
            if j != k:
                assert np.array_equal(xf[2 * p : 2 * p + 2], est[j])
    got = bank.node_estimates(design.suspects[0])
    assert set(got) == set(g.nodes) - {design.suspects[0]}
    assert all(np.array_equal(got[j], est[j]) for j in got)


def test_the_error_of_one_filter_is_its_slice_of_the_banks() -> None:
    """agents.filters.sequence_error for the filter decoupled from the removed node only
    (agents.rewarm.seeded_prior: the others' positions -1) is that filter's slice of the
    whole bank's recursion, to the bit; the others are not computed."""
    from agents import filters as filt
    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.graph import circulant
    from agents.monitor import design_bank

    g = circulant(8, (1, 2))
    design = design_bank(4, g, SwarmConfig(agents=8, graph_name="circulant:1,2"),
                         VehicleConfig(), MonitorConfig(), 50.0)
    fd = design.filters
    key = (fd.observer, fd.graph, fd.axes, fd.noise, VehicleConfig(), MonitorConfig(), 50.0,
           filt.MAX_TABLE_BYTES)
    pb = filt.prepare(key, {p: j for p, j in enumerate(design.frame_nodes)})
    every = np.array([30, 7, 52, 0][: len(design.suspects)], dtype=np.intp)
    whole = filt.sequence_error(pb, every)
    for f in range(len(every)):
        one = np.full(len(every), -1, dtype=np.intp)
        one[f] = every[f]
        got = filt.sequence_error(pb, one)
        assert np.array_equal(got[f], whole[f])
        assert not np.delete(got, f, axis=0).any()


ATTACKS = {"bias": {"kind": "bias", "magnitude": 0.5, "axis": "x"},
           "node": {"kind": "node", "magnitude": 1.0, "via": "emulator", "axis": "x"}}
LATENCY_S = {"bias": 0.02, "node": 0.04}
"""Each family's usual latency (docs/detection.md: 1 tick bias, 2 ticks node)."""


def two_attackers(agents: int, first: str, gap_s: float) -> tuple[dict[str, Any], int, int]:
    """A bias and a node attacker, the second ``gap_s`` after the first (3 s), on
    ``agents``/circulant:1,2: targets UAV-2 and the agent opposite it (not adjacent)."""
    second = "node" if first == "bias" else "bias"
    b, c = 2, 2 + agents // 2
    attacks = [dict(ATTACKS[first], target=b, start_s=3.0),
               dict(ATTACKS[second], target=c, start_s=3.0 + gap_s)]
    return scenario(attacks, agents=agents, duration_s=5.5 + gap_s), b, c


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("agents", [8, 10])
@pytest.mark.parametrize("first", ["bias", "node"])
@pytest.mark.parametrize("gap_s", [0.5, 1.0, 1.5, 3.0])
def test_two_staggered_attackers_each_isolated_and_removed(agents: int, first: str,
                                                           gap_s: float) -> None:
    table, b, c = two_attackers(agents, first, gap_s)
    report = run(table)
    second = "node" if first == "bias" else "bias"
    for target, kind, start in ((b, first, 3.0), (c, second, 3.0 + gap_s)):
        by = named(report, target)
        assert len(by) == 4, (target, by)  # every neighbour (degree 4)
        assert max(by.values()) - start <= LATENCY_S[kind] + 1e-9, (target, by)
    assert sorted(r["node"] for r in report["removed"]) == sorted((b, c))
    assert all(d["suspect"] in (b, c) for d in report["decisions"])


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("first", ["bias", "node"])
def test_two_simultaneous_attackers_with_common_neighbours(first: str) -> None:
    """Both from 3 s on 8/circulant:1,2 (UAV-2 and UAV-6 share the neighbours 4 and 8):
    the neighbours of both see every residual above until the first removal; then 4 and 8
    start warm from their filter decoupled from the removed one and name the other."""
    table, b, c = two_attackers(8, first, 0.0)
    report = run(table)
    assert sorted(r["node"] for r in report["removed"]) == [b, c]
    assert all(d["suspect"] in (b, c) for d in report["decisions"])
    second = c if first == "bias" else b
    assert {4, 8} <= set(named(report, second))


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("first", ["bias", "node"])
def test_two_simultaneous_attackers_without_common_neighbours(first: str) -> None:
    """Both from 3 s on 10/circulant:1,2 (UAV-2 and UAV-7 share no neighbour): the second's
    neighbours see every residual above until the first removal, then start from their
    filters' estimates at the anomaly's start with the covariance of their error
    (agents.rewarm: large only near the removed node), so the running attack shows at once
    (before: they started up from the prior, which absorbed a running node attack into the
    unmeasured states, and it was never named)."""
    table, b, c = two_attackers(10, first, 0.0)
    report = run(table)
    removed = {r["node"]: r["t_s"] for r in report["removed"]}
    assert sorted(removed) == [b, c]
    assert all(d["suspect"] in (b, c) for d in report["decisions"])
    later = max(removed, key=removed.__getitem__)
    by = named(report, later)
    assert len(by) == 4, by  # every neighbour
    # named on the first decision tick after the new banks' warm-up (measured 0.06 s)
    assert max(by.values()) - min(removed.values()) <= 0.1 + 1e-9, (by, removed)


@pytest.mark.slow
@pytest.mark.inprocess
@pytest.mark.parametrize("first", ["bias", "node"])
def test_two_simultaneous_attackers_with_one_common_neighbour(first: str) -> None:
    """Both from 3 s on 9/circulant:1,2 (UAV-2 and UAV-6 share UAV-4): UAV-4 starts warm
    at the first removal from its filter decoupled from it, which modelled the other
    attacker, so at the second removal its bank (never quiet since) is not handed over
    exactly again (before: it was, and UAV-4 named an honest neighbour)."""
    attacks = [dict(ATTACKS[first], target=2, start_s=3.0),
               dict(ATTACKS["node" if first == "bias" else "bias"], target=6, start_s=3.0)]
    report = run(scenario(attacks, agents=9, duration_s=5.0))
    assert sorted(r["node"] for r in report["removed"]) == [2, 6]
    assert all(d["suspect"] in (2, 6) for d in report["decisions"])


def test_the_handed_over_prior_covers_the_estimate_error() -> None:
    """The start of a non-neighbour of the removed node (agents.rewarm.handover_prior):
    every estimate it hands over lies within 3 std of the prior it designs its filters
    from, and that prior is small away from the removed node (the unmeasured neighbour of
    the second attacker: below 0.2 m, against the start-up prior's 10 m)."""
    from agents import rewarm

    table, _, _ = two_attackers(10, "bias", 0.0)
    table["duration_s"] = 3.1
    got: list[tuple[Any, int, Any, list[np.ndarray]]] = []
    priors: list[list[np.ndarray]] = []

    def start(handover: Any) -> Any:
        def wrapped(old: Any, begin: Any, design: Any, removed: int, tick: int,
                    *args: Any) -> Any:
            out = handover(old, begin, design, removed, tick, *args)
            if out is not None:
                got.append((design, tick, out[0].x_hat.copy(), priors[-1]))
            return out
        return wrapped

    states = _spied_run(table, priors, {(rewarm, "handover_prior"): start})
    assert {d.observer for d, *_ in got} == {5, 6, 7, 8, 9}  # UAV-2's non-neighbours
    for design, tick, x, prior in got:
        for j, err, sd in _handed_over_errors(design, x, prior, states, tick):
            assert (err <= 3.0 * sd).all(), (j, err, sd)
            if design.observer == 6 and j == 9:
                assert sd[0] < 0.2


def _spied_run(table: dict[str, Any], priors: list[list[np.ndarray]],
               wraps: dict[tuple[Any, str], Any]) -> dict[tuple[int, int], np.ndarray]:
    """``table`` flown in process with every agent's own state recorded per tick (the
    returned ``(agent, tick) -> state``), every prior handed to ``filters.prepare``
    appended to ``priors``, and each ``(owner, name)`` of ``wraps`` replaced by its
    function of the original while it flies."""
    from agents import filters as filt
    from agents.supervisor import Supervisor
    from tools.launcher import run_inprocess
    from tools.scenario import scenario_from_dict

    states: dict[tuple[int, int], np.ndarray] = {}

    def record(step: Any) -> Any:
        def wrapped(self: Supervisor, t: int, own: np.ndarray, *args: Any, **kw: Any) -> Any:
            states[(self.agent_id, t)] = np.array(own, dtype=float)
            return step(self, t, own, *args, **kw)
        return wrapped

    def keep(prepare: Any) -> Any:
        def wrapped(key: Any, names: Any, prior: Any = None, whole: bool = False) -> Any:
            if prior is not None:
                priors.append(prior)
            return prepare(key, names, prior, whole)
        return wrapped

    # (Supervisor.steps: Supervisor.step drives it, a host's step_all too)
    wraps = {(Supervisor, "steps"): record, (filt, "prepare"): keep, **wraps}
    originals = {key: getattr(*key) for key in wraps}
    try:
        for (owner, name), wrap in wraps.items():
            setattr(owner, name, wrap(originals[(owner, name)]))
        run_inprocess(scenario_from_dict(table))
    finally:
        for (owner, name), original in originals.items():
            setattr(owner, name, original)
    return states


def _handed_over_errors(design: Any, x: np.ndarray, prior: list[np.ndarray],
                        states: dict[tuple[int, int], np.ndarray], tick: int) -> Any:
    """Per filter of ``design`` and unmeasured node ``j`` of it: ``(j, err, sd)``, the
    largest error of the position and velocity estimates ``x`` hands over at ``tick``, per
    axis, and their std under ``prior`` (each (2,))."""
    for pos, k in enumerate(design.suspects):
        f = int(design.order[pos])
        kept = [j for j in design.frame_nodes if j != k]
        sd = np.sqrt(np.diag(prior[f]))
        for i, j in enumerate(kept):
            if j in design.measured[pos]:
                continue  # from its data (or at the rounding of its broadcast)
            p = design.frame_index[j]
            err = np.abs(x[f, 2 * p : 2 * p + 2] - states[(j, tick)].reshape(-1, 2).T)
            yield j, err.max(axis=1), sd[2 * i : 2 * i + 2]


RING = {"agents": 16, "graph": "circulant:1,2", "formation": "circle", "radius_m": 4.97,
        "initial": "formation", "axes": 2}
"""The ring of the 24-agent hand-over defect (tests/test_realtime_removal.py), at 16 agents:
no noise, so the handed-over errors are those of the filters' gain sequence alone."""


@pytest.mark.slow
@pytest.mark.inprocess
def test_the_seeded_prior_covers_the_estimate_error() -> None:
    """The start of a neighbour of the removed node (agents.rewarm.seeded_prior): every
    estimate it hands over lies within 3 std of the prior it designs its filters from,
    and some lie far outside the new filters' own steady error (the prior of a warm start
    at the end of the sequence, which named an honest agent at this size)."""
    from agents import filters as filt
    from agents import rewarm

    table = scenario([BIAS_2], duration_s=3.1)
    table["swarm"] = RING
    table["vehicle"] = {}
    got: list[tuple[Any, Any, list[np.ndarray], np.ndarray]] = []
    priors: list[list[np.ndarray]] = []
    floors: list[np.ndarray] = []

    def floor(held: Any) -> Any:
        def wrapped(pb: Any, gains: Any) -> Any:
            floors.append(held(pb, gains))
            return floors[-1]
        return wrapped

    def start(seeded: Any) -> Any:
        def wrapped(old: Any, design: Any, *args: Any) -> Any:
            out = seeded(old, design, *args)
            if out is not None:
                got.append((design, out[0].x_hat.copy(), priors[-1], floors[-1]))
            return out
        return wrapped

    states = _spied_run(table, priors, {(rewarm, "seeded_prior"): start,
                                        (filt, "held_gain_error"): floor})
    assert {d.observer for d, *_ in got} == {1, 3, 4, 16}  # UAV-2's neighbours
    tick = round(REMOVAL_S * 50)
    outside_floor = 0
    for design, x, prior, fl in got:
        for (j, err, sd), (_, _, sd_floor) in zip(
                _handed_over_errors(design, x, prior, states, tick),
                _handed_over_errors(design, x, fl, states, tick), strict=True):
            assert (err <= 3.0 * sd).all(), (j, err, sd)
            outside_floor += int((err > 3.0 * sd_floor).any())
    assert outside_floor > 0


def test_a_bias_from_the_first_broadcast_is_kinematically_invisible() -> None:
    """Why a bias active from t = 0 is classed ``node``: the class test
    (:class:`agents.kinematics.KinematicCheck`) sees a bias only at its onset. A constant
    position offset b satisfies the kinematic model (``n^T (Ad1 - I) [b, 0] = 0`` at
    alpha = 0), so broadcasts biased from the first one give the same statistics as the
    unbiased ones; and since the neighbours control on the biased broadcast, every agent's
    data equal those of a node attack of constant acceleration ``-k_pos b`` from a shifted
    start: the two are not told apart by any monitor."""
    from agents.config import SwarmConfig, VehicleConfig
    from agents.kinematics import KinematicCheck
    from agents.model import axis_discrete
    from agents.noise import noise_model

    vehicle = VehicleConfig()
    ad1, bd1 = axis_discrete(vehicle, 50.0)
    rng = np.random.default_rng(3)
    states = [rng.normal(size=4)]
    for _ in range(20):  # x[t+1] = Ad1 x[t] + Bd1 a[t], per axis, any accelerations
        x = states[-1].reshape(2, 2).T  # (2, axes): rows p, v
        nxt = ad1 @ x + bd1 @ rng.normal(size=(1, 2))
        states.append(nxt.T.reshape(-1))
    bias = np.array([0.5, 0.0, 0.0, 0.0])  # x position only, as the bias attack
    plain = KinematicCheck(ad1, bd1, noise_model(SwarmConfig(), vehicle), 2, 1e-9)
    biased = KinematicCheck(ad1, bd1, noise_model(SwarmConfig(), vehicle), 2, 1e-9)
    a = [plain.step(1, s, True) for s in states][1:]
    b = [biased.step(1, s + bias, True) for s in states][1:]
    assert np.allclose(a, b, rtol=1e-6, atol=1e-6 * plain.threshold)
    # the same bias switched on mid-way is seen at its onset
    onset = KinematicCheck(ad1, bd1, noise_model(SwarmConfig(), vehicle), 2, 1e-9)
    got = [onset.step(1, s + (bias if t >= 10 else 0.0), True) for t, s in enumerate(states)]
    assert got[10] >= onset.threshold


def hexagon(attack: dict[str, Any]) -> dict[str, Any]:
    """The paper's hexagon at the default noise, quorum 1."""
    table = scenario([attack], agents=6, graph="cycle", duration_s=2.0)
    table["swarm"]["formation"] = "hexagon"
    table["vehicle"].update(process_noise=0.0, sensor_noise_m=0.0)
    table["monitor"]["quorum"] = 1
    return table


@pytest.mark.parametrize(("kind", "start_s"), [("bias", 0.02), ("bias", 0.2), ("node", 0.1)])
def test_an_attack_that_starts_while_the_monitors_warm_up(kind: str, start_s: float) -> None:
    """Every agent's monitor gets ready on the same tick with the anomaly already there, so
    its onset orders nothing (the period is censored: the two onset-order rules do not
    apply) and a bias's kinematic onset lies before the episode (the class window reaches
    back to the bank's start). Before: never named (all neighbours refused by the two-hop
    onset rule, ``outside`` alarms only)."""
    attack: dict[str, Any] = {"kind": kind, "target": 4, "start_s": start_s, "axis": "x",
                              "magnitude": 0.5 if kind == "bias" else 1.0}
    if kind == "node":
        attack["via"] = "emulator"
    report = run(hexagon(attack))
    ready = report["monitor_ready_s"]
    assert ready <= 0.5
    by = named(report, 4)
    assert set(by) == {3, 5}
    assert max(by.values()) <= ready + 0.02 + 1e-9  # the first decision tick after ready
    assert {d["class"] for d in report["decisions"]} == {"comm" if kind == "bias" else "node"}


T0_BIAS = {"kind": "bias", "target": 4, "start_s": 0.0, "axis": "x", "magnitude": 0.5}


def test_an_attack_from_t0_is_isolated_within_1_s() -> None:
    """Bias 0.5 m on UAV-4 from the first broadcast (hexagon, default noise): the filters,
    initialised from data that already hold it, absorb it into the estimates of the nodes
    they do not measure (it acts as a constant acceleration ``-k_pos b`` on UAV-4, which a
    shifted estimate of UAV-4's other neighbour explains until its own dynamics contradict
    it); the filters modelling UAV-4 then grow steadily and cross on the sequential test at
    0.96 s, both neighbours name it at 0.98 s (monitor ready at 0.48 s)."""
    report = run(hexagon(dict(T0_BIAS)))
    assert report["monitor_ready_s"] <= 0.5
    by = named(report, 4)
    assert set(by) == {3, 5} and max(by.values()) <= 1.0, by
    assert all(d["suspect"] == 4 for d in report["decisions"])


@pytest.mark.xfail(strict=True, reason="a bias from the first broadcast has no onset for the "
                   "class test and is observationally a node attack of constant "
                   "acceleration -k_pos b (test_a_bias_from_the_first_broadcast_is_"
                   "kinematically_invisible): no monitor can class it, so it is classed node")
def test_an_attack_from_t0_is_classed_comm() -> None:
    report = run(hexagon(dict(T0_BIAS)))
    decisions = [d for d in report["decisions"] if d["suspect"] == 4]
    assert decisions and {d["class"] for d in decisions} == {"comm"}
