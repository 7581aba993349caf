"""Golden check of :meth:`agents.supervisor.Supervisor.step`: bit-identical outputs.

Records every supervisor step (inputs and the exact ``repr`` of its output, floats in
round-trip form) of in-process lockstep runs of the paper scenarios (node-attack,
comm-bias, comm-noise, removal, hexagon) and of the realtime-lag emulation (2 % late
deliveries, monitor lag 6, as ``tools/bench/misses.py``), and compares later code
against that record:

* ``record FILE``: run the scenarios, store inputs and outputs (pickle);
* ``check FILE``: feed the recorded inputs to fresh Supervisors (this is the pure
  function under test, independent of the runtime around it) and compare outputs;
* ``live FILE``: run the scenarios again end to end and compare outputs.

``--decisions`` (check, live): compare everything but the residual statistics' values (the
outcomes, candidates, readiness, decisions, alarms, accusations, graph changes of every
step, and in ``live`` the events), and print the largest relative change of a statistic:
for a change that moves the last bits of the arithmetic on purpose.

Usage: ``python -m tools.bench.golden_supervisor record|check|live FILE [--quick] [--decisions]``
"""

from __future__ import annotations

import argparse
import copy
import math
import pickle
import re
import sys
import time
from typing import Any

CASES: tuple[tuple[str, float | None] | tuple[str, float, int], ...] = (
    ("node-attack", None),
    ("comm-bias", None),
    ("comm-noise", None),
    ("removal", None),
    ("hexagon", None),
    ("comm-bias", 0.02),
    ("hexagon", 0.02),
    ("node-attack", 0.05),
    ("node-attack/8-circulant-noisy", None),
    ("comm-bias/10-chords-3d", 0.02),
    ("node-attack/24-circulant", None),
    ("comm-bias", 0.02, 0),
)
"""(scenario, late-delivery rate or None for plain lockstep[, monitor lag]). ``name/variant``:
a built-in scenario changed as :data:`VARIANTS` says (other graphs and degrees, noise, 3
axes). Late deliveries run with the realtime monitor lag unless a lag is given: without
one (0), a late state comes after the monitor's tick, so the agents flag held data and
relay the flags (the reports' ``held_source`` and ``relay_of``)."""
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "8-circulant-noisy": {
        "swarm": {"agents": 8, "graph": "circulant:1,2", "formation": "circle"},
        "vehicle": {"process_noise": 0.05, "sensor_noise_m": 0.01},
    },
    "24-circulant": {  # shared designs, the structured Riccati path, 4 filters per bank
        "swarm": {"agents": 24, "graph": "circulant:1,2", "formation": "circle",
                  "radius_m": 8.0},
    },
    "10-chords-3d": {
        "swarm": {"agents": 10, "formation": "circle", "axes": 3,
                  "edges": [[i, i % 10 + 1] for i in range(1, 11)] + [[1, 6], [3, 8]]},
    },
}


def scenario_of(name: str) -> Any:
    """The scenario of a :data:`CASES` name."""
    import tomllib

    from tools.scenario import load_scenario, resolve_path, scenario_from_dict

    base, _, variant = name.partition("/")
    if not variant:
        return load_scenario(base)
    data = tomllib.loads(resolve_path(base).read_text())
    for section, changes in VARIANTS[variant].items():
        data[section] = {**data.get(section, {}), **changes}
    if "edges" in data["swarm"]:
        data["swarm"].pop("graph", None)
    data["name"] = name.replace("/", "-")
    return scenario_from_dict(data)


_MEMBER = re.compile(r"<Outcome\.[A-Z]+: ('[a-z]+')>")


def _render(obj: Any) -> str:
    """``repr(obj)`` in the record's form, that of the code before the outcomes were an
    enum and the reports' disturbance flags fields: an :class:`agents.events.Outcome` as
    its word (a member equals its word); a Report's ``outcome`` and ``candidate`` as it goes
    on the wire (:func:`bridge.codec.report_wire`: a flag in the form of a verdict), without
    the flag fields; a SupervisorOutput's ``candidate``, under a flag in its report, the
    wire candidate (the flag's sender or source)."""
    return _MEMBER.sub(r"\1", _legacy(obj))


