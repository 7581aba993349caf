"""Kinematic consistency of a neighbour's own broadcasts (attack class "node" vs "comm").

Per axis, agent k obeys ``x[t+1] = Ad1 x[t] + Bd1 a[t]`` for *some* acceleration ``a``
(its command, a node-attack disturbance and process noise all enter through ``Bd1``).
This is a UIO with ``E = Bd1`` on k's own broadcast: with ``n`` orthogonal to ``Bd1``,
``r = n^T (y[t+1] - Ad1 y[t]) = n^T (v[t+1] - Ad1 v[t])`` does not depend on ``a``.
A node attack keeps ``r`` at the noise floor; a broadcast that is biased (at its onset),
noisy, replayed or spoofed breaks it. Statistic ``sum_axes r^2 / var(r)`` ~ chi2(axes).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.chi2 import inverse_survival
from agents.noise import NoiseModel

FloatArray = NDArray[np.float64]
_NAN = float("nan")


class KinematicCheck:
    """Per-neighbour consistency test of consecutive broadcasts.

    Parameters
    ----------
    ad1 : (2, 2), bd1 : (2, 1) per-axis discrete model. noise : NoiseModel.
    axes : int. false_alarm_probability : float.
    """

    def __init__(
        self,
        ad1: FloatArray,
        bd1: FloatArray,
        noise: NoiseModel,
        axes: int,
        false_alarm_probability: float,
    ) -> None:
        n = np.array([bd1[1, 0], -bd1[0, 0]])
        self.n = n / np.linalg.norm(n)
        self.axes = axes
        rv = np.diag([noise.pos_var, noise.vel_var])
        self.var = float(self.n @ (rv + ad1 @ rv @ ad1.T) @ self.n)
        self.threshold = inverse_survival(axes, false_alarm_probability)
        # the per-tick test in plain floats: a 2x2 model on a few axes costs less than
        # the numpy calls around it
        self._a = tuple(float(v) for v in ad1.ravel())
        self._nf = (float(self.n[0]), float(self.n[1]))
        self._last: dict[int, list[float]] = {}
        self._two = axes == 2
        self._coef = self._a + self._nf

    def step(self, node: int, state: FloatArray | None, fresh: bool) -> float:
        """Statistic for ``node`` at this tick (NaN if no consecutive fresh pair)."""
        if state is None or not fresh:
            self._last.pop(node, None)
            return _NAN
        # [p_x, v_x, p_y, v_y(, p_z, v_z)]
        cur = state.tolist() if type(state) is np.ndarray else [float(v) for v in state]
        last = self._last
        prev = last.get(node)
        last[node] = cur
        if prev is None:
            return _NAN
        a00, a01, a10, a11, n0, n1 = self._coef
        if self._two:  # two axes, unrolled (the same operations as the loop below)
            p, v = prev[0], prev[1]
            r = n0 * (cur[0] - (a00 * p + a01 * v)) + n1 * (cur[1] - (a10 * p + a11 * v))
            p, v = prev[2], prev[3]
            s = n0 * (cur[2] - (a00 * p + a01 * v)) + n1 * (cur[3] - (a10 * p + a11 * v))
            # = (0.0 + r * r) + s * s: a square is never -0.0, so 0.0 + r * r == r * r
            return (r * r + s * s) / self.var
        total = 0.0
        for i in range(0, 2 * self.axes, 2):  # residual along n of x[t] - Ad1 x[t-1], per axis
            p, v = prev[i], prev[i + 1]
            r = n0 * (cur[i] - (a00 * p + a01 * v)) + n1 * (cur[i + 1] - (a10 * p + a11 * v))
            total += r * r
        return total / self.var

    def forget(self, node: int) -> None:
        self._last.pop(node, None)
