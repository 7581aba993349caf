"""Online estimate of the airframe's ``alpha``, ``beta`` from an agent's own trajectory.

The monitors model every vehicle with the scenario's ``alpha``, ``beta`` (SPEC §2). A real
airframe differs (model error, ``[vehicle] true_alpha`` / ``true_beta`` in the emulator);
the swarm's vehicles share the airframe, and each agent knows its OWN vehicle exactly: its
believed state every tick and the command it applied. Per axis, the velocity row of the
exact ZOH step is linear in the features ``f = [p, v, u]`` of the tick::

    v[t+1] = c(alpha, beta) . f[t] + (noise)

so around the scenario's model ``theta0 = (alpha0, beta0)`` the residual
``r = v[t+1] - c(theta0) . f[t]`` is ``(D f[t]) . (theta - theta0)`` to first order, with
``D = dc / dtheta`` (2, 3) (central differences of the ZOH at ``theta0``), plus, when the
filters carry a common-mode acceleration (wind, :func:`agents.filters.common_mode_on`), a
constant per axis ``Bd1[1] w_axis`` that the estimate takes as a nuisance parameter. The
running sums of ``g g'`` over ``g = [p, v, u, 1, r]`` per axis are the whole state (a
(axes, 5, 5) array: O(1) per tick); the least-squares estimate, its covariance and the
tests come out of them at a check.

The residual's variance is the monitors' own noise model: ``Bd1[1]^2 accel_var`` (process
noise and the declared gusts' white bound) plus the rounding of the two velocities and the
position term (:mod:`agents.noise`). Checks run from ``W`` (the first bank's warm-up) at a
fixed relative growth of the data (:data:`CHECK_RATIO`), at the monitor's per-test
false-alarm probability ``p``. With ``theta_hat`` the estimate, ``P`` its covariance and
``theta_m`` the model in use, the model changes when all of these hold:

* **significant** (the first change only): ``G = (theta_hat - theta0)' P^-1 (theta_hat -
  theta0)`` is above the chi-square(2) quantile at ``p``: the estimate differs from the
  scenario's model by more than its own uncertainty (at most ``p`` per check when the
  vehicle flies the model: the monitors then stay bit-identical), and a model error is
  established;
* **closer**: for ``alpha`` or ``beta``, ``z^2 = (theta_hat_c - theta_m,c)^2 / P_cc`` is
  above :data:`REFINE_Z2` = 2, where the estimate's expected squared error (``P_cc``) is
  below the model's (estimated by ``(z^2 - 1) P_cc``);
* **consistent**: the fit's residual sum of squares over the variance is below the
  chi-square(n - k) quantile at ``p`` (Wilson-Hilferty): the fitted ``alpha``, ``beta``
  explain the trajectory at the declared noise. A disturbance not of this form
  (saturation, a node attack on this vehicle, unmodelled wind) fails it: the estimate
  then stops for good and the model returns to the scenario's (a fresh start would fit
  a short stretch of that disturbance);
* **stable**: the scenario's gains stabilise the swarm under the new model (Fax-Murray,
  :func:`agents.stability.fax_murray`), as they do the swarm that flies.

The new model takes the "closer" parameters and keeps the other at the model's value, the
taken one then at its estimate given that value (the conditional mean): early in a flight
one of them is well determined and the other is not (large positions, small velocities, or
the reverse), and adopting the poor one would replace a small model error by a larger one.
After the first change the model is looked at again each time the samples have grown by
:data:`REFINE_GROWTH` since the last look (without ``G``), so it tracks the estimate to
within about its shrinking std, at a logarithmic number of redesigns.

Samples are taken only on ticks whose command this agent can recompute exactly from the
step's inputs (every neighbour of the control's graph fresh and not held, no pending bank
switch, the agent not removed); the command is the consensus law on those inputs, summed
in neighbour order, plus this agent's own held-data correction (realtime). So the estimate
is a function of the supervisor's inputs alone: live, lockstep and replay compute the same
numbers. No neighbour data enters but through the command, which this agent applied:
an attacker on the mesh cannot steer the estimate (docs/detection.md, "Model error").
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from agents.chi2 import inverse_survival
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.filters import common_mode_on
from agents.formation import gain_matrix, offset_state, swarm_graph, swarm_offsets
from agents.graph import Graph
from agents.model import axis_discrete
from agents.noise import noise_model
from agents.stability import fax_murray

FloatArray = NDArray[np.float64]

_add_reduce = np.add.reduce
_subtract = np.subtract

FEATURES = 3
"""``[p, v, u]`` per axis."""
_ONE, _RES = FEATURES, FEATURES + 1
"""Columns of the constant and of the residual in the per-axis moments."""
DIFF_STEP = 1e-6
"""Step of the central differences of the ZOH coefficients in ``alpha``, ``beta``."""
RANK_TOL = 1e-12
"""Relative eigenvalue floor of the normal matrix: below it the estimate is not made."""
CHECK_RATIO = 1.05
"""The checks' schedule: the next check at ``max(t + 1, ceil(t * CHECK_RATIO))`` (every tick
while the estimate is young, then at a fixed relative growth of the data)."""
REFINE_Z2 = 2.0
"""A parameter's estimate replaces the model's value when its departure has ``z^2`` above
2: there the estimate's expected squared error (``s^2``) is below the model's (estimated
by ``(z^2 - 1) s^2``)."""
REFINE_GROWTH = 1.5
"""After the first change, the model is looked at again each time the samples have grown
by this factor since the last look (a redesign restarts the filters: a logarithmic number
of them, the gaps growing with the flight, so a running attack keeps the latency between
them)."""
EXACT_CHI2_DOF = 30
"""Up to this many dof the fit's bound is the exact quantile, above Wilson-Hilferty."""
QUICK_MARGIN = 1e-3
"""A check decides "no change" without the exact fit (:meth:`AirframeEstimate._quick_verdict`)
only when every statistic of its 2-parameter fit, worked out in plain floats, is farther
than this fraction from its threshold, ..."""
QUICK_CONDITION = 1e-6
"""... the normal matrix's eigenvalues are within this ratio (so the plain and the LAPACK
forms agree to ~1e-9 relative), and the fit removes less than ``1 - QUICK_MARGIN`` of the
residual sum (no cancellation). Otherwise the check runs exactly (LAPACK), as always."""
QUICK_SINGULAR = 1e-14
"""Below this eigenvalue ratio (in plain floats, to within a few 1e-16) the exact rank test
(:data:`RANK_TOL`, 100 times larger) certainly fails: the check makes no fit (a formation
that starts on station and holds still)."""
_EXACT, _NO_FIT, _NO_CHANGE = "exact", "no fit", "no change"
"""What :meth:`AirframeEstimate._quick_verdict` found a check to be."""
BLOCK = 256
"""Samples kept raw (own states, the neighbours' states, the correction) before they are
folded into the sums in one vectorised pass (and at every check): a tick costs a few
copies, not the command and the sums' dozen small numpy calls."""


