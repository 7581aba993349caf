"""The running bank at one agent: its filters' estimates, stepped once per tick.

The filters, their noise model and their gain sequences are designed in
:mod:`agents.monitor` (a :class:`agents.monitor.BankDesign`); a :class:`Bank` holds one
agent's state of them: per filter the estimate of the reduced state and the position in
the gain sequence, with the fresh-data fast path and the general path (missing data,
(re)initialisation). ``tests/test_agents_fastpath.py`` pins the first to the second.
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from agents.blocked import BlockedProduct, blocked_product
from agents.filters import FilterDesign
from agents.monitor import BankDesign
from agents.sequential import CAP_MARGIN, UNDECIDED_FRACTION, MixtureCusum, ScaleCusum

FloatArray = NDArray[np.float64]

_matmul = np.matmul
_subtract = np.subtract
_add_reduce = np.add.reduce
_fmax_reduce = np.fmax.reduce
_max_reduce = np.maximum.reduce
_maximum = np.maximum
_finite = BlockedProduct.finite

_BLOCKED: dict[int, tuple[weakref.ref[FilterDesign], BlockedProduct | None]] = {}
"""The blocked ``Phi X`` of each live filter design by ``id`` (:mod:`agents.blocked`), worked
out once for every bank that shares the design (the observers of one automorphism orbit);
an entry goes with its design."""


def _blocked(fd: FilterDesign, k: int) -> BlockedProduct | None:
    """:func:`agents.blocked.blocked_product` of ``fd.phi`` for ``k`` columns, memoised."""
    key = id(fd)
    got = _BLOCKED.get(key)
    if got is None or got[0]() is not fd:

        def forget(_: object) -> None:
            _BLOCKED.pop(key, None)

        got = _BLOCKED[key] = (weakref.ref(fd, forget), blocked_product(fd.phi, k))
    return got[1]


class Bank:
    """Runtime state of a bank: per-filter estimates and position in the gain sequence.

    Call :meth:`step` once per tick from the tick the bank was built on. Inside, everything
    is in the frame of the design (:attr:`agents.monitor.BankDesign.filters`: its filter
    order, its state rows, ``x_hat`` included); what comes in and goes out (values,
    statistics, :attr:`warm`, :attr:`seq_index`) is in the order of ``design.suspects``.
    """

    def __init__(self, design: BankDesign) -> None:
        self.design = design
        d = design
        fd = d.filters
        nf = len(d.suspects)
        self.nf = nf
        self._full = fd.phi.shape[0]  # 2N node rows (+ the common-mode state)
        self._x = np.zeros((self._full, nf, d.axes))
        """(2N, F, axes) estimates, frame order (rows and filters), stacked so that one matrix
        product ``Phi X`` (2N, 2N) x (2N, F axes) predicts every filter at once."""
        self._idx = np.full(nf, -1, dtype=np.intp)  # -1: needs (re)initialisation
        self._prev: FloatArray | None = None
        """The estimates the last step started from (its predictions for that tick, inputs
        set): :meth:`previous_estimates`."""
        self._seeded = False
        """:meth:`start_from` gave estimates: the first initialisation keeps them."""
        self._order = d.order
        self._permuted = not np.array_equal(d.order, np.arange(nf))
        """The filters' (frame) order is not the suspects' order."""
        back = {f: k for k, f in zip(d.suspects, d.order.tolist(), strict=True)}
        self._filter_suspect = [back[f] for f in range(nf)]
        """The suspect (this observer's id) of each filter."""
        self._filter_measured = [d.measured[i] for i in np.argsort(d.order).tolist()]
        self.ticks = 0
        self.last_ready = False
        self._ar = np.arange(nf)[:, None]
        self._y = np.zeros((self._full, d.axes))
        self._stats = np.full(nf, np.nan)
        self._node_row = {j: 2 * p for j, p in d.frame_index.items()}
        self._pair = np.arange(2, dtype=np.intp)
        self._frame_offset_rows = np.array([j - 1 for j in d.frame_nodes], dtype=np.intp)
        """The offsets' row of each frame node (the first initialisation)."""
        self._nodes_needed = [set(m) | {k} for m, k in zip(self._filter_measured,
                                                           self._filter_suspect, strict=True)]
        self._t_len = fd.gain_table.shape[0]
        self._steady = False
        self._uniform = -1
        """The common sequence index of all filters in the time-varying phase, else -1."""
        self._started = False
        """Every filter has been initialised (no sequence index -1)."""
        self._arf = np.arange(nf)
        self._last_values: list[FloatArray] | None = None
        """The ``values`` of the last step: [own, each suspect's value]."""
        self._value_pos = {k: 1 + f for f, k in enumerate(d.suspects)}
        self._obs_and_nbr_rows = d.rows((d.observer,) + d.suspects)
        # Fast paths (all data fresh, every filter started): the tick's values, stacked as
        # v = [own, neighbour states in suspect order] (flat, n = 2 axes per node), go
        # straight to the filters' inputs and measurements with precomputed flat indices
        # (pure copies: the same numbers the general path takes through y), and the
        # arithmetic writes into preallocated buffers (the same numpy operations on arrays
        # of the same shape and layout, so the same results to the last bit).
        n = 2 * d.axes
        pos = {
            int(r): p * n + c
            for p, node in enumerate((d.observer,) + d.suspects)
            for c, r in enumerate(d.rows((node,)))
        }
        ax2 = 2 * np.arange(d.axes)
        ax1 = np.arange(d.axes)
        row_of = np.vectorize(pos.__getitem__, otypes=[np.intp])
        if nf:
            self._v_in = row_of(fd.input_rows)[:, :, None] + ax2  # (F, 2, axes) into v
            self._v_meas = row_of(fd.meas_rows)[:, :, None] + ax2  # (F, 2m, axes) into v
        else:
            self._v_in = np.zeros((0, 2, d.axes), dtype=np.intp)
            self._v_meas = np.zeros((0, 2 * len(d.suspects), d.axes), dtype=np.intp)
        fcol = np.arange(nf)[:, None, None]  # into _x.ravel(): (row F + filter) axes + axis
        self._x_in = (fd.input_rows[:, :, None] * nf + fcol) * d.axes + ax1
        self._x_meas = (fd.meas_rows[:, :, None] * nf + fcol) * d.axes + ax1
        self._e = np.empty(self._v_meas.shape)
        self._se = np.empty(self._v_meas.shape)
        # K e of every filter, written by the matmul straight in the estimates' layout
        # (2N, F, axes) through an (F, 2N, axes) view: the same products, a contiguous sum
        self._ge_t = np.empty((self._full, nf, d.axes))
        self._ge = self._ge_t.transpose(1, 0, 2)  # (F, 2N, axes) view
        # Phi X over Phi's nonzero blocks at large N (agents.blocked: the dense product's
        # bits up to N = 100 on this VM, the blocks' own past it); it writes whole blocks,
        # so the estimate buffers are the first rows of padded ones
        blk = _blocked(fd, nf * d.axes) if nf else None
        padded_rows = self._full if blk is None else blk.padded_rows
        pads = (np.zeros((padded_rows, nf * d.axes)), np.zeros((padded_rows, nf * d.axes)))
        self._xbufs = (pads[0][:self._full].reshape(self._x.shape),
                       pads[1][:self._full].reshape(self._x.shape))
        self._blocked_fast: tuple[BlockedProduct, FloatArray, FloatArray, FloatArray] | None = (
            None if blk is None else
            (blk, pads[0].reshape(-1, blk.block_rows, nf * d.axes),
             pads[1].reshape(-1, blk.block_rows, nf * d.axes), blk.gather_buffer(nf * d.axes)))
        """The blocked ``Phi X`` (None: the dense product), its output as (B, r, F axes) views
        of the two padded estimate buffers and its gather buffer."""
        self._warm_from = d.warmup_ticks - 1
        self._phi = fd.phi
        # w for every filter: the same elementwise sum as broadcasting (2N, F, axes) + w
        self._w = np.ascontiguousarray(np.broadcast_to(d.w[:, None, :], self._x.shape))
        a, b = self._xbufs
        flat = (self._full, nf * d.axes)
        self._seq: MixtureCusum | None = None
        """The sequential test (None: off), frame filter order: a mean shift ..."""
        self._seq_var: ScaleCusum | None = None
        """... and a variance increase."""
        self._seq_scale = 0.0
        """Maps its level ``h`` onto the chi-square threshold (the reported statistic)."""
        if nf and np.isfinite(fd.seq_threshold):
            self._seq = MixtureCusum(nf, fd.dof, fd.seq_shift, fd.seq_window)
            self._seq_var = ScaleCusum(nf, fd.dof, fd.seq_ratio,
                                       cap=fd.seq_threshold * (1.0 + CAP_MARGIN))
            self._seq_scale = float(fd.thresholds[0]) / fd.seq_threshold
        self._half_h = UNDECIDED_FRACTION * fd.seq_threshold
        """The undecided band's lower end (:meth:`_sequential`)."""
        z_out = np.empty(self._v_meas.shape)
        self._z = (z_out, z_out.reshape(nf, -1))
        """The whitened innovations' buffer (F, 2m, axes) and its (F, 2m axes) view."""
        self.last_chi2 = np.full(nf, np.nan)
        """(F,) the one-shot statistics of the last step, suspect order."""
        self._undecided: NDArray[np.bool_] | None = None
        """(F,) suspect order: filters whose sequential statistic is undecided (None: none)."""
        self.last_sequential = np.zeros(nf)
        """(F,) the sequential statistic of the last step, suspect order: the larger of the
        mixture's ``Lambda`` and the variance CUSUMs' (0: no history); the test raises at
        ``design.filters.seq_threshold``."""
        self._fast = (self._x_in, self._v_in, self._x_meas, self._v_meas, self._e, self._se,
                      self._ge, self._ge_t, self._phi, self._w, a, b, a.reshape(flat),
                      b.reshape(flat), self._order if self._permuted else None)
        """What the fresh-data path uses, in one attribute."""

    @property
    def x_hat(self) -> FloatArray:
        """(F, 2N, axes) the filters' estimates, frame order (filters and rows): a view."""
        return self._x.transpose(1, 0, 2)

    @property
    def seq_index(self) -> NDArray[np.intp]:
        """(F,) each suspect's filter's position in the gain sequence (-1: to be
        (re)initialised), suspect order; read it, do not write it."""
        return self._idx[self._order] if self._permuted else self._idx

    @property
    def warm(self) -> NDArray[np.bool_]:
        """(F,) filters that have run at least the warm-up since their last (re)start."""
        return self.seq_index >= self.design.warmup_ticks - 1

    @property
    def all_warm(self) -> bool:
        """Every filter is warm (``warm.all()``, without numpy calls in the common cases)."""
        if self._steady:  # every index at the end of the sequence, past the warm-up
            return True
        if self._uniform >= 0:
            return self._uniform >= self._warm_from
        return bool(self._idx.min() >= self._warm_from) if self.nf else True

    @property
    def evidence(self) -> NDArray[np.bool_]:
        """(F,) filters whose statistic of the last step is evidence either way: warm, and
        not undecided (a sequential statistic between ``UNDECIDED_FRACTION h`` and ``h``,
        :data:`agents.sequential.UNDECIDED_FRACTION`, or a one-shot one between
        ``design.filters.undecided_chi2`` and its threshold). A filter that is not evidence and
        below its threshold gives no information (:func:`agents.isolation.classify`)."""
        warm = self.warm
        return warm if self._undecided is None else warm & ~self._undecided

    @property
    def all_evidence(self) -> bool:
        """``evidence.all()`` (without numpy calls in the common case)."""
        return self._undecided is None and self.all_warm

    @property
    def seeded(self) -> bool:
        """:meth:`start_from` gave the filters estimates."""
        return self._seeded

    @property
    def ready(self) -> bool:
        """The last processed tick was past the warm-up."""
        return self.last_ready

    def reinitialise(self, keep: tuple[int, ...] = ()) -> None:
        """Re-initialise every filter except those decoupled from a suspect in ``keep`` at the
        next :meth:`step` (a neighbour's own dynamics left the model: the filter decoupled
        from it is unaffected, the others restart from the start-up prior)."""
        for f, k in enumerate(self._filter_suspect):
            if k not in keep:
                self._idx[f] = -1
                self._steady = False
                self._uniform = -1
                self._started = False

    def _initialise(self, f: int) -> None:
        """Measured nodes and the input from the measurements; unmeasured nodes keep their
        estimate, or (first time) formation offsets around the measured mean."""
        d = self.design
        xf = self.x_hat[f]
        if (self.ticks == 0 and not self._seeded) or not np.isfinite(xf).all():
            meas_nodes = self._filter_measured[f] + (self._filter_suspect[f],)
            dev = np.mean(
                [self._y[self._node_row[j] : self._node_row[j] + 2] for j in meas_nodes], axis=0
            )
            dev[0] -= np.mean([d.offsets[j - 1] for j in meas_nodes], axis=0)
            nodes = len(d.frame_nodes)
            # every node's position row: its offset + dev[0]; velocity row: dev[1]
            xf[0:2 * nodes:2] = d.offsets[self._frame_offset_rows] + dev[0]
            xf[1:2 * nodes:2] = dev[1]
            xf[2 * nodes:] = 0.0  # the common-mode state, if any
        rows = d.filters.meas_rows[f]
        xf[rows] = self._y[rows]

    def step(
        self,
        own_state: FloatArray,
        neighbour_states: Mapping[int, FloatArray],
        fresh: Mapping[int, bool],
        corrections: Mapping[int, FloatArray] | None = None,
    ) -> FloatArray:
        """Process tick data; returns the statistic per suspect (F,), NaN where not tested.

        Parameters
        ----------
        own_state : (n,) observer's believed state. neighbour_states : id -> (n,) values used
        this tick. fresh : id -> False when the value is held / missing.
        corrections : id -> (axes,) ``du`` of agents that controlled on held data in the
            previous tick (``MAVGUARD_HELD``): the command they applied minus the one the
            model gives. ``Bd1 du`` is added to that node's predicted state in every filter
            (the filter decoupled from it takes its measured state as input anyway), so the
            prediction stays exact and nothing restarts.
        """
        stale: list[int] = []
        values = [own_state]
        for j in self.design.suspects:
            val = neighbour_states.get(j)
            if val is None:
                stale.append(j)
                val = self.recall(j, own_state)
            elif not fresh.get(j, True):
                stale.append(j)
            values.append(val)
        return self.step_values(values, stale, corrections)

    def recall(self, node: int, default: FloatArray) -> FloatArray:
        """The value of ``node`` the last step used (``default`` if none yet): a missing
        neighbour's stand-in."""
        last = self._last_values
        pos = self._value_pos.get(node)
        return default if last is None or pos is None else last[pos]

    def step_values(
        self,
        values: list[FloatArray],
        stale: list[int],
        corrections: Mapping[int, FloatArray] | None = None,
    ) -> FloatArray:
        """:meth:`step` on collected values: ``values`` = [own state, then the value of each
        suspect in ``design.suspects`` order (a missing one: :meth:`recall`)], ``stale``
        the suspects whose value is not fresh (held or missing). The bank keeps ``values``
        (for :meth:`recall`): the caller must not change it afterwards."""
        d = self.design
        fd = d.filters
        if corrections:
            self._correct(corrections)
        self._last_values = values
        # (nodes * n,): [p_x, v_x, p_y, v_y(, ...)] of the observer, then each suspect
        v = np.concatenate(values, dtype=np.float64)
        if not self.nf:
            self.last_ready = self.ticks >= d.warmup_ticks
            self.ticks += 1
            return self._stats.copy()
        if stale or not self._started:
            # (nodes, n) -> per-axis rows [p, v] of each node
            self._y[self._obs_and_nbr_rows] = (
                v.reshape(-1, d.axes, 2).transpose(0, 2, 1).reshape(-1, d.axes)
            )
            x = self.x_hat
            x[self._ar, fd.input_rows] = self._y[fd.input_rows]  # each filter's input
            stats = self._step_general(stale)
            order = self._fast[-1]
        else:
            # All data fresh, every filter started: the general step without its masks
            # (the same operations on arrays of the same shape and layout: same results),
            # inputs and innovations straight from ``v``, results in preallocated buffers.
            u = self._uniform
            if self._steady:
                gain, sinv = fd.gain_ss, fd.sinv_ss
            elif u >= 0:  # every filter at the same index: plain views of the tables
                gain, sinv = fd.gain_table[u], fd.sinv_table[u]
            else:
                use = np.minimum(self._idx, self._t_len - 1)
                gain = fd.gain_table[use, self._arf]
                sinv = fd.sinv_table[use, self._arf]
            # (positional out= and axis: the same calls, less argument parsing)
            x_in, v_in, x_meas, v_meas, e, se, ge, ge_t, phi, w, a, b, a2, b2, order = self._fast
            x = self._x
            if not x.flags.c_contiguous:  # a row of a host's stack (agents.bank_batch)
                x = self._x = x.copy()  # stepped alone: on its own copy
            self._prev = x  # intact until the next step (it writes the other buffer)
            xf = x.reshape(-1)  # a view: _x is always contiguous
            xf[x_in] = v[v_in]  # each filter's input: its suspect
            _subtract(v[v_meas], xf[x_meas], e)
            _matmul(sinv, e, se)
            se *= e
            stats = _add_reduce(se, (1, 2))
            if self._seq is not None:
                if self._steady:
                    wt, valid = fd.whiten_ss, None
                elif u >= 0:
                    wt = fd.whiten_table[u]
                    valid = None if u >= self._warm_from else np.zeros(self.nf, dtype=bool)
                else:
                    wt = fd.whiten_table[use, self._arf]
                    valid = self._idx >= self._warm_from
                stats = self._sequential(stats, wt, e, valid)
            if x is a:
                nxt, x2, nxt2 = b, a2, b2
            elif x is b:
                nxt, x2, nxt2 = a, b2, a2
            else:  # after a general step
                nxt, x2, nxt2 = a, x.reshape(a2.shape), a2
            # Phi X for every filter in one product: (2N, 2N) x (2N, F axes), over Phi's
            # nonzero blocks where that pays (agents.blocked; a non-finite X: dense)
            bf = self._blocked_fast
            if bf is not None and _finite(x2):
                bf[0].into(x2, bf[1] if nxt is a else bf[2], bf[3])
            else:
                _matmul(phi, x2, nxt2)
            nxt += w
            _matmul(gain, e, ge)
            nxt += ge_t
            self._x = nxt
            if not self._steady:
                if u >= 0:
                    self._advance_uniform()
                else:
                    idx = self._idx
                    idx += 1
                    np.minimum(idx, self._t_len, out=idx)
                    self._steady = bool(idx.min() >= self._t_len - 1)
        self._count_tick()
        return stats if order is None else stats[order]

    def _advance_uniform(self) -> None:
        """Every filter one index further in the gain sequence, all at the same index."""
        u = self._uniform + 1
        self._idx.fill(u)
        self._uniform = u
        self._steady = u >= self._t_len - 1

    def _count_tick(self) -> None:
        """A step is over: readiness (the design's warm-up) and the tick count."""
        self.last_ready = self.ticks >= self.design.warmup_ticks
        self.ticks += 1

    def _sequential(
        self, chi2: FloatArray, whiten: FloatArray, e: FloatArray,
        valid: NDArray[np.bool_] | None,
    ) -> FloatArray:
        """Feed the whitened innovations (filters ``valid``: warm and tested) to the
        sequential test; returns, per filter, the larger of the one-shot statistic and the
        sequential one scaled to the same threshold (``thr Lambda / h``): the statistic is
        above its threshold when either test is. The one-shot value is returned exactly
        when it is the larger (NaN stays NaN)."""
        seq, seq_var = self._seq, self._seq_var
        assert seq is not None and seq_var is not None
        z_out, z = self._z
        _matmul(whiten, e, z_out)  # into the buffer; z: its (F, 2m axes) view
        lam = _maximum(seq.update(z, valid), seq_var.update(z, valid))
        # (fmax skips NaN: "some statistic at or above", c2_grey.any(), in one reduction)
        self._keep_tests(chi2, lam, _max_reduce(lam) >= self._half_h
                         or _fmax_reduce(chi2) >= self.design.filters.undecided_chi2)
        return _maximum(chi2, lam * self._seq_scale)

    def _keep_tests(self, chi2: FloatArray, lam: FloatArray, near: bool) -> None:
        """Keep a step's one-shot and sequential statistics (frame filter order in, suspect
        order kept) and the filters undecided between them; ``near``: some sequential
        statistic reached the undecided band or some one-shot one its lower end (else
        none is undecided)."""
        order = self._order if self._permuted else None
        self.last_chi2 = chi2 if order is None else chi2[order]
        self.last_sequential = lam if order is None else lam[order]
        if near:
            h = self.design.filters.seq_threshold
            c2_grey = self.last_chi2 >= self.design.filters.undecided_chi2
            grey = (self.last_sequential >= UNDECIDED_FRACTION * h) & (self.last_sequential < h)
            grey |= c2_grey & (self.last_chi2 < self.design.thresholds)
            self._undecided = grey if grey.any() else None
        else:
            self._undecided = None

    def _correct(self, corrections: Mapping[int, FloatArray]) -> None:
        bd1 = self.design.filters.bd1  # (2, 1)
        x = self.x_hat  # a view
        node_row = self._node_row
        # every corrected node's rows in one addition (a late host's neighbours all hold at
        # once): the same product and one addition per entry, each node corrected once; a
        # removed node is no longer in the model
        known = [(node_row[j], du) for j, du in corrections.items() if j in node_row]
        if not known:
            return
        rows = np.array([r for r, _ in known], dtype=np.intp)[:, None] + self._pair
        dus = np.array([du for _, du in known], dtype=float)  # (C, axes)
        x[:, rows, :] += bd1 * dus[:, None, :]  # (C, 2, axes) at rows (C, 2)

    def _step_general(self, stale: list[int]) -> FloatArray:
        """Time-varying phase, missing data and (re)initialisation."""
        d = self.design
        fd = d.filters
        y, x = self._y, self.x_hat  # x: a view of _x
        stats = np.full(self.nf, np.nan)
        idx = self._idx
        skip = np.zeros(self.nf, dtype=bool)
        stale_set = set(stale)
        for f in range(self.nf):
            if stale_set and self._nodes_needed[f] & stale_set:
                skip[f] = True
                idx[f] = -1
            elif idx[f] < 0:
                self._initialise(f)
                skip[f] = True
                idx[f] = 0
        x[self._ar, fd.input_rows] = y[fd.input_rows]
        e = y[fd.meas_rows] - x[self._ar, fd.meas_rows]
        use = np.minimum(np.maximum(idx, 0), self._t_len - 1)
        gain = fd.gain_table[use, self._arf]
        sinv = fd.sinv_table[use, self._arf]
        e[skip] = 0.0
        stats[:] = (np.matmul(sinv, e) * e).sum(axis=(1, 2))
        stats[skip] = np.nan
        if self._seq is not None:
            valid = ~skip & (idx >= self._warm_from)
            stats = self._sequential(stats, fd.whiten_table[use, self._arf], e, valid)
        full = self._full
        self._prev = self._x
        x2 = self._x.reshape(full, -1)
        bf = self._blocked_fast
        if bf is not None and _finite(x2):  # Phi X over the nonzero blocks, as the fast path
            a, b = self._xbufs  # into the buffer the previous estimate is not in
            into_b = np.shares_memory(self._x, a)
            nxt = b if into_b else a
            bf[0].into(x2, bf[2] if into_b else bf[1], bf[3])
        else:
            nxt = (fd.phi @ x2).reshape(self._x.shape)
        nxt += d.w[:, None, :]
        nxt += (gain @ e).transpose(1, 0, 2)
        self._x = nxt
        idx[~skip] += 1
        np.minimum(idx, self._t_len, out=idx)
        self._steady = bool(idx.min() >= self._t_len - 1)
        self._started = bool(idx.min() >= 0)
        first = int(idx[0])
        self._uniform = first if 0 <= first < self._t_len and bool((idx == first).all()) else -1
        return stats

    def continue_from(self, old: Bank, at_end: bool = False) -> None:
        """Take over the running state of ``old``, a bank of the same observer, graph and
        frame designed for another vehicle model (:mod:`agents.airframe`) or from another
        start-up prior (:mod:`agents.rewarm`, ``at_end``: a filter at the end of ``old``'s
        sequence goes to the end of this one, both being the steady state); call before the
        first step. Every filter keeps its estimate and its position in the gain sequence
        (clamped to this design's length), so the bank is as warm and as ready as ``old``;
        the sequential statistics start afresh (their sums were of the old model's
        innovations)."""
        d = self.design
        if (old.design.graph != d.graph or old.design.frame_nodes != d.frame_nodes
                or old.design.suspects != d.suspects or old._x.shape != self._x.shape):
            raise ValueError("continue_from: the banks model different problems")
        self._x = old._x.copy()
        self._idx = np.minimum(old._idx, self._t_len)
        if at_end:
            self._idx[old._idx >= old._t_len - 1] = self._t_len - 1
        self.ticks = old.ticks
        self.last_ready = old.last_ready
        self._last_values = old._last_values
        self._y = old._y.copy()
        self._stats = old._stats.copy()
        started = bool(self._idx.min() >= 0) if self.nf else True
        self._started = started
        self._steady = bool(self._idx.min() >= self._t_len - 1) if self.nf else False
        first = int(self._idx[0]) if self.nf else -1
        self._uniform = (first if started and 0 <= first < self._t_len
                         and bool((self._idx == first).all()) else -1)

    def node_estimates(self, suspect: int) -> dict[int, FloatArray]:
        """The estimate of the filter decoupled from ``suspect`` after the last step: node
        (this observer's id) -> its (2, axes) rows (p, v), a copy, every node of the design's
        graph but ``suspect`` (whose rows hold no estimate: the filter takes its data)."""
        d = self.design
        xf = self.x_hat[int(d.order[d.suspects.index(suspect)])]
        return {j: xf[2 * p : 2 * p + 2].copy() for j, p in d.frame_index.items()
                if j != suspect}

    def start_from(self, estimates: Mapping[int, Mapping[int, FloatArray]],
                   warm: set[int], sequence_start: bool = False) -> None:
        """Start from estimates handed over by the bank of the graph before a change
        (:meth:`agents.supervisor.Supervisor._handover`); call before the first step.

        The filter decoupled from suspect k takes ``estimates[k]`` (node -> (2, axes), every
        node of its graph but k) as its estimate. With k in ``warm`` it runs on from the end
        of its gain sequence (the steady state, or the held gain of a bounded sequence): it
        is warm at once and the bank ready from its first step. The others (re)initialise
        at their first step as after held data: measured nodes from their data, the
        handed-over estimate elsewhere. Without estimates nothing changes (the start-up).
        With ``sequence_start`` the ones in ``warm`` run from the start of their gain
        sequence instead (a design from the error covariance of the handed-over estimate:
        :func:`agents.rewarm.seeded_prior`), warm and the bank ready after its warm-up."""
        d = self.design
        if not any(k in estimates for k in d.suspects):
            return
        x = self.x_hat  # a view
        for pos, k in enumerate(d.suspects):
            f = int(d.order[pos])
            est = estimates.get(k)
            if est is None:
                x[f] = np.nan  # _initialise: formation offsets around the measured mean
                continue
            for j, p in d.frame_index.items():
                if j != k:
                    x[f, 2 * p : 2 * p + 2] = est[j]
            self._idx[f] = (0 if sequence_start else self._t_len - 1) if k in warm else -1
            self._seeded = True
        if any(k in warm and k in estimates for k in d.suspects):
            # ready: the warm filters are past their warm-up (from the sequence's start:
            # ready with them, as if one tick had initialised them)
            self.ticks = 1 if sequence_start else d.warmup_ticks
        self._started = bool(self._idx.min() >= 0) if self.nf else True
        self._steady = bool(self._idx.min() >= self._t_len - 1) if self.nf else False
        self._uniform = -1

    def previous_estimates(self) -> FloatArray | None:
        """(2N, F, axes) a copy of the estimates the last step started from (the predictions
        for its tick, each filter's input rows set to that tick's data), frame order; call
        it between steps. None before the first step."""
        return None if self._prev is None else self._prev.copy()

    def positions(self) -> NDArray[np.intp]:
        """(F,) frame order: each filter's position in the gain sequence at the last step
        (the gain it used; at the end of the sequence possibly the tick before), call it
        between steps."""
        return np.clip(self._idx - 1, 0, max(self._t_len - 1, 0))

    def replay(self, start: FloatArray, ticks: list[list[FloatArray]],
               corrections: list[Mapping[int, FloatArray] | None]) -> FloatArray:
        """(2N, F, axes) the estimates ``start`` (:meth:`previous_estimates` of a tick)
        predicted through the model without measurement updates, over the ``values`` and
        ``corrections`` of that tick and the following ones (as :meth:`step_values` took
        them; the first tick's corrections are in ``start``): each tick, the corrections,
        each filter's input rows from the data, then ``x <- Phi x + w``."""
        d = self.design
        fd = d.filters
        x = start.copy()
        y = np.zeros_like(self._y)
        bd1, node_row = fd.bd1, self._node_row
        for values, corr in zip(ticks, corrections, strict=True):
            for j, du in (corr or {}).items():
                row = node_row.get(j)
                if row is not None:
                    x[row : row + 2] += (bd1 * np.asarray(du, dtype=float))[:, None, :]
            v = np.concatenate(values, dtype=np.float64)
            y[self._obs_and_nbr_rows] = (
                v.reshape(-1, d.axes, 2).transpose(0, 2, 1).reshape(-1, d.axes))
            xt = x.transpose(1, 0, 2)
            xt[self._ar, fd.input_rows] = y[fd.input_rows]
            x = (fd.phi @ x.reshape(self._full, -1)).reshape(x.shape) + d.w[:, None, :]
        return x
