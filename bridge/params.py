"""The MAVLink parameter microservice of one agent (sans-IO).

https://mavlink.io/en/services/parameter.html: ``PARAM_REQUEST_LIST`` gets every
parameter as ``PARAM_VALUE`` (with ``param_count`` and ``param_index``),
``PARAM_REQUEST_READ`` one (by name, or by index when ``param_index >= 0``),
``PARAM_SET`` writes one and is answered with its ``PARAM_VALUE``. Values travel as
float32; integer parameters are sent as their value cast to float (the
``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST`` convention, announced in
``AUTOPILOT_VERSION``).

The parameters (:func:`agent_params`) are the scenario's tunables as this agent uses
them. Two are writable at run time; what a write does (:func:`apply_write`):

* ``MON_REMOVE`` (0/1): the removal algorithm on this agent. 0: from the next tick the
  agent neither accuses nor removes (it keeps monitoring and alerting); 1: it does
  again. Removal is swarm-wide bookkeeping: set it on every agent.
* ``MON_QUORUM`` (1 .. agents - 1): distinct accusing neighbours this agent needs to
  remove a node, from the next tick (accusations already held count).

Every other parameter is read-only: the gains, the vehicle model, the noise model, the
false-alarm rate, the persistence and the missing-data timeout are part of every
neighbour's observer design (a change on one agent alone would look like an attack to
its neighbours); change them in the scenario. A refused write (read-only, not a
number, not an integer where one is needed, out of range) is answered with the
parameter's current ``PARAM_VALUE`` and a ``STATUSTEXT`` saying why; nothing changes.
Who may write is decided by :class:`bridge.gcs.GcsServices` (signing).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from bridge.dialect import mavguard as dialect

PARAM_NAME_LEN = 16
REAL32 = int(dialect.MAV_PARAM_TYPE_REAL32)
INT32 = int(dialect.MAV_PARAM_TYPE_INT32)


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), type, value, and whether and how it may be set."""

    name: str
    kind: int
    """``MAV_PARAM_TYPE_REAL32`` or ``MAV_PARAM_TYPE_INT32``."""
    value: float
    doc: str
    writable: bool = False
    minimum: float = -math.inf
    maximum: float = math.inf

    def __post_init__(self) -> None:
        if not 1 <= len(self.name) <= PARAM_NAME_LEN or not self.name.isascii():
            raise ValueError(f"parameter name {self.name!r} must be 1-16 ASCII characters")
        if self.kind not in (REAL32, INT32):
            raise ValueError(f"parameter {self.name}: kind must be REAL32 or INT32")


@dataclass(frozen=True)
class ParamWrite:
    """An accepted ``PARAM_SET``: ``name`` went from ``old`` to ``new`` at ``t_ns``,
    written by ``(sysid, compid)``; ``signed`` when the frame's signature was verified."""

    name: str
    old: float
    new: float
    t_ns: int
    sysid: int
    compid: int
    signed: bool

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "old": self.old, "new": self.new, "t_ns": self.t_ns,
                "sysid": self.sysid, "compid": self.compid, "signed": self.signed}


def agent_params(agent_id: int, swarm: Any, vehicle: Any, monitor: Any, signing: Any,
                 rate_hz: int) -> tuple[ParamSpec, ...]:
    """The parameters of agent ``agent_id`` from its ``agents.config`` records, in index
    order (stable: a GCS caches them by index)."""
    quorum_max = max(1, swarm.agents - 1)
    return (
        ParamSpec("MAV_SYS_ID", INT32, agent_id, "MAVLink system id (= agent id)"),
        ParamSpec("SWARM_AGENTS", INT32, swarm.agents, "agents in the swarm"),
        ParamSpec("SWARM_AXES", INT32, swarm.axes, "axes of the motion (2 or 3)"),
        ParamSpec("SWARM_RADIUS", REAL32, swarm.radius_m, "formation radius, m"),
        ParamSpec("CTRL_RATE_HZ", INT32, rate_hz, "control and broadcast rate, Hz"),
        ParamSpec("FORM_K_POS", REAL32, vehicle.k_pos, "formation gain on position"),
        ParamSpec("FORM_K_VEL", REAL32, vehicle.k_vel, "formation gain on velocity"),
        ParamSpec("VEH_ALPHA", REAL32, vehicle.alpha, "vehicle model: position term"),
        ParamSpec("VEH_BETA", REAL32, vehicle.beta, "vehicle model: velocity term"),
        ParamSpec("VEH_PROC_NOISE", REAL32, vehicle.process_noise,
                  "acceleration noise std, m/s^2"),
        ParamSpec("VEH_SENS_NOISE", REAL32, vehicle.sensor_noise_m,
                  "position sensor noise std, m"),
        ParamSpec("MON_ENABLED", INT32, int(monitor.enabled), "monitor on (1) or off (0)"),
        ParamSpec("MON_PFA", REAL32, monitor.false_alarm_probability,
                  "per-test false-alarm probability"),
        ParamSpec("MON_PERSIST", INT32, monitor.persistence_ticks,
                  "ticks an outcome must hold before a decision"),
        ParamSpec("MON_MISS_TO_S", REAL32, monitor.missing_timeout_s,
                  "missing-data timeout, s"),
        ParamSpec("MON_REMOVE", INT32, int(monitor.remove),
                  "removal algorithm on (1) or off (0)", writable=True, minimum=0, maximum=1),
        ParamSpec("MON_QUORUM", INT32, monitor.quorum,
                  "accusing neighbours needed to remove a node", writable=True, minimum=1,
                  maximum=quorum_max),
        ParamSpec("SIG_ENABLED", INT32, int(signing.enabled), "MAVLink 2 signing on (1)"),
    )


