"""FoxgloveLive fed with real MAVLink 2 frames, watched by a real WebSocket client."""

from __future__ import annotations

import itertools
import socket

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from foxglove_client import advertised, collect, connect, subscribe  # noqa: E402

from agents.errors import ConfigError  # noqa: E402
from bridge import codec  # noqa: E402
from bridge.scene import LOG_TOPIC, SCENE_TOPIC, local_to_geodetic, location_topic  # noqa: E402
from tools.foxglove_live import FoxgloveLive, parse_hostport, scene_config  # noqa: E402
from tools.scenario import load_scenario  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _frames(scenario, tick: int) -> bytes:
    """One tick of the swarm on the mesh: every agent's LOCAL_POSITION_NED, real frames."""
    out = b""
    for i, offset in zip(scenario.swarm.ids, scenario.swarm.offsets, strict=True):
        mav = codec.new_mavlink(i)
        state = np.array([offset[0] + 0.01 * tick, 0.0, offset[1], 0.0])
        out += codec.state_message(state, 2, tick, scenario.rate_hz).pack(mav)
    return out


def test_parse_hostport() -> None:
    assert parse_hostport(None) == ("127.0.0.1", 8765)
    assert parse_hostport("") == ("127.0.0.1", 8765)
    assert parse_hostport("9000") == ("127.0.0.1", 9000)
    assert parse_hostport("0.0.0.0:9001") == ("0.0.0.0", 9001)
    for bad in ("host:", "host:x", ":12", "70000"):
        with pytest.raises(ConfigError):
            parse_hostport(bad)


def test_port_in_use_is_a_config_error() -> None:
    scenario = load_scenario("removal")
    with FoxgloveLive("127.0.0.1", 0, scenario) as live, pytest.raises(ConfigError):
        FoxgloveLive("127.0.0.1", live.port, scenario)


def test_client_gets_scene_log_and_locations() -> None:
    scenario = load_scenario("removal")
    port = _free_port()
    ticks = itertools.count(1)
    with FoxgloveLive("127.0.0.1", port, scenario) as live:
        assert live.feed_frame(_frames(scenario, 0), 0) > 0  # no viewer: never waits
        with connect(live.url) as ws:
            topics = [SCENE_TOPIC, LOG_TOPIC, location_topic(1)]
            channels = advertised(ws, topics + ["/uav/6/residual", "/uav/6/decision"])
            assert channels[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
            assert channels[LOG_TOPIC]["schemaName"] == "foxglove.Log"
            assert channels[location_topic(1)]["schemaName"] == "foxglove.LocationFix"
            subs = subscribe(ws, channels, topics)
            accuse = codec.accusation_message(200, 1, 2, "node").pack(codec.new_mavlink(1))
            removed = codec.graph_message(201, 2, 1).pack(codec.new_mavlink(3))
            alert = codec.statustext_messages("attack isolated at UAV-2")[0].pack(
                codec.new_mavlink(4))

            def poke() -> None:
                k = next(ticks)
                extra = (accuse + removed + alert) if k % 10 == 0 else b""
                live.feed_frame(_frames(scenario, k) + extra, k * 20_000_000)

            def done(got: dict) -> bool:
                labels = [t["text"] for _, scene in got[SCENE_TOPIC][-1:]
                          for e in scene["entities"] for t in e["texts"]]
                return (len(got[LOG_TOPIC]) >= 3 and bool(got[location_topic(1)])
                        and "UAV-2 removed" in labels)

            got = collect(ws, subs, done, 15.0, poke)
    assert live.feed.ignored == 0
    texts = [body["message"] for _, body in got[LOG_TOPIC]]
    assert "UAV-1 isolated UAV-2 (node attack)" in texts
    assert any("UAV-2 removed" in t for t in texts)
    assert "attack isolated at UAV-2" in texts
    scene = got[SCENE_TOPIC][-1][1]
    ids = [e["id"] for e in scene["entities"]]
    assert ids[:6] == [f"uav-{i}" for i in range(1, 7)] and "links" in ids and "targets" in ids
    uav2 = scene["entities"][1]
    assert uav2["spheres"][0]["color"]["a"] < 1.0  # removed: grey, translucent
    links = next(e for e in scene["entities"] if e["id"] == "links")["lines"][0]["points"]
    n_edges = sum(1 for a, b in scenario.swarm.edges if 2 not in (a, b))
    assert len(links) == 2 * n_edges  # the removed vehicle's links are gone
    log_ns, fix = got[location_topic(1)][-1]
    tick = log_ns // 20_000_000
    off = scenario.swarm.offsets[0]
    # the frame carries float32: compare with the float32 position
    north, east = float(np.float32(off[0] + 0.01 * tick)), float(np.float32(off[1]))
    lat, lon, _ = local_to_geodetic((north, east, 0.0), scene_config(scenario).origin)
    assert abs(fix["latitude"] - lat) < 1e-9 and abs(fix["longitude"] - lon) < 1e-9


def test_junk_is_counted_not_raised() -> None:
    scenario = load_scenario("hexagon")
    with FoxgloveLive("127.0.0.1", 0, scenario) as live:
        live.feed_frame(b"\xfd\x09garbage" + bytes(30), 1)
        assert live.feed.ignored >= 1


def test_follows_a_udp_mesh_endpoint() -> None:
    from bridge.transport.udp import UdpTransport

    scenario = load_scenario("removal")
    with UdpTransport() as endpoint, FoxgloveLive("127.0.0.1", 0, scenario) as live:
        live.follow(endpoint)
        with UdpTransport(peers=[endpoint.address]) as agent, connect(live.url) as ws:
            channels = advertised(ws, [SCENE_TOPIC, "/uav/2/residual"])
            subs = subscribe(ws, channels, [SCENE_TOPIC, "/uav/2/residual"])
            ticks = itertools.count(1)
            monitor = codec.monitor_message(1, "none", 0, True, [(1, 0.5, 2.0), (3, 3.0, 2.0)])

            def poke() -> None:
                k = next(ticks)
                agent.send(_frames(scenario, k) + monitor.pack(codec.new_mavlink(2)))

            got = collect(ws, subs, lambda g: bool(g[SCENE_TOPIC]) and len(
                g["/uav/2/residual"]) >= 2, 10.0, poke)
    residuals = [b for _, b in got["/uav/2/residual"]]
    assert {(r["suspect"], r["ratio"]) for r in residuals} >= {(1, 0.25), (3, 1.5)}
    assert got[SCENE_TOPIC][0][1]["entities"][0]["id"] == "uav-1"


def test_layout_opens_on_the_four_panels() -> None:
    import json
    from pathlib import Path

    layout = json.loads((Path(__file__).parent.parent / "tools/foxglove/layout.json").read_text())
    panels = {key.split("!")[0]: cfg for key, cfg in layout["configById"].items()}
    assert set(panels) == {"3D", "map", "Plot", "RosOut"}

    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    assert SCENE_TOPIC in panels["3D"]["topics"] and panels["3D"]["followTf"] == "swarm"
    assert panels["RosOut"]["topicToRender"] == LOG_TOPIC
    assert panels["map"]["followTopic"] == location_topic(1)
    assert all(p["value"].split("{")[0].endswith("/residual") for p in panels["Plot"]["paths"])
