"""The per-tick fast paths give the same results to the last bit as the plain forms.

Supervisor.step runs once per agent-tick (live and in replay); its fast paths take
shortcuts in the Python around the arithmetic, never in the arithmetic itself. These
tests pin that: the bank's fresh-data path against its general path, the one-pass
``classify`` against the list form it replaced, the unrolled kinematic test against its
loop, and the supervisor's record constructors against the dataclasses'.
(``python -m tools.bench.golden_supervisor`` checks whole scenarios step by step.)
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest

from agents import supervisor as sup_mod
from agents.bank import Bank
from agents.blocked import blocked_product
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.events import Residual
from agents.formation import swarm_graph
from agents.isolation import classify
from agents.kinematics import KinematicCheck
from agents.model import axis_discrete, axis_model, initial_states
from agents.monitor import design_bank
from agents.noise import noise_model
from agents.supervisor import Supervisor

RATE = 50.0


def _trajectory(swarm: SwarmConfig, ticks: int, seed: int = 1,
                table_bytes: int | None = None) -> np.ndarray:
    """(ticks, N, n) attack-free closed loop, float32-rounded like broadcasts."""
    vehicle = VehicleConfig()
    graph = swarm_graph(swarm)
    more = {} if table_bytes is None else {"table_bytes": table_bytes}
    design = design_bank(1, graph, swarm, vehicle, MonitorConfig(), RATE, **more)
    model = axis_model(graph, vehicle, RATE, design.offsets)
    x0 = initial_states(swarm, seed)  # (N, n)
    axes = swarm.axes
    n = swarm.agents
    xa = np.stack([x0[:, 2 * a : 2 * a + 2].reshape(-1) for a in range(axes)], axis=1)
    out = np.empty((ticks, n, 2 * axes))
    for t in range(ticks):
        out[t] = xa.reshape(n, 2, axes).transpose(0, 2, 1).reshape(n, 2 * axes)
        xa = model.phi @ xa + model.w
    return out.astype(np.float32).astype(np.float64)


class _GeneralBank(Bank):
    """A bank that always takes the general (masked) path."""

    def step_values(
        self,
        values: list[np.ndarray],
        stale: list[int],
        corrections: Mapping[int, np.ndarray] | None = None,
    ) -> np.ndarray:
        self._started = False  # the general path recomputes it, the fast path needs it
        return super().step_values(values, stale, corrections)


@pytest.mark.parametrize(
    ("agents", "graph", "axes", "observer"),
    [(6, "cycle", 2, 1), (8, "circulant:1,2", 3, 1), (8, "circulant:1,2", 2, 6)],
)
def test_bank_fast_path_equals_general_path(
    agents: int, graph: str, axes: int, observer: int,
) -> None:
    """(Observer 6 of the circulant: a shared design in a rotated frame, whose filter order
    is not the suspects' order.)"""
    swarm = SwarmConfig(
        agents=agents, graph_name=graph, formation_name="hexagon" if agents == 6 else "circle",
        axes=axes,
    )
    design = design_bank(observer, swarm_graph(swarm), swarm, VehicleConfig(),
                         MonitorConfig(), RATE)
    if observer != 1:
        assert design.order.tolist() != sorted(design.order.tolist())
    ticks = design.sequence_ticks + 250  # restarts at <= 150, then into steady state
    traj = _trajectory(swarm, ticks)
    fast, general = Bank(design), _GeneralBank(design)
    nbrs = design.suspects
    rng = np.random.default_rng(3)
    for t in range(ticks):
        states = {j: traj[t, j - 1] for j in nbrs}
        fresh = {j: True for j in nbrs}
        if t in (40, 41, 130):  # missing data: the fast bank takes its general path too
            fresh[nbrs[0]] = False
        if t == 150:
            del states[nbrs[-1]]
        corrections = {nbrs[-1]: rng.normal(size=axes) * 1e-3} if t % 37 == 5 else None
        if t == 120:
            fast.reinitialise(keep=(nbrs[0],))
            general.reinitialise(keep=(nbrs[0],))
        a = fast.step(traj[t, observer - 1], states, fresh, corrections)
        b = general.step(traj[t, observer - 1], states, fresh, corrections)
        assert a.tobytes() == b.tobytes(), t
        assert fast.x_hat.tobytes() == general.x_hat.tobytes(), t
        assert fast.all_warm == bool(fast.warm.all()), t
        last = design.sequence_ticks - 1  # the index the gain table is read at
        assert (np.minimum(fast.seq_index, last) == np.minimum(general.seq_index, last)).all()
    assert fast._steady  # the steady-state path was exercised


def _classify_reference(
    suspects: Sequence[int], stats: np.ndarray, thresholds: np.ndarray,
    warm: np.ndarray | None = None,
) -> tuple[str, int] | None:
    """``classify`` as it was written before the one-pass form (commit 418b529)."""
    st = [float(v) for v in stats]
    th = [float(v) for v in thresholds]
    above = [s >= t for s, t in zip(st, th, strict=True)]
    low = [s < t for s, t in zip(st, th, strict=True)]
    below = low if warm is None else [bool(lo and w) for lo, w in zip(low, warm, strict=True)]
    if all(low):
        return ("none", 0)
    known = [a or b for a, b in zip(above, below, strict=True)]
    if not all(known):
        if (
            all(a for a, k in zip(above, known, strict=True) if k)
            and not any(below)
            and all(a or not math.isfinite(s) for a, s in zip(above, st, strict=True))
        ):
            return ("outside", 0) if all(above) else None
        return None
    if not any(below):
        return ("outside", 0)
    if len(suspects) >= 2 and sum(below) == 1:
        return ("isolated", int(suspects[below.index(True)]))
    return ("ambiguous", 0)


def test_classify_equals_the_list_form_on_every_combination() -> None:
    values = [0.0, 1.0, 2.0, 3.0, float("nan"), float("inf")]  # threshold 2.0: below/equal/above
    cases = 0
    for nf in (1, 2, 3, 4):
        suspects = tuple(range(10, 10 + nf))
        thresholds = np.full(nf, 2.0)
        for stats in itertools.product(values, repeat=nf):
            warms = [None] + [np.array(w) for w in itertools.product([False, True], repeat=nf)]
            for warm in warms:
                got = classify(suspects, np.array(stats), thresholds, warm)
                assert got == _classify_reference(suspects, np.array(stats), thresholds, warm)
                cases += 1
    assert cases > 20000
    with pytest.raises(ValueError):
        classify((1, 2), np.zeros(2), np.ones(2), np.array([True]))


def test_kinematic_check_unrolled_equals_loop() -> None:
    swarm, vehicle = SwarmConfig(), VehicleConfig()
    ad1, bd1 = axis_discrete(vehicle, RATE)
    args = (ad1, bd1, noise_model(swarm, vehicle), 2, 1e-9)
    unrolled, loop = KinematicCheck(*args), KinematicCheck(*args)
    loop._two = False
    rng = np.random.default_rng(5)
    for t in range(200):
        state = rng.normal(size=4) * 10.0 ** rng.integers(-6, 3)
        fresh = t % 17 != 3
        a, b = unrolled.step(2, state, fresh), loop.step(2, state, fresh)
        assert (math.isnan(a) and math.isnan(b)) or a == b


def test_records_equal_the_dataclasses() -> None:
    """The supervisor builds its per-tick records without the dataclasses' __init__."""
    r = sup_mod._residual(2, 0.5, 58.3)
    assert r == Residual(2, 0.5, 58.3) and repr(r) == repr(Residual(2, 0.5, 58.3))
    swarm = SwarmConfig()
    traj = _trajectory(swarm, 40)
    sup = Supervisor(1, swarm, VehicleConfig(), MonitorConfig(), RATE)
    nbrs = sup.neighbours
    for t in range(40):
        out = sup.step(t, traj[t, 0], {j: traj[t, j - 1] for j in nbrs},
                       {j: True for j in nbrs}, {}, [])
    assert out.ready
    records: tuple[Any, ...] = (out, out.report, *out.residuals)
    for obj in records:  # every field set, no other attribute
        assert list(vars(obj)) == [f.name for f in dataclasses.fields(obj)]
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        assert obj == type(obj)(**fields) and repr(obj) == repr(type(obj)(**fields))
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.tick = 8  # type: ignore[misc]


@pytest.mark.parametrize("agents", [6, 24, 100])
def test_one_stacked_prediction_equals_one_product_per_filter(agents: int) -> None:
    """The bank predicts every filter with one product ``Phi X``, X = (2N, F axes): the same
    bits as ``Phi x_f`` filter by filter (the bank's layout before; the golden record of
    the paper scenarios holds it too). A BLAS that summed the two shapes differently
    would show here first."""
    swarm = SwarmConfig(agents=agents, graph_name="circulant:1,2" if agents > 6 else "cycle",
                        formation_name="circle")
    graph = swarm_graph(swarm)
    phi = axis_model(graph, VehicleConfig(), RATE, np.zeros((agents, 2))).phi
    rng = np.random.default_rng(agents)
    nf, axes = graph.degree(1), 3
    x = rng.normal(scale=20.0, size=(nf, 2 * agents, axes))
    per_filter = np.matmul(phi, x)
    stacked = np.ascontiguousarray(x.transpose(1, 0, 2))
    got = (phi @ stacked.reshape(2 * agents, -1)).reshape(stacked.shape).transpose(1, 0, 2)
    assert np.ascontiguousarray(got).tobytes() == per_filter.tobytes()


@pytest.mark.parametrize(("agents", "graph", "extra"), [
    (50, "circulant:1,2", 0), (100, "circulant:1,2", 1), (100, "cycle", 0), (30, "complete", 0)])
def test_blocked_prediction_equals_the_dense_product(agents: int, graph: str,
                                                     extra: int) -> None:
    """:mod:`agents.blocked`: ``Phi X`` over Phi's nonzero blocks gives the dense product's
    bits (the large swarms' prediction), with a common-mode state (``extra``) as well; a
    complete graph (no sparsity to use) keeps the dense product."""
    swarm = SwarmConfig(agents=agents, graph_name=graph, formation_name="circle")
    phi = axis_model(swarm_graph(swarm), VehicleConfig(), RATE, np.zeros((agents, 2))).phi
    if extra:
        phi = np.pad(phi, ((0, extra), (0, extra)))
        phi[:-1, -1] = np.tile([0.0002, 0.02], agents)
        phi[-1, -1] = 1.0
    k = 8
    product = blocked_product(phi, k)
    if graph == "complete":
        assert product is None
        return
    assert product is not None and product.padded_rows >= phi.shape[0]
    out = np.empty((product.blocks.shape[0], product.block_rows, k))
    gathered = product.gather_buffer(k)
    rng = np.random.default_rng(agents)
    for scale in (1e-3, 20.0, 1e6):
        x = rng.normal(scale=scale, size=(phi.shape[0], k))
        product.into(x, out, gathered)
        assert out.reshape(-1, k)[:phi.shape[0]].tobytes() == (phi @ x).tobytes()
    x[3, 2] = np.nan
    assert not product.finite(x)  # the bank then takes the dense product (NaN everywhere)


def test_bank_with_blocked_prediction_equals_the_dense_one() -> None:
    """A bank at N = 50 steps with the blocked ``Phi X`` (fast and general path) and gives
    the bits of one with the dense product, through a NaN neighbour state too (which the
    dense product spreads to every row: the blocked bank falls back to it), held and
    missing neighbours (the general path, as in a late realtime host) and restarts."""
    swarm = SwarmConfig(agents=50, graph_name="circulant:1,2", formation_name="circle",
                        radius_m=10.0)
    design = design_bank(1, swarm_graph(swarm), swarm, VehicleConfig(), MonitorConfig(), RATE,
                         table_bytes=64 * 1024)
    blocked, dense = Bank(design), Bank(design)
    assert blocked._blocked_fast is not None
    dense._blocked_fast = None
    traj = _trajectory(swarm, design.sequence_ticks + 40, table_bytes=64 * 1024)
    nbrs = design.suspects
    for t in range(traj.shape[0]):
        states = {j: traj[t, j - 1] for j in nbrs}
        if t == 30:
            states[nbrs[1]] = np.full_like(states[nbrs[1]], np.nan)
        fresh = {j: True for j in nbrs}
        if t % 7 == 3:
            fresh[nbrs[0]] = False  # held
        if t % 11 == 5:
            del states[nbrs[2]]  # missing
        if t in (60, 90):
            for bank in (blocked, dense):
                bank.reinitialise(keep=(nbrs[0],) if t == 60 else ())
        a = blocked.step(traj[t, 0], states, fresh)
        b = dense.step(traj[t, 0], states, fresh)
        assert a.tobytes() == b.tobytes(), t
        assert blocked.x_hat.tobytes() == dense.x_hat.tobytes(), t
        assert blocked.previous_estimates().tobytes() == dense.previous_estimates().tobytes(), t


def test_a_large_swarm_keeps_the_blocks_where_the_dense_product_sums_in_panels() -> None:
    """N = 200 (Phi of 400 rows): a BLAS may not sum so long an inner index in one chain,
    and the dense product's last bits then differ from the blocks'. The bank keeps the
    blocks there (the whole tick 2.2-2.4x cheaper) on its fast and general paths alike, bit
    for bit, and stays within rounding of a bank on the dense product, held and missing
    data and a restart included."""
    swarm = SwarmConfig(agents=200, graph_name="cycle", formation_name="circle",
                        radius_m=60.0)
    design = design_bank(1, swarm_graph(swarm), swarm, VehicleConfig(), MonitorConfig(), RATE,
                         table_bytes=64 * 1024)
    fast, general, dense = Bank(design), _GeneralBank(design), Bank(design)
    assert fast._blocked_fast is not None
    dense._blocked_fast = None
    product = fast._blocked_fast[0]
    phi = design.filters.phi
    rng = np.random.default_rng(7)
    x = rng.normal(scale=20.0, size=(phi.shape[0], 4))
    out = np.empty((product.blocks.shape[0], product.block_rows, 4))
    product.into(x, out, product.gather_buffer(4))
    got, ref = out.reshape(-1, 4)[:phi.shape[0]], phi @ x
    if product.dense_bits:
        assert got.tobytes() == ref.tobytes()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    traj = _trajectory(swarm, design.sequence_ticks + 40, table_bytes=64 * 1024)
    nbrs = design.suspects
    for t in range(traj.shape[0]):
        states = {j: traj[t, j - 1] for j in nbrs}
        fresh = {j: True for j in nbrs}
        if t % 7 == 3:
            fresh[nbrs[0]] = False  # held
        if t % 11 == 5:
            del states[nbrs[1]]  # missing
        if t == 20:
            for bank in (fast, general, dense):
                bank.reinitialise(keep=(nbrs[0],))
        a = fast.step(traj[t, 0], states, fresh)
        b = general.step(traj[t, 0], states, fresh)
        c = dense.step(traj[t, 0], states, fresh)
        assert a.tobytes() == b.tobytes(), t
        assert fast.x_hat.tobytes() == general.x_hat.tobytes(), t
        np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-9, err_msg=str(t))
        np.testing.assert_allclose(fast.x_hat, dense.x_hat, rtol=1e-9, atol=1e-9,
                                   err_msg=str(t))


