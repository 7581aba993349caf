"""Edge cases of the exact model of held data (docs/design.md, "Held data: an exact model
(realtime)"): removal with the lagged monitor, signing, the fallback paths (a hold that
cannot be corrected in time, a MAVGUARD_HELD that comes after its tick was processed),
lockstep unchanged by foreign MAVGUARD_HELD frames, replay of lagged captures.

Every run is in process (the agents' own ``AgentLoop`` over the memory transport, real
MAVLink 2 frames); deadline misses are emulated deterministically with
``run_swarm_inprocess(late=...)``: each hit of ``late(receiver, sender, tick)`` holds the
sender's frames of that tick back by one more tick, so ``D`` consecutive hits from tick
``T`` deliver the tick-``T`` frames at ``T + D``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.config import SigningConfig
from bridge import codec
from bridge.inprocess import run_swarm_inprocess
from bridge.link import Link
from bridge.merge import merge
from bridge.protocol import HELD_MARGIN, REALTIME_MONITOR_LAG
from bridge.provenance import capture_metadata
from bridge.replay import replay_capture
from bridge.runtime import AgentAttacks
from tools.acceptance import check_removal
from tools.launcher import late_table, run_inprocess
from tools.placement import attack_placement
from tools.run_report import build_report
from tools.scenario import Scenario, load_scenario, signing_key

LAG = REALTIME_MONITOR_LAG
PERIOD_NS = 20_000_000  # 50 Hz, every built-in scenario
Late = Callable[[int, int, int], bool]
Summaries = dict[int, dict[str, Any]]


# --------------------------------------------------------------------------- helpers


def _short(name: str, duration_s: float) -> Scenario:
    return dataclasses.replace(load_scenario(name), duration_s=duration_s)


def _hits(spans: Mapping[tuple[int, int], Iterable[int]]) -> Late:
    """``late`` for exactly the given (receiver, sender) -> ticks."""
    table = {(r, s, t) for (r, s), ticks in spans.items() for t in ticks}

    def late(receiver: int, sender: int, tick: int) -> bool:
        return (receiver, sender, tick) in table

    return late


def _random_late(scenario: Scenario, rate: float, seed: int) -> Late:
    table = late_table(scenario.swarm.agents, scenario.ticks, rate, seed)

    def late(receiver: int, sender: int, tick: int) -> bool:
        return bool(table[receiver, sender, tick])

    return late


def _decisions(s: Mapping[int, Mapping[str, Any]]) -> list[tuple[int, int, int, str]]:
    return sorted((d["observer"], d["suspect"], d["tick"], d["class"])
                  for x in s.values() for d in x["decisions"])


def _alarms(s: Mapping[int, Mapping[str, Any]]) -> list[tuple[int, int, str]]:
    return sorted((a["observer"], a["tick"], a["kind"]) for x in s.values() for a in x["alarms"])


def _counter(s: Summaries, key: str) -> dict[int, int]:
    return {i: x["runtime"][key] for i, x in s.items()}


class HeldInjector:
    """A third party on the medium (a stage on some agent's outbound chain) that adds one
    forged MAVGUARD_HELD under sysid ``forge_as`` to every broadcast from ``start_tick``:
    ``HELD(tick_of(k), du)`` at tick ``k``. ``signing``: its own link's settings (None:
    unsigned, a keyless forger)."""

    def __init__(self, forge_as: int, tick_of: Callable[[int], int], du: list[float], *,
                 start_tick: int = 0, signing: SigningConfig | None = None,
                 raw: Callable[[int], Any] | None = None) -> None:
        self.name = f"held-injector@{forge_as}"
        self.link = Link(forge_as, signing=signing)
        self.tick_of = tick_of
        self.du = du
        self.start_tick = start_tick
        self.raw = raw
        self.injected = 0

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        return [frame]

    def poll(self, t_ns: int) -> list[bytes]:
        k = round(t_ns / PERIOD_NS)
        if k < self.start_tick:
            return []
        self.injected += 1
        msg = self.raw(k) if self.raw is not None else codec.held_message(self.tick_of(k), self.du)
        return [self.link.encode(msg, t_ns)]

    def drain_events(self) -> list[dict[str, Any]]:
        return []


def _with_stage(scenario: Scenario, host: int, stage: Any) -> Callable[[int], AgentAttacks]:
    """The scenario's attacks, plus ``stage`` on agent ``host``'s outbound chain."""
    base = attack_placement(scenario)

    def place(agent_id: int) -> AgentAttacks:
        got = base(agent_id)
        if agent_id == host:
            got = dataclasses.replace(got, outbound=(*got.outbound, stage))
        return got

    return place


# --------------------------------------------------------------------------- removal


def test_removal_with_the_lagged_monitor_and_late_inputs() -> None:
    """removal (node attack on UAV-2, quorum 1) with 3 % late deliveries, extra late
    deliveries around the removal (UAV-1 holds UAV-2's states, UAV-2 holds UAV-1's) and the
    realtime monitor lag: UAV-2 removed by everyone at the same tick, nothing else removed,
    nobody honest named, the five others in formation; the removed agent holds the position
    it believed when its control learnt the removal (``lag`` ticks after the data)."""
    sc = load_scenario("removal")
    rnd = _random_late(sc, 0.03, 2)
    extra = _hits({(1, 2): range(200, 203), (2, 1): range(199, 202), (3, 2): [204, 205]})

    def late(r: int, s: int, t: int) -> bool:
        return rnd(r, s, t) or extra(r, s, t)

    s = run_swarm_inprocess(sc, attacks=attack_placement(sc), late=late, monitor_lag=LAG)
    report = build_report(sc, s, wall_time_s=None)
    check_removal(report, 0.0)
    assert {(i, r["node"]) for i, x in s.items() for r in x["removals"]} == {
        (i, 2) for i in sc.swarm.ids}
    assert len({r["tick"] for x in s.values() for r in x["removals"]}) == 1
    assert {d[1] for d in _decisions(s)} == {2}
    assert sum(_counter(s, "held_sent").values()) > 50
    assert _counter(s, "held_sent")[2] > 0  # the removed node's own HELDs
    # every agent (the removed one too) took every HELD in time, before and after
    assert len(set(_counter(s, "held_corrections").values())) == 1
    assert sum(_counter(s, "held_uncorrected").values()) == 0
    assert sum(_counter(s, "late_corrections").values()) == 0
    # the removed agent: station keeping (u = K (x_b - [p_hold, 0])) with the attack's
    # 1 m/s^2 still on x, from the first control tick that knows the removal
    removal_tick = report["removed"][0]["tick"]
    x2 = np.array(s[2]["truth"])  # truth[k] = emulator state at tick k
    hold = x2[removal_tick + LAG]
    k_pos = sc.vehicle.k_pos
    final = np.array(s[2]["final_truth"])
    assert abs(final[1]) < 1e-3 and abs(final[3]) < 1e-3  # at rest
    assert final[0] == pytest.approx(hold[0] - 1.0 / k_pos, abs=5e-3)
    assert final[2] == pytest.approx(hold[2], abs=5e-3)


def _second_attack_scenario() -> Scenario:
    """removal + a keyed bias on UAV-5 from 7 s (after UAV-2 has been removed)."""
    sc = load_scenario("removal")
    bias = dataclasses.replace(load_scenario("comm-bias").attacks[0], target=5, start_s=7.0)
    assert bias.kind == "bias" and bias.keyed
    return dataclasses.replace(sc, attacks=(*sc.attacks, bias))


@pytest.fixture(scope="module")
def second_attack_lockstep() -> Summaries:
    """The lockstep run of :func:`_second_attack_scenario`, for the two tests below."""
    sc = _second_attack_scenario()
    return run_swarm_inprocess(sc, attacks=attack_placement(sc))


def test_lockstep_isolates_a_second_attack_after_a_removal(
        second_attack_lockstep: Summaries) -> None:
    """The reference for the lagged case below: in lockstep the monitors are back to 'none'
    after UAV-2's removal and UAV-5's neighbours name it (its removal is refused: the path
    3-4-5-6-1 would fall apart)."""
    sc = _second_attack_scenario()
    s = second_attack_lockstep
    named = _decisions(s)
    assert {(o, k) for o, k, _, _ in named} == {(1, 2), (3, 2), (4, 5), (6, 5)}
    assert all(t <= 7.1 * sc.rate_hz for o, k, t, _ in named if k == 5)


def test_a_second_attack_after_a_removal_is_isolated_with_the_lag(
        second_attack_lockstep: Summaries) -> None:
    """With the lag the bank keeps the old graph's model until the control laws switch
    (``lag`` ticks after the removal's data tick): a second attack after a removal is
    named exactly as in lockstep. (Before 18e0f70 the bank switched at the data tick, the
    remaining monitors said 'outside' for the rest of the run and UAV-5 was never named.)"""
    sc = _second_attack_scenario()
    lockstep = second_attack_lockstep
    lagged = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG)
    assert _decisions(lagged) == _decisions(lockstep)


def _steps(sc: Scenario, monkeypatch: pytest.MonkeyPatch, lag: int, late: Late | None = None
           ) -> tuple[Summaries, dict[tuple[int, int], tuple[Any, ...]]]:
    """A run, and every supervisor step by (agent, data tick): (outcome, report outcome,
    report candidate, residual statistics) (a spy on Supervisor.steps: the summaries keep
    only decisions and alarms)."""
    from agents.supervisor import Supervisor

    seen: dict[tuple[int, int], tuple[Any, ...]] = {}
    steps = Supervisor.steps  # (Supervisor.step drives it: every step goes through it)

    def spy(self: Supervisor, tick: int, *args: Any, **kwargs: Any) -> Any:
        out = yield from steps(self, tick, *args, **kwargs)
        stats = tuple(-1.0 if math.isnan(r.statistic) else r.statistic for r in out.residuals)
        seen[(self.agent_id, tick)] = (out.outcome, out.report.outcome, out.report.candidate,
                                       stats)
        return out

    monkeypatch.setattr(Supervisor, "steps", spy)
    try:
        s = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=lag, late=late)
    finally:
        monkeypatch.setattr(Supervisor, "steps", steps)
    return s, seen


def _outcomes(sc: Scenario, monkeypatch: pytest.MonkeyPatch, lag: int
              ) -> tuple[Summaries, dict[tuple[int, int], str]]:
    s, seen = _steps(sc, monkeypatch, lag)
    return s, {k: v[0] for k, v in seen.items()}


def _unquiet_after_removal(s: Summaries, seen: dict[tuple[int, int], str], rate: int
                           ) -> list[tuple[int, int, str]]:
    removal_tick = s[1]["removals"][0]["tick"]
    return sorted((i, t, o) for (i, t), o in seen.items()
                  if i != 2 and t > removal_tick + rate and o != "none")


def test_lockstep_monitors_are_quiet_after_a_removal(monkeypatch: pytest.MonkeyPatch) -> None:
    """Reference for the lagged case below: lockstep, one second after UAV-2's removal
    every remaining monitor says 'none'."""
    sc = _short("removal", 6.0)
    s, seen = _outcomes(sc, monkeypatch, 0)
    assert len(seen) > 5 * sc.ticks
    assert _unquiet_after_removal(s, seen, sc.rate_hz) == []


def test_monitors_are_quiet_after_a_removal_with_the_lag(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A second after UAV-2's removal every remaining lagged monitor says 'none' again, as
    in lockstep (regression test of the graph-change switch, 18e0f70)."""
    sc = _short("removal", 6.0)
    s, seen = _outcomes(sc, monkeypatch, LAG)
    assert len(seen) > 5 * (sc.ticks - LAG)
    assert _unquiet_after_removal(s, seen, sc.rate_hz) == []


@pytest.mark.parametrize("name", ["node-attack", "comm-bias"])
def test_the_lag_alone_changes_no_monitor_step(name: str, monkeypatch: pytest.MonkeyPatch
                                               ) -> None:
    """Without late data the lagged monitor steps on exactly lockstep's inputs, ``lag``
    ticks later: every supervisor step (outcome, report, residual statistics to the last
    bit) equals lockstep's at the same data tick; only the last ``lag`` data ticks are never
    monitored. With 5 % late deliveries the outcomes and report outcomes are still identical
    (the statistics differ in the float32 rounding of the broadcast du; a report's relay
    candidate may differ: a late neighbour report is not compensated, the lagged monitor
    uses the newest one consumed)."""
    sc = _short(name, 5.0)
    _, ref = _steps(sc, monkeypatch, 0)
    _, lagged = _steps(sc, monkeypatch, LAG)
    assert set(ref) - set(lagged) == {(i, t) for i in sc.swarm.ids
                                      for t in range(sc.ticks - LAG, sc.ticks)}
    assert {k: ref[k] for k in lagged} == lagged
    _, late = _steps(sc, monkeypatch, LAG, _random_late(sc, 0.05, 4))
    assert {k: ref[k][:2] for k in late} == {k: v[:2] for k, v in late.items()}
    assert any(ref[k][3] != v[3] for k, v in late.items())  # the late data did happen


# --------------------------------------------------------------------------- signing


def _signed(sc: Scenario) -> Scenario:
    return dataclasses.replace(
        sc, signing=SigningConfig(enabled=True, key=signing_key("held-edge", 0), link_id=0))


def test_signed_held_frames_are_accepted_and_exact() -> None:
    """Signing on, 3 % late deliveries: every MAVGUARD_HELD is signed and accepted (no
    frame rejected anywhere), every agent applies every correction (its own and the
    others'), and the decisions equal lockstep's without late data."""
    sc = _signed(_short("comm-bias", 5.0))
    clean = run_swarm_inprocess(sc, attacks=attack_placement(sc))
    lagged = run_swarm_inprocess(sc, attacks=attack_placement(sc),
                                 late=_random_late(sc, 0.03, 0), monitor_lag=LAG)
    sent = sum(_counter(lagged, "held_sent").values())
    assert sent > 50
    assert all(x["frames"]["rejected"] == 0 for x in lagged.values())
    assert all(x["frames"]["unsigned"] == 0 for x in lagged.values())
    # a HELD resolved in the last ticks is applied by nobody (the run ends first)
    assert all(sent - 3 <= c <= sent for c in _counter(lagged, "held_corrections").values())
    assert all(c == 0 for c in _counter(lagged, "held_uncorrected").values())
    assert _decisions(lagged) == _decisions(clean)
    assert {k for _, k, _, _ in _decisions(clean)} == {2}


def _forged_future_as_5() -> HeldInjector:
    # a large du for UAV-5 (honest), three ticks ahead: in time for every lagged monitor
    return HeldInjector(5, lambda k: k + 3, [0.5, 0.0], start_tick=100)


def test_a_forged_unsigned_held_is_rejected_with_signing() -> None:
    """A keyless third party (on UAV-4's medium) forges MAVGUARD_HELD for the honest UAV-5.
    Unsigned swarm: receivers apply it and honest agents are named (the injection works).
    Signed swarm: every receiver but UAV-5 (own sysid) rejects each forged frame as unsigned,
    nothing is applied, and the run is identical to the one without the forger."""
    plain = _short("comm-bias", 5.0)
    hit = run_swarm_inprocess(plain, attacks=_with_stage(plain, 4, _forged_future_as_5()),
                              monitor_lag=LAG)
    assert sum(_counter(hit, "held_corrections").values()) > 100
    assert {k for _, k, _, _ in _decisions(hit)} - {2}, "the forgery should have had an effect"

    sc = _signed(plain)
    clean = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG)
    forger = _forged_future_as_5()
    forged = run_swarm_inprocess(sc, attacks=_with_stage(sc, 4, forger), monitor_lag=LAG)
    assert forger.injected == sc.ticks - 100
    for i, x in forged.items():
        expect = 0 if i in (4, 5) else forger.injected  # 4: the forger's host sends them
        assert x["frames"]["unsigned"] == expect, i
        assert x["runtime"]["held_corrections"] == 0 and x["runtime"]["late_corrections"] == 0
    assert _decisions(forged) == _decisions(clean)
    assert _alarms(forged) == _alarms(clean)
    assert [x["final_truth"] for x in forged.values()] == [
        x["final_truth"] for x in clean.values()]


