"""A second attacker next to an agent that was quiet at the first removal (issue 17): that
agent starts its new bank from its own predictions for the removal tick with their error
covariance (agents.rewarm.AnomalyWatch.start_at), not from the start-up prior, so it sees
the attack next to it and names it before its neighbours can take it for the source.
In-process lockstep runs of tools/bench/two_attackers.py (real frames, memory transport)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from tools.bench.two_attackers import Case, run_case


def test_a_relay_quiet_at_the_removal_is_not_named() -> None:
    """12/circulant:1,2, node attack on UAV-2 from 3 s (removed at tick 154), bias on UAV-8
    from 3.1 s (tick 155). UAV-6 (two hops from UAV-2, quiet until the removal, adjacent
    to UAV-8) used to start up from the start-up prior: warming until tick 158 while it saw
    UAV-8's bias from tick 155, so UAV-4 (a neighbour of UAV-2, warm at once) isolated
    UAV-6 at 156 with no report of UAV-6's to refuse it and named it at 157 (UAV-12 named
    UAV-10 likewise). Now UAV-6 is ready at 156 and names UAV-8 first."""
    got = run_case(Case(12, "node-bias", 0.1, 1))
    assert got["honest"] == {}, got["honest"]
    assert sorted(got["removed"]) == [2, 8]
    second = got["attackers"][1]
    assert second["last"] is not None and second["last"] <= 0.04 + 1e-9, second


@pytest.mark.slow
@pytest.mark.inprocess
def test_a_relay_quiet_at_the_removal_does_not_absorb_a_running_node_attack() -> None:
    """10/circulant:1,2, noise 0.05 m on UAV-2 from 3 s (removed at tick 155), node attack
    on UAV-7 from 3.1 s (tick 155). UAV-9 (quiet until the removal) used to start up from
    the start-up prior with the node attack already running and absorb it into its
    unmeasured states: it reported "none" for good, UAV-1 named it at 3.28 s and UAV-7 was
    never named. Now UAV-7 is named by every neighbour and nobody honest."""
    got = run_case(Case(10, "noise-node", 0.1, 1))
    assert got["honest"] == {}, got["honest"]
    assert sorted(got["removed"]) == [2, 7]
    assert got["attackers"][1]["last"] is not None


def test_two_sources_from_one_tick_are_both_named() -> None:
    """8/circulant:1,2, noise 0.05 m on UAV-2 and node attack on UAV-6 from the same tick
    (151), seed 2. UAV-5 isolates UAV-6 from tick 151, but its neighbour UAV-3, two hops
    from UAV-6, detected UAV-2's anomaly on the same tick and first named UAV-2: the
    two-hop onset and first-naming rules refused it (likewise at every other isolating
    neighbour) and neither attacker was named. UAV-7 also first named UAV-6, and no
    source but UAV-6 lies beyond UAV-6 from both 5 and 7 (OnsetTracker.pinpointed): now
    both are named and removed, and nobody honest."""
    got = run_case(Case(8, "noise-node", 0.0, 2))
    assert got["honest"] == {}, got["honest"]
    assert sorted(got["removed"]) == [2, 6]
    for attacker in got["attackers"]:
        assert attacker["first"] is not None and attacker["first"] <= 0.04 + 1e-9, attacker


def test_the_quiet_start_is_the_banks_prediction_for_the_removal_tick() -> None:
    """AnomalyWatch.start_at: after a warm, tested, quiet step of tick - 1 the start is the
    bank's predictions for tick (no data to replay); after an anomalous or untested step,
    or a step of another tick, none (or the anomaly's start)."""
    from agents.bank import Bank
    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.graph import circulant
    from agents.monitor import design_bank
    from agents.rewarm import AnomalyWatch

    swarm = SwarmConfig(agents=8, graph_name="circulant:1,2")
    design = design_bank(4, circulant(8, (1, 2)), swarm, VehicleConfig(), MonitorConfig(),
                         50.0)
    bank = Bank(design)
    bank.start_from({k: {j: np.zeros((2, 2)) for j in design.graph.nodes if j != k}
                     for k in design.suspects}, set(design.suspects))
    values: list[Any] = [np.zeros(4) for _ in range(1 + len(design.suspects))]
    bank.step_values(values, [])
    thr = design.thresholds.tolist()
    stats = [0.0] * len(thr)  # what the watch is told (a quiet step)
    watch = AnomalyWatch(50)
    watch.observe(9, bank, values, None, stats, thr, False)
    assert watch.start_at(11, bank) is None  # not the step before
    start = watch.start_at(10, bank)
    assert start is not None and start.tick == 10 and start.values == []
    assert np.array_equal(start.estimates, bank.x_hat.transpose(1, 0, 2))
    assert np.array_equal(start.positions, bank.positions())
    watch.observe(10, bank, values, None, [np.inf] * len(thr), thr, False)
    assert watch.start_at(11, bank) is not None  # the anomaly's own start (tick 10)
    assert watch.start_at(11, bank).tick == 10  # type: ignore[union-attr]
    unsure = AnomalyWatch(50)
    unsure.observe(9, bank, values, None, stats, thr, True)
    assert unsure.start_at(10, bank) is None


@pytest.mark.parametrize("argv", [["--families", "bias-noise"], ["--agents", "8,x"],
                                  ["--jobs", "0"], ["--agents", "6"]])
def test_the_check_refuses_bad_input_in_one_line(argv: list[str],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from tools.bench.two_attackers import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("two_attackers: ")
