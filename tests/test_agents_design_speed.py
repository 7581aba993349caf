"""The fast monitor design gives the same results to the last bit as the plain forms.

``agents.monitor.design_bank`` runs on every agent's start-up. Its Riccati sequence
(``agents.riccati``) writes into preallocated buffers, gathers the selection products
``X C^T``, inverts S for all filters in one call and tests convergence on blocks of ticks;
its warm-up skips eigenvalues at ticks a bound rules out. These tests pin each shortcut
against the plain numpy expressions it replaced (kept here verbatim): the same arrays byte
for byte, the same stopping tick, the same warm-up.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields
from typing import Any

import numpy as np
import pytest

from agents import filters, riccati
from agents import monitor as mon
from agents.config import EnvironmentConfig, MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.formation import swarm_graph

RATE = 50.0


@pytest.fixture(autouse=True)
def _no_design_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests count and compare the designs' solves: none may come from the disk
    (agents/design_cache.py)."""
    monkeypatch.setenv("MAVGUARD_DESIGN_CACHE", "off")


def _plain_sequence(
    a: np.ndarray, c: np.ndarray, q: np.ndarray, r: np.ndarray, m: np.ndarray,
    p1: np.ndarray, max_ticks: int, structure: Any = None, whitened: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """The Riccati sequence as first written (one expression per line, lists of ticks);
    ``whitened``: the stopping test in S's own metric (designs with gust states)."""
    nf, nr, _ = a.shape
    ct = np.swapaxes(c, 1, 2)
    mt = np.swapaxes(m, 1, 2)
    if structure is not None and nr > riccati.STRUCTURED_MIN_STATES:
        ad1, b, kvec, ln_rr = structure
        n_nodes = nr // 2

        def a_times(x: np.ndarray) -> np.ndarray:
            cols = x.shape[-1]
            xr = x.reshape(nf, n_nodes, 2, cols)
            x0, x1 = xr[:, :, 0, :], xr[:, :, 1, :]
            lk = ln_rr @ (kvec[0] * x0 + kvec[1] * x1)
            out = np.empty_like(xr)
            out[:, :, 0, :] = ad1[0, 0] * x0 + ad1[0, 1] * x1 + b[0] * lk
            out[:, :, 1, :] = ad1[1, 0] * x0 + ad1[1, 1] * x1 + b[1] * lk
            return out.reshape(x.shape)
    else:

        def a_times(x: np.ndarray) -> np.ndarray:
            return a @ x

    p = p1
    gains, covs, sinvs = [], [], []
    converged = False
    s_prev = sinv_prev = None
    for _ in range(max_ticks):
        pct = p @ ct
        s = c @ pct + r
        s = 0.5 * (s + np.swapaxes(s, 1, 2))
        sinv = np.linalg.inv(s)
        ap = a_times(p)
        k = (ap @ ct + m) @ sinv
        kt = np.swapaxes(k, 1, 2)
        aclp = ap - k @ np.swapaxes(pct, 1, 2)
        joseph = np.swapaxes(a_times(np.ascontiguousarray(np.swapaxes(aclp, 1, 2))), 1, 2)
        joseph -= (aclp @ ct) @ kt
        p = joseph + q + k @ (r @ kt - mt) - m @ kt
        p = 0.5 * (p + np.swapaxes(p, 1, 2))
        gains.append(k)
        covs.append(s)
        sinvs.append(sinv)
        if whitened:
            stop = s_prev is not None and bool(
                np.abs(sinv_prev @ (s - s_prev)).sum(axis=2).max() < riccati.COV_TOL)
        else:
            stop = s_prev is not None and np.abs(s - s_prev).max() < riccati.COV_TOL * np.abs(
                s).max()
        if stop:
            converged = True
            break
        s_prev, sinv_prev = s, sinv
    return np.array(gains), np.array(covs), np.array(sinvs), converged


def _plain_warmup(covs: np.ndarray) -> int:
    """Warm-up ticks (without the initialisation tick) with every eigenvalue computed."""
    lchol = np.linalg.cholesky(covs[-1])
    linv = np.linalg.inv(lchol)
    z = linv @ covs @ np.swapaxes(linv, 1, 2)
    worst = np.linalg.eigvalsh(0.5 * (z + np.swapaxes(z, 2, 3))).max(axis=(1, 2))
    over = np.flatnonzero(worst > filters.READY_STD_FACTOR**2)
    return int(over[-1]) + 1 if over.size else 0


def _captured(monkeypatch: pytest.MonkeyPatch, swarm: SwarmConfig, vehicle: VehicleConfig,
              observer: int = 1) -> tuple[tuple[Any, ...], tuple[Any, ...], Any]:
    """(inputs, outputs) of the design's Riccati sequence, and the design."""
    calls: list[tuple[tuple[Any, ...], tuple[Any, ...]]] = []
    real = riccati.sequence

    def recording(*args: Any) -> Any:
        out = real(*args)
        calls.append((args, out))
        return out

    monkeypatch.setattr(riccati, "sequence", recording)
    mon.design_bank.cache_clear()
    try:
        design = mon.design_bank(observer, swarm_graph(swarm), swarm, vehicle, MonitorConfig(),
                                 RATE)
    finally:
        mon.design_bank.cache_clear()
    assert len(calls) == 1
    return calls[0][0], calls[0][1], design


CASES = [
    ("hexagon", SwarmConfig(), VehicleConfig(), 1),
    ("hexagon-noisy-3d", SwarmConfig(axes=3), VehicleConfig(process_noise=0.05,
                                                             sensor_noise_m=0.01), 4),
    ("9-circulant", SwarmConfig(agents=9, graph_name="circulant:1,3", formation_name="circle"),
     VehicleConfig(), 2),
    ("22-cycle-structured", SwarmConfig(agents=22, graph_name="cycle", formation_name="circle"),
     VehicleConfig(process_noise=0.05), 1),
    ("8-circulant-gusts-whitened-stop",
     SwarmConfig(agents=8, graph_name="circulant:1,2", formation_name="circle"),
     VehicleConfig(process_noise=0.05, sensor_noise_m=0.01,
                   environment=EnvironmentConfig(gust_std=0.1, gust_tau_s=2.0)), 1),
    ("8-circulant-wind-whitened-stop",
     SwarmConfig(agents=8, graph_name="circulant:1,2", formation_name="circle"),
     VehicleConfig(process_noise=0.05, sensor_noise_m=0.01,
                   environment=EnvironmentConfig(wind_accel=(0.3, 0.1, 0.0))), 1),
]


def _same(x: np.ndarray, y: np.ndarray) -> bool:
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


@pytest.mark.parametrize(("label", "swarm", "vehicle", "observer"), CASES,
                         ids=[c[0] for c in CASES])
def test_sequence_and_warmup_match_the_plain_forms(
    monkeypatch: pytest.MonkeyPatch, label: str, swarm: SwarmConfig, vehicle: VehicleConfig,
    observer: int,
) -> None:
    args, fast, design = _captured(monkeypatch, swarm, vehicle, observer)
    if label.endswith("structured"):
        assert args[0].shape[1] > riccati.STRUCTURED_MIN_STATES  # the Kronecker path ran
    plain = _plain_sequence(*args)
    assert fast[3] == plain[3]
    for got, want in zip(fast[:3], plain[:3], strict=True):
        assert _same(got, want)
    assert design.sequence_ticks == plain[0].shape[0]
    assert design.warmup_ticks == 1 + _plain_warmup(plain[1])
    assert _same(design.filters.sinv_table, plain[2] / design.noise.quant_var)


@pytest.mark.parametrize(("swarm", "observer"), [
    (SwarmConfig(), 1),
    (SwarmConfig(agents=8, graph_name="circulant:1,2", formation_name="circle"), 1),
], ids=["hexagon", "8-circulant"])
def test_a_wind_designs_sequence_runs_until_s_settles_in_its_own_metric(
    swarm: SwarmConfig, observer: int,
) -> None:
    """Steady wind at the noisy level (the common-mode state on, no gust states): relative
    to S's largest entry (the common-mode velocities, ~(0.02 m/s)^2) the sequence stopped
    at tick 51 with S still changing by ~24 COV_TOL a tick relative to itself in another
    direction, and that early gain was held for the whole flight. It now stops where S has
    settled in every direction, the warm-up still within 0.5 s (docs/detection.md)."""
    vehicle = VehicleConfig(process_noise=0.05, sensor_noise_m=0.01,
                            environment=EnvironmentConfig(wind_accel=(0.3, 0.1, 0.0)))
    mon.design_bank.cache_clear()
    try:
        fd = mon.design_bank(observer, swarm_graph(swarm), swarm, vehicle, MonitorConfig(),
                             RATE).filters
    finally:
        mon.design_bank.cache_clear()
    assert fd.extra_states == 1 and fd.converged
    s = np.linalg.inv(fd.sinv_table[-2:])
    change = np.abs(fd.sinv_table[-2] @ (s[1] - s[0])).sum(axis=2).max()
    assert change < riccati.COV_TOL, change
    assert fd.warmup_ticks / RATE <= 0.5


@pytest.mark.parametrize("max_ticks", [1, 2, 3, 9, 17, 40])
def test_block_stopping_test_stops_where_the_per_tick_test_does(
    monkeypatch: pytest.MonkeyPatch, max_ticks: int,
) -> None:
    """Short limits (partial blocks, the limit hit) and both block sizes."""
    args, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig())
    short = args[:6] + (max_ticks,) + args[7:]
    plain = _plain_sequence(*short)
    for every in (1, riccati.CHECK_EVERY, 5):
        monkeypatch.setattr(riccati, "CHECK_EVERY", every)
        fast = riccati.sequence(*short)
        assert fast[3] == plain[3]
        assert all(_same(g, w) for g, w in zip(fast[:3], plain[:3], strict=True))