def test_a_non_finite_held_is_counted_and_ignored() -> None:
    """A CRC-valid MAVGUARD_HELD with a NaN component (faulty or hostile sender) never
    crashes a lagged receiver and is never applied: counted in ``bad_content``."""
    sc = _short("hexagon", 2.0)

    def nan_held(k: int) -> Any:
        return codec.dialect.MAVLink_mavguard_held_message(k + 2, math.nan, 0.0, 0.0)

    stage = HeldInjector(3, lambda k: k, [0.0, 0.0], start_tick=10, raw=nan_held)
    clean = run_swarm_inprocess(sc, monitor_lag=LAG)
    s = run_swarm_inprocess(sc, attacks=_with_stage(sc, 1, stage), monitor_lag=LAG)
    for i, x in s.items():
        assert x["frames"]["bad_content"] == (0 if i in (1, 3) else stage.injected), i
        assert x["runtime"]["held_corrections"] == 0
    assert [x["final_truth"] for x in s.values()] == [x["final_truth"] for x in clean.values()]
    assert _decisions(s) == [] and _alarms(s) == []


# --------------------------------------------------------------------------- fallback paths


@pytest.mark.parametrize("delay", [1, 4, 5, 6, 7, 8])
def test_a_long_hold_falls_back_with_exact_counters(delay: int) -> None:
    """UAV-1 gets UAV-2's frames of ticks 100.. ``delay`` ticks late (``delay`` consecutive
    hits). UAV-1 controls on held data for ``delay`` ticks; a hold of tick t is corrected
    iff the state of t is in by ``t + lag - margin``, so the first ``delay - (lag - margin)``
    holds are not (held_uncorrected, the flag-and-restart fallback) and the last
    ``lag - margin`` are (one MAVGUARD_HELD each, applied by all six); states later than
    the lag are missing data to the monitor (monitor_missing). Nobody is named, no alarm."""
    sc = _short("hexagon", 4.0)
    s = run_swarm_inprocess(sc, late=_hits({(1, 2): range(100, 100 + delay)}), monitor_lag=LAG)
    corrected = min(delay, LAG - HELD_MARGIN)
    others = {i: 0 for i in sc.swarm.ids if i != 1}
    assert _counter(s, "missing_inputs") == {1: delay, **others}
    assert _counter(s, "held_sent") == {1: corrected, **others}
    assert _counter(s, "held_uncorrected") == {1: delay - corrected, **others}
    assert _counter(s, "monitor_missing") == {1: max(0, delay - LAG), **others}
    assert _counter(s, "held_corrections") == {i: corrected for i in sc.swarm.ids}
    assert _counter(s, "late_corrections") == {i: 0 for i in sc.swarm.ids}
    assert _decisions(s) == [] and _alarms(s) == []


