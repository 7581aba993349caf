"""The filters of one bank, designed in one frame: a Kalman-form UIO per suspect.

(docs/design.md. :mod:`agents.monitor` picks the frame and shares the result between
observers; :mod:`agents.riccati` runs the sequences; :mod:`agents.bank` runs the filters.)

Model (exact, per axis, node order of the graph): every agent's believed state is
``xb = x + v`` (``v``: sensor noise + float32 rounding, :mod:`agents.noise`) and is used
for its own control and as its broadcast, so::

    x[t+1] = Phi x[t] + w + G v[t] + Bd a[t]        (G = (D^-1 L) (x) Bd1 K1)

UIO decoupled from the whole block of suspect k at observer i: the state is
``x_r`` = all nodes but k; since every neighbour of k uses the *received* ``y_k``::

    x_r[t+1] = Phi_rr x_r + Phi_rk y_k + w_r + G_rr v_r + Bd a_r     (exact, any y_k)
    y_m[t]   = C x_r[t] + C v_r[t]        (m = i and its other neighbours)

Process and measurement noise are correlated (``M = G_rr R_v C^T``), so the filter is
the correlated-noise Kalman predictor::

    e = y_m - C x_hat,  S = C P C^T + R_m,  K = (A P C^T + M) S^-1
    x_hat <- A x_hat + Phi_rk y_k + w_r + K e
    P <- (A - K C) P (A - K C)^T + Q + K R_m K^T - M K^T - K M^T      (Joseph form)

The gain sequence from the start-up prior (measured nodes initialised from their first
measurement, a large prior on the nodes i does not measure) is precomputed at design
time until it converges; covariances are kept in units of the float32 rounding
variance. The test statistic per suspect is ``e' S^-1 e`` summed over the axes,
chi-square with ``dof = 2 m axes``; threshold ``chi2.ppf(1 - false_alarm_probability)``.

Missing data (``fresh=False`` for a node a filter uses): that filter predicts only,
skips its test and re-initialises (measured nodes from measurements, current estimates
with the start-up prior elsewhere) at the next tick where its data are all fresh.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents import riccati
from agents.chi2 import inverse_survival
from agents.config import MonitorConfig, VehicleConfig
from agents.emulator import GustModel, gust_model
from agents.errors import DesignError
from agents.graph import Graph
from agents.model import AxisModel, axis_model
from agents.noise import NoiseModel
from agents.sequential import (
    UNDECIDED_FRACTION,
    sequential_threshold,
    swarm_statistics,
    window_ticks,
)
from agents.uio import check_existence

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

READY_STD_FACTOR = 2.0
"""Ready when every innovation std is within this factor of its steady-state value."""
MAX_SEQUENCE_S = 20.0
"""Longest precomputed gain sequence, seconds of scenario time."""
MAX_TABLE_BYTES = 64 * 2**20
"""Largest gain table of a design at start-up (bounds its sequence: N = 100, F = 4: 1,260
ticks, so the 1,000 of ``MAX_SEQUENCE_S`` at 50 Hz, 51 MB)."""
REDESIGN_TABLE_BYTES = 8 * 2**20
"""Largest gain table of a design after a removal. A removal breaks the graph's symmetry, so
every remaining observer designs its own bank at the same tick (no sharing): at N = 100 a
full 1,000-tick sequence costs ~2-3 s per observer and 51 MB each (99 observers in one
process: minutes of CPU, 5 GB). 8 MB keeps ~160 ticks there (3 s of sequence, ~0.4 s per
design); the gain is then held from that tick, which is conservative (the innovation
covariance keeps decreasing, ``agents.riccati.COV_TOL``) and costs sensitivity only on the
slow formation mode (N = 100: its innovation variance held 1.45x above the 20 s value,
other directions within 1 %). Small swarms never reach the bound (the paper's hexagon
after a removal: 357 ticks of 900 B)."""
COMMON_MODE_STEP_STD = 1.0
"""Std of the per-tick step of the common-mode acceleration state, m/s^2 (a random walk
with steps this large is, at the filters' scale, an unknown input re-estimated every tick:
the residuals are decoupled from any common-mode acceleration sequence up to a few m/s^2).
Its prior std at start-up is the same."""
GERSHGORIN_MARGIN = 1e-9
"""Relative margin of the warm-up's eigenvalue bound (rounding is ~1e-15)."""


