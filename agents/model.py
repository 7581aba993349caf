"""Vehicle and swarm models: continuous and exact ZOH-discrete matrices (SPEC §2).

Per agent, per axis ``A1 = [[0, 1], [alpha, beta]]``, ``B1 = [0, 1]^T``; the
agent matrices are ``A_i = I_d (x) A1``, ``B_i = I_d (x) B1`` in the state layout
``[p_x, v_x, p_y, v_y(, p_z, v_z)]``.

Discrete closed loop of the swarm (input held over the tick, every agent using
the tick-t states): ``x[t+1] = Phi x[t] + w`` with ``Phi = Ad + Bd K L_n``,
``L_n = (D^-1 L) (x) I_n`` and the known input ``w = -Bd K L_n h``. Because the
axes do not interact, the monitors work on one axis at a time: ``Phi_axis =
I_N (x) Ad1 + (D^-1 L) (x) (Bd1 K1)`` of size (2N, 2N) is the same for every axis.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.config import SwarmConfig, VehicleConfig
from agents.errors import ConfigError
from agents.formation import gain_matrix, swarm_offsets
from agents.graph import Graph

FloatArray = NDArray[np.float64]


def _kron(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.kron`` typed as float64."""
    return np.asarray(np.kron(a, b), dtype=np.float64)


def axis_continuous(vehicle: VehicleConfig) -> tuple[FloatArray, FloatArray]:
    """Per-axis continuous ``A1`` (2, 2) and ``B1`` (2, 1)."""
    a1 = np.array([[0.0, 1.0], [vehicle.alpha, vehicle.beta]])
    b1 = np.array([[0.0], [1.0]])
    return a1, b1


def expm(m: FloatArray) -> FloatArray:
    """Matrix exponential of a small square matrix: scaling and squaring of a Taylor series.

    Scaled to norm <= 1/2, 20 terms leave a truncation error below 1e-25 of the
    scaled result, so the result matches ``scipy.linalg.expm`` to rounding (tested);
    numpy only, which keeps scipy off an agent's start-up (docs/design.md).
    """
    m = np.asarray(m, dtype=np.float64)
    norm = float(np.abs(m).sum(axis=1).max()) if m.size else 0.0
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    scaled = m / (2.0 ** squarings)
    result = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for j in range(1, 21):
        term = term @ scaled / j
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def zoh(a: FloatArray, b: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation via the matrix exponential of the augmented matrix.

    ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]``.
    """
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    ex = expm(aug * dt)
    return ex[:n, :n], ex[:n, n:]


def axis_discrete(vehicle: VehicleConfig, rate_hz: float) -> tuple[FloatArray, FloatArray]:
    """Per-axis ZOH ``Ad1`` (2, 2), ``Bd1`` (2, 1) at the control rate (copies of a memo:
    an agent's start-up asks for them ~9 times)."""
    if rate_hz <= 0:
        raise ConfigError(f"rate_hz must be positive, got {rate_hz}")
    ad1, bd1 = _axis_discrete(vehicle, rate_hz)
    return ad1.copy(), bd1.copy()


@functools.lru_cache(maxsize=64)
def _axis_discrete(vehicle: VehicleConfig, rate_hz: float) -> tuple[FloatArray, FloatArray]:
    return zoh(*axis_continuous(vehicle), 1.0 / rate_hz)


def agent_discrete(
    vehicle: VehicleConfig, axes: int, rate_hz: float
) -> tuple[FloatArray, FloatArray]:
    """ZOH ``Ad_i`` (n, n), ``Bd_i`` (n, axes)."""
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    return _kron(np.eye(axes), ad1), _kron(np.eye(axes), bd1)


@dataclass(frozen=True)
class AxisModel:
    """Discrete closed loop of one axis of the swarm on ``graph`` (node order ``graph.nodes``).

    Attributes
    ----------
    ad1 : (2, 2), bd1 : (2, 1), k1 : (1, 2)  per-axis agent matrices.
    phi : (2N, 2N)  ``I (x) Ad1 + (D^-1 L) (x) Bd1 K1``.
    coupling : (2N, 2N)  ``G = (D^-1 L) (x) Bd1 K1``: how the believed states enter.
    w : (2N, axes)  known input ``-G h`` per axis (column a = axis a).
    """

    graph: Graph
    ad1: FloatArray
    bd1: FloatArray
    k1: FloatArray
    phi: FloatArray
    coupling: FloatArray
    w: FloatArray


def axis_model(
    graph: Graph, vehicle: VehicleConfig, rate_hz: float, offsets: FloatArray
) -> AxisModel:
    """Build the per-axis closed loop. ``offsets`` is (agents, axes) with agent i at row i-1."""
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    k1 = np.array([[vehicle.k_pos, vehicle.k_vel]])
    ln = graph.normalized_laplacian()
    n_nodes = graph.size
    coupling = _kron(ln, bd1 @ k1)
    phi = _kron(np.eye(n_nodes), ad1) + coupling
    axes = offsets.shape[1]
    h = np.zeros((2 * n_nodes, axes))
    rows = np.asarray(graph.nodes) - 1
    h[0::2, :] = offsets[rows]
    return AxisModel(graph, ad1, bd1, k1, phi, coupling, -coupling @ h)


def global_closed_loop(
    graph: Graph, vehicle: VehicleConfig, rate_hz: float, offsets: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Global discrete ``Phi = Ad + Bd K L_n`` (nN, nN) and ``w = -Bd K L_n h`` (nN,).

    The state is the concatenation of the agents' states in ``graph.nodes`` order.
    """
    axes = offsets.shape[1]
    ad, bd = agent_discrete(vehicle, axes, rate_hz)
    k = gain_matrix(vehicle, axes)
    n_nodes = graph.size
    n = 2 * axes
    ln = _kron(graph.normalized_laplacian(), np.eye(n))
    big_bk = _kron(np.eye(n_nodes), bd @ k)
    phi = _kron(np.eye(n_nodes), ad) + big_bk @ ln
    h = np.zeros(n * n_nodes)
    for idx, node in enumerate(graph.nodes):
        h[idx * n : (idx + 1) * n : 2] = offsets[node - 1]
    return phi, np.asarray(-big_bk @ ln @ h, dtype=np.float64)


def initial_states(swarm: SwarmConfig, seed: int) -> FloatArray:
    """Initial states (agents, n), agent i at row i-1.

    ``initial = "random"``: positions uniform in the disc (2 axes) or ball (3 axes) of
    radius ``initial_spread_m`` around the origin, drawn from ``numpy.random.default_rng(seed)``;
    ``initial = "formation"``: exactly the formation offsets. Velocities are zero.
    """
    n_agents, axes = swarm.agents, swarm.axes
    states = np.zeros((n_agents, 2 * axes))
    if swarm.initial == "formation":
        states[:, 0::2] = swarm_offsets(swarm)
        return states
    if swarm.initial != "random":
        raise ConfigError(f"swarm.initial {swarm.initial!r} is not 'random' or 'formation'")
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal((n_agents, axes))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = swarm.initial_spread_m * rng.random(n_agents) ** (1.0 / axes)
    states[:, 0::2] = direction * radius[:, None]
    return states