def test_a_held_message_after_its_tick_restarts_the_receiver_only() -> None:
    """UAV-1 holds UAV-2's tick-100 state one tick (its MAVGUARD_HELD goes out at tick 102);
    UAV-1's frames to UAV-4 (not a neighbour) of ticks 102-107 come 6 ticks late, so UAV-4
    gets that HELD after processing tick 101: late_corrections at UAV-4 only, which does not
    apply it; everybody else does. Nobody is named, no alarm."""
    sc = _short("hexagon", 4.0)
    late = _hits({(1, 2): [100], (4, 1): range(102, 102 + LAG)})
    s = run_swarm_inprocess(sc, late=late, monitor_lag=LAG)
    assert _counter(s, "held_sent") == {1: 1, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0}
    assert _counter(s, "late_corrections") == {1: 0, 2: 0, 3: 0, 4: 1, 5: 0, 6: 0}
    assert _counter(s, "held_corrections") == {1: 1, 2: 1, 3: 1, 4: 0, 5: 1, 6: 1}
    assert all(c == 0 for c in _counter(s, "held_uncorrected").values())
    assert _decisions(s) == [] and _alarms(s) == []
    # one tick less and the HELD is in time at UAV-4 too
    s = run_swarm_inprocess(sc, late=_hits({(1, 2): [100], (4, 1): range(102, 101 + LAG)}),
                            monitor_lag=LAG)
    assert _counter(s, "late_corrections") == {i: 0 for i in sc.swarm.ids}
    assert _counter(s, "held_corrections") == {i: 1 for i in sc.swarm.ids}


