"""Communication graphs: builders, Laplacians, connectivity (SPEC §2, paper §II and §III.C).

Node ids are 1-based and equal the MAVLink system id. A :class:`Graph` holds
the nodes still in the formation (a removed node is dropped from ``nodes``)
and the undirected edges between them; matrices are indexed in the order of
``nodes``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from agents.errors import ConfigError

Edge = tuple[int, int]


def _normalise_edges(edges: Iterable[Sequence[int]]) -> tuple[Edge, ...]:
    out: set[Edge] = set()
    for edge in edges:
        if len(edge) != 2:
            raise ConfigError(f"graph edge {list(edge)!r} must have two node ids")
        a, b = int(edge[0]), int(edge[1])
        if a == b:
            raise ConfigError(f"graph edge {list(edge)!r} is a self loop")
        out.add((min(a, b), max(a, b)))
    return tuple(sorted(out))


@dataclass(frozen=True)
class Graph:
    """Undirected graph on 1-based node ids.

    Attributes
    ----------
    nodes : tuple[int, ...]
        Sorted ids of the nodes in the graph.
    edges : tuple[tuple[int, int], ...]
        Sorted undirected edges ``(a, b)`` with ``a < b``, both in ``nodes``.
    """

    nodes: tuple[int, ...]
    edges: tuple[Edge, ...]

    def __post_init__(self) -> None:
        node_set = set(self.nodes)
        if len(node_set) != len(self.nodes) or tuple(sorted(self.nodes)) != self.nodes:
            raise ConfigError(f"graph nodes must be sorted and distinct, got {self.nodes}")
        for a, b in self.edges:
            if a not in node_set or b not in node_set:
                raise ConfigError(f"graph edge ({a}, {b}) names a node outside 1..N")

    @cached_property
    def _adjacency_sets(self) -> dict[int, tuple[int, ...]]:
        nb: dict[int, set[int]] = {i: set() for i in self.nodes}
        for a, b in self.edges:
            nb[a].add(b)
            nb[b].add(a)
        return {i: tuple(sorted(s)) for i, s in nb.items()}

    @property
    def size(self) -> int:
        return len(self.nodes)

    def index(self, node: int) -> int:
        """Row of ``node`` in the matrices of this graph."""
        try:
            return self.nodes.index(node)
        except ValueError:
            raise ConfigError(f"node {node} is not in the graph {self.nodes}") from None

    def neighbours(self, node: int) -> tuple[int, ...]:
        """Sorted neighbour ids of ``node`` (empty if the node is not in the graph)."""
        return self._adjacency_sets.get(node, ())

    def degree(self, node: int) -> int:
        return len(self.neighbours(node))

    def adjacency(self) -> NDArray[np.float64]:
        """Adjacency matrix ``A`` (N, N)."""
        n = self.size
        a = np.zeros((n, n))
        for i, j in self.edges:
            a[self.index(i), self.index(j)] = 1.0
            a[self.index(j), self.index(i)] = 1.0
        return a

    def laplacian(self) -> NDArray[np.float64]:
        """Graph Laplacian ``L = D - A`` (N, N), paper eq. (1)."""
        a = self.adjacency()
        return np.diag(a.sum(axis=1)) - a

    def normalized_laplacian(self) -> NDArray[np.float64]:
        """``D^-1 L`` (N, N): the matrix the degree-normalised control law applies.

        A node of degree 0 gets a zero row (it has no neighbour term).
        """
        lap = self.laplacian()
        deg = np.diag(lap).copy()
        safe = np.where(deg > 0, deg, 1.0)
        return lap / safe[:, None]

    def without(self, node: int) -> Graph:
        """The graph with ``node`` and its edges removed (paper eqs. for a^f, d^f)."""
        if node not in self.nodes:
            raise ConfigError(f"node {node} is not in the graph {self.nodes}")
        return Graph(
            nodes=tuple(i for i in self.nodes if i != node),
            edges=tuple(e for e in self.edges if node not in e),
        )


def is_connected(graph: Graph) -> bool:
    """True if every node reaches every other (a graph of 0 or 1 node is connected)."""
    if graph.size <= 1:
        return True
    seen = {graph.nodes[0]}
    stack = [graph.nodes[0]]
    while stack:
        for j in graph.neighbours(stack.pop()):
            if j not in seen:
                seen.add(j)
                stack.append(j)
    return len(seen) == graph.size


def is_two_connected(graph: Graph) -> bool:
    """2-vertex-connectivity (paper Definition 1): more than 2 nodes, connected after any one
    node is removed."""
    if graph.size <= 2 or not is_connected(graph):
        return False
    return all(is_connected(graph.without(k)) for k in graph.nodes)


def from_edges(n: int, edges: Iterable[Sequence[int]]) -> Graph:
    """Graph on nodes 1..n with the given undirected edges."""
    if n < 1:
        raise ConfigError(f"a graph needs at least one node, got {n}")
    return Graph(nodes=tuple(range(1, n + 1)), edges=_normalise_edges(edges))


def cycle(n: int) -> Graph:
    """Ring 1-2-...-n-1 (the paper's graph for N = 6)."""
    if n < 3:
        raise ConfigError(f"a cycle needs at least 3 nodes, got {n}")
    return from_edges(n, [(i, i % n + 1) for i in range(1, n + 1)])


def path(n: int) -> Graph:
    """Path 1-2-...-n (connected, not 2-connected)."""
    return from_edges(n, [(i, i + 1) for i in range(1, n)])


def complete(n: int) -> Graph:
    return from_edges(n, [(i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1)])


def circulant(n: int, offsets: Sequence[int]) -> Graph:
    """Circulant graph: i is joined to i +- s (mod n) for every s in ``offsets``."""
    if not offsets:
        raise ConfigError("circulant graph needs at least one offset")
    edges = []
    for s in offsets:
        if not 1 <= s <= n // 2:
            raise ConfigError(f"circulant offset {s} must be in 1..{n // 2} for {n} nodes")
        edges += [(i, (i - 1 + s) % n + 1) for i in range(1, n + 1)]
    return from_edges(n, edges)


def parse_graph(spec: str | Sequence[Sequence[int]], n: int) -> Graph:
    """Build a graph from a scenario value.

    Parameters
    ----------
    spec : str or sequence of pairs
        ``"cycle"``, ``"complete"``, ``"path"``, ``"circulant:a,b,..."`` or explicit edges.
    n : int
        Number of agents (ids 1..n).
    """
    if not isinstance(spec, str):
        return from_edges(n, spec)
    name = spec.strip().lower()
    if name == "cycle":
        return cycle(n)
    if name == "complete":
        return complete(n)
    if name == "path":
        return path(n)
    if name.startswith("circulant:"):
        try:
            offs = [int(s) for s in name.split(":", 1)[1].split(",") if s.strip()]
        except ValueError:
            raise ConfigError(f"graph {spec!r}: circulant offsets must be integers") from None
        return circulant(n, offs)
    raise ConfigError(
        f"graph {spec!r} is not one of cycle, complete, path, circulant:a,b or explicit edges"
    )