@dataclass(frozen=True)
class _FilterHead:
    """What a bank's filters and their unsolved problem (:class:`FilterProblem`) share. Node ids and
    rows are those of the frame the filters were designed in (:func:`observer_frame`)."""

    observer: int
    graph: Graph
    suspects: tuple[int, ...]
    measured: tuple[tuple[int, ...], ...]
    axes: int
    dof: int
    thresholds: FloatArray
    undecided_chi2: float
    seq_threshold: float
    seq_window: int
    seq_shift: float
    seq_ratio: float
    extra_states: int
    meas_rows: IntArray
    input_rows: IntArray
    noise: NoiseModel
    phi: FloatArray
    bd1: FloatArray


@dataclass(frozen=True, eq=False)
class FilterDesign(_FilterHead):
    """The filters of a bank, designed in the observer's frame: what every observer whose
    neighbourhood the same graph automorphism maps onto this one shares (by reference).
    F suspects, N nodes, m measured nodes; ids, rows and filter order are the frame's.

    Attributes
    ----------
    observer : int  the observer in the frame (1 in a rotated frame).
    graph : Graph  the graph in the frame.
    suspects : tuple[int, ...]  the observer's neighbours, one filter each (frame order).
    measured : tuple[tuple[int, ...], ...]  per filter: observer then its other neighbours.
    dof : int  chi-square degrees of freedom of every test (2 m axes).
    thresholds : (F,)
    undecided_chi2 : float  a one-shot statistic at or above this (and below its threshold)
        is undecided: the chi-square quantile at ``p ** UNDECIDED_FRACTION``
        (:data:`agents.sequential.UNDECIDED_FRACTION`; ``inf``: sequential test off).
    seq_threshold : float  level ``h`` of the sequential test (:mod:`agents.sequential`;
        ``inf``: off), for the whole swarm's filters of this graph at the stated rate.
    seq_window : int  its longest summed run, ticks. seq_shift : float  its mixture's shift.
    seq_ratio : float  the variance ratio of its variance CUSUMs.
    extra_states : int  states after the 2N node rows (1: the common-mode acceleration,
        :func:`common_mode_on`; 0: none); ``phi`` and the gain tables have 2N + this rows.
    meas_rows : (F, 2m) rows of the measured nodes in the per-axis global state.
    input_rows : (F, 2) rows of the suspect.
    noise : NoiseModel
    phi : (2N, 2N) per-axis closed loop ``I (x) Ad1 + (D^-1 L) (x) Bd1 K1``; bd1 : (2, 1).
    gain_table : (T, F, 2N, 2m) time-varying predictor gains (zero rows at the suspect).
    sinv_table : (T, F, 2m, 2m) inverse innovation covariances (physical units).
    whiten_table : (T, F, 2m, 2m) ``W`` with ``W' W = S^-1`` (``W = L^-1``, ``S = L L'``):
        ``W e`` is the whitened innovation.
    gain_ss, sinv_ss, whiten_ss : steady state.
    warmup_ticks : int  ticks from the start (incl. the initialisation tick) to ready.
    converged : bool  the sequence reached ``COV_TOL`` within ``MAX_SEQUENCE_S``.
    """

    gain_table: FloatArray
    sinv_table: FloatArray
    whiten_table: FloatArray
    gain_ss: FloatArray
    sinv_ss: FloatArray
    whiten_ss: FloatArray
    warmup_ticks: int
    converged: bool
    sequence_ticks: int

    def __post_init__(self) -> None:
        # shared by every bank of the same frame problem: nobody may write into it
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value.setflags(write=False)


def node_rows(graph: Graph, nodes: tuple[int, ...]) -> IntArray:
    """Rows ``[2 j, 2 j + 1]`` (p, v) of each node, in ``nodes`` order, in the per-axis state
    of ``graph`` (node order ``graph.nodes``)."""
    idx = [graph.index(j) for j in nodes]
    return np.array([r for j in idx for r in (2 * j, 2 * j + 1)], dtype=np.intp)


