"""Planned faults of a scenario (``[[fault]]`` tables): what an agent host does to an agent.

::

    [[fault]]
    kind = "crash"     # crash | hang | silence | restart
    agent = 4
    at_s = 3.0
    duration_s = 1.0   # hang, silence, restart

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
* ``restart``: a crash at ``at_tick``, then at the rejoin tick ``end_tick`` a fresh agent
  with the same sysid takes part again. Alone in its process, the process kills itself
  as for a crash and the fresh process takes over (``mavguard agent --rejoin``: the
  launcher starts it with the others as a standby that imports and waits, and lets it
  open its endpoint once the first one is dead); next to other agents in a host, the
  host replaces the agent's loop with a fresh one a tick before the rejoin tick
  (killing the host would kill its other agents, which no fault asks for). Either way
  the fresh agent remembers nothing: a new core (its vehicle starts again from its
  initial state of the scenario, its filters cold), a new link (sequence numbers from
  0), its onboard log in ``uav-N.rejoined-TICK.mcap`` (the first life's log is kept;
  its summary ``uav-N.json`` is the fresh one's, ``start_tick`` = the rejoin tick), and
  it consumes nothing that was sent before it came back (counted ``radio_lost``).
  Signing timestamps do not go back: they come from scenario time (``bridge.signing.
  ScenarioTimestamp``, 10 us units, strictly increasing per frame), the fresh agent's
  first frame is stamped at the rejoin tick, and everything the first life sent was
  stamped before the crash tick (a tick is >= 100 units at up to 1 kHz, an agent sends
  a handful of frames per tick), so the neighbours' stream timestamps accept it.

Its neighbours see the faulted agent as silent; the monitors treat the missing data as
always (docs/design.md: a neighbour state that is not fresh is not tested, the filters
that need it restart from the prior at the next fresh tick and warm up again), and with
``remove = true`` the swarm may remove it. A removed agent stays removed when it comes
back (its frames are not used by the others; a restarted one does not know it was
removed, and its own monitor finds its former neighbours silent). In lockstep the
barrier (simulation clockwork, not the monitors) follows the plan: the host marker of a
hung or silent agent's host says the agent passed each tick sending nothing (so nobody
waits for its frames, and the host keeps the swarm within a tick of it, as the barrier
needs), and after a planned crash nobody waits for the agent (recorded missing at the
crash tick). A restart's rejoin is a barrier point too: a fresh process passes the tick
before the rejoin tick with the swarm, sending and consuming nothing (its host marker
says so once its endpoint is open; everyone waits for it there, up to
:data:`REJOIN_TIMEOUT_S`, as a process start may take seconds, and sends its own markers
of that tick again when that host marker comes: the first ones may have gone out before
the fresh process could take them), so nobody sends a frame of the rejoin tick before
the fresh agent can take it, and it sends none before everyone is at the rejoin tick.
A run with faults is deterministic and every packing gives the same run
(``tests/test_faults.py``; over Zenoh too, by hand).
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from agents.bank_batch import Steps, drive, drive_all
from agents.errors import ConfigError

KINDS = ("crash", "hang", "silence", "restart")
LASTING = ("hang", "silence", "restart")
"""The kinds that need ``duration_s``."""
REJOIN_TIMEOUT_S = 120.0
"""Lockstep: how long the swarm waits at a restart's rejoin barrier for the fresh agent
(a fresh process imports and designs its monitors first: seconds on a loaded machine)."""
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
        """First tick after the fault (hang, silence; a restart's rejoin tick); the crash
        tick for a crash."""
        return self.at_tick(rate_hz) + int(round(self.duration_s * rate_hz))

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "agent": self.agent, "at_s": self.at_s}
        if self.kind != "crash":
            out["duration_s"] = self.duration_s
        return out


def parse_fault(table: Mapping[str, Any], *, agents: Sequence[int], duration_s: float,
                rate_hz: float, label: str) -> FaultSpec:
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
    elif "duration_s" not in table:
        raise ConfigError(f"{label}: a {kind} needs 'duration_s' (how long it lasts, s)")
    elif (not isinstance(length, int | float) or isinstance(length, bool)
          or round(length * rate_hz) < 1 or at_s + length > duration_s):
        raise ConfigError(f"{label}: key 'duration_s' must be at least one tick "
                          f"({1 / rate_hz:g} s) and end inside the run "
                          f"(at_s + duration_s <= {duration_s:g} s), got {length!r}")
    elif kind == "restart" and round((at_s + length) * rate_hz) >= round(duration_s * rate_hz):
        raise ConfigError(f"{label}: a restart must rejoin before the run ends "
                          f"(at_s + duration_s < {duration_s:g} s), got {at_s + length:g} s")
    return FaultSpec(str(kind), int(agent), float(at_s), float(length))


def parse_faults(where: str, tables: Sequence[Mapping[str, Any]], agents: Sequence[int],
                 duration_s: float, rate_hz: float) -> tuple[FaultSpec, ...]:
    """Every ``[[fault]]`` table; faults of one agent must not overlap in ticks."""
    faults = tuple(parse_fault(t, agents=agents, duration_s=duration_s, rate_hz=rate_hz,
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
    lockstep barrier neither waits for it nor times out there): to the end of the run, or
    for a restart to the tick before its rejoin tick (there everyone waits for the fresh
    agent, :func:`rejoin_barriers`). A hung or silent agent needs none: its host's marker
    says it passed each tick without sending anything."""
    gaps: dict[int, list[tuple[int, int]]] = {}
    for f in faults:  # hangs and silences: the agent's host covers them
        if f.kind == "crash":
            gaps.setdefault(f.agent, []).append((f.at_tick(rate_hz), ticks))
        elif f.kind == "restart" and f.at_tick(rate_hz) < f.end_tick(rate_hz) - 1:
            gaps.setdefault(f.agent, []).append((f.at_tick(rate_hz), f.end_tick(rate_hz) - 1))
    return gaps


def rejoin_barriers(faults: Sequence[FaultSpec], rate_hz: float) -> dict[int, frozenset[int]]:
    """The ticks at which the lockstep swarm waits for a restarted agent to be back (the
    tick before each rejoin tick; :data:`REJOIN_TIMEOUT_S`) -> the agents it waits for."""
    out: dict[int, set[int]] = {}
    for f in faults:
        if f.kind == "restart":
            out.setdefault(f.end_tick(rate_hz) - 1, set()).add(f.agent)
    return {tick: frozenset(agents) for tick, agents in out.items()}


class HostFaults:
    """The planned faults of a host's agents by tick, as the host carries them out
    (:func:`bridge.host.run_host`, :func:`bridge.inprocess.run_swarm_inprocess`); the
    loops are :class:`bridge.runtime.AgentLoop`."""

    def __init__(self, faults: Sequence[FaultSpec], rate_hz: float, *,
                 own_process: bool = False) -> None:
        self.own_process = own_process
        """The agent has a process of its own: its crash kills the process (SIGKILL), as a
        real one; else (a host of several, the in-process runner) only its loop stops."""
        self.starts: dict[int, list[FaultSpec]] = {}
        self.rejoins: dict[int, list[int]] = {}  # rejoin tick -> agents restarted then
        for f in faults:
            self.starts.setdefault(f.at_tick(rate_hz), []).append(f)
            if f.kind == "restart":
                self.rejoins.setdefault(f.end_tick(rate_hz), []).append(f.agent)
        self.rate_hz = rate_hz
        self.hung: dict[int, int] = {}  # agent -> first tick after the hang
        self.silent: dict[int, int] = {}  # agent -> first tick after the silence
        self.crashed: set[int] = set()

    @property
    def any(self) -> bool:
        """Whether any fault is planned for these agents at all."""
        return bool(self.starts)

    def begin(self, tick: int, by_id: dict[int, Any],
              restart: Callable[[Any, int], Any] | None = None) -> None:
        """Faults that start or end at ``tick``: crashes, hangs (then the catch-up),
        restarts (a hosted agent's fresh loop from ``restart(old, rejoin tick)`` takes its
        place in ``by_id`` a tick before it takes part, to pump what the others send it
        for its first tick, as a fresh process does once it said it is back)."""
        if restart is not None:
            for agent in self.rejoins.get(tick, ()):
                self.crashed.discard(agent)
        for agent, end in list(self.silent.items()):
            if tick >= end:
                del self.silent[agent]
        for agent, end in list(self.hung.items()):
            if tick >= end:  # the stopped agent runs the ticks it missed, one by one
                del self.hung[agent]
                loop = by_id[agent]
                for missed in range(loop.ticks_done, tick):
                    loop.consume_and_step(missed)
        for f in self.starts.get(tick, ()):
            if f.kind in ("crash", "restart"):
                if self.own_process:  # a process of its own dies as a process does
                    os.kill(os.getpid(), signal.SIGKILL)
                self.crashed.add(f.agent)
                by_id[f.agent].crashed_tick = tick
            elif f.kind == "hang":
                self.hung[f.agent] = f.end_tick(self.rate_hz)
            else:
                self.silent[f.agent] = f.end_tick(self.rate_hz)
        if restart is not None:
            for agent in self.rejoins.get(tick + 1, ()):
                if agent in self.crashed:
                    old = by_id[agent]
                    fresh = restart(old, tick + 1)
                    fresh.barrier.gaps = old.barrier.gaps
                    by_id[agent] = fresh

    def plan_gaps(self, loops: Sequence[Any], faults: Sequence[FaultSpec], ticks: int) -> None:
        """Tell each loop's barrier the swarm's planned sending gaps (lockstep: it neither
        waits for a faulted agent nor times out on it), :func:`sending_gaps`."""
        gaps = sending_gaps(faults, self.rate_hz, ticks)
        for loop in loops:
            loop.barrier.gaps = {a: g for a, g in gaps.items() if a != loop.id}

    def sending(self, agent: int) -> bool:
        return agent not in self.crashed and agent not in self.hung and agent not in self.silent

    def stepping(self, agent: int) -> bool:
        return agent not in self.crashed and agent not in self.hung

    def split(self, loops: list[Any]) -> tuple[list[Any], list[Any]]:
        """``(sending, stepping)`` of ``loops`` this tick (``loops`` itself, twice, when no
        fault is planned)."""
        if not self.any:
            return loops, loops
        return ([loop for loop in loops if self.sending(loop.id)],
                [loop for loop in loops if self.stepping(loop.id)])

    def step(self, loop: Any, tick: int) -> None:
        """Consume tick ``tick`` and step one agent: a silent one loses what was sent to it,
        a fresh one (a restart's) what was sent before it came back."""
        drive(self.steps(loop, tick))

    def steps(self, loop: Any, tick: int) -> Steps[Any]:
        """:meth:`step`, yielding the agent's bank step (:func:`agents.bank_batch.drive_all`:
        a host steps its agents' banks together)."""
        if loop.id in self.silent:
            loop.drop_received(tick)
        elif tick and tick == loop.start_tick:
            loop.drop_received(tick - 1)
        return (yield from loop.consume_and_steps(tick))

    def step_all(self, loops: Sequence[Any], tick: int,
                 after: Callable[[int], None] | None = None) -> None:
        """:meth:`step` of every one of ``loops``, their banks stepped together."""
        drive_all([self.steps(loop, tick) for loop in loops], after)