def _moments_block_form(est: Any, samples: list[tuple[Any, ...]]) -> np.ndarray:
    """The airframe sums of ``samples`` [(x, u given or None, neighbours' states, du, next
    x)] in the block arithmetic of ``AirframeEstimate._fold`` with the raw samples written
    into preallocated rows (the form it replaced)."""
    from agents.airframe import _ONE, _RES, FEATURES

    k, n, axes = len(samples), 2 * est.axes, est.axes
    ids = est._raw_ids
    x, nx = np.empty((k, n)), np.empty((k, n))
    nb, u, du = np.zeros((k, len(ids), n)), np.zeros((k, axes)), np.zeros((k, axes))
    given = np.zeros(k, dtype=bool)
    for i, (xi, ui, nbi, dui, nxi) in enumerate(samples):
        x[i], nx[i] = xi, nxi
        if ui is not None:
            u[i], given[i] = ui, True
        else:
            for j, val in enumerate(nbi):
                nb[i, j] = val
        if dui is not None:
            du[i] = dui
    if ids and not given.all():
        me = est._h[est.agent_id]
        offs = np.array([est._h[j] for j in ids])
        acc = ((x - me)[:, None, :] - (nb - offs[None])).sum(axis=1)
        consensus = acc @ est._gain.T / len(ids)
        u[~given] = consensus[~given]
    u += du
    g = np.empty((k, axes, FEATURES + 2))
    g[:, :, 0] = x[:, 0::2]
    g[:, :, 1] = x[:, 1::2]
    g[:, :, 2] = u
    g[:, :, _ONE] = 1.0
    g[:, :, _RES] = nx[:, 1::2] - g[:, :, :FEATURES] @ est._c0
    out: np.ndarray = np.einsum("kai,kaj->aij", g, g)
    return out