def existence_report(
    observer: int, graph: Graph, vehicle: VehicleConfig, rate_hz: float, offsets: FloatArray,
    model: AxisModel | None = None,
) -> dict[int, str | None]:
    """Chen–Patton existence per suspect: ``None`` when a UIO exists, else the reason.

    ``model`` is the per-axis model of these arguments when the caller already built it.
    """
    if model is None:
        model = axis_model(graph, vehicle, rate_hz, offsets)
    out: dict[int, str | None] = {}
    for k in graph.neighbours(observer):
        meas = (observer,) + tuple(j for j in graph.neighbours(observer) if j != k)
        c = np.zeros((2 * (len(meas) + 1), 2 * graph.size))
        rows = np.concatenate([node_rows(graph, meas), node_rows(graph, (k,))])
        c[np.arange(rows.size), rows] = 1.0
        e = np.zeros((2 * graph.size, 2))
        e[node_rows(graph, (k,)), [0, 1]] = 1.0
        try:
            check_existence(model.phi, c, e)
            out[k] = None
        except DesignError as exc:
            out[k] = str(exc)
    return out


@functools.lru_cache(maxsize=64)
def _chi2_threshold(dof: int, false_alarm_probability: float) -> float:
    """:func:`agents.chi2.inverse_survival` (~0.3 ms), once per setting and process."""
    return inverse_survival(dof, false_alarm_probability)


BATCH_MAX_STATES = riccati.STRUCTURED_MIN_STATES
""":func:`agents.monitor.design_banks` runs the sequences of reduced filters up to this size
as one batch (their numpy calls cost mostly their overhead); larger ones one at a time."""

FilterKey = tuple[int, Graph, int, NoiseModel, VehicleConfig, MonitorConfig, float, int]
"""(observer, graph, axes, noise, vehicle, monitor, rate_hz, table_bytes) in the frame: a
frame problem."""


@dataclass(frozen=True)
class FilterProblem(_FilterHead):
    """One bank's design before its Riccati sequence (the inputs of :func:`_finish`).
    F suspects, nr = 2N - 2 reduced states, nm = 2m measured rows."""

    reduced_rows: tuple[IntArray, ...]
    a: FloatArray  # (F, nr, nr)
    c: FloatArray  # (F, nm, nr)
    q: FloatArray  # (F, nr, nr)
    r: FloatArray  # (F, nm, nm)
    mx: FloatArray  # (F, nr, nm)
    p1: FloatArray  # (F, nr, nr)
    max_ticks: int
    structure: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None
    whitened_stop: bool = False
    """The sequence's stopping test in S's own metric (``agents.riccati.batch``,
    ``whitened``): set by :func:`_with_common_mode` (and :func:`_with_gusts`)."""

    @property
    def batch_key(self) -> tuple[Any, ...]:
        """Designs with equal keys can share one :func:`agents.riccati.batch`: the
        same shapes, the same length limit and the same shortcuts (selection products,
        diagonal R)."""
        c, r, mx = self.c, self.r, self.mx
        pos = c.argmax(axis=2)
        gather = bool(np.array_equal(c, np.eye(c.shape[2])[pos])) and not any(
            bool(np.any((x == 0.0) & np.signbit(x))) for x in (r, mx))
        r_diag = np.einsum("fii->fi", r)[:, :, None]
        diagonal = gather and bool(np.array_equal(r, r_diag * np.eye(r.shape[1])))
        return (self.a.shape, self.c.shape, self.max_ticks, gather, diagonal,
                self.whitened_stop)


def common_mode_on(monitor: MonitorConfig, vehicle: VehicleConfig) -> bool:
    """:attr:`agents.config.MonitorConfig.common_mode`, None resolved: on when the
    scenario declares wind or gusts."""
    if monitor.common_mode is not None:
        return monitor.common_mode
    env = vehicle.environment
    return any(v != 0.0 for v in env.wind_accel) or env.gust_std > 0.0