def test_holds_in_the_first_ticks_are_corrected() -> None:
    """Late deliveries from tick 0, before anything was ever received from the neighbour
    (the control runs without it) and before the monitor's first step: every hold is
    corrected, nothing is named."""
    sc = _short("hexagon", 2.0)
    late = _hits({(1, 2): range(0, 3), (3, 2): [0], (5, 4): range(2, 5)})
    s = run_swarm_inprocess(sc, late=late, monitor_lag=LAG)
    assert _counter(s, "missing_inputs") == {1: 3, 2: 0, 3: 1, 4: 0, 5: 3, 6: 0}
    assert sum(_counter(s, "held_sent").values()) == 7
    assert all(c == 7 for c in _counter(s, "held_corrections").values())
    assert all(c == 0 for c in _counter(s, "held_uncorrected").values())
    assert _decisions(s) == [] and _alarms(s) == []
    assert all(x["ready_tick"] is not None for x in s.values())


# --------------------------------------------------------------------------- lockstep


_RUN_DEPENDENT = {"wall_time_s", "max_rss_mb", "cpu_s", "cpu_run_s"}


def _stable(s: Summaries) -> dict[int, dict[str, Any]]:
    return {i: {k: v for k, v in x.items() if k not in _RUN_DEPENDENT} for i, x in s.items()}


