"""``node``: the target itself is compromised (paper §III, node attack).

Two forms (``via``):

* ``"emulator"`` — the paper's disturbance ``b_f^k f_k``: an acceleration of
  ``magnitude`` m/s^2 on ``axis`` added to the target's dynamics while the
  window is open. Not a frame stage: the runtime asks
  :func:`disturbance_for` each tick and passes the vector to the emulator.
* ``"inbound"`` — a compromised receiver: a stage on the target's INBOUND
  chain that adds ``magnitude`` metres on ``axis`` to every received
  neighbour LOCAL_POSITION_NED (frames from any sysid but the target's), so
  the target computes a wrong input while its broadcasts stay genuine.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.errors import ConfigError
from attacks.base import FieldAttack
from attacks.spec import AXIS_INDEX, AttackSpec
from bridge.framing import sysid_v1v2


class NodeInboundStage(FieldAttack):
    kind = "node"

    def is_target(self, frame: bytes) -> bool:
        sender = sysid_v1v2(frame)
        return sender >= 0 and (self.spec.target is None or sender != self.spec.target)

    def alter(self, fields: list[float], t_ns: int) -> list[float]:
        offset = self.spec.magnitude
        for index in self.axis_indices:
            fields[index] += offset
        return fields


def disturbance_for(spec: AttackSpec, t_ns: int, axes: int) -> NDArray[np.float64] | None:
    """The node attack's acceleration on the target at ``t_ns`` (emulator form).

    Parameters
    ----------
    spec : AttackSpec
        Any spec; only ``node`` via "emulator" yields a disturbance.
    t_ns : int
        Scenario time, ns.
    axes : int
        Axes of the swarm (2 or 3).

    Returns
    -------
    NDArray, shape (axes,), or None
        ``magnitude`` m/s^2 on the chosen axis (every axis for "all") inside
        ``[start_s, stop_s)``; None outside the window or for other kinds.

    Raises
    ------
    ConfigError
        ``axis = "z"`` on a 2-D swarm.
    """
    if spec.kind != "node" or spec.via != "emulator":
        return None
    if spec.axis == "z" and axes < 3:
        raise ConfigError("attack 'node': key 'axis' = \"z\" needs a 3-D swarm (axes = 3)")
    if not spec.active(t_ns):
        return None
    out = np.zeros(axes, dtype=np.float64)
    if spec.axis == "all":
        out[:] = spec.magnitude
    else:
        out[AXIS_INDEX[spec.axis]] = spec.magnitude
    return out