def _legacy(obj: Any) -> str:
    import dataclasses

    from agents.events import Report, SupervisorOutput
    from bridge.codec import report_wire

    if isinstance(obj, Report):
        outcome, candidate = report_wire(obj)
        fields = {"sender": obj.sender, "tick": obj.tick, "outcome": outcome,
                  "candidate": candidate, "ready": obj.ready, "residuals": obj.residuals}
        return "Report(" + ", ".join(f"{k}={v!r}" for k, v in fields.items()) + ")"
    if isinstance(obj, SupervisorOutput):
        rep = obj.report
        parts = []
        for f in dataclasses.fields(obj):
            if f.name == "report":
                text = _legacy(rep)
            elif f.name == "candidate" and (rep.held_source or rep.relay_of):
                text = repr(report_wire(rep)[1])
            else:
                text = repr(getattr(obj, f.name))
            parts.append(f"{f.name}={text}")
        return "SupervisorOutput(" + ", ".join(parts) + ")"
    return repr(obj)


def _run(name: str, late_rate: float | None, keep_inputs: bool,
         lag: int | None = None) -> dict[str, Any]:
    from agents.supervisor import Supervisor
    from bridge.inprocess import run_swarm_inprocess
    from bridge.protocol import REALTIME_MONITOR_LAG
    from tools.launcher import late_table
    from tools.placement import attack_placement
    from tools.scenario import overrides

    sc = overrides(scenario_of(name), clock="lockstep")
    steps: list[Any] = []
    # Supervisor.steps: every step goes through it (Supervisor.step drives it, a host's
    # step_all drives several); each keeps the place it started in, the agents' order
    original = Supervisor.steps

    def wrapped(self: Supervisor, *args: Any, **kwargs: Any) -> Any:
        inputs = copy.deepcopy((args, kwargs)) if keep_inputs else None
        slot = len(steps)
        steps.append(None)
        out = yield from original(self, *args, **kwargs)
        steps[slot] = (self.agent_id, inputs, _render(out))
        return out

    kwargs: dict[str, Any] = {}
    if late_rate is not None:
        table = late_table(sc.swarm.agents, sc.ticks, late_rate, 0)

        def late(receiver: int, sender: int, tick: int) -> bool:
            return bool(table[receiver, sender, tick])

        kwargs = {"late": late, "monitor_lag": REALTIME_MONITOR_LAG if lag is None else lag}
    Supervisor.steps = wrapped  # type: ignore[method-assign]
    try:
        summaries = run_swarm_inprocess(sc, attacks=attack_placement(sc), **kwargs)
    finally:
        Supervisor.steps = original  # type: ignore[method-assign]
    events = sorted(
        _render((a, d)) for a, s in summaries.items() for key in ("decisions", "alarms")
        for d in s.get(key, [])
    )
    return {"name": name, "late": late_rate, "lag": lag, "steps": steps, "events": events}


def _cases(quick: bool) -> list[tuple[str, float | None, int | None]]:
    cases = CASES[:2] + CASES[5:6] if quick else CASES
    return [(c[0], c[1], c[2] if len(c) > 2 else None) for c in cases]


def _label(run: dict[str, Any]) -> str:
    lag = run.get("lag")
    return f"{run['name']} late={run['late']}" + ("" if lag is None else f" lag={lag}")


