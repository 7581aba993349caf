"""Several agents' banks stepped as one: the fresh-data fast path over stacked arrays.

A host steps many agents each tick, and each :class:`agents.bank.Bank` step is ~35 numpy
calls on small arrays (the innovations, the one-shot and sequential statistics, ``Phi X``
and the gain): per agent, most of its cost is the calls, not the arithmetic. The banks of
observers whose neighbourhoods a symmetry of the graph maps onto each other share one
:class:`agents.filters.FilterDesign` (:mod:`agents.monitor`), so in a tick where they all
take the fast path at the same position in the gain sequence, their steps are the same
operations on arrays of the same shapes: :func:`step_banks` stacks them over the banks
and makes each call once for all of them.

The group's state lives in its stacks between ticks (:class:`_Group`): the estimates state
first, (2N, K, F, axes), so that ``Phi X`` of every filter of every bank is one product
on the stack as it is. Session 15's stacks were bank first, and their ``Phi X`` needed two
transposes and a wide gather a tick: in process at N = 100 a stacked step cost 37.5-43.9
µs per bank that way, 22.6-22.9 this way, against 64.8-86.6 one by one (docs/design.md).

The agents' steps reach their bank step as generators (:data:`Steps`): a host drives all
the agents it steps in a tick to their bank steps (:func:`drive_all`), steps the banks,
and sends each its statistics back. :func:`drive` runs one step with its bank on its own.

The same bits as one by one: the elementwise operations are the same on every element,
each product entry (``S^-1 e``, ``W e``, ``K e``, ``Phi X``) is the same dot product of
the same numbers, and the reductions run over the same contiguous trailing axes.
:func:`_stacks_exactly` checks the products and the einsum on random data against the
one-by-one calls of the numpy and BLAS at hand, once per design and group size, and a
group that fails it is stepped one by one. ``tests/test_bank_batch.py`` pins every output
and every piece of state a step leaves against the banks stepped one by one.

The stacked path covers the warm-up too: the gain sequence at one index for the whole
group, the sequential sums while they fill (each bank's counts its row of a stack, the
sums masked by them as one by one) and the filters not yet tested (every one restarts).
A request it does not cover (held or missing data, corrections, a filter not started or
at its own sequence position, a non-finite estimate) is stepped by
:meth:`Bank.step_values`, so the results are those of the banks stepped one by one in any
case.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Generator, Mapping, Sequence
from typing import Any, Concatenate, NamedTuple, ParamSpec, TypeVar

import numpy as np
from numpy.typing import NDArray

from agents.bank import Bank
from agents.blocked import BlockedProduct
from agents.sequential import ScaleCusum, count_innovation, mask_unsummed

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
AnyArray = NDArray[Any]

MIN_GROUP = 2
"""Fewer banks than this in a group: one by one (nothing to share)."""

_matmul, _subtract, _add_reduce = np.matmul, np.subtract, np.add.reduce
_maximum, _max_reduce, _fmax_reduce = np.maximum, np.maximum.reduce, np.fmax.reduce
_einsum, _multiply, _add = np.einsum, np.multiply, np.add

_MIXTURE_SUMS = "kwfd,kwfd->wkf"
"""The mixture's squared sums of K banks' (K, window, F, d) sums, window first."""


class BankStep(NamedTuple):
    """One bank's step of a tick, as :meth:`Bank.step_values` takes it (one per agent-tick:
    a tuple, the cheapest object to build)."""

    bank: Bank
    values: list[FloatArray]
    stale: list[int]
    corrections: Mapping[int, FloatArray] | None

    def run(self) -> FloatArray:
        """The step, one by one."""
        return self.bank.step_values(self.values, self.stale, self.corrections)


T = TypeVar("T")

Steps = Generator[BankStep, FloatArray, T]
"""A step that yields its bank's step and takes its statistics back (one bank step at
most: :meth:`agents.supervisor.Supervisor.steps` and what calls it)."""


def drive(steps: Steps[T]) -> T:
    """Run ``steps`` to its end, its bank stepped on its own."""
    try:
        request = next(steps)
        while True:
            request = steps.send(request.run())
    except StopIteration as done:
        return done.value


S = TypeVar("S")
P = ParamSpec("P")


def driven(steps: Callable[Concatenate[S, P], Steps[T]]) -> Callable[Concatenate[S, P], T]:
    """The method that runs the generator method ``steps`` with :func:`drive` (its bank
    stepped on its own): ``step = driven(steps)`` in a class body. It calls the instance's
    own ``steps`` by name, so whatever replaces that (a subclass, a test's spy) serves
    both."""
    name = steps.__name__

    def run(self: S, /, *args: P.args, **kwargs: P.kwargs) -> T:
        return drive(getattr(self, name)(*args, **kwargs))

    run.__name__ = run.__qualname__ = name.removesuffix("s")
    run.__doc__ = f"One step: :meth:`{name}` with its bank stepped on its own."
    return run


def drive_all(steps: Sequence[Steps[Any]],
              after: Callable[[int], None] | None = None) -> list[Any]:
    """Run every one of ``steps`` to its end, their bank steps of one round stepped together
    (:func:`step_banks`); returns their values in order. ``after(i)``, when given, runs as
    soon as step ``i`` has ended (a host reads what came in meanwhile)."""
    out: list[Any] = [None] * len(steps)
    waiting: list[tuple[int, Steps[Any], BankStep]] = []
    for i, st in enumerate(steps):
        try:
            waiting.append((i, st, next(st)))
        except StopIteration as done:
            out[i] = done.value
            if after is not None:
                after(i)
    while waiting:
        stats = step_banks([req for _, _, req in waiting])
        more = []
        for (i, st, _), got in zip(waiting, stats, strict=True):
            try:
                more.append((i, st, st.send(got)))
            except StopIteration as done:
                out[i] = done.value
                if after is not None:
                    after(i)
        waiting = more
    return out


_EXACT: dict[int, tuple[weakref.ref[Any], dict[int, bool]]] = {}
"""id of a filter design -> (the design, weakly; group size -> the stacked products give
the one-by-one bits). A later design at a dead one's address is checked afresh."""


def step_banks(requests: Sequence[BankStep]) -> list[FloatArray]:
    """The statistics of every request (as :meth:`BankStep.run` returns them), in order;
    the groups of stackable requests stepped as one."""
    out: list[FloatArray | None] = [None] * len(requests)
    groups: dict[tuple[object, ...], list[int]] = {}
    for i, req in enumerate(requests):
        key = _group_key(req)
        if key is None:
            out[i] = req.run()
        else:
            groups.setdefault(key, []).append(i)
    for members in groups.values():
        banks = [requests[i].bank for i in members]
        got = None
        if len(members) >= MIN_GROUP and _exact(banks[0], len(banks)):
            got = _step_group(banks, [requests[i].values for i in members])
        if got is None:  # one by one
            got = [requests[i].run() for i in members]
        for i, stats in zip(members, got, strict=True):
            out[i] = stats
    return out  # type: ignore[return-value]


def _group_key(req: BankStep) -> tuple[object, ...] | None:
    """What banks must share to be stepped as one (None: this one goes one by one)."""
    b = req.bank
    if req.stale or req.corrections or not b.nf or not b._started:
        return None
    u = -1 if b._steady else b._uniform
    if not b._steady and u < 0:
        return None
    seq = b._seq
    # (the sums' counts and the filters' warmth need not match: each bank keeps its counts,
    # and ``u`` with the design tells whether the group's filters are warm)
    pos = -1 if seq is None else seq._pos
    fd = b.design.filters
    return (id(fd), b._steady, u, pos, b._blocked_fast is not None, len(req.values))


def _exact(bank: Bank, k: int) -> bool:
    """The stacked products of ``k`` banks of ``bank``'s design give the one-by-one bits
    (random data; once per design and size)."""
    fd = bank.design.filters
    entry = _EXACT.get(id(fd))
    if entry is None or entry[0]() is not fd:
        entry = _EXACT[id(fd)] = (weakref.ref(fd), {})
    sizes = entry[1]
    got = sizes.get(k)
    if got is None:
        got = sizes[k] = _stacks_exactly(bank, k)
    return got


def _stacks_exactly(bank: Bank, k: int) -> bool:
    rng = np.random.default_rng(7)
    d = bank.design
    fd = d.filters
    nf, axes, full = bank.nf, d.axes, bank._full
    m2 = fd.meas_rows.shape[1]
    gain, sinv, whiten = fd.gain_table[0], fd.sinv_table[0], fd.whiten_table[0]
    e = rng.standard_normal((k, nf, m2, axes))
    x = rng.standard_normal((k, full, nf, axes))
    stacked = _products(bank, k, e, x, gain, sinv, whiten)
    for j in range(k):
        # exactly as Bank.step_values computes them: into its buffers' layouts
        se, z = np.empty((nf, m2, axes)), np.empty((nf, m2, axes))
        _matmul(sinv, e[j], se)
        _matmul(whiten, e[j], z)
        ge_t = np.empty((full, nf, axes))
        _matmul(gain, e[j], ge_t.transpose(1, 0, 2))
        x2 = np.ascontiguousarray(x[j]).reshape(full, -1)
        bf = bank._blocked_fast
        if bf is not None:
            blk = bf[0]
            out = np.empty((blk.padded_rows // blk.block_rows, blk.block_rows, x2.shape[1]))
            blk.into(x2, out, blk.gather_buffer(x2.shape[1]))
            prod = out.reshape(-1, x2.shape[1])[:full]
        else:
            prod = np.empty((full, x2.shape[1]))
            _matmul(fd.phi, x2, prod)
        sq = se * e[j]
        one = (se, z, ge_t.transpose(1, 0, 2), prod.reshape(full, nf, axes),
               _add_reduce(sq, (1, 2)))
        if not all(np.array_equal(a[j], b) for a, b in zip(stacked[:3], one[:3], strict=True)):
            return False
        if not np.array_equal(stacked[3][:, j], one[3]) or not np.array_equal(
                stacked[4][j], one[4]):
            return False
    sums = rng.standard_normal((k, 6, nf, m2 * axes))
    lam = _einsum(_MIXTURE_SUMS, sums, sums)
    return all(np.array_equal(_einsum("wfd,wfd->wf", sums[j], sums[j]), lam[:, j])
               for j in range(k))


def _products(bank: Bank, k: int, e: FloatArray, x: FloatArray, gain: FloatArray,
              sinv: FloatArray, whiten: FloatArray) -> tuple[FloatArray, ...]:
    """The stacked products of :func:`_step_group` (S^-1 e, W e, K e, Phi X, the chi2 sum)
    of ``k`` banks' innovations ``e`` (K, F, 2m, axes) and estimates ``x`` (K, 2N, F, axes),
    in the layouts :func:`_step_group` computes them in."""
    full, nf, axes = bank._full, bank.nf, bank.design.axes
    se = _matmul(sinv, e)
    sq = se * e
    ge = np.empty((k, nf, full, axes))
    _matmul(gain, e, ge)  # as _step_group: (K, F, 2N, axes)
    xs = np.ascontiguousarray(x.transpose(1, 0, 2, 3))  # the group's layout (2N, K, F, axes)
    out = _phi_out(bank, k)
    return (se, _matmul(whiten, e), ge, _phi_x(bank, xs, out, _gathered(bank, k)),
            _add_reduce(sq, (2, 3)))


def _phi_out(bank: Bank, k: int) -> FloatArray:
    """An output buffer of :func:`_phi_x` for ``k`` banks."""
    cols = k * bank.nf * bank.design.axes
    bf = bank._blocked_fast
    if bf is None:
        return np.empty((bank._full, cols))
    blk = bf[0]
    return np.empty((blk.padded_rows // blk.block_rows, blk.block_rows, cols))


def _gathered(bank: Bank, k: int) -> FloatArray | None:
    bf = bank._blocked_fast
    return None if bf is None else bf[0].gather_buffer(k * bank.nf * bank.design.axes)


def _phi_x(bank: Bank, x: FloatArray, out: FloatArray,
           gathered: FloatArray | None) -> FloatArray:
    """``Phi X`` of the estimates ``x`` (2N, K, F, axes), C-contiguous, into ``out``
    (:func:`_phi_out`), blocked where the bank is; returns it as (2N, K, F, axes), a view
    of ``out``. Every column is one bank's filter's axis: the same dot products as
    one by one (:func:`_stacks_exactly` checks it on the BLAS at hand)."""
    full = bank._full
    x2 = x.reshape(full, -1)
    bf = bank._blocked_fast
    if bf is None:
        _matmul(bank.design.filters.phi, x2, out)
        return out.reshape(x.shape)
    assert gathered is not None
    bf[0].into(x2, out, gathered)
    return out.reshape(-1, x2.shape[1])[:full].reshape(x.shape)


class _Group:
    """What a group of banks keeps between its stacked steps: their stacked indices and
    ``w`` (fixed with the banks), the buffers of their products, and the stacked arrays
    their state lives in since the last one, so a tick stacks nothing that the last one
    left stacked.

    The estimates are stacked state first, (2N, K, F, axes): ``Phi X`` of all K banks is
    then one product on the stack as it is (no transposes), written into the one of two
    buffers the current estimates are not in. Each bank's ``_x`` is its (2N, F, axes)
    view ``stack[:, j]`` (not contiguous: :meth:`agents.bank.Bank.step_values` takes a
    copy of it before it steps alone). Mixture sums (K, window, F, d) and variance CUSUMs
    (K, F, d) are stacked bank first, each bank's array its contiguous row."""

    def __init__(self, banks: list[Bank]) -> None:
        self.banks = list(banks)
        b0 = banks[0]
        k, nf, axes, full = len(banks), b0.nf, b0.design.axes, b0._full
        nv = 2 * axes * (1 + nf)  # v: own state, then each suspect's
        row = nf * axes  # a bank's estimate row: index (state, filter, axis) -> state, rest
        bank_of = (np.arange(k) * row)[:, None, None, None]

        def stacked_index(local: IntArray) -> IntArray:
            return (local // row * (k * row))[None] + bank_of + (local % row)[None]

        self.x_in = stacked_index(b0._x_in)
        self.x_meas = stacked_index(b0._x_meas)
        self.v_in = np.stack([b._v_in + j * nv for j, b in enumerate(banks)])
        self.v_meas = np.stack([b._v_meas + j * nv for j, b in enumerate(banks)])
        self.w = np.stack([b._w for b in banks], axis=1)  # (2N, K, F, axes)
        self.out = (_phi_out(b0, k), _phi_out(b0, k))
        self.gathered = _gathered(b0, k)
        self.ge = np.empty((k, nf, full, axes))
        self._held: dict[str, tuple[AnyArray, list[AnyArray]]] = {}

    def stacked(self, name: str, rows: list[AnyArray],
                axis: int = 0) -> tuple[AnyArray, list[AnyArray]]:
        """The stack ``name`` and its rows, when ``rows`` (each bank's array) are still its
        rows; else ``rows`` stacked anew along ``axis`` (a copy, whose rows the banks must
        take)."""
        got = self._held.get(name)
        if got is not None and all(r is v for r, v in zip(rows, got[1], strict=True)):
            return got
        return self.hold(name, np.stack(rows, axis=axis), axis)

    def hold(self, name: str, arr: AnyArray,
             axis: int = 0) -> tuple[AnyArray, list[AnyArray]]:
        """Keep ``arr`` as the stack ``name``; returns it and its rows along ``axis`` (the
        banks' arrays)."""
        rows = list(arr) if axis == 0 else [arr[:, j] for j in range(arr.shape[1])]
        got = self._held[name] = (arr, rows)
        return got

    def out_for(self, x: FloatArray) -> FloatArray:
        """The product buffer the estimates ``x`` are not in."""
        first = self.out[0]
        return self.out[1] if np.may_share_memory(x, first) else first


_GROUPS: dict[tuple[int, ...], _Group] = {}
"""Group (its banks' ids) -> its :class:`_Group` (an id is reused once its bank is gone:
the group's own list of banks is compared)."""


def _group(banks: list[Bank]) -> _Group:
    key = tuple(id(b) for b in banks)
    got = _GROUPS.get(key)
    if got is None or any(g is not b for g, b in zip(got.banks, banks, strict=True)):
        if len(_GROUPS) > 64:
            _GROUPS.clear()
        got = _GROUPS[key] = _Group(banks)
    return got


def _step_group(banks: list[Bank],
                values: list[list[FloatArray]]) -> list[FloatArray] | None:
    """:meth:`Bank.step_values`'s fast path for every bank of one group, stacked (None,
    nothing changed: step them one by one)."""
    b0 = banks[0]
    d0 = b0.design
    fd = d0.filters
    k, nf, axes = len(banks), b0.nf, d0.axes
    grp = _group(banks)
    steady = b0._steady
    if steady:
        gain, sinv = fd.gain_ss, fd.sinv_ss
    else:
        u = b0._uniform
        gain, sinv = fd.gain_table[u], fd.sinv_table[u]
    v = np.concatenate([a for vals in values for a in vals], dtype=np.float64)
    if v.size != k * 2 * axes * (1 + nf):
        return None  # a value of another size: one by one (its error is the bank's)
    inputs = v[grp.v_in]
    x, rows = grp.stacked("x", [b._x for b in banks], axis=1)  # (2N, K, F, axes)
    if not (BlockedProduct.finite(inputs) and BlockedProduct.finite(x)):
        return None  # one by one: a non-finite X takes the dense product
    for b, row in zip(banks, rows, strict=True):
        b._x = row  # (the same numbers, now its row of the stack)
    xf = x.reshape(-1)
    xf[grp.x_in] = inputs  # (in place, as one by one: each bank's estimate takes its input)
    e = _subtract(v[grp.v_meas], xf[grp.x_meas])  # (K, F, 2m, axes)
    se = _matmul(sinv, e)
    se *= e
    chi2 = _add_reduce(se, (2, 3))  # (K, F)
    seq = b0._seq
    if seq is not None:
        wt = fd.whiten_ss if steady else fd.whiten_table[u]
        warm = steady or u >= b0._warm_from  # else no filter is tested yet (all restart)
        z = _matmul(wt, e).reshape(k, nf, -1)  # (K, F, d)
        lam = _maximum(_mixture(grp, banks, z, warm), _scale(grp, banks, z, warm))
        lam_max = _max_reduce(lam, axis=1).tolist()
        chi2_max = _fmax_reduce(chi2, axis=1).tolist()
        stats = _maximum(chi2, lam * b0._seq_scale)
    else:
        stats = chi2
    # Phi X for every filter of every bank: (2N, 2N) x (2N, K F axes), the stack as it is
    nxt = _phi_x(b0, x, grp.out_for(x), grp.gathered)  # (2N, K, F, axes)
    nxt += grp.w
    ge = grp.ge
    _matmul(gain, e, ge)  # K e: (K, F, 2N, axes)
    nxt += ge.transpose(2, 0, 1, 3)
    _, nxt_rows = grp.hold("x", nxt, axis=1)
    out = []
    for j, b in enumerate(banks):  # what Bank.step_values' fast path leaves, bank by bank
        b._last_values = values[j]
        b._prev = b._x
        b._x = nxt_rows[j]
        if seq is not None:
            b._keep_tests(chi2[j], lam[j], lam_max[j] >= b._half_h
                          or chi2_max[j] >= fd.undecided_chi2)
        if not steady:
            b._advance_uniform()
        b._count_tick()
        sj = stats[j]
        out.append(sj if not b._permuted else sj[b._order])
    return out


def _mixture(grp: _Group, banks: list[Bank], z: FloatArray, warm: bool) -> FloatArray:
    """:meth:`agents.sequential.MixtureCusum.update` of every bank (``warm``: every filter
    valid, else none), stacked: (K, F) statistics; each bank's sums its (window, F, d) row
    of the stack, and while some bank's sums fill (or restart) its counts its (F,) row."""
    seqs = [b._seq for b in banks]
    s0 = seqs[0]
    assert s0 is not None
    w = s0.window
    pos = (s0._pos + 1) % w
    sums, rows = grp.stacked("sums", [s._sums for s in seqs])  # type: ignore[union-attr]
    for s, row in zip(seqs, rows, strict=True):
        s._sums = row  # type: ignore[union-attr]
    _add(sums, z[:, None], out=sums)  # every running start takes this tick's innovation
    sums[:, pos] = z  # and the oldest start gives way to a new one
    counts = None
    if not warm or not all(s._full for s in seqs):  # type: ignore[union-attr]
        # the counts as one by one (a full bank's stay at the window)
        counts, crows = grp.stacked("count", [s.count for s in seqs])  # type: ignore[union-attr]
        count_innovation(counts, w, None if warm else np.zeros(counts.shape, dtype=bool))
        full = (counts.min(axis=1) >= w).tolist()
        for s, row, f in zip(seqs, crows, full, strict=True):
            s.count, s._full = row, f  # type: ignore[union-attr]
        if all(full):
            counts = None
    # (window, K, F): the window first, so that the largest over it is a fast reduction
    lam = _einsum(_MIXTURE_SUMS, sums, sums)
    a, b, n = s0._by_pos[pos]
    _multiply(lam, a[:, :, None], out=lam)
    _subtract(lam, b[:, :, None], out=lam)
    if counts is not None:
        mask_unsummed(lam, n, counts)
    out = _max_reduce(lam, axis=0)
    _maximum(out, 0.0, out=out)
    for j, s in enumerate(seqs):
        assert s is not None
        s._pos = pos
        s.last = out[j]
    return out


def _scale(grp: _Group, banks: list[Bank], z: FloatArray, warm: bool) -> FloatArray:
    """:meth:`agents.sequential.ScaleCusum.update` of every bank (``warm``: every filter
    valid, else none), stacked: (K, F) statistics; each bank's CUSUMs its (F, d) row of
    the stack."""
    cus = [b._seq_var for b in banks]
    c0 = cus[0]
    assert c0 is not None
    g, rows = grp.stacked("g", [c._g for c in cus])  # type: ignore[union-attr]
    for c, row in zip(cus, rows, strict=True):
        c._g = row  # type: ignore[union-attr]
    k, nf, d = g.shape
    out = ScaleCusum.stacked(g.reshape(k * nf, d), c0).update(
        z.reshape(k * nf, d), None if warm else np.zeros(k * nf, dtype=bool))
    out = out.reshape(k, nf)
    for j, c in enumerate(cus):
        assert c is not None
        c.last = out[j]
    return out
