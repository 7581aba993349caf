"""Planned faults of a scenario (``[[fault]]`` tables): what an agent host does to an agent.

::

    [[fault]]
    kind = "crash"     # crash | hang | silence
    agent = 4
    at_s = 3.0
    duration_s = 1.0   # hang, silence

Every fault happens at a tick (``at_tick = round(at_s * rate_hz)``), so lockstep runs
with faults are deterministic, and the host process of the agent carries it out
(:func:`bridge.host.run_host`):

* ``crash``: the agent stops at ``at_tick``. Alone in its process, the process kills
  itself (SIGKILL: its onboard log is cut where it died, as a real crash); next to other
  agents in a host, the agent's loop stops and its log and summary are finished.
* ``hang``: for ``duration_s`` the agent neither sends nor reads nor steps (a stopped
  process); then it runs the ticks it missed one after the other, each consuming what
  had arrived for it (its backlog), and flies on. Its vehicle's emulator steps in that
  catch-up too, so the truth record has every tick.
* ``silence``: for ``duration_s`` the agent's radio is off: it sends nothing and what
  arrives for it is lost (counted ``frames.detail.radio_lost``); its software runs on,
  controlling on the neighbour states it last had.

Its neighbours see the faulted agent as silent; the monitors treat the missing data as
always (docs/design.md), and with ``remove = true`` the swarm may remove it. A removed
agent stays removed when it comes back. In lockstep the barrier (simulation clockwork, not
the monitors) follows the plan: the host marker of a hung or silent agent's host says the
agent passed each tick sending nothing (so nobody waits for its frames, and the host keeps
the swarm within a tick of it, as the barrier needs), and after a planned crash nobody
waits for the agent (recorded missing at the crash tick): a run with faults is
deterministic and every packing gives the same run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from agents.errors import ConfigError

KINDS = ("crash", "hang", "silence")
_KEYS = frozenset({"kind", "agent", "at_s", "duration_s"})


@dataclass(frozen=True)
class FaultSpec:
    """One planned fault (see the module docstring)."""

    kind: str
    agent: int
    at_s: float
    duration_s: float = 0.0

    def at_tick(self, rate_hz: float) -> int:
        return int(round(self.at_s * rate_hz))

    def end_tick(self, rate_hz: float) -> int:
        """First tick after the fault (hang, silence); the crash tick for a crash."""
        return self.at_tick(rate_hz) + int(round(self.duration_s * rate_hz))

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "agent": self.agent, "at_s": self.at_s}
        if self.kind != "crash":
            out["duration_s"] = self.duration_s
        return out


def parse_fault(table: Mapping[str, Any], *, agents: Sequence[int], duration_s: float,
                label: str) -> FaultSpec:
    """A :class:`FaultSpec` from a ``[[fault]]`` table; ConfigError naming the bad key."""
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise ConfigError(f"{label}: unknown key {unknown[0]!r} (known: "
                          f"{', '.join(sorted(_KEYS))})")
    kind = table.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{label}: key 'kind' must be one of {', '.join(KINDS)}, got {kind!r}")
    agent = table.get("agent")
    if not isinstance(agent, int) or isinstance(agent, bool) or agent not in agents:
        raise ConfigError(f"{label}: key 'agent' must be an agent id of 1..{max(agents)}, "
                          f"got {agent!r}")
    at_s = table.get("at_s")
    if (not isinstance(at_s, int | float) or isinstance(at_s, bool)
            or not 0 <= at_s < duration_s):
        raise ConfigError(f"{label}: key 'at_s' must be a time inside the run "
                          f"(0 <= at_s < {duration_s:g} s), got {at_s!r}")
    length = table.get("duration_s", 0.0)
    if kind == "crash":
        if "duration_s" in table:
            raise ConfigError(f"{label}: a crash has no 'duration_s'")
    elif (not isinstance(length, int | float) or isinstance(length, bool) or length <= 0
          or at_s + length > duration_s):
        raise ConfigError(f"{label}: key 'duration_s' must be > 0 and end inside the run "
                          f"(at_s + duration_s <= {duration_s:g} s), got {length!r}")
    return FaultSpec(str(kind), int(agent), float(at_s), float(length))


def parse_faults(where: str, tables: Sequence[Mapping[str, Any]], agents: Sequence[int],
                 duration_s: float, rate_hz: float) -> tuple[FaultSpec, ...]:
    """Every ``[[fault]]`` table; faults of one agent must not overlap in ticks."""
    faults = tuple(parse_fault(t, agents=agents, duration_s=duration_s,
                               label=f"{where}: [[fault]] #{i}")
                   for i, t in enumerate(tables, start=1))
    by_agent: dict[int, list[FaultSpec]] = {}
    for f in faults:
        by_agent.setdefault(f.agent, []).append(f)
    for agent, mine in by_agent.items():
        mine.sort(key=lambda f: f.at_s)
        for a, b in zip(mine, mine[1:], strict=False):
            if a.kind == "crash" or b.at_tick(rate_hz) < a.end_tick(rate_hz):
                raise ConfigError(f"{where}: [[fault]] tables of agent {agent} overlap "
                                  f"(or follow its crash)")
    return faults


def sending_gaps(faults: Sequence[FaultSpec], rate_hz: float,
                 ticks: int) -> dict[int, list[tuple[int, int]]]:
    """Per agent, the ticks ``[start, end)`` after a planned crash (``Barrier.gaps``: the
    lockstep barrier neither waits for it nor times out there). A hung or silent agent
    needs none: its host's marker says it passed each tick without sending anything."""
    gaps: dict[int, list[tuple[int, int]]] = {}
    for f in faults:
        if f.kind == "crash":  # hangs and silences: the agent's host covers them
            gaps.setdefault(f.agent, []).append((f.at_tick(rate_hz), ticks))
    return gaps