def record(path: str, quick: bool) -> int:
    runs = []
    for name, rate, lag in _cases(quick):
        t0 = time.perf_counter()
        runs.append(_run(name, rate, keep_inputs=True, lag=lag))
        print(f"recorded {_label(runs[-1])}: {len(runs[-1]['steps'])} steps "
              f"{time.perf_counter() - t0:.1f} s")
    with open(path, "wb") as fh:
        pickle.dump(runs, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return 0


_STATISTIC = re.compile(r"statistic=([^,)]+)")


class _Masked:
    """Step reprs with the statistics' values masked; the largest relative change seen."""

    def __init__(self) -> None:
        self.worst = 0.0

    def __call__(self, want: list[str], got: list[str]) -> tuple[list[str], list[str]]:
        for w, g in zip(want, got, strict=False):
            for a, b in zip(_STATISTIC.findall(w), _STATISTIC.findall(g), strict=False):
                x, y = float(a), float(b)
                if math.isfinite(x) and math.isfinite(y) and x != y:
                    self.worst = max(self.worst, abs(x - y) / max(abs(x), abs(y)))
        return ([_STATISTIC.sub("statistic=*", w) for w in want],
                [_STATISTIC.sub("statistic=*", g) for g in got])


def _compare(label: str, want: list[str], got: list[str],
             masked: _Masked | None = None) -> bool:
    if masked is not None:
        want, got = masked(want, got)
    if want == got:
        return True
    for i, (w, g) in enumerate(zip(want, got, strict=False)):
        if w != g:
            print(f"  {label}: first difference at step {i}:")
            print(f"    want {w[:600]}\n    got  {g[:600]}")
            break
    else:
        print(f"  {label}: {len(want)} steps recorded, {len(got)} now")
    return False


def _upgrade(args: Any, kwargs: Any) -> tuple[Any, Any]:
    """Recorded step inputs with the neighbours' reports in today's form: a record made
    before the reports had flag fields holds them in their wire form (see :func:`_render`)."""
    from agents.events import Outcome, Report

    def new(r: Report) -> Report:
        if "held_source" in vars(r):
            return r
        outcome, cand = Outcome(r.outcome), r.candidate
        held = outcome is Outcome.ISOLATED and cand == r.sender and cand != 0
        relay = cand if outcome is Outcome.AMBIGUOUS else 0
        if held or relay:
            return Report(r.sender, r.tick, Outcome.WARMING, 0, r.ready, r.residuals,
                          held, relay)
        return Report(r.sender, r.tick, outcome, cand, r.ready, r.residuals)

    args, kwargs = list(args), dict(kwargs)
    if len(args) > 4:
        args[4] = {k: new(r) for k, r in args[4].items()}
    if "neighbour_reports" in kwargs:
        kwargs["neighbour_reports"] = {k: new(r) for k, r in kwargs["neighbour_reports"].items()}
    return tuple(args), kwargs


def check(path: str, decisions: bool = False) -> int:
    from agents.supervisor import Supervisor

    masked = _Masked() if decisions else None
    with open(path, "rb") as fh:
        runs = pickle.load(fh)
    ok = True
    total = 0
    spent = 0.0
    for run in runs:
        sc = scenario_of(run["name"])
        sups = {
            a: Supervisor(a, sc.swarm, sc.vehicle, sc.monitor, sc.rate_hz) for a in sc.swarm.ids
        }
        got = []
        want = []
        for agent, (args, kwargs), out in run["steps"]:
            args, kwargs = _upgrade(args, kwargs)
            t0 = time.perf_counter()
            res = sups[agent].step(*args, **kwargs)
            spent += time.perf_counter() - t0
            got.append(_render(res))
            want.append(out)
        total += len(got)
        same = _compare(_label(run), want, got, masked)
        ok &= same
        print(f"{'same' if same else 'DIFFERENT'}: {_label(run)} ({len(got)} steps)")
    print(f"{'OK' if ok else 'FAILED'}: {total} steps, {1e6 * spent / max(total, 1):.1f} us "
          "per step (fed from the record)")
    if masked is not None:
        print(f"decisions compared, statistics masked: largest relative change {masked.worst:.3g}")
    return 0 if ok else 1


def live(path: str, decisions: bool = False) -> int:
    with open(path, "rb") as fh:
        runs = pickle.load(fh)
    masked = _Masked() if decisions else None
    ok = True
    for run in runs:
        now = _run(run["name"], run["late"], keep_inputs=False, lag=run.get("lag"))
        same = _compare(_label(run), [s[2] for s in run["steps"]],
                        [s[2] for s in now["steps"]], masked)
        same &= now["events"] == run["events"]
        ok &= same
        print(f"{'same' if same else 'DIFFERENT'}: {_label(run)}")
    print("OK" if ok else "FAILED")
    if masked is not None:
        print(f"decisions compared, statistics masked: largest relative change {masked.worst:.3g}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("record", "check", "live"))
    ap.add_argument("file")
    ap.add_argument("--quick", action="store_true", help="record 3 cases only")
    ap.add_argument("--decisions", action="store_true",
                    help="compare all but the statistics' values (check, live)")
    args = ap.parse_args(argv)
    if args.mode == "record":
        return record(args.file, args.quick)
    if args.mode == "check":
        return check(args.file, args.decisions)
    return live(args.file, args.decisions)


if __name__ == "__main__":
    sys.exit(main())