def test_lockstep_is_deterministic_and_deaf_to_held_frames() -> None:
    """Lag 0: two runs give identical summaries; a foreign MAVGUARD_HELD injected every
    tick (future ticks, a large du, claiming to be UAV-5) is received and checked but
    changes no decision, alarm, removal or state; the same injection with the lag does
    (it is applied)."""
    sc = _short("removal", 5.0)
    one = run_swarm_inprocess(sc, attacks=attack_placement(sc))
    two = run_swarm_inprocess(sc, attacks=attack_placement(sc))
    assert _stable(one) == _stable(two)
    forger = HeldInjector(5, lambda k: k + 1, [0.5, -0.5], start_tick=50)
    forged = run_swarm_inprocess(sc, attacks=_with_stage(sc, 4, forger))
    for key in ("decisions", "alarms", "accusations", "removals", "removed", "truth",
                "final_believed", "ready_tick"):
        assert [x[key] for x in forged.values()] == [x[key] for x in one.values()], key
    for i in (1, 2, 3, 6):  # everybody but the forger's host and UAV-5 checks the frames
        assert forged[i]["frames"]["checked"] == one[i]["frames"]["checked"] + forger.injected
        assert forged[i]["runtime"]["held_corrections"] is None
    lagged_forger = HeldInjector(5, lambda k: k + 1, [0.5, -0.5], start_tick=50)
    lagged = run_swarm_inprocess(sc, attacks=_with_stage(sc, 4, lagged_forger),
                                 monitor_lag=LAG)
    assert sum(_counter(lagged, "held_corrections").values()) > 0


# --------------------------------------------------------------------------- replay


@pytest.fixture(scope="module")
def lagged_capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scenario, Summaries]:
    """comm-bias (attack from 2 s), 5 s, 3 % late deliveries, the realtime monitor lag,
    recorded in process and merged (the inputs' run record carries monitor_lag)."""
    out = tmp_path_factory.mktemp("lagged")
    base = load_scenario("comm-bias")
    attack = dataclasses.replace(base.attacks[0], start_s=2.0)
    sc = dataclasses.replace(base, duration_s=5.0, attacks=(attack,))
    live = run_swarm_inprocess(sc, attacks=attack_placement(sc), out_dir=out,
                               late=_random_late(sc, 0.03, 1), monitor_lag=LAG)
    merge(sorted(out.glob("uav-*.mcap")), out / "capture.mcap")
    return out / "capture.mcap", sc, live


def test_replay_of_a_lagged_capture_is_exact(
        lagged_capture: tuple[Path, Scenario, Summaries]) -> None:
    capture, sc, live = lagged_capture
    assert sum(_counter(live, "held_sent").values()) > 30
    rep = replay_capture(capture, sc)
    assert rep.complete
    assert _decisions(rep.summaries) == _decisions(live)
    assert {k for _, k, _, _ in _decisions(live)} == {2}
    assert _alarms(rep.summaries) == _alarms(live)
    for i in sc.swarm.ids:
        assert rep.summaries[i]["ready_tick"] == live[i]["ready_tick"]
        assert rep.summaries[i]["accusations"] == live[i]["accusations"]
    # replayed without the lag, the same capture gives other decisions: the lag matters
    assert _decisions(replay_capture(capture, sc, monitor_lag=0).summaries) != _decisions(live)


def test_replay_of_a_cut_lagged_capture_stops_at_the_cut(
        lagged_capture: tuple[Path, Scenario, Summaries], tmp_path: Path) -> None:
    capture, sc, live = lagged_capture
    data = capture.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = replay_capture(cut, sc)
    assert not rep.complete
    assert 0.4 * sc.ticks < rep.ticks < 0.8 * sc.ticks
    # control ticks up to the cut, monitor data ticks up to ``lag`` fewer
    last_data = rep.ticks - 1 - LAG
    want = [d for d in _decisions(live) if d[2] <= last_data]
    assert want, "the cut should keep some decisions"
    assert _decisions(rep.summaries) == want
    assert _alarms(rep.summaries) == [a for a in _alarms(live) if a[1] <= last_data]


def test_replay_of_a_lagged_removal_capture_is_exact(tmp_path: Path) -> None:
    """removal with 3 % late deliveries and the lag, recorded and replayed: the same
    decisions, alarms, accusations and removals (the graph change path of the lagged
    monitor, replayed)."""
    sc = _short("removal", 5.5)
    live = run_swarm_inprocess(sc, attacks=attack_placement(sc), out_dir=tmp_path,
                               late=_random_late(sc, 0.03, 5), monitor_lag=LAG)
    merge(sorted(tmp_path.glob("uav-*.mcap")), tmp_path / "capture.mcap")
    rep = replay_capture(tmp_path / "capture.mcap", sc)
    assert {r["node"] for x in live.values() for r in x["removals"]} == {2}
    assert _decisions(rep.summaries) == _decisions(live)
    assert _alarms(rep.summaries) == _alarms(live)
    for i in sc.swarm.ids:
        for key in ("accusations", "removals", "removed", "ready_tick"):
            assert rep.summaries[i][key] == live[i][key], (i, key)


def test_parallel_replay_of_a_lagged_capture_equals_serial(
        lagged_capture: tuple[Path, Scenario, Summaries]) -> None:
    capture, sc, live = lagged_capture
    serial = replay_capture(capture, sc)
    parallel = replay_capture(capture, sc, jobs=2)
    assert _decisions(parallel.summaries) == _decisions(serial.summaries) == _decisions(live)
    assert _alarms(parallel.summaries) == _alarms(serial.summaries)


