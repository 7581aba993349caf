"""JSON Schemas of the capture topics (SPEC §4), one per JSON topic family.

:data:`SCHEMAS` maps a family (``state``, ``truth``, ``residual``, ``decision``,
``report``, ``summary``, ``graph``, ``attack``) to its JSON Schema (draft
2020-12, title ``mavguard.<Name>``). Fields are flat numbers where possible so
Foxglove can plot them. :mod:`bridge.recorder` registers them and re-exports
:data:`SCHEMAS`; the fixed schema id of a family is ``recorder.schema_id_of``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["SCHEMAS"]

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_TIME = {"tick": _INT, "t_s": _NUM}


def _schema(title: str, props: Mapping[str, Any], required: Sequence[str]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavguard.{title}",
        "type": "object",
        "properties": dict(props),
        "required": list(required),
    }


_STATE_PROPS = {
    "agent": _INT,
    **_TIME,
    "x": _NUM,
    "vx": _NUM,
    "y": _NUM,
    "vy": _NUM,
    "z": _NUM,
    "vz": _NUM,
}
SCHEMAS: Mapping[str, dict[str, Any]] = {
    "state": _schema("State", _STATE_PROPS, ["agent", "tick", "t_s", "x", "vx", "y", "vy"]),
    "truth": _schema("Truth", _STATE_PROPS, ["agent", "tick", "t_s", "x", "vx", "y", "vy"]),
    "residual": _schema(
        "Residual",
        {
            "observer": _INT,
            **_TIME,
            "suspect": _INT,
            "statistic": _NUM,
            "threshold": _NUM,
            "ratio": _NUM,
        },
        ["observer", "tick", "t_s", "suspect", "statistic", "threshold"],
    ),
    "decision": _schema(
        "Decision",
        {
            "observer": _INT,
            **_TIME,
            "event": {"enum": ["decision", "alarm", "accusation", "ready", "missing",
                               "param"]},
            "suspect": _INT,
            "class": _STR,
            "kind": _STR,
            "accuser": _INT,
            # "param": a ground station's accepted parameter write (bridge.params)
            "name": _STR,
            "old": _NUM,
            "new": _NUM,
            "sysid": _INT,
            "compid": _INT,
            "signed": {"type": "boolean"},
        },
        ["observer", "tick", "t_s", "event"],
    ),
    "report": _schema(
        "Report",
        {"observer": _INT, "sender": _INT, **_TIME, "outcome": _STR, "candidate": _INT},
        ["observer", "sender", "tick", "t_s", "outcome", "candidate"],
    ),
    "summary": _schema(
        "Summary",
        {"agent": _INT, **_TIME, "frames": {"type": "object", "additionalProperties": _INT}},
        ["agent", "tick", "t_s"],
    ),
    "graph": _schema(
        "GraphChange",
        {
            "observer": _INT,
            **_TIME,
            "removed_node": _INT,
            "edge_count": _INT,
            "edges": {
                "type": "array",
                "items": {"type": "array", "items": _INT, "minItems": 2, "maxItems": 2},
            },
        },
        ["observer", "tick", "t_s", "removed_node", "edges"],
    ),
    "attack": _schema(
        "AttackTruth",
        {
            **_TIME,
            "event": {"enum": ["on", "off"]},
            "active": _INT,
            "kind": _STR,
            "target": _INT,
            "stage": _STR,
            "observer": _INT,
            "params": {"type": "object"},
            "counters": {"type": "object"},
        },
        ["t_s", "active", "kind", "target"],
    ),
}
"""One JSON Schema per topic family (flat numeric fields, so Foxglove can plot them)."""