def test_block_stopping_test_finds_the_first_converged_tick(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A looser tolerance stops early inside a block: the same tick as the per-tick test."""
    args, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig())
    for tol in (1e-2, 3e-3, 1e-3):
        monkeypatch.setattr(riccati, "COV_TOL", tol)
        plain = _plain_sequence(*args)
        fast = riccati.sequence(*args)
        assert plain[3] and fast[3]
        assert fast[0].shape[0] == plain[0].shape[0]
        assert all(_same(g, w) for g, w in zip(fast[:3], plain[:3], strict=True))


def test_products_without_gathers_when_they_would_not_be_exact(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A -0 in R (a gathered -0 + -0 keeps its sign, the product's +0 + -0 does not), a C
    that is not a selection, an R that is not diagonal: the plain products where a shortcut
    would not be exact, still the same bits as the plain form."""
    args, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig())
    a, c, q, r, m, p1, _, structure = args[:8]
    r_neg = np.where(r == 0.0, -0.0, r)
    c_scaled = c * 1.5
    r_full = r + 0.1  # not diagonal: gathers, but R K^T and sym(S) as products
    cases = [(a, c, q, r_neg, m, p1, 60, structure), (a, c_scaled, q, r, m, p1, 60, structure),
             (a, c, q, r_full, m, p1, 60, structure)]
    for case in cases:
        plain = _plain_sequence(*case)
        fast = riccati.sequence(*case)
        assert fast[3] == plain[3]
        assert all(_same(g, w) for g, w in zip(fast[:3], plain[:3], strict=True))