def test_merge_with_standard_metadata_keeps_the_monitor_lag(
        lagged_capture: tuple[Path, Scenario, Summaries], tmp_path: Path) -> None:
    capture, sc, live = lagged_capture
    out = tmp_path / "merged.mcap"
    merge(sorted(capture.parent.glob("uav-*.mcap")), out,
          metadata=capture_metadata(sc.name, ""))
    assert _decisions(replay_capture(out, sc).summaries) == _decisions(live)


def test_inprocess_late_runs_use_the_lag_and_pass_removal() -> None:
    """tools.launcher.run_inprocess(late=...) (mavguard sweep --late): the lag is on
    (monitor_lag_ticks in every summary) and removal's acceptance holds at 5 %."""
    sc = load_scenario("removal")
    s = run_inprocess(sc, late=0.05, late_seed=3)
    assert all(x["runtime"]["monitor_lag_ticks"] == LAG for x in s.values())
    check_removal(build_report(sc, s, wall_time_s=None), 0.0)


# --------------------------------------------------------------------------- late reports

LATE_REPORT_CASES = [("node-attack", 3.0, 33), ("comm-bias", 5.0, 207), ("removal", 6.0, 208)]
"""(scenario, duration, first control tick of a 2-tick late UAV-1 -> UAV-6 delivery): the
control ticks right after the one that processed the first isolation's data tick."""


@pytest.fixture(scope="module")
def late_onset_runs() -> Callable[[str, float, int], Summaries]:
    """The lagged run of a :data:`LATE_REPORT_CASES` case with its 2-tick late UAV-1 ->
    UAV-6 delivery, run once for the two tests that check it."""
    done: dict[tuple[str, float, int], Summaries] = {}

    def get(name: str, duration_s: float, start: int) -> Summaries:
        if (name, duration_s, start) not in done:
            sc = _short(name, duration_s)
            done[(name, duration_s, start)] = run_swarm_inprocess(
                sc, attacks=attack_placement(sc), monitor_lag=LAG,
                late=_hits({(6, 1): range(start, start + 2)}))
        return done[(name, duration_s, start)]

    return get


@pytest.mark.parametrize(("name", "duration_s", "start"), LATE_REPORT_CASES,
                         ids=[c[0] for c in LATE_REPORT_CASES])
def test_a_short_late_delivery_at_the_onset_stays_within_the_lag(
        name: str, duration_s: float, start: int,
        late_onset_runs: Callable[[str, float, int], Summaries]) -> None:
    """The premise of the xfail below: UAV-1's frames to UAV-6 two ticks late at the
    attack onset are all within the lag (every hold corrected, nothing missing)."""
    s = late_onset_runs(name, duration_s, start)
    assert _counter(s, "missing_inputs")[6] == 2
    assert _counter(s, "held_sent")[6] == 2
    assert all(c == 0 for c in _counter(s, "held_uncorrected").values())
    assert all(c == 0 for c in _counter(s, "monitor_missing").values())
    assert all(c == 0 for c in _counter(s, "late_corrections").values())


@pytest.mark.parametrize(("name", "duration_s", "start"), LATE_REPORT_CASES,
                         ids=[c[0] for c in LATE_REPORT_CASES])
def test_a_late_report_at_the_onset_names_nobody_honest(
        name: str, duration_s: float, start: int,
        late_onset_runs: Callable[[str, float, int], Summaries]) -> None:
    sc = _short(name, duration_s)
    clean = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG)
    s = late_onset_runs(name, duration_s, start)
    assert {k for _, k, _, _ in _decisions(clean)} == {2}
    assert {k for _, k, _, _ in _decisions(s)} == {2}
    assert {r["node"] for x in s.values() for r in x["removals"]} <= {2}


# --------------------------------------------------------------------------- a lying sender


def _stale_held_from_target(sc: Scenario) -> HeldInjector:
    """The compromised target itself (it has the key: signed on its own second link id)
    adds MAVGUARD_HELD(tick 0, tiny du) to every broadcast from 1 s before the attack: each
    one comes 'after its tick was processed' at every receiver."""
    key = SigningConfig(enabled=True, key=sc.signing.key, link_id=sc.signing.link_id + 1)
    start = int(sc.attacks[0].start_s * sc.rate_hz) - sc.rate_hz
    return HeldInjector(2, lambda k: 0, [1e-6, 0.0], start_tick=start, signing=key)


def test_stale_held_frames_are_signed_and_reach_every_receiver() -> None:
    """The premise of the test below: the compromised target's stale HELDs pass the
    signature check and take the late_corrections path at every other agent, every tick."""
    sc = _signed(_short("comm-bias", 5.0))
    stage = _stale_held_from_target(sc)
    s = run_swarm_inprocess(sc, attacks=_with_stage(sc, 2, stage), monitor_lag=LAG)
    assert all(x["frames"]["rejected"] == 0 for x in s.values())
    assert _counter(s, "late_corrections") == {
        i: 0 if i == 2 else stage.injected for i in sc.swarm.ids}


def test_a_compromised_agent_cannot_hide_behind_stale_held_frames() -> None:
    """The late-correction guard (LATE_CORRECTION_GUARD_S, 18e0f70): stale HELDs every tick
    from the attacker restart each receiver's filters at most once a second, so both
    neighbours still name it (before the guard: nobody did)."""
    sc = _signed(_short("comm-bias", 5.0))
    s = run_swarm_inprocess(sc, attacks=_with_stage(sc, 2, _stale_held_from_target(sc)),
                            monitor_lag=LAG)
    assert {(o, k) for o, k, _, _ in _decisions(s)} == {(1, 2), (3, 2)}


