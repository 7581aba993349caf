"""Golden check of :meth:`agents.supervisor.Supervisor.step`: bit-identical outputs.

Records every supervisor step (inputs and the exact ``repr`` of its output, floats in
round-trip form) of in-process lockstep runs of the paper scenarios (node-attack,
comm-bias, comm-noise, removal, hexagon) and of the realtime-lag emulation (2 % late
deliveries, monitor lag 6, as ``tools/bench_misses.py``), and compares later code
against that record:

* ``record FILE``: run the scenarios, store inputs and outputs (pickle);
* ``check FILE``: feed the recorded inputs to fresh Supervisors (this is the pure
  function under test, independent of the runtime around it) and compare outputs;
* ``live FILE``: run the scenarios again end to end and compare outputs.

Usage: ``python -m tools.golden_supervisor record|check|live FILE [--quick]``
"""

from __future__ import annotations

import argparse
import copy
import pickle
import sys
import time
from typing import Any

CASES: tuple[tuple[str, float | None], ...] = (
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
)
"""(scenario, late-delivery rate or None for plain lockstep). ``name/variant``: a built-in
scenario changed as :data:`VARIANTS` says (other graphs and degrees, noise, 3 axes)."""
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "8-circulant-noisy": {
        "swarm": {"agents": 8, "graph": "circulant:1,2", "formation": "circle"},
        "vehicle": {"process_noise": 0.05, "sensor_noise_m": 0.01},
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


def _run(name: str, late_rate: float | None, keep_inputs: bool) -> dict[str, Any]:
    from agents.supervisor import Supervisor
    from bridge.runtime import REALTIME_MONITOR_LAG, run_swarm_inprocess
    from tools.launcher import attack_placement, late_table
    from tools.scenario import overrides

    sc = overrides(scenario_of(name), clock="lockstep")
    steps: list[tuple[int, Any, str]] = []
    original = Supervisor.step

    def wrapped(self: Supervisor, *args: Any, **kwargs: Any) -> Any:
        inputs = copy.deepcopy((args, kwargs)) if keep_inputs else None
        out = original(self, *args, **kwargs)
        steps.append((self.agent_id, inputs, repr(out)))
        return out

    kwargs: dict[str, Any] = {}
    if late_rate is not None:
        table = late_table(sc.swarm.agents, sc.ticks, late_rate, 0)

        def late(receiver: int, sender: int, tick: int) -> bool:
            return bool(table[receiver, sender, tick])

        kwargs = {"late": late, "monitor_lag": REALTIME_MONITOR_LAG}
    Supervisor.step = wrapped  # type: ignore[method-assign]
    try:
        summaries = run_swarm_inprocess(sc, attacks=attack_placement(sc), **kwargs)
    finally:
        Supervisor.step = original  # type: ignore[method-assign]
    events = sorted(
        repr((a, d)) for a, s in summaries.items() for key in ("decisions", "alarms")
        for d in s.get(key, [])
    )
    return {"name": name, "late": late_rate, "steps": steps, "events": events}


def _cases(quick: bool) -> tuple[tuple[str, float | None], ...]:
    return CASES[:2] + CASES[5:6] if quick else CASES


def record(path: str, quick: bool) -> int:
    runs = []
    for name, rate in _cases(quick):
        t0 = time.perf_counter()
        runs.append(_run(name, rate, keep_inputs=True))
        print(f"recorded {name} late={rate}: {len(runs[-1]['steps'])} steps "
              f"{time.perf_counter() - t0:.1f} s")
    with open(path, "wb") as fh:
        pickle.dump(runs, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return 0


def _compare(label: str, want: list[str], got: list[str]) -> bool:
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


def check(path: str) -> int:
    from agents.supervisor import Supervisor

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
            t0 = time.perf_counter()
            res = sups[agent].step(*args, **kwargs)
            spent += time.perf_counter() - t0
            got.append(repr(res))
            want.append(out)
        total += len(got)
        same = _compare(f"{run['name']} late={run['late']}", want, got)
        ok &= same
        print(f"{'same' if same else 'DIFFERENT'}: {run['name']} late={run['late']} "
              f"({len(got)} steps)")
    print(f"{'OK' if ok else 'FAILED'}: {total} steps, {1e6 * spent / max(total, 1):.1f} us "
          "per step (fed from the record)")
    return 0 if ok else 1


def live(path: str) -> int:
    with open(path, "rb") as fh:
        runs = pickle.load(fh)
    ok = True
    for run in runs:
        now = _run(run["name"], run["late"], keep_inputs=False)
        same = _compare(f"{run['name']} late={run['late']}", [s[2] for s in run["steps"]],
                        [s[2] for s in now["steps"]])
        same &= now["events"] == run["events"]
        ok &= same
        print(f"{'same' if same else 'DIFFERENT'}: {run['name']} late={run['late']}")
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("record", "check", "live"))
    ap.add_argument("file")
    ap.add_argument("--quick", action="store_true", help="record 3 cases only")
    args = ap.parse_args(argv)
    if args.mode == "record":
        return record(args.file, args.quick)
    if args.mode == "check":
        return check(args.file)
    return live(args.file)


if __name__ == "__main__":
    sys.exit(main())
