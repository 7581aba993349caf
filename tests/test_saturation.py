"""Saturation in the monitors' exact model (issue 17): ``du = sat(u) - u`` broadcast as
``MAVGUARD_SATURATION`` and admitted by :class:`agents.held.SaturationCheck`
(docs/detection.md, "Saturation")."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.config import SwarmConfig, VehicleConfig
from agents.core import AgentCore, Command
from agents.held import SaturationCheck
from agents.model import axis_discrete
from bridge import codec
from bridge.link import Link
from bridge.protocol import InputAssembler, outbound_messages
from tests.capture_runs import assert_replay_reaches
from tools.launcher import run_inprocess
from tools.run_report import build_report
from tools.scenario import Scenario, scenario_from_dict

RATE = 50.0
MAX_ACCEL = 3.0
NOISY = {"process_noise": 0.05, "sensor_noise_m": 0.01}


def _scenario(duration_s: float, max_accel: float | None = MAX_ACCEL,
              attack: dict[str, Any] | None = None, agents: int = 6) -> Scenario:
    """The realism bench's saturation condition: random start over 3 m (commands of
    several m/s^2 in the convergence), the noisy level, lockstep."""
    vehicle: dict[str, Any] = dict(NOISY)
    if max_accel is not None:
        vehicle["max_accel"] = max_accel
    swarm: dict[str, Any] = {"agents": agents, "initial": "random", "initial_spread_m": 3.0}
    if agents != 6:
        swarm.update(graph="circulant:1,2", formation="circle")
    data: dict[str, Any] = {"name": "saturation", "duration_s": duration_s, "seed": 1,
                            "swarm": swarm, "vehicle": vehicle,
                            "monitor": {"remove": False}}
    if attack is not None:
        data["attack"] = [attack]
    return scenario_from_dict(data)


def _fly(scenario: Scenario, out_dir: Path | None = None, **kw: Any) -> dict[str, Any]:
    return build_report(scenario, run_inprocess(scenario, out_dir, **kw), wall_time_s=None)


def _without_du(monkeypatch: pytest.MonkeyPatch) -> None:
    """The switch: the agents neither broadcast nor use their ``du`` (main before this
    change); the emulators still saturate."""
    monkeypatch.setattr(Command, "saturation_of", lambda self, tick: None)
    monkeypatch.setattr(Command, "with_own", lambda self, tick, received: received)


# --------------------------------------------------------------------------- pure parts


def test_the_command_notes_the_du_the_emulator_applies() -> None:
    swarm = SwarmConfig(agents=6, initial="random", initial_spread_m=3.0)
    core = AgentCore(1, swarm, VehicleConfig(max_accel=MAX_ACCEL), _monitor(), RATE, seed=1)
    far = {j: np.array([9.0, 0.0, -9.0, 0.0]) for j in (2, 6)}
    from agents.core import TickInputs

    before = core.emulator.state.copy()
    out = core.step(TickInputs(0, far, {2: True, 6: True}))
    du = core.saturation_of(0)
    assert du is not None and np.linalg.norm(out.u) > MAX_ACCEL
    applied = out.u + du
    assert np.linalg.norm(applied) == pytest.approx(MAX_ACCEL, rel=1e-6)
    assert np.dot(du, out.u) < 0  # it shrinks the command along its direction
    ad, bd = core.emulator.ad, core.emulator.bd
    assert np.allclose(out.truth, ad @ before + bd @ applied, atol=1e-6)
    near = {j: core.believed.copy() for j in (2, 6)}
    core.step(TickInputs(1, near, {2: True, 6: True}))
    assert core.saturation_of(1) is None  # no saturation: nothing to send


def test_frames_without_saturation_are_unchanged_and_du_travels_in_its_own_frame() -> None:
    believed = np.array([1.0, 0.1, -2.0, 0.2])
    plain = outbound_messages(1, 7, believed, 2, 50, None)
    assert outbound_messages(1, 7, believed, 2, 50, None, saturation=None) == plain
    du = np.array([-0.5, 0.25])
    msgs = outbound_messages(1, 7, believed, 2, 50, None, saturation=(6, du))
    sender, receiver = Link(3), Link(1)
    frames = [sender.encode(m, 140_000_000) for m in msgs]
    assert len(frames) == 2 and frames[0] == Link(3).encode(plain[0], 140_000_000)
    (got_msg,) = receiver.receive(frames[1], 140_000_000)
    decoded = got_msg.msg
    assert decoded.get_type() == "MAVGUARD_SATURATION" and got_msg.sysid == 3
    asm = InputAssembler(1, (3,), rate_hz=50, axes=2)
    asm.feed(3, decoded, 7)
    got = asm.saturation(6)
    assert list(got) == [3] and np.array_equal(got[3], du)
    asm.feed(3, decoded, 8)  # the same tick again, after it was taken: late, not used
    assert asm.saturation(7) == {} and asm.late_corrections == 1


def _monitor() -> Any:
    from agents.config import MonitorConfig

    return MonitorConfig()


def _pair(vehicle: VehicleConfig, applied: np.ndarray, rng: np.random.Generator
          ) -> tuple[np.ndarray, np.ndarray]:
    """A sender's believed states of t and t+1 (float32) with ``applied`` over the tick."""
    ad1, bd1 = axis_discrete(vehicle, RATE)
    x0 = np.array([0.7, 1.2, -0.4, -0.8])
    x1 = x0.copy()
    for axis in range(2):
        acc = applied[axis] + vehicle.process_noise * rng.standard_normal()
        x1[2 * axis:2 * axis + 2] = ad1 @ x0[2 * axis:2 * axis + 2] + bd1[:, 0] * acc
    x1[0::2] += vehicle.sensor_noise_m * rng.standard_normal(2)
    return (x0.astype(np.float32).astype(np.float64), x1.astype(np.float32).astype(np.float64))


