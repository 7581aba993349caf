"""Attack specifications: the scenario ``[[attack]]`` tables and ``KIND:key=value,...``.

One frozen :class:`AttackSpec` describes one attack of SPEC §3: what it does
(``kind``), on whom (``target`` = MAVLink sysid), when (``[start_s, stop_s)``,
scenario seconds) and with which parameters. The scenario loader calls
:func:`parse_attack_table`; ``mavguard proxy --attack`` calls
:func:`parse_attack_cli`. Both share one validator, so a spec means the same
thing in a file and on the command line. Every mistake is a
:class:`agents.errors.ConfigError` whose one-line message names the key.

Keys common to every kind
-------------------------
``kind``      node | bias | noise | replay | delay | drop | spoof (required)
``target``    sysid of the attacked agent (required in a scenario; on the
              command line optional = every sender)
``start_s``   window start, s (default 0.0); must lie inside the run
``stop_s``    window end, s, exclusive (default: to the end of the run)
``keyed``     the attacker holds the signing key and re-signs what it
              alters / forges (default true, spoof: false)
``on_s``, ``off_s``
              intermittent attack (both or neither, each > 0): active for
              ``on_s``, then idle for ``off_s``, repeating from ``start_s``
              inside ``[start_s, stop_s)``; the attack-truth channel says
              "on"/"off" at every edge

Per-kind keys and defaults
--------------------------
``node``    ``axis`` ("x"), ``magnitude`` (required; via "emulator": an
            acceleration in m/s^2 added to the target's dynamics; via
            "inbound": an offset in m added to every received neighbour
            position), ``via`` ("emulator" | "inbound", default "emulator").
``bias``    ``axis`` ("x"), ``magnitude`` (required, offset in m on the
            target's broadcast position), ``rate`` (0.0, m/s: a ramp, the offset
            at time t is ``magnitude + rate * (t - start_s)``).
``noise``   ``axis`` ("x"), ``magnitude`` (required, gaussian std in m, >= 0),
            ``seed`` (default: derived from the run seed).
``replay``  ``record_s`` (default min(1.0, start_s): the frames of the last
            ``record_s`` before ``start_s`` are replayed in a loop) or
            ``replay_lag_s`` (instead: each fresh frame is replaced by the one
            recorded ``replay_lag_s`` earlier); needs ``start_s > 0``.
``delay``   ``delay_s`` (0.2), ``jitter_s`` (0.0, uniform extra delay in
            [0, jitter_s), seeded), ``direction`` ("outbound" | "inbound",
            default "outbound"), ``seed``.
``drop``    ``probability`` (1.0, Bernoulli per frame, seeded),
            ``direction`` ("outbound"), ``seed``.
``spoof``   ``axis`` ("x"), ``magnitude`` (1.0 m: forged position = the
            target's last seen position + offset), ``poison_timestamp``
            (false: with true, keyless forged frames carry the signing
            timestamp 2^48-1 and a garbage signature), ``rate_hz`` (default:
            the control rate), ``keyed`` (default false).

``axis = "all"`` alters x, y and z (a 2-D swarm ignores z).

``AttackSpec.via`` names where the attack sits for every kind, so the runtime
places it without knowing kinds: "emulator" | "inbound" (node), "outbound"
(bias, noise, replay), the ``direction`` (delay, drop), "mesh" (spoof).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from agents.errors import ConfigError

KINDS: tuple[str, ...] = ("node", "bias", "noise", "replay", "delay", "drop", "spoof", "flood")
AXES: tuple[str, ...] = ("x", "y", "z", "all")
AXIS_FIELDS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {"x": ("x",), "y": ("y",), "z": ("z",), "all": ("x", "y", "z")}
)
AXIS_INDEX: Mapping[str, int] = MappingProxyType({"x": 0, "y": 1, "z": 2})

_COMMON_KEYS = frozenset({"kind", "target", "start_s", "stop_s", "keyed", "on_s", "off_s"})
_KIND_KEYS: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        "node": frozenset({"axis", "magnitude", "via"}),
        "bias": frozenset({"axis", "magnitude", "rate"}),
        "noise": frozenset({"axis", "magnitude", "seed"}),
        "replay": frozenset({"record_s", "replay_lag_s"}),
        "delay": frozenset({"delay_s", "jitter_s", "direction", "seed"}),
        "drop": frozenset({"probability", "direction", "seed"}),
        "spoof": frozenset({"axis", "magnitude", "poison_timestamp", "rate_hz"}),
        "flood": frozenset({"per_tick"}),
    }
)
_NEEDS_MAGNITUDE = frozenset({"node", "bias", "noise"})
_DEFAULT_MAGNITUDE: Mapping[str, float] = MappingProxyType({"spoof": 1.0})
DEFAULT_DELAY_S = 0.2
DEFAULT_RECORD_S = 1.0
DEFAULT_DROP_PROBABILITY = 1.0


class Params(Mapping[str, Any]):
    """Read-only, hashable, picklable mapping of an attack's per-kind parameters."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | None = None) -> None:
        self._items: dict[str, Any] = dict(items or {})

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._items.items())))

    def __repr__(self) -> str:
        return f"Params({self._items!r})"

    def __getstate__(self) -> dict[str, Any]:
        return self._items

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._items = dict(state)