@pytest.mark.parametrize("with_given", [False, True])
def test_airframe_fold_of_kept_samples_equals_the_row_form(with_given: bool) -> None:
    """The airframe estimate keeps its raw samples by reference and stacks them at the
    fold: the same sums, to the last bit, as writing each into preallocated rows."""
    from agents.airframe import AirframeEstimate

    swarm = SwarmConfig(agents=6)
    est = AirframeEstimate(1, swarm, VehicleConfig(), MonitorConfig(), RATE, first_check=5)
    nbrs = swarm_graph(swarm).neighbours(1)
    rng = np.random.default_rng(4)
    samples: list[tuple[Any, ...]] = []
    prev: tuple[Any, ...] | None = None
    for t in range(40):
        x = rng.normal(size=4).astype(np.float32).astype(np.float64)
        du = rng.normal(size=2) if t % 7 == 3 else None
        if prev is not None:
            samples.append((*prev, du, x))
        if with_given and t % 5 == 0:
            u = rng.normal(size=2)
            est.observe(x, u, du)
            prev = (x, u, None)
        else:
            vals = [rng.normal(size=4) for _ in nbrs]
            est.observe_consensus(x, nbrs, vals, du)
            prev = (x, None, vals)
    est._fold()
    assert est.samples == len(samples)
    assert np.array_equal(est._moments, _moments_block_form(est, samples))


