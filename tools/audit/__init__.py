"""``mavguard audit``: known MAVLink signing, routing and parser flaws as black-box cases.

:func:`run_audit` talks to one endpoint that answers the probe (:mod:`tools.audit.wire`),
measures its usual latency on genuine requests, then runs every case of
:data:`tools.audit.cases.CASES` in order and returns one :class:`CaseResult` each.
Nothing here imports the agents' runtime: the target is a black box.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from tools.audit.cases import CASES, Audit, CaseResult, Outcome
from tools.audit.wire import Forge, Target

__all__ = ["AuditReport", "CaseResult", "Outcome", "run_audit", "BASELINE_REQUESTS"]

BASELINE_REQUESTS = 3
"""Genuine requests before the cases: all must be obeyed; their slowest answer is the
usual latency."""
PEER_WAIT_S = 10.0
"""``udpin``: how long to wait for the target's first datagram."""


@dataclass(frozen=True)
class AuditReport:
    target: str
    probe: str
    signing: bool
    usual_latency_s: float | None
    results: tuple[CaseResult, ...]
    duration_s: float

    @property
    def immune(self) -> bool:
        """Immune to every case (none vulnerable, none inconclusive)."""
        return bool(self.results) and all(r.outcome is Outcome.IMMUNE for r in self.results)

    def as_dict(self) -> dict[str, object]:
        return {"target": self.target, "probe": self.probe, "signing": self.signing,
                "usual_latency_s": self.usual_latency_s, "immune": self.immune,
                "duration_s": round(self.duration_s, 3),
                "cases": [r.as_dict() for r in self.results]}


def run_audit(uri: str, sysid: int, key: bytes | None, *, probe: str = "param",
              timeout_s: float = 1.0, idle_s: float = 5.0, flood: int = 100_000,
              only: tuple[str, ...] = ()) -> AuditReport:
    """Audit the endpoint at ``uri`` (``udp:`` or ``udpin:HOST:PORT``) whose system id is
    ``sysid``; ``key`` the signing key (None: the signing cases are inconclusive).
    ``only`` keeps the cases of those names (all when empty).

    Raises
    ------
    ConfigError
        A bad target URI, an unknown case name.
    """
    started = time.monotonic()
    chosen = [c for c in CASES if not only or c.name in only]
    unknown = set(only) - {c.name for c in CASES}
    if unknown:
        from agents.errors import ConfigError

        raise ConfigError(f"unknown case {sorted(unknown)[0]!r}; cases: "
                          + ", ".join(c.name for c in CASES))
    target = Target(uri, sysid, probe, timeout_s)
    try:
        forge = Forge(sysid, key, probe)
        audit = Audit(target, forge, idle_s, flood)
        if target.peer is None and not target.wait_for_peer(PEER_WAIT_S):
            results = tuple(CaseResult(c.name, c.source, Outcome.INCONCLUSIVE,
                                       f"the target sent nothing in {PEER_WAIT_S:g} s")
                            for c in chosen)
            return AuditReport(uri, probe, key is not None, None, results,
                               time.monotonic() - started)
        baseline = [audit.genuine(0) for _ in range(BASELINE_REQUESTS)]
        if not all(a.obeyed for a in baseline):
            said = ", ".join("obeyed" if a.obeyed else (a.reply or "no answer")
                             for a in baseline)
            results = tuple(CaseResult(c.name, c.source, Outcome.INCONCLUSIVE,
                                       f"genuine requests not all obeyed: {said}")
                            for c in chosen)
            return AuditReport(uri, probe, key is not None, None, results,
                               time.monotonic() - started)
        audit.usual_latency_s = max(a.latency_s or 0.0 for a in baseline)
        out = []
        for case in chosen:
            if case.needs_key and key is None:
                out.append(CaseResult(case.name, case.source, Outcome.INCONCLUSIVE,
                                      "needs --signing-key"))
                continue
            outcome, evidence = case.run(audit)
            out.append(CaseResult(case.name, case.source, outcome, evidence))
        return AuditReport(uri, probe, key is not None, audit.usual_latency_s, tuple(out),
                           time.monotonic() - started)
    finally:
        target.close()