def _with_common_mode(
    pb: FilterProblem, model_bd1: FloatArray, q_unit: float,
) -> FilterProblem:
    """``pb`` with one more state per filter: a common-mode acceleration ``d`` on every
    node (``x_j[t+1] += Bd1 d``, the suspect's rows included: they are its input), a random
    walk with steps of std :data:`COMMON_MODE_STEP_STD`, not measured."""
    nr = pb.a.shape[1]
    var = COMMON_MODE_STEP_STD**2 / q_unit
    col = np.tile(model_bd1[:, 0], nr // 2)
    m = _padded(pb, 1, 1)
    a, q, p1, phi = m["a"], m["q"], m["p1"], m["phi"]
    a[:, :nr, nr] = col
    a[:, nr, nr] = 1.0
    q[:, nr, nr] = var
    # start-up: d ~ N(0, var) independent of the node errors, then one prediction
    p1[:, :nr, :nr] += var * col[:, None] * col[None, :]
    p1[:, :nr, nr] = p1[:, nr, :nr] = var * col
    p1[:, nr, nr] = 2.0 * var
    full = pb.phi.shape[0]
    phi[:full, full] = np.tile(model_bd1[:, 0], full // 2)
    phi[full, full] = 1.0
    rows = tuple(np.append(r, full) for r in pb.reduced_rows)
    return dataclasses.replace(pb, a=a, c=m["c"], q=q, mx=m["mx"], p1=p1, phi=phi,
                               reduced_rows=rows, extra_states=1, structure=None,
                               whitened_stop=True)


def _padded(pb: FilterProblem, extra: int, extra_full: int) -> dict[str, FloatArray]:
    """``pb``'s ``a, c, q, mx, p1`` with ``extra`` states after each filter's rows and its
    ``phi`` with ``extra_full`` after the full model's, all zero, the old blocks in place:
    what an augmentation (:func:`_with_common_mode`, :func:`_with_gusts`) fills in."""
    nf, nr, _ = pb.a.shape
    nm = pb.c.shape[1]
    n = nr + extra
    out: dict[str, FloatArray] = {}
    for name in ("a", "q", "p1"):
        out[name] = np.zeros((nf, n, n))
        out[name][:, :nr, :nr] = getattr(pb, name)
    out["c"] = np.zeros((nf, nm, n))
    out["c"][:, :, :nr] = pb.c
    out["mx"] = np.zeros((nf, n, nm))
    out["mx"][:, :nr] = pb.mx
    full = pb.phi.shape[0]
    out["phi"] = np.zeros((full + extra_full, full + extra_full))
    out["phi"][:full, :full] = pb.phi
    return out


def gusts_on(vehicle: VehicleConfig) -> bool:
    """The scenario declares gusts (``[environment] gust_std``): the filters then model
    them exactly, one Gauss-Markov state per node (:func:`_with_gusts`)."""
    return vehicle.environment.gust_std > 0.0


def _with_gusts(pb: FilterProblem, gm: GustModel, q_unit: float) -> FilterProblem:
    """``pb`` with one more state per node: its gust, the first-order Gauss-Markov
    acceleration the emulator flies (:func:`agents.emulator.gust_model`, the exact
    discretisation of each axis's ``[p, v, g]`` block: ``[p, v] += gust_to_state g``,
    ``g <- decay g``, the tick's noise ``covariance`` over all three), not measured.

    In place of the white bound of the gusts' spectrum (:func:`agents.noise.gust_accel_var`,
    28 times the process noise's std at 0.1 m/s^2, 2 s, 50 Hz), which hid a node attack
    in the gusts: modelled, a gust changes by 0.014 m/s^2 a tick at that level, and a step
    of the acceleration stands out of it as in calm air. The filter's suspect is its input
    (no gust state); the full model (``phi``) has one per node, after the others.

    The sequence stops in S's own metric (:attr:`FilterProblem.whitened_stop`): beside
    the common-mode state's velocities, (0.02 m/s)^2, the differential velocities the
    gust states leave are ~400 times smaller, and the test relative to S's largest entry
    held the gain of tick 51 (8/circulant:1,2), before the gusts had settled: a bias of
    0.02 m then went into the biased node's estimate and gust state (docs/detection.md,
    "The weak bias in gusts")."""
    nr = pb.a.shape[1]
    full = pb.phi.shape[0]
    n_nodes = pb.graph.size
    node_rows = [rows[rows < 2 * n_nodes] for rows in pb.reduced_rows]
    ng = len(node_rows[0]) // 2  # nodes of each filter (the suspect's are its input)
    cov = gm.covariance / q_unit
    to_state = gm.gust_to_state
    var = gm.stationary_var / q_unit
    m = _padded(pb, ng, n_nodes)
    a, q, p1, phi = m["a"], m["q"], m["p1"], m["phi"]
    for i in range(ng):
        pv, g = slice(2 * i, 2 * i + 2), nr + i
        a[:, pv, g] = to_state
        a[:, g, g] = gm.decay
        q[:, pv, pv] += cov[:2, :2]
        q[:, pv, g] = q[:, g, pv] = cov[:2, 2]
        q[:, g, g] = cov[2, 2]
        # start-up: the gust from its stationary law, independent of the node errors,
        # then one prediction
        p1[:, pv, pv] += var * np.outer(to_state, to_state) + cov[:2, :2]
        p1[:, pv, g] = p1[:, g, pv] = var * gm.decay * to_state + cov[:2, 2]
        p1[:, g, g] = var * gm.decay**2 + cov[2, 2]
    for p in range(n_nodes):
        phi[2 * p:2 * p + 2, full + p] = to_state
        phi[full + p, full + p] = gm.decay
    rows = tuple(np.append(r, full + nr_[0::2] // 2)
                 for r, nr_ in zip(pb.reduced_rows, node_rows, strict=True))
    return dataclasses.replace(pb, a=a, c=m["c"], q=q, mx=m["mx"], p1=p1, phi=phi,
                               reduced_rows=rows, extra_states=pb.extra_states + n_nodes,
                               structure=None, whitened_stop=True)


def prepare(key: FilterKey, names: Mapping[int, int],
            prior: Sequence[FloatArray] | None = None, whole: bool = False) -> FilterProblem:
    """Everything of the frame problem's design but the Riccati sequence; raises
    :class:`DesignError` naming the observer and suspect by ``names`` (frame id -> id).

    ``prior`` (per filter, frame order: (nr, nr) over its reduced node rows, physical units)
    replaces the start-up prior of the nodes the filter does not measure (a design from a
    given prior, :mod:`agents.rewarm`); the measured nodes start from their measurement as
    always, independent of the rest. With ``whole``, ``prior`` is the error covariance of
    the first prediction itself, on every reduced node row (an estimate handed over whole,
    measured nodes included: :func:`agents.rewarm.seeded_prior`)."""
    observer, graph, axes, noise, vehicle, monitor, rate_hz, table_bytes = key
    offsets = np.zeros((max(graph.nodes), axes))  # they enter only w, which is the bank's
    model = axis_model(graph, vehicle, rate_hz, offsets)
    suspects = graph.neighbours(observer)
    n_nodes = graph.size
    nf = len(suspects)
    for k, reason in existence_report(observer, graph, vehicle, rate_hz, offsets,
                                      model).items():
        if reason is not None:
            raise DesignError(
                f"UIO at UAV-{names[observer]} for suspect UAV-{names[k]}: {reason}")
    measured = tuple((observer,) + tuple(j for j in suspects if j != k) for k in suspects)
    n_meas = len(suspects)  # observer + (deg - 1) others
    dof = 2 * n_meas * axes
    pfa = monitor.false_alarm_probability
    threshold = _chi2_threshold(dof, pfa) if nf else 0.0
    thresholds = np.full(nf, threshold)
    seq_threshold = undecided_chi2 = math.inf
    if monitor.sequential:
        undecided_chi2 = _chi2_threshold(dof, pfa**UNDECIDED_FRACTION) if nf else math.inf
        # every filter of the swarm on this graph: one per (observer, neighbour) pair
        # ... each with the mixture and one variance CUSUM per component
        stats = swarm_statistics((graph.degree(j) for j in graph.nodes), axes)
        seq_threshold = sequential_threshold(stats, rate_hz, monitor.false_alarms_per_hour)
    full = 2 * n_nodes
    nr = full - 2
    q_unit = noise.quant_var
    rv_node = np.array([noise.pos_var, noise.vel_var]) / q_unit
    bdbt = (model.bd1 @ model.bd1.T) * noise.accel_var / q_unit
    meas_rows = np.zeros((nf, 2 * n_meas), dtype=np.intp)
    input_rows = np.zeros((nf, 2), dtype=np.intp)
    a = np.zeros((nf, nr, nr))
    c = np.zeros((nf, 2 * n_meas, nr))
    q = np.zeros((nf, nr, nr))
    r = np.zeros((nf, 2 * n_meas, 2 * n_meas))
    mx = np.zeros((nf, nr, 2 * n_meas))
    p1 = np.zeros((nf, nr, nr))
    reduced_rows = []
    rv = np.tile(rv_node, nr // 2)
    prior_diag = np.tile(np.array([noise.prior_pos_var, noise.prior_vel_var]) / q_unit, nr // 2)
    for f, k in enumerate(suspects):
        krows = node_rows(graph, (k,))
        rrows = np.delete(np.arange(full), krows)  # (np.setdiff1d would import numpy.ma)
        reduced_rows.append(rrows)
        input_rows[f] = krows
        mrows = node_rows(graph, measured[f])
        meas_rows[f] = mrows
        pos_in_r = np.searchsorted(rrows, mrows)
        a[f] = model.phi[np.ix_(rrows, rrows)]
        g = model.coupling[np.ix_(rrows, rrows)]
        cf = np.zeros((2 * n_meas, nr))
        cf[np.arange(2 * n_meas), pos_in_r] = 1.0
        c[f] = cf
        q[f] = (g * rv) @ g.T + np.kron(np.eye(nr // 2), bdbt)
        r[f] = (cf * rv) @ cf.T
        mx[f] = (g * rv) @ cf.T
        if prior is not None and whole:
            p1[f] = np.array(prior[f], dtype=float) / q_unit
            continue
        # start-up: measured nodes from their first measurement (error -v_m), the others
        # with the large prior; then one prediction with the exact cross term.
        if prior is None:
            p0 = np.diag(prior_diag)
        else:  # the given prior, the measured rows re-initialised from their data
            p0 = np.array(prior[f], dtype=float) / q_unit
            p0[pos_in_r, :] = 0.0
            p0[:, pos_in_r] = 0.0
        p0[np.ix_(pos_in_r, pos_in_r)] = r[f]
        x_cross = -(cf.T @ cf) @ (rv[:, None] * g.T)  # E[e0 nu0^T]
        p1[f] = a[f] @ p0 @ a[f].T + q[f] + a[f] @ x_cross + x_cross.T @ a[f].T
    per_tick = nf * (full * 2 * n_meas + (2 * n_meas) ** 2) * 8
    max_ticks = int(min(MAX_SEQUENCE_S * rate_hz, max(1, table_bytes // max(per_tick, 1))))
    structure = None
    if nf:
        ln = graph.normalized_laplacian()
        ln_rr = np.array(
            [np.delete(np.delete(ln, graph.index(k), 0), graph.index(k), 1) for k in suspects]
        )
        structure = (model.ad1, model.bd1[:, 0], model.k1[0], ln_rr)
    pb = FilterProblem(
        observer=observer, graph=graph, suspects=suspects, measured=measured, axes=axes,
        dof=dof, thresholds=thresholds, undecided_chi2=undecided_chi2,
        seq_threshold=seq_threshold,
        seq_window=window_ticks(monitor.sequential_window_s, rate_hz),
        seq_shift=monitor.sequential_shift, seq_ratio=monitor.sequential_variance_ratio,
        extra_states=0, meas_rows=meas_rows, input_rows=input_rows,
        noise=noise, phi=model.phi, bd1=model.bd1, reduced_rows=tuple(reduced_rows), a=a,
        c=c, q=q, r=r, mx=mx, p1=p1, max_ticks=max_ticks, structure=structure,
    )
    if nf and common_mode_on(monitor, vehicle):
        pb = _with_common_mode(pb, model.bd1, q_unit)
    if nf and gusts_on(vehicle):
        pb = _with_gusts(pb, gust_model(vehicle, vehicle.environment, rate_hz), q_unit)
    return pb


def solve(pb: FilterProblem) -> FilterDesign:
    """The design of one problem: its Riccati sequence, then :func:`_finish`."""
    if pb.suspects:
        gains, covs, sinvs, converged = riccati.sequence(
            pb.a, pb.c, pb.q, pb.r, pb.mx, pb.p1, pb.max_ticks, pb.structure,
            pb.whitened_stop)
    else:
        nm = pb.c.shape[1]
        gains = np.zeros((0, 0, pb.a.shape[1], nm))
        covs = sinvs = np.zeros((0, 0, nm, nm))
        converged = True
    return _finish(pb, gains, covs, sinvs, converged)


LYAPUNOV_DOUBLINGS = 64
"""Most doublings of :func:`held_gain_error` (2^64 ticks: far past any filter pole)."""


def held_gain_error(pb: FilterProblem, gains: FloatArray) -> FloatArray:
    """(F, nr, nr) the prediction error covariance, physical units, that the filters of
    ``pb`` settle to with the gains ``gains`` (F, nr, 2m) held: the fixed point of
    ``P = (A - K C) P (A - K C)^T + Q + K R K^T - M K^T - K M^T``, summed by doubling
    (``P <- P + F^n P F^nT``, ``F^2n = F^n F^n``) until ``F^n`` vanishes. With the held gain
    of a sequence that stopped at ``agents.riccati.COV_TOL``, a warm filter's error is at
    most this plus the slow tail (the Lyapunov map is monotone)."""
    acl = pb.a - gains @ pb.c
    kt = np.swapaxes(gains, 1, 2)
    w = pb.q + gains @ pb.r @ kt - pb.mx @ kt - gains @ np.swapaxes(pb.mx, 1, 2)
    p = 0.5 * (w + np.swapaxes(w, 1, 2))
    power = acl
    for _ in range(LYAPUNOV_DOUBLINGS):
        p = p + power @ p @ np.swapaxes(power, 1, 2)
        power = power @ power
        if not np.abs(power).max() > 1e-15:  # (NaN stops too)
            break
    return 0.5 * (p + np.swapaxes(p, 1, 2)) * pb.noise.quant_var


def sequence_error(pb: FilterProblem, ticks: IntArray) -> FloatArray:
    """(F, nr, nr) the prediction error covariance, physical units, of each filter of
    ``pb`` at position ``ticks[f]`` of its gain sequence (``P_0 = p1``): the recursion of
    :func:`agents.riccati.batch` written plainly (its numbers up to rounding), run to the
    largest position, for the filters with ``ticks[f] >= 0`` only (the others: zeros)."""
    sel = np.flatnonzero(ticks >= 0)
    a, c, q, r, mx = pb.a[sel], pb.c[sel], pb.q[sel], pb.r[sel], pb.mx[sel]
    ct, mt = np.swapaxes(c, 1, 2), np.swapaxes(mx, 1, 2)
    p = pb.p1[sel].copy()
    out = np.zeros_like(pb.p1)
    at = ticks[sel]
    for t in range(int(ticks.max(initial=0)) + 1):
        for i in np.flatnonzero(at == t):
            out[sel[i]] = p[i]
        pct = p @ ct
        k = (a @ pct + mx) @ np.linalg.inv(c @ pct + r)
        kt = np.swapaxes(k, 1, 2)
        acl = a - k @ c
        p = acl @ p @ np.swapaxes(acl, 1, 2) + q + k @ (r @ kt - mt) - mx @ kt
        p = 0.5 * (p + np.swapaxes(p, 1, 2))
    return out * pb.noise.quant_var


def _runs(rows: IntArray) -> list[tuple[int, int, int]]:
    """``(lo, hi, at)`` per run of consecutive values in ``rows``: ``rows[at : at + hi - lo]``
    is ``range(lo, hi)`` (fancy indexing by ``rows`` as slice copies)."""
    out: list[tuple[int, int, int]] = []
    values = rows.tolist()
    start = 0
    for i in range(1, len(values) + 1):
        if i == len(values) or values[i] != values[i - 1] + 1:
            out.append((values[start], values[i - 1] + 1, start))
            start = i
    return out


def _finish(pb: FilterProblem, gains: FloatArray, covs: FloatArray, sinvs: FloatArray,
            converged: bool) -> FilterDesign:
    """The filters from their Riccati sequence: gain and S^-1 tables, warm-up."""
    nf = len(pb.suspects)
    full = 2 * pb.graph.size + pb.extra_states
    n_meas = len(pb.suspects)
    t_len = gains.shape[0]
    gain_table = np.zeros((t_len, nf, full, 2 * n_meas))
    for f in range(nf):
        # the reduced rows are all but the suspect's two: copied as the runs they form
        for lo, hi, at in _runs(pb.reduced_rows[f]):
            gain_table[:, f, lo:hi, :] = gains[:, f, at : at + hi - lo]
    sinv_table = sinvs / pb.noise.quant_var
    if t_len:
        # S = L L' (covariances in units of the rounding variance): W = L^-1 / sqrt(q)
        whiten_table = np.linalg.inv(np.linalg.cholesky(covs)) / math.sqrt(pb.noise.quant_var)
    else:
        whiten_table = np.zeros_like(sinv_table)
    warm = 0
    if t_len:
        # ready from the first tick after which every innovation std is within
        # READY_STD_FACTOR of its final value: max eig of S_final^-1/2 S_t S_final^-1/2
        lchol = np.linalg.cholesky(covs[-1])
        linv = np.linalg.inv(lchol)
        z = linv @ covs @ np.swapaxes(linv, 1, 2)
        zs = 0.5 * (z + np.swapaxes(z, 2, 3))
        limit = READY_STD_FACTOR**2
        # Only ticks that can be over the limit need eigenvalues: none exceeds the largest
        # absolute row sum (Gershgorin), so a tick whose bound is below the limit by a margin
        # far above rounding is not over; the others get the exact eigenvalues (eigvalsh
        # works matrix by matrix: the same values as on the whole table).
        bound = np.abs(zs).sum(axis=3).max(axis=(1, 2))
        maybe = np.flatnonzero(~(bound < limit * (1.0 - GERSHGORIN_MARGIN)))
        if maybe.size:
            worst = np.linalg.eigvalsh(zs[maybe]).max(axis=(1, 2))
            over = maybe[worst > limit]
            warm = int(over[-1]) + 1 if over.size else 0
    return FilterDesign(
        **{f.name: getattr(pb, f.name) for f in fields(_FilterHead)},
        gain_table=gain_table,
        sinv_table=sinv_table,
        gain_ss=gain_table[-1] if t_len else np.zeros((0, full, 2 * n_meas)),
        sinv_ss=sinv_table[-1] if t_len else np.zeros((0, 2 * n_meas, 2 * n_meas)),
        whiten_table=whiten_table,
        whiten_ss=whiten_table[-1] if t_len else np.zeros((0, 2 * n_meas, 2 * n_meas)),
        warmup_ticks=1 + warm,
        converged=converged,
        sequence_ticks=t_len,
    )




def solve_batch(
    batch: list[tuple[FilterKey, FilterProblem]],
) -> list[tuple[FilterKey, FilterDesign]]:
    """The designs of problems with one :attr:`FilterProblem.batch_key`, their sequences batched."""
    pbs = [pb for _, pb in batch]
    if len(pbs) == 1:
        return [(batch[0][0], solve(pbs[0]))]
    nf = len(pbs[0].suspects)
    structures = [pb.structure for pb in pbs if pb.structure is not None]
    # (unused up to riccati.STRUCTURED_MIN_STATES states; complete for any size all the same)
    structure = (*structures[0][:3], np.concatenate([st[3] for st in structures]))
    try:
        # a numerical failure of any design (floating-point errors raised, not warned) is
        # left to the one-by-one designs, which fail or warn exactly as design_bank does
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            gains, covs, sinvs, lengths, converged = riccati.batch(
                np.concatenate([pb.a for pb in pbs]), np.concatenate([pb.c for pb in pbs]),
                np.concatenate([pb.q for pb in pbs]), np.concatenate([pb.r for pb in pbs]),
                np.concatenate([pb.mx for pb in pbs]), np.concatenate([pb.p1 for pb in pbs]),
                pbs[0].max_ticks, structure, groups=len(pbs), whitened=pbs[0].whitened_stop)
    except (np.linalg.LinAlgError, FloatingPointError):
        return [(key, solve(pb)) for key, pb in batch]
    out = []
    for g, (key, pb) in enumerate(batch):
        own = (slice(lengths[g]), slice(g * nf, (g + 1) * nf))
        # each table in the layout of a single design's (C-contiguous): the same operations
        g_t, c_t, s_t = (np.ascontiguousarray(x[own]) for x in (gains, covs, sinvs))
        out.append((key, _finish(pb, g_t, c_t, s_t, converged[g])))
    return out
