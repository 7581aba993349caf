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
        self._ad1_t = np.ascontiguousarray(ad1.T)
        self.axes = axes
        rv = np.diag([noise.pos_var, noise.vel_var])
        self.var = float(self.n @ (rv + ad1 @ rv @ ad1.T) @ self.n)
        self.threshold = inverse_survival(axes, false_alarm_probability)
        self._last: dict[int, FloatArray] = {}

    def step(self, node: int, state: FloatArray | None, fresh: bool) -> float:
        """Statistic for ``node`` at this tick (NaN if no consecutive fresh pair)."""
        if state is None or not fresh:
            self._last.pop(node, None)
            return float("nan")
        cur = np.asarray(state, dtype=float).reshape(self.axes, 2)  # row a = [p_a, v_a]
        prev = self._last.get(node)
        self._last[node] = cur
        if prev is None:
            return float("nan")
        r = (cur - prev @ self._ad1_t) @ self.n
        return float(r @ r) / self.var

    def forget(self, node: int) -> None:
        self._last.pop(node, None)
