"""AgentLoop.pump's inlined splitting: the same frames, senders and markers as the
reference helpers (split_frames, frame_sysid, frame_msgid, marker_tick) on any bytes."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.config import SigningConfig
from bridge import codec
from bridge.clock import LockstepClock
from bridge.framing import frame_sysid, split_frames
from bridge.link import Link
from bridge.protocol import marker_tick
from bridge.runtime import AgentLoop, AgentPlan
from tools.scenario import scenario_from_dict

PERIOD = 20_000_000
KEY = bytes(range(32))


class ScriptedTransport:
    def __init__(self) -> None:
        self.inbox: list[bytes] = []

    def send(self, data: bytes) -> None:
        pass

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]:
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        pass


_LOOP: list[tuple[AgentLoop, ScriptedTransport]] = []


def _loop() -> tuple[AgentLoop, ScriptedTransport]:
    if not _LOOP:
        scenario = scenario_from_dict({"name": "trio", "duration_s": 1.0,
                                       "swarm": {"agents": 3, "graph": "complete",
                                                 "formation": "circle"}})
        transport = ScriptedTransport()
        loop = AgentLoop(AgentPlan.from_scenario(scenario, 1), transport=transport,
                         clock=LockstepClock(PERIOD))
        _LOOP.append((loop, transport))
    return _LOOP[0]


def _frames(sysid: int, tick: int, signed: bool) -> list[bytes]:
    link = Link(sysid, signing=SigningConfig(enabled=True, key=KEY) if signed else None)
    msgs = [codec.state_message(np.array([1.0, 0.0, 2.0, 0.0]), 2, tick, 50),
            codec.monitor_message(tick, "none", 0, True, [(2, 0.5, 9.0)]),
            codec.tick_message(tick), codec.tick_message(0)]
    return [link.encode(m, tick * PERIOD) for m in msgs]


pieces = st.one_of(
    st.tuples(st.sampled_from([1, 2, 3, 7]), st.integers(0, 70_000), st.booleans(),
              st.integers(0, 3)).map(lambda a: _frames(a[0], a[1], a[2])[a[3]]),
    st.binary(max_size=14),
    st.binary(min_size=1, max_size=14).map(lambda b: bytes([codec.STX]) + b),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(pieces, max_size=6).map(b"".join), max_size=4),
       st.integers(0, 40))
def test_pump_queues_what_the_reference_helpers_see(messages: list[bytes], cut: int) -> None:
    loop, transport = _loop()
    if messages and cut:  # a message cut short
        messages[-1] = messages[-1][:-cut] if cut < len(messages[-1]) else messages[-1]
    for q in loop.barrier.queues.values():
        q.clear()
    loop.barrier.markers.clear()
    loop.frames_from.clear()
    own_before = loop.counters.own_sysid
    expected: dict[int, list[tuple[bytes, int, int, int]]] = {}
    markers: dict[int, int] = {}
    count = own = repeated = 0
    repeated_before = loop.counters.markers_repeated
    for data in messages:
        entries = []
        frames = split_frames(data)
        # a message belongs to the tick of the marker that ends it (at most one tick ahead
        # of the agent), a message without one to the next consume
        last = marker_tick(frames[-1]) if frames else None
        due = -1 if last is None else min(last, loop.ticks_done + 1)
        for frame in frames:
            count += 1
            sysid = frame_sysid(frame)
            if sysid == loop.id:
                own += 1
                if frame is frames[-1]:
                    due = -1  # the agent's own marker closes nothing it consumes
                continue
            key = sysid if sysid in loop._members else 0
            mt = marker_tick(frame)
            if mt is not None and markers.get(sysid) == mt:
                repeated += 1  # the tick its sender already marked, again: dropped
                continue
            msgid = -1 if len(frame) < 10 or frame[0] != codec.STX else (
                frame[7] | frame[8] << 8 | frame[9] << 16)
            entries.append((key, (frame, msgid, -1 if mt is None else mt)))
            if mt is not None:
                markers[sysid] = max(mt, markers.get(sysid, -1))
        for key, entry in entries:
            expected.setdefault(key, []).append((*entry, due))
    transport.inbox = list(messages)
    assert loop.pump(0.0) == count
    got = {k: list(q) for k, q in loop.barrier.queues.items() if q}
    assert got == expected
    assert loop.barrier.markers == markers
    assert loop.counters.own_sysid - own_before == own
    assert loop.counters.markers_repeated - repeated_before == repeated
