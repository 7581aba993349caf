"""A re-announced tick marker (``AgentLoop.send_marker``: a lockstep host re-sends its
agents' markers after waiting ``resend_ns``) is counted apart on both sides
(``runtime.marker_resends`` / ``markers_repeated``), so how often a host re-announces (wall
time) changes neither the frame counters nor the capture. Three real agent loops over real
UDP sockets, real MCAP onboard logs."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from bridge.clock import LockstepClock
from bridge.recorder import Recorder
from bridge.runtime import AgentLoop, AgentPlan
from bridge.transport.udp import UdpTransport
from tools.scenario import scenario_from_dict

PERIOD = 20_000_000
TICKS = 12
RESENDS = {(1, 3): 2, (1, 7): 1, (2, 7): 1, (3, 11): 3}
"""(agent, tick) -> how often it re-announces that tick after its broadcast."""


def _fly(out: Path, resends: dict[tuple[int, int], int]) -> dict[int, Any]:
    """Three agents in lockstep, driven tick by tick as a host does; their summaries and
    their onboard logs' messages per topic."""
    scenario = scenario_from_dict({"name": "trio", "duration_s": TICKS / 50,
                                   "seed": 2, "signing": {"enabled": True},
                                   "swarm": {"agents": 3, "graph": "complete",
                                             "formation": "circle"}})
    out.mkdir()
    transports = {i: UdpTransport() for i in (1, 2, 3)}
    loops = {}
    for i, t in transports.items():
        t.set_peers([o.address for j, o in transports.items() if j != i])
        rec = Recorder(out / f"uav-{i}.mcap", metadata={})
        loops[i] = AgentLoop(AgentPlan.from_scenario(scenario, i), transport=t,
                             clock=LockstepClock(PERIOD), recorder=rec)
    try:
        for tick in range(TICKS):
            for i, loop in loops.items():
                loop.broadcast(tick)
                for _ in range(resends.get((i, tick), 0)):
                    loop.send_marker(tick)
            end = time.monotonic() + 5.0
            for loop in loops.values():
                while loop.waiting_for(tick) and time.monotonic() < end:
                    loop.pump(0.05)
                assert not loop.waiting_for(tick)
            time.sleep(0.005)  # the re-announcements are in too (what a host takes meanwhile)
            for loop in loops.values():
                loop.pump(0.0)
                loop.consume_and_step(tick)
        results = {i: loop.summary() for i, loop in loops.items()}
    finally:
        for loop in loops.values():
            loop.recorder.close()
            loop.transport.close()
    for i in loops:
        with open(out / f"uav-{i}.mcap", "rb") as f:
            topics: dict[str, list[bytes]] = {}
            for _, channel, message in make_reader(f).iter_messages():
                if channel.topic.endswith(("/tx", "/rx")):
                    topics.setdefault(channel.topic, []).append(message.data)
        results[i]["logged"] = topics
    return results


def test_re_announced_markers_change_no_frame_counter_and_no_capture(tmp_path: Path) -> None:
    plain = _fly(tmp_path / "plain", {})
    again = _fly(tmp_path / "again", RESENDS)
    apart = ("marker_resends", "markers_repeated")
    for i in (1, 2, 3):
        resent = sum(n for (a, _), n in RESENDS.items() if a == i)
        repeated = sum(n for (a, _), n in RESENDS.items() if a != i)  # complete graph
        frames, before = again[i]["frames"], plain[i]["frames"]
        # every frame counter as without the re-announcements: counted apart, in runtime
        assert frames == before, i
        # the same frames, byte for byte, on the onboard log's tx and rx (a re-announcement
        # is the marker's frame again: no sequence number or signing timestamp spent)
        assert again[i]["logged"] == plain[i]["logged"], i
        assert [again[i]["runtime"][k] for k in apart] == [resent, repeated]
        assert [plain[i]["runtime"][k] for k in apart] == [0, 0]
        assert again[i]["frames_from"] == plain[i]["frames_from"]
        assert frames["sent"] > 0
        assert frames["received"] == frames["checked"] + frames["unchecked"]
        assert again[i]["truth"] == plain[i]["truth"]
