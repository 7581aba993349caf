"""Ground-station telemetry (bridge.telemetry) as a pymavlink ground station parses it."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from bridge.codec import agent_system_status, system_status
from bridge.dialect import mavguard as dialect
from bridge.link import Link
from bridge.telemetry import (
    GRAVITY,
    GeoPoint,
    Telemetry,
    attitude_from_motion,
    ned_to_geodetic,
)
from tests.gcs_station import PERIOD_NS, A, Station, exact_point, plan_of


@pytest.mark.parametrize("origin", [GeoPoint(47.397742, 8.545594, 488.0),
                                    GeoPoint(-35.363261, 149.165230, 584.0),
                                    GeoPoint(0.0, -179.9999, 0.0),
                                    GeoPoint(69.0, 18.9, 20.0)])
@pytest.mark.parametrize("ned", [(0.0, 0.0, 0.0), (2.0, -3.5, 0.0), (-150.0, 220.0, -30.0)])
def test_geodetic_conversion_matches_the_exact_ellipsoid(origin, ned):
    got = ned_to_geodetic(origin, *ned)
    lat, lon, alt = exact_point(origin, *ned)
    tol_m = 1e-4 if max(map(abs, ned)) < 10 else 0.02
    metre_deg = math.pi * A / 180  # about 111 km
    assert abs(got.lat_deg - lat) * metre_deg < tol_m
    lon_err = abs((got.lon_deg - lon + 180) % 360 - 180)
    assert lon_err * metre_deg * math.cos(math.radians(lat)) < tol_m
    assert abs(got.alt_m - alt) < 0.01  # the plane leaves the curved surface by d^2/2R


def test_global_position_int_is_the_broadcast_state_at_the_origin():
    plan = plan_of(origin=[-35.363261, 149.165230, 584.0])
    st = Station(plan)
    state = np.array([3.25, 0.5, -1.75, -0.25])  # x north, y east (LOCAL_POSITION_NED)
    got = [m for m in st.step(state) if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(got) == 1
    gpi = got[0]
    lat, lon, _ = exact_point(GeoPoint(-35.363261, 149.165230, 584.0), 3.25, -1.75, 0.0)
    assert abs(gpi.lat / 1e7 - lat) < 1e-6 and abs(gpi.lon / 1e7 - lon) < 1e-6
    assert gpi.alt == 584_000 and gpi.relative_alt == 0
    assert (gpi.vx, gpi.vy, gpi.vz) == (50, -25, 0)
    assert gpi.hdg == round(math.degrees(math.atan2(-0.25, 0.5)) * 100) % 36000
    assert gpi.time_boot_ms == 0


def test_three_axes_altitude_is_up_from_the_origin():
    plan = plan_of(axes=3, origin=[10.0, 20.0, 100.0])
    st = Station(plan)
    st.step(np.array([0.0, 0.0, 0.0, 0.0, -5.0, 0.0]))  # home: 5 m above the origin
    for _ in range(4):
        st.step()
    got = [m for m in st.step(np.array([1.0, 0.0, 2.0, 0.0, -7.5, -1.0]))
           if m.get_type() == "GLOBAL_POSITION_INT"]
    assert got[0].alt == 107_500 and got[0].relative_alt == 2_500 and got[0].vz == -100


def test_streams_come_at_their_documented_rates():
    st = Station(plan_of())  # 50 Hz
    counts: Counter[str] = Counter()
    for _ in range(500):  # 10 s
        counts.update(m.get_type() for m in st.step())
    assert counts == {"GLOBAL_POSITION_INT": 100, "ATTITUDE": 100, "GPS_RAW_INT": 50,
                      "SYS_STATUS": 10, "HOME_POSITION": 2, "GPS_GLOBAL_ORIGIN": 2}


def test_origin_home_and_gps_fix():
    plan = plan_of(origin=[47.0, 8.0, 400.0])
    st = Station(plan)
    msgs = []
    for k in range(5):
        msgs += st.step(np.array([4.0 + k, 0.0, 1.0, 0.0]))
    by = {m.get_type(): m for m in msgs}
    origin = by["GPS_GLOBAL_ORIGIN"]
    assert (origin.latitude, origin.longitude, origin.altitude) == (470_000_000, 80_000_000,
                                                                    400_000)
    home = by["HOME_POSITION"]  # the first tick's position, not the latest
    assert (home.x, home.y, home.z) == (4.0, 1.0, 0.0)
    lat, lon, _ = exact_point(GeoPoint(47.0, 8.0, 400.0), 4.0, 1.0, 0.0)
    assert abs(home.latitude / 1e7 - lat) < 1e-6 and abs(home.longitude / 1e7 - lon) < 1e-6
    gps = by["GPS_RAW_INT"]
    assert gps.fix_type == dialect.GPS_FIX_TYPE_3D_FIX
    lat1, lon1, _ = exact_point(GeoPoint(47.0, 8.0, 400.0), 5.0, 1.0, 0.0)  # tick 1
    assert abs(gps.lat / 1e7 - lat1) < 1e-6 and abs(gps.lon / 1e7 - lon1) < 1e-6


def test_attitude_tilts_with_the_acceleration():
    tel = Telemetry(1, 50, 2, GeoPoint(0.0, 0.0, 0.0))
    # accelerating north at 2 m/s^2 while flying north: nose down by atan(a/g), level roll
    tel.observe(0, 0, np.array([0.0, 1.0, 0.0, 0.0]))
    tel.observe(1, PERIOD_NS, np.array([0.02, 1.04, 0.0, 0.0]))
    att = tel.attitude()
    assert att.yaw == pytest.approx(0.0)
    assert att.pitch == pytest.approx(-math.atan2(2.0, GRAVITY), rel=1e-6)
    assert att.roll == pytest.approx(0.0, abs=1e-12)
    # flying north, accelerating east: right wing down
    a = attitude_from_motion((0.0, 3.0, 0.0), 0.0)
    assert a.roll == pytest.approx(math.asin(3.0 / math.hypot(3.0, GRAVITY)))
    assert a.pitch == pytest.approx(0.0, abs=1e-12)
    # flying east (yaw 90 deg), accelerating east: nose down; at rest: level
    b = attitude_from_motion((0.0, 3.0, 0.0), math.pi / 2)
    assert b.pitch == pytest.approx(-math.atan2(3.0, GRAVITY)) and b.roll == pytest.approx(0.0,
                                                                                          abs=1e-9)
    level = attitude_from_motion((0.0, 0.0, 0.0), 1.0)
    assert (level.roll, level.pitch, level.yaw) == pytest.approx((0.0, 0.0, 1.0))


def test_yaw_follows_the_velocity_and_is_held_when_slow():
    tel = Telemetry(1, 50, 2, GeoPoint(0.0, 0.0, 0.0))
    tel.observe(0, 0, np.array([0.0, 0.0, 0.0, 1.0]))  # east
    assert tel.attitude().yaw == pytest.approx(math.pi / 2)
    tel.observe(1, PERIOD_NS, np.array([0.0, 0.01, 0.02, 0.0]))  # almost stopped
    assert tel.attitude().yaw == pytest.approx(math.pi / 2)
    assert tel.gps_raw_int().cog == 0xFFFF  # no course when stopped


def test_sys_status_reports_the_link_errors():
    st = Station(plan_of())
    st.services.telemetry.link_counts = lambda: (400, 4)
    msgs = st.services.outbound(2, 2 * PERIOD_NS, st.state)
    sys_status = [m for m in msgs if m.get_type() == "SYS_STATUS"][0]
    assert sys_status.errors_comm == 4 and sys_status.drop_rate_comm == 100  # 1 %
    gps = dialect.MAV_SYS_STATUS_SENSOR_GPS
    assert sys_status.onboard_control_sensors_health & gps
    fence = dialect.MAV_SYS_STATUS_GEOFENCE  # none, so none breached
    assert sys_status.onboard_control_sensors_health & fence
    assert not sys_status.onboard_control_sensors_present & fence
    assert sys_status.battery_remaining == -1


def test_system_status_rules():
    assert system_status(isolating=False, named=False, removed=False) == dialect.MAV_STATE_ACTIVE
    assert system_status(isolating=True, named=False, removed=False) == \
        dialect.MAV_STATE_CRITICAL
    assert system_status(isolating=False, named=True, removed=False) == \
        dialect.MAV_STATE_CRITICAL
    assert system_status(isolating=True, named=True, removed=True) == \
        dialect.MAV_STATE_EMERGENCY


def test_agent_system_status_from_a_real_supervisor():
    from agents.core import AgentCore
    from agents.events import Accusation

    plan = plan_of(agent_id=2)
    core = AgentCore(2, plan.swarm, plan.vehicle, plan.monitor, plan.rate_hz, plan.seed)
    sup = core.supervisor
    assert agent_system_status(sup, None) == dialect.MAV_STATE_ACTIVE
    sup.book.add(Accusation(accuser=1, suspect=2, tick=10))
    assert agent_system_status(sup, None) == dialect.MAV_STATE_CRITICAL


def test_message_interval_changes_the_stream():
    tel = Telemetry(1, 50, 2, GeoPoint(0.0, 0.0, 0.0))
    pos = dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    state = np.zeros(4)

    clock = iter(range(10_000))  # the ticks go on across the changes

    def count(ticks: int) -> int:
        got = 0
        for _ in range(ticks):
            k = next(clock)
            got += sum(m.get_type() == "GLOBAL_POSITION_INT"
                       for m in tel.messages(k, k * PERIOD_NS, state))
        return got

    assert tel.set_interval(pos, 100_000)  # 10 Hz -> every 5 ticks
    assert count(50) == 10
    assert tel.set_interval(pos, 20_000)  # 50 Hz
    assert count(50) == 50
    assert tel.set_interval(pos, -1)
    assert count(50) == 0
    assert tel.set_interval(pos, 0)  # default again
    assert count(50) == 10
    assert not tel.set_interval(dialect.MAVLINK_MSG_ID_HEARTBEAT, 1e6)
    assert not tel.set_interval(pos, -5)


def test_telemetry_frames_are_deterministic():
    def frames() -> bytes:
        tel = Telemetry(3, 50, 2, GeoPoint(47.0, 8.0, 400.0), 0.01)
        link = Link(3)
        out = b""
        for k in range(60):
            state = np.array([0.1 * k, 1.0, math.sin(k / 7), 0.3])
            out += b"".join(link.encode(m, k * PERIOD_NS)
                            for m in tel.messages(k, k * PERIOD_NS, state))
        return out

    first = frames()
    assert first and first == frames()


def test_time_boot_ms_is_the_state_message_s_at_any_rate():
    from bridge.codec import ms_from_tick

    tel = Telemetry(1, 30, 2, GeoPoint(0.0, 0.0, 0.0))  # a period of 33.33 ms
    period_ns = round(1e9 / 30)
    for tick in (1, 2, 3, 299):
        tel.observe(tick, tick * period_ns, np.zeros(4))
        assert tel.global_position_int().time_boot_ms == ms_from_tick(tick, 30)
        assert tel.attitude().time_boot_ms == ms_from_tick(tick, 30)
