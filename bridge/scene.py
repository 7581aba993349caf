"""The swarm as Foxglove draws it: ``foxglove.SceneUpdate``, ``foxglove.Log`` and
``foxglove.LocationFix`` messages as JSON, built from what the agents say.

Pure (no socket, no clock, no ``foxglove`` import): :class:`SceneTracker` takes the
swarm's events with their times (positions, residuals, decisions, alarms, removals,
attack truth, STATUSTEXT) and gives back ``(topic, log_time_ns, body)`` messages whose
bodies follow Foxglove's well-known schemas (JSON encoding, schema names
``foxglove.SceneUpdate`` / ``foxglove.Log`` / ``foxglove.LocationFix``, JSON Schemas in
:data:`FOXGLOVE_SCHEMAS`). Two feeds drive it: :class:`FrameFeed` (MAVLink 2 frames as
they travel on the mesh: ``mavguard run --foxglove``, ``mavguard replay --foxglove``) and
:mod:`bridge.scene_capture` (a capture's JSON records, to write the same channels into
``capture.mcap``). The live server is ``tools.foxglove_live``.

Topics::

    /swarm/scene         foxglove.SceneUpdate   vehicles, links, formation targets, attacks
    /swarm/log           foxglove.Log           decisions, alarms, removals, attacks, STATUSTEXT
    /uav/{id}/location   foxglove.LocationFix   the vehicle on the Map panel

The scene frame is ``swarm``, east-north-up with its origin at the scenario's local
origin (MAVLink ``LOCAL_POSITION_NED`` x north, y east, z down: scene x = east,
y = north, z = up). Geodetic positions are a flat-earth projection from the origin
``(lat_deg, lon_deg, alt_m)`` (:func:`local_to_geodetic`). Colours: a vehicle is blue,
orange while a neighbour names it (a *suspect*: isolated, accused), grey once removed; a
vehicle under an active attack carries a red label with the attack's kind. Scene and
location messages are sent at most every :data:`SCENE_PERIOD_NS` of message time.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from agents import config
from bridge.telemetry import GeoPoint, ned_to_geodetic

__all__ = [
    "DEFAULT_ORIGIN",
    "FOXGLOVE_SCHEMAS",
    "LOG_TOPIC",
    "SCENE_FRAME",
    "SCENE_PERIOD_NS",
    "SCENE_TOPIC",
    "FrameFeed",
    "SceneConfig",
    "SceneTracker",
    "attacks_of",
    "local_to_geodetic",
    "location_topic",
    "ned_to_scene",
]

SCENE_TOPIC = "/swarm/scene"
LOG_TOPIC = "/swarm/log"
SCENE_FRAME = "swarm"
SCENE_PERIOD_NS = 100_000_000
"""Scene and location messages at most every 0.1 s of message time (10 Hz)."""
DEFAULT_ORIGIN = config.DEFAULT_ORIGIN
"""``(lat_deg, lon_deg, alt_m)`` when the scenario gives no ``[swarm] origin``
(:data:`agents.config.DEFAULT_ORIGIN`, the ArduPilot SITL home)."""

# foxglove.Log levels
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5
# foxglove.LinePrimitive types
LINE_LIST = 2
# foxglove.LocationFix position_covariance_type
COVARIANCE_UNKNOWN = 0

Colour = tuple[float, float, float, float]
VEHICLE_COLOUR: Colour = (0.2, 0.5, 1.0, 1.0)
SUSPECT_COLOUR: Colour = (1.0, 0.55, 0.0, 1.0)
REMOVED_COLOUR: Colour = (0.5, 0.5, 0.5, 0.35)
ATTACK_COLOUR: Colour = (1.0, 0.1, 0.1, 1.0)
LINK_COLOUR: Colour = (0.6, 0.8, 1.0, 0.8)
TARGET_COLOUR: Colour = (0.3, 1.0, 0.4, 0.6)
LABEL_COLOUR: Colour = (1.0, 1.0, 1.0, 1.0)
VEHICLE_SIZE_M = 0.4
TARGET_SIZE_M = 0.25
LINK_THICKNESS_PX = 2.0


def location_topic(agent_id: int) -> str:
    """``/uav/{agent_id}/location`` (foxglove.LocationFix)."""
    return f"/uav/{int(agent_id)}/location"


# --------------------------------------------------------------------------- schemas


def _obj(props: Mapping[str, Any], title: str | None = None) -> dict[str, Any]:
    body: dict[str, Any] = {"type": "object", "properties": dict(props)}
    if title is not None:
        body = {"title": title, "$schema": "https://json-schema.org/draft/2020-12/schema", **body}
    return body


_NUM = {"type": "number"}
_TIME = _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer"}})
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_POSE = _obj({"position": _VEC3, "orientation": _obj({"x": _NUM, "y": _NUM, "z": _NUM,
                                                      "w": _NUM})})
_SPHERE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_LINE = _obj({"type": {"type": "integer"}, "pose": _POSE, "thickness": _NUM,
              "scale_invariant": {"type": "boolean"},
              "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
              "colors": {"type": "array", "items": _COLOR},
              "indices": {"type": "array", "items": {"type": "integer"}}})
_TEXT = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
              "scale_invariant": {"type": "boolean"}, "color": _COLOR,
              "text": {"type": "string"}})
_ARRAY = {"type": "array"}
_ENTITY = _obj({
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": _TIME, "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": _obj({"key": {"type": "string"},
                                                  "value": {"type": "string"}})},
    "arrows": _ARRAY, "cubes": _ARRAY, "spheres": {"type": "array", "items": _SPHERE},
    "cylinders": _ARRAY, "lines": {"type": "array", "items": _LINE}, "triangles": _ARRAY,
    "texts": {"type": "array", "items": _TEXT}, "models": _ARRAY,
})

FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.SceneUpdate": _obj({
        "deletions": {"type": "array", "items": _obj({
            "timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}})},
        "entities": {"type": "array", "items": _ENTITY},
    }, "foxglove.SceneUpdate"),
    "foxglove.Log": _obj({
        "timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
    }, "foxglove.Log"),
    "foxglove.LocationFix": _obj({
        "timestamp": _TIME, "frame_id": {"type": "string"}, "latitude": _NUM,
        "longitude": _NUM, "altitude": _NUM,
        "position_covariance": {"type": "array", "items": _NUM, "minItems": 9, "maxItems": 9},
        "position_covariance_type": {"type": "integer", "minimum": 0, "maximum": 3},
        "color": _COLOR,
    }, "foxglove.LocationFix"),
}
"""JSON Schemas of the three well-known Foxglove types, by schema name (the fields
mavguard fills; Foxglove picks its panels by the schema name)."""


# --------------------------------------------------------------------------- primitives


def _time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _colour(c: Colour) -> dict[str, float]:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _pose(p: Sequence[float]) -> dict[str, Any]:
    return {"position": {"x": p[0], "y": p[1], "z": p[2]},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _sphere(p: Sequence[float], size: float, colour: Colour) -> dict[str, Any]:
    return {"pose": _pose(p), "size": {"x": size, "y": size, "z": size},
            "color": _colour(colour)}


def _text(p: Sequence[float], text: str, colour: Colour, size: float = 14.0) -> dict[str, Any]:
    return {"pose": _pose(p), "billboard": True, "font_size": size, "scale_invariant": True,
            "color": _colour(colour), "text": text}


def _entity(t_ns: int, entity_id: str, **primitives: list[Any]) -> dict[str, Any]:
    body: dict[str, Any] = {
        "timestamp": _time(t_ns), "frame_id": SCENE_FRAME, "id": entity_id,
        "lifetime": _time(0), "frame_locked": False, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
        "triangles": [], "texts": [], "models": [],
    }
    body.update(primitives)
    return body


def _num(x: float) -> str:
    """``x`` as :func:`json.dumps` writes a float (``repr``; NaN and infinities as the
    encoder's defaults)."""
    if x != x:
        return "NaN"
    if x in (_INF, -_INF):
        return "Infinity" if x > 0 else "-Infinity"
    return float.__repr__(x)


_INF = float("inf")


def _compact(body: Any) -> str:
    return json.dumps(body, separators=(",", ":"))


_ORIENTATION_JSON = _compact({"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0})


def _vec3_json(p: Sequence[float]) -> str:
    """``{"x": p[0], "y": p[1], "z": p[2]}`` as compact JSON."""
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
        return f'{{"x":{x!r},"y":{y!r},"z":{z!r}}}'  # a finite float's repr is json's text
    return f'{{"x":{_num(x)},"y":{_num(y)},"z":{_num(z)}}}'


def _pose_json(p: Sequence[float]) -> str:
    return '{"position":' + _vec3_json(p) + ',"orientation":' + _ORIENTATION_JSON + "}"


@functools.lru_cache(maxsize=64)
def _sphere_tail(size: float, colour: Colour) -> str:
    return _compact({"size": {"x": size, "y": size, "z": size}, "color": _colour(colour)})[1:]


@functools.lru_cache(maxsize=1024)
def _text_tail(size: float, colour: Colour, text: str) -> str:
    return _compact({"billboard": True, "font_size": size, "scale_invariant": True,
                     "color": _colour(colour), "text": text})[1:]


def _sphere_json(p: Sequence[float], size: float, colour: Colour) -> str:
    """:func:`_sphere` as compact JSON (the same text)."""
    return '{"pose":' + _pose_json(p) + "," + _sphere_tail(size, colour)


def _text_json(p: Sequence[float], text: str, colour: Colour, size: float = 14.0) -> str:
    """:func:`_text` as compact JSON (the same text)."""
    return '{"pose":' + _pose_json(p) + "," + _text_tail(size, colour, text)


@functools.lru_cache(maxsize=4096)
def _entity_head(entity_id: str) -> str:
    return (f',"frame_id":{_compact(SCENE_FRAME)},"id":{_compact(entity_id)},'
            '"lifetime":{"sec":0,"nsec":0},"frame_locked":false')


def _entity_json(stamp: str, entity_id: str, **primitives: str) -> str:
    """:func:`_entity` as compact JSON (``stamp``: its timestamp's), each primitive list
    given as its JSON text."""
    get = primitives.get
    return ('{"timestamp":' + stamp + _entity_head(entity_id) + "".join(
        [f',"{key}":{get(key, "[]")}' for key in _PRIMITIVES]) + "}")


_PRIMITIVES = ("metadata", "arrows", "cubes", "spheres", "cylinders", "lines", "triangles",
               "texts", "models")
"""The list fields of an entity, in :func:`_entity`'s order."""

_LOCATION_TAIL = (f'"position_covariance":{_compact([0.0] * 9)},'
                  f'"position_covariance_type":{COVARIANCE_UNKNOWN},"color":')


def ned_to_scene(p_ned: Sequence[float]) -> tuple[float, float, float]:
    """Scene (east, north, up) of a local NED position ``(x north, y east, z down)``."""
    return (float(p_ned[1]), float(p_ned[0]), 0.0 - float(p_ned[2]))


def local_to_geodetic(
    p_ned: Sequence[float], origin: Sequence[float]
) -> tuple[float, float, float]:
    """``(lat_deg, lon_deg, alt_m)`` of a local NED position (m) about ``origin``
    ``(lat_deg, lon_deg, alt_m)``: the ground station's projection
    (:func:`bridge.telemetry.ned_to_geodetic`, WGS-84 tangent plane), so the Map panel and
    a ground station put a vehicle at the same point."""
    lat0, lon0, alt0 = (float(v) for v in origin)
    north, east, down = (float(v) for v in p_ned)
    point = ned_to_geodetic(GeoPoint(lat0, lon0, alt0), north, east, down)
    return point.lat_deg, point.lon_deg, point.alt_m


# --------------------------------------------------------------------------- tracker


@dataclass(frozen=True)
class SceneConfig:
    """What the scene knows of the swarm before it flies.

    Parameters
    ----------
    ids : the agents' sysids.
    edges : the communication graph (pairs of sysids).
    offsets : formation offset per agent, ``(len(ids), axes)`` in local NED x, y(, z).
    origin : ``(lat_deg, lon_deg, alt_m)`` of the local origin.
    rate_hz : the control rate (a state frame's ``time_boot_ms`` -> scenario time).
    attacks : ``(kind, target, start_s, stop_s or None)`` per scheduled attack (a frame
        feed shows them from the schedule; a capture has its own attack truth).
    """

    ids: tuple[int, ...]
    edges: tuple[tuple[int, int], ...] = ()
    offsets: tuple[tuple[float, ...], ...] = ()
    origin: tuple[float, float, float] = DEFAULT_ORIGIN
    rate_hz: float = 50.0
    attacks: tuple[tuple[str, int, float, float | None], ...] = ()


def _pad3(values: Sequence[float]) -> tuple[float, float, float]:
    v = [float(x) for x in values][:3]
    v += [0.0] * (3 - len(v))
    return (v[0], v[1], v[2])


@dataclass
class SceneTracker:
    """The swarm's picture, updated by events, emitting Foxglove messages.

    Every ``on_*`` method returns the messages the event produces at once (logs); call
    :meth:`tick` with the current message time for the periodic scene and location
    messages. Messages are ``(topic, log_time_ns, body)``.
    """

    config: SceneConfig
    positions: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    suspects: dict[int, set[int]] = field(default_factory=dict)
    """suspect -> observers naming it."""
    removed: set[int] = field(default_factory=set)
    attacks: dict[tuple[str, int], bool] = field(default_factory=dict)
    """(kind, target) -> active (target 0: every sender)."""
    _next_ns: int = -1

    # -- events
    def on_position(self, agent: int, p_ned: Sequence[float]) -> None:
        """The position of ``agent`` (local NED, m)."""
        self.positions[int(agent)] = _pad3(p_ned)

    def on_decision(self, t_ns: int, observer: int, suspect: int,
                    cls: str) -> list[tuple[str, int, dict[str, Any]]]:
        """``observer`` isolated ``suspect`` (class ``cls``)."""
        named = self.suspects.setdefault(int(suspect), set())
        if int(observer) in named:
            return []
        named.add(int(observer))
        return [self._log(t_ns, LOG_WARNING, f"UAV-{observer}",
                          f"UAV-{observer} isolated UAV-{suspect} ({cls} attack)")]

    def on_alarm(self, t_ns: int, observer: int,
                 kind: str) -> list[tuple[str, int, dict[str, Any]]]:
        """``observer`` detected an attack it could not isolate (``kind``)."""
        return [self._log(t_ns, LOG_WARNING, f"UAV-{observer}",
                          f"UAV-{observer} alarm: attack detected, not isolated ({kind})")]

    def on_removed(self, t_ns: int, observer: int,
                   node: int) -> list[tuple[str, int, dict[str, Any]]]:
        """``observer`` removed ``node`` from its graph (logged once per node)."""
        if int(node) in self.removed:
            return []
        self.removed.add(int(node))
        return [self._log(t_ns, LOG_ERROR, f"UAV-{observer}",
                          f"UAV-{node} removed from the formation (first by UAV-{observer})")]

    def on_attack(self, t_ns: int, kind: str, target: int,
                  active: bool) -> list[tuple[str, int, dict[str, Any]]]:
        """Attack truth: ``kind`` on ``target`` (0: every sender) started or stopped."""
        key = (str(kind), int(target))
        if self.attacks.get(key, False) == bool(active):
            return []
        self.attacks[key] = bool(active)
        whom = f"UAV-{target}" if target else "every sender"
        verb = "started" if active else "stopped"
        return [self._log(t_ns, LOG_ERROR if active else LOG_INFO, "attack",
                          f"attack {kind} on {whom} {verb}")]

    def on_statustext(self, t_ns: int, sender: int, severity: int,
                      text: str) -> list[tuple[str, int, dict[str, Any]]]:
        """A STATUSTEXT of ``sender`` (MAV_SEVERITY 0..7)."""
        level = (LOG_FATAL if severity <= 1 else LOG_ERROR if severity <= 3
                 else LOG_WARNING if severity == 4 else LOG_INFO if severity <= 6 else LOG_DEBUG)
        return [self._log(t_ns, level, f"UAV-{sender}", text)]

    def _log(self, t_ns: int, level: int, name: str, text: str) -> tuple[str, int, dict[str, Any]]:
        return (LOG_TOPIC, int(t_ns), {"timestamp": _time(t_ns), "level": level,
                                       "message": text, "name": name, "file": "", "line": 0})

    # -- periodic
    def due(self, t_ns: int) -> bool:
        """Whether :meth:`tick` at ``t_ns`` would emit, given some position."""
        return t_ns >= self._next_ns

    def tick(self, t_ns: int, encoded: bool = False) -> list[tuple[str, int, Any]]:
        """The scene and locations at ``t_ns`` when :data:`SCENE_PERIOD_NS` has passed
        since the last ones (and some position is known), else nothing; ``encoded``:
        their bodies as compact JSON bytes (``json.dumps(body, separators=(",", ":"))``
        of the same bodies, byte for byte, built without the dicts)."""
        if t_ns < self._next_ns or not self.positions:
            return []
        self._next_ns = int(t_ns) + SCENE_PERIOD_NS
        if encoded:
            return self._tick_encoded(int(t_ns))
        out: list[tuple[str, int, Any]] = [(SCENE_TOPIC, int(t_ns), self.scene_update(t_ns))]
        origin = self.config.origin
        for agent in sorted(self.positions):
            lat, lon, alt = local_to_geodetic(self.positions[agent], origin)
            colour = self._colour(agent)
            out.append((location_topic(agent), int(t_ns), {
                "timestamp": _time(t_ns), "frame_id": f"uav-{agent}", "latitude": lat,
                "longitude": lon, "altitude": alt, "position_covariance": [0.0] * 9,
                "position_covariance_type": COVARIANCE_UNKNOWN, "color": _colour(colour),
            }))
        return out

    def _tick_encoded(self, t_ns: int) -> list[tuple[str, int, Any]]:
        out: list[tuple[str, int, Any]] = [
            (SCENE_TOPIC, t_ns, self.scene_update_json(t_ns).encode())]
        origin = self.config.origin
        stamp = _compact(_time(t_ns))
        for agent in sorted(self.positions):
            lat, lon, alt = local_to_geodetic(self.positions[agent], origin)
            body = (f'{{"timestamp":{stamp},"frame_id":"uav-{agent}","latitude":{_num(lat)},'
                    f'"longitude":{_num(lon)},"altitude":{_num(alt)},{_LOCATION_TAIL}'
                    f'{_compact(_colour(self._colour(agent)))}}}')
            out.append((location_topic(agent), t_ns, body.encode()))
        return out

    def _colour(self, agent: int) -> Colour:
        if agent in self.removed:
            return REMOVED_COLOUR
        if self.suspects.get(agent):
            return SUSPECT_COLOUR
        return VEHICLE_COLOUR

    def _attacks_on(self, agent: int) -> list[str]:
        return sorted(k for (k, target), on in self.attacks.items()
                      if on and target in (agent, 0))

    def targets(self) -> dict[int, tuple[float, float, float]]:
        """Formation target (local NED) of each agent still flying: its offset plus the
        mean offset of the flying agents (SPEC §5's p-bar)."""
        cfg = self.config
        offsets = {i: _pad3(o) for i, o in zip(cfg.ids, cfg.offsets, strict=False)}
        flying = [i for i in self.positions if i not in self.removed and i in offsets]
        if not flying:
            return {}
        mean = [sum(self.positions[i][a] - offsets[i][a] for i in flying) / len(flying)
                for a in range(3)]
        return {i: (offsets[i][0] + mean[0], offsets[i][1] + mean[1], offsets[i][2] + mean[2])
                for i in flying}

    def scene_update(self, t_ns: int) -> dict[str, Any]:
        """The whole scene as one ``foxglove.SceneUpdate`` body."""
        entities = []
        for agent in sorted(self.positions):
            p = ned_to_scene(self.positions[agent])
            label = f"UAV-{agent}" + (" removed" if agent in self.removed else
                                      " suspect" if self.suspects.get(agent) else "")
            texts = [_text((p[0], p[1], p[2] + 0.5), label, LABEL_COLOUR)]
            attacks = self._attacks_on(agent)
            if attacks:
                texts.append(_text((p[0], p[1], p[2] + 0.9), "attack: " + ", ".join(attacks),
                                   ATTACK_COLOUR, 16.0))
            entities.append(_entity(
                t_ns, f"uav-{agent}",
                spheres=[_sphere(p, VEHICLE_SIZE_M, self._colour(agent))], texts=texts,
                metadata=[{"key": "sysid", "value": str(agent)}]))
        points = []
        for a, b in self.config.edges:
            if a in self.positions and b in self.positions and not {a, b} & self.removed:
                points += [ned_to_scene(self.positions[a]), ned_to_scene(self.positions[b])]
        entities.append(_entity(t_ns, "links", lines=[{
            "type": LINE_LIST, "pose": _pose((0.0, 0.0, 0.0)), "thickness": LINK_THICKNESS_PX,
            "scale_invariant": True, "points": [{"x": x, "y": y, "z": z} for x, y, z in points],
            "color": _colour(LINK_COLOUR), "colors": [], "indices": []}]))
        entities.append(_entity(t_ns, "targets", spheres=[
            _sphere(ned_to_scene(p), TARGET_SIZE_M, TARGET_COLOUR)
            for _, p in sorted(self.targets().items())]))
        return {"deletions": [], "entities": entities}

    def scene_update_json(self, t_ns: int) -> str:
        """:meth:`scene_update` as compact JSON, the same text, built without the dicts
        (a 100-agent scene is ~100 kB: its dicts and their encoding cost ~10 ms)."""
        stamp = _compact(_time(t_ns))
        entities = []
        for agent in sorted(self.positions):
            p = ned_to_scene(self.positions[agent])
            label = f"UAV-{agent}" + (" removed" if agent in self.removed else
                                      " suspect" if self.suspects.get(agent) else "")
            texts = _text_json((p[0], p[1], p[2] + 0.5), label, LABEL_COLOUR)
            attacks = self._attacks_on(agent) if self.attacks else None
            if attacks:
                texts += "," + _text_json((p[0], p[1], p[2] + 0.9),
                                          "attack: " + ", ".join(attacks), ATTACK_COLOUR, 16.0)
            entities.append(_entity_json(
                stamp, f"uav-{agent}",
                spheres="[" + _sphere_json(p, VEHICLE_SIZE_M, self._colour(agent)) + "]",
                texts="[" + texts + "]", metadata=f'[{{"key":"sysid","value":"{agent}"}}]'))
        points = []
        for a, b in self.config.edges:
            if a in self.positions and b in self.positions and not {a, b} & self.removed:
                points += [_vec3_json(ned_to_scene(self.positions[a])),
                           _vec3_json(ned_to_scene(self.positions[b]))]
        line = (f'{{"type":{LINE_LIST},"pose":{_pose_json((0.0, 0.0, 0.0))},'
                f'"thickness":{_num(LINK_THICKNESS_PX)},"scale_invariant":true,'
                f'"points":[{",".join(points)}],"color":{_compact(_colour(LINK_COLOUR))},'
                '"colors":[],"indices":[]}')
        entities.append(_entity_json(stamp, "links", lines="[" + line + "]"))
        targets = ",".join(_sphere_json(ned_to_scene(p), TARGET_SIZE_M, TARGET_COLOUR)
                           for _, p in sorted(self.targets().items()))
        entities.append(_entity_json(stamp, "targets", spheres="[" + targets + "]"))
        return '{"deletions":[],"entities":[' + ",".join(entities) + "]}"


# --------------------------------------------------------------------------- frame feed


def _pack_residual(observer: int, tick: int, t_ns: int, suspect: int, stat: float,
                   thr: float) -> dict[str, Any]:
    return {"observer": observer, "tick": tick, "t_s": t_ns / 1e9, "suspect": suspect,
            "statistic": stat, "threshold": thr, "ratio": stat / thr if thr > 0 else 0.0}


class FrameFeed:
    """A :class:`SceneTracker` fed with MAVLink 2 frames as they travel on the mesh.

    ``feed(data, t_ns)`` takes one datagram (one or more frames) and returns the
    messages to publish: the tracker's scene, location and log messages, plus
    ``/uav/{id}/residual`` (from ``MAVGUARD_MONITOR``) and ``/uav/{id}/decision`` (from
    ``MAVGUARD_ACCUSATION``) bodies with the capture's schemas, for the Plot panel.
    Frames of other messages, and bytes that are not a valid frame, are counted in
    ``ignored`` and skipped (never raised). Attacks are shown from the configured
    schedule against the scenario time of the latest ``LOCAL_POSITION_NED``.
    """

    def __init__(self, config: SceneConfig) -> None:
        from bridge import codec

        self.tracker = SceneTracker(config)
        self.frames = 0
        self.ignored = 0
        self._codec = codec
        self._axes = 3 if any(len(o) == 3 for o in config.offsets) else 2
        self._scenario_s = 0.0
        d = codec.dialect
        self._handlers = {
            d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._state,
            d.MAVLINK_MSG_ID_MAVGUARD_MONITOR: self._monitor,
            d.MAVLINK_MSG_ID_MAVGUARD_ACCUSATION: self._accusation,
            d.MAVLINK_MSG_ID_MAVGUARD_GRAPH: self._graph,
            d.MAVLINK_MSG_ID_STATUSTEXT: self._statustext,
        }

    def feed(self, data: bytes, t_ns: int) -> list[tuple[str, int, dict[str, Any]]]:
        """The messages ``data`` (a datagram of frames received at ``t_ns``) gives."""
        out: list[tuple[str, int, dict[str, Any]]] = []
        codec = self._codec
        for item in codec.parse_frames(data):
            self.frames += 1
            handler = self._handlers.get(item.msgid) if item.status == 0 else None
            if handler is None:
                self.ignored += 1
                continue
            try:
                msg = codec.decode_frame(item.raw)
                out += handler(item.sysid, msg, t_ns)
            except Exception:  # noqa: BLE001 - a hostile frame is counted, never raised
                self.ignored += 1
        out += self._attacks(t_ns)
        out += self.tracker.tick(t_ns)
        return out

    def _state(self, sysid: int, msg: Any, t_ns: int) -> list[Any]:
        self.tracker.on_position(sysid, (msg.x, msg.y, msg.z))
        rate = self.tracker.config.rate_hz
        self._scenario_s = max(self._scenario_s,
                               self._codec.tick_from_ms(msg.time_boot_ms, rate) / rate)
        return []

    def _monitor(self, sysid: int, msg: Any, t_ns: int) -> list[Any]:
        info = self._codec.monitor_from_message(msg)
        topic = f"/uav/{sysid}/residual"
        return [(topic, t_ns, _pack_residual(sysid, info.tick, t_ns, s, stat, thr))
                for s, stat, thr in info.residuals]

    def _accusation(self, sysid: int, msg: Any, t_ns: int) -> list[Any]:
        info = self._codec.accusation_from_message(msg)
        body = {"observer": info.accuser, "tick": info.tick, "t_s": t_ns / 1e9,
                "event": "accusation", "suspect": info.suspect, "class": info.cls}
        return [(f"/uav/{info.accuser}/decision", t_ns, body),
                *self.tracker.on_decision(t_ns, info.accuser, info.suspect, info.cls)]

    def _graph(self, sysid: int, msg: Any, t_ns: int) -> list[Any]:
        info = self._codec.graph_from_message(msg)
        return self.tracker.on_removed(t_ns, sysid, info.removed)

    def _statustext(self, sysid: int, msg: Any, t_ns: int) -> list[Any]:
        text = self._codec.statustext_from_messages([msg])
        return self.tracker.on_statustext(t_ns, sysid, int(msg.severity), text)

    def _attacks(self, t_ns: int) -> list[Any]:
        out: list[Any] = []
        now = self._scenario_s
        for kind, target, start_s, stop_s in self.tracker.config.attacks:
            active = start_s <= now and (stop_s is None or now < stop_s)
            out += self.tracker.on_attack(t_ns, kind, target, active)
        return out


def attacks_of(specs: Iterable[Any]) -> tuple[tuple[str, int, float, float | None], ...]:
    """``SceneConfig.attacks`` from attack specs (``kind, target, start_s, stop_s``)."""
    return tuple((str(a.kind), int(a.target or 0), float(a.start_s),
                  None if a.stop_s is None else float(a.stop_s)) for a in specs)
