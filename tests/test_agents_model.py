"""Pure math: graphs, offsets, ZOH model, emulator, Fax–Murray, formation convergence."""

from __future__ import annotations

import numpy as np
import pytest

from agents import graph as g
from agents.config import SwarmConfig, VehicleConfig
from agents.emulator import Emulator
from agents.errors import ConfigError, DesignError
from agents.formation import formation_error, hexagon, positions_of, swarm_offsets
from agents.model import axis_model, global_closed_loop, initial_states, zoh
from agents.stability import fax_murray, require_stable

RATE = 50.0
DT = 1.0 / RATE


# --------------------------------------------------------------------- graphs


def test_builders_and_degrees() -> None:
    cyc = g.cycle(6)
    assert cyc.edges == ((1, 2), (1, 6), (2, 3), (3, 4), (4, 5), (5, 6))
    assert cyc.neighbours(1) == (2, 6)
    assert g.complete(6).degree(3) == 5
    circ = g.circulant(6, [1, 2])
    assert circ.neighbours(1) == (2, 3, 5, 6)
    assert g.parse_graph("circulant:1,2", 6) == circ
    assert g.parse_graph([[1, 2], [2, 3], [3, 1]], 3) == g.cycle(3)
    with pytest.raises(ConfigError, match="not one of"):
        g.parse_graph("star", 6)
    with pytest.raises(ConfigError, match="self loop"):
        g.from_edges(3, [(1, 1)])


def test_laplacians() -> None:
    cyc = g.cycle(6)
    lap = cyc.laplacian()
    assert np.allclose(lap.sum(axis=1), 0)
    assert np.allclose(np.diag(lap), 2)
    assert np.allclose(cyc.normalized_laplacian(), lap / 2)


def test_connectivity() -> None:
    assert g.is_connected(g.path(6)) and not g.is_two_connected(g.path(6))
    for spec in ("cycle", "complete", "circulant:1,2"):
        assert g.is_two_connected(g.parse_graph(spec, 6))
    assert not g.is_connected(g.from_edges(4, [(1, 2), (3, 4)]))
    reduced = g.cycle(6).without(2)
    assert reduced.nodes == (1, 3, 4, 5, 6)
    assert reduced.edges == ((1, 6), (3, 4), (4, 5), (5, 6))
    assert g.is_connected(reduced) and not g.is_two_connected(reduced)
    # paper eqs. a^f, d^f: degrees of the former neighbours drop by one
    assert reduced.degree(1) == 1 and reduced.degree(3) == 1 and reduced.degree(4) == 2


# --------------------------------------------------------------------- formation


def test_hexagon_offsets_follow_the_paper_formula() -> None:
    h = hexagon(6, 2.0)
    for i in range(1, 7):
        assert np.allclose(h[i - 1], [2 * np.cos(np.pi / 3 * i), 2 * np.sin(np.pi / 3 * i)])
    assert np.allclose(h[5], [2.0, 0.0])  # UAV-6 at angle 2 pi
    assert swarm_offsets(SwarmConfig(axes=3)).shape == (6, 3)


def test_formation_error_is_translation_invariant() -> None:
    h = hexagon(6, 2.0)
    assert formation_error(h + [5.0, -1.0], h) == pytest.approx(0.0, abs=1e-12)
    p = h.copy()
    p[1] += [0.6, 0.0]
    assert formation_error(p, h) > 0.1
    assert formation_error(p, h, active=[1, 3, 4, 5, 6]) == pytest.approx(0.0, abs=1e-12)


def test_initial_states_seeded_and_in_disc() -> None:
    sw = SwarmConfig()
    a, b = initial_states(sw, 7), initial_states(sw, 7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, initial_states(sw, 8))
    assert np.all(np.linalg.norm(positions_of(a), axis=1) <= sw.initial_spread_m)
    assert np.all(a[:, 1::2] == 0)
    f = initial_states(SwarmConfig(initial="formation"), 1)
    assert np.allclose(positions_of(f), hexagon(6, 2.0))


# --------------------------------------------------------------------- model


def test_zoh_double_integrator_closed_form() -> None:
    ad, bd = zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), DT)
    assert np.allclose(ad, [[1, DT], [0, 1]])
    assert np.allclose(bd, [[DT**2 / 2], [DT]])


