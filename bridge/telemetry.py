"""Ground-station telemetry of one agent, built from its believed state (sans-IO).

What a ground station (QGroundControl, Mission Planner, MAVProxy) needs to put a
vehicle on a map and show its health, from the state the agent broadcasts in
``LOCAL_POSITION_NED`` and the scenario's geodetic origin (``[swarm] origin``):

=====================  ======  =====  ==================================================
message                rate    phase  content
=====================  ======  =====  ==================================================
GLOBAL_POSITION_INT    10 Hz   0      origin + local NED position (WGS-84), velocity, hdg
ATTITUDE               10 Hz   0      tilt of a multicopter giving the tick's acceleration
GPS_RAW_INT            5 Hz    1      the same fix (3D), ground speed, course; h_acc =
                                      the scenario's sensor noise
SYS_STATUS             1 Hz    2      GPS and position control present, enabled, healthy
                                      (geofence: healthy only, there is none); link errors
                                      (rejected frames) in ``errors_comm``
HOME_POSITION          0.2 Hz  3      where the agent was at its first tick
GPS_GLOBAL_ORIGIN      0.2 Hz  4      the scenario origin
=====================  ======  =====  ==================================================

A stream of interval ``I`` ticks (``round(rate_hz / hz)``, at least 1) is due on the ticks
with ``tick % I == phase % I``; the phases spread the streams over ticks. The runtime's
``HEARTBEAT`` (1 Hz) carries :func:`system_status`. ``MAV_CMD_SET_MESSAGE_INTERVAL`` sets a
stream's interval (:meth:`Telemetry.set_interval`); ``MAV_CMD_REQUEST_MESSAGE`` asks for
one now (:meth:`Telemetry.message_now`).

Geodetic conversion (:func:`ned_to_geodetic`): the local tangent plane at the origin with
the WGS-84 meridian and prime-vertical radii of curvature there, ``lat = lat0 + n / (M +
h0)``, ``lon = lon0 + e / ((N + h0) cos lat0)``, ``alt = h0 - d``. Against the exact
ellipsoid (tests/test_gcs_telemetry.py, through ECEF) it is within 0.1 mm a few metres
out and 2 cm 270 m out (``degE7`` resolves 1.1 cm); the error grows with the square of
the distance. ``x`` of the local state
is north, ``y`` east, ``z`` down (MAVLink NED); a 2-D swarm flies at the origin altitude.

Attitude: a point mass has none, so the one a multicopter would need is given. Yaw
follows the velocity (held below :data:`YAW_MIN_SPEED`); roll and pitch tilt the thrust
along the acceleration ``a`` of the tick (the change of the believed velocity over one
period, exactly ``u`` plus disturbance for the double integrator) against gravity:
``f = a - g e_down`` in the yaw frame, ``roll = asin(f_y / |f|)``, ``pitch = atan2(-f_x,
-f_z)``. Rates are the Euler-angle differences between two ATTITUDE messages.

Everything is deterministic: time comes in as the tick and ``t_ns``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.codec import ms_from_tick
from bridge.dialect import mavguard as dialect

WGS84_A = 6_378_137.0
"""WGS-84 semi-major axis, m."""
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
GRAVITY = 9.80665
"""Standard gravity, m/s^2 (the tilt of :func:`attitude_from_motion`)."""
YAW_MIN_SPEED = 0.1
"""m/s: below this ground speed the yaw (and GPS course) is held, not taken from the
velocity's direction."""
UINT16_UNKNOWN = 0xFFFF

MSGID_GLOBAL_POSITION_INT = dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSGID_ATTITUDE = dialect.MAVLINK_MSG_ID_ATTITUDE
MSGID_GPS_RAW_INT = dialect.MAVLINK_MSG_ID_GPS_RAW_INT
MSGID_SYS_STATUS = dialect.MAVLINK_MSG_ID_SYS_STATUS
MSGID_HOME_POSITION = dialect.MAVLINK_MSG_ID_HOME_POSITION
MSGID_GPS_GLOBAL_ORIGIN = dialect.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN

STREAMS: tuple[tuple[int, float, int], ...] = (
    (MSGID_GLOBAL_POSITION_INT, 10.0, 0),
    (MSGID_ATTITUDE, 10.0, 0),
    (MSGID_GPS_RAW_INT, 5.0, 1),
    (MSGID_SYS_STATUS, 1.0, 2),
    (MSGID_HOME_POSITION, 0.2, 3),
    (MSGID_GPS_GLOBAL_ORIGIN, 0.2, 4),
)
"""(msgid, default rate Hz, phase in ticks) of each telemetry stream, in sending order."""


# --------------------------------------------------------------------------- geodesy


