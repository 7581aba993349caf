"""Sequential detection on the whitened innovations: a window-limited mixture CUSUM.

The one-shot chi-square test (:mod:`agents.filters`) looks at one tick; a small mean shift
of the innovation (a bias of a few sensor-noise std, a slow ramp, a weak node attack) stays
below its threshold for ever. This test accumulates evidence over time (docs/detection.md,
"Sequential test").

Per filter, ``z_t = W_t e_t`` is the innovation whitened by its covariance
(``W_t' W_t = S_t^-1``, so ``z_t' z_t`` is the one-shot statistic): under the model the
``z_t`` are independent ``N(0, I_d)``, ``d = dof``. Against a mean shift ``mu`` from some
tick ``tau`` on, with ``mu ~ N(0, c I_d)`` (normal mixture over the unknown direction and
size, ``c = shift^2 / d``: a shift of Mahalanobis norm ``shift`` on average), the
likelihood ratio of the ``N = n - tau + 1`` last innovations is, with ``V = sum z_t``::

    Lambda(tau, n) = c / (2 (1 + N c)) |V|^2 - d/2 ln(1 + N c)

``exp(Lambda(tau, .))`` is a nonnegative martingale of mean 1 under the model, so by
Ville's inequality a given start ``tau`` ever reaches ``h`` with probability at most
``e^-h``; the test raises when ``max over tau`` in the last ``window`` ticks of
``Lambda`` reaches ``h``. Over ``n`` ticks at most ``n`` starts can cross, so the expected
number of false crossings of one filter per tick is at most ``e^-h`` (equivalently its
average run length to a false alarm is at least ``e^h`` ticks, Lorden 1971). With ``F``
filters in the swarm at ``rate_hz``, a stated rate of ``gamma`` false crossings per hour
over the whole swarm gives::

    h = ln(F * rate_hz * 3600 / gamma)

A zero-mean attack (noise on a broadcast) leaves the mean alone and raises the variance
of the components it enters. Beside the mixture, per filter and whitened component ``j``
a Page CUSUM of the exact log-likelihood ratio of ``N(0, rho)`` against ``N(0, 1)``::

    g_j <- max(0, g_j - ln(rho) / 2 + (1 - 1 / rho) z_j^2 / 2)

(:class:`ScaleCusum`; ``rho`` the stated variance ratio) crosses ``h`` from a given start
with probability at most ``e^-h`` too (Wald's likelihood-ratio martingale). It is capped
just above ``h`` (the first crossing, hence the bound, is unchanged): uncapped, a large
transient (the saturated convergence from a random start, a removal) would leave it far
above ``h`` for a long time (it falls by ``ln(rho)/2 - (1 - 1/rho)/2`` = 0.22 per tick
under the model), where the mixture forgets after its window. With both tests
every filter runs ``1 + d`` statistics (observer i's ``deg(i)`` filters have
``d = 2 deg(i) axes``), so the swarm has ``n = sum_i deg(i) (1 + 2 deg(i) axes)`` and
``h = ln(n rate_hz 3600 / gamma)`` keeps the whole swarm at ``gamma``
(:func:`swarm_statistics`).

A filter that restarts (or is not tested, or not warm yet) starts its sums afresh.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

_add, _subtract, _multiply = np.add, np.subtract, np.multiply
_maximum, _minimum, _max_reduce, _einsum = np.maximum, np.minimum, np.maximum.reduce, np.einsum


UNDECIDED_FRACTION = 0.5
"""A filter whose sequential statistic is between this fraction of ``h`` and ``h`` is
undecided: not above, and no evidence of decoupling either (two filters that both see an
anomaly accumulate it at different speeds; the slower one is not "below" while it
catches up). Under the model a start reaches ``h / 2`` with probability ``<= e^(-h/2)``
(~1e-4 at the swarms' h ~ 20): a decoupled filter is rarely undecided. The one-shot test's
band is the same: a chi-square statistic between its quantile at ``p ** UNDECIDED_FRACTION``
and its threshold (at ``p``; ``agents.filters.FilterDesign.undecided_chi2``) is undecided
too (p = 1e-9, 8 dof: 34.6 to 58.3), so that of two filters seeing one onset, the one
that is a tick slower is not taken for decoupled (docs/detection.md, "The weak bias in
gusts")."""


def swarm_statistics(degrees: Iterable[int], axes: int) -> int:
    """The sequential statistics of a swarm whose observers have these degrees: per filter
    the mixture and one variance CUSUM per component, ``sum_i deg(i) (1 + 2 deg(i) axes)``."""
    return sum(d * (1 + 2 * d * axes) for d in degrees)


CAP_MARGIN = 1e-9
"""The variance CUSUMs are capped at ``h (1 + CAP_MARGIN)``: above ``h`` after rounding."""


def sequential_threshold(n_filters: int, rate_hz: float, false_alarms_per_hour: float) -> float:
    """``h = ln(n rate_hz 3600 / gamma)``: the level at which ``n`` sequential statistics
    (:func:`swarm_statistics`) raise at most ``gamma`` false crossings per hour together
    (union bound)."""
    if false_alarms_per_hour <= 0.0:
        raise ValueError(f"false_alarms_per_hour must be > 0, got {false_alarms_per_hour}")
    return math.log(max(1, n_filters) * rate_hz * 3600.0 / false_alarms_per_hour)


def window_ticks(window_s: float, rate_hz: float) -> int:
    """The longest run of innovations one statistic sums, in ticks (>= 1)."""
    return max(1, round(window_s * rate_hz))


class ScaleCusum:
    """Page CUSUMs of a variance increase (ratio ``rho``), one per whitened component of
    each of ``F`` filters; the statistic of a filter is the largest of its ``d``."""

    def __init__(self, filters: int, dof: int, ratio: float, cap: float = math.inf) -> None:
        if ratio <= 1.0:
            raise ValueError(f"variance ratio must be > 1, got {ratio}")
        self._cap = cap
        self._drift = -0.5 * math.log(ratio)
        self._gain = 0.5 * (1.0 - 1.0 / ratio)
        self._g = np.zeros((filters, dof))
        self._step = np.zeros((filters, dof))
        self.last = np.zeros(filters)

    @classmethod
    def stacked(cls, g: FloatArray, like: ScaleCusum) -> ScaleCusum:
        """The CUSUMs whose sums are ``g`` (F', d): several banks' rows, stacked, with the
        variance ratio and cap of ``like``; its :meth:`update` updates ``g`` in place
        (:mod:`agents.bank_batch`)."""
        new = cls.__new__(cls)
        new._cap, new._drift, new._gain = like._cap, like._drift, like._gain
        new._g, new._step, new.last = g, np.empty_like(g), np.zeros(len(g))
        return new

    def reset(self) -> None:
        self._g[:] = 0.0
        self.last[:] = 0.0

    def update(self, z: FloatArray, valid: BoolArray | None = None) -> FloatArray:
        """Add ``z`` (F, d); filters not ``valid`` restart. Returns the statistic (F,)."""
        g, step = self._g, self._step
        _multiply(z, z, out=step)  # in place, ufuncs only: a few microseconds a tick
        _multiply(step, self._gain, out=step)
        _add(step, self._drift, out=step)
        _add(g, step, out=g)
        _maximum(g, 0.0, out=g)
        _minimum(g, self._cap, out=g)
        if valid is not None and not valid.all():
            g[~valid] = 0.0
        out: FloatArray = _max_reduce(g, axis=1)
        self.last = out
        return out


class MixtureCusum:
    """The window-limited normal-mixture CUSUM of ``F`` filters with ``d`` dof each.

    Parameters
    ----------
    filters : int  F.
    dof : int  d: length of each whitened innovation.
    shift : float  the mean shift (Mahalanobis norm) the mixture is centred on.
    window : int  longest run summed, ticks.

    The sums of the ``N`` newest innovations, ``N = 1..window``, are kept running: one
    ring slot per start tick holds the sum from that tick to now (every slot takes the new
    innovation, the oldest slot starts afresh with it), so a tick costs a few whole-array
    operations whatever the window; the slot that started ``N`` ticks ago carries the
    coefficients of ``N`` (tables by ring position).
    """

    def __init__(self, filters: int, dof: int, shift: float, window: int) -> None:
        self.filters = filters
        self.dof = dof
        self.window = w = max(1, int(window))
        c = shift**2 / max(1, dof)
        n = np.arange(1, w + 1, dtype=float)
        a = c / (2.0 * (1.0 + n * c))
        b = 0.5 * dof * np.log1p(n * c)
        ages = (np.arange(w)[:, None] - np.arange(w)[None, :]) % w  # [pos, slot]: N - 1
        self._a = a[ages][:, :, None]  # (W positions, W slots, 1)
        self._b = b[ages][:, :, None]
        self._n = ages + 1  # [pos, slot]: N
        self._by_pos = [(self._a[p], self._b[p], self._n[p][:, None]) for p in range(w)]
        """Per ring position, views of its rows of the tables (a, b, N as a column)."""
        self._sums = np.zeros((w, filters, dof))
        self._pos = 0
        self.count = np.zeros(filters, dtype=np.intp)
        """Innovations summed per filter since its last reset (at most ``window``)."""
        self._full = False
        """Every ``count`` is ``window`` (then a tick with every filter valid leaves them)."""
        self.last = np.zeros(filters)
        """The statistic of the last :meth:`update` (0 for a filter without history)."""

    def reset(self) -> None:
        self.count[:] = 0
        self._full = False
        self.last[:] = 0.0

    def update(self, z: FloatArray, valid: BoolArray | None = None) -> FloatArray:
        """Add this tick's whitened innovations ``z`` (F, d); filters not ``valid`` restart
        (their history is dropped, their statistic is 0). Returns the statistic (F,):
        ``max over N <= count`` of ``Lambda``."""
        w = self.window
        self._pos = pos = (self._pos + 1) % w
        sums = self._sums
        _add(sums, z, out=sums)  # every running start takes this tick's innovation
        sums[pos] = z  # and the oldest start gives way to a new one
        count = self.count
        if not self._full or valid is not None:  # (else every count stays at the window)
            count_innovation(count, w, valid)
            self._full = bool(count.min() >= w)
        lam = _einsum("wfd,wfd->wf", sums, sums)
        a, b, n = self._by_pos[pos]
        _multiply(lam, a, out=lam)
        _subtract(lam, b, out=lam)
        if not self._full:
            mask_unsummed(lam, n, count)
        out: FloatArray = _max_reduce(lam, axis=0)
        _maximum(out, 0.0, out=out)
        self.last = out
        return out


def count_innovation(count: IntArray, window: int, valid: BoolArray | None) -> None:
    """:class:`MixtureCusum`'s counts after one more innovation, in place: each one more,
    at most ``window``; filters not ``valid`` restart at 0. ``count`` (F,) or several
    banks' (K, F) stacked (:mod:`agents.bank_batch`), ``valid`` of its shape."""
    count += 1
    _minimum(count, window, out=count)
    if valid is not None and not valid.all():
        count[~valid] = 0


def mask_unsummed(lam: FloatArray, n: IntArray, count: IntArray) -> None:
    """``-inf`` in the statistics ``lam`` (window, *count's shape) of the sums longer than
    their filter's count (a filter (re)started within the window: only its own sums);
    ``n`` (window, 1): each ring slot's sum length at this position."""
    lam[n.reshape(n.shape[:1] + (1,) * count.ndim) > count] = -np.inf
