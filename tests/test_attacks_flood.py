"""The ``flood`` attack (issue 21): frames under ever new identities, next to the target.

An identity flood of 100 000 (sysid, compid, link id) triples, keyed (a compromised
member signs them all), leaves a lockstep run's decisions and trajectories as they are
without it, and the receivers' signing state stays bounded.
"""

from __future__ import annotations

import dataclasses

import pytest

from agents.errors import ConfigError
from attacks.flood import identity
from attacks.registry import build_stage
from attacks.spec import parse_attack_table
from bridge.inprocess import run_swarm_inprocess
from bridge.link import Link
from bridge.signing import MAX_STREAMS
from tools.placement import attack_placement
from tools.scenario import load_scenario, scenario_from_dict, scenario_table


def _spec(**keys: object) -> object:
    return parse_attack_table({"kind": "flood", "target": 4, "start_s": 1.0, **keys},
                              agents=range(1, 7), duration_s=10.0, label="[[attack]] #1")


def test_each_frame_is_a_new_identity_with_a_valid_crc() -> None:
    stage = build_stage(_spec(per_tick=254), signing=None, rate_hz=50.0, seed=0)
    frames = stage.poll(1_000_000_000)
    assert len(frames) == 254 and stage.poll(1_000_000_001) == []  # one burst per period
    receiver = Link(255)
    got = receiver.receive(b"".join(frames), 0)
    assert len(got) == 254 and receiver.counters.bad_crc == 0
    assert {(rm.sysid, rm.compid) for rm in got} == {(s, 2) for s in range(1, 255)}
    assert len({identity(i) for i in range(100_000)}) == 100_000
    assert all(identity(i)[1] != 1 for i in range(200_000))  # never a member's own stream


def test_bad_flood_specs_are_refused() -> None:
    for bad in (0, 2.5, 20_000, "x"):
        with pytest.raises(ConfigError):
            _spec(per_tick=bad)


def _with_flood(name: str, keyed: bool) -> object:
    table = scenario_table(load_scenario(name))
    table["signing"] = {"enabled": True}
    table["attack"] = table.get("attack", []) + [
        {"kind": "flood", "target": 4, "start_s": 1.0, "stop_s": 3.0, "per_tick": 1000,
         "keyed": keyed}]
    return scenario_from_dict(table)


@pytest.mark.slow
@pytest.mark.inprocess
def test_an_identity_flood_changes_no_decision() -> None:
    flooded = _with_flood("node-attack", keyed=True)
    clean = dataclasses.replace(flooded, attacks=flooded.attacks[:-1])
    short = {"duration_s": 4.0}
    flooded, clean = (dataclasses.replace(s, **short) for s in (flooded, clean))
    hit = run_swarm_inprocess(flooded, attacks=attack_placement(flooded))
    calm = run_swarm_inprocess(clean, attacks=attack_placement(clean))
    for i in calm:
        for key in ("truth", "decisions", "alarms", "removals"):
            assert hit[i][key] == calm[i][key], (i, key)
    # 100 000 signed identities reached the target's neighbours (3 and 5): the first
    # MAX_STREAMS new streams are taken, the rest refused (the signing table is full of
    # live streams, and a live stream is never evicted): bounded state
    for i in (3, 5):
        more = {k: hit[i]["frames"][k] - calm[i]["frames"][k]
                for k in ("received", "accepted", "stale_timestamp", "own_sysid_ignored",
                          "unchecked")}
        # (the flood's frames under the receiver's own sysid are ignored as such, those
        # under another member's that is no neighbour recorded but not checked)
        assert more["received"] + more["own_sysid_ignored"] == 100_000
        assert 0 < more["accepted"] <= MAX_STREAMS
        assert more["accepted"] + more["stale_timestamp"] + more["unchecked"] == more["received"]
