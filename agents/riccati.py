"""The bank design's Riccati sequences: batched, preallocated, the same bits as the plain form.

The correlated-noise predictor Riccati recursion in Joseph form (:mod:`agents.monitor`
derives its matrices), run for F filters at once from a start-up covariance until the
innovation covariance settles (``COV_TOL``) or a tick limit. Every shortcut here is exact
(``tests/test_agents_design_speed.py`` pins each against the plain expressions).

The inverse of S is ``np.linalg.inv`` (one LAPACK gufunc call for all F filters). Calling
the gufunc itself (``numpy.linalg._umath_linalg.inv``, a private module) saved ~1 us per
tick, ~1 ms per design on the paper's hexagon: not worth a private import.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_max_reduce = np.maximum.reduce

COV_TOL = 1e-4
"""The sequence stops when the innovation covariance changes by less than this (relative) per
tick; from then on gain and S are held. That is conservative: with the gain held, the error
covariance keeps decreasing from P_T (the fixed-gain Lyapunov map is monotone and
P_T+1 <= P_T), so the true innovation covariance stays below the S_T used in the test. The
slow tail belongs to weakly excited, weakly observed modes (filter pole = the slow grounded
formation mode, |z| ~ 0.998 on the paper's hexagon) and costs only a little sensitivity.
"Changes" is measured relative to S's largest entry, or (``batch(whitened=True)``, the
designs with the common-mode state, so all with gust states) relative to S itself in every
direction."""
STRUCTURED_MIN_STATES = 40
"""Reduced filters with more states apply A through its Kronecker structure in the design."""
CHECK_EVERY = 8
"""The design's stopping test runs on blocks of this many ticks (one numpy call each)..."""
CHECK_BLOCK_MAX_ELEMENTS = 4096
"""... when a tick is cheap (F nr^2 at most this); else every tick."""


def sequence(
    a: FloatArray,
    c: FloatArray,
    q: FloatArray,
    r: FloatArray,
    m: FloatArray,
    p1: FloatArray,
    max_ticks: int,
    structure: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None,
    whitened: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """Batched (over F) correlated-noise predictor Riccati in Joseph form from ``p1``.

    Returns gains (T, F, nr, 2m), S (T, F, 2m, 2m), S^-1 (T, F, 2m, 2m), converged
    (one design: :func:`batch` with one group; ``whitened``: its stopping test).
    """
    gains, covs, sinvs, lengths, converged = batch(
        a, c, q, r, m, p1, max_ticks, structure, whitened=whitened)
    t_len = lengths[0]
    return gains[:t_len], covs[:t_len], sinvs[:t_len], converged[0]


def batch(
    a: FloatArray,
    c: FloatArray,
    q: FloatArray,
    r: FloatArray,
    m: FloatArray,
    p1: FloatArray,
    max_ticks: int,
    structure: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None,
    groups: int = 1,
    whitened: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, list[int], list[bool]]:
    """The Riccati sequences of ``groups`` designs at once: F = groups x F_g filters, design
    g owning filters ``[g F_g, (g + 1) F_g)``, each design with its own stopping test.

    Returns gains (T, F, nr, 2m), S (T, F, 2m, 2m), S^-1 (T, F, 2m, 2m) of the longest
    sequence, then per design its length (ticks) and whether it converged. Ticks past a
    design's own length are computed (another design was still running) and are not its
    sequence. Every operation below works filter by filter (elementwise, or one BLAS / LAPACK
    call per filter's matrices inside numpy's batched loops, exact reductions for the
    test), so a design's numbers do not depend on the others in the batch.

    ``whitened`` (one test for the whole batch): the stopping test measures the change of S
    in S's own metric, ``||S_t-1^-1 (S_t - S_t-1)||_inf < COV_TOL`` (a bound on the
    relative change of the innovation variance in every direction), in place of the
    change of its entries relative to its largest entry, which a direction of S far larger
    than the others (the common-mode state's velocities) passes while the others still
    settle.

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
        np.copyto(sinv, np.linalg.inv(s))  # LinAlgError if singular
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
                step = subtract(covs[checked : t + 1], covs[checked - 1 : t], diff[:n])
                if whitened:
                    rel = np.absolute(matmul(sinvs[checked - 1 : t], step, mag[:n]), mag[:n])
                    norm = _max_reduce(np.add.reduce(rel, axis=3), axis=2)  # (n, F): inf-norm
                    passed = _max_reduce(norm.reshape(n, groups, -1), axis=2) < COV_TOL
                else:
                    np.absolute(step, step)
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