def test_the_check_admits_true_du_and_rejects_a_forged_one() -> None:
    """A receiver holding the sender's two states admits the ``du`` of a real saturation
    and rejects a ``du`` that would explain away a node attack (the acceleration it
    implies is not the one the broadcasts show); without ``max_accel`` every ``du`` is
    rejected; a sender it cannot check (not a neighbour) is admitted if well formed."""
    swarm = SwarmConfig(agents=6)
    vehicle = VehicleConfig(max_accel=MAX_ACCEL, **NOISY)
    rng = np.random.default_rng(3)
    u = np.array([4.0, -3.0])  # |u| = 5
    applied = u * MAX_ACCEL / 5.0
    true_du = (applied - u).astype(np.float32).astype(np.float64)
    check = SaturationCheck(1, swarm, vehicle, RATE, 1e-9)
    admitted = 0
    for _ in range(200):
        x0, x1 = _pair(vehicle, applied, rng)
        check.remember({2: x0}, {2: True})
        admitted += 2 in check.admit(10, {2: true_du}, {2: x1}, {2: True})
    assert admitted == 200 and check.rejected == 0
    # UAV-2 under a node attack d = 1 m/s^2 on x, not saturating: it claims du = d
    d = np.array([1.0, 0.0])
    calm_u = np.array([0.5, -0.3])
    x0, x1 = _pair(vehicle, calm_u + d, rng)
    check.remember({2: x0}, {2: True})
    assert check.admit(11, {2: d}, {2: x1}, {2: True}) == {}
    # the same lie while it does saturate (|u| = 5): a du along another direction
    x0, x1 = _pair(vehicle, applied + d, rng)
    check.remember({2: x0}, {2: True})
    assert check.admit(12, {2: true_du + d}, {2: x1}, {2: True}) == {}
    assert check.rejected == 2 and [r[1] for r in check.rejections] == [2, 2]
    # its own du is trusted; a two-hop sender is admitted (nothing to check it against)
    got = check.admit(13, {1: true_du, 4: true_du}, {2: x1}, {2: True})
    assert set(got) == {1, 4}
    # nothing saturates in a scenario without max_accel: a du is a lie
    plain = SaturationCheck(1, swarm, VehicleConfig(**NOISY), RATE, 1e-9)
    assert plain.admit(5, {2: true_du}, {}, {}) == {} and plain.rejected == 1
    assert not plain.active


# --------------------------------------------------------------------------- swarms