def test_singular_innovation_covariance_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    """S = 0 (no prior, no measurement noise): np.linalg.inv raises, as the plain form does."""
    args, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig())
    a, c, q, r, m, p1, _, structure = args[:8]
    zero = (a, c, q, np.zeros_like(r), np.zeros_like(m), np.zeros_like(p1), 5, structure)
    with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
        _plain_sequence(*zero)
    with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
        riccati.sequence(*zero)


@pytest.mark.slow
def test_design_does_not_import_numpy_ma() -> None:
    """np.setdiff1d pulled in numpy.ma (~9 ms on every agent's start-up)."""
    code = (
        "import sys\n"
        "from agents.config import MonitorConfig, SwarmConfig, VehicleConfig\n"
        "from agents.formation import swarm_graph\n"
        "from agents.monitor import design_bank\n"
        "sw = SwarmConfig()\n"
        "design_bank(1, swarm_graph(sw), sw, VehicleConfig(), MonitorConfig(), 50.0)\n"
        "print('numpy.ma' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert res.stdout.strip() == "False"


def _fields_bytes(design: mon.BankDesign | filters.FilterDesign) -> dict[str, Any]:
    """Every field of a design (its filters' too); arrays as (dtype, shape, bytes)."""
    out: dict[str, Any] = {}
    for f in fields(design):
        value = getattr(design, f.name)
        if isinstance(value, np.ndarray):
            out[f.name] = (value.dtype.str, value.shape, value.tobytes())
        elif isinstance(value, filters.FilterDesign):
            out[f.name] = _fields_bytes(value)
        else:
            out[f.name] = repr(value)
    return out


ASYMMETRIC = SwarmConfig(edges=tuple((i, i % 6 + 1) for i in range(1, 7)) + ((1, 3), (1, 4)))
"""The hexagon with two chords at node 1: no rotation or reflection maps it onto itself, so
every bank has its own design (identity frames)."""


BATCH_CASES = [
    ("hexagon", SwarmConfig(), VehicleConfig(), None),
    ("hexagon-chord", ASYMMETRIC, VehicleConfig(), None),
    ("hexagon-noisy-3d", SwarmConfig(axes=3),
     VehicleConfig(process_noise=0.05, sensor_noise_m=0.01), None),
    # degrees 2 and 3 after the removal: two batches, sequences of different lengths
    ("8-circulant-removed", SwarmConfig(agents=8, graph_name="circulant:1,2",
                                        formation_name="circle"), VehicleConfig(), 3),
    ("7-cycle-removed", SwarmConfig(agents=7, graph_name="cycle", formation_name="circle"),
     VehicleConfig(alpha=-0.1, beta=-0.2), 2),
]


@pytest.mark.parametrize(("label", "swarm", "vehicle", "removed"), BATCH_CASES,
                         ids=[c[0] for c in BATCH_CASES])
def test_batched_designs_equal_the_single_designs(
    label: str, swarm: SwarmConfig, vehicle: VehicleConfig, removed: int | None,
) -> None:
    graph = swarm_graph(swarm)
    if removed is not None:
        graph = graph.without(removed)
    args = (graph, swarm, vehicle, MonitorConfig(), RATE)
    mon.design_bank.cache_clear()
    try:
        single = {i: _fields_bytes(mon.design_bank(i, *args)) for i in graph.nodes}
        lengths = {mon.design_bank(i, *args).sequence_ticks for i in graph.nodes}
        mon.design_bank.cache_clear()
        batched = mon.design_banks(graph.nodes, *args)
        assert sorted(batched) == list(graph.nodes)
        for i in graph.nodes:
            assert mon.design_bank(i, *args) is batched[i]  # memoised: what Supervisors get
            assert _fields_bytes(batched[i]) == single[i], i
    finally:
        mon.design_bank.cache_clear()
    if removed is not None:
        assert len(lengths) > 1  # the batch stopped each design at its own tick


def test_batch_stops_each_design_at_its_own_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two designs with different stopping ticks (a looser tolerance for one is emulated by
    a shorter limit on its own run) come out of one batch as they do alone; a batch that
    hits the limit reports each design unconverged."""
    args, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig(), 1)
    args4, _, _ = _captured(monkeypatch, SwarmConfig(), VehicleConfig(), 4)
    a, c, q, r, m, p1, max_ticks, _ = args[:8]
    a4, c4, q4, r4, m4, p14, _, _ = args4[:8]
    for limit in (max_ticks, 50):
        both = riccati.batch(*(np.concatenate(x) for x in ((a, a4), (c, c4), (q, q4),
                                                                 (r, r4), (m, m4), (p1, p14))),
                                  limit, None, groups=2)
        for g, one in enumerate((args, args4)):
            alone = riccati.sequence(*one[:6], limit, None)
            assert both[3][g] == alone[0].shape[0]
            assert both[4][g] == alone[3]
            for got, want in zip(both[:3], alone[:3], strict=True):
                assert _same(np.ascontiguousarray(got[: both[3][g], 2 * g: 2 * g + 2]), want)


def test_batched_designs_leave_out_missing_uios_and_redo_failed_batches(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    swarm = ASYMMETRIC
    graph = swarm_graph(swarm)
    args = (graph, swarm, VehicleConfig(), MonitorConfig(), RATE)

    def fails(*a: Any, **k: Any) -> Any:
        raise np.linalg.LinAlgError("Singular matrix")

    mon.design_bank.cache_clear()
    try:
        want = {i: _fields_bytes(mon.design_bank(i, *args)) for i in (5, 6)}  # degree 2 both
        mon.design_bank.cache_clear()
        monkeypatch.setattr(riccati, "batch", fails)
        with pytest.raises(np.linalg.LinAlgError):
            mon.design_bank(5, *args)  # one design alone fails as it did
        monkeypatch.undo()
        real = riccati.batch
        calls: list[int] = []

        def batch_fails(*a: Any, groups: int = 1, **k: Any) -> Any:
            calls.append(groups)
            if groups > 1:
                raise FloatingPointError("overflow")
            return real(*a, groups=groups, **k)

        monkeypatch.setattr(riccati, "batch", batch_fails)
        got = mon.design_banks((5, 6), *args)
        assert calls == [2, 1, 1]  # the batch, then each design alone
        assert {i: _fields_bytes(d) for i, d in got.items()} == want
        monkeypatch.undo()
        # an observer without a UIO is left out, and design_bank then raises for it
        real_report = filters.existence_report

        def no_uio_at_2(observer: int, *a: Any, **k: Any) -> dict[int, str | None]:
            out = real_report(observer, *a, **k)
            return {s: "no UIO: test" for s in out} if observer == 2 else out

        monkeypatch.setattr(filters, "existence_report", no_uio_at_2)
        mon.design_bank.cache_clear()
        got = mon.design_banks(graph.nodes, *args)
        assert sorted(got) == [1, 3, 4, 5, 6]
        with pytest.raises(DesignError, match="UIO at UAV-2 for suspect UAV-1: no UIO: test"):
            mon.design_bank(2, *args)
    finally:
        mon.design_bank.cache_clear()


def test_design_memo_keeps_the_most_recent_designs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mon, "DESIGN_MEMO_SIZE", 2)
    swarm = SwarmConfig()
    args = (swarm_graph(swarm), swarm, VehicleConfig(), MonitorConfig(), RATE)
    mon.design_bank.cache_clear()
    try:
        d1 = mon.design_bank(1, *args)
        d2 = mon.design_bank(2, *args)
        assert mon.design_bank(1, *args) is d1  # 1 is now the most recent
        mon.design_bank(3, *args)  # drops 2
        assert mon.design_bank(1, *args) is d1
        assert mon.design_bank(2, *args) is not d2
    finally:
        mon.design_bank.cache_clear()
