"""Benchmark of the monitor bank: design time and per-tick step cost.

Usage: ``python -m tools.bench.monitor [--sizes 6 20 50] [--ticks 2000] [--threads 1]
[--design-only] [--removal]``

For each N and graph (cycle, circulant:1,2) it prints the bank design time at UAV-1
(median of a few designs), the bank step cost during the time-varying phase (gain table)
and in steady state (constant gain), and the end-to-end Supervisor step in both phases
(best of ``--repeat`` passes each). The inputs are the attack-free closed loop of the
swarm (float32-rounded states), one fresh input dict per tick as the runtime gives.
Targets (issue 2): N=6 design < 50 ms, step < 50 us; N=50 design < 5 s, step < 1 ms.
First it prints the design time per agent on the paper hexagon (every agent's start-up
cost: all 6 designs with the memo cleared, best of ``--repeat`` passes); ``--design-only``
stops there.
``--removal``: instead, for each N and graph, the redesign that a removal costs (UAV-N/2
removed): every remaining observer designs its own bank on the new graph at the same tick
(``agents.filters.REDESIGN_TABLE_BYTES``; a removal breaks the symmetry that shares the
start-up designs), one by one as the agents' supervisors do; printed: the CPU seconds of
all of them (what the swarm's hosts spend in that tick, together), the median and the
largest per observer, and the sequence length.
BLAS threads are pinned (``--threads``, default 1) before numpy is imported: the agents
run one process each, several per core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any


def _time_bank(design: Any, inputs: list[tuple[Any, ...]], lo: int, hi: int,
               repeat: int) -> float:
    """Bank.step over ticks [lo, hi) of a fresh bank, best of ``repeat``, us per step."""
    from agents.bank import Bank

    best = float("inf")
    for _ in range(repeat):
        bank = Bank(design)
        for t in range(lo):
            bank.step(*inputs[t][:3])
        t0 = time.perf_counter()
        for t in range(lo, hi):
            bank.step(*inputs[t][:3])
        best = min(best, (time.perf_counter() - t0) / max(hi - lo, 1))
    return 1e6 * best


def _time_supervisor(args: tuple[Any, ...], inputs: list[tuple[Any, ...]], lo: int, hi: int,
                     repeat: int) -> float:
    """Supervisor(*args).step over ticks [lo, hi), as :func:`_time_bank`."""
    from agents.supervisor import Supervisor

    best = float("inf")
    for _ in range(repeat):
        sup = Supervisor(*args)
        for t in range(lo):
            sup.step(t, *inputs[t])
        t0 = time.perf_counter()
        for t in range(lo, hi):
            sup.step(t, *inputs[t])
        best = min(best, (time.perf_counter() - t0) / max(hi - lo, 1))
    return 1e6 * best


def _removal(sizes: list[int], graphs: list[str]) -> int:
    """``--removal``: the swarm's redesign after one removal (module docstring)."""
    import numpy as np

    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.filters import REDESIGN_TABLE_BYTES
    from agents.formation import swarm_graph
    from agents.monitor import design_bank

    rate, vehicle, monitor = 50.0, VehicleConfig(), MonitorConfig()
    print(f"{'N':>3} {'graph':<14} {'removed':>7} {'observers':>9} {'all cpu s':>9} "
          f"{'median s':>8} {'max s':>7} {'seq ticks':>9}")
    for n in sizes:
        for spec in graphs:
            swarm = SwarmConfig(agents=n, graph_name=spec,
                                formation_name="hexagon" if n == 6 else "circle")
            removed = max(1, n // 2)
            graph = swarm_graph(swarm).without(removed)
            design_bank.cache_clear()
            times, ticks = [], 0
            for agent in graph.nodes:
                t0 = time.process_time()
                design = design_bank(agent, graph, swarm, vehicle, monitor, rate,
                                     table_bytes=REDESIGN_TABLE_BYTES)
                times.append(time.process_time() - t0)
                ticks = max(ticks, design.sequence_ticks)
            design_bank.cache_clear()
            print(f"{n:>3} {spec:<14} {removed:>7} {len(times):>9} {sum(times):>9.2f} "
                  f"{float(np.median(times)):>8.3f} {max(times):>7.3f} {ticks:>9}")
            sys.stdout.flush()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 20, 50])
    ap.add_argument("--graphs", nargs="+", default=["cycle", "circulant:1,2"])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--designs", type=int, default=3, help="designs per case (median)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3, help="passes per figure (best)")
    ap.add_argument("--design-only", action="store_true",
                    help="only the paper hexagon's design time per agent")
    ap.add_argument("--removal", action="store_true",
                    help="the redesign of every observer after one removal")
    args = ap.parse_args(argv)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    if args.removal:
        return _removal(args.sizes, args.graphs)

    import numpy as np

    from agents.bank import Bank
    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.formation import swarm_graph
    from agents.model import axis_model, initial_states
    from agents.monitor import design_bank

    rate = 50.0
    vehicle, monitor = VehicleConfig(), MonitorConfig()
    print(f"BLAS threads {args.threads}, rate {rate:g} Hz, {args.ticks} ticks per step figure")
    hexagon = SwarmConfig()
    hex_graph = swarm_graph(hexagon)
    best = float("inf")
    for _ in range(max(args.repeat, 1)):
        t0 = time.perf_counter()
        for agent in hexagon.ids:
            design_bank.cache_clear()
            design_bank(agent, hex_graph, hexagon, vehicle, monitor, rate)
        best = min(best, time.perf_counter() - t0)
    design_bank.cache_clear()
    print(f"paper hexagon: {1e3 * best / hexagon.agents:.2f} ms per agent's design "
          f"({hexagon.agents} designs {1e3 * best:.1f} ms, best of {max(args.repeat, 1)})")
    if args.design_only:
        return 0
    header = (
        f"{'N':>3} {'graph':<14} {'deg':>3} {'design ms':>10} {'seq ticks':>9} "
        f"{'warm-up':>7} {'step tv us':>10} {'step ss us':>10} {'sup tv us':>10} "
        f"{'sup ss us':>10}"
    )
    print(header)
    for n in args.sizes:
        for spec in args.graphs:
            formation = "hexagon" if n == 6 else "circle"
            swarm = SwarmConfig(agents=n, graph_name=spec, formation_name=formation)
            graph = swarm_graph(swarm)
            times = []
            for _ in range(args.designs):
                design_bank.cache_clear()  # memoised: time the design, not the cache
                t0 = time.perf_counter()
                design = design_bank(1, graph, swarm, vehicle, monitor, rate)
                times.append(time.perf_counter() - t0)
            design_ms = 1e3 * float(np.median(times))
            # attack-free trajectory of the whole swarm, per agent (n,) float32-rounded
            model = axis_model(graph, vehicle, rate, design.offsets)
            x0 = initial_states(swarm, 1)  # (N, 2 axes)
            xa = np.stack([x0[:, 2 * a : 2 * a + 2].reshape(-1) for a in range(2)], axis=1)
            total = design.sequence_ticks + args.ticks + 1
            traj = np.empty((total, n, 4))
            for t in range(total):
                traj[t] = xa.reshape(n, 2, 2).transpose(0, 2, 1).reshape(n, 4)
                xa = model.phi @ xa + model.w
            traj = traj.astype(np.float32).astype(np.float64)
            nbrs = graph.neighbours(1)
            fresh = {j: True for j in nbrs}
            # per tick: own state, neighbour states, fresh, reports, accusations
            inputs: list[tuple[Any, ...]] = [
                (traj[t, 0], {j: traj[t, j - 1] for j in nbrs}, dict(fresh), {}, [])
                for t in range(total)
            ]
            t_len = design.sequence_ticks

            tv_us = _time_bank(design, inputs, 0, t_len, args.repeat)
            ss_us = _time_bank(design, inputs, t_len, total, args.repeat)
            bank = Bank(design)
            worst = 0.0
            for t in range(total):
                stats = bank.step(*inputs[t][:3])
                if t >= t_len:
                    worst = max(worst, float(np.nanmax(stats / design.thresholds)))
            sup = (1, swarm, vehicle, monitor, rate)
            sup_tv = _time_supervisor(sup, inputs, design.warmup_ticks, t_len, args.repeat)
            sup_ss = _time_supervisor(sup, inputs, t_len, total, args.repeat)
            print(
                f"{n:>3} {spec:<14} {len(nbrs):>3} {design_ms:>10.1f} {t_len:>9} "
                f"{design.warmup_ticks:>7} {tv_us:>10.1f} {ss_us:>10.1f} {sup_tv:>10.1f} "
                f"{sup_ss:>10.1f}   (max statistic/threshold {worst:.2g})"
            )
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