@dataclass(frozen=True)
class GeoPoint:
    """A WGS-84 point: latitude and longitude in degrees, altitude in metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def ned_to_geodetic(origin: GeoPoint, north: float, east: float, down: float) -> GeoPoint:
    """The point ``(north, east, down)`` metres from ``origin`` (local tangent plane).

    Radii of curvature at the origin's latitude (meridian ``M``, prime vertical ``N``);
    at a pole (``cos lat0`` below 1e-12) the longitude stays the origin's. Longitudes
    are wrapped to [-180, 180). :class:`TangentPlane` keeps the constants of one origin.
    """
    return TangentPlane(origin).point(north, east, down)


def deg_e7(deg: float) -> int:
    """Degrees as MAVLink ``degE7`` (int32)."""
    return int(round(deg * 1e7))


# --------------------------------------------------------------------------- attitude


@dataclass(frozen=True)
class Attitude:
    """Euler angles (rad, ZYX): roll, pitch, yaw in [-pi, pi)."""

    roll: float
    pitch: float
    yaw: float


def attitude_from_motion(accel_ned: Sequence[float], yaw: float) -> Attitude:
    """Tilt of a multicopter with heading ``yaw`` whose thrust gives ``accel_ned`` (m/s^2).

    ``f = a - g e_down`` rotated into the yaw frame; ``roll = asin(f_y / |f|)``,
    ``pitch = atan2(-f_x, -f_z)`` (nose down to accelerate forward, right wing down to
    accelerate right). At rest: level.
    """
    an, ae, ad = (float(accel_ned[0]), float(accel_ned[1]), float(accel_ned[2]))
    cy, sy = math.cos(yaw), math.sin(yaw)
    fx = cy * an + sy * ae
    fy = -sy * an + cy * ae
    fz = ad - GRAVITY
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if norm < 1e-9:  # free fall: no thrust direction
        return Attitude(0.0, 0.0, _wrap(yaw))
    roll = math.asin(max(-1.0, min(1.0, fy / norm)))
    pitch = math.atan2(-fx, -fz)
    return Attitude(roll, pitch, _wrap(yaw))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- status


# --------------------------------------------------------------------------- telemetry


class TangentPlane:
    """:func:`ned_to_geodetic` about one origin with its constants computed once
    (degrees per metre north and east): the per-message path."""

    def __init__(self, origin: GeoPoint) -> None:
        self.origin = origin
        phi = math.radians(origin.lat_deg)
        w = math.sqrt(1.0 - WGS84_E2 * math.sin(phi) ** 2)
        self.deg_north = math.degrees(1.0 / (WGS84_A * (1.0 - WGS84_E2) / w**3 + origin.alt_m))
        cos_phi = math.cos(phi)
        self.deg_east = (math.degrees(1.0 / ((WGS84_A / w + origin.alt_m) * cos_phi))
                         if cos_phi > 1e-12 else 0.0)

    def point(self, north: float, east: float, down: float) -> GeoPoint:
        """As ``ned_to_geodetic(origin, north, east, down)``."""
        o = self.origin
        lat = o.lat_deg + north * self.deg_north
        lon = (o.lon_deg + east * self.deg_east + 180.0) % 360.0 - 180.0
        return GeoPoint(max(-90.0, min(90.0, lat)), lon, o.alt_m - down)


@dataclass
class _Motion:
    """The newest tick's state: time, position, velocity, acceleration, heading."""

    tick: int
    t_ns: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    accel: tuple[float, float, float]
    yaw: float