@dataclass(frozen=True)
class AttackSpec:
    """One attack, validated.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    target : int or None
        MAVLink sysid of the attacked agent; None = every sender (proxy only).
    start_s, stop_s : float, float or None
        Active window ``[start_s, stop_s)`` in scenario seconds; None = to the end.
    axis : str
        "x" | "y" | "z" | "all" (kinds that alter positions; others keep "x").
    magnitude : float
        Offset (m), noise std (m) or node acceleration (m/s^2); 0.0 where unused.
    via : str
        Placement: "emulator", "inbound", "outbound" or "mesh".
    keyed : bool
        The attacker holds the signing key.
    params : Mapping[str, Any]
        The per-kind keys with their defaults filled in (read-only :class:`Params`).
    on_s, off_s : float or None
        Intermittent schedule (both set or both None): on for ``on_s``, off for
        ``off_s``, repeating from ``start_s``.
    """

    kind: str
    target: int | None
    start_s: float
    stop_s: float | None
    axis: str
    magnitude: float
    via: str
    keyed: bool
    params: Mapping[str, Any] = field(default_factory=Params)
    on_s: float | None = None
    off_s: float | None = None

    @property
    def axis_fields(self) -> tuple[str, ...]:
        """LOCAL_POSITION_NED position fields the attack alters, e.g. ``("x",)``."""
        return AXIS_FIELDS[self.axis]

    @property
    def start_ns(self) -> int:
        return round(self.start_s * 1e9)

    @property
    def stop_ns(self) -> int | None:
        return None if self.stop_s is None else round(self.stop_s * 1e9)

    @property
    def cycle_ns(self) -> tuple[int, int] | None:
        """``(on_ns, on_ns + off_ns)`` of an intermittent attack, else None."""
        if self.on_s is None or self.off_s is None:
            return None
        on_ns = round(self.on_s * 1e9)
        return on_ns, on_ns + round(self.off_s * 1e9)

    def active(self, t_ns: int) -> bool:
        """True inside ``[start_s, stop_s)`` and, for an intermittent attack, inside an
        ``on_s`` phase."""
        return schedule_active(t_ns, self.start_ns, self.stop_ns, self.cycle_ns)

    def next_change_ns(self, t_ns: int) -> int | None:
        """The first time after ``t_ns`` at which :meth:`active` changes (None: never)."""
        return schedule_next_change(t_ns, self.start_ns, self.stop_ns, self.cycle_ns)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (attack truth, report.json)."""
        out: dict[str, Any] = {
            "kind": self.kind,
            "target": self.target,
            "start_s": self.start_s,
            "stop_s": self.stop_s,
            "axis": self.axis,
            "magnitude": self.magnitude,
            "via": self.via,
            "keyed": self.keyed,
        }
        if self.on_s is not None:
            out["on_s"] = self.on_s
            out["off_s"] = self.off_s
        out.update(dict(self.params))
        return out


def schedule_active(t_ns: int, start_ns: int, stop_ns: int | None,
                    cycle: tuple[int, int] | None) -> bool:
    """Whether an attack with window ``[start_ns, stop_ns)`` and intermittent ``cycle``
    (``(on_ns, period_ns)`` or None) is active at ``t_ns``."""
    if t_ns < start_ns or (stop_ns is not None and t_ns >= stop_ns):
        return False
    return cycle is None or (t_ns - start_ns) % cycle[1] < cycle[0]


def schedule_next_change(t_ns: int, start_ns: int, stop_ns: int | None,
                         cycle: tuple[int, int] | None) -> int | None:
    """The first time after ``t_ns`` at which :func:`schedule_active` changes (None: never)."""
    if t_ns < start_ns:
        return start_ns
    if stop_ns is not None and t_ns >= stop_ns:
        return None
    if cycle is None:
        return stop_ns
    on_ns, period_ns = cycle
    phase = (t_ns - start_ns) % period_ns
    edge = t_ns - phase + (on_ns if phase < on_ns else period_ns)
    return edge if stop_ns is None else min(edge, stop_ns)


def _fail(label: str, message: str) -> ConfigError:
    return ConfigError(f"{label}: {message}")


def _number(label: str, key: str, value: Any, *, minimum: float | None = None,
            maximum: float | None = None, strict_min: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(label, f"key '{key}' must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise _fail(label, f"key '{key}' must be finite, got {value!r}")
    if minimum is not None and (out <= minimum if strict_min else out < minimum):
        op = ">" if strict_min else ">="
        raise _fail(label, f"key '{key}' must be {op} {minimum:g}, got {value!r}")
    if maximum is not None and out > maximum:
        raise _fail(label, f"key '{key}' must be <= {maximum:g}, got {value!r}")
    return out


def _boolean(label: str, key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _fail(label, f"key '{key}' must be true or false, got {value!r}")
    return value


def _choice(label: str, key: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise _fail(label, f"key '{key}' must be one of {', '.join(allowed)}; got {value!r}")
    return value


def _integer(label: str, key: str, value: Any, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(label, f"key '{key}' must be an integer >= {minimum}, got {value!r}")
    return value


def _validate(table: Mapping[str, Any], *, agents: Sequence[int] | None,
              duration_s: float | None, target_required: bool, label: str) -> AttackSpec:
    if "kind" not in table:
        raise _fail(label, f"key 'kind' is missing (one of {', '.join(KINDS)})")
    kind = table["kind"]
    if not isinstance(kind, str) or kind not in KINDS:
        raise _fail(label, f"unknown kind {kind!r} (one of {', '.join(KINDS)})")
    label = f"{label} '{kind}'"
    allowed = _COMMON_KEYS | _KIND_KEYS[kind]
    for key in table:
        if key not in allowed:
            raise _fail(label, f"unknown key '{key}' (allowed: {', '.join(sorted(allowed))})")

    target: int | None = None
    if "target" in table:
        target = _integer(label, "target", table["target"], minimum=1)
        if agents is not None and target not in agents:
            ids = ", ".join(str(a) for a in agents)
            raise _fail(label, f"key 'target' = {target} is not in the swarm (ids {ids})")
    elif target_required:
        raise _fail(label, "key 'target' is missing (the attacked agent's sysid)")

    start_s = _number(label, "start_s", table.get("start_s", 0.0), minimum=0.0)
    stop_raw = table.get("stop_s")
    stop_s = None if stop_raw is None else _number(label, "stop_s", stop_raw)
    if duration_s is not None and start_s >= duration_s:
        raise _fail(label, f"key 'start_s' = {start_s:g} is outside the run "
                           f"(duration_s = {duration_s:g})")
    if stop_s is not None:
        if stop_s <= start_s:
            raise _fail(label, f"key 'stop_s' = {stop_s:g} must be > start_s = {start_s:g}")
        if duration_s is not None and stop_s > duration_s:
            raise _fail(label, f"key 'stop_s' = {stop_s:g} is outside the run "
                               f"(duration_s = {duration_s:g})")

    keyed = _boolean(label, "keyed", table.get("keyed", kind not in ("spoof", "flood")))
    on_s = off_s = None
    if ("on_s" in table) != ("off_s" in table):
        raise _fail(label, "keys 'on_s' and 'off_s' go together (intermittent: active "
                           "on_s, then idle off_s, repeating)")
    if "on_s" in table:
        on_s = _number(label, "on_s", table["on_s"], minimum=0.0, strict_min=True)
        off_s = _number(label, "off_s", table["off_s"], minimum=0.0, strict_min=True)
    axis = _choice(label, "axis", table.get("axis", "x"), AXES)

    magnitude = 0.0
    if "magnitude" in _KIND_KEYS[kind]:
        if "magnitude" in table:
            magnitude = _number(label, "magnitude", table["magnitude"],
                                minimum=0.0 if kind == "noise" else None)
        elif kind in _NEEDS_MAGNITUDE:
            raise _fail(label, "key 'magnitude' is missing")
        else:
            magnitude = _DEFAULT_MAGNITUDE[kind]

    params: dict[str, Any] = {}
    via = "outbound"
    if kind == "node":
        via = _choice(label, "via", table.get("via", "emulator"), ("emulator", "inbound"))
    elif kind == "bias":
        params["rate"] = _number(label, "rate", table.get("rate", 0.0))
    elif kind == "spoof":
        via = "mesh"
        params["poison_timestamp"] = _boolean(
            label, "poison_timestamp", table.get("poison_timestamp", False))
        rate = table.get("rate_hz")
        params["rate_hz"] = None if rate is None else _number(
            label, "rate_hz", rate, minimum=0.0, strict_min=True)
    elif kind == "flood":
        via = "mesh"
        per_tick = table.get("per_tick")
        if per_tick is not None:
            value = _number(label, "per_tick", per_tick, minimum=1.0, maximum=10_000.0)
            if not value.is_integer():
                raise _fail(label, f"key 'per_tick' must be a whole number, got {per_tick!r}")
            per_tick = int(value)
        params["per_tick"] = per_tick
    elif kind == "replay":
        if start_s <= 0.0:
            raise _fail(label, "key 'start_s' must be > 0: replay records frames before it")
        if "record_s" in table and "replay_lag_s" in table:
            raise _fail(label, "keys 'record_s' and 'replay_lag_s' exclude each other")
        if "replay_lag_s" in table:
            params["replay_lag_s"] = _number(label, "replay_lag_s", table["replay_lag_s"],
                                             minimum=0.0, strict_min=True)
            params["record_s"] = None
        else:
            params["replay_lag_s"] = None
            params["record_s"] = _number(label, "record_s",
                                         table.get("record_s", min(DEFAULT_RECORD_S, start_s)),
                                         minimum=0.0, strict_min=True)
            if params["record_s"] > start_s:
                raise _fail(label, f"key 'record_s' = {params['record_s']:g} must be "
                                   f"<= start_s = {start_s:g}")
    elif kind in ("delay", "drop"):
        via = _choice(label, "direction", table.get("direction", "outbound"),
                      ("outbound", "inbound"))
        params["direction"] = via
        if kind == "delay":
            params["delay_s"] = _number(label, "delay_s", table.get("delay_s", DEFAULT_DELAY_S),
                                        minimum=0.0)
            params["jitter_s"] = _number(label, "jitter_s", table.get("jitter_s", 0.0),
                                         minimum=0.0)
        else:
            params["probability"] = _number(
                label, "probability", table.get("probability", DEFAULT_DROP_PROBABILITY),
                minimum=0.0, maximum=1.0)
    if "seed" in _KIND_KEYS[kind]:
        seed = table.get("seed")
        params["seed"] = None if seed is None else _integer(label, "seed", seed)

    return AttackSpec(kind=kind, target=target, start_s=start_s, stop_s=stop_s, axis=axis,
                      magnitude=magnitude, via=via, keyed=keyed,
                      params=Params(params), on_s=on_s, off_s=off_s)


def parse_attack_table(table: Mapping[str, Any], *, agents: Sequence[int], duration_s: float,
                       label: str = "[[attack]]") -> AttackSpec:
    """Validate one scenario ``[[attack]]`` table (SPEC §4 keys + per-kind keys).

    Parameters
    ----------
    table : Mapping[str, Any]
        The TOML table as loaded by ``tomllib``.
    agents : Sequence[int]
        Sysids of the swarm; ``target`` must be one of them (and is required).
    duration_s : float
        Run length; the window must lie inside ``[0, duration_s]``.
    label : str
        Prefix of error messages (e.g. ``"[[attack]] #2"``).

    Raises
    ------
    ConfigError
        One line naming the bad key.
    """
    if not isinstance(table, Mapping):
        raise _fail(label, f"must be a table, got {type(table).__name__}")
    return _validate(table, agents=agents, duration_s=duration_s, target_required=True,
                     label=label)


def attack_table(spec: AttackSpec) -> dict[str, Any]:
    """The ``[[attack]]`` table that :func:`parse_attack_table` reads back as ``spec``.

    Every key is explicit (defaults filled in); keys whose value is None (no
    ``stop_s``, no ``seed``, the unused one of ``record_s`` / ``replay_lag_s``)
    are left out, which is how a table says None.
    """
    keys = _KIND_KEYS[spec.kind]
    table: dict[str, Any] = {"kind": spec.kind}
    if spec.target is not None:
        table["target"] = spec.target
    table["start_s"] = spec.start_s
    if spec.stop_s is not None:
        table["stop_s"] = spec.stop_s
    table["keyed"] = spec.keyed
    if spec.on_s is not None:
        table["on_s"] = spec.on_s
        table["off_s"] = spec.off_s
    if "axis" in keys:
        table["axis"] = spec.axis
    if "magnitude" in keys:
        table["magnitude"] = spec.magnitude
    if "via" in keys:
        table["via"] = spec.via
    table.update((k, v) for k, v in spec.params.items() if v is not None)
    return table


def _cli_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text.strip().strip("\"'")


def parse_attack_cli(spec: str, *, target: int | None = None,
                     agents: Sequence[int] | None = None, duration_s: float | None = None,
                     label: str = "--attack") -> AttackSpec:
    """Parse ``KIND:key=value,...`` (e.g. ``bias:axis=x,magnitude=0.5``).

    Values are read as booleans (true/false), integers, floats or strings.
    ``target`` (``--target SYSID``) fills in the key ``target`` when the spec
    does not name one; a spec naming a different target is an error.

    Raises
    ------
    ConfigError
        One line naming the bad key.
    """
    text = spec.strip()
    kind, _, rest = text.partition(":")
    table: dict[str, Any] = {"kind": kind.strip()}
    if rest.strip():
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or not key:
                raise _fail(label, f"bad item {item.strip()!r} in {spec!r} (want key=value)")
            if key in table:
                raise _fail(label, f"key '{key}' given twice in {spec!r}")
            table[key] = _cli_value(value)
    if target is not None:
        if "target" in table and table["target"] != target:
            raise _fail(label, f"key 'target' = {table['target']!r} contradicts "
                               f"--target {target}")
        table["target"] = target
    return _validate(table, agents=agents, duration_s=duration_s, target_required=False,
                     label=label)


__all__ = ["AXES", "AXIS_FIELDS", "AXIS_INDEX", "KINDS", "AttackSpec", "Params", "attack_table",
           "parse_attack_cli", "parse_attack_table", "schedule_active", "schedule_next_change"]
