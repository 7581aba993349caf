"""The second-round attack shapes (SPEC §6): ``bias.rate`` ramps, ``on_s`` / ``off_s``.

Real MAVLink 2 frames (pymavlink-encoded, decoded by pymavlink) through the stages;
exact scenario times in, so the schedule edges are tested to the nanosecond. The same
keys in a scenario table and in a ``mavguard proxy --attack`` spec; the attack-truth
events (what ``/attack/truth`` records) at every phase edge; and one lockstep swarm run
that flies an intermittent emulator node attack.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from agents.errors import ConfigError
from attacks import build_stage, disturbance_for, parse_attack_table
from attacks.spec import attack_table, parse_attack_cli
from tools.launcher import run_inprocess
from tools.run_report import build_report
from tools.scenario import load_scenario

AGENTS = (1, 2, 3, 4, 5, 6)
MS = 1_000_000
S = 1_000_000_000


def spec(**kw: Any) -> Any:
    return parse_attack_table(kw, agents=AGENTS, duration_s=100.0)


def lpn(t_ns: int, x: float = 1.0, sysid: int = 2) -> bytes:
    mav = mavlink.MAVLink(None, sysid, 1)
    return mavlink.MAVLink_local_position_ned_message(t_ns // MS, x, 2.0, 0.0, 0.1, 0.0,
                                                      0.0).pack(mav)


def sent_x(frames: list[bytes]) -> float:
    msgs = mavlink.MAVLink(None, 255, 1).parse_buffer(frames[0])
    assert msgs is not None and len(msgs) == 1
    return float(msgs[0].x)


# ----------------------------------------------------------------------- ramp bias


def test_ramp_bias_offset_grows_with_rate_from_start() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.1, rate=0.05, start_s=2.0))
    assert sent_x(stage.process(lpn(S), S)) == pytest.approx(1.0)  # before the window
    for t_s in (2.0, 3.0, 6.0, 12.5):
        t = round(t_s * S)
        expected = 1.0 + 0.1 + 0.05 * (t_s - 2.0)
        assert sent_x(stage.process(lpn(t), t)) == pytest.approx(expected, abs=1e-6)


def test_bias_without_rate_is_the_constant_bias() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.3, start_s=1.0))
    xs = [sent_x(stage.process(lpn(t), t)) for t in (S, 5 * S, 50 * S)]
    assert xs == pytest.approx([1.3, 1.3, 1.3])
    assert stage.spec.params["rate"] == 0.0


def test_a_negative_ramp_and_the_ramp_on_all_axes() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.0, rate=-0.5, axis="all"))
    msgs = mavlink.MAVLink(None, 255, 1).parse_buffer(stage.process(lpn(2 * S), 2 * S)[0])
    assert msgs is not None
    assert (msgs[0].x, msgs[0].y, msgs[0].z) == pytest.approx((0.0, 1.0, -1.0))


def test_rate_is_a_bias_key_only() -> None:
    with pytest.raises(ConfigError, match="unknown key 'rate'"):
        spec(kind="node", target=2, magnitude=1.0, rate=0.1)
    with pytest.raises(ConfigError, match="key 'rate' must be a number"):
        spec(kind="bias", target=2, magnitude=1.0, rate="fast")


# -------------------------------------------------------------------- intermittent


def test_intermittent_schedule_phases_and_edges() -> None:
    s = spec(kind="drop", target=2, start_s=1.0, stop_s=3.1, on_s=0.2, off_s=0.8)
    on = [t for t in range(0, 4 * S, 10 * MS) if s.active(t)]
    # [1.0, 1.2), [2.0, 2.2), [3.0, 3.1): 20 + 20 + 10 samples at 10 ms
    assert len(on) == 50
    assert s.active(S) and s.active(1_199_999_999) and not s.active(1_200_000_000)
    assert not s.active(1_999_999_999) and s.active(2 * S)
    assert s.active(3_099_999_999) and not s.active(3_100_000_000)
    assert s.next_change_ns(0) == S
    assert s.next_change_ns(S) == 1_200_000_000
    assert s.next_change_ns(1_500_000_000) == 2 * S
    assert s.next_change_ns(3 * S) == 3_100_000_000
    assert s.next_change_ns(3_100_000_000) is None


def test_intermittent_without_stop_repeats_to_the_end() -> None:
    s = spec(kind="bias", target=2, magnitude=0.5, start_s=0.5, on_s=0.1, off_s=0.1)
    assert all(s.active(round((0.5 + 0.2 * k) * S)) for k in range(200))
    assert not any(s.active(round((0.6 + 0.2 * k) * S)) for k in range(200))


def test_intermittent_stage_alters_only_inside_on_phases_and_says_so() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.5, start_s=1.0, stop_s=3.0,
                             on_s=0.2, off_s=0.8))
    altered = []
    for k in range(200):  # 0 .. 4 s at 50 Hz
        t = k * 20 * MS
        if sent_x(stage.process(lpn(t), t)) != pytest.approx(1.0):
            altered.append(t)
    assert len(altered) == 20  # 10 ticks in each of [1.0, 1.2) and [2.0, 2.2)
    assert altered[0] == S and altered[-1] == 2_180_000_000
    events = stage.drain_events()
    assert [(e["event"], e["t_ns"]) for e in events] == [
        ("on", S), ("off", 1_200_000_000), ("on", 2 * S), ("off", 2_200_000_000)]
    assert events[0]["params"]["on_s"] == 0.2 and events[0]["params"]["off_s"] == 0.8
    assert stage.counters["altered"] == 20


def test_intermittent_ramp_keeps_the_ramp_clock_from_start() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.0, rate=1.0, start_s=1.0,
                             on_s=0.5, off_s=0.5))
    assert sent_x(stage.process(lpn(2 * S), 2 * S)) == pytest.approx(2.0)  # 1 + 1 * (2 - 1)
    assert sent_x(stage.process(lpn(2_600_000_000), 2_600_000_000)) == pytest.approx(1.0)


def test_spoof_injects_only_in_on_phases_and_wakes_at_the_edges() -> None:
    stage = build_stage(spec(kind="spoof", target=2, start_s=1.0, on_s=0.1, off_s=0.3))
    stage.process(lpn(S - 20 * MS), S - 20 * MS)  # the spoofer learns the target
    injected = [t for t in range(S, 2 * S, 20 * MS) if stage.poll(t)]
    assert injected == [S + k * 20 * MS for k in range(5)] + [
        1_400_000_000 + k * 20 * MS for k in range(5)] + [
        1_800_000_000 + k * 20 * MS for k in range(5)]
    assert stage.next_deadline_ns(1_150_000_000) == 1_400_000_000


def test_emulator_node_attack_pushes_only_in_on_phases() -> None:
    s = spec(kind="node", target=2, magnitude=0.5, start_s=1.0, on_s=0.2, off_s=0.8)
    pushes = 0
    for k in range(150):  # 0 .. 3 s at 50 Hz
        d = disturbance_for(s, k * 20 * MS, 2)
        if d is not None:
            assert np.array_equal(d, [0.5, 0.0])
            pushes += 1
    assert pushes == 20


@pytest.mark.parametrize("keys, message", [
    ({"on_s": 0.2}, "'on_s' and 'off_s' go together"),
    ({"off_s": 0.2}, "'on_s' and 'off_s' go together"),
    ({"on_s": 0.0, "off_s": 0.5}, "key 'on_s' must be > 0"),
    ({"on_s": 0.2, "off_s": -1.0}, "key 'off_s' must be > 0"),
    ({"on_s": "x", "off_s": 0.5}, "key 'on_s' must be a number"),
])
def test_bad_intermittent_keys_are_one_line_errors(keys: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        spec(kind="noise", target=2, magnitude=0.1, **keys)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------ file and command line


def test_table_round_trip_and_the_command_line_say_the_same() -> None:
    table = {"kind": "bias", "target": 2, "magnitude": 0.1, "rate": 0.05, "start_s": 1.0,
             "on_s": 0.2, "off_s": 0.8}
    from_file = spec(**table)
    assert spec(**attack_table(from_file)) == from_file
    from_cli = parse_attack_cli("bias:magnitude=0.1,rate=0.05,start_s=1.0,on_s=0.2,off_s=0.8",
                                target=2)
    assert from_cli == dataclasses.replace(from_file)
    assert from_file.as_dict()["rate"] == 0.05 and from_file.as_dict()["on_s"] == 0.2
    with pytest.raises(ConfigError, match="'on_s' and 'off_s' go together"):
        parse_attack_cli("drop:on_s=0.2")


# ------------------------------------------------------------------- in the swarm


def test_intermittent_node_attack_in_a_lockstep_swarm(tmp_path: Path) -> None:
    base = load_scenario("node-attack")
    attack = spec(kind="node", target=2, magnitude=2.0, start_s=1.0, on_s=0.2, off_s=0.8)
    scenario = dataclasses.replace(base, duration_s=3.0, attacks=(attack,),
                                   monitor=dataclasses.replace(base.monitor, remove=False))
    report = build_report(scenario, run_inprocess(scenario, tmp_path), wall_time_s=None)
    named = {d["suspect"] for d in report["decisions"]}
    assert named == {2}
    assert min(d["t_s"] for d in report["decisions"]) >= 1.0
    assert report["attacks"][0]["on_s"] == 0.2
    with (tmp_path / "uav-2.mcap").open("rb") as f:
        truth = [json.loads(m.data) for _, _, m in
                 make_reader(f).iter_messages(topics=["/attack/truth"])]
    assert [(t["active"], t["t_s"]) for t in truth] == [
        (1, 1.0), (0, 1.2), (1, 2.0), (0, 2.2)]