class RotatingStaleHeld:
    """A keyholder forging stale MAVGUARD_HELD(tick 0) under the sysids ``forge_as`` in
    turn, one every ``every`` ticks (each sysid every ``every * len(forge_as)`` ticks), signed
    with the swarm key on its own link id: MAVLink signing authenticates the key, not the
    sysid."""

    def __init__(self, forge_as: tuple[int, ...], key: SigningConfig, every: int) -> None:
        self.name = "stale-held-rotating"
        self.links = {i: Link(i, signing=key) for i in forge_as}
        self.forge_as = forge_as
        self.every = every
        self.injected = 0

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        return [frame]

    def poll(self, t_ns: int) -> list[bytes]:
        k = round(t_ns / PERIOD_NS)
        if k % self.every:
            return []
        sysid = self.forge_as[(k // self.every) % len(self.forge_as)]
        self.injected += 1
        return [self.links[sysid].encode(codec.held_message(0, [1e-6, 0.0]), t_ns)]

    def drain_events(self) -> list[dict[str, Any]]:
        return []


@pytest.mark.xfail(strict=True, reason=(
    "WEAKNESS: the late-correction guard is per sender sysid, and any keyholder can sign "
    "frames under any sysid: the compromised UAV-2 forging a stale MAVGUARD_HELD every 11 "
    "ticks under the five other sysids in turn (each sysid every 55 ticks, just over the 1 s "
    "guard) still restarts every receiver's filters every 11 ticks, and its comm-bias "
    "attack is never isolated (node-attack and comm-noise likewise)"))
def test_the_late_correction_guard_cannot_be_dodged_by_rotating_sysids() -> None:
    sc = _signed(_short("comm-bias", 5.0))
    key = SigningConfig(enabled=True, key=sc.signing.key, link_id=sc.signing.link_id + 1)
    stage = RotatingStaleHeld((1, 3, 4, 5, 6), key, 11)
    s = run_swarm_inprocess(sc, attacks=_with_stage(sc, 2, stage), monitor_lag=LAG)
    assert all(x["frames"]["rejected"] == 0 for x in s.values())
    late = _counter(s, "late_corrections")
    assert min(late[i] for i in (1, 3, 4, 5, 6)) >= 0.7 * stage.injected
    assert {(o, k) for o, k, _, _ in _decisions(s)} == {(1, 2), (3, 2)}


# --------------------------------------------------------------------------- two removals

TWO_REMOVALS = """\
name = "two-removals"
duration_s = 3.0
rate_hz = 50
seed = 3
clock = "lockstep"

[swarm]
agents = 6
graph = "circulant:1,2"
formation = "hexagon"

[monitor]
remove = true
quorum = 1
"""


class ForgedAccusations:
    """On a receiver's inbound chain: MAVGUARD_ACCUSATION(k - 1, accuser, suspect) at tick
    ``k`` for each ``(k, suspect)`` of ``plan``, the accuser a neighbour of the suspect
    other than the receiver (its own sysid would be ignored) in ``accusers[suspect]``: every
    agent gets the same accusations at the same tick, so every agent removes the same
    nodes at the same ticks, as after genuine isolations."""

    def __init__(self, receiver: int, plan: list[tuple[int, int]],
                 accusers: Mapping[int, tuple[int, ...]]) -> None:
        self.name = "forged-accusations"
        self.receiver = receiver
        self.plan = plan
        self.accusers = accusers
        self.links: dict[int, Link] = {}

    def process(self, frame: bytes, t_ns: int) -> list[bytes]:
        return [frame]

    def poll(self, t_ns: int) -> list[bytes]:
        k = round(t_ns / PERIOD_NS)
        out = []
        for tick, suspect in self.plan:
            if tick == k:
                accuser = next(a for a in self.accusers[suspect] if a != self.receiver)
                link = self.links.setdefault(accuser, Link(accuser))
                out.append(link.encode(codec.accusation_message(k - 1, accuser, suspect, "node"),
                                       t_ns))
        return out

    def drain_events(self) -> list[dict[str, Any]]:
        return []


def _two_removals_scenario(tmp_path: Path) -> Scenario:
    path = tmp_path / "two-removals.toml"
    path.write_text(TWO_REMOVALS)
    return load_scenario(path)


def _two_removals(tmp_path: Path, gap: int, lag: int, out_dir: Path | None = None
                  ) -> Summaries:
    sc = _two_removals_scenario(tmp_path)
    plan = [(100, 2), (100 + gap, 4)]
    # neighbours of 2 and (once 2 is gone) of 4 on circulant:1,2 of 6
    accusers = {2: (1, 3, 4, 6), 4: (3, 5, 6)}

    def place(agent_id: int) -> AgentAttacks:
        return AgentAttacks(inbound=(ForgedAccusations(agent_id, plan, accusers),))

    s = run_swarm_inprocess(sc, attacks=place, monitor_lag=lag, out_dir=out_dir)
    assert {(i, r["node"], r["tick"]) for i, x in s.items() for r in x["removals"]} == {
        (i, node, tick + 1) for i in sc.swarm.ids for tick, node in plan}
    return s


@pytest.mark.parametrize("gap", [1, 8])
def test_two_removals_apart_or_together_leave_the_monitors_quiet(tmp_path: Path, gap: int
                                                                 ) -> None:
    """UAV-2 then UAV-4 removed (circulant:1,2 stays connected), ``gap`` ticks apart, no
    attack: no alarm and no decision in lockstep nor with the lag."""
    for lag in (0, LAG):
        s = _two_removals(tmp_path, gap, lag)
        assert _decisions(s) == [] and _alarms(s) == [], (lag, _alarms(s))


@pytest.mark.parametrize("gap", [3, 6])
def test_two_removals_within_the_lag_leave_the_monitors_quiet(tmp_path: Path, gap: int
                                                             ) -> None:
    assert _alarms(_two_removals(tmp_path, gap, 0)) == []
    s = _two_removals(tmp_path, gap, LAG)
    assert _decisions(s) == [] and _alarms(s) == []


# --------------------------------------------------------------------------- delay attacks


def _delay_and_bias(delay_s: float) -> Scenario:
    """UAV-2's frames delayed by ``delay_s`` from 2 s (its outbound link), then a keyed
    bias on UAV-5 from 4 s."""
    from attacks.spec import parse_attack_cli

    base = _short("comm-bias", 6.0)
    delay = parse_attack_cli(f"delay:target=2,start_s=2.0,delay_s={delay_s}")
    bias = dataclasses.replace(base.attacks[0], target=5, start_s=4.0)
    return dataclasses.replace(base, attacks=(delay, bias))


@pytest.mark.parametrize("delay_s", [0.04, 0.08])
def test_a_delay_within_the_correction_window_is_compensated(delay_s: float) -> None:
    """A delay of UAV-2's frames by up to ``lag - margin`` ticks is network latency to the
    lagged monitor: every hold corrected, UAV-2 not named, and the later bias on UAV-5 is
    named by its neighbours at 4.02 s as without the delay."""
    sc = _delay_and_bias(delay_s)
    s = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG)
    assert sum(_counter(s, "held_sent").values()) > 300
    assert sum(_counter(s, "held_uncorrected").values()) == 0
    assert {(o, k, t) for o, k, t, _ in _decisions(s)} == {(4, 5, 201), (6, 5, 201)}


@pytest.mark.parametrize("delay_s", [0.1, 0.12])
def test_a_delay_beyond_the_correction_window_is_named(delay_s: float) -> None:
    sc = _delay_and_bias(delay_s)
    s = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG)
    assert sum(_counter(s, "held_uncorrected").values()) > 300
    assert sum(_counter(s, "monitor_missing").values()) == 0
    assert {(o, k) for o, k, _, _ in _decisions(s)} & {(1, 2), (3, 2)}, _decisions(s)


