"""UIO existence (Chen & Patton 1999), discrete time (SPEC §2): the conditions the monitor's
design checks.

System ``x[t+1] = Phi x[t] + w + E d[t]``, ``y = C x``. A UIO decoupled from ``d`` exists iff
``rank(C E) = rank(E)`` and ``(C, T Phi)`` is detectable, with ``H = E (C E)^+`` and
``T = I - H C``. The monitor's UIOs are the Kalman-form reduced filters designed in
:mod:`agents.monitor` and run by :mod:`agents.bank` (the whole block of a suspect decoupled
by leaving it out of the state); :func:`agents.filters.existence_report` applies these
conditions to each of them. The textbook observer ``z[t+1] = F z + T w + K y`` (gains
``H, T, F, K``) is :mod:`agents.uio_reference`, a reference the tests compare the monitor
with; no agent runs it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.errors import DesignError

FloatArray = NDArray[np.float64]


def _check_shapes(phi: FloatArray, c: FloatArray, e: FloatArray) -> None:
    n = phi.shape[0]
    if phi.shape != (n, n):
        raise DesignError(f"Phi must be square, got {phi.shape}")
    if c.ndim != 2 or c.shape[1] != n:
        raise DesignError(f"C must be (m, {n}), got {c.shape}")
    if e.ndim != 2 or e.shape[0] != n:
        raise DesignError(f"E must be ({n}, q), got {e.shape}")


def decoupling(c: FloatArray, e: FloatArray, tol: float = 1e-9) -> tuple[FloatArray, FloatArray]:
    """``H = E (C E)^+`` and ``T = I - H C``; raises if ``rank(C E) != rank(E)``."""
    ce = c @ e
    rank_e = np.linalg.matrix_rank(e, tol)
    rank_ce = np.linalg.matrix_rank(ce, tol)
    if rank_ce != rank_e:
        raise DesignError(
            f"no UIO: rank(C E) = {rank_ce} != rank(E) = {rank_e} "
            "(the decoupled input is not seen by the measurements)"
        )
    h = e @ np.linalg.pinv(ce)
    return h, np.eye(e.shape[0]) - h @ c


def undetectable_modes(a: FloatArray, c: FloatArray, tol: float = 1e-7) -> list[complex]:
    """PBH test: eigenvalues ``z`` of ``a`` with ``|z| >= 1`` where ``[zI - a; C]`` loses rank."""
    n = a.shape[0]
    bad: list[complex] = []
    for z in np.linalg.eigvals(a):
        if abs(z) < 1 - 1e-9:
            continue
        pbh = np.vstack([z * np.eye(n) - a, c.astype(complex)])
        sv = np.linalg.svd(pbh, compute_uv=False)
        if sv[-1] <= tol * max(1.0, sv[0]):
            bad.append(complex(z))
    return bad


def check_existence(phi: FloatArray, c: FloatArray, e: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Both Chen–Patton conditions; returns ``(H, T)`` or raises :class:`DesignError`."""
    _check_shapes(phi, c, e)
    h, t = decoupling(c, e)
    bad = undetectable_modes(t @ phi, c)
    if bad:
        modes = ", ".join(f"{z:.6g}" for z in bad)
        raise DesignError(f"no UIO: (C, T Phi) is not detectable, undetectable mode(s) {modes}")
    return h, t
