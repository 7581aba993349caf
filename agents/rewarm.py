"""The start-up of a new graph's bank from a prior derived from the model (docs/detection.md,
"Graph changes" and "Several attackers").

After the removal of r, an observer that cannot take over an exact estimate (it is not a
neighbour of r, so every filter of its old bank modelled r's dynamics) used to start its new
bank up from the start-up prior, as at t = 0. That prior is large on every node the observer
does not measure, so a filter absorbs into those estimates an attack that is still running
on a node it measures (a second attacker), which then stays hidden for a second or more.

Here such an observer starts from the estimates its old filters had just before the current
anomaly began (:class:`AnomalyWatch`: the predictions of the first tick with a statistic
above its threshold after a quiet tick, so before any anomalous innovation entered them;
an observer quiet up to the removal: its predictions for the removal tick itself,
:meth:`AnomalyWatch.start_at`), predicted to the removal tick through the old model without
measurement updates, with the known inputs and held-data corrections of those ticks
(:meth:`agents.bank.Bank.replay`). The new filter decoupled from k takes the estimate of
the old filter decoupled from k, with the covariance of that estimate's error:

* the old filter's error covariance at its position in its gain sequence
  (:func:`agents.filters.sequence_error`),
* predicted through the old model ``W`` ticks, ``P <- A P A^T + Q``, with r's block reset to
  the start-up prior on every tick (r may have sent anything: its state as unknown as a
  node never measured), ``W`` = the ticks from the anomaly's start to the removal plus r's
  hop distance (r's attack reaches the observer's data that many ticks after it started),
* plus the new filters' own steady error (:func:`agents.filters.held_gain_error`), so the
  sequence approaches its steady state from above and its held gain stays conservative;

the rows of the nodes it measures start from their data, as always. An observer quiet up to
the removal (two hops or more from r, r's attack below its thresholds) started up from the
start-up prior before, and its filters absorbed into the estimates of the nodes it does not
measure an attack that had just started next to it: it reported "none" (or "warming") while
the attack moved its neighbours, and a neighbour of r, warm at once, saw only its reactions
and named it (docs/detection.md, "Several attackers"). The result is large
only near r (the model couples neighbours only, one hop per tick, attenuated by the control
gain at every hop) and as small as a warm filter's elsewhere, so a running attack on a node
the observer measures shows at once. The filters run their own gain sequence from that
prior (:func:`agents.filters.prepare` with ``prior``); before any restart (held data, a
disturbance flag, missing data) the bank goes back to the standard design, whose start-up
prior the restarts assume (:func:`standard_bank`).

A neighbour of r takes over, in every new filter, the estimate of its old filter decoupled
from r, which is exact whatever r did (:meth:`agents.supervisor.Supervisor._handover`), but
only as exact as that filter's gain sequence had made it: early in the sequence its
estimates of the nodes the observer does not measure are off by millimetres, errors that
the old graph's consensus nearly cancels and the new one (a neighbour of r lost r too)
does not. Started at the end of their sequence (a steady error taken as small), the new
filters modelling the node those errors drive crossed their thresholds while the one
decoupled from it stayed quiet, and named it (24 agents, circulant:1,2: an honest
neighbour of r's neighbour, 0.08 s after r's removal). So, when that old filter was tested
and quiet on its last tick (an estimate its covariance covers; one above its threshold
sees another attacker, and the new filters start warm at the end of their sequence as
before, so that attacker shows at once), the new filters take as their prior its error
covariance at its position (:func:`seeded_prior`): restricted to their nodes, plus their
own steady error as above, estimate and prior whole (the measured nodes included, no
tick spent re-initialising them), and run their sequence from it, from the removal tick
on; nothing to reset or to predict (it never used r's state, and its estimate is the one
for the removal tick itself).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from operator import ge

import numpy as np
from numpy.typing import NDArray

from agents import filters as filt
from agents.bank import Bank
from agents.config import MonitorConfig, VehicleConfig
from agents.graph import Graph
from agents.monitor import BankDesign

FloatArray = NDArray[np.float64]

HANDOVER_MAX_STATES = filt.BATCH_MAX_STATES
"""Largest reduced filter (node states) that starts from a handed-over prior. Its old
filters' recursion (:func:`agents.filters.sequence_error`) runs plainly, without the
structured products of the designs; past this size it costs several redesigns per
observer (N = 100: ~6 s of CPU per observer against the redesign's 2.4 s, for every
observer not adjacent to the removed node), so larger swarms start up from the prior as
before."""
SEEDED_MAX_STATES = 2 * (64 - 1)
"""Largest reduced filter (node states) that a neighbour of the removed node starts from
the error covariance of its filter decoupled from it (:func:`seeded_prior`), N <= 64. That
costs, at the removed node's neighbours only, the plain recursion of that one filter (not
the F of :func:`handover_prior`) to its position (bounded by the new sequence's length),
the new filters' steady error and a second design of the new bank; past this size the new
filters start warm at the end of their sequence as before."""


@dataclass
class AnomalyStart:
    """The old bank's estimates at the start of the current anomaly.

    Attributes
    ----------
    tick : int  the first tick with a statistic above its threshold (after a quiet one).
    estimates : (2N, F, axes) the predictions for that tick (frame order).
    positions : (F,) frame order: each filter's position in its gain sequence then.
    values : list  the bank's ``values`` of that tick and every later one, in order.
    corrections : list  the held-data corrections of the same ticks (the first one is in
        ``estimates`` already).
    """

    tick: int
    estimates: FloatArray
    positions: NDArray[np.intp]
    values: list[list[FloatArray]]
    corrections: list[Mapping[int, FloatArray] | None]


class AnomalyWatch:
    """Keeps :attr:`start` for the bank it observes: set on the first tick of an anomaly
    (a statistic above its threshold after a warm, tested, quiet tick), dropped on a tick
    with untested or cold filters and ``limit`` ticks after it was set; and
    :attr:`quiet_seen`: the bank has had a warm, tested, quiet tick (a bank started warm
    during an attack on a node it models has not: its handed-over estimates may carry it)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.start: AnomalyStart | None = None
        self.quiet_seen = False
        self._quiet = False
        self._tick = -(10**9)
        self._stats: list[float] = []
        self._thresholds: list[float] = []

    def observe(self, tick: int, bank: Bank, values: list[FloatArray],
                corrections: Mapping[int, FloatArray] | None, stats: list[float],
                thresholds: list[float], unsure: bool) -> None:
        """After the bank's step of ``tick`` (``values``, ``corrections`` as it took them)."""
        self._tick = tick
        self._stats, self._thresholds = stats, thresholds
        if unsure or not bank.all_warm:
            self.start, self._quiet = None, False
            return
        quiet = not any(map(ge, stats, thresholds))  # (NaN: untested, unsure above)
        start = self.start
        if start is not None:
            if tick - start.tick >= self.limit:
                self.start = None
            else:
                start.values.append(values)
                start.corrections.append(corrections)
        elif self._quiet and not quiet:
            est = bank.previous_estimates()
            if est is not None:
                self.start = AnomalyStart(tick, est, bank.positions(), [values], [None])
        self._quiet = quiet
        self.quiet_seen |= quiet

    def tested_quiet(self, tick: int, suspect: int) -> bool:
        """The filter of the suspect at position ``suspect`` (suspect order) was tested and
        below its threshold in the bank's step of ``tick - 1``."""
        return self._tick == tick - 1 and self._stats[suspect] < self._thresholds[suspect]

    def start_at(self, tick: int, bank: Bank) -> AnomalyStart | None:
        """The start to hand over from at ``tick``, after the bank's step of ``tick - 1``:
        :attr:`start`, or without an anomaly, if that step was warm, tested and quiet, the
        bank's predictions for ``tick`` itself (made from data without an anomaly, as those
        of an anomaly's first tick are; each filter's position the one of that step, at
        most one early: its error is then the larger); None otherwise."""
        if self.start is not None or not self._quiet or self._tick != tick - 1:
            return self.start
        return AnomalyStart(tick, bank.x_hat.transpose(1, 0, 2).copy(), bank.positions(),
                            [], [])


def _key(design: BankDesign, vehicle: VehicleConfig, monitor: MonitorConfig,
         rate_hz: float, table_bytes: int) -> tuple[filt.FilterKey, dict[int, int]]:
    """The frame problem of ``design`` and its names (frame id -> id)."""
    fd = design.filters
    key = (fd.observer, fd.graph, fd.axes, fd.noise, vehicle, monitor, rate_hz, table_bytes)
    return key, {p: j for p, j in zip(fd.graph.nodes, design.frame_nodes, strict=True)}


def handover_prior(
    old: Bank, start: AnomalyStart, design: BankDesign, removed: int, tick: int, hops: int,
    vehicle: VehicleConfig, monitor: MonitorConfig, rate_hz: float, table_bytes: int,
    problem: filt.FilterProblem | None = None,
) -> tuple[Bank, filt.FilterProblem] | None:
    """The bank of ``design`` (the new graph's standard design) started from ``start`` of
    ``old`` after the removal of ``removed`` at ``tick`` (module docstring), ``hops`` from
    it, and its filter problem; ``problem``: ``old``'s, if not its design's standard one
    (``old`` started here). None when ``start`` does not reach the removal, a suspect was
    not ``old``'s, the filters are larger than :data:`HANDOVER_MAX_STATES`, or the old
    filters' positions lie past the new sequence's length (the bounds of its cost)."""
    od = old.design
    if (len(start.values) != tick - start.tick or any(k not in od.suspects
                                                      for k in design.suspects)
            or 2 * (len(od.frame_nodes) - 1) > HANDOVER_MAX_STATES):
        return None
    nkey, nnames = _key(design, vehicle, monitor, rate_hz, table_bytes)
    npb = filt.prepare(nkey, nnames)
    if start.positions.max(initial=0) > npb.max_ticks:
        return None  # recomputing the old error would cost more than the new sequence
    okey, onames = _key(od, vehicle, monitor, rate_hz, table_bytes)
    opb = filt.prepare(okey, onames) if problem is None else problem
    nfo = len(od.suspects)
    p = filt.sequence_error(opb, start.positions)
    noise = od.filters.noise
    q = opb.q * noise.quant_var
    rrows = od.rows((removed,))
    for f in range(nfo):
        if rrows[0] not in opb.reduced_rows[f]:
            continue  # the filter decoupled from r (its input): not handed over
        at = np.searchsorted(opb.reduced_rows[f], rrows)
        pf = p[f]
        for _ in range(tick - start.tick + hops):
            # r's state as unknown as at start-up on every tick, then one prediction
            pf[at, :] = 0.0
            pf[:, at] = 0.0
            pf[at, at] = (noise.prior_pos_var, noise.prior_vel_var)
            pf = opb.a[f] @ pf @ opb.a[f].T + q[f]
        p[f] = pf
    x = old.replay(start.estimates, start.values, start.corrections)
    priors: list[FloatArray] = [np.zeros(0)] * len(design.suspects)
    estimates: dict[int, dict[int, FloatArray]] = {}
    for pos, k in enumerate(design.suspects):
        fo = int(od.order[od.suspects.index(k)])
        kept = [j for j in design.frame_nodes if j != k]
        old_rows = od.rows(kept)
        at = np.searchsorted(opb.reduced_rows[fo], old_rows)
        priors[int(design.order[pos])] = p[fo][np.ix_(at, at)]
        estimates[k] = {j: x[old_rows[2 * i : 2 * i + 2], fo] for i, j in enumerate(kept)}
    return _from_prior(design, npb, nkey, nnames, priors, estimates)


def seeded_prior(
    old: Bank, design: BankDesign, removed: int, vehicle: VehicleConfig,
    monitor: MonitorConfig, rate_hz: float, table_bytes: int,
    problem: filt.FilterProblem | None = None,
) -> tuple[Bank, filt.FilterProblem] | None:
    """The bank of ``design`` (the new graph's standard design) at a neighbour of
    ``removed``, every filter started from the estimate of ``old``'s filter decoupled from
    it after its last step (the predictions for the removal tick) with that filter's error
    covariance there (module docstring), and its filter problem; ``problem``: ``old``'s,
    if not its design's standard one. None when the filters are larger than
    :data:`SEEDED_MAX_STATES` or the old filter's position lies past the new sequence's
    length (the bounds of its cost)."""
    od = old.design
    if 2 * (len(od.frame_nodes) - 1) > SEEDED_MAX_STATES:
        return None
    nkey, nnames = _key(design, vehicle, monitor, rate_hz, table_bytes)
    npb = filt.prepare(nkey, nnames)
    pos = od.suspects.index(removed)
    fo = int(od.order[pos])
    # the prediction for the removal tick: the covariance of the gain it uses next (at the
    # end of the sequence the held gain's P_T, an upper bound of a warm filter's error)
    ticks = np.full(len(od.suspects), -1, dtype=np.intp)
    ticks[fo] = min(int(old.seq_index[pos]), od.filters.sequence_ticks - 1)
    if ticks[fo] < 0 or ticks[fo] > npb.max_ticks:
        return None  # recomputing the old error would cost more than the new sequence
    okey, onames = _key(od, vehicle, monitor, rate_hz, table_bytes)
    opb = filt.prepare(okey, onames) if problem is None else problem
    p = filt.sequence_error(opb, ticks)[fo]
    exact = old.node_estimates(removed)
    priors: list[FloatArray] = [np.zeros(0)] * len(design.suspects)
    estimates: dict[int, dict[int, FloatArray]] = {}
    for k_pos, k in enumerate(design.suspects):
        kept = [j for j in design.frame_nodes if j != k]
        at = np.searchsorted(opb.reduced_rows[fo], od.rows(kept))
        priors[int(design.order[k_pos])] = p[np.ix_(at, at)]
        estimates[k] = {j: exact[j] for j in kept}
    return _from_prior(design, npb, nkey, nnames, priors, estimates, whole=True)


def _from_prior(design: BankDesign, npb: filt.FilterProblem, nkey: filt.FilterKey,
                nnames: dict[int, int], priors: list[FloatArray],
                estimates: dict[int, dict[int, FloatArray]],
                whole: bool = False) -> tuple[Bank, filt.FilterProblem]:
    """The bank of ``design`` (problem ``npb``) started from ``estimates`` with ``priors``
    (frame order, over each filter's reduced node rows) plus the filters' own steady error,
    and its filter problem. ``whole``: the estimates and priors hold the measured nodes too
    (the filters run from the first tick, no re-initialisation from the data)."""
    # the new filters' own steady error as a floor: the sequence then approaches its steady
    # state from above, as from the start-up prior, and its held gain stays conservative
    nrows = 2 * (len(design.frame_nodes) - 1)
    floor = filt.held_gain_error(npb, np.array(
        [design.filters.gain_ss[f][npb.reduced_rows[f]] for f in range(len(priors))]))
    priors = [pr + floor[f, :nrows, :nrows] for f, pr in enumerate(priors)]
    pb = filt.prepare(nkey, nnames, prior=priors, whole=whole)
    bank = Bank(dataclasses.replace(design, filters=filt.solve(pb)))
    bank.start_from(estimates, set(estimates) if whole else set(), sequence_start=whole)
    return bank, pb


def standard_bank(bank: Bank, design: BankDesign) -> Bank:
    """``bank`` (started by :func:`handover_prior`) continued on the standard ``design``:
    before a restart, whose start-up prior is the standard one."""
    out = Bank(design)
    out.continue_from(bank, at_end=True)
    return out


def _removed_node(old: Bank, design: BankDesign) -> int | None:
    """The one node ``old``'s graph has and ``design``'s has not (None: not one removal)."""
    removed = set(old.design.graph.nodes) - set(design.graph.nodes)
    return removed.pop() if len(removed) == 1 else None


def _hops(graph: Graph, src: int, dst: int) -> int | None:
    """Hop count from ``src`` to ``dst`` in ``graph`` (None: not connected)."""
    seen, frontier, hops = {src}, [src], 0
    while frontier:
        if dst in frontier:
            return hops
        frontier = [v for u in frontier for v in graph.neighbours(u) if v not in seen]
        seen.update(frontier)
        hops += 1
    return None


def prior_start(
    observer: int, old: Bank, design: BankDesign, tick: int, start: AnomalyStart,
    problem: filt.FilterProblem | None, vehicle: VehicleConfig, monitor: MonitorConfig,
    rate_hz: float,
) -> tuple[Bank, filt.FilterProblem] | None:
    """:func:`handover_prior` at ``observer`` after a graph change that removed one node
    (a redesign: :data:`agents.filters.REDESIGN_TABLE_BYTES`); None otherwise."""
    r = _removed_node(old, design)
    if r is None:
        return None
    hops = _hops(old.design.graph, observer, r)
    if hops is None:
        return None
    return handover_prior(old, start, design, r, tick, hops, vehicle, monitor, rate_hz,
                          filt.REDESIGN_TABLE_BYTES, problem)


def _seeded_start(
    old: Bank, design: BankDesign, tick: int, watch: AnomalyWatch,
    problem: filt.FilterProblem | None, vehicle: VehicleConfig, monitor: MonitorConfig,
    rate_hz: float,
) -> tuple[Bank, filt.FilterProblem] | None:
    """:func:`seeded_prior` at a neighbour of the node a graph change removed at ``tick``
    whose filter decoupled from it was tested and quiet in ``old``'s last step
    (``watch``: ``old``'s); None otherwise."""
    r = _removed_node(old, design)
    if r is None or r not in old.design.suspects or not watch.tested_quiet(
            tick, old.design.suspects.index(r)):
        return None
    return seeded_prior(old, design, r, vehicle, monitor, rate_hz, filt.REDESIGN_TABLE_BYTES,
                        problem)


class Rewarm:
    """A Supervisor's part of this module: the watch of its running bank, and for a bank
    started from a handed-over prior its standard design and its filter problem."""

    def __init__(self) -> None:
        self.watch = AnomalyWatch(1)
        self.standard: BankDesign | None = None
        self.problem: filt.FilterProblem | None = None

    def new_bank(self, observer: int, old: Bank | None, bank: Bank, tick: int, limit: int,
                 vehicle: VehicleConfig, monitor: MonitorConfig, rate_hz: float) -> Bank:
        """The bank to run for the graph ``bank`` models from ``tick`` on, replacing ``old``:
        if it was handed the estimate of ``old``'s filter decoupled from the removed node,
        tested and quiet on its last tick, the bank of :func:`seeded_prior`; if it was not
        handed estimates, the bank of :func:`prior_start` from the watch's start
        (:meth:`AnomalyWatch.start_at`); else (or when these give none) ``bank`` itself.
        The watch restarts (``limit``: its ticks)."""
        problem, watch = self.problem, self.watch
        self.watch, self.standard, self.problem = AnomalyWatch(limit), None, None
        if old is None:
            return bank
        if bank.seeded:
            out = _seeded_start(old, bank.design, tick, watch, problem, vehicle, monitor,
                                rate_hz)
        else:
            start = watch.start_at(tick, old)
            out = None if start is None else prior_start(
                observer, old, bank.design, tick, start, problem, vehicle, monitor, rate_hz)
        if out is None:
            return bank
        self.standard, self.problem = bank.design, out[1]
        return out[0]

    def before_restart(self, bank: Bank, restart: bool) -> Bank:
        """``bank``, or with ``restart`` (a filter restarts or misses data this tick) and a
        bank started from a handed-over prior, that bank on its standard design."""
        if not restart or self.standard is None:
            return bank
        out = standard_bank(bank, self.standard)
        self.standard = self.problem = None
        return out
