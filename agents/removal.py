"""Removal of an isolated node (paper §III.C): accusations, quorum, graph update.

Every agent keeps the same book of accusations (its own and every one received) and
applies the same rule, so all agents change their model on the same tick:

* a suspect is due for removal once accusations from ``quorum`` distinct neighbours of it
  *in the current graph* are held; the accusation that completes the quorum (in the order
  of accusation tick, then accuser id) fixes the removal tick = its tick +
  :data:`REMOVAL_DELAY_TICKS` (one tick for the accusation to travel, one to spare);
* an accusation that arrives after that tick is applied at once;
* at most one removal per tick (the earliest due, then the lowest id);
* a removal that would disconnect the remaining graph is refused (and recorded once).

The graph update is paper eqs. (a^f, d^f): every edge of the node is deleted and the
node leaves the graph; Laplacian and ``D^-1 L`` follow from the new graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agents.events import Accusation
from agents.graph import Graph, is_connected

REMOVAL_DELAY_TICKS = 2


@dataclass
class RemovalBook:
    quorum: int = 1
    accusations: dict[int, dict[int, int]] = field(default_factory=dict)
    refused: set[int] = field(default_factory=set)

    def add(self, acc: Accusation) -> None:
        """Record an accusation (the earliest tick per (suspect, accuser) counts)."""
        book = self.accusations.setdefault(acc.suspect, {})
        old = book.get(acc.accuser)
        if old is None or acc.tick < old:
            book[acc.accuser] = acc.tick

    def completion_tick(self, suspect: int, graph: Graph) -> int | None:
        """Tick of the accusation that completes the quorum for ``suspect``, or None."""
        if suspect not in graph.nodes:
            return None
        nbrs = set(graph.neighbours(suspect))
        ticks = sorted((t, a) for a, t in self.accusations.get(suspect, {}).items() if a in nbrs)
        if len(ticks) < max(1, self.quorum):
            return None
        return ticks[max(1, self.quorum) - 1][0]

    def next_due(self, graph: Graph, tick: int) -> int | None:
        """The suspect to remove at ``tick`` (None if none is due)."""
        due: list[tuple[int, int]] = []
        for suspect in self.accusations:
            if suspect in self.refused:
                continue
            done = self.completion_tick(suspect, graph)
            if done is not None and done + REMOVAL_DELAY_TICKS <= tick:
                due.append((done, suspect))
        return min(due)[1] if due else None


def removal_disconnects(graph: Graph, node: int) -> bool:
    return not is_connected(graph.without(node))
