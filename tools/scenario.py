"""Scenario files: TOML per SPEC §4, loaded into frozen records.

``load_scenario(name_or_path)`` accepts a built-in name (``tools/scenarios/NAME.toml``,
shipped as package data) or a path to a TOML file. Every key is checked: an
unknown key or a bad value raises :class:`agents.errors.ConfigError` with one
line naming the file, the table and the key, e.g.
``scenario.toml: [swarm] unknown key 'agnets'``. Checks the agents would make at start-up
are made here too (``axis = "z"`` needs ``axes = 3``; every attack's stage is built once),
and ``name`` must be :data:`NAME_RULE` (it names the run id and ``runs/<name>-...``),
so ``mavguard check``, ``run`` and ``sweep`` refuse such a file before any process starts.

``[environment]`` (wind and gusts) and the emulator-only ``[vehicle]`` keys (``max_accel``,
``true_alpha``, ``true_beta``) land in :class:`agents.config.VehicleConfig` (its
``environment``), the record the emulator receives; the monitors keep their model.

The graph and formation strings are resolved here into explicit edges and
offsets (``SwarmConfig.edges`` / ``SwarmConfig.offsets``) so that every agent
process builds exactly the same swarm from the same file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.config import (
    DEFAULT_ORIGIN,
    EnvironmentConfig,
    MonitorConfig,
    SigningConfig,
    SwarmConfig,
    VehicleConfig,
)
from agents.errors import ConfigError
from attacks.spec import AttackSpec, attack_table, parse_attack_table
from bridge.faults import FaultSpec, parse_faults

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
CLOCKS = ("lockstep", "realtime")
TRANSPORTS = ("zenoh", "udp")
DEFAULT_LOCKSTEP_TIMEOUT_S = 2.0
NAME_MAX = 64
"""Longest scenario ``name``."""
NAME_RULE = (f"1 to {NAME_MAX} letters, digits, '-', '_' or '.', not starting with '-' or '.'")
"""What a scenario ``name`` may be, in the words of the error message."""
_NAME = re.compile(rf"[A-Za-z0-9_][A-Za-z0-9_.-]{{0,{NAME_MAX - 1}}}")
_NAME_BAD_RUN = re.compile(r"[^A-Za-z0-9_.-]+")

_TOP_KEYS = frozenset(
    {
        "name",
        "description",
        "duration_s",
        "rate_hz",
        "seed",
        "clock",
        "transport",
        "lockstep_timeout_s",
        "swarm",
        "vehicle",
        "monitor",
        "signing",
        "environment",
        "attack",
        "fault",
    }
)


@dataclass(frozen=True)
class Scenario:
    """One scenario, fully resolved (graph edges and formation offsets explicit)."""

    name: str
    duration_s: float
    rate_hz: int
    seed: int
    clock: str
    transport: str
    swarm: SwarmConfig
    vehicle: VehicleConfig
    monitor: MonitorConfig
    signing: SigningConfig
    attacks: tuple[AttackSpec, ...] = ()
    """Attacks in file order."""
    faults: tuple[FaultSpec, ...] = ()
    """Planned faults (``[[fault]]``, :mod:`bridge.faults`) in file order."""
    source: Path | None = None
    description: str = ""
    lockstep_timeout_s: float = DEFAULT_LOCKSTEP_TIMEOUT_S

    @property
    def ticks(self) -> int:
        """Number of control ticks in the run: ``round(duration_s * rate_hz)``."""
        return int(round(self.duration_s * self.rate_hz))

    @property
    def period_ns(self) -> int:
        """Tick period in integer nanoseconds: ``round(1e9 / rate_hz)``."""
        return int(round(1e9 / self.rate_hz))

    def toml(self) -> str:
        """TOML text that reads back as this scenario: what agent processes load and
        what a capture stores (replay rebuilds the scenario from it).

        The source file's own text (its comments kept) while it still describes this
        scenario; otherwise (built from a dict, changed with ``dataclasses.replace``,
        or the file edited since) the scenario written out in full by
        :func:`scenario_table`.
        """
        if self.source is not None:
            try:
                text = self.source.read_text()
                if scenario_from_dict(tomllib.loads(text), source=self.source) == self:
                    return text
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, ConfigError):
                pass
        return dump_toml(scenario_table(self))


def is_valid_name(name: str) -> bool:
    """True when ``name`` is a valid scenario name (:data:`NAME_RULE`).

    The name becomes part of a file name (the default output directory
    ``runs/<name>-<timestamp>``) and of the run id (``<name>-<hex>``: the agents'
    ``--run-id`` argument and the Zenoh key expressions, whose check accepts letters,
    digits, '_', '.' and '-'): so no path separator, no shell or key-expression
    characters (``* # ? $``), no leading '-' (an option to the agents) or '.' (``..``).
    """
    return _NAME.fullmatch(name) is not None


def safe_name(text: str) -> str:
    """``text`` made a valid scenario name: every run of other characters becomes '_',
    a leading '-' or '.' is dropped, the result cut to :data:`NAME_MAX` characters
    (``"scenario"`` if nothing is left). E.g. ``"bias-6/circulant:1,2-0.5-t2"`` ->
    ``"bias-6_circulant_1_2-0.5-t2"``."""
    out = _NAME_BAD_RUN.sub("_", text).lstrip("-.")[:NAME_MAX]
    return out if is_valid_name(out) else "scenario"


def builtin_names() -> list[str]:
    """Names of the built-in scenarios, sorted."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def resolve_path(name_or_path: str | Path) -> Path:
    """The file behind a built-in name or a path; ConfigError if there is none."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or path.exists() or "/" in text:
        if not path.is_file():
            raise ConfigError(f"scenario file not found: {text}")
        return path
    candidate = SCENARIO_DIR / f"{text}.toml"
    if not candidate.is_file():
        known = ", ".join(builtin_names()) or "none"
        raise ConfigError(f"unknown scenario '{text}' (built-in: {known}; or give a .toml path)")
    return candidate


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario from a built-in name or a TOML file.

    Raises
    ------
    ConfigError
        One line naming the file and the offending key.
    """
    path = resolve_path(name_or_path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    return scenario_from_dict(data, source=path)


def scenario_from_dict(data: Mapping[str, Any], source: Path | None = None) -> Scenario:
    """Build a :class:`Scenario` from parsed TOML (same checks as :func:`load_scenario`)."""
    where = source.name if source is not None else "scenario"
    top = _Table(where, "", data, _TOP_KEYS)
    if top.has("name"):
        name = top.string("name", "")
        if not is_valid_name(name):
            raise top.error("name", NAME_RULE, name)
    else:  # the file's name, made a valid name
        name = safe_name(source.stem) if source is not None else "scenario"
    duration_s = top.number("duration_s", 10.0, minimum=0.0, strict=True)
    rate_hz = top.integer("rate_hz", 50, minimum=1)
    seed = top.integer("seed", 0, minimum=0)
    clock = top.choice("clock", "lockstep", CLOCKS)
    transport = top.choice("transport", "zenoh", TRANSPORTS)
    timeout = top.number("lockstep_timeout_s", DEFAULT_LOCKSTEP_TIMEOUT_S, minimum=0.0, strict=True)
    description = top.string("description", "")

    swarm = _swarm(_Table(where, "swarm", top.table("swarm"), _SWARM_KEYS))
    environment = _environment(_Table(where, "environment", top.table("environment"),
                                      _ENVIRONMENT_KEYS))
    if environment.wind_accel[2] != 0.0 and swarm.axes < 3:
        raise ConfigError(f"{where}: [environment] wind_accel z = {environment.wind_accel[2]:g} "
                          f"needs a 3-D swarm ([swarm] axes = 3, got axes = {swarm.axes})")
    vehicle = _vehicle(_Table(where, "vehicle", top.table("vehicle"), _VEHICLE_KEYS),
                       environment)
    monitor = _monitor(_Table(where, "monitor", top.table("monitor"), _MONITOR_KEYS))
    signing = _signing(_Table(where, "signing", top.table("signing"), _SIGNING_KEYS), seed)
    attacks = _attacks(where, top.array_of_tables("attack"), swarm, duration_s, signing,
                       rate_hz)
    return Scenario(
        name=name,
        duration_s=duration_s,
        rate_hz=rate_hz,
        seed=seed,
        clock=clock,
        transport=transport,
        swarm=swarm,
        vehicle=vehicle,
        monitor=monitor,
        signing=signing,
        attacks=attacks,
        faults=parse_faults(where, top.array_of_tables("fault"), swarm.ids, duration_s,
                            rate_hz),
        source=source,
        description=description,
        lockstep_timeout_s=timeout,
    )


def overrides(
    scenario: Scenario, transport: str | None = None, clock: str | None = None
) -> Scenario:
    """The scenario with command-line overrides applied (None keeps the file's value)."""
    changes: dict[str, Any] = {}
    if transport is not None:
        if transport not in TRANSPORTS:
            raise ConfigError(f"--transport must be one of {', '.join(TRANSPORTS)}, "
                              f"got {transport!r}")
        changes["transport"] = transport
    if clock is not None:
        if clock not in CLOCKS:
            raise ConfigError(f"--clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        changes["clock"] = clock
    return dataclasses.replace(scenario, **changes) if changes else scenario


def scenario_table(scenario: Scenario) -> dict[str, Any]:
    """The parsed-TOML form of ``scenario`` (:func:`scenario_from_dict` reads it back
    as an equal scenario): every key explicit, the signing key as 64 hex characters,
    the graph and formation by name when the name still gives the same edges and
    offsets, else as explicit ``edges`` and ``offsets``."""
    from agents import formation
    from agents.graph import parse_graph

    sw = scenario.swarm
    swarm: dict[str, Any] = {"agents": sw.agents, "axes": sw.axes, "initial": sw.initial,
                             "initial_spread_m": sw.initial_spread_m, "radius_m": sw.radius_m,
                             "origin": list(sw.origin)}
    try:
        named_graph = tuple(parse_graph(sw.graph_name, sw.agents).edges) == sw.edges
    except ConfigError:
        named_graph = False
    if named_graph:
        swarm["graph"] = sw.graph_name
    else:
        swarm["edges"] = [list(e) for e in sw.edges]
    builders = {"hexagon": formation.hexagon, "circle": formation.circle, "line": formation.line}
    build = builders.get(sw.formation_name)
    try:
        named_formation = build is not None and tuple(
            tuple(float(v) for v in row) for row in build(sw.agents, sw.radius_m, sw.axes)
        ) == sw.offsets
    except (ConfigError, ValueError):
        named_formation = False
    if named_formation:
        swarm["formation"] = sw.formation_name
    else:
        swarm["offsets"] = [list(o) for o in sw.offsets]
    table: dict[str, Any] = {
        "name": scenario.name,
        "description": scenario.description,
        "duration_s": scenario.duration_s,
        "rate_hz": scenario.rate_hz,
        "seed": scenario.seed,
        "clock": scenario.clock,
        "transport": scenario.transport,
        "lockstep_timeout_s": scenario.lockstep_timeout_s,
        "swarm": swarm,
        # None: an emulator key left to the model's value (TOML has no null)
        "vehicle": {k: v for k, v in dataclasses.asdict(scenario.vehicle).items()
                    if k != "environment" and v is not None},
        # None: common_mode left to its default (on with a declared environment)
        "monitor": {k: v for k, v in dataclasses.asdict(scenario.monitor).items()
                    if v is not None},
        "signing": {"enabled": scenario.signing.enabled, "key": scenario.signing.key.hex(),
                    "link_id": scenario.signing.link_id},
    }
    if scenario.vehicle.environment != EnvironmentConfig():
        env = scenario.vehicle.environment
        table["environment"] = {"wind_accel": list(env.wind_accel), "gust_std": env.gust_std,
                                "gust_tau_s": env.gust_tau_s}
    if scenario.attacks:
        table["attack"] = [attack_table(a) for a in scenario.attacks]
    if scenario.faults:
        table["fault"] = [f.as_dict() for f in scenario.faults]
    return table


def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML text of ``data`` (what ``tomllib.loads`` reads back): scalars and arrays of
    scalars, nested tables and arrays of tables; a None value leaves its key out."""
    lines: list[str] = []
    _dump_table(data, [], lines)
    return "\n".join(lines).strip() + "\n"


def _dump_table(data: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    tables = {k: v for k, v in data.items() if isinstance(v, Mapping)}
    arrays = {k: v for k, v in data.items()
              if isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v)}
    for key, value in data.items():
        if value is not None and key not in tables and key not in arrays:
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in tables.items():
        lines += ["", f"[{'.'.join(_toml_key(k) for k in (*path, key))}]"]
        _dump_table(value, [*path, key], lines)
    for key, items in arrays.items():
        for item in items:
            lines += ["", f"[[{'.'.join(_toml_key(k) for k in (*path, key))}]]"]
            _dump_table(item, [*path, key], lines)


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_string(key)


def _toml_string(text: str) -> str:
    # a JSON string is a TOML basic string once DEL, which TOML wants escaped, is too
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back as the same float; inf, nan
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}: {value!r}")


# --------------------------------------------------------------------------- tables

_SWARM_KEYS = frozenset(
    {"agents", "graph", "edges", "formation", "offsets", "radius_m", "initial",
     "initial_spread_m", "axes", "origin"}
)
_VEHICLE_KEYS = frozenset(f.name for f in dataclasses.fields(VehicleConfig)) - {"environment"}
_ENVIRONMENT_KEYS = frozenset(f.name for f in dataclasses.fields(EnvironmentConfig))
_MONITOR_KEYS = frozenset(f.name for f in dataclasses.fields(MonitorConfig))
_SIGNING_KEYS = frozenset({"enabled", "key", "link_id"})


@dataclass
class _Table:
    """A TOML table with typed getters that name the key in their errors."""

    where: str
    name: str
    data: Mapping[str, Any]
    allowed: frozenset[str]
    _prefix: str = field(init=False)

    def __post_init__(self) -> None:
        self._prefix = f"{self.where}: [{self.name}] " if self.name else f"{self.where}: "
        if not isinstance(self.data, Mapping):
            raise ConfigError(f"{self._prefix.rstrip()} must be a table")
        for key in self.data:
            if key not in self.allowed:
                raise ConfigError(f"{self._prefix}unknown key {key!r}")

    def error(self, key: str, what: str, value: Any) -> ConfigError:
        return ConfigError(f"{self._prefix}{key} must be {what}, got {value!r}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str) -> Any:
        return self.data[key]

    def table(self, key: str) -> Mapping[str, Any]:
        value = self.data.get(key, {})
        if not isinstance(value, Mapping):
            raise self.error(key, "a table", value)
        return value

    def array_of_tables(self, key: str) -> list[Mapping[str, Any]]:
        value = self.data.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise ConfigError(f"{self._prefix}{key} must be written as [[{key}]] tables")
        return value

    def string(self, key: str, default: str) -> str:
        value = self.data.get(key, default)
        if not isinstance(value, str):
            raise self.error(key, "a string", value)
        return value

    def choice(self, key: str, default: str, options: tuple[str, ...]) -> str:
        value = self.data.get(key, default)
        if value not in options:
            raise self.error(key, "one of " + ", ".join(repr(o) for o in options), value)
        return str(value)

    def boolean(self, key: str, default: bool) -> bool:
        value = self.data.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, "true or false", value)
        return value

    def integer(self, key: str, default: int, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, "an integer", value)
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            lo = "" if minimum is None else f">= {minimum}"
            hi = "" if maximum is None else f"<= {maximum}"
            raise self.error(key, "an integer " + " and ".join(s for s in (lo, hi) if s), value)
        return value

    def number(self, key: str, default: float, minimum: float | None = None,
               strict: bool = False) -> float:
        value = self.data.get(key, default)
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value)):
            raise self.error(key, "a number", value)
        if minimum is not None and (value <= minimum if strict else value < minimum):
            raise self.error(key, f"a number {'>' if strict else '>='} {minimum:g}", value)
        return float(value)


def _swarm(t: _Table) -> SwarmConfig:
    agents = t.integer("agents", 6, minimum=2, maximum=250)
    axes = t.integer("axes", 2, minimum=2, maximum=3)
    radius = t.number("radius_m", 2.0, minimum=0.0, strict=True)
    initial = t.choice("initial", "random", ("random", "formation"))
    spread = t.number("initial_spread_m", 3.0, minimum=0.0)

    if t.has("edges") and t.has("graph"):
        raise ConfigError(f"{t._prefix}give either graph or edges, not both")
    if t.has("edges"):
        graph_name = "edges"
        edges = _edges(t, agents)
    else:
        graph_name = t.string("graph", "cycle")
        edges = _graph_edges(t, graph_name, agents)

    if t.has("offsets") and t.has("formation"):
        raise ConfigError(f"{t._prefix}give either formation or offsets, not both")
    if t.has("offsets"):
        formation_name = "offsets"
        offsets = _explicit_offsets(t, agents, axes)
    else:
        formation_name = t.string("formation", "hexagon")
        offsets = _named_offsets(t, formation_name, agents, axes, radius)

    return SwarmConfig(
        agents=agents,
        edges=edges,
        graph_name=graph_name,
        offsets=offsets,
        formation_name=formation_name,
        radius_m=radius,
        initial=initial,
        initial_spread_m=spread,
        axes=axes,
        origin=_origin(t),
    )


def _origin(t: _Table) -> tuple[float, float, float]:
    """``[swarm] origin = [lat_deg, lon_deg, alt_m]`` (default ``DEFAULT_ORIGIN``)."""
    if not t.has("origin"):
        return DEFAULT_ORIGIN
    value = t.raw("origin")
    what = "[lat_deg, lon_deg, alt_m] with -90 <= lat <= 90 and -180 <= lon <= 180"
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       and math.isfinite(v) for v in value)):
        raise t.error("origin", what, value)
    lat, lon, alt = (float(v) for v in value)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise t.error("origin", what, value)
    return lat, lon, alt


def _normal_edges(pairs: list[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    return tuple(sorted({(min(a, b), max(a, b)) for a, b in pairs}))


def _graph_edges(t: _Table, spec: str, n: int) -> tuple[tuple[int, int], ...]:
    from agents.graph import parse_graph

    try:
        return tuple(parse_graph(spec, n).edges)
    except ConfigError as exc:
        raise ConfigError(f"{t._prefix}graph: {exc} (one of 'cycle', 'complete', 'path', "
                          f"'circulant:S1,S2,...', or give edges)") from None


def _edges(t: _Table, n: int) -> tuple[tuple[int, int], ...]:
    value = t.raw("edges")
    ok = isinstance(value, list) and value and all(
        isinstance(e, list) and len(e) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= n for v in e)
        and e[0] != e[1]
        for e in value
    )
    if not ok:
        raise t.error("edges", f"a list of [a, b] pairs of distinct ids in 1..{n}", value)
    return _normal_edges([(e[0], e[1]) for e in value])


def _named_offsets(t: _Table, name: str, n: int, axes: int,
                   radius: float) -> tuple[tuple[float, ...], ...]:
    from agents import formation

    builders = {"hexagon": formation.hexagon, "circle": formation.circle, "line": formation.line}
    if name not in builders:
        raise t.error("formation", "'hexagon', 'circle', 'line' (or give offsets)", name)
    if name == "hexagon" and n != 6:
        raise t.error("formation", "'circle' or 'line' for a swarm that is not 6 agents "
                      "('hexagon' needs agents = 6)", name)
    return tuple(tuple(float(v) for v in row) for row in builders[name](n, radius, axes))


def _explicit_offsets(t: _Table, n: int, axes: int) -> tuple[tuple[float, ...], ...]:
    value = t.raw("offsets")
    ok = isinstance(value, list) and len(value) == n and all(
        isinstance(o, list) and len(o) in (2, axes)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in o)
        for o in value
    )
    if not ok:
        raise t.error("offsets", f"{n} lists of {axes} numbers (one per agent)", value)
    return tuple(tuple(float(v) for v in o) + (0.0,) * (axes - len(o)) for o in value)


def _vehicle(t: _Table, environment: EnvironmentConfig) -> VehicleConfig:
    base = VehicleConfig()

    def optional(key: str, minimum: float | None = None, strict: bool = False) -> float | None:
        return t.number(key, 0.0, minimum=minimum, strict=strict) if t.has(key) else None

    return VehicleConfig(
        alpha=t.number("alpha", base.alpha),
        beta=t.number("beta", base.beta),
        k_pos=t.number("k_pos", base.k_pos),
        k_vel=t.number("k_vel", base.k_vel),
        process_noise=t.number("process_noise", base.process_noise, minimum=0.0),
        sensor_noise_m=t.number("sensor_noise_m", base.sensor_noise_m, minimum=0.0),
        max_accel=optional("max_accel", minimum=0.0, strict=True),
        true_alpha=optional("true_alpha"),
        true_beta=optional("true_beta"),
        environment=environment,
    )


def _environment(t: _Table) -> EnvironmentConfig:
    """``[environment]``: wind and gusts on the emulators (SPEC §6; the monitors keep their
    model)."""
    base = EnvironmentConfig()
    wind = t.data.get("wind_accel", list(base.wind_accel))
    ok = (isinstance(wind, list) and len(wind) in (2, 3)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                  for v in wind))
    if not ok:
        raise t.error("wind_accel", "a list [x, y] or [x, y, z] of numbers (m/s^2)", wind)
    return EnvironmentConfig(
        wind_accel=(float(wind[0]), float(wind[1]), float(wind[2]) if len(wind) == 3 else 0.0),
        gust_std=t.number("gust_std", base.gust_std, minimum=0.0),
        gust_tau_s=t.number("gust_tau_s", base.gust_tau_s, minimum=0.0, strict=True),
    )


def _monitor(t: _Table) -> MonitorConfig:
    base = MonitorConfig()
    p = t.number("false_alarm_probability", base.false_alarm_probability, minimum=0.0, strict=True)
    if p >= 1.0:
        raise t.error("false_alarm_probability", "a probability in (0, 1)", p)
    return MonitorConfig(
        enabled=t.boolean("enabled", base.enabled),
        remove=t.boolean("remove", base.remove),
        quorum=t.integer("quorum", base.quorum, minimum=1),
        false_alarm_probability=p,
        persistence_ticks=t.integer("persistence_ticks", base.persistence_ticks, minimum=1),
        missing_timeout_s=t.number("missing_timeout_s", base.missing_timeout_s, minimum=0.0,
                                   strict=True),
        sequential=t.boolean("sequential", base.sequential),
        false_alarms_per_hour=t.number("false_alarms_per_hour", base.false_alarms_per_hour,
                                       minimum=0.0, strict=True),
        sequential_shift=t.number("sequential_shift", base.sequential_shift, minimum=0.0,
                                  strict=True),
        sequential_window_s=t.number("sequential_window_s", base.sequential_window_s,
                                     minimum=0.0, strict=True),
        sequential_variance_ratio=t.number("sequential_variance_ratio",
                                           base.sequential_variance_ratio, minimum=1.0,
                                           strict=True),
        # None (the default: on with a declared environment) has no TOML form
        common_mode=t.boolean("common_mode", False) if t.has("common_mode") else None,
    )


def signing_key(text: str | None, seed: int) -> bytes:
    """32-byte signing key: 64 hex chars as bytes, else SHA-256 of the passphrase.

    Without a key the default is derived from the scenario seed (documented,
    reproducible; not a secret).
    """
    if text is None:
        return hashlib.sha256(f"mavguard-default-key-seed-{seed}".encode()).digest()
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode()).digest()


def _signing(t: _Table, seed: int) -> SigningConfig:
    enabled = t.boolean("enabled", False)
    key_text = t.string("key", "") if t.has("key") else None
    if key_text == "":
        raise t.error("key", "64 hex characters or a non-empty passphrase", key_text)
    link_id = t.integer("link_id", 0, minimum=0, maximum=255)
    return SigningConfig(enabled=enabled, key=signing_key(key_text, seed), link_id=link_id)


def _attacks(where: str, tables: list[Mapping[str, Any]], swarm: SwarmConfig,
             duration_s: float, signing: SigningConfig,
             rate_hz: int) -> tuple[AttackSpec, ...]:
    return tuple(
        _attack(where, index, table, swarm, duration_s, signing, rate_hz)
        for index, table in enumerate(tables, start=1)
    )


def _attack(where: str, index: int, table: Mapping[str, Any], swarm: SwarmConfig,
            duration_s: float, signing: SigningConfig, rate_hz: int) -> AttackSpec:
    label = f"[[attack]] #{index}"
    try:
        spec = parse_attack_table(table, agents=swarm.ids, duration_s=duration_s, label=label)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    label = f"{where}: {label} '{spec.kind}'"
    if spec.axis == "z" and swarm.axes < 3:
        # the node attack's emulator form refuses it in the agent; every other kind
        # would alter a field a 2-D swarm never reads
        raise ConfigError(f"{label}: key 'axis' = \"z\" needs a 3-D swarm "
                          f"([swarm] axes = 3, got axes = {swarm.axes})")
    _agent_checks(label, spec, swarm, signing, rate_hz)
    return spec


def _agent_checks(label: str, spec: AttackSpec, swarm: SwarmConfig, signing: SigningConfig,
                  rate_hz: int) -> None:
    """What the agents do with ``spec`` at start-up, done once here, so that a spec they
    would refuse fails at load time (before any process starts), not in an agent's log:
    the node attack's disturbance (emulator form), else the frame stage."""
    from attacks.node import disturbance_for
    from attacks.registry import build_stage, is_frame_attack

    try:
        if is_frame_attack(spec):
            build_stage(spec, signing=signing, rate_hz=rate_hz, seed=0)
        else:
            disturbance_for(spec, spec.start_ns, swarm.axes)
    except ConfigError as exc:
        raise ConfigError(f"{label}: {exc}") from None
