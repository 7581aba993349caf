"""Formation offsets, the consensus control law and the formation error (SPEC §2, §5).

Positions are ``(N, axes)`` arrays; agent states follow the per-axis layout
``[p_x, v_x, p_y, v_y(, p_z, v_z)]`` of SPEC §2.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agents.config import SwarmConfig, VehicleConfig
from agents.errors import ConfigError
from agents.graph import Graph, parse_graph

FloatArray = NDArray[np.float64]


def _pad(xy: FloatArray, axes: int) -> FloatArray:
    out = np.zeros((xy.shape[0], axes))
    out[:, : min(axes, xy.shape[1])] = xy[:, :axes]
    return out


def hexagon(n: int, radius: float, axes: int = 2) -> FloatArray:
    """Paper offsets ``h~_i = R [cos(pi/3 i), sin(pi/3 i)]``, i = 1..n, shape (n, axes)."""
    i = np.arange(1, n + 1)
    return _pad(
        np.column_stack([radius * np.cos(np.pi / 3 * i), radius * np.sin(np.pi / 3 * i)]), axes
    )


def circle(n: int, radius: float, axes: int = 2) -> FloatArray:
    """``R [cos(2 pi (i-1)/n), sin(2 pi (i-1)/n)]``, shape (n, axes)."""
    ang = 2 * np.pi * np.arange(n) / n
    return _pad(np.column_stack([radius * np.cos(ang), radius * np.sin(ang)]), axes)


def line(n: int, spacing: float, axes: int = 2) -> FloatArray:
    """Agents ``spacing`` apart along x, agent 1 at the origin, shape (n, axes)."""
    return _pad(np.column_stack([spacing * np.arange(n), np.zeros(n)]), axes)


def explicit(offsets: Sequence[Sequence[float]], n: int, axes: int) -> FloatArray:
    arr = np.asarray(offsets, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != n or arr.shape[1] not in (2, axes):
        raise ConfigError(f"offsets must be {n} rows of {axes} numbers, got shape {arr.shape}")
    return _pad(arr, axes)


def swarm_offsets(swarm: SwarmConfig) -> FloatArray:
    """Formation offsets ``h~`` of a swarm, shape (agents, axes); agent i at row i-1."""
    n, axes = swarm.agents, swarm.axes
    if swarm.offsets:
        return explicit(swarm.offsets, n, axes)
    name = swarm.formation_name
    if name == "hexagon":
        return hexagon(n, swarm.radius_m, axes)
    if name == "circle":
        return circle(n, swarm.radius_m, axes)
    if name == "line":
        return line(n, swarm.radius_m, axes)
    raise ConfigError(f"formation {name!r} is not one of hexagon, circle, line or offsets")


@functools.lru_cache(maxsize=32)
def swarm_graph(swarm: SwarmConfig) -> Graph:
    """The communication graph of a swarm (explicit ``edges`` win over ``graph_name``);
    memoised (a :class:`Graph` is immutable): each agent of a host asks for it several times
    at start-up, ~1.5 ms each at N = 100."""
    if swarm.edges:
        return parse_graph(swarm.edges, swarm.agents)
    return parse_graph(swarm.graph_name, swarm.agents)


def offset_state(offset: FloatArray) -> FloatArray:
    """``h_i = h~_i (x) [1, 0]^T``: offset (axes,) -> state-layout (2 axes,)."""
    h = np.zeros(2 * offset.shape[0])
    h[0::2] = offset
    return h


def gain_matrix(vehicle: VehicleConfig, axes: int) -> FloatArray:
    """``K_i = I_d (x) [k_pos, k_vel]``, shape (axes, 2 axes)."""
    return np.kron(np.eye(axes), np.array([[vehicle.k_pos, vehicle.k_vel]]))


def consensus_input(
    gain: FloatArray,
    own_state: FloatArray,
    own_offset: FloatArray,
    neighbour_states: Mapping[int, FloatArray],
    neighbour_offsets: Mapping[int, FloatArray],
) -> FloatArray:
    """Paper eq. (u_i): ``K/|N_i| sum_j [(x_i - h_i) - (x_j - h_j)]``.

    Parameters
    ----------
    gain : (axes, n) ``K_i``.
    own_state, own_offset : (n,) own (believed) state and ``h_i`` in state layout.
    neighbour_states, neighbour_offsets : id -> (n,) received states and their ``h_j``.

    Returns
    -------
    (axes,) acceleration command. Zero without neighbours.
    """
    if not neighbour_states:
        return np.zeros(gain.shape[0])
    own = own_state - own_offset
    acc = np.zeros_like(own)
    for j, xj in neighbour_states.items():
        acc += own - (xj - neighbour_offsets[j])
    return gain @ acc / len(neighbour_states)


def formation_error(
    positions: FloatArray, offsets: FloatArray, active: Sequence[int] | None = None
) -> float:
    """SPEC §5: RMS over the active agents of ``||p_i - h~_i - pbar||``.

    Parameters
    ----------
    positions, offsets : (N, axes), agent i at row i-1.
    active : 1-based ids still in the formation (default: all).
    """
    rows = np.arange(positions.shape[0]) if active is None else np.asarray(active) - 1
    dev = positions[rows] - offsets[rows]
    dev = dev - dev.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(dev**2, axis=1))))


def positions_of(states: FloatArray) -> FloatArray:
    """(N, n) states -> (N, axes) positions."""
    return states[:, 0::2]
