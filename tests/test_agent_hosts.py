"""Agent hosts (issue 15): several agents per OS process, the host-marker barrier.

Lockstep results do not depend on the packing: states, decisions, removals, formation
error and every agent's frame counters are identical for 1, 2, 3 and 6 agents per
process, over UDP and over Zenoh, signed and not (``tools/bench/packing.py`` runs the
whole matrix; the suite runs a part of it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from agents.errors import ConfigError
from bridge import barrier
from tools.agent_ids import format_ids
from tools.mesh import packing

ROOT = Path(__file__).resolve().parent.parent


def test_packing_spreads_agents_over_the_cores() -> None:
    # at least AUTO_MIN_PER_PROCESS (6) agents a host: a hexagon is one
    assert packing(6, "auto", cores=2) == [(1, 2, 3, 4, 5, 6)]
    assert packing(7, "auto", cores=2) == [(1, 2, 3, 4), (5, 6, 7)]
    assert packing(1, "auto", cores=2) == [(1,)]
    assert packing(3, "auto", cores=8) == [(1, 2, 3)]
    assert [len(g) for g in packing(13, "auto", cores=8)] == [5, 4, 4]
    assert [len(g) for g in packing(100, "auto", cores=2)] == [50, 50]
    assert [len(g) for g in packing(200, "auto", cores=2)] == [100, 100]
    sizes = [len(g) for g in packing(300, "auto", cores=2)]
    assert sizes == [100, 100, 100]  # at most 128 per process
    assert packing(6, 4) == [(1, 2, 3, 4), (5, 6)]
    assert packing(6, 1) == [(i,) for i in range(1, 7)]
    with pytest.raises(ConfigError):
        packing(6, 0)


def test_format_ids_round_trips_through_the_agent_command() -> None:
    from tools.agent_ids import parse_ids

    for ids in ([1], [1, 2, 3], [1, 2, 3, 7], [2, 4, 5, 6, 9]):
        assert parse_ids(format_ids(ids)) == ids
    for bad in ("", "0", "3-1", "a", "1,,2"):
        with pytest.raises(ConfigError):
            parse_ids(bad)


def _marker() -> barrier.HostMarker:
    return barrier.HostMarker(1, 42, (barrier.AgentMark(4, False, (3, 5)),
                                      barrier.AgentMark(5, True, (4, 6)),
                                      barrier.AgentMark(6, False, (5, 1))))


def test_host_marker_round_trip_and_hmac() -> None:
    m = _marker()
    assert barrier.decode(barrier.encode(m)) == m
    key = bytes(range(32))
    signed = barrier.encode(m, key)
    assert barrier.decode(signed, key) == m
    assert barrier.decode(signed, bytes(32)) is None  # another key
    tampered = bytearray(signed)
    tampered[8] ^= 1  # the tick
    assert barrier.decode(bytes(tampered), key) is None
    assert barrier.decode(barrier.encode(m), key) is None  # unsigned where signing is on
    for cut in range(len(signed)):
        assert barrier.decode(signed[:cut]) is None or cut == len(barrier.encode(m))


def test_covered_leaves_out_what_was_sent_to_the_receiver() -> None:
    got = barrier.covered(_marker(), [1, 2, 3, 5])
    # 4 sent to 3 and 5; 5 sent swarm-wide frames (its own marker reached everybody);
    # 6 sent to 5 and 1: those receivers wait for the real markers
    assert got == {1: {4}, 2: {4, 6}, 3: {6}, 5: set()}


def _run(scenario: str, transport: str, per_process: int, out: Path) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", scenario, "--out", str(out), "--quiet",
         "--transport", transport, "--agents-per-process", str(per_process)],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    agents = {i: json.loads((out / f"uav-{i}.json").read_text()) for i in report["agents"]}
    return {"report": report, "truth": {i: s["truth"] for i, s in agents.items()},
            "missing": {i: s["missing"] for i, s in agents.items()}}


def _same(a: dict, b: dict) -> None:
    for key in ("decisions", "alarms", "removed", "formation_error_m", "final_truth",
                "monitor_ready_s"):
        assert a["report"][key] == b["report"][key], key
    assert a["report"]["frames"]["per_agent"] == b["report"]["frames"]["per_agent"]
    assert a["truth"] == b["truth"] and a["missing"] == b["missing"]


# node-attack's attack (0.5-4 s, isolated at 0.54 s by both neighbours) flown whole, without
# the paper's 6 s of recovery after it: the packings are compared on every tick it flies
SHORT = 5.0


@pytest.mark.slow
def test_lockstep_results_do_not_depend_on_the_packing(tmp_path: Path) -> None:
    text = (ROOT / "tools" / "scenarios" / "node-attack.toml").read_text()
    assert "duration_s = 10.0" in text
    short = text.replace("duration_s = 10.0", f"duration_s = {SHORT}")
    plain, signed = tmp_path / "node-short.toml", tmp_path / "node-signed.toml"
    plain.write_text(short.replace('name = "node-attack"', 'name = "node-short"'))
    signed.write_text(short.replace('name = "node-attack"', 'name = "node-signed"')
                      + "\n[signing]\nenabled = true\n")
    cells = [(str(plain), "udp", (1, 3, 6)), (str(signed), "zenoh", (1, 3))]
    # two runs at a time (lockstep: deterministic whatever else the machine runs)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {(transport, k): pool.submit(_run, scenario, transport, k,
                                               tmp_path / f"{transport}-{k}")
                   for scenario, transport, packings in cells for k in packings}
        done = {key: f.result() for key, f in futures.items()}
    for _, transport, packings in cells:
        runs = {k: done[(transport, k)] for k in packings}
        first = runs[packings[0]]
        assert len(first["report"]["decisions"]) == 2  # UAV-2 isolated by both neighbours
        assert first["report"]["runtime"]["ticks"] == round(SHORT * 50)
        for k in packings:
            rt = runs[k]["report"]["runtime"]
            assert rt["processes"] == -(-6 // k) and rt["agents_per_process"] == k
            assert rt["barrier_timeouts"] == 0 and rt["rss_mb_per_agent"] > 0
            _same(first, runs[k])
