"""Several launchers of one run (``mavguard run --only IDS --connect EP``) find each other.

Each launcher runs a subset of the swarm's agents; they meet on the Zenoh mesh (through the
routers at ``--connect``) under the run's key space:

* ``mavguard/{run_id}/launcher/{first_id}``: every launcher puts, every 0.2 s until the
  start, what it runs (its agent ids), the SHA-256 of its scenario text and whether its
  agents are ready;
* ``mavguard/{run_id}/start``: the leader (the launcher of the lowest agent id) puts the
  start once every launcher's agents are ready: the wall-clock epoch of tick 0 on its
  clock (realtime) or just "now" (lockstep, whose barrier needs only a common start);
* ``mavguard/{run_id}/clock``: the leader answers queries with its ``time.time_ns()``;
  the others measure their offset to it (NTP style: the reply with the shortest round
  trip; offset = leader's time − the local midpoint, uncertain by half that round trip)
  and start their agents at the leader's epoch on their own clock.

A launcher with another scenario text under the same run id, or two launchers claiming
the same agent, is refused (one line, exit 2) before any agent starts.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from agents.errors import ConfigError
from tools.agent_ids import format_ids

ANNOUNCE_S = 0.2
"""How often a launcher repeats what it runs until the start."""
LINGER_S = 1.0
"""How long a refused launcher keeps announcing itself, so the other side sees why."""
CLOCK_SAMPLES = 8
CLOCK_BOUND_MS = 5.0
"""A clock offset known no better than this (half the shortest round trip) is reported
as a problem: realtime agents of two launchers would tick that far apart."""


def scenario_sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class ClockOffset:
    """This launcher's clock against the leader's, ms."""

    offset_ms: float
    """Leader's clock minus this one's."""
    rtt_ms: float
    """Round trip of the best sample (the offset is uncertain by half of it)."""


class Rendezvous:
    """One launcher's part in the meeting (see the module docstring).

    Parameters
    ----------
    session
        An open Zenoh session on the run's mesh.
    run_id
        The run's key space (the same for every launcher of the run).
    ids
        The agents this launcher runs.
    sha
        :func:`scenario_sha` of the scenario text.
    """

    def __init__(self, session: Any, run_id: str, ids: Sequence[int], sha: str) -> None:
        import zenoh

        self.session = session
        self.run_id = run_id
        self.ids = tuple(sorted(ids))
        self.sha = sha
        self.me = self.ids[0]
        self._root = f"mavguard/{run_id}"
        self._infos: dict[int, dict[str, Any]] = {}
        self._start: int | None = None
        self._cond = threading.Condition()
        self._ready = False
        self._stop = threading.Event()
        self._subs = [
            session.declare_subscriber(f"{self._root}/launcher/*", self._on_info),
            session.declare_subscriber(f"{self._root}/start", self._on_start),
        ]
        self._pub = session.declare_publisher(f"{self._root}/launcher/{self.me}",
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._clock: Any = None
        self._thread = threading.Thread(target=self._announce, name="rendezvous", daemon=True)
        self._thread.start()

    # zenoh callbacks
    def _on_info(self, sample: Any) -> None:
        try:
            info = json.loads(sample.payload.to_bytes())
            first = int(info["ids"][0])
        except (ValueError, KeyError, IndexError, TypeError):
            return
        with self._cond:
            self._infos[first] = info
            self._cond.notify_all()

    def _on_start(self, sample: Any) -> None:
        try:
            epoch = int(json.loads(sample.payload.to_bytes())["epoch_ns"])
        except (ValueError, KeyError, TypeError):
            return
        with self._cond:
            self._start = epoch
            self._cond.notify_all()

    def _announce(self) -> None:
        while not self._stop.is_set():
            body = {"ids": list(self.ids), "sha": self.sha, "ready": self._ready}
            try:
                self._pub.put(json.dumps(body))
            except Exception:  # the session is closing
                return
            self._stop.wait(ANNOUNCE_S)

    @property
    def leader(self) -> bool:
        """This launcher runs the lowest agent id of the swarm."""
        with self._cond:
            return all(self.me <= first for first in self._infos)

    def wait_for_all(self, swarm_ids: Sequence[int], timeout_s: float) -> list[list[int]]:
        """Wait until launchers with this scenario cover every agent; the launchers' id
        lists. ConfigError on another scenario, an agent claimed twice, or a timeout."""
        try:
            return self._wait_for_all(set(swarm_ids), timeout_s)
        except ConfigError:
            # keep announcing a moment: the other launcher learns of the mismatch too
            self._stop.wait(LINGER_S)
            raise

    def _wait_for_all(self, wanted: set[int], timeout_s: float) -> list[list[int]]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                others = {k: v for k, v in self._infos.items() if k != self.me}
                for info in others.values():
                    if info.get("sha") != self.sha:
                        raise ConfigError(
                            f"the launcher of agents {format_ids(info['ids'])} runs another "
                            f"scenario under run id {self.run_id!r} (its text differs from this "
                            "one's)")
                    both = set(info["ids"]) & set(self.ids)
                    if both:
                        raise ConfigError(f"agents {format_ids(sorted(both))} are run by another "
                                          f"launcher of run {self.run_id!r} too")
                covered = set(self.ids).union(*(set(v["ids"]) for v in others.values()))
                if covered >= wanted:
                    return [list(self.ids)] + [list(v["ids"]) for v in others.values()]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConfigError(
                        f"run {self.run_id!r}: no launcher for agents "
                        f"{format_ids(sorted(wanted - covered))} after {timeout_s:g} s (--wait)")
                self._cond.wait(min(left, ANNOUNCE_S))

    def serve_clock(self) -> None:
        """Answer clock queries (the leader)."""

        def reply(query: Any) -> None:
            query.reply(query.key_expr, str(time.time_ns()))

        self._clock = self.session.declare_queryable(f"{self._root}/clock", reply)

    def measure_clock(self, samples: int = CLOCK_SAMPLES) -> ClockOffset | None:
        """This clock against the leader's (None when it never answered)."""
        best: tuple[int, int] | None = None  # (rtt, offset) in ns
        for _ in range(samples):
            t0 = time.time_ns()
            try:
                replies = list(self.session.get(f"{self._root}/clock", timeout=1.0))
            except Exception:
                continue
            t1 = time.time_ns()
            for r in replies:
                try:
                    theirs = int(r.ok.payload.to_bytes())
                except (AttributeError, ValueError):
                    continue
                rtt, offset = t1 - t0, theirs - (t0 + t1) // 2
                if best is None or rtt < best[0]:
                    best = (rtt, offset)
        if best is None:
            return None
        return ClockOffset(best[1] / 1e6, best[0] / 1e6)

    def start(self, swarm_launchers: int, realtime: bool, timeout_s: float,
              margin_ns: int = 500_000_000) -> int:
        """Say this launcher's agents are ready, then the common start: the leader waits
        for every launcher's and puts the epoch, the others wait for it. Returns the epoch
        on the leader's clock (ns)."""
        self._ready = True
        self._pub.put(json.dumps({"ids": list(self.ids), "sha": self.sha, "ready": True}))
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._start is not None:
                    return self._start
                if self.leader:
                    ready = [v for k, v in self._infos.items() if k != self.me and v["ready"]]
                    if len(ready) >= swarm_launchers - 1:
                        break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConfigError(f"run {self.run_id!r}: the other launchers' agents were "
                                      f"not ready after {timeout_s:g} s")
                self._cond.wait(min(left, ANNOUNCE_S))
        epoch = time.time_ns() + (margin_ns if realtime else 0)
        self.session.put(f"{self._root}/start", json.dumps({"epoch_ns": epoch}))
        return epoch

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for entity in (*self._subs, self._pub, self._clock):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:
                    pass
