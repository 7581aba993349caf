"""The textbook UIO (Chen & Patton 1999), a reference for the tests: no agent runs it.

System ``x[t+1] = Phi x[t] + w + E d[t]``, ``y = C x``. Observer::

    z[t+1] = F z[t] + T w + K y[t],   x_hat = z + H y,   r = y - C x_hat

with ``(H C - I) E = 0``, ``T = I - H C``, ``A1 = T Phi``, ``F = A1 - K1 C`` stable,
``K2 = F H``, ``K = K1 + K2``. Then ``e = x - x_hat`` obeys ``e[t+1] = F e[t]`` whatever
``d`` does. Existence (:func:`agents.uio.check_existence`): ``rank(C E) = rank(E)`` and
``(C, A1)`` detectable.

Gain choice: ``K1`` is the steady-state Kalman (Riccati) gain of ``(A1, C)`` for the
process / measurement covariances ``Q``, ``R`` (and cross covariance ``M``), solved with
scipy. With the whole block of node k decoupled, this is exactly the steady state of the
reduced filter the monitor runs (:mod:`agents.monitor` designs it, :mod:`agents.bank` runs
it; ``tests/test_agents_uio.py`` checks both against this module).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.errors import DesignError
from agents.uio import check_existence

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
    import scipy.linalg  # a reference: keeps scipy off an agent's start-up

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
