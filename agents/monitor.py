"""The monitor's design at one agent: its bank, and the filters banks share.

A bank (:class:`BankDesign`) is one Kalman-form UIO per neighbour of the observer
(:mod:`agents.filters`: the model and the filters' design; :mod:`agents.bank` runs them).
The filters estimate the whole swarm's state but the suspect's, so their design costs
O(N^3) per tick of the gain sequence (~2 s for one observer at N = 100): the design of
observer i is made in the observer's frame (:func:`observer_frame`) and shared, by
reference, with every observer whose frame problem is the same, i.e. whose neighbourhood
a rotation of the graph maps onto i's. The sharing is exact: both banks run the same
filter problem with their nodes relabelled; only the known input ``w`` (the formation
offsets) and the initial estimates are each observer's own. docs/design.md, "Designs
shared between identical neighbourhoods".
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents import design_cache
from agents import filters as filt
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from agents.errors import DesignError
from agents.filters import FilterDesign, FilterKey, FilterProblem, gusts_on
from agents.formation import swarm_offsets
from agents.graph import Graph
from agents.model import axis_model
from agents.noise import NoiseModel, noise_model

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class BankDesign:
    """One observer's bank: its shared :class:`FilterDesign` and what is its own.

    Attributes
    ----------
    observer : int
    graph : Graph  the graph (this observer's ids).
    suspects : tuple[int, ...]  the observer's neighbours, sorted: the order of its
        statistics, residuals and ``thresholds``.
    measured : tuple[tuple[int, ...], ...]  per suspect: observer then its other neighbours
        (in the order of the filter's measurement rows).
    thresholds : (F,)
    filters : FilterDesign  designed in this observer's frame, shared.
    order : (F,) the filter (frame order) of each suspect.
    frame_nodes : tuple[int, ...]  the node (this observer's id) at each frame index: the
        filters' state rows ``2 p, 2 p + 1`` belong to ``frame_nodes[p]``.
    w : (2N, axes) known input per axis, frame rows (the offsets enter here only).
    offsets : (agents, axes)
    """

    observer: int
    graph: Graph
    suspects: tuple[int, ...]
    measured: tuple[tuple[int, ...], ...]
    thresholds: FloatArray
    filters: FilterDesign
    order: IntArray
    frame_nodes: tuple[int, ...]
    w: FloatArray
    offsets: FloatArray

    def __post_init__(self) -> None:
        for value in (self.thresholds, self.order, self.w, self.offsets):
            value.setflags(write=False)

    @cached_property
    def frame_index(self) -> dict[int, int]:
        """Node (this observer's id) -> its frame index."""
        return {j: p for p, j in enumerate(self.frame_nodes)}

    def rows(self, nodes: Sequence[int]) -> IntArray:
        """The filters' state rows (p, v) of ``nodes`` (this observer's ids), in order."""
        idx = self.frame_index
        return np.array([2 * idx[j] + c for j in nodes for c in (0, 1)], dtype=np.intp)

    @property
    def axes(self) -> int:
        return self.filters.axes

    @property
    def dof(self) -> int:
        return self.filters.dof

    @property
    def noise(self) -> NoiseModel:
        return self.filters.noise

    @property
    def warmup_ticks(self) -> int:
        return self.filters.warmup_ticks

    @property
    def sequence_ticks(self) -> int:
        return self.filters.sequence_ticks

    @property
    def converged(self) -> bool:
        return self.filters.converged


DESIGN_MEMO_SIZE = 128
"""Designs kept per process (least recently used dropped), as ``lru_cache(maxsize=128)``."""
_DesignKey = tuple[int, Graph, SwarmConfig, VehicleConfig, MonitorConfig, float, int]


def observer_frame(observer: int, graph: Graph, agents: int = 0) -> dict[int, int]:
    """The frame ``observer``'s bank is designed in: node id -> frame id.

    Candidates are the two symmetries of the ring 1..N (N = ``agents``, default the largest
    id) that make the observer node 1: the rotation ``v -> ((v - observer) mod N) + 1`` and
    the reflection ``v -> ((observer - v) mod N) + 1``. When some symmetry of the ring other
    than the identity maps ``graph`` onto itself (a cycle or circulant: every rotation; a
    circulant after a removal: the reflection about the removed node), the frame is the
    candidate that relabels the graph to the smaller ``(nodes, edges)`` (the rotation on a
    tie, as on a whole circulant); else the identity. Two observers that a symmetry of the
    graph maps onto each other then get the same frame problem (their two candidates
    relabel the graph to the same two graphs), designed once and shared; the formation
    offsets enter only the known input ``w``, which stays each observer's own. The rule
    looks at the observer and the graph only, so a design never depends on which other
    agents share the process.
    """
    nodes = graph.nodes
    identity = {j: j for j in nodes}
    n = agents or max(nodes, default=0)
    if observer not in identity or nodes[-1] > n or not _ring_symmetric(graph, n):
        return identity
    rotated = {j: (j - observer) % n + 1 for j in nodes}
    reflected = {j: (observer - j) % n + 1 for j in nodes}
    by_rotation, by_reflection = _frame_graph(graph, rotated), _frame_graph(graph, reflected)
    smaller = ((by_reflection.nodes, by_reflection.edges)
               < (by_rotation.nodes, by_rotation.edges))
    return reflected if smaller else rotated


@functools.lru_cache(maxsize=16)
def _ring_symmetric(graph: Graph, n: int) -> bool:
    """Some rotation or reflection of the ring 1..n other than the identity maps ``graph``
    onto itself (O(n E), once per graph and process)."""
    nodes, edges = set(graph.nodes), set(graph.edges)
    for shift in range(n):
        for sign in (1, -1):
            if shift == 0 and sign == 1:
                continue  # the identity
            image = {j: (sign * (j - 1) + shift) % n + 1 for j in graph.nodes}
            if set(image.values()) == nodes and all(
                (min(image[a], image[b]), max(image[a], image[b])) in edges
                for a, b in graph.edges
            ):
                return True
    return False


def _frame_graph(graph: Graph, frame: Mapping[int, int]) -> Graph:
    """``graph`` relabelled by ``frame`` (``graph`` itself when ``frame`` is an automorphism)."""
    edges = tuple(sorted((min(frame[a], frame[b]), max(frame[a], frame[b]))
                         for a, b in graph.edges))
    nodes = tuple(sorted(frame.values()))
    if nodes == graph.nodes and edges == graph.edges:
        return graph
    return Graph(nodes=nodes, edges=edges)


def _filter_key(observer: int, graph: Graph, swarm: SwarmConfig, vehicle: VehicleConfig,
                monitor: MonitorConfig, rate_hz: float,
                table_bytes: int) -> tuple[FilterKey, dict[int, int]]:
    """The frame problem of ``observer``'s bank, and its frame (id -> frame id)."""
    frame = observer_frame(observer, graph, swarm.agents)
    # (an observer outside the graph keeps its id: a bank without filters)
    # declared gusts: modelled exactly (filters.gusts_on), not as a white bound in accel_var
    noise = noise_model(swarm, vehicle, None if gusts_on(vehicle) else rate_hz)
    key = (frame.get(observer, observer), _frame_graph(graph, frame), swarm.axes,
           noise, vehicle, monitor, rate_hz, table_bytes)
    return key, frame


def _bank_design(observer: int, graph: Graph, swarm: SwarmConfig, vehicle: VehicleConfig,
                 rate_hz: float, frame: Mapping[int, int], filters: FilterDesign) -> BankDesign:
    """``observer``'s own part of its bank around the shared ``filters``."""
    offsets = swarm_offsets(swarm)
    frame_graph = filters.graph
    back = {p: j for j, p in frame.items()}  # frame id -> id
    frame_nodes = tuple(back[p] for p in frame_graph.nodes)
    w = axis_model(graph, vehicle, rate_hz, offsets).w  # rows in graph order
    src = np.array([2 * graph.index(j) + c for j in frame_nodes for c in (0, 1)],
                   dtype=np.intp)
    w = w[src]
    if filters.extra_states:  # the common-mode state has no known input
        w = np.vstack([w, np.zeros((filters.extra_states, w.shape[1]))])
    suspects = graph.neighbours(observer)
    frame_suspects = {back[p]: f for f, p in enumerate(filters.suspects)}
    order = np.array([frame_suspects[k] for k in suspects], dtype=np.intp)
    measured = tuple(tuple(back[p] for p in filters.measured[f]) for f in order.tolist())
    return BankDesign(
        observer=observer, graph=graph, suspects=suspects, measured=measured,
        thresholds=filters.thresholds[order], filters=filters, order=order,
        frame_nodes=frame_nodes, w=w, offsets=offsets,
    )


class _DesignMemo:
    """:func:`design_bank`, memoised per process like ``functools.lru_cache(maxsize=128)``
    (``cache_clear()`` empties it): the banks by observer, and the filters they share by
    frame problem (:func:`observer_frame`); :func:`design_banks` fills the same memo."""

    def __init__(self) -> None:
        # insertion order: least recent first
        self._banks: dict[_DesignKey, BankDesign] = {}
        self._filters: dict[FilterKey, FilterDesign] = {}

    @staticmethod
    def _touch(memo: dict[Any, Any], key: Any, value: Any = None) -> Any:
        """Get (``value`` None) or put ``key``, making it the most recently used."""
        if value is None:
            value = memo.pop(key, None)
            if value is None:
                return None
        else:
            memo.pop(key, None)
        memo[key] = value
        while len(memo) > DESIGN_MEMO_SIZE:
            del memo[next(iter(memo))]
        return value

    def get(self, key: _DesignKey) -> BankDesign | None:
        return self._touch(self._banks, key)

    def filters(self, key: FilterKey) -> FilterDesign | None:
        return self._touch(self._filters, key)

    def put_filters(self, key: FilterKey, filters: FilterDesign) -> None:
        self._touch(self._filters, key, filters)

    def bank(self, key: _DesignKey, frame: Mapping[int, int],
             filters: FilterDesign) -> BankDesign:
        """The bank of ``key``'s observer around ``filters``, memoised."""
        observer, graph, swarm, vehicle, _, rate_hz, _ = key
        design = _bank_design(observer, graph, swarm, vehicle, rate_hz, frame, filters)
        self._touch(self._banks, key, design)
        return design

    def cache_clear(self) -> None:
        self._banks.clear()
        self._filters.clear()

    def __call__(
        self,
        observer: int,
        graph: Graph,
        swarm: SwarmConfig,
        vehicle: VehicleConfig,
        monitor: MonitorConfig,
        rate_hz: float,
        *,
        table_bytes: int = filt.MAX_TABLE_BYTES,
        keep: bool = True,
    ) -> BankDesign:
        """Design the bank of ``observer`` on ``graph``; raises :class:`DesignError` (naming
        the suspect and the failed condition) when a UIO does not exist. ``table_bytes``
        bounds the gain table, so the sequence's length, so the design's cost
        (:data:`agents.filters.REDESIGN_TABLE_BYTES` after a removal). ``keep=False``: a
        design for one flight only (a vehicle model the airframe estimated): not written
        to the disk cache (:mod:`agents.design_cache`)."""
        key = (observer, graph, swarm, vehicle, monitor, rate_hz, table_bytes)
        design = self.get(key)
        if design is not None:
            return design
        fkey, frame = _filter_key(*key)
        filters = self.filters(fkey)
        if filters is None:
            def solve() -> FilterDesign:
                return filt.solve(filt.prepare(fkey, {p: j for j, p in frame.items()}))

            filters = design_cache.solved(fkey, solve) if keep else solve()
            self.put_filters(fkey, filters)
        return self.bank(key, frame, filters)


design_bank = _DesignMemo()
"""``design_bank(observer, graph, swarm, vehicle, monitor, rate_hz, *, table_bytes, keep)
-> BankDesign``: the bank of ``observer`` on ``graph``, memoised; raises
:class:`DesignError` (naming the suspect and the failed condition) when a UIO does not
exist."""


def design_banks(
    observers: Iterable[int],
    graph: Graph,
    swarm: SwarmConfig,
    vehicle: VehicleConfig,
    monitor: MonitorConfig,
    rate_hz: float,
    *,
    table_bytes: int = filt.MAX_TABLE_BYTES,
) -> dict[int, BankDesign]:
    """:func:`design_bank` of several observers on one graph, memoised the same way (a later
    ``design_bank`` call returns these designs).

    Observers with the same frame problem share one design. The Riccati sequences of
    designs of the same shape (up to :data:`agents.filters.BATCH_MAX_STATES` reduced
    states) run as one :func:`agents.riccati.batch`: the same numbers to the last bit as one
    by one (``tests/test_agents_design_speed.py``), at a fraction of the numpy calls. Observers
    without a UIO are left out (asked for one, ``design_bank`` raises); a batch that fails
    numerically is redone one by one.
    """
    out: dict[int, BankDesign] = {}
    waiting: dict[FilterKey, list[tuple[_DesignKey, dict[int, int]]]] = {}
    batches: dict[tuple[Any, ...], list[tuple[FilterKey, FilterProblem]]] = {}
    for observer in dict.fromkeys(observers):
        key = (observer, graph, swarm, vehicle, monitor, rate_hz, table_bytes)
        design = design_bank.get(key)
        if design is not None:
            out[observer] = design
            continue
        fkey, frame = _filter_key(*key)
        filters = design_bank.filters(fkey)
        if filters is not None:
            out[observer] = design_bank.bank(key, frame, filters)
            continue
        if fkey in waiting:
            waiting[fkey].append((key, frame))
            continue
        cached = design_cache.load(fkey)
        if cached is not None:
            design_bank.put_filters(fkey, cached)
            waiting[fkey] = [(key, frame)]
            continue
        try:
            pb = filt.prepare(fkey, {p: j for j, p in frame.items()})
        except DesignError:
            continue
        waiting[fkey] = [(key, frame)]
        if pb.structure is None or pb.a.shape[1] > filt.BATCH_MAX_STATES:
            design_bank.put_filters(fkey, design_cache.solved(fkey, partial(filt.solve, pb)))
        else:
            batches.setdefault(pb.batch_key, []).append((fkey, pb))
    for batch in batches.values():
        started = time.perf_counter()
        solved = filt.solve_batch(batch)
        took = time.perf_counter() - started  # the batch's whole cost is what a load saves
        for fkey, filters in solved:
            design_bank.put_filters(fkey, filters)
            design_cache.store(fkey, filters, took)
    for fkey, keys in waiting.items():
        filters = design_bank.filters(fkey)
        assert filters is not None  # put above
        for key, frame in keys:
            out[key[0]] = design_bank.bank(key, frame, filters)
    return out
