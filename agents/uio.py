"""Unknown Input Observer (Chen & Patton 1999), discrete time (SPEC §2).

System ``x[t+1] = Phi x[t] + w + E d[t]``, ``y = C x``. Observer::

    z[t+1] = F z[t] + T w + K y[t],   x_hat = z + H y,   r = y - C x_hat

with ``(H C - I) E = 0``, ``T = I - H C``, ``A1 = T Phi``, ``F = A1 - K1 C`` stable,
``K2 = F H``, ``K = K1 + K2``. Then ``e = x - x_hat`` obeys ``e[t+1] = F e[t]`` whatever
``d`` does. Existence: ``rank(C E) = rank(E)`` and ``(C, A1)`` detectable.

Gain choice: ``K1`` is the steady-state Kalman (Riccati) gain of ``(A1, C)`` for the
process / measurement covariances ``Q``, ``R`` (and cross covariance ``M``). For the
monitor's noise model this is the minimum-variance gain, which both gives the fastest
decay of the estimation error the noise allows and makes the innovation covariance
known, so the residual test is a chi-square test with a derived threshold (no tuning).
With the whole block of node k decoupled, this is exactly the steady state of the
reduced filter of :mod:`agents.monitor`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.errors import DesignError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class UIO:
    """Gains of one UIO. Shapes: n states, m outputs.

    H : (n, m), T : (n, n), A1 : (n, n), F : (n, n), K1 : (n, m), K2 : (n, m), K : (n, m),
    C : (m, n).
    """

    H: FloatArray
    T: FloatArray
    A1: FloatArray
    F: FloatArray
    K1: FloatArray
    K2: FloatArray
    K: FloatArray
    C: FloatArray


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


def steady_state_gain(
    a: FloatArray,
    c: FloatArray,
    q: FloatArray,
    r: FloatArray,
    m: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Steady-state predictor Kalman gain ``K = (A P C^T + M)(C P C^T + R)^-1`` and ``P``.

    ``x[t+1] = A x + nu``, ``y = C x + eta``, ``cov(nu) = Q``, ``cov(eta) = R``,
    ``E[nu eta^T] = M``. Solved with :func:`scipy.linalg.solve_discrete_are`.
    """
    import scipy.linalg  # design tools only: keeps scipy off an agent's start-up

    n = a.shape[0]
    cross = np.zeros((n, c.shape[0])) if m is None else m
    p = scipy.linalg.solve_discrete_are(a.T, c.T, q, r, s=cross)
    s = c @ p @ c.T + r
    k = np.linalg.solve(s.T, (a @ p @ c.T + cross).T).T
    return k, p


def design_uio(
    phi: FloatArray,
    c: FloatArray,
    e: FloatArray,
    *,
    q: FloatArray | None = None,
    r: FloatArray | None = None,
) -> UIO:
    """Design the UIO decoupled from ``E``.

    Parameters
    ----------
    phi : (n, n) discrete transition. c : (m, n) outputs. e : (n, q) unknown-input map.
    q : (n, n) process covariance for the Kalman gain (default ``I``); r : (m, m) (default ``I``).
    """
    phi = np.asarray(phi, dtype=float)
    c = np.asarray(c, dtype=float)
    e = np.asarray(e, dtype=float)
    h, t = check_existence(phi, c, e)
    a1 = t @ phi
    n, n_out = phi.shape[0], c.shape[0]
    qq = np.eye(n) if q is None else q
    rr = np.eye(n_out) if r is None else r
    try:
        k1, _ = steady_state_gain(a1, c, qq, rr)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"no UIO: Riccati equation for K1 failed ({exc})") from exc
    f = a1 - k1 @ c
    rho = float(np.abs(np.linalg.eigvals(f)).max())
    if rho >= 1:
        raise DesignError(f"no UIO: F = T Phi - K1 C has spectral radius {rho:.6g} >= 1")
    k2 = f @ h
    return UIO(H=h, T=t, A1=a1, F=f, K1=k1, K2=k2, K=k1 + k2, C=c)


def uio_step(
    uio: UIO, z: FloatArray, y: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One observer tick.

    Parameters
    ----------
    z : (n,) observer state at t. y : (m,) outputs at t. w : (n,) known input at t.

    Returns
    -------
    z_next : (n,), x_hat : (n,) estimate at t, r : (m,) residual at t.
    """
    x_hat = z + uio.H @ y
    r = y - uio.C @ x_hat
    z_next = uio.F @ z + uio.T @ w + uio.K @ y
    return z_next, x_hat, r
