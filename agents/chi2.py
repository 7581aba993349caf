"""Chi-square tail and its inverse in closed form (no scipy on an agent's start-up path).

The thresholds of the monitor (``agents.monitor``) and of the kinematic check
(``agents.kinematics``) are chi-square quantiles at a false-alarm probability
of about 1e-9. ``scipy.special.chdtri`` gives them, but importing scipy costs an
agent process ~25 MB of resident memory and ~0.25 s of start-up; these two
functions are all it needs.

For integer degrees of freedom ``k`` the survival function has a finite series
(Abramowitz & Stegun 26.4.4 and 26.4.5)::

    even k:  Q(x; k) = exp(-x/2) * sum_{j=0}^{k/2-1} (x/2)^j / j!
    odd k:   Q(x; k) = erfc(sqrt(x/2))
                       + exp(-x/2) * sum_{j=0}^{(k-3)/2} (x/2)^(j+1/2) / Gamma(j+3/2)

The terms are summed in log space, so ``x`` of several thousand does not
underflow. The inverse is a bisection on ``log Q`` (monotone in ``x``) to
within a few ulps.
"""

from __future__ import annotations

import functools
import math

_LOG_TINY = -745.0
"""log of the smallest positive double (about): below it a tail is 0."""


def _logsumexp(values: list[float]) -> float:
    if not values:
        return -math.inf
    top = max(values)
    if top == -math.inf:
        return top
    return top + math.log(math.fsum(math.exp(v - top) for v in values))


def log_survival(x: float, dof: int) -> float:
    """``log P(X > x)`` for ``X ~ chi2(dof)``, ``dof`` a positive integer."""
    if dof < 1 or int(dof) != dof:
        raise ValueError(f"dof must be a positive integer, got {dof}")
    if x <= 0.0:
        return 0.0
    half = 0.5 * x
    log_half = math.log(half)
    logs: list[float] = []
    if dof % 2 == 0:
        for j in range(dof // 2):
            logs.append(-half + j * log_half - math.lgamma(j + 1.0))
    else:
        erfc = math.erfc(math.sqrt(half))
        if erfc > 0.0:
            logs.append(math.log(erfc))
        else:  # erfc(z) ~ exp(-z^2) / (z sqrt(pi)) far in the tail
            z = math.sqrt(half)
            logs.append(-half - math.log(z * math.sqrt(math.pi)))
        for j in range((dof - 1) // 2):
            logs.append(-half + (j + 0.5) * log_half - math.lgamma(j + 1.5))
    return min(0.0, _logsumexp(logs))


def survival(x: float, dof: int) -> float:
    """``P(X > x)`` for ``X ~ chi2(dof)``."""
    return math.exp(log_survival(x, dof))


@functools.lru_cache(maxsize=256)  # every agent asks for the same few (~1 ms each)
def inverse_survival(dof: int, p: float) -> float:
    """The ``x`` with ``P(X > x) = p`` for ``X ~ chi2(dof)`` (scipy's ``chdtri(dof, p)``).

    Parameters
    ----------
    dof : int
        Degrees of freedom, a positive integer.
    p : float
        Tail probability, ``0 < p < 1``.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"tail probability must be in (0, 1), got {p}")
    target = math.log(p)
    if target < _LOG_TINY:
        raise ValueError(f"tail probability {p} is below what a double resolves")
    lo, hi = 0.0, max(1.0, float(dof))
    while log_survival(hi, dof) > target:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if log_survival(mid, dof) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