def name_of(param_id: Any) -> str:
    """A ``param_id`` field (str or bytes, NUL-padded, 16 chars without terminator) as
    a name."""
    if isinstance(param_id, bytes | bytearray):
        param_id = bytes(param_id).split(b"\0", 1)[0].decode("ascii", errors="replace")
    return str(param_id).split("\0", 1)[0]


def _f32(value: float) -> float:
    """``value`` as the float32 it travels as."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


class ParamTable:
    """The parameter values of one agent and its ``PARAM_VALUE`` answers; refusals
    come back as reasons (text), the caller sends them as ``STATUSTEXT``."""

    def __init__(self, agent_id: int, specs: Sequence[ParamSpec]) -> None:
        self.agent_id = agent_id
        self.specs = tuple(specs)
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        if len(self._index) != len(self.specs):
            raise ValueError("parameter names must be unique")
        self.values = [_f32(s.value) if s.kind == REAL32 else float(s.value)
                       for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def value(self, name: str) -> float:
        """Current value of ``name`` (KeyError for an unknown one)."""
        return self.values[self._index[name]]

    def value_message(self, index: int) -> Any:
        """``PARAM_VALUE`` of the parameter at ``index``."""
        spec = self.specs[index]
        return dialect.MAVLink_param_value_message(
            spec.name.encode("ascii"), self.values[index], spec.kind, len(self.specs), index)

    def all_messages(self) -> list[Any]:
        """``PARAM_REQUEST_LIST``: every ``PARAM_VALUE``, in index order."""
        return [self.value_message(i) for i in range(len(self.specs))]

    def read(self, name: str, index: int) -> tuple[list[Any], str | None]:
        """``PARAM_REQUEST_READ``: by ``index`` when it is >= 0, else by ``name``.
        Returns the answer and, for an unknown parameter, the reason (no PARAM_VALUE)."""
        if index >= 0:
            if index >= len(self.specs):
                return [], f"no parameter index {index} (0..{len(self.specs) - 1})"
            return [self.value_message(index)], None
        found = self._index.get(name)
        if found is None:
            return [], f"no parameter {name!r}"
        return [self.value_message(found)], None

    def check(self, name: str, value: float) -> str | None:
        """Why ``name = value`` is refused, or None when it may be written."""
        index = self._index.get(name)
        if index is None:
            return f"no parameter {name!r}"
        spec = self.specs[index]
        if not spec.writable:
            return f"{name} is read-only (set it in the scenario)"
        if not math.isfinite(value):
            return f"{name}: {value!r} is not a number"
        if spec.kind == INT32 and value != int(value):
            return f"{name} must be an integer, got {value:g}"
        if not spec.minimum <= value <= spec.maximum:
            return f"{name} must be in {spec.minimum:g}..{spec.maximum:g}, got {value:g}"
        return None

    def set(self, name: str, value: float) -> float:
        """Store an accepted value (checked with :meth:`check`); returns the old one."""
        index = self._index[name]
        old = self.values[index]
        kind = self.specs[index].kind
        self.values[index] = float(int(value)) if kind == INT32 else _f32(value)
        return old


def apply_write(supervisor: Any, write: ParamWrite) -> None:
    """What an accepted write does to an ``agents.supervisor.Supervisor`` (module
    docstring); the runtime calls it before the tick's step, replay at the same tick."""
    if write.name == "MON_REMOVE":
        supervisor.monitor_config = replace(supervisor.monitor_config,
                                            remove=bool(int(write.new)))
    elif write.name == "MON_QUORUM":
        quorum = int(write.new)
        supervisor.monitor_config = replace(supervisor.monitor_config, quorum=quorum)
        supervisor.book.quorum = quorum
    else:
        raise ValueError(f"parameter {write.name} is not writable at run time")