class Telemetry:
    """The telemetry streams of one agent (see the module docstring).

    The per-tick cost is small: :meth:`observe` keeps a reference to the state (the
    agent core makes a new array every tick; the caller must not change it in place)
    and :meth:`messages` compares the tick with the next one a stream is due; positions,
    accelerations and angles are computed only when a message is built.

    Parameters
    ----------
    agent_id : int
    rate_hz : int
        Control rate: one :meth:`messages` call per tick.
    axes : 2 or 3
    origin : GeoPoint
        The scenario's ``[swarm] origin``.
    position_accuracy_m : float
        Reported ``GPS_RAW_INT.h_acc`` (the scenario's sensor noise; at least 1 mm).
    """

    def __init__(self, agent_id: int, rate_hz: int, axes: int, origin: GeoPoint,
                 position_accuracy_m: float = 0.0) -> None:
        if axes not in (2, 3):
            raise ValueError(f"axes must be 2 or 3, got {axes!r}")
        self.agent_id = agent_id
        self.rate_hz = int(rate_hz)
        self.axes = axes
        self.origin = origin
        self.plane = TangentPlane(origin)
        self.h_acc_mm = max(1, int(round(position_accuracy_m * 1000.0)))
        self._default = {msgid: self.ticks_of_rate(hz) for msgid, hz, _ in STREAMS}
        self._phase = {msgid: phase for msgid, _, phase in STREAMS}
        self.interval: dict[int, int] = dict(self._default)
        """msgid -> interval in ticks (0: stream off); change it with :meth:`set_interval`."""
        self._next: dict[int, int] = {}
        self._next_any = 0
        self.home: tuple[float, float, float] | None = None
        """Local NED position (m) of the first tick (HOME_POSITION)."""
        self._cur: tuple[int, int, Any] | None = None
        self._prev: tuple[int, int, Any] | None = None
        self._motion: _Motion | None = None
        self._yaw = 0.0
        self._last_att: tuple[int, Attitude] | None = None
        self.link_counts: Callable[[], tuple[int, int]] | None = None
        """``() -> (received, rejected)`` frames of the agent's link, read when a
        SYS_STATUS is built (``errors_comm``, ``drop_rate_comm``); None: zeros."""
        self._builders = {
            MSGID_GLOBAL_POSITION_INT: self.global_position_int,
            MSGID_ATTITUDE: self.attitude,
            MSGID_GPS_RAW_INT: self.gps_raw_int,
            MSGID_SYS_STATUS: self.sys_status,
            MSGID_HOME_POSITION: self.home_position,
            MSGID_GPS_GLOBAL_ORIGIN: self.gps_global_origin,
        }
        self._schedule(0)

    # -- rates
    def ticks_of_rate(self, hz: float) -> int:
        """Interval in ticks of a stream at ``hz`` (at least one tick)."""
        return max(1, int(round(self.rate_hz / hz)))

    def streams(self) -> tuple[int, ...]:
        """The message ids this telemetry streams (and :meth:`message_now` builds)."""
        return tuple(self._builders)

    def _schedule(self, tick: int) -> None:
        """Next due tick of every stream from ``tick`` on (``t % I == phase % I``)."""
        self._next = {m: tick + (self._phase[m] - tick) % i
                      for m, i in self.interval.items() if i}
        self._next_any = min(self._next.values(), default=-1)

    def set_interval(self, msgid: int, interval_us: float) -> bool:
        """``MAV_CMD_SET_MESSAGE_INTERVAL``: ``interval_us`` > 0 sets the interval
        (rounded to whole ticks, at least one), 0 restores the default, -1 stops the
        stream. False (nothing changed) for a message that is not a stream or another
        value."""
        if msgid not in self.interval or not math.isfinite(interval_us):
            return False
        if interval_us == -1:
            self.interval[msgid] = 0
        elif interval_us == 0:
            self.interval[msgid] = self._default[msgid]
        elif interval_us > 0:
            self.interval[msgid] = max(1, int(round(interval_us * self.rate_hz / 1e6)))
        else:
            return False
        self._schedule(self._cur[0] + 1 if self._cur is not None else 0)
        return True

    # -- per tick
    def observe(self, tick: int, t_ns: int, believed: NDArray[np.floating]) -> None:
        """Take tick ``tick``'s believed state ``(2 * axes,)`` (one call per tick)."""
        if self.home is None:
            b = believed
            self.home = (float(b[0]), float(b[2]), float(b[4]) if self.axes == 3 else 0.0)
        self._prev, self._cur = self._cur, (tick, t_ns, believed)
        self._motion = None

    def messages(self, tick: int, t_ns: int, believed: NDArray[np.floating]) -> list[Any]:
        """Observe tick ``tick``'s state; the telemetry messages due this tick, in
        :data:`STREAMS` order."""
        self.observe(tick, t_ns, believed)
        if tick < self._next_any or self._next_any < 0:
            return []
        out = []
        nxt = self._next
        for msgid, due in nxt.items():
            if due <= tick:
                out.append(self._builders[msgid]())
                interval = self.interval[msgid]
                nxt[msgid] = due + interval * ((tick - due) // interval + 1)
        self._next_any = min(nxt.values())
        return out

    def message_now(self, msgid: int) -> Any | None:
        """``MAV_CMD_REQUEST_MESSAGE``: message ``msgid`` from the newest state, or None
        when it is no stream or no state has been observed yet."""
        build = self._builders.get(msgid)
        if build is None or self._cur is None:
            return None
        return build()

    # -- builders (from the newest observed state)
    def _now(self) -> _Motion:
        """The motion of the newest observed tick (computed once per tick, on demand).
        Acceleration: the change of velocity since the tick before; yaw: the velocity's
        heading, held below :data:`YAW_MIN_SPEED`."""
        m = self._motion
        if m is not None:
            return m
        if self._cur is None:
            raise RuntimeError("no state observed yet")
        tick, t_ns, b = self._cur
        three = self.axes == 3
        pos = (float(b[0]), float(b[2]), float(b[4]) if three else 0.0)
        vel = (float(b[1]), float(b[3]), float(b[5]) if three else 0.0)
        accel = (0.0, 0.0, 0.0)
        prev = self._prev
        if prev is not None and tick > prev[0]:
            dt = (t_ns - prev[1]) / 1e9 if t_ns > prev[1] else (tick - prev[0]) / self.rate_hz
            p = prev[2]
            accel = ((vel[0] - float(p[1])) / dt, (vel[1] - float(p[3])) / dt,
                     (vel[2] - float(p[5])) / dt if three else 0.0)
        if math.hypot(vel[0], vel[1]) >= YAW_MIN_SPEED:
            self._yaw = math.atan2(vel[1], vel[0])
        m = self._motion = _Motion(tick, t_ns, pos, vel, accel, self._yaw)
        return m

    def _point(self, pos: tuple[float, float, float]) -> GeoPoint:
        return self.plane.point(pos[0], pos[1], pos[2])

    def global_position_int(self) -> Any:
        m = self._now()
        p = self._point(m.position)
        home_down = self.home[2] if self.home is not None else 0.0
        return dialect.MAVLink_global_position_int_message(
            _u32(ms_from_tick(m.tick, self.rate_hz)), deg_e7(p.lat_deg), deg_e7(p.lon_deg),
            int(round(p.alt_m * 1000.0)), int(round((home_down - m.position[2]) * 1000.0)),
            _i16(m.velocity[0] * 100.0), _i16(m.velocity[1] * 100.0),
            _i16(m.velocity[2] * 100.0), _cdeg(m.yaw))

    def attitude(self) -> Any:
        m = self._now()
        att = attitude_from_motion(m.accel, m.yaw)
        rates = (0.0, 0.0, 0.0)
        last = self._last_att
        if last is not None and m.tick > last[0]:
            dt = (m.tick - last[0]) / self.rate_hz
            prev = last[1]
            rates = ((att.roll - prev.roll) / dt, (att.pitch - prev.pitch) / dt,
                     _wrap(att.yaw - prev.yaw) / dt)
        self._last_att = (m.tick, att)
        return dialect.MAVLink_attitude_message(_u32(ms_from_tick(m.tick, self.rate_hz)), att.roll,
                                                att.pitch, att.yaw, *rates)

    def gps_raw_int(self) -> Any:
        m = self._now()
        p = self._point(m.position)
        speed = math.hypot(m.velocity[0], m.velocity[1])
        cog = _cdeg(math.atan2(m.velocity[1], m.velocity[0])) if speed >= YAW_MIN_SPEED \
            else UINT16_UNKNOWN
        v_acc = self.h_acc_mm if self.axes == 3 else 0
        return dialect.MAVLink_gps_raw_int_message(
            m.t_ns // 1000, dialect.GPS_FIX_TYPE_3D_FIX, deg_e7(p.lat_deg), deg_e7(p.lon_deg),
            int(round(p.alt_m * 1000.0)), UINT16_UNKNOWN, UINT16_UNKNOWN,
            min(int(round(speed * 100.0)), UINT16_UNKNOWN - 1), cog, 255,
            0, self.h_acc_mm, v_acc, 0, 0, 0)

    def sys_status(self) -> Any:
        sensors = (dialect.MAV_SYS_STATUS_SENSOR_GPS
                   | dialect.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
        if self.axes == 3:
            sensors |= dialect.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        # no geofence, so none breached: its health bit set (not present, not enabled), as
        # ArduPilot does; MAVProxy reports "fence breach" on a clear one
        health = sensors | dialect.MAV_SYS_STATUS_GEOFENCE
        received, rejected = self.link_counts() if self.link_counts is not None else (0, 0)
        drop = min(10_000, int(round(10_000 * rejected / received))) if received else 0
        return dialect.MAVLink_sys_status_message(
            sensors, sensors, health, 0, UINT16_UNKNOWN, -1, -1, drop,
            min(rejected, UINT16_UNKNOWN), 0, 0, 0, 0, 0, 0, 0)

    def home_position(self) -> Any:
        m = self._now()
        home = self.home if self.home is not None else m.position
        p = self._point(home)
        return dialect.MAVLink_home_position_message(
            deg_e7(p.lat_deg), deg_e7(p.lon_deg), int(round(p.alt_m * 1000.0)),
            home[0], home[1], home[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, m.t_ns // 1000)

    def gps_global_origin(self) -> Any:
        m = self._now()
        o = self.origin
        return dialect.MAVLink_gps_global_origin_message(
            deg_e7(o.lat_deg), deg_e7(o.lon_deg), int(round(o.alt_m * 1000.0)), m.t_ns // 1000)


def _cdeg(angle: float) -> int:
    """An angle (rad) as centidegrees 0..35999 (heading)."""
    return int(round(math.degrees(angle) * 100.0)) % 36_000


def _i16(value: float) -> int:
    return max(-32768, min(32767, int(round(value))))


def _u32(value: int) -> int:
    return int(value) & 0xFFFFFFFF
