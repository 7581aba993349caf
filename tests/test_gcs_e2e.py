"""A pymavlink ``mavutil`` ground station on a real run's ``--gcs`` (processes, Zenoh, UDP).

The run is ``node-attack`` in realtime (7 s) with the attack moved to 4-6 s; the
station, on ``udpin:127.0.0.1:PORT``, sees every agent on the map, downloads every
agent's parameters, writes one and reads it back and gets COMMAND_ACK for a supported
and an unsupported command while the swarm is quiet (every HEARTBEAT ACTIVE), then
receives the alerts of the attack and the CRITICAL status of the neighbours that isolate
UAV-2. Afterwards the write is in the agent's summary and in the capture.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from typing import Any

import pytest
from pymavlink import mavutil

from bridge.telemetry import GeoPoint
from tests.gcs_station import exact_point
from tools.launcher import launch
from tools.scenario import load_scenario, scenario_from_dict, scenario_table

pytestmark = pytest.mark.slow

IDS = range(1, 7)
ORIGIN = (-35.363261, 149.165230, 584.0)
ATTACK_S = 4.0


class _Ground:
    """The station's receive side: every message by type, kept for the checks."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.by_type: dict[str, list[Any]] = defaultdict(list)
        self.log: list[Any] = []
        """Every message in arrival order."""

    def pump(self, until: Any, timeout_s: float) -> bool:
        """Read until ``until()`` holds (True) or ``timeout_s`` passed (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if until():
                return True
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.by_type[msg.get_type()].append(msg)
                self.log.append(msg)
        return until()

    def stamped(self, kind: str) -> list[tuple[Any, int]]:
        """Messages of ``kind`` with the scenario time (ms) of their tick: the sender's
        LOCAL_POSITION_NED before it (a tick's frames travel together, in order)."""
        newest: dict[int, int] = {}
        out = []
        for msg in self.log:
            if msg.get_type() == "LOCAL_POSITION_NED":
                newest[msg.get_srcSystem()] = msg.time_boot_ms
            elif msg.get_type() == kind and msg.get_srcSystem() in newest:
                out.append((msg, newest[msg.get_srcSystem()]))
        return out

    def of(self, kind: str, sysid: int | None = None) -> list[Any]:
        return [m for m in self.by_type[kind] if sysid is None or m.get_srcSystem() == sysid]


def _params(ground: _Ground, sysid: int) -> dict[int, Any]:
    return {m.param_index: m for m in ground.of("PARAM_VALUE", sysid)}


def _complete(ground: _Ground, sysid: int) -> bool:
    got = _params(ground, sysid)
    return bool(got) and len(got) == next(iter(got.values())).param_count


def test_a_mavutil_ground_station_on_a_realtime_run(tmp_path, monkeypatch):
    table = scenario_table(load_scenario("node-attack"))
    table["swarm"]["origin"] = list(ORIGIN)
    table["clock"] = "realtime"
    table["attack"][0].update(start_s=ATTACK_S, stop_s=ATTACK_S + 2.0)
    table["duration_s"] = ATTACK_S + 3.0
    scenario = scenario_from_dict(table)
    # mavutil picks its wire version when it sets a dialect, from MAVLINK20 in the
    # environment: set for this test only (a process-wide setting changes other tests)
    monkeypatch.setenv("MAVLINK20", "1")
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                      source_component=190, dialect="common")
    port = conn.port.getsockname()[1]
    result: dict[str, Any] = {}
    runner = threading.Thread(target=lambda: result.update(
        run=launch(scenario, tmp_path / "out", gcs=f"udp:127.0.0.1:{port}", quiet=True)))
    runner.start()
    ground = _Ground(conn)
    try:
        assert conn.mavlink20()
        # every vehicle is there
        assert ground.pump(lambda: {m.get_srcSystem() for m in ground.of("HEARTBEAT")}
                           >= set(IDS), 60.0), "not every agent's HEARTBEAT came"
        # on the map: GLOBAL_POSITION_INT at the origin + the broadcast LOCAL_POSITION_NED
        # of the same tick

        def paired() -> dict[int, tuple[Any, Any]]:
            local = {(m.get_srcSystem(), m.time_boot_ms): m
                     for m in ground.of("LOCAL_POSITION_NED")}
            out = {}
            for g in ground.of("GLOBAL_POSITION_INT"):
                key = (g.get_srcSystem(), g.time_boot_ms)
                if key in local:
                    out[key[0]] = (g, local[key])
            return out

        assert ground.pump(lambda: set(paired()) >= set(IDS), 5.0)
        for sysid, (g, lp) in paired().items():
            lat, lon, _ = exact_point(GeoPoint(*ORIGIN), lp.x, lp.y, lp.z)
            assert abs(g.lat / 1e7 - lat) < 1e-6 and abs(g.lon / 1e7 - lon) < 1e-6, sysid
        # a parameter download of every agent, no index missing
        for sysid in IDS:
            conn.mav.param_request_list_send(sysid, 1)
        assert ground.pump(lambda: all(_complete(ground, i) for i in IDS), 5.0), {
            i: len(_params(ground, i)) for i in IDS}
        # write a writable parameter and read it back
        conn.mav.param_set_send(1, 1, b"MON_QUORUM", 2.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        assert ground.pump(lambda: any(m.param_id == "MON_QUORUM" and m.param_value == 2.0
                                       for m in ground.of("PARAM_VALUE", 1)), 3.0)
        ground.by_type["PARAM_VALUE"].clear()
        conn.mav.param_request_read_send(1, 1, b"MON_QUORUM", -1)
        assert ground.pump(lambda: bool(ground.of("PARAM_VALUE", 1)), 3.0)
        assert [(m.param_id, m.param_value) for m in ground.of("PARAM_VALUE", 1)] == [
            ("MON_QUORUM", 2.0)]
        # a supported and an unsupported command
        request = mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE
        takeoff = mavutil.mavlink.MAV_CMD_NAV_TAKEOFF
        conn.mav.command_long_send(2, 1, request, 0,
                                   mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   0, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(2, 1, takeoff, 0, 0, 0, 0, 0, 0, 0, 5.0)

        def acks() -> dict[int, int]:
            return {m.command: m.result for m in ground.of("COMMAND_ACK", 2)}

        assert ground.pump(lambda: len(acks()) == 2 and bool(ground.of("AUTOPILOT_VERSION", 2)),
                           3.0), acks()
        assert acks() == {request: mavutil.mavlink.MAV_RESULT_ACCEPTED,
                          takeoff: mavutil.mavlink.MAV_RESULT_UNSUPPORTED}
        assert ground.of("AUTOPILOT_VERSION", 2)[0].uid != 0
        # the attack's alerts, and its neighbours (6-cycle: 1 and 3) turn CRITICAL

        def critical() -> set[int]:
            return {m.get_srcSystem() for m in ground.of("HEARTBEAT")
                    if m.system_status == mavutil.mavlink.MAV_STATE_CRITICAL}

        assert ground.pump(lambda: critical() >= {1, 3}, ATTACK_S + 4.0), critical()
        alerts = {(m.get_srcSystem(), m.text) for m in ground.of("STATUSTEXT")}
        for observer in (1, 3):
            assert (observer, f"UAV-{observer}: attack isolated at UAV-2 (node)") in alerts
        # before the attack every HEARTBEAT said ACTIVE and no alert came
        start_ms = ATTACK_S * 1000
        before = [m for m, t in ground.stamped("HEARTBEAT") if t < start_ms]
        assert len(before) >= 6
        assert all(m.system_status == mavutil.mavlink.MAV_STATE_ACTIVE for m in before)
        assert not [m for m, t in ground.stamped("STATUSTEXT")
                    if t < start_ms and "isolated" in m.text]
    finally:
        runner.join(timeout=120)
        conn.close()
    assert not runner.is_alive()
    assert result["run"].status == 0
    out = tmp_path / "out"
    one = json.loads((out / "uav-1.json").read_text())
    assert one["gcs"]["writes"] == 1 and one["gcs"]["refused_values"] == 0
    report = json.loads((out / "report.json").read_text())
    served = report["gcs"]["services"]
    assert served["writes"] == 1 and served["refused_unsigned"] == 0
    assert served["handled"] >= 6 + 4  # a list request each, a write, a read, two commands
    from mcap.reader import make_reader

    with open(out / "capture.mcap", "rb") as f:
        events = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(
            topics=["/uav/1/decision"])]
    writes = [e for e in events if e["event"] == "param"]
    assert [(w["name"], w["old"], w["new"], w["sysid"]) for w in writes] == [
        ("MON_QUORUM", 1.0, 2.0, 255)]
