"""The monitor at one agent: a bank of Kalman-form UIOs, one per neighbour (docs/design.md).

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

import functools
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.chi2 import inverse_survival
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.formation import swarm_offsets
from agents.graph import Graph
from agents.model import AxisModel, axis_model
from agents.noise import NoiseModel, noise_model
from agents.uio import check_existence

_inv_gufunc: Any
try:  # the gufunc behind np.linalg.inv (the wrapper's checks cost more than a 4x4 inverse)
    from numpy.linalg._umath_linalg import inv as _inv_gufunc
except ImportError:  # pragma: no cover - another numpy layout: the public function
    _inv_gufunc = None

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_matmul = np.matmul
_subtract = np.subtract
_add_reduce = np.add.reduce
_max_reduce = np.maximum.reduce

READY_STD_FACTOR = 2.0
"""Ready when every innovation std is within this factor of its steady-state value."""
COV_TOL = 1e-4
"""The sequence stops when the innovation covariance changes by less than this (relative) per
tick; from then on gain and S are held. That is conservative: with the gain held, the error
covariance keeps decreasing from P_T (the fixed-gain Lyapunov map is monotone and
P_T+1 <= P_T), so the true innovation covariance stays below the S_T used in the test. The
slow tail belongs to weakly excited, weakly observed modes (filter pole = the slow grounded
formation mode, |z| ~ 0.998 on the paper's hexagon) and costs only a little sensitivity."""
MAX_SEQUENCE_S = 20.0
"""Longest precomputed gain sequence, seconds of scenario time."""
MAX_TABLE_BYTES = 64 * 2**20
STRUCTURED_MIN_STATES = 40
"""Reduced filters with more states apply A through its Kronecker structure in the design."""
CHECK_EVERY = 8
"""The design's stopping test runs on blocks of this many ticks (one numpy call each)..."""
CHECK_BLOCK_MAX_ELEMENTS = 4096
"""... when a tick is cheap (F nr^2 at most this); else every tick."""
GERSHGORIN_MARGIN = 1e-9
"""Relative margin of the warm-up's eigenvalue bound (rounding is ~1e-15)."""


@dataclass(frozen=True)
class _BankHead:
    """What a bank's design and its unsolved problem (:class:`_Problem`) share."""

    observer: int
    graph: Graph
    suspects: tuple[int, ...]
    measured: tuple[tuple[int, ...], ...]
    model: AxisModel
    axes: int
    dof: int
    thresholds: FloatArray
    meas_rows: IntArray
    input_rows: IntArray
    noise: NoiseModel
    offsets: FloatArray


@dataclass(frozen=True)
class BankDesign(_BankHead):
    """Everything a bank needs, computed once per graph. F suspects, N nodes, m measured nodes.

    Attributes
    ----------
    observer : int
    suspects : tuple[int, ...]  the observer's neighbours, one filter each.
    measured : tuple[tuple[int, ...], ...]  per suspect: observer then its other neighbours.
    model : AxisModel  per-axis closed loop on ``graph``.
    dof : int  chi-square degrees of freedom of every test (2 m axes).
    thresholds : (F,)
    meas_rows : (F, 2m) rows of the measured nodes in the per-axis global state.
    input_rows : (F, 2) rows of the suspect.
    noise : NoiseModel
    offsets : (agents, axes)
    gain_table : (T, F, 2N, 2m) time-varying predictor gains (zero rows at the suspect).
    sinv_table : (T, F, 2m, 2m) inverse innovation covariances (physical units).
    gain_ss, sinv_ss : steady state.
    warmup_ticks : int  ticks from the start (incl. the initialisation tick) to ready.
    converged : bool  the sequence reached ``COV_TOL`` within ``MAX_SEQUENCE_S``.
    """

    gain_table: FloatArray
    sinv_table: FloatArray
    gain_ss: FloatArray
    sinv_ss: FloatArray
    warmup_ticks: int
    converged: bool
    sequence_ticks: int

    def __post_init__(self) -> None:
        # designs are shared (design_bank is memoised): nobody may write into them
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value.setflags(write=False)


def _rows(graph: Graph, nodes: tuple[int, ...]) -> IntArray:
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
        rows = np.concatenate([_rows(graph, meas), _rows(graph, (k,))])
        c[np.arange(rows.size), rows] = 1.0
        e = np.zeros((2 * graph.size, 2))
        e[_rows(graph, (k,)), [0, 1]] = 1.0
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


def _raise_singular(err: str, flag: int) -> None:
    raise np.linalg.LinAlgError("Singular matrix")


@np.errstate(call=_raise_singular, invalid="call", over="ignore", divide="ignore",
             under="ignore")
def _inverse_into(s: FloatArray, out: FloatArray) -> None:
    """``out[...] = np.linalg.inv(s)`` for float64 (..., n, n) ``s``: the same LAPACK gufunc
    under the same error state (a singular matrix raises LinAlgError), without the
    wrapper's checks and conversions (errstate as a decorator: cheaper than a with block)."""
    if _inv_gufunc is None:  # pragma: no cover
        out[...] = np.linalg.inv(s)
        return
    _inv_gufunc(s, signature="d->d", out=out)


def _riccati_sequence(
    a: FloatArray,
    c: FloatArray,
    q: FloatArray,
    r: FloatArray,
    m: FloatArray,
    p1: FloatArray,
    max_ticks: int,
    structure: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """Batched (over F) correlated-noise predictor Riccati in Joseph form from ``p1``.

    Returns gains (T, F, nr, 2m), S (T, F, 2m, 2m), S^-1 (T, F, 2m, 2m), converged
    (one design: :func:`_riccati_batch` with one group).
    """
    gains, covs, sinvs, lengths, converged = _riccati_batch(
        a, c, q, r, m, p1, max_ticks, structure)
    t_len = lengths[0]
    return gains[:t_len], covs[:t_len], sinvs[:t_len], converged[0]


def _riccati_batch(
    a: FloatArray,
    c: FloatArray,
    q: FloatArray,
    r: FloatArray,
    m: FloatArray,
    p1: FloatArray,
    max_ticks: int,
    structure: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None,
    groups: int = 1,
) -> tuple[FloatArray, FloatArray, FloatArray, list[int], list[bool]]:
    """The Riccati sequences of ``groups`` designs at once: F = groups x F_g filters, design
    g owning filters ``[g F_g, (g + 1) F_g)``, each design with its own stopping test.

    Returns gains (T, F, nr, 2m), S (T, F, 2m, 2m), S^-1 (T, F, 2m, 2m) of the longest
    sequence, then per design its length (ticks) and whether it converged. Ticks past a
    design's own length are computed (another design was still running) and are not its
    sequence. Every operation below works filter by filter (elementwise, or one BLAS / LAPACK
    call per filter's matrices inside numpy's batched loops, exact reductions for the
    test), so a design's numbers do not depend on the others in the batch.

    Per tick::

        S = sym(C P C^T + R),  K = (A P C^T + M) S^-1,  L = A P - K (P C^T)^T
        P <- sym((A L^T)^T - (L C^T) K^T + Q + K (R K^T - M^T) - M K^T),  sym(X) = (X + X^T)/2

    The same numbers to the last bit as these expressions written plainly
    (``tests/test_agents_design_speed.py`` keeps that form): every product and sum is one
    numpy call on operands of the same layout (C-contiguous arrays, or the transposed views
    ``C^T``, ``K^T``, ``(P C^T)^T``, ``M^T``), written into preallocated buffers and the
    output tables, so numpy makes the same BLAS calls; products with the selection ``C``
    are gathers and ``R K^T`` a row scaling where that is exact (see below). The stopping
    test runs on blocks of ``check_every`` ticks at once (the first tick that passes ends
    the sequence; the few ticks computed past it are dropped).
    """
    nf, nr, _ = a.shape
    nm = c.shape[1]
    ct = c.swapaxes(1, 2)
    mt = m.swapaxes(1, 2)
    matmul, add, subtract, multiply = np.matmul, np.add, np.subtract, np.multiply
    if structure is not None and nr > STRUCTURED_MIN_STATES:
        # A = I (x) Ad1 + Ln_rr (x) (b k^T): apply it per node block, the graph part with BLAS
        ad1, b, kvec, ln_rr = structure
        n_nodes = nr // 2
        a00, a01, a10, a11 = ad1[0, 0], ad1[0, 1], ad1[1, 0], ad1[1, 1]
        b0, b1, k0, k1 = b[0], b[1], kvec[0], kvec[1]
        half = np.empty((nf, n_nodes, nr))
        lk = np.empty((nf, n_nodes, nr))
        t1 = np.empty((nf, n_nodes, nr))
        t2 = np.empty((nf, n_nodes, nr))

        def a_times(x: FloatArray, out: FloatArray) -> None:
            # out = A x for C-contiguous (F, nr, nr) x and out
            xr = x.reshape(nf, n_nodes, 2, nr)
            x0, x1 = xr[:, :, 0, :], xr[:, :, 1, :]
            outr = out.reshape(nf, n_nodes, 2, nr)
            multiply(k0, x0, half)
            add(half, multiply(k1, x1, t1), half)
            matmul(ln_rr, half, lk)
            multiply(a00, x0, t1)
            add(t1, multiply(a01, x1, t2), t1)
            add(t1, multiply(b0, lk, t2), outr[:, :, 0, :])
            multiply(a10, x0, t1)
            add(t1, multiply(a11, x1, t2), t1)
            add(t1, multiply(b1, lk, t2), outr[:, :, 1, :])
    else:
        a_times = functools.partial(matmul, a)  # a_times(x, out): out = A x

    gains = np.empty((max_ticks, nf, nr, nm))
    covs = np.empty((max_ticks, nf, nm, nm))
    sinvs = np.empty((max_ticks, nf, nm, nm))
    pct = np.empty((nf, nr, nm))
    pct_t = pct.swapaxes(1, 2)
    s_raw = np.empty((nf, nm, nm))
    s_raw_t = s_raw.swapaxes(1, 2)
    gain_num = np.empty((nf, nr, nm))
    lct = np.empty((nf, nr, nm))
    rkt = np.empty((nf, nm, nr))
    ap, kpct, aclp, aclp_t, joseph_t, prod, p_sum, p = (np.empty((nf, nr, nr)) for _ in range(8))
    joseph, aclp_tv, p_sum_t = joseph_t.swapaxes(1, 2), aclp.swapaxes(1, 2), p_sum.swapaxes(1, 2)
    # C selects measured states (one 1 per row): X C^T and C X C^T are then gathers. A BLAS
    # product whose selected entry is x gives x + (+-0 terms) = x exactly (finite values),
    # up to the sign of a zero; every gathered result only enters a sum with R or M (no -0
    # entries: checked) or a product, where the sign of a zero term cannot show.
    pos = c.argmax(axis=2)  # (F, 2m) measured state per row
    gather = bool(np.array_equal(c, np.eye(nr)[pos])) and not any(
        bool(np.any((x == 0.0) & np.signbit(x))) for x in (r, m))
    base = (np.arange(nf) * (nr * nr))[:, None, None]
    cols = base + (np.arange(nr) * nr)[None, :, None] + pos[:, None, :]  # X C^T: (F, nr, 2m)
    both = base + (pos * nr)[:, :, None] + pos[:, None, :]  # C X C^T: (F, 2m, 2m)
    p_flat, ap_flat, aclp_flat = p1.reshape(-1), ap.reshape(-1), aclp.reshape(-1)
    # R diagonal (C selects distinct states): R K^T is a row scaling, each entry the one
    # nonzero term of the product, rounded once; and from tick 1 on (P exactly symmetric, by
    # construction) C P C^T + R is exactly symmetric, so sym() would return it unchanged
    r_diag = np.einsum("fii->fi", r)[:, :, None]
    diagonal = gather and bool(np.array_equal(r, r_diag * np.eye(nm)))
    check_every = CHECK_EVERY if nf * nr * nr <= CHECK_BLOCK_MAX_ELEMENTS else 1
    diff = np.empty((check_every, nf, nm, nm))
    mag = np.empty((check_every, nf, nm, nm))
    p_cur = p1
    lengths = [max_ticks] * groups
    converged = [False] * groups
    running = list(range(groups))  # the designs whose stopping test has not passed yet
    t_len = max_ticks
    checked = 1  # the first tick whose stopping test is not done yet (tick 0 has none)
    # per tick: views S_t, S_t^-1, K_t, K_t^T of the tables
    for t, (s, sinv, k, kt) in enumerate(zip(covs, sinvs, gains, gains.swapaxes(2, 3),
                                             strict=True)):
        if diagonal and t:
            p_flat.take(cols, None, pct, "wrap")  # P C^T
            p_flat.take(both, None, s, "wrap")  # C (P C^T)
            add(s, r, s)
        else:
            if gather:
                p_flat.take(cols, None, pct, "wrap")
                p_flat.take(both, None, s_raw, "wrap")
            else:
                matmul(p_cur, ct, pct)
                matmul(c, pct, s_raw)
            add(s_raw, r, s_raw)
            add(s_raw, s_raw_t, s)
            multiply(0.5, s, s)
        _inverse_into(s, sinv)
        a_times(p_cur, ap)
        if gather:
            ap_flat.take(cols, None, gain_num, "wrap")  # (A P) C^T
        else:
            matmul(ap, ct, gain_num)
        add(gain_num, m, gain_num)
        matmul(gain_num, sinv, k)
        # Joseph product (A - K C) P (A - K C)^T, evaluated as ((A - K C) P) A^T - (.) C^T K^T
        matmul(k, pct_t, kpct)
        subtract(ap, kpct, aclp)
        np.copyto(aclp_t, aclp_tv)
        a_times(aclp_t, joseph_t)
        if gather:
            aclp_flat.take(cols, None, lct, "wrap")  # L C^T
        else:
            matmul(aclp, ct, lct)
        subtract(joseph, matmul(lct, kt, prod), joseph)
        # p = joseph + q + k @ (r @ kt - mt) - m @ kt
        add(joseph, q, p_sum)
        if diagonal:
            multiply(r_diag, kt, rkt)  # R K^T
        else:
            matmul(r, kt, rkt)
        subtract(rkt, mt, rkt)
        add(p_sum, matmul(k, rkt, prod), p_sum)
        subtract(p_sum, matmul(m, kt, prod), p_sum)
        add(p_sum, p_sum_t, p)
        multiply(0.5, p, p)
        if p_cur is not p:
            p_cur, p_flat = p, p.reshape(-1)
        if t + 1 - checked >= check_every or t + 1 == max_ticks:
            # stop at the first tick t' in [checked, t] with max|S_t' - S_t'-1| < tol max|S_t'|
            # (per design: the maxima over its filters, exact whatever the grouping)
            n = t + 1 - checked
            if n > 0:
                step = np.absolute(subtract(covs[checked : t + 1], covs[checked - 1 : t],
                                            diff[:n]), diff[:n])
                size = np.absolute(covs[checked : t + 1], mag[:n])
                passed = (_max_reduce(step.reshape(n, groups, -1), axis=2)
                          < COV_TOL * _max_reduce(size.reshape(n, groups, -1), axis=2))
                if passed.any():
                    for g in list(running):
                        if passed[:, g].any():
                            lengths[g] = checked + int(passed[:, g].argmax()) + 1
                            converged[g] = True
                            running.remove(g)
                if not running:
                    t_len = max(lengths)
                    break
            checked = t + 1
    return gains[:t_len], covs[:t_len], sinvs[:t_len], lengths, converged


DESIGN_MEMO_SIZE = 128
"""Designs kept per process (least recently used dropped), as ``lru_cache(maxsize=128)``."""
BATCH_MAX_STATES = STRUCTURED_MIN_STATES
""":func:`design_banks` runs the sequences of reduced filters up to this size as one batch
(their numpy calls cost mostly their overhead); larger ones one design at a time."""

_DesignKey = tuple[int, Graph, SwarmConfig, VehicleConfig, MonitorConfig, float]


@dataclass(frozen=True)
class _Problem(_BankHead):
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

    @property
    def batch_key(self) -> tuple[Any, ...]:
        """Designs with equal keys can share one :func:`_riccati_batch`: the same shapes, the
        same length limit and the same shortcuts (selection products, diagonal R)."""
        c, r, mx = self.c, self.r, self.mx
        pos = c.argmax(axis=2)
        gather = bool(np.array_equal(c, np.eye(c.shape[2])[pos])) and not any(
            bool(np.any((x == 0.0) & np.signbit(x))) for x in (r, mx))
        r_diag = np.einsum("fii->fi", r)[:, :, None]
        diagonal = gather and bool(np.array_equal(r, r_diag * np.eye(r.shape[1])))
        return (self.a.shape, self.c.shape, self.max_ticks, gather, diagonal)


def _prepare(
    observer: int,
    graph: Graph,
    swarm: SwarmConfig,
    vehicle: VehicleConfig,
    monitor: MonitorConfig,
    rate_hz: float,
) -> _Problem:
    """Everything of the design but the Riccati sequence; raises :class:`DesignError`."""
    offsets = swarm_offsets(swarm)
    axes = swarm.axes
    model = axis_model(graph, vehicle, rate_hz, offsets)
    noise = noise_model(swarm, vehicle)
    suspects = graph.neighbours(observer)
    n_nodes = graph.size
    nf = len(suspects)
    for k, reason in existence_report(observer, graph, vehicle, rate_hz, offsets,
                                      model).items():
        if reason is not None:
            raise DesignError(f"UIO at UAV-{observer} for suspect UAV-{k}: {reason}")
    measured = tuple((observer,) + tuple(j for j in suspects if j != k) for k in suspects)
    n_meas = len(suspects)  # observer + (deg - 1) others
    dof = 2 * n_meas * axes
    pfa = monitor.false_alarm_probability
    threshold = _chi2_threshold(dof, pfa) if nf else 0.0
    thresholds = np.full(nf, threshold)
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
    prior = np.tile(np.array([noise.prior_pos_var, noise.prior_vel_var]) / q_unit, nr // 2)
    for f, k in enumerate(suspects):
        krows = _rows(graph, (k,))
        rrows = np.delete(np.arange(full), krows)  # (np.setdiff1d would import numpy.ma)
        reduced_rows.append(rrows)
        input_rows[f] = krows
        mrows = _rows(graph, measured[f])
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
        # start-up: measured nodes from their first measurement (error -v_m), the others
        # with the large prior; then one prediction with the exact cross term.
        p0 = np.diag(prior)
        p0[np.ix_(pos_in_r, pos_in_r)] = r[f]
        x_cross = -(cf.T @ cf) @ (rv[:, None] * g.T)  # E[e0 nu0^T]
        p1[f] = a[f] @ p0 @ a[f].T + q[f] + a[f] @ x_cross + x_cross.T @ a[f].T
    per_tick = nf * (full * 2 * n_meas + (2 * n_meas) ** 2) * 8
    max_ticks = int(min(MAX_SEQUENCE_S * rate_hz, max(1, MAX_TABLE_BYTES // max(per_tick, 1))))
    structure = None
    if nf:
        ln = graph.normalized_laplacian()
        ln_rr = np.array(
            [np.delete(np.delete(ln, graph.index(k), 0), graph.index(k), 1) for k in suspects]
        )
        structure = (model.ad1, model.bd1[:, 0], model.k1[0], ln_rr)
    return _Problem(
        observer=observer, graph=graph, suspects=suspects, measured=measured, model=model,
        axes=axes, dof=dof, thresholds=thresholds, meas_rows=meas_rows, input_rows=input_rows,
        reduced_rows=tuple(reduced_rows), noise=noise, offsets=offsets, a=a, c=c, q=q, r=r,
        mx=mx, p1=p1, max_ticks=max_ticks, structure=structure,
    )


def _solve(pb: _Problem) -> BankDesign:
    """The design of one problem: its Riccati sequence, then :func:`_finish`."""
    if pb.structure is not None:
        gains, covs, sinvs, converged = _riccati_sequence(
            pb.a, pb.c, pb.q, pb.r, pb.mx, pb.p1, pb.max_ticks, pb.structure)
    else:
        nm = pb.c.shape[1]
        gains = np.zeros((0, 0, pb.a.shape[1], nm))
        covs = sinvs = np.zeros((0, 0, nm, nm))
        converged = True
    return _finish(pb, gains, covs, sinvs, converged)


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


def _finish(pb: _Problem, gains: FloatArray, covs: FloatArray, sinvs: FloatArray,
            converged: bool) -> BankDesign:
    """The design from its Riccati sequence: gain and S^-1 tables, warm-up."""
    nf = len(pb.suspects)
    full = 2 * pb.graph.size
    n_meas = len(pb.suspects)
    t_len = gains.shape[0]
    gain_table = np.zeros((t_len, nf, full, 2 * n_meas))
    for f in range(nf):
        # the reduced rows are all but the suspect's two: copied as the runs they form
        for lo, hi, at in _runs(pb.reduced_rows[f]):
            gain_table[:, f, lo:hi, :] = gains[:, f, at : at + hi - lo]
    sinv_table = sinvs / pb.noise.quant_var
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
    return BankDesign(
        **{f.name: getattr(pb, f.name) for f in fields(_BankHead)},
        gain_table=gain_table,
        sinv_table=sinv_table,
        gain_ss=gain_table[-1] if t_len else np.zeros((0, full, 2 * n_meas)),
        sinv_ss=sinv_table[-1] if t_len else np.zeros((0, 2 * n_meas, 2 * n_meas)),
        warmup_ticks=1 + warm,
        converged=converged,
        sequence_ticks=t_len,
    )


class _DesignMemo:
    """:func:`design_bank`, memoised per process like ``functools.lru_cache(maxsize=128)``
    (``cache_clear()`` empties it); :func:`design_banks` fills the same memo."""

    def __init__(self) -> None:
        self._memo: dict[_DesignKey, BankDesign] = {}  # insertion order: least recent first

    def get(self, key: _DesignKey) -> BankDesign | None:
        design = self._memo.pop(key, None)
        if design is not None:
            self._memo[key] = design  # most recently used
        return design

    def put(self, key: _DesignKey, design: BankDesign) -> None:
        self._memo.pop(key, None)
        self._memo[key] = design
        while len(self._memo) > DESIGN_MEMO_SIZE:
            del self._memo[next(iter(self._memo))]

    def cache_clear(self) -> None:
        self._memo.clear()

    def __call__(
        self,
        observer: int,
        graph: Graph,
        swarm: SwarmConfig,
        vehicle: VehicleConfig,
        monitor: MonitorConfig,
        rate_hz: float,
    ) -> BankDesign:
        """Design the bank of ``observer`` on ``graph``; raises :class:`DesignError` (naming
        the suspect and the failed condition) when a UIO does not exist."""
        key = (observer, graph, swarm, vehicle, monitor, rate_hz)
        design = self.get(key)
        if design is None:
            design = _solve(_prepare(observer, graph, swarm, vehicle, monitor, rate_hz))
            self.put(key, design)
        return design


design_bank = _DesignMemo()
"""``design_bank(observer, graph, swarm, vehicle, monitor, rate_hz) -> BankDesign``: the
bank of ``observer`` on ``graph``, memoised; raises :class:`DesignError` (naming the suspect
and the failed condition) when a UIO does not exist."""


def design_banks(
    observers: Iterable[int],
    graph: Graph,
    swarm: SwarmConfig,
    vehicle: VehicleConfig,
    monitor: MonitorConfig,
    rate_hz: float,
) -> dict[int, BankDesign]:
    """:func:`design_bank` of several observers on one graph, memoised the same way (a later
    ``design_bank`` call returns these designs).

    The Riccati sequences of designs of the same shape (up to :data:`BATCH_MAX_STATES`
    reduced states) run as one :func:`_riccati_batch`: the same numbers to the last bit as
    one by one (``tests/test_agents_design_speed.py``), at a fraction of the numpy calls (the
    paper hexagon's six designs: ~3x faster). Observers without a UIO are left out (asked
    for one, ``design_bank`` raises); a batch that fails numerically is redone one by one.
    """
    out: dict[int, BankDesign] = {}
    batches: dict[tuple[Any, ...], list[tuple[_DesignKey, _Problem]]] = {}
    for observer in dict.fromkeys(observers):
        key = (observer, graph, swarm, vehicle, monitor, rate_hz)
        design = design_bank.get(key)
        if design is not None:
            out[observer] = design
            continue
        try:
            pb = _prepare(observer, graph, swarm, vehicle, monitor, rate_hz)
        except DesignError:
            continue
        if pb.structure is None or pb.a.shape[1] > BATCH_MAX_STATES:
            out[observer] = _solve(pb)
            design_bank.put(key, out[observer])
        else:
            batches.setdefault(pb.batch_key, []).append((key, pb))
    for batch in batches.values():
        for key, design in _solve_batch(batch):
            design_bank.put(key, design)
            out[key[0]] = design
    return out


def _solve_batch(batch: list[tuple[_DesignKey, _Problem]]) -> list[tuple[_DesignKey, BankDesign]]:
    """The designs of problems with one :attr:`_Problem.batch_key`, their sequences batched."""
    pbs = [pb for _, pb in batch]
    if len(pbs) == 1:
        return [(batch[0][0], _solve(pbs[0]))]
    nf = len(pbs[0].suspects)
    structures = [pb.structure for pb in pbs if pb.structure is not None]
    # (unused up to STRUCTURED_MIN_STATES states; complete for any size all the same)
    structure = (*structures[0][:3], np.concatenate([st[3] for st in structures]))
    try:
        # a numerical failure of any design (floating-point errors raised, not warned) is
        # left to the one-by-one designs, which fail or warn exactly as design_bank does
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            gains, covs, sinvs, lengths, converged = _riccati_batch(
                np.concatenate([pb.a for pb in pbs]), np.concatenate([pb.c for pb in pbs]),
                np.concatenate([pb.q for pb in pbs]), np.concatenate([pb.r for pb in pbs]),
                np.concatenate([pb.mx for pb in pbs]), np.concatenate([pb.p1 for pb in pbs]),
                pbs[0].max_ticks, structure, groups=len(pbs))
    except (np.linalg.LinAlgError, FloatingPointError):
        return [(key, _solve(pb)) for key, pb in batch]
    out = []
    for g, (key, pb) in enumerate(batch):
        own = (slice(lengths[g]), slice(g * nf, (g + 1) * nf))
        # each table in the layout of a single design's (C-contiguous): the same operations
        g_t, c_t, s_t = (np.ascontiguousarray(x[own]) for x in (gains, covs, sinvs))
        out.append((key, _finish(pb, g_t, c_t, s_t, converged[g])))
    return out


class Bank:
    """Runtime state of a bank: per-filter estimates and position in the gain sequence.

    Call :meth:`step` once per tick from the tick the bank was built on.
    """

    def __init__(self, design: BankDesign) -> None:
        self.design = design
        d = design
        nf = len(d.suspects)
        self.nf = nf
        self._full = 2 * d.graph.size
        self.x_hat = np.zeros((nf, self._full, d.axes))
        self.seq_index = np.full(nf, -1, dtype=np.intp)  # -1: needs (re)initialisation
        self.ticks = 0
        self.last_ready = False
        self._ar = np.arange(nf)[:, None]
        self._y = np.zeros((self._full, d.axes))
        self._stats = np.full(nf, np.nan)
        self._node_row = {j: 2 * d.graph.index(j) for j in d.graph.nodes}
        self._nodes_needed = [set(m) | {k} for m, k in zip(d.measured, d.suspects, strict=True)]
        self._t_len = d.gain_table.shape[0]
        self._steady = False
        self._uniform = -1
        """The common sequence index of all filters in the time-varying phase, else -1."""
        self._started = False
        """Every filter has been initialised (no sequence index -1)."""
        self._arf = np.arange(nf)
        self._last_values: list[FloatArray] | None = None
        """The ``values`` of the last step: [own, each suspect's value]."""
        self._value_pos = {k: 1 + f for f, k in enumerate(d.suspects)}
        self._obs_and_nbr_rows = _rows(d.graph, (d.observer,) + d.suspects)
        # Fast paths (all data fresh, every filter started): the tick's values, stacked as
        # v = [own, neighbour states in suspect order] (flat, n = 2 axes per node), go
        # straight to the filters' inputs and measurements with precomputed flat indices
        # (pure copies: the same numbers the general path takes through y), and the
        # arithmetic writes into preallocated buffers (the same numpy operations on arrays
        # of the same shape and layout, so the same results to the last bit).
        n = 2 * d.axes
        pos = {
            int(r): p * n + c
            for p, node in enumerate((d.observer,) + d.suspects)
            for c, r in enumerate(_rows(d.graph, (node,)))
        }
        ax2 = 2 * np.arange(d.axes)
        ax1 = np.arange(d.axes)
        row_of = np.vectorize(pos.__getitem__, otypes=[np.intp])
        if nf:
            self._v_in = row_of(d.input_rows)[:, :, None] + ax2  # (F, 2, axes) into v
            self._v_meas = row_of(d.meas_rows)[:, :, None] + ax2  # (F, 2m, axes) into v
        else:
            self._v_in = np.zeros((0, 2, d.axes), dtype=np.intp)
            self._v_meas = np.zeros((0, 2 * len(d.suspects), d.axes), dtype=np.intp)
        block = self._full * d.axes
        fbase = (np.arange(nf) * block)[:, None, None]
        self._x_in = fbase + (d.input_rows * d.axes)[:, :, None] + ax1  # into x_hat.ravel()
        self._x_meas = fbase + (d.meas_rows * d.axes)[:, :, None] + ax1
        self._e = np.empty(self._v_meas.shape)
        self._se = np.empty(self._v_meas.shape)
        self._ge = np.empty((nf, self._full, d.axes))
        self._xbufs = (np.empty_like(self.x_hat), np.empty_like(self.x_hat))
        self._warm_from = d.warmup_ticks - 1
        self._phi = d.model.phi
        # w for every filter: the same elementwise sum as broadcasting (F, 2N, axes) + w
        self._w = np.ascontiguousarray(np.broadcast_to(d.model.w, self.x_hat.shape))
        self._fast = (self._x_in, self._v_in, self._x_meas, self._v_meas, self._e, self._se,
                      self._ge, self._phi, self._w, *self._xbufs)
        """What the fresh-data path uses, in one attribute."""

    @property
    def warm(self) -> NDArray[np.bool_]:
        """(F,) filters that have run at least the warm-up since their last (re)start."""
        return self.seq_index >= self.design.warmup_ticks - 1

    @property
    def all_warm(self) -> bool:
        """Every filter is warm (``warm.all()``, without numpy calls in the common cases)."""
        if self._steady:  # every index at the end of the sequence, past the warm-up
            return True
        if self._uniform >= 0:
            return self._uniform >= self._warm_from
        return bool(self.seq_index.min() >= self._warm_from) if self.nf else True

    @property
    def ready(self) -> bool:
        """The last processed tick was past the warm-up."""
        return self.last_ready

    def reinitialise(self, keep: tuple[int, ...] = ()) -> None:
        """Re-initialise every filter except those decoupled from a suspect in ``keep`` at the
        next :meth:`step` (a neighbour's own dynamics left the model: the filter decoupled
        from it is unaffected, the others restart from the start-up prior)."""
        for f, k in enumerate(self.design.suspects):
            if k not in keep:
                self.seq_index[f] = -1
                self._steady = False
                self._uniform = -1
                self._started = False

    def _initialise(self, f: int) -> None:
        """Measured nodes and the input from the measurements; unmeasured nodes keep their
        estimate, or (first time) formation offsets around the measured mean."""
        d = self.design
        xf = self.x_hat[f]
        if self.ticks == 0 or not np.isfinite(xf).all():
            meas_nodes = d.measured[f] + (d.suspects[f],)
            dev = np.mean(
                [self._y[self._node_row[j] : self._node_row[j] + 2] for j in meas_nodes], axis=0
            )
            dev[0] -= np.mean([d.offsets[j - 1] for j in meas_nodes], axis=0)
            for j in d.graph.nodes:
                row = self._node_row[j]
                xf[row] = d.offsets[j - 1] + dev[0]
                xf[row + 1] = dev[1]
        xf[d.meas_rows[f]] = self._y[d.meas_rows[f]]

    def step(
        self,
        own_state: FloatArray,
        neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        corrections: Mapping[int, FloatArray] | None = None,
    ) -> FloatArray:
        """Process tick data; returns the statistic per suspect (F,), NaN where not tested.

        Parameters
        ----------
        own_state : (n,) observer's believed state. neighbour_states : id -> (n,) values used
        this tick. fresh : id -> False when the value is held / missing.
        corrections : id -> (axes,) ``du`` of agents that controlled on held data in the
            previous tick (``MAVGUARD_HELD``): the command they applied minus the one the
            model gives. ``Bd1 du`` is added to that node's predicted state in every filter
            (the filter decoupled from it takes its measured state as input anyway), so the
            prediction stays exact and nothing restarts.
        """
        stale: list[int] = []
        values = [own_state]
        for j in self.design.suspects:
            val = neighbour_states.get(j)
            if val is None:
                stale.append(j)
                val = self.recall(j, own_state)
            elif not fresh.get(j, True):
                stale.append(j)
            values.append(val)
        return self.step_values(values, stale, corrections)

    def recall(self, node: int, default: FloatArray) -> FloatArray:
        """The value of ``node`` the last step used (``default`` if none yet): a missing
        neighbour's stand-in."""
        last = self._last_values
        pos = self._value_pos.get(node)
        return default if last is None or pos is None else last[pos]

    def step_values(
        self,
        values: list[FloatArray],
        stale: list[int],
        corrections: Mapping[int, FloatArray] | None = None,
    ) -> FloatArray:
        """:meth:`step` on collected values: ``values`` = [own state, then the value of each
        suspect in ``design.suspects`` order (a missing one: :meth:`recall`)], ``stale``
        the suspects whose value is not fresh (held or missing). The bank keeps ``values``
        (for :meth:`recall`): the caller must not change it afterwards."""
        d = self.design
        if corrections:
            self._correct(corrections)
        self._last_values = values
        # (nodes * n,): [p_x, v_x, p_y, v_y(, ...)] of the observer, then each suspect
        v = np.concatenate(values, dtype=np.float64)
        if not self.nf:
            self.last_ready = self.ticks >= d.warmup_ticks
            self.ticks += 1
            return self._stats.copy()
        if stale or not self._started:
            # (nodes, n) -> per-axis rows [p, v] of each node
            self._y[self._obs_and_nbr_rows] = (
                v.reshape(-1, d.axes, 2).transpose(0, 2, 1).reshape(-1, d.axes)
            )
            x = self.x_hat
            x[self._ar, d.input_rows] = self._y[d.input_rows]  # each filter's input
            stats = self._step_general(stale)
        else:
            # All data fresh, every filter started: the general step without its masks
            # (the same operations on arrays of the same shape and layout: same results),
            # inputs and innovations straight from ``v``, results in preallocated buffers.
            u = self._uniform
            if self._steady:
                gain, sinv = d.gain_ss, d.sinv_ss
            elif u >= 0:  # every filter at the same index: plain views of the tables
                gain, sinv = d.gain_table[u], d.sinv_table[u]
            else:
                use = np.minimum(self.seq_index, self._t_len - 1)
                gain = d.gain_table[use, self._arf]
                sinv = d.sinv_table[use, self._arf]
            # (positional out= and axis: the same calls, less argument parsing)
            x_in, v_in, x_meas, v_meas, e, se, ge, phi, w, a, b = self._fast
            x = self.x_hat
            xf = x.reshape(-1)  # a view: x_hat is always contiguous
            xf[x_in] = v[v_in]  # each filter's input: its suspect
            _subtract(v[v_meas], xf[x_meas], e)
            _matmul(sinv, e, se)
            se *= e
            stats = _add_reduce(se, (1, 2))
            nxt = _matmul(phi, x, b if x is a else a)
            nxt += w
            nxt += _matmul(gain, e, ge)
            self.x_hat = nxt
            if not self._steady:
                idx = self.seq_index
                if u >= 0:
                    u += 1
                    idx.fill(u)
                    self._uniform = u
                    self._steady = u >= self._t_len - 1
                else:
                    idx += 1
                    np.minimum(idx, self._t_len, out=idx)
                    self._steady = bool(idx.min() >= self._t_len - 1)
        self.last_ready = self.ticks >= d.warmup_ticks
        self.ticks += 1
        return stats

    def _correct(self, corrections: Mapping[int, FloatArray]) -> None:
        bd1 = self.design.model.bd1  # (2, 1)
        x = self.x_hat
        node_row = self._node_row
        for j, du in corrections.items():
            row = node_row.get(j)
            if row is not None:  # a removed node is no longer in the model
                x[:, row : row + 2, :] += bd1 * np.asarray(du, dtype=float)  # (2, axes)

    def _step_general(self, stale: list[int]) -> FloatArray:
        """Time-varying phase, missing data and (re)initialisation."""
        d = self.design
        y, x = self._y, self.x_hat
        stats = np.full(self.nf, np.nan)
        idx = self.seq_index
        skip = np.zeros(self.nf, dtype=bool)
        stale_set = set(stale)
        for f in range(self.nf):
            if stale_set and self._nodes_needed[f] & stale_set:
                skip[f] = True
                idx[f] = -1
            elif idx[f] < 0:
                self._initialise(f)
                skip[f] = True
                idx[f] = 0
        x[self._ar, d.input_rows] = y[d.input_rows]
        e = y[d.meas_rows] - x[self._ar, d.meas_rows]
        use = np.minimum(np.maximum(idx, 0), self._t_len - 1)
        gain = d.gain_table[use, self._arf]
        sinv = d.sinv_table[use, self._arf]
        e[skip] = 0.0
        stats[:] = (np.matmul(sinv, e) * e).sum(axis=(1, 2))
        stats[skip] = np.nan
        self.x_hat = d.model.phi @ x + d.model.w + gain @ e
        idx[~skip] += 1
        np.minimum(idx, self._t_len, out=idx)
        self._steady = bool(idx.min() >= self._t_len - 1)
        self._started = bool(idx.min() >= 0)
        first = int(idx[0])
        self._uniform = first if 0 <= first < self._t_len and bool((idx == first).all()) else -1
        return stats