def velocity_row(vehicle: VehicleConfig, rate_hz: float) -> FloatArray:
    """``c`` (3,): ``v[t+1] = c . [p, v, u]`` of the exact ZOH step of ``vehicle``."""
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    return np.array([ad1[1, 0], ad1[1, 1], bd1[1, 0]])


def _with_theta(vehicle: VehicleConfig, theta: FloatArray) -> VehicleConfig:
    """``vehicle`` with ``(alpha, beta) = theta``."""
    return replace(vehicle, alpha=float(theta[0]), beta=float(theta[1]))


@functools.lru_cache(maxsize=256)
def chi2_upper(dof: int, p: float) -> float:
    """The chi-square(dof) quantile with tail ``p``: exact up to :data:`EXACT_CHI2_DOF`
    dof, Wilson-Hilferty above (within a few per cent there, far below what separates a
    consistent fit from an inconsistent one); memoised per process."""
    if dof <= EXACT_CHI2_DOF:
        return inverse_survival(dof, p)
    z = math.sqrt(inverse_survival(1, 2.0 * p))  # the standard normal's upper quantile
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


class AirframeEstimate:
    """One agent's running estimate of its airframe's ``(alpha, beta)`` (module text).

    Parameters
    ----------
    agent_id : int
    swarm, vehicle, monitor : the scenario's records (``vehicle``: the model).
    rate_hz : float
    first_check : int  the first check tick (the first bank's warm-up); later checks on
        the schedule of :data:`CHECK_RATIO`.
    graph : the swarm's graph (default: the scenario's).
    """

    def __init__(self, agent_id: int, swarm: SwarmConfig, vehicle: VehicleConfig,
                 monitor: MonitorConfig, rate_hz: float, first_check: int,
                 graph: Graph | None = None) -> None:
        self.agent_id = agent_id
        self.graph = swarm_graph(swarm) if graph is None else graph
        """The graph the samples are taken on (the swarm's: none after a removal)."""
        self.axes = swarm.axes
        self.rate_hz = rate_hz
        self.vehicle = vehicle
        self.theta0 = np.array([vehicle.alpha, vehicle.beta])
        self.model = vehicle
        """The vehicle record the monitors use now (the scenario's until a redesign)."""
        self.theta = self.theta0.copy()
        """``(alpha, beta)`` of :attr:`model`."""
        self._c0 = velocity_row(vehicle, rate_hz)
        diff = np.empty((2, FEATURES))
        for i in range(2):
            step = np.zeros(2)
            step[i] = DIFF_STEP
            up, down = (_with_theta(vehicle, self.theta0 + s) for s in (step, -step))
            diff[i] = (velocity_row(up, rate_hz) - velocity_row(down, rate_hz)) / (2 * DIFF_STEP)
        self._diff = diff
        self._diff_rows = tuple(tuple(float(v) for v in row) for row in diff)
        noise = noise_model(swarm, vehicle, rate_hz)
        ad1, bd1 = axis_discrete(vehicle, rate_hz)
        self.residual_var = float(bd1[1, 0] ** 2 * noise.accel_var
                                  + (1.0 + ad1[1, 1] ** 2) * noise.vel_var
                                  + ad1[1, 0] ** 2 * noise.pos_var)
        """Variance of one residual ``r`` under the model (per axis and tick)."""
        self.intercept = common_mode_on(monitor, vehicle)
        """The fit carries a constant acceleration per axis (the filters' common mode)."""
        self.p = monitor.false_alarm_probability
        self.significance = inverse_survival(2, self.p)
        """The chi-square(1) quantile at ``p / 2``: a parameter departs from the scenario's
        model significantly when its ``z^2`` is above it (both together: at most ``p`` per
        check under the model)."""
        self._moments = np.zeros((self.axes, FEATURES + 2, FEATURES + 2))
        self.samples = 0
        """Ticks (pairs t, t+1) in the sums; each gives ``axes`` residuals."""
        self.next_check = max(1, first_check)
        self._refine_at = 0
        """Samples at which the next refinement is looked at (after the first change)."""
        self.discarded: int | None = None
        """The tick at which the estimate stopped (the fit inconsistent), or None."""
        self.redesigns: list[tuple[int, float, float]] = []
        """(tick, alpha, beta) of every change of :attr:`model`."""
        self._last_check: dict[str, float] | None = None
        self._last_quick: tuple[int, FloatArray, int, FloatArray] | None = None
        """(tick, sums, samples, model) of the last check when it was decided without the
        exact fit (:attr:`last_check` works that one out when asked)."""
        self._gain = gain_matrix(vehicle, swarm.axes)
        offsets = swarm_offsets(swarm)
        self._h = {j: offset_state(offsets[j - 1]) for j in swarm.ids}
        self._pending: tuple[FloatArray, FloatArray | None,
                             Sequence[FloatArray] | None] | None = None
        """(own state, the command or None, the neighbours' states or None) of the previous
        tick, waiting for this tick's state."""
        self._xs: list[FloatArray] = []
        """Raw samples not folded yet (at most :data:`BLOCK`, folded in one vectorised pass
        and at every check), by reference: the own state of each sample's first tick ..."""
        self._nbs: list[Sequence[FloatArray] | None] = []
        """... its neighbours' states (control order; None: its command was given) ..."""
        self._nxs: list[FloatArray] = []
        """... and the next own state."""
        self._raw_u = np.zeros((BLOCK, self.axes))
        self._raw_given = np.zeros(BLOCK, dtype=bool)
        """Samples whose command was given (:meth:`observe`), not the consensus law's."""
        self._any_given = False
        self._raw_du = np.zeros((BLOCK, self.axes))
        self._raw = 0
        self._raw_ids: tuple[int, ...] = ()
        """The neighbours of the raw samples (the control's, fixed until a removal)."""
        self._offs = np.zeros((1, 0, 2 * self.axes))
        """(1, deg, n) the formation offsets of :attr:`_raw_ids`."""
        self._gain_t = self._gain.T
        self._any_du = False
        self._g = np.empty((BLOCK, self.axes, FEATURES + 2))
        """The fold's ``g`` rows; its constant column stays 1.0."""
        self._g[:, :, _ONE] = 1.0

    def observe(self, own_state: FloatArray, command: FloatArray | None,
                own_correction: FloatArray | None = None) -> None:
        """This tick's own believed state (n,) and the command (axes,) applied this tick
        (None: not known exactly, no sample starts here); ``own_correction``: this agent's
        ``du`` of the previous tick (realtime held data), added to that tick's command.
        Completes the previous tick's sample."""
        self._observe(own_state, command, None, own_correction)

    def observe_consensus(self, own_state: FloatArray, neighbours: Sequence[int],
                          values: Sequence[FloatArray] | None,
                          own_correction: FloatArray | None = None) -> None:
        """:meth:`observe` with the command this tick's consensus law gives on the states
        ``values`` of ``neighbours`` (the control's, in its order; None: not known
        exactly), computed with the others when the samples are folded (:meth:`_fold`): a
        tick costs a few list appends. The arrays are kept (by reference) until then: the
        caller must not change them afterwards (as :meth:`agents.bank.Bank.step_values`)."""
        if values is None:
            self._observe(own_state, None, None, own_correction)
            return
        ids = tuple(neighbours)
        if ids != self._raw_ids:
            self._fold()  # (the raw block holds one neighbour set)
            self._raw_ids = ids
            self._offs = np.array([self._h[j] for j in ids], dtype=np.float64).reshape(
                1, len(ids), 2 * self.axes)
        self._observe(own_state, None, values, own_correction)

    def _observe(self, own_state: FloatArray, command: FloatArray | None,
                 values: Sequence[FloatArray] | None,
                 own_correction: FloatArray | None) -> None:
        if self.discarded is not None:
            return
        pending = self._pending
        if pending is not None:
            k = self._raw
            x, u, nbr = pending
            self._xs.append(x)
            self._nbs.append(nbr)
            if nbr is None:
                self._raw_u[k] = u
                self._raw_given[k] = True
                self._any_given = True
            if own_correction is not None:
                self._raw_du[k] = own_correction
                self._any_du = True
            self._nxs.append(own_state)
            self._raw = k + 1
            if k + 1 == BLOCK:
                self._fold()
        self._pending = (None if command is None and values is None
                         else (own_state, command, values))

    def _fold(self) -> None:
        """Add the raw samples to the sums: per sample and axis ``g = [p, v, u, 1, r]``."""
        k = self._raw
        if not k:
            return
        x = np.array(self._xs, dtype=np.float64)  # (k, n)
        nx = np.array(self._nxs, dtype=np.float64)
        ids = self._raw_ids
        given = self._raw_given[:k] if self._any_given else None
        if ids and (given is None or not given.all()):
            nbs = self._nbs
            if given is not None:  # a given command's sample has no neighbours' states
                zero = [np.zeros(x.shape[1])] * len(ids)
                nbs = [zero if nb is None else nb for nb in nbs]
            nb = np.array(nbs, dtype=np.float64).reshape(k, len(ids), -1)  # (k, deg, n)
            me = self._h[self.agent_id]
            # the consensus command: the sum over the neighbours of (own - h_me) - (x_j - h_j)
            acc = ((x - me)[:, None, :] - (nb - self._offs)).sum(axis=1)
            consensus = acc @ self._gain_t / len(ids)
            if given is None:  # every command the consensus law's (the usual case)
                u = consensus
            else:
                u = self._raw_u[:k].copy()
                u[~given] = consensus[~given]
        else:
            u = self._raw_u[:k].copy()
        u += self._raw_du[:k]
        g = self._g[:k]  # (contiguous, its constant column already 1.0)
        g[:, :, :2] = x.reshape(k, self.axes, 2)  # [p, v] of each axis
        g[:, :, 2] = u
        _subtract(nx[:, 1::2], g[:, :, :FEATURES] @ self._c0, out=g[:, :, _RES])
        self._moments += np.einsum("kai,kaj->aij", g, g)
        self.samples += k
        if self._any_du:
            self._raw_du[:k] = 0.0
            self._any_du = False
        if self._any_given:
            self._raw_given[:k] = False
            self._any_given = False
        self._xs, self._nbs, self._nxs = [], [], []
        self._raw = 0

    def stop(self) -> None:
        """No sample completes from the pending tick (the agent's control changed)."""
        self._pending = None
        self._fold()

    @property
    def last_check(self) -> dict[str, float] | None:
        """What the last check that made a fit computed (``alpha``, ``beta``, their std,
        ``G``, the fit's chi-square and its bound), exactly: for the docs and the tests."""
        quick = self._last_quick
        if quick is not None:
            tick, moments, samples, theta = quick
            fit = self._fit(moments, samples)
            assert fit is not None  # (_quick_verdict saw a well-conditioned fit)
            self._last_check = self._record(tick, theta, fit)[0]
            self._last_quick = None
        return self._last_check

    def due(self, tick: int) -> bool:
        return self.discarded is None and tick >= self.next_check

    def check(self, tick: int) -> VehicleConfig | None:
        """The check of ``tick`` (call when :meth:`due`): the new model when the estimate is
        significant and consistent (module text), else None. Schedules the next check."""
        self._fold()
        while self.next_check <= tick:
            self.next_check = max(self.next_check + 1,
                                  math.ceil(self.next_check * CHECK_RATIO))
        refining = self.model is not self.vehicle
        if refining:
            if self.samples < self._refine_at:
                return None
            self._refine_at = math.ceil(REFINE_GROWTH * self.samples)
        quick = _EXACT if self.intercept else self._quick_verdict(refining)
        if quick == _NO_CHANGE:
            self._last_quick = (tick, self._moments.copy(), self.samples, self.theta)
            return None
        if quick == _NO_FIT:
            return None
        fit = self._fit(self._moments, self.samples)
        if fit is None:
            return None
        theta, cov_ab, chi2_fit, dof = fit
        self._last_check, z2 = self._record(tick, self.theta, fit)
        self._last_quick = None
        g_stat, bound = self._last_check["G"], self._last_check["fit_bound"]
        if chi2_fit > bound:
            return self._discard(tick)
        free = z2 > REFINE_Z2
        if not (free.any() and (refining or g_stat > self.significance)):
            return None
        # the free parameters: their estimate given the others at the model's values
        fixed = ~free
        new = theta.copy()
        if fixed.any():
            f, c = int(np.flatnonzero(free)[0]), int(np.flatnonzero(fixed)[0])
            new[f] = theta[f] + cov_ab[f, c] / cov_ab[c, c] * (self.theta[c] - theta[c])
            new[c] = self.theta[c]
        if not fax_murray(self.graph, _with_theta(self.vehicle, new), self.rate_hz).stable:
            return None  # the scenario's gains stabilise the swarm that flies: not this model
        self.theta = new
        self.model = _with_theta(self.vehicle, self.theta)
        self.redesigns.append((tick, float(self.theta[0]), float(self.theta[1])))
        self._refine_at = math.ceil(REFINE_GROWTH * self.samples)
        return self.model

    def _record(self, tick: int, model: FloatArray,
                fit: tuple[FloatArray, FloatArray, float, int]
                ) -> tuple[dict[str, float], FloatArray]:
        """The check's record (:attr:`last_check`) of ``fit`` against the model's ``(alpha,
        beta)`` ``model``, and each parameter's ``z^2``."""
        theta, cov_ab, chi2_fit, dof = fit
        delta = theta - model
        g_stat = float(delta @ np.linalg.solve(cov_ab, delta))
        z2 = delta * delta / np.diag(cov_ab)
        return {
            "tick": tick, "alpha": float(theta[0]), "beta": float(theta[1]),
            "alpha_std": math.sqrt(cov_ab[0, 0]), "beta_std": math.sqrt(cov_ab[1, 1]),
            "G": g_stat, "fit_chi2": chi2_fit, "fit_bound": chi2_upper(dof, self.p),
            "dof": dof,
        }, z2

    def _quick_verdict(self, refining: bool) -> str:
        """How the check (without the constant of :attr:`intercept`: the 2-parameter fit)
        ends for certain, from its fit worked out in plain floats (a 2 x 2 system):
        :data:`_NO_FIT` when the data certainly do not determine it (:data:`QUICK_SINGULAR`);
        :data:`_NO_CHANGE` when it is well conditioned and consistent, and its ``G`` (not
        ``refining``) or every ``z^2`` is below its threshold, each by
        :data:`QUICK_MARGIN`. Rounding then cannot move the exact fit (LAPACK,
        :meth:`_fit`) across a threshold: its decision is the same. Else :data:`_EXACT`:
        the exact check decides."""
        n_res = self.axes * self.samples
        if n_res <= 2:
            return _EXACT
        (d00, d01, d02), (d10, d11, d12) = self._diff_rows
        n00 = n01 = n11 = r0 = r1 = rss0 = 0.0
        for f in self._moments.tolist():  # per axis: D F D', D f_r, f_rr
            f0, f1, f2 = f[0], f[1], f[2]
            a0 = d00 * f0[0] + d01 * f1[0] + d02 * f2[0]
            a1 = d00 * f0[1] + d01 * f1[1] + d02 * f2[1]
            a2 = d00 * f0[2] + d01 * f1[2] + d02 * f2[2]
            n00 += a0 * d00 + a1 * d01 + a2 * d02
            n01 += a0 * d10 + a1 * d11 + a2 * d12
            n11 += ((d10 * f0[0] + d11 * f1[0] + d12 * f2[0]) * d10
                    + (d10 * f0[1] + d11 * f1[1] + d12 * f2[1]) * d11
                    + (d10 * f0[2] + d11 * f1[2] + d12 * f2[2]) * d12)
            r0 += d00 * f0[_RES] + d01 * f1[_RES] + d02 * f2[_RES]
            r1 += d10 * f0[_RES] + d11 * f1[_RES] + d12 * f2[_RES]
            rss0 += f[_RES][_RES]
        largest = 0.5 * (n00 + n11) + math.hypot(0.5 * (n00 - n11), n01)
        det = n00 * n11 - n01 * n01  # = smallest * largest
        if largest > 0.0 and det < QUICK_SINGULAR * largest * largest:
            return _NO_FIT
        if not (largest > 0.0 and det > QUICK_CONDITION * largest * largest):
            return _EXACT
        s0, s1 = (n11 * r0 - n01 * r1) / det, (n00 * r1 - n01 * r0) / det
        rss = rss0 - (r0 * s0 + r1 * s1)
        if not rss > QUICK_MARGIN * rss0:
            return _EXACT
        var = self.residual_var
        if not rss / var < (1.0 - QUICK_MARGIN) * chi2_upper(n_res - 2, self.p):
            return _EXACT  # the fit may be inconsistent: the estimate may stop
        theta0, model = self.theta0.tolist(), self.theta.tolist()
        e0, e1 = theta0[0] + s0 - model[0], theta0[1] + s1 - model[1]
        below = 1.0 - QUICK_MARGIN
        # z^2 = delta_c^2 / cov_cc, cov = var N^-1; G = delta' cov^-1 delta = delta' N delta / var
        if (e0 * e0 * det < below * REFINE_Z2 * var * n11
                and e1 * e1 * det < below * REFINE_Z2 * var * n00):
            return _NO_CHANGE  # no parameter is free
        g_stat = (n00 * e0 * e0 + 2.0 * n01 * e0 * e1 + n11 * e1 * e1) / var
        return _NO_CHANGE if not refining and g_stat < below * self.significance else _EXACT

    def _discard(self, tick: int) -> VehicleConfig | None:
        """The fit does not explain the data (a disturbance not of the model's form: the
        command saturated, this vehicle is attacked): the estimate stops for good (a fresh
        start on a few samples would fit a short stretch of that disturbance), and a model
        taken from it is dropped for the scenario's (returned, so that the monitors
        redesign; None when the model is already the scenario's)."""
        self.discarded = tick
        self._pending = None
        if self.model is self.vehicle:
            return None
        self.theta = self.theta0.copy()
        self.model = self.vehicle
        self.redesigns.append((tick, float(self.theta[0]), float(self.theta[1])))
        return self.model

    def _fit(self, m: FloatArray, samples: int
             ) -> tuple[FloatArray, FloatArray, float, int] | None:
        """``(theta_hat, its covariance (2, 2), the fit's RSS / var, its dof)`` of the sums
        ``m`` of ``samples`` samples; None when the data do not determine the estimate."""
        axes = self.axes
        k = 2 + (axes if self.intercept else 0)
        n_res = axes * samples
        if n_res <= k:
            return None
        diff = self._diff
        normal = np.zeros((k, k))
        rhs = np.zeros(k)
        # every axis at once: the per-axis products (one gemm / gemv per axis, as alone),
        # summed over the axes in order from 0.0 (as the per-axis += from zeros)
        normal[:2, :2] = _add_reduce(diff @ m[:, :FEATURES, :FEATURES] @ diff.T, 0,
                                     initial=0.0)
        rhs[:2] = _add_reduce((diff @ m[:, :FEATURES, _RES:_RES + 1])[:, :, 0], 0,
                              initial=0.0)
        rss0 = _add_reduce(m[:, _RES, _RES], 0, initial=0.0)
        if self.intercept:  # the constant of each axis: its own column
            cross = (diff @ m[:, :FEATURES, _ONE:_ONE + 1])[:, :, 0]  # (axes, 2)
            normal[:2, 2:] = cross.T
            normal[2:, :2] = cross
            normal[2:, 2:] = np.diag(m[:, _ONE, _ONE])
            rhs[2:] = m[:, _ONE, _RES]
        eig = np.linalg.eigvalsh(normal)
        if not eig[0] > RANK_TOL * eig[-1]:
            return None
        inv = np.linalg.inv(normal)
        step = inv @ rhs
        rss = max(0.0, rss0 - float(rhs @ step))
        var = self.residual_var
        return self.theta0 + step[:2], inv[:2, :2] * var, rss / var, n_res - k
