"""The design cross-checked with python-control (``mavguard check``), at design time only.

The agents design their monitors with numpy alone (:mod:`agents.model`'s ZOH,
:mod:`agents.stability`'s Fax–Murray blocks, :mod:`agents.uio`'s PBH test,
:mod:`agents.riccati`'s sequences), which keeps scipy and python-control off an agent's
start-up. :func:`cross_checks` recomputes each from the scenario's model by another
route, with python-control (imported here, when called):

* **discretisation**: ``control.c2d(..., "zoh")`` of the per-axis agent model against
  :func:`agents.model.axis_discrete`;
* **stability**: the poles of the whole formation's closed loop (continuous and at the
  rate, ``control.ss(...).poles()``), one consensus block left out, against the margin
  and spectral radius of the Fax–Murray blocks;
* **observability and UIO existence**: per (observer, suspect), the reduced filter the
  monitor runs (the suspect's block left out, :func:`agents.filters.prepare`): the rank of
  ``control.obsv`` and the modes of its unobservable subspace (detectable when all are
  inside the unit circle), against :func:`agents.filters.existence_report`;
* **Riccati**: the steady state of the correlated-noise predictor Riccati equation
  (``control.dare`` of the filter's matrices, cross term ``M``) against the innovation
  covariance the bank's sequence stopped at (:mod:`agents.riccati`): the sequence stops
  once S changes by less than ``COV_TOL`` per tick, so its S is at or above the steady
  state (the design is conservative) and close to it. The stabilising solution the DARE
  solvers need does not exist as such: with the cross term taken out, the measured nodes'
  integrators are modes on the unit circle that the process noise does not drive, so
  ``Q + eps I`` is solved, ``eps`` the first of :data:`DARE_EPS` (times Q's largest
  eigenvalue) the solver takes; the limit of the recursion is the solution as eps -> 0,
  a little below it (on the paper's hexagon eps = 1e-8 moves S by ~3e-4 relative).

Checks are made once per distinct filter problem (observers that share a design share
the check). The observability matrix of a large filter is too ill-conditioned for a
rank decision, so filters with more than :data:`OBSV_MAX_STATES` states are skipped.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.graph import Graph

FloatArray = NDArray[np.float64]

__all__ = ["cross_checks", "detectability"]

OBSV_MAX_STATES = 40
"""Reduced filters with more states are left out of the observability check."""
RANK_TOL = 1e-9
"""Relative singular-value tolerance of the observability rank."""
ABOVE_TOL = 1e-9
"""How far (relative) an eigenvalue of the design's S may fall below the DARE's."""
DARE_EPS = (1e-10, 1e-8, 1e-6)
"""Regularisations of Q tried in turn (relative to its largest eigenvalue; docstring)."""


def _dare(a: FloatArray, c: FloatArray, q: FloatArray, r: FloatArray,
          m: FloatArray) -> tuple[FloatArray | None, float]:
    """Steady state of the predictor Riccati equation with cross term ``m`` (``control.dare``
    of the dual problem) for the first ``eps`` of :data:`DARE_EPS` that solves; (None, 0)."""
    import control

    top = float(np.linalg.eigvalsh(q).max())
    for eps in DARE_EPS:
        try:
            x, _, _ = control.dare(a.T, c.T, q + eps * top * np.eye(q.shape[0]), r, S=m)
        except (np.linalg.LinAlgError, ValueError):
            continue
        return np.asarray(x, dtype=np.float64), eps
    return None, 0.0


def _discretisation(vehicle: VehicleConfig, rate_hz: float) -> dict[str, Any]:
    import control

    from agents.model import axis_continuous, axis_discrete

    a1, b1 = axis_continuous(vehicle)
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    sysd = control.c2d(control.ss(a1, b1, np.eye(2), np.zeros((2, 1))), 1.0 / rate_hz, "zoh")
    return {"ad_error": float(np.abs(np.asarray(sysd.A) - ad1).max()),
            "bd_error": float(np.abs(np.asarray(sysd.B) - bd1).max())}


def _without(poles: NDArray[Any], block: NDArray[Any]) -> NDArray[Any]:
    """``poles`` with the pole nearest to each of ``block`` taken out (one each)."""
    left = list(poles)
    for z in block:
        left.pop(int(np.argmin([abs(p - z) for p in left])))
    return np.array(left)


def _stability(graph: Graph, vehicle: VehicleConfig, rate_hz: float,
               margin: float, radius: float) -> dict[str, Any]:
    import control

    from agents.model import axis_continuous, axis_discrete

    a1, b1 = axis_continuous(vehicle)
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    k1 = np.array([[vehicle.k_pos, vehicle.k_vel]])
    ln = graph.normalized_laplacian()
    eye = np.eye(graph.size)
    n = 2 * graph.size

    def poles(a: FloatArray, dt: float | None) -> NDArray[np.complex128]:
        sys = control.ss(a, np.zeros((n, 1)), np.eye(n), np.zeros((n, 1)), dt)
        return np.asarray(sys.poles(), dtype=np.complex128)

    cont = _without(poles(np.kron(eye, a1) + np.kron(ln, b1 @ k1), None),
                    np.linalg.eigvals(a1))
    disc = _without(poles(np.kron(eye, ad1) + np.kron(ln, bd1 @ k1), 1.0 / rate_hz),
                    np.linalg.eigvals(ad1))
    whole_margin = float(-cont.real.max()) if cont.size else 0.0
    whole_radius = float(np.abs(disc).max()) if disc.size else 0.0
    return {"margin": whole_margin, "margin_error": abs(whole_margin - margin),
            "spectral_radius": whole_radius, "radius_error": abs(whole_radius - radius)}


def detectability(a: FloatArray, c: FloatArray) -> dict[str, Any]:
    """Observability rank of ``(a, c)`` (``control.obsv``) and the largest |z| of the modes
    of its unobservable subspace (0 when observable)."""
    import control

    nr = a.shape[0]
    obsv = np.asarray(control.obsv(a, c))
    u, sv, vt = np.linalg.svd(obsv)
    rank = int((sv > RANK_TOL * sv[0]).sum()) if sv.size else 0
    worst = 0.0
    if rank < nr:
        z = vt[rank:].T  # orthonormal basis of the unobservable (a-invariant) subspace
        worst = float(np.abs(np.linalg.eigvals(z.T @ a @ z)).max())
    return {"states": nr, "rank": rank, "observable": rank == nr,
            "unobservable_radius": worst, "detectable": worst < 1.0}


def _filters(graph: Graph, swarm: SwarmConfig, vehicle: VehicleConfig, monitor: MonitorConfig,
             rate_hz: float) -> list[dict[str, Any]]:
    from agents import filters as filt
    from agents.errors import DesignError
    from agents.formation import swarm_offsets
    from agents.monitor import design_bank
    from agents.noise import noise_model

    noise = noise_model(swarm, vehicle)
    offsets = swarm_offsets(swarm)
    out: list[dict[str, Any]] = []
    seen: set[int] = set()
    for i in graph.nodes:
        try:
            design = design_bank(i, graph, swarm, vehicle, monitor, rate_hz)
        except DesignError:
            continue  # the check's own report says why
        if id(design.filters) in seen:
            continue  # the same frame problem as an observer already checked
        seen.add(id(design.filters))
        exist = filt.existence_report(i, graph, vehicle, rate_hz, offsets)
        key = (i, graph, swarm.axes, noise, vehicle, monitor, rate_hz, filt.MAX_TABLE_BYTES)
        pb = filt.prepare(key, {j: j for j in graph.nodes})
        for f, k in enumerate(pb.suspects):
            entry: dict[str, Any] = {"observer": i, "suspect": k,
                                     "uio_exists": exist[k] is None}
            a, c = pb.a[f], pb.c[f]
            if a.shape[0] <= OBSV_MAX_STATES:
                entry.update(detectability(a, c))
                entry["agrees"] = entry["detectable"] == entry["uio_exists"]
            x, eps = _dare(a, c, pb.q[f], pb.r[f], pb.mx[f])
            if x is None:
                entry["dare"] = False
                out.append(entry)
                continue
            entry["dare"], entry["dare_eps"] = True, eps
            s_inf = (c @ x @ c.T + pb.r[f]) * noise.quant_var
            s_design = np.linalg.inv(design.filters.sinv_ss[design.order[f]])
            # the two in their own measurement orders: compare the spectra
            ev_inf = np.linalg.eigvalsh(0.5 * (s_inf + s_inf.T))
            ev_design = np.linalg.eigvalsh(0.5 * (s_design + s_design.T))
            entry["dare_rel_error"] = float(np.abs(ev_design - ev_inf).max() / ev_inf.max())
            entry["design_above_dare"] = bool((ev_design >= ev_inf * (1 - ABOVE_TOL)).all())
            out.append(entry)
    return out


def cross_checks(swarm: SwarmConfig, vehicle: VehicleConfig, monitor: MonitorConfig,
                 rate_hz: float) -> dict[str, Any]:
    """The python-control cross-checks of the design (module docstring), JSON-ready.

    Keys: ``control`` (its version), ``discretisation`` (``ad_error``, ``bd_error``: max
    abs differences), ``stability`` (the whole loop's ``margin`` and ``spectral_radius``
    and their differences from the Fax–Murray test), ``filters`` (per distinct (observer,
    suspect) filter: ``rank``, ``observable``, ``detectable``, ``agrees`` with the UIO
    existence test, ``dare`` (solved), ``dare_eps``, ``dare_rel_error`` (largest difference
    of the spectra of S over the largest eigenvalue), ``design_above_dare``) and ``warnings`` (a
    disagreement, in words). Stability and filters are left out (None, []) for a design
    the check already finds infeasible.
    """
    import control

    from agents.formation import swarm_graph
    from agents.graph import is_connected
    from agents.stability import fax_murray

    graph = swarm_graph(swarm)
    stab = fax_murray(graph, vehicle, rate_hz)
    feasible = stab.stable and is_connected(graph)
    out: dict[str, Any] = {
        "control": str(control.__version__),
        "discretisation": _discretisation(vehicle, rate_hz),
        "stability": (_stability(graph, vehicle, rate_hz, stab.margin, stab.spectral_radius)
                      if feasible else None),
        "filters": (_filters(graph, swarm, vehicle, monitor, rate_hz)
                    if feasible and monitor.enabled else []),
    }
    warnings = []
    for f in out["filters"]:
        pair = f"UAV-{f['observer']} / suspect UAV-{f['suspect']}"
        if not f.get("agrees", True):
            warnings.append(f"{pair}: python-control finds the filter "
                            f"{'' if f['detectable'] else 'not '}detectable, the UIO test "
                            f"{'a' if f['uio_exists'] else 'no'} UIO")
        if not f["dare"]:
            warnings.append(f"{pair}: control.dare found no steady state of the Riccati "
                            "equation")
        elif not f["design_above_dare"]:
            warnings.append(f"{pair}: the design's innovation covariance is below the "
                            "Riccati steady state (control.dare)")
    out["warnings"] = warnings
    return out
