"""bridge.scene: the pure builders, and their JSON checked against the foxglove-sdk's own
well-known message types (every field name and nesting must build and encode)."""

from __future__ import annotations

from typing import Any

import pytest

from bridge.scene import (
    DEFAULT_ORIGIN,
    LOG_TOPIC,
    SCENE_PERIOD_NS,
    SCENE_TOPIC,
    SUSPECT_COLOUR,
    VEHICLE_COLOUR,
    SceneConfig,
    SceneTracker,
    local_to_geodetic,
    location_topic,
    ned_to_scene,
)

OFFSETS = ((2.0, 0.0), (1.0, 1.7), (-1.0, 1.7), (-2.0, 0.0))
CONFIG = SceneConfig(ids=(1, 2, 3, 4), edges=((1, 2), (2, 3), (3, 4), (1, 4)), offsets=OFFSETS)


def _tracker() -> SceneTracker:
    tr = SceneTracker(CONFIG)
    for i, (x, y) in zip(CONFIG.ids, OFFSETS, strict=True):
        tr.on_position(i, (x + 10.0, y - 5.0, 0.0))  # the formation, shifted by (10, -5)
    return tr


def test_geodetic_projection_is_the_ground_stations() -> None:
    from bridge.telemetry import GeoPoint, ned_to_geodetic

    lat0, lon0, alt0 = DEFAULT_ORIGIN
    for ned in ((100.0, 0.0, -10.0), (0.0, 100.0, 0.0), (-250.0, 30.0, 5.0)):
        lat, lon, alt = local_to_geodetic(ned, DEFAULT_ORIGIN)
        want = ned_to_geodetic(GeoPoint(lat0, lon0, alt0), *ned)
        assert (lat, lon, alt) == (want.lat_deg, want.lon_deg, want.alt_m)
    lat, lon, alt = local_to_geodetic((100.0, 0.0, -10.0), DEFAULT_ORIGIN)
    assert lat > lat0 and lon == lon0 and alt == alt0 + 10
    assert ned_to_scene((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)  # ENU


def test_periodic_messages_and_targets() -> None:
    tr = _tracker()
    first = tr.tick(0)
    assert [t for t, _, _ in first] == [SCENE_TOPIC] + [location_topic(i) for i in CONFIG.ids]
    assert tr.tick(SCENE_PERIOD_NS - 1) == []
    assert len(tr.tick(SCENE_PERIOD_NS)) == 5
    targets = tr.targets()
    for i, (x, y) in zip(CONFIG.ids, OFFSETS, strict=True):
        assert targets[i] == pytest.approx((x + 10.0, y - 5.0, 0.0))


def test_suspect_removed_and_attack_states() -> None:
    tr = _tracker()
    logs = tr.on_decision(1, 1, 2, "node") + tr.on_decision(2, 1, 2, "node")  # once
    assert [b["message"] for _, _, b in logs] == ["UAV-1 isolated UAV-2 (node attack)"]
    assert tr.on_attack(3, "bias", 2, True)[0][2]["message"] == "attack bias on UAV-2 started"
    assert tr.on_attack(4, "bias", 2, True) == []
    scene = tr.scene_update(5)
    uav2 = next(e for e in scene["entities"] if e["id"] == "uav-2")
    colour = uav2["spheres"][0]["color"]
    assert (colour["r"], colour["g"], colour["b"], colour["a"]) == SUSPECT_COLOUR
    assert [t["text"] for t in uav2["texts"]] == ["UAV-2 suspect", "attack: bias"]
    assert len(tr.on_removed(6, 3, 2)) == 1 and tr.on_removed(7, 4, 2) == []
    scene = tr.scene_update(8)
    links = next(e for e in scene["entities"] if e["id"] == "links")["lines"][0]["points"]
    assert len(links) == 4  # (3, 4) and (1, 4): the removed node's links are gone
    assert sorted(tr.targets()) == [1, 3, 4]
    uav1 = next(e for e in scene["entities"] if e["id"] == "uav-1")["spheres"][0]["color"]
    assert (uav1["r"], uav1["g"], uav1["b"], uav1["a"]) == VEHICLE_COLOUR
    assert tr.on_attack(9, "bias", 2, False)[0][2]["level"] == 2  # INFO


# --------------------------------------------------------------------------- against the SDK


def _sdk(name: str, body: Any) -> Any:
    """``body`` as the foxglove-sdk message ``name``: each field by its well-known name."""
    m = pytest.importorskip("foxglove.messages")
    nested = {
        "timestamp": "Timestamp", "lifetime": "Duration", "pose": "Pose",
        "position": "Vector3", "orientation": "Quaternion", "size": "Vector3",
        "color": "Color", "points": "Point3", "colors": "Color", "spheres": "SpherePrimitive",
        "lines": "LinePrimitive", "texts": "TextPrimitive", "entities": "SceneEntity",
        "metadata": "KeyValuePair", "deletions": "SceneEntityDeletion",
    }
    enums = {("LinePrimitive", "type"): m.LinePrimitiveLineType,
             ("Log", "level"): m.LogLevel,
             ("LocationFix", "position_covariance_type"): m.LocationFixPositionCovarianceType}
    kwargs = {}
    for key, value in body.items():
        enum = enums.get((name, key))
        if enum is not None:
            kwargs[key] = next(getattr(enum, a) for a in dir(enum)
                               if not a.startswith("_") and a not in ("name", "value")
                               and getattr(enum, a).value == value)
        elif key in nested and isinstance(value, list):
            kwargs[key] = [_sdk(nested[key], v) for v in value]
        elif key in nested and isinstance(value, dict):
            kwargs[key] = _sdk(nested[key], value)
        else:
            kwargs[key] = value
    return getattr(m, name)(**kwargs)


def test_bodies_are_the_well_known_types() -> None:
    tr = _tracker()
    tr.on_decision(1, 1, 2, "node")
    tr.on_attack(1, "bias", 2, True)
    out = tr.tick(1) + tr.on_removed(2, 3, 2) + tr.on_statustext(3, 4, 4, "alert")
    kinds = {SCENE_TOPIC: "SceneUpdate", LOG_TOPIC: "Log"}
    for topic, _, body in out:
        message = _sdk(kinds.get(topic, "LocationFix"), body)
        assert len(message.encode()) > 0
    assert {t for t, _, _ in out} >= {SCENE_TOPIC, LOG_TOPIC, location_topic(1)}


@pytest.mark.parametrize("name", ["hexagon", "removal", "swarm-100"])
def test_the_encoded_scene_is_json_dumps_of_the_scene_byte_for_byte(name: str) -> None:
    """``tick(encoded=True)`` (what the capture's scene is written with) builds the JSON
    text without the dicts: the same bytes as ``json.dumps`` of ``tick``'s bodies, for
    positions of 2 and 3 axes, NaN, infinities, -0.0 and denormals, suspects, removals and
    attacks on one agent and on every sender starting and stopping."""
    import json
    import random

    from tools.run_report import scene_config_of
    from tools.scenario import load_scenario

    sc = load_scenario(name)
    tracker = SceneTracker(scene_config_of(sc))
    rnd = random.Random(1)
    odd = [float("nan"), float("inf"), -float("inf"), 1e300, -0.0, 1e-320, 123456789.123]
    events = {5: lambda: tracker.on_attack(0, "bias", 2, True),
              7: lambda: tracker.on_attack(0, "replay", 0, True),
              9: lambda: tracker.on_decision(0, 1, 2, "comm"),
              11: lambda: tracker.on_removed(0, 1, 2),
              13: lambda: tracker.on_attack(0, "bias", 2, False)}
    for k in range(20):
        for i in sc.swarm.ids:
            p = [rnd.uniform(-50.0, 50.0) for _ in range(3)]
            if rnd.random() < 0.05:
                p[rnd.randrange(3)] = rnd.choice(odd)
            tracker.on_position(i, p[: rnd.choice((2, 3))])
        if k in events:
            events[k]()
        t_ns = (k + 1) * 100_000_000
        plain = tracker.tick(t_ns)
        tracker._next_ns = -1  # the same tick again, encoded
        encoded = tracker.tick(t_ns, encoded=True)
        assert encoded == [(topic, t, json.dumps(body, separators=(",", ":")).encode())
                           for topic, t, body in plain]
        assert len(encoded) == 1 + len(sc.swarm.ids)
