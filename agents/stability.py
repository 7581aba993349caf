"""Fax–Murray formation stability test (SPEC §2, paper §II).

The closed loop ``A + B K L_n`` is block-similar to ``A_i + lambda B_i K_i`` over the
eigenvalues ``lambda`` of ``D^-1 L`` (real: ``D^-1 L`` is similar to the symmetric
``D^-1/2 L D^-1/2``). The formation is stable iff every such block is Hurwitz for
every eigenvalue except one consensus eigenvalue 0. Because the monitors and the
emulator run at the control rate, the discrete blocks ``Ad1 + lambda Bd1 K1`` are also
checked (spectral radius < 1).

A graph that is not connected has the eigenvalue 0 once per component: no gains hold
such a formation together, and the report says so (naming the components) instead of
blaming the gains for the second eigenvalue 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.config import VehicleConfig
from agents.errors import DesignError
from agents.graph import Graph, is_connected
from agents.model import axis_continuous, axis_discrete


@dataclass(frozen=True)
class StabilityReport:
    """Result of the Fax–Murray test.

    Attributes
    ----------
    stable : bool
        Continuous blocks Hurwitz and discrete blocks Schur for every non-consensus eigenvalue.
    eigenvalues : tuple[float, ...]
        Eigenvalues of ``D^-1 L``, ascending.
    margin : float
        ``-max Re(pole)`` over the non-consensus continuous blocks (> 0 when stable).
    spectral_radius : float
        Largest ``|z|`` over the non-consensus discrete blocks (< 1 when stable).
    failing_eigenvalue : float | None
        The first eigenvalue of ``D^-1 L`` whose block is unstable (None when stable).
    worst_eigenvalue : float
        The eigenvalue whose block has the smallest continuous margin.
    message : str
    """

    stable: bool
    eigenvalues: tuple[float, ...]
    margin: float
    spectral_radius: float
    failing_eigenvalue: float | None
    worst_eigenvalue: float
    message: str


def components(graph: Graph) -> tuple[tuple[int, ...], ...]:
    """Connected components of ``graph``: sorted node ids each, ordered by smallest id."""
    seen: set[int] = set()
    parts: list[tuple[int, ...]] = []
    for start in graph.nodes:
        if start in seen:
            continue
        seen.add(start)
        part, stack = [start], [start]
        while stack:
            for j in graph.neighbours(stack.pop()):
                if j not in seen:
                    seen.add(j)
                    part.append(j)
                    stack.append(j)
        parts.append(tuple(sorted(part)))
    return tuple(parts)


def describe_components(parts: tuple[tuple[int, ...], ...], limit: int = 6) -> str:
    """``"{1, 2}, {3, 4}, {5, 6}"``: at most ``limit`` components of at most 8 ids shown."""
    def one(part: tuple[int, ...]) -> str:
        ids = ", ".join(str(i) for i in part[:8])
        return "{" + (ids if len(part) <= 8 else f"{ids}, ... ({len(part)} nodes)") + "}"

    text = ", ".join(one(p) for p in parts[:limit])
    return text if len(parts) <= limit else f"{text} and {len(parts) - limit} more"


def not_connected_message(graph: Graph) -> str | None:
    """Why no gains can stabilise a formation over ``graph``, or None if it is connected."""
    if is_connected(graph):
        return None
    parts = components(graph)
    return (
        f"the communication graph is not connected: {len(parts)} components "
        f"{describe_components(parts)} (D^-1 L has the eigenvalue 0 {len(parts)} times); "
        f"no gains hold a formation over it"
    )


def fax_murray(graph: Graph, vehicle: VehicleConfig, rate_hz: float) -> StabilityReport:
    """Run the test for identical agents with the per-axis gains of ``vehicle``.

    A graph that is not connected is never stable (the message names its components).
    """
    a1, b1 = axis_continuous(vehicle)
    ad1, bd1 = axis_discrete(vehicle, rate_hz)
    k1 = np.array([[vehicle.k_pos, vehicle.k_vel]])
    lam = np.sort(np.linalg.eigvals(graph.normalized_laplacian()).real)
    # skip exactly one consensus eigenvalue (the smallest, ~0)
    others = lam[1:] if lam.size and abs(lam[0]) < 1e-9 else lam
    margin = np.inf
    radius = 0.0
    worst = float(others[0]) if others.size else 0.0
    failing: float | None = None
    fail_text = ""
    for val in others:
        cont = np.linalg.eigvals(a1 + val * b1 @ k1)
        disc = np.linalg.eigvals(ad1 + val * bd1 @ k1)
        m = float(-cont.real.max())
        r = float(np.abs(disc).max())
        if m < margin:
            margin, worst = m, float(val)
        radius = max(radius, r)
        if failing is None and (m <= 0 or r >= 1):
            failing = float(val)
            kind = "continuous pole" if m <= 0 else "discrete pole"
            pole = cont[np.argmax(cont.real)] if m <= 0 else disc[np.argmax(np.abs(disc))]
            fail_text = (
                f"gains k_pos={vehicle.k_pos}, k_vel={vehicle.k_vel} do not stabilise the "
                f"formation: eigenvalue {val:.4g} of D^-1 L gives {kind} {pole:.4g}"
            )
    split = not_connected_message(graph)
    if split is not None:
        failing = 0.0 if failing is None else failing
        msg = split
    elif failing is not None:
        msg = f"{fail_text} (margin {margin:.4g} 1/s)"
    else:
        msg = (
            f"stable: margin {margin:.4g} 1/s (at eigenvalue {worst:.4g}), "
            f"discrete spectral radius {radius:.6g} at {rate_hz:g} Hz"
        )
    return StabilityReport(
        stable=failing is None,
        eigenvalues=tuple(float(v) for v in lam),
        margin=float(margin) if others.size else 0.0,
        spectral_radius=radius,
        failing_eigenvalue=failing,
        worst_eigenvalue=worst,
        message=msg,
    )


def require_stable(graph: Graph, vehicle: VehicleConfig, rate_hz: float) -> StabilityReport:
    """:func:`fax_murray`, raising :class:`DesignError` with the message when unstable."""
    rep = fax_murray(graph, vehicle, rate_hz)
    if not rep.stable:
        raise DesignError(rep.message)
    return rep
