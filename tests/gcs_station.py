"""A ground station and one agent's GCS services, in memory (tests of bridge.gcs).

The station packs its requests with a pymavlink ``MAVLink`` object of the ``common``
dialect (sysid 255, compid 190), as QGroundControl or MAVProxy would, and parses the
agent's answers, which the agent encodes with its real :class:`bridge.link.Link`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common

from bridge.gcs import GcsServices
from bridge.link import Link
from bridge.runtime import AgentPlan
from bridge.signing import ScenarioTimestamp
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


def texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