def test_replay_of_two_lagged_removals_is_exact(tmp_path: Path) -> None:
    """The lagged graph-change path in replay (the bank's pending rebuild, the states it
    still needs decoded): a recorded run with two removals 8 ticks apart replays to the
    same removals, accusations, alarms and decisions."""
    out = tmp_path / "run"
    out.mkdir()
    live = _two_removals(tmp_path, 8, LAG, out_dir=out)
    merge(sorted(out.glob("uav-*.mcap")), out / "capture.mcap")
    rep = replay_capture(out / "capture.mcap", _two_removals_scenario(tmp_path))
    assert rep.complete
    for i in live:
        for key in ("removals", "removed", "accusations", "alarms", "decisions", "ready_tick"):
            assert rep.summaries[i][key] == live[i][key], (i, key)


def test_replay_of_a_signed_lagged_capture_is_exact(tmp_path: Path) -> None:
    """Signing on, 3 % late deliveries (late frames consumed ticks after their signing
    timestamps): the replay's fresh links accept every recorded frame (no rejection) and
    reproduce the run's decisions and alarms."""
    sc = _signed(_short("comm-bias", 5.0))
    live = run_swarm_inprocess(sc, attacks=attack_placement(sc), out_dir=tmp_path,
                               late=_random_late(sc, 0.03, 6), monitor_lag=LAG)
    merge(sorted(tmp_path.glob("uav-*.mcap")), tmp_path / "capture.mcap")
    rep = replay_capture(tmp_path / "capture.mcap", sc)
    assert all(x["frames"]["rejected"] == 0 for x in rep.summaries.values())
    assert sum(_counter(live, "held_sent").values()) > 30
    assert _decisions(rep.summaries) == _decisions(live)
    assert {k for _, k, _, _ in _decisions(live)} == {2}
    assert _alarms(rep.summaries) == _alarms(live)


@pytest.mark.xfail(strict=True, reason=(
    "FALLBACK COST: one hold that cannot be corrected in time (UAV-1 gets UAV-2's frames 5 "
    "ticks late once, 0.1 s before the attack) falls back to flag-and-restart; the "
    "restarted filters are not warm when the bias starts and comm-bias is named at 5.54 s "
    "by UAV-1 only, class 'node' (with 4 late ticks, all corrected: both neighbours at "
    "4.02 s, class 'comm', as without late data). "
    "HELD_MARGIN = 1 only moves the case by a tick (measured: 5 late ticks then corrected, "
    "6 cost the same): the cost is the flag-and-restart fallback's"))
def test_one_uncorrected_hold_before_the_attack_costs_no_detection() -> None:
    sc = load_scenario("comm-bias")
    s = run_swarm_inprocess(sc, attacks=attack_placement(sc), monitor_lag=LAG,
                            late=_hits({(1, 2): range(195, 196 + LAG - HELD_MARGIN)}))
    assert _counter(s, "held_uncorrected")[1] == 1
    assert _decisions(s) == [(1, 2, 201, "comm"), (3, 2, 201, "comm")]
