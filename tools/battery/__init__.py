"""Batteries of scenarios for ``mavguard sweep``: TOML definitions expanded into runs.

A battery (``tools/battery/quick.toml``, ``full.toml`` or any file) is a product of

* ``[[swarm]]`` tables — ``agents``, and ``graph`` (SPEC §4 strings) or ``edges``;
  ``formation`` defaults to ``"hexagon"`` for 6 agents and ``"circle"`` otherwise;
* ``[noise] levels = [[process_noise, sensor_noise_m], ...]`` and ``default = [p, s]``
  (the level the minimum magnitudes are stated for; SPEC §4 defaults are ``[0, 0]``);
* ``[free]`` (or several ``[[free]]``) — attack-free runs: ``duration_s``, ``seeds`` (per
  swarm and noise level), optional ``noise = "default" | "all"`` and ``swarms``;
* ``[[attack]]`` tables — one family each: ``label``, ``sweep`` (the key whose
  ``values`` are swept, e.g. ``"magnitude"``, ``"probability"``, ``"replay_lag_s"``),
  ``values``, ``targets`` (``"all"``: every agent, ``"rotate"``: one per value and seed,
  cycling, or a list of ids), ``seeds``, ``start_s``, ``duration_s``, ``signing``,
  optional ``noise = "default" | "all"`` (default ``"all"``) and ``swarms`` (indices
  into the ``[[swarm]]`` list), ``claim`` (the minimum value stated in docs/detection.md:
  at the default noise every value >= claim must be isolated in 100 % of the runs);
  every other key goes into the scenario's ``[[attack]]``
  table unchanged (``kind``, ``via``, ``axis``, ``keyed``, ``direction``, ...).

Every run is an ordinary scenario dict (validated by :func:`tools.scenario.scenario_from_dict`,
so a battery cannot say what a scenario file cannot) with its own seed.
Top-level keys: ``name``, ``rate_hz`` (50), ``seed`` (base seed, 1), ``initial_spread_m``
(3.0), ``radius_m`` (2.0), ``false_alarm_probability`` / ``persistence_ticks`` (optional
monitor settings, the same for every run: nothing is tuned per scenario), and the
conditions every run flies in (SPEC §6; emulator only): ``[environment]`` (the scenario
table: ``wind_accel``, ``gust_std``, ``gust_tau_s``) and ``[vehicle]`` (``max_accel``,
``true_alpha``, ``true_beta``). They are battery-wide, not per family, because ``mavguard
sweep`` pools the false alarms of a battery per noise level: a battery states one
environment (e.g. ``tools/battery/realism.toml``: wind and gusts).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.errors import ConfigError

BATTERY_DIR = Path(__file__).resolve().parent
FAMILY_KEYS = frozenset({"label", "sweep", "values", "targets", "seeds", "start_s", "duration_s",
                         "signing", "noise", "swarms", "claim"})
TOP_KEYS = frozenset({"name", "description", "rate_hz", "seed", "initial_spread_m", "radius_m",
                      "false_alarm_probability", "persistence_ticks", "swarm", "noise", "free",
                      "attack", "environment", "vehicle"})
VEHICLE_KEYS = frozenset({"max_accel", "true_alpha", "true_beta"})
"""``[vehicle]`` keys a battery may set (the noise comes from ``[noise]``, the model and the
gains are the scenario defaults)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a battery.

    Attributes
    ----------
    index : int  position in the battery (stable across runs of the same file).
    family : str  the attack family label, or ``"free"`` (attack-free).
    kind : str  attack kind or ``"free"``.
    sweep : str  the swept key (``""`` for free runs); ``value`` its value.
    swarm_label : str  e.g. ``"6/cycle"``. noise : (process_noise, sensor_noise_m).
    default_noise : bool  ``noise`` is the battery's default level.
    target : int  attacked sysid (0 for free runs). seed : int.
    scenario : Mapping  the scenario dict (SPEC §4 keys).
    """

    index: int
    family: str
    kind: str
    sweep: str
    value: float
    swarm_label: str
    noise: tuple[float, float]
    default_noise: bool
    target: int
    seed: int
    start_s: float
    duration_s: float
    signing: bool
    scenario: Mapping[str, Any] = field(hash=False, compare=False)

    @property
    def design_key(self) -> tuple[Any, ...]:
        """Runs with the same key share monitor designs (ordering for worker caches)."""
        return (self.swarm_label, self.noise)


@dataclass(frozen=True)
class Battery:
    name: str
    runs: tuple[RunSpec, ...]
    default_noise: tuple[float, float]
    source: Path | None = None
    claims: Mapping[str, float] = field(default_factory=dict)
    """family label -> claimed minimum value (``claim`` key)."""


def builtin_batteries() -> list[str]:
    return sorted(p.stem for p in BATTERY_DIR.glob("*.toml"))


def load_battery(name_or_path: str | Path) -> Battery:
    """A built-in battery name (``quick``, ``full``) or a TOML file; ConfigError if bad."""
    text = str(name_or_path)
    path = Path(text)
    if not (path.suffix == ".toml" or "/" in text):
        path = BATTERY_DIR / f"{text}.toml"
        if not path.is_file():
            known = ", ".join(builtin_batteries())
            raise ConfigError(f"unknown battery '{text}' (built-in: {known}; or give a .toml path)")
    if not path.is_file():
        raise ConfigError(f"battery file not found: {text}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: not valid TOML: {exc}") from None
    return expand(data, source=path)


def _swarm_label(table: Mapping[str, Any]) -> str:
    graph = table.get("graph", "edges" if "edges" in table else "cycle")
    return f"{table['agents']}/{graph}"


def _targets(spec: Any, agents: int, where: str) -> str | list[int]:
    if spec in ("all", "rotate"):
        return str(spec)
    if isinstance(spec, list) and spec and all(isinstance(t, int) for t in spec):
        return [t for t in spec if 1 <= t <= agents]
    raise ConfigError(f"{where}: targets must be 'all', 'rotate' or a list of ids, got {spec!r}")


def expand(data: Mapping[str, Any], source: Path | None = None) -> Battery:
    """Expand a parsed battery definition into its runs (see the module docstring)."""
    where = source.name if source is not None else "battery"
    for key in data:
        if key not in TOP_KEYS:
            raise ConfigError(f"{where}: unknown key {key!r}")
    rate = int(data.get("rate_hz", 50))
    base_seed = int(data.get("seed", 1))
    spread = float(data.get("initial_spread_m", 3.0))
    radius = float(data.get("radius_m", 2.0))
    monitor: dict[str, Any] = {"remove": False}
    for key in ("false_alarm_probability", "persistence_ticks"):
        if key in data:
            monitor[key] = data[key]
    environment = data.get("environment", {})
    vehicle_extra = data.get("vehicle", {})
    if not isinstance(environment, Mapping) or not isinstance(vehicle_extra, Mapping):
        raise ConfigError(f"{where}: environment and vehicle must be tables")
    for key in vehicle_extra:
        if key not in VEHICLE_KEYS:
            raise ConfigError(f"{where}: [vehicle] unknown key {key!r} (a battery sets "
                              f"{', '.join(sorted(VEHICLE_KEYS))})")
    swarms = list(data.get("swarm", []))
    if not swarms:
        raise ConfigError(f"{where}: at least one [[swarm]] is needed")
    noise_t = data.get("noise", {})
    levels = [tuple(float(v) for v in lv) for lv in noise_t.get("levels", [[0.0, 0.0]])]
    default = tuple(float(v) for v in noise_t.get("default", levels[0]))
    if len(default) != 2 or any(len(lv) != 2 for lv in levels):
        raise ConfigError(f"{where}: [noise] levels are [process_noise, sensor_noise_m] pairs")
    runs: list[RunSpec] = []
    claims: dict[str, float] = {}

    def scenario(sw: Mapping[str, Any], noise: Sequence[float], seed: int, duration: float,
                 signing: bool, attack: Mapping[str, Any] | None, label: str) -> dict[str, Any]:
        swarm = {k: v for k, v in sw.items()}
        swarm.setdefault("formation", "hexagon" if swarm["agents"] == 6 else "circle")
        swarm.setdefault("radius_m", radius)
        swarm.setdefault("initial_spread_m", spread)
        from tools.scenario import safe_name  # a label's '/', ':', ',' are not in a name

        out: dict[str, Any] = {
            "name": safe_name(label), "duration_s": duration, "rate_hz": rate, "seed": seed,
            "clock": "lockstep", "swarm": swarm,
            "vehicle": {"process_noise": noise[0], "sensor_noise_m": noise[1],
                        **vehicle_extra},
            "monitor": dict(monitor),
        }
        if environment:
            out["environment"] = dict(environment)
        if signing:
            out["signing"] = {"enabled": True}
        if attack is not None:
            out["attack"] = [dict(attack)]
        return out

    free_tables = data.get("free", [])
    if isinstance(free_tables, Mapping):
        free_tables = [free_tables]
    for b_idx, free in enumerate(free_tables):
        free_seeds = int(free.get("seeds", 0))
        free_duration = float(free.get("duration_s", 60.0))
        free_levels = [default] if free.get("noise", "all") == "default" else levels
        for s_idx in free.get("swarms", list(range(len(swarms)))):
            sw = swarms[s_idx]
            for noise in free_levels:
                for k in range(free_seeds):
                    seed = (base_seed + 7919 * s_idx + 104729 * k + 13 * levels.index(noise)
                            + 1_000_003 * b_idx)
                    label = f"free-{_swarm_label(sw)}-{k}"
                    runs.append(RunSpec(len(runs), "free", "free", "", 0.0, _swarm_label(sw),
                                        (noise[0], noise[1]), noise == default, 0, seed,
                                        free_duration, free_duration, False,
                                        scenario(sw, noise, seed, free_duration, False, None,
                                                 label)))
    for f_idx, fam in enumerate(data.get("attack", [])):
        label = str(fam.get("label", fam.get("kind", f"attack-{f_idx}")))
        fwhere = f"{where}: [[attack]] {label!r}"
        sweep = str(fam.get("sweep", "magnitude"))
        values = [float(v) for v in fam.get("values", [])]
        if not values:
            raise ConfigError(f"{fwhere}: values is missing")
        seeds = int(fam.get("seeds", 1))
        start = float(fam.get("start_s", 1.0))
        duration = float(fam.get("duration_s", 3.0))
        signing = bool(fam.get("signing", False))
        noise_sel = fam.get("noise", "all")
        fam_levels = [default] if noise_sel == "default" else levels
        idx = fam.get("swarms", list(range(len(swarms))))
        attack_base = {k: v for k, v in fam.items() if k not in FAMILY_KEYS}
        if "kind" not in attack_base:
            raise ConfigError(f"{fwhere}: kind is missing")
        kind = str(attack_base["kind"])
        if "claim" in fam:
            claims[label] = float(fam["claim"])
        counter = 0
        for s_idx in idx:
            sw = swarms[s_idx]
            n = int(sw["agents"])
            tspec = _targets(fam.get("targets", "rotate"), n, fwhere)
            for noise in fam_levels:
                for value in values:
                    for k in range(seeds):
                        if tspec == "all":
                            targets = list(range(1, n + 1))
                        elif tspec == "rotate":
                            targets = [counter % n + 1]
                        else:
                            targets = [int(t) for t in tspec]
                        counter += 1
                        for target in targets:
                            seed = (base_seed + 31 * f_idx + 7919 * s_idx + 104729 * k
                                    + 3 * target + 17 * values.index(value))
                            attack = dict(attack_base, target=target, start_s=start)
                            attack[sweep] = value
                            name = f"{label}-{_swarm_label(sw)}-{value:g}-t{target}"
                            runs.append(RunSpec(
                                len(runs), label, kind, sweep, value, _swarm_label(sw),
                                (noise[0], noise[1]), noise == default, target, seed, start,
                                duration, signing,
                                scenario(sw, noise, seed, duration, signing, attack, name)))
    _validate(runs, where)
    return Battery(str(data.get("name", where)), tuple(runs), (default[0], default[1]), source,
                   claims)


def _validate(runs: Sequence[RunSpec], where: str) -> None:
    """Every run must be a valid scenario (same checks as a scenario file)."""
    from tools.scenario import scenario_from_dict

    for run in runs:
        try:
            scenario_from_dict(run.scenario)
        except ConfigError as exc:
            raise ConfigError(f"{where}: run {run.index} ({run.scenario['name']}): {exc}") from None