def test_global_model_matches_per_axis_model() -> None:
    sw = SwarmConfig()
    veh = VehicleConfig()
    graph = g.cycle(6)
    off = swarm_offsets(sw)
    phi, w = global_closed_loop(graph, veh, RATE, off)
    ax = axis_model(graph, veh, RATE, off)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((6, 4))  # agent-major, layout [px, vx, py, vy]
    nxt = (phi @ x.reshape(-1) + w).reshape(6, 4)
    for a in range(2):
        xa = x[:, 2 * a : 2 * a + 2].reshape(-1)
        assert np.allclose(nxt[:, 2 * a : 2 * a + 2].reshape(-1), ax.phi @ xa + ax.w[:, a])


@pytest.mark.parametrize(
    ("alpha", "beta"), [(0.0, 0.0), (-4.0, 0.0)], ids=["double-integrator", "oscillator"]
)
def test_emulator_matches_continuous_solution(alpha: float, beta: float) -> None:
    """Piecewise-constant input: the exact solution at every sample instant."""
    veh = VehicleConfig(alpha=alpha, beta=beta)
    x0 = np.array([1.0, -0.5, -2.0, 0.25])
    emu = Emulator(veh, 2, RATE, x0, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    state = x0.copy()
    for _ in range(200):
        u = rng.uniform(-1, 1, size=2)
        dist = rng.uniform(-1, 1, size=2)
        got = emu.step(u, dist)
        acc = u + dist
        for a in range(2):
            p0, v0 = state[2 * a], state[2 * a + 1]
            if alpha == 0.0:
                p = p0 + v0 * DT + acc[a] * DT**2 / 2
                v = v0 + acc[a] * DT
            else:
                om = np.sqrt(-alpha)
                c, s = np.cos(om * DT), np.sin(om * DT)
                p = p0 * c + v0 / om * s + acc[a] / om**2 * (1 - c)
                v = -p0 * om * s + v0 * c + acc[a] / om * s
            state[2 * a], state[2 * a + 1] = p, v
        assert np.allclose(got, state, rtol=1e-11, atol=1e-11)


def test_emulator_process_noise_seeded_with_the_right_variance() -> None:
    veh = VehicleConfig(process_noise=0.3)
    runs = []
    for _ in range(2):
        emu = Emulator(veh, 2, RATE, np.zeros(4), np.random.default_rng(5))
        runs.append(np.array([emu.step(np.zeros(2)) for _ in range(5)]))
    assert np.array_equal(runs[0], runs[1])
    emu = Emulator(veh, 2, RATE, np.zeros(4), np.random.default_rng(6))
    dv = []
    for _ in range(4000):
        before = emu.state[1]
        emu.step(np.zeros(2))
        dv.append(emu.state[1] - before)
    assert np.std(dv) == pytest.approx(0.3 * DT, rel=0.05)


# --------------------------------------------------------------------- stability


def test_fax_murray_default_gains_stable() -> None:
    rep = require_stable(g.cycle(6), VehicleConfig(), RATE)
    assert rep.stable and rep.margin > 0 and rep.spectral_radius < 1
    assert rep.eigenvalues[0] == pytest.approx(0.0, abs=1e-12)


def test_fax_murray_names_the_failing_eigenvalue() -> None:
    rep = fax_murray(g.cycle(6), VehicleConfig(k_pos=2.0, k_vel=1.0), RATE)
    assert not rep.stable
    assert rep.failing_eigenvalue == pytest.approx(0.5)
    assert rep.margin < 0
    with pytest.raises(DesignError, match=r"eigenvalue 0\.5 of D\^-1 L"):
        require_stable(g.cycle(6), VehicleConfig(k_pos=2.0, k_vel=1.0), RATE)


def test_fax_murray_discrete_rate_matters() -> None:
    """Gains fine in continuous time can be unstable at a slow rate (discrete check)."""
    veh = VehicleConfig(k_pos=-400.0, k_vel=-60.0)
    rep = fax_murray(g.complete(6), veh, 5.0)
    assert rep.margin > 0 and not rep.stable and rep.spectral_radius >= 1


@pytest.mark.parametrize("spec", ["cycle", "complete", "circulant:1,2", "path"])
def test_every_builtin_graph_converges_to_the_hexagon(spec: str) -> None:
    sw = SwarmConfig(graph_name=spec)
    graph = g.parse_graph(spec, 6)
    veh = VehicleConfig()
    off = swarm_offsets(sw)
    phi, w = global_closed_loop(graph, veh, RATE, off)
    for seed in range(3):
        x = initial_states(sw, seed).reshape(-1)
        start = formation_error(positions_of(x.reshape(6, 4)), off)
        for _ in range(int(40 * RATE)):
            x = phi @ x + w
        err = formation_error(positions_of(x.reshape(6, 4)), off)
        assert start > 0.5 and err < 1e-3, (spec, seed, err)