def test_a_saturated_convergence_raises_no_alarm_and_names_nobody(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Hexagon from a random start over 3 m, max_accel 3 m/s^2, noisy level: with ``du``
    in the model no alarm and no decision; without it (the switch) the same flight raises
    ``outside`` alarms in the convergence (main before this change: 21 false alarms,
    honest 1, 2, 3 named in the realism bench)."""
    scenario = _scenario(4.0)
    report = _fly(scenario)
    assert report["decisions"] == [] and report["alarms"] == []
    assert report["monitor_ready_s"] is not None and report["monitor_ready_s"] <= 0.5
    _without_du(monkeypatch)
    before = _fly(scenario)
    assert len(before["alarms"]) + len(before["decisions"]) > 0


def test_a_forged_du_does_not_hide_a_node_attack(monkeypatch: pytest.MonkeyPatch) -> None:
    """A compromised UAV-2 (it holds the key: it signs its own frames) under a node attack
    of 1 m/s^2 broadcasts the attack as its saturation ``du``. Its neighbours reject the
    forgery and isolate it; admitting every ``du`` (the check off) hides the attack."""
    attack = {"kind": "node", "target": 2, "start_s": 1.0, "axis": "x", "magnitude": 1.0}
    scenario = _scenario(2.5, max_accel=100.0, attack=attack)  # declared, never reached
    honest = Command.saturation_of

    def lying(self: Command, tick: int) -> np.ndarray | None:
        if self.agent_id == 2 and tick >= 50:  # the disturbance of that tick, as du
            return np.array([1.0, 0.0])
        return honest(self, tick)

    monkeypatch.setattr(Command, "saturation_of", lying)
    report = _fly(scenario)
    assert {d["suspect"] for d in report["decisions"]} == {2}
    assert {d["observer"] for d in report["decisions"]} == {1, 3}
    monkeypatch.setattr(SaturationCheck, "_refuse", lambda self, *a: None)
    fooled = _fly(scenario)
    assert 2 not in {d["suspect"] for d in fooled["decisions"]}


def test_a_forged_du_does_not_make_two_hop_monitors_name_an_honest_agent(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """UAV-2 (key holder) broadcasts a saturation ``du`` of 5 m/s^2 it never flew, from
    1 s to 1.2 s. Its neighbours reject it; UAV-4 and UAV-6, two hops away, cannot check
    it and model it, so UAV-2's state in their model drifts and their filters see the
    effect at their neighbours 3 and 1 (it lingers after the forgery stops). An isolation
    of a node next to a sender of an unchecked ``du`` since shortly before the anomaly
    needs that node's corroboration (SaturationCheck.unverified_near), which the honest
    UAV-3 and UAV-1 do not give: nobody is named. Without
    that rule UAV-4 and UAV-6 name the honest UAV-3 and UAV-1."""
    honest = Command.saturation_of

    def lying(self: Command, tick: int) -> np.ndarray | None:
        if self.agent_id == 2 and 50 <= tick < 60:
            return np.array([5.0, 0.0])
        return honest(self, tick)

    monkeypatch.setattr(Command, "saturation_of", lying)
    scenario = _scenario(3.0)
    report = _fly(scenario)
    assert report["decisions"] == []
    assert report["alarms"] and all(a["t_s"] >= 1.0 for a in report["alarms"])
    monkeypatch.setattr(SaturationCheck, "unverified_near", lambda self, *a: False)
    framed = _fly(scenario)
    assert {(d["observer"], d["suspect"]) for d in framed["decisions"]} == {(4, 3), (6, 1)}


@pytest.mark.parametrize("late", [0.0, 0.02])
def test_replay_of_a_saturated_flight_reaches_the_live_decisions(
        tmp_path: Path, late: float) -> None:
    """Lockstep and with emulated realtime deadline misses (monitor lag 6, held data and
    saturation together): the capture carries the ``MAVGUARD_SATURATION`` frames; the
    replay (which recomputes its own ``du``) gives the live decisions and alarms."""
    attack = {"kind": "bias", "target": 3, "start_s": 1.0, "magnitude": 0.5}
    scenario = _scenario(2.0, attack=attack)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    report = _fly(scenario, run_dir, late=late, late_seed=2)
    assert {d["suspect"] for d in report["decisions"]} == {3}
    assert all(e["t_s"] >= 1.0 for e in report["decisions"] + report["alarms"])
    assert_replay_reaches(run_dir, report, tmp_path / "replay")
    assert saturation_frames(run_dir / "capture.mcap") > 0


def saturation_frames(capture: Path) -> int:
    """``MAVGUARD_SATURATION`` frames recorded on the ``tx`` topics of ``capture``."""
    from mcap.reader import make_reader

    msgid = codec.dialect.MAVLINK_MSG_ID_MAVGUARD_SATURATION
    n = 0
    with capture.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            data = message.data
            if channel.topic.endswith("/tx") and len(data) > 9 and data[0] == 0xFD:
                n += int.from_bytes(data[7:10], "little") == msgid
    return n
