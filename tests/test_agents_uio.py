"""UIO design (Chen–Patton) on the paper's hexagon: decoupling property and sensitivity."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.filters import existence_report
from agents.formation import swarm_offsets
from agents.graph import cycle, from_edges
from agents.model import global_closed_loop
from agents.monitor import design_bank
from agents.uio_reference import design_uio, uio_step

RATE = 50.0
N_AGENTS, N_STATE = 6, 4
GRAPH = cycle(N_AGENTS)
PHI, W = global_closed_loop(GRAPH, VehicleConfig(), RATE, swarm_offsets(SwarmConfig()))


def block(node: int) -> np.ndarray:
    """Columns of the global state that belong to ``node`` (1-based)."""
    return np.arange((node - 1) * N_STATE, node * N_STATE)


def selector(nodes: tuple[int, ...]) -> np.ndarray:
    rows = np.concatenate([block(j) for j in nodes])
    c = np.zeros((rows.size, N_AGENTS * N_STATE))
    c[np.arange(rows.size), rows] = 1.0
    return c


# observer UAV-1 measures itself and its neighbours 2 and 6; UIO decoupled from node 2
C1 = selector((1, 2, 6))
E2 = np.eye(N_AGENTS * N_STATE)[:, block(2)]
E6 = np.eye(N_AGENTS * N_STATE)[:, block(6)]
UIO_2 = design_uio(PHI, C1, E2)


def test_design_conditions() -> None:
    assert np.allclose((UIO_2.H @ C1 - np.eye(24)) @ E2, 0)
    assert np.allclose(UIO_2.T @ E2, 0)
    assert np.abs(np.linalg.eigvals(UIO_2.F)).max() < 1
    assert np.allclose(UIO_2.K2, UIO_2.F @ UIO_2.H)


def _run(uio, dist_cols, d_seq, z0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    x = rng.uniform(-3, 3, 24)
    z = z0
    errs, res = [], []
    for d in d_seq:
        y = C1 @ x
        z_next, x_hat, r = uio_step(uio, z, y, W)
        errs.append(x - x_hat)
        res.append(r)
        x = PHI @ x + W + dist_cols @ d
        z = z_next
    return np.array(errs), np.array(res)


@settings(max_examples=30, deadline=None)
@given(
    d_seq=arrays(np.float64, (25, 4), elements=st.floats(-5, 5)),
    z0=arrays(np.float64, (24,), elements=st.floats(-10, 10)),
)
def test_error_obeys_F_whatever_the_decoupled_input(d_seq: np.ndarray, z0: np.ndarray) -> None:
    errs, _ = _run(UIO_2, E2, d_seq, z0)
    for t in range(len(errs) - 1):
        scale = 1.0 + np.abs(errs[t]).max()
        assert np.allclose(errs[t + 1], UIO_2.F @ errs[t], atol=1e-9 * scale)


@settings(max_examples=15, deadline=None)
@given(d_seq=arrays(np.float64, (25, 4), elements=st.floats(0.5, 5)))
def test_residual_responds_to_another_neighbour(d_seq: np.ndarray) -> None:
    """A disturbance on node 6 breaks e[t+1] = F e[t] and shows in UIO_2's residual."""
    z0 = np.zeros(24)
    clean_err, clean_res = _run(UIO_2, E6, np.zeros_like(d_seq), z0)
    err, res = _run(UIO_2, E6, d_seq, z0)
    assert np.abs(res - clean_res).max() > 1e-4
    gaps = [np.abs(err[t + 1] - UIO_2.F @ err[t]).max() for t in range(len(err) - 1)]
    assert max(gaps) > 1e-4


def test_rank_condition_named() -> None:
    with pytest.raises(DesignError, match=r"rank\(C E\)"):
        design_uio(PHI, selector((1, 6)), E2)  # node 2 not measured


def test_detectability_condition_named() -> None:
    phi = np.diag([1.5, 0.5])
    with pytest.raises(DesignError, match="not detectable.*1.5"):
        design_uio(phi, np.array([[0.0, 1.0]]), np.zeros((2, 1)))


def test_every_pair_has_a_uio_on_connected_graphs() -> None:
    for graph in (cycle(6), from_edges(6, [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6)])):
        for i in graph.nodes:
            rep = existence_report(i, graph, VehicleConfig(), RATE, swarm_offsets(SwarmConfig()))
            assert rep and all(reason is None for reason in rep.values())


def test_bank_design_thresholds_and_warmup() -> None:
    design = design_bank(1, GRAPH, SwarmConfig(), VehicleConfig(), MonitorConfig(), RATE)
    assert design.suspects == (2, 6)
    assert design.measured == ((1, 6), (1, 2))
    assert design.dof == 8  # 2 nodes x (p, v) x 2 axes
    from scipy.stats import chi2

    assert design.thresholds[0] == pytest.approx(chi2.ppf(1 - 1e-9, 8))
    assert design.warmup_ticks <= RATE  # ready within 1 s
    # the steady-state gain of the reduced filter is stabilising
    assert not design.filters.gain_ss[0][design.filters.input_rows[0]].any()


@pytest.mark.parametrize("spec", ["cycle", "circulant:1,2", "complete"])
def test_innovation_covariance_decreases_so_holding_it_is_conservative(spec: str) -> None:
    """After the first ticks S_t is non-increasing (S^-1 non-decreasing): the S held after the
    precomputed sequence over-covers the true innovation covariance."""
    from agents.graph import parse_graph

    design = design_bank(
        1,
        parse_graph(spec, 6),
        SwarmConfig(graph_name=spec),
        VehicleConfig(),
        MonitorConfig(),
        RATE,
    )
    sinv = design.filters.sinv_table
    for t in range(2, sinv.shape[0]):
        for f in range(sinv.shape[1]):
            step = sinv[t, f] - sinv[t - 1, f]
            scale = np.abs(sinv[t, f]).max()
            assert np.linalg.eigvalsh(0.5 * (step + step.T)).min() >= -1e-9 * scale, (t, f)
