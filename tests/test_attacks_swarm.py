"""Attacks against a signed swarm (in-process, lockstep, real frames and Links).

The issue's signing must-shows: a keyless bias attacker's frames are all
rejected by the receivers (``frames.rejected``); a keyed one passes the
signature check and is caught by the monitors; a poisoning spoofer is
rejected while the genuine sender keeps being accepted.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from attacks.spec import parse_attack_table
from tools.launcher import run_inprocess
from tools.run_report import build_report
from tools.scenario import Scenario, load_scenario

DURATION_S = 4.0
START_S = 2.0


def signed_run(**attack: Any) -> tuple[Scenario, dict[str, Any], dict[int, dict[str, Any]]]:
    base = load_scenario("comm-bias")
    specs = () if not attack else (parse_attack_table(
        {"target": 2, "start_s": START_S, **attack}, agents=base.swarm.ids,
        duration_s=DURATION_S),)
    scenario = dataclasses.replace(
        base, duration_s=DURATION_S, attacks=specs,
        signing=dataclasses.replace(base.signing, enabled=True))
    summaries = run_inprocess(scenario)
    return scenario, build_report(scenario, summaries, wall_time_s=None), summaries


def window_ticks(scenario: Scenario) -> int:
    return round((DURATION_S - START_S) * scenario.rate_hz)


def rejecting_agents(report: dict[str, Any], per_agent_count: int, counter: str) -> set[int]:
    """Agents that rejected UAV-2's frames: each exactly ``per_agent_count`` by ``counter``.

    Which receivers check a frame is the runtime's choice (at least the
    target's neighbours, which use its state); each of them must reject
    every altered frame.
    """
    per = report["frames"]["per_agent"]
    checking = {int(i) for i, c in per.items() if c[counter]}
    assert {1, 3} <= checking and 2 not in checking  # UAV-2's neighbours in the cycle
    assert all(per[str(i)][counter] == per_agent_count for i in checking), per
    return checking


@pytest.fixture(scope="module")
def keyless_bias() -> tuple[Scenario, dict[str, Any], dict[int, dict[str, Any]]]:
    """The keyless bias run, shared by the two tests that check it."""
    return signed_run(kind="bias", axis="x", magnitude=0.5, keyed=False)


@pytest.mark.slow
def test_keyless_bias_frames_all_rejected(keyless_bias: tuple) -> None:
    scenario, report, _ = keyless_bias
    frames = report["frames"]
    altered = window_ticks(scenario)  # every LOCAL_POSITION_NED of UAV-2 in the window
    checking = rejecting_agents(report, altered, "bad_signature")
    assert frames["detail"]["bad_signature"] == frames["rejected"] == altered * len(checking)
    assert frames["detail"]["bad_crc"] == 0 and frames["malformed"] == 0


@pytest.mark.slow
def test_keyless_bias_names_no_honest_node(keyless_bias: tuple) -> None:
    # UAV-2's states go missing at its neighbours (rejected); no honest node may be named.
    _, report, _ = keyless_bias
    assert all(d["suspect"] == 2 for d in report["decisions"])


@pytest.mark.slow
def test_keyed_bias_passes_signing_and_is_isolated() -> None:
    _, report, _ = signed_run(kind="bias", axis="x", magnitude=0.5, keyed=True)
    assert report["frames"]["rejected"] == 0
    named = {(d["observer"], d["suspect"]) for d in report["decisions"]}
    assert named and {s for _, s in named} == {2}
    assert min(d["t_s"] for d in report["decisions"]) >= START_S


@pytest.mark.slow
def test_poisoning_spoofer_rejected_genuine_kept() -> None:
    scenario, report, summaries = signed_run(kind="spoof", magnitude=1.0,
                                             poison_timestamp=True)
    frames = report["frames"]
    forged = window_ticks(scenario)
    checking = rejecting_agents(report, forged, "bad_signature")
    assert frames["detail"]["bad_signature"] == frames["rejected"] == forged * len(checking)
    assert frames["detail"]["stale_timestamp"] == 0  # the genuine sender is never locked out
    assert report["decisions"] == [] and report["alarms"] == []
    _, clean_report, clean = signed_run()  # the same swarm without the spoofer
    for i in scenario.swarm.ids:
        assert summaries[i]["truth"] == clean[i]["truth"]  # formation unaffected, exactly
    assert report["formation_error_m"] == clean_report["formation_error_m"]


@pytest.mark.slow
@pytest.mark.parametrize("table", [{"kind": "node", "via": "inbound", "magnitude": 1.0},
                                   {"kind": "replay", "record_s": 1.0},
                                   {"kind": "noise", "magnitude": 0.3}],
                         ids=["node-inbound", "replay", "noise"])
def test_frame_attacks_on_uav2_are_isolated(table: dict[str, Any]) -> None:
    base = load_scenario("comm-bias")
    spec = parse_attack_table({"target": 2, "start_s": 3.0, **table}, agents=base.swarm.ids,
                              duration_s=6.0)
    scenario = dataclasses.replace(base, duration_s=6.0, attacks=(spec,))
    report = build_report(scenario, run_inprocess(scenario), wall_time_s=None)
    named = {(d["observer"], d["suspect"]) for d in report["decisions"]}
    assert named == {(1, 2), (3, 2)}  # UAV-2's neighbours in the cycle, nobody else named
    assert 3.0 <= min(d["t_s"] for d in report["decisions"]) <= 3.5
