"""A ground station and one agent's GCS services, in memory (tests of bridge.gcs).

The station packs its requests with a pymavlink ``MAVLink`` object of the ``common``
dialect (sysid 255, compid 190), as QGroundControl or MAVProxy would, and parses the
agent's answers, which the agent encodes with its real :class:`bridge.link.Link`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common

from bridge.gcs import GcsServices
from bridge.link import Link
from bridge.runtime import AgentPlan
from bridge.signing import ScenarioTimestamp
from bridge.telemetry import GeoPoint
from tools.scenario import load_scenario, scenario_from_dict, scenario_table

GCS_SYSID = 255
GCS_COMPID = 190
PERIOD_NS = 20_000_000


def plan_of(name: str = "hexagon", agent_id: int = 1, **swarm: Any) -> AgentPlan:
    """The plan of ``agent_id`` in built-in scenario ``name``, with ``[swarm]`` keys
    overridden; ``signing=True`` in ``swarm`` turns signing on."""
    signing = swarm.pop("signing", False)
    table = scenario_table(load_scenario(name))
    table["swarm"].update(swarm)
    if signing:
        table["signing"] = {"enabled": True, "key": "gcs test key"}
    return AgentPlan.from_scenario(scenario_from_dict(table), agent_id)


class Station:
    """One ground station talking to one agent's :class:`GcsServices`."""

    def __init__(self, plan: AgentPlan, run_id: str = "run-1", key: bytes | None = None,
                 sysid: int = GCS_SYSID) -> None:
        self.plan = plan
        self.services = GcsServices.for_agent(plan, run_id, "0.1.0")
        self.link = Link(plan.agent_id, signing=plan.signing)
        self.mav = common.MAVLink(None, sysid, GCS_COMPID)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = 3
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = ScenarioTimestamp()(0) + 1
            # a station with the wrong key still reads the agent's answers
            self.mav.signing.allow_unsigned_callback = lambda mav, msgid: True
        self.tick = 0
        self.state = np.zeros(2 * plan.swarm.axes)
        self.state[0], self.state[2] = 1.0, -2.0

    @property
    def t_ns(self) -> int:
        return self.tick * PERIOD_NS

    def send(self, msg: Any) -> None:
        """Pack ``msg`` as the station and hand the frame to the agent."""
        self.services.receive_frame(bytes(msg.pack(self.mav)), self.t_ns)

    def step(self, state: Any = None) -> list[Any]:
        """One agent tick: its outbound GCS messages, encoded by the agent's link and
        parsed by the station."""
        if state is not None:
            self.state = np.asarray(state, dtype=float)
        msgs = self.services.outbound(self.tick, self.t_ns, self.state)
        frames = b"".join(self.link.encode(m, self.t_ns) for m in msgs)
        self.tick += 1
        parsed = self.mav.parse_buffer(frames) or []
        return [m for m in parsed if m.get_type() != "BAD_DATA"]

    def ask(self, msg: Any, kinds: tuple[str, ...] = ()) -> list[Any]:
        """Send ``msg``, run one tick; the answers (of the types ``kinds``, default all
        but telemetry streams)."""
        self.send(msg)
        got = self.step()
        if kinds:
            return [m for m in got if m.get_type() in kinds]
        streams = {"GLOBAL_POSITION_INT", "ATTITUDE", "GPS_RAW_INT", "SYS_STATUS",
                   "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}
        return [m for m in got if m.get_type() not in streams]


A = 6_378_137.0
E2 = (1 / 298.257223563) * (2 - 1 / 298.257223563)


def _ecef(lat: float, lon: float, h: float) -> np.ndarray:
    phi, lam = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(phi) ** 2)
    return np.array([(n + h) * math.cos(phi) * math.cos(lam),
                     (n + h) * math.cos(phi) * math.sin(lam),
                     (n * (1 - E2) + h) * math.sin(phi)])


def _geodetic(p: np.ndarray) -> tuple[float, float, float]:
    lon = math.atan2(p[1], p[0])
    r = math.hypot(p[0], p[1])
    lat = math.atan2(p[2], r * (1 - E2))
    for _ in range(20):
        n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
        h = r / math.cos(lat) - n
        lat = math.atan2(p[2], r * (1 - E2 * n / (n + h)))
    n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
    return math.degrees(lat), math.degrees(lon), r / math.cos(lat) - n


def exact_point(origin: GeoPoint, north: float, east: float, down: float
                ) -> tuple[float, float, float]:
    """The NED offset on the exact WGS-84 ellipsoid (through ECEF), independent of the
    tangent-plane formula under test."""
    phi, lam = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    north_axis = np.array([-math.sin(phi) * math.cos(lam), -math.sin(phi) * math.sin(lam),
                           math.cos(phi)])
    east_axis = np.array([-math.sin(lam), math.cos(lam), 0.0])
    down_axis = -np.array([math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam),
                           math.sin(phi)])
    p = (_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m) + north * north_axis
         + east * east_axis + down * down_axis)
    return _geodetic(p)


def texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