def _normal_loop_form(est: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """The airframe fit's normal matrix, right-hand side and residual sum, axis by axis
    (the loop ``AirframeEstimate._fit`` replaced)."""
    from agents.airframe import _ONE, _RES, FEATURES

    m, diff = est._moments, est._diff
    k = 2 + (est.axes if est.intercept else 0)
    normal, rhs, rss0 = np.zeros((k, k)), np.zeros(k), 0.0
    for a in range(est.axes):
        normal[:2, :2] += diff @ m[a, :FEATURES, :FEATURES] @ diff.T
        rhs[:2] += diff @ m[a, :FEATURES, _RES]
        rss0 += m[a, _RES, _RES]
        if est.intercept:
            col = 2 + a
            cross = diff @ m[a, :FEATURES, _ONE]
            normal[:2, col] = cross
            normal[col, :2] = cross
            normal[col, col] = m[a, _ONE, _ONE]
            rhs[col] = m[a, _ONE, _RES]
    return normal, rhs, rss0


@pytest.mark.parametrize(("axes", "intercept"), [(2, False), (2, True), (3, False), (3, True)])
def test_airframe_fit_over_all_axes_equals_the_loop(axes: int, intercept: bool,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """``AirframeEstimate._fit`` builds its normal equations for every axis at once: the
    same bits as the per-axis loop (so the same estimate, covariance and fit statistic)."""
    from agents.airframe import AirframeEstimate

    est = AirframeEstimate(1, SwarmConfig(agents=6, axes=axes), VehicleConfig(),
                           MonitorConfig(), RATE, first_check=5)
    est.intercept = intercept
    rng = np.random.default_rng(axes + 2 * intercept)
    captured: list[np.ndarray] = []
    real_eigvalsh = np.linalg.eigvalsh

    def spy(a: np.ndarray) -> Any:  # the normal matrix _fit builds
        captured.append(a.copy())
        return real_eigvalsh(a)

    for trial in range(50):
        g = rng.normal(size=(20 + trial, axes, 5)) * rng.uniform(0.01, 100.0, size=5)
        est._moments = np.einsum("kai,kaj->aij", g, g)
        est.samples = 20 + trial
        normal, rhs, rss0 = _normal_loop_form(est)
        with monkeypatch.context() as mp:
            mp.setattr(np.linalg, "eigvalsh", spy)
            fit = est._fit(est._moments, est.samples)
        assert np.array_equal(captured[-1], normal)
        assert fit is not None
        inv = np.linalg.inv(normal)
        step = inv @ rhs
        assert np.array_equal(fit[0], est.theta0 + step[:2])
        assert fit[2] == max(0.0, rss0 - float(rhs @ step)) / est.residual_var


def test_several_corrections_at_once_are_the_one_by_one_additions() -> None:
    """Held-data corrections of several nodes in one tick (a late host's neighbours all
    held) go in as one addition: the same bits as correcting node by node; a node not in
    the model (removed) is skipped."""
    from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
    from agents.formation import swarm_graph
    from agents.monitor import design_bank

    swarm = SwarmConfig()
    design = design_bank(1, swarm_graph(swarm), swarm, VehicleConfig(), MonitorConfig(), 50.0)
    rng = np.random.default_rng(5)
    corrections = {j: rng.normal(0.0, 0.3, 2) for j in (2, 4, 5, 6)} | {99: np.ones(2)}
    bank = Bank(design)
    bank._x[:] = rng.normal(0.0, 1.0, bank._x.shape)
    want = bank.x_hat.copy()  # node by node, as the single-correction path does
    bd1 = design.filters.bd1
    for j, du in corrections.items():
        row = bank._node_row.get(j)
        if row is not None:
            want[:, row:row + 2, :] += bd1 * np.asarray(du, dtype=float)
    bank._correct(corrections)
    assert bank.x_hat.tobytes() == want.tobytes()
    one = Bank(design)
    one._x[:] = 0.0
    one._correct({4: corrections[4]})
    assert np.array_equal(one.x_hat[:, one._node_row[4]:one._node_row[4] + 2],
                          np.broadcast_to(bd1 * corrections[4], (one.nf, 2, 2)))
