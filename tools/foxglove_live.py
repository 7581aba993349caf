"""The swarm served live to Foxglove (``--foxglove [HOST:PORT]``): :class:`FoxgloveLive`.

A WebSocket server of the ``foxglove-sdk`` (protocol ``foxglove.sdk.v1``; open
Foxglove, *Open connection*, ``ws://127.0.0.1:8765``) fed with the MAVLink 2 frames of
the mesh (:class:`bridge.scene.FrameFeed`): ``/swarm/scene`` (foxglove.SceneUpdate),
``/swarm/log`` (foxglove.Log), ``/uav/{id}/location`` (foxglove.LocationFix) and, for the
Plot panel, ``/uav/{id}/residual`` and ``/uav/{id}/decision`` with the capture's
schemas. Every channel is advertised at start. Publishing never waits for a viewer: with
no client subscribed a message is dropped by the SDK, a slow client's queue is bounded.

``mavguard run --foxglove``: the launcher holds one ``FoxgloveLive(host, port,
scenario)`` and hands it every mesh datagram with ``feed_frame(data, t_ns)`` (as the
``--gcs`` relay forwards them); ``mavguard replay --foxglove``: :class:`PacedFeed`
feeds the capture's ``/uav/*/tx`` frames at ``--rate`` times real time.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable
from typing import Any

from agents.errors import ConfigError
from bridge.scene import (
    DEFAULT_ORIGIN,
    FOXGLOVE_SCHEMAS,
    LOG_TOPIC,
    SCENE_TOPIC,
    FrameFeed,
    SceneConfig,
    attacks_of,
    location_topic,
)
from bridge.schemas import SCHEMAS

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "FoxgloveLive", "PacedFeed", "parse_hostport",
           "scene_config"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""


def parse_hostport(text: str | None, option: str = "--foxglove") -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT``, ``PORT`` or ``""``/None (the defaults).

    Raises
    ------
    ConfigError
        For a port that is not a number in 0..65535 or an empty host.
    """
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = DEFAULT_HOST, text
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{option} must be HOST:PORT or PORT (port 0..65535), got {text!r}")
    return host, int(port)


def scene_config(scenario: Any) -> SceneConfig:
    """The :class:`bridge.scene.SceneConfig` of a scenario (``[swarm] origin`` when it has
    one, else :data:`bridge.scene.DEFAULT_ORIGIN`)."""
    sw = scenario.swarm
    origin = getattr(sw, "origin", None) or DEFAULT_ORIGIN
    return SceneConfig(
        ids=tuple(sw.ids), edges=tuple(sw.edges),
        offsets=tuple(tuple(float(v) for v in o) for o in sw.offsets),
        origin=(float(origin[0]), float(origin[1]), float(origin[2])),
        rate_hz=float(scenario.rate_hz), attacks=attacks_of(scenario.attacks),
    )


class FoxgloveLive:
    """A Foxglove WebSocket server showing the swarm of ``scenario`` from its frames.

    Parameters
    ----------
    host, port : where to listen (port 0: a free one, see :attr:`port`).
    scenario : a :class:`tools.scenario.Scenario` (ids, graph, formation, origin, attacks).

    Raises
    ------
    ConfigError
        When the server cannot listen there (port in use, host not local).

    ``feed_frame`` may be called from any thread (one at a time is enforced by a lock);
    it decodes what the scene needs and publishes at once, without waiting for clients.
    """

    def __init__(self, host: str, port: int, scenario: Any) -> None:
        import foxglove

        self.feed = FrameFeed(scene_config(scenario))
        self.published = 0
        self._lock = threading.Lock()
        self._context = foxglove.Context()
        self._server: Any = None
        try:
            self._server = foxglove.start_server(
                name=f"mavguard {getattr(scenario, 'name', '')}".strip(), host=host, port=port,
                context=self._context)
        except RuntimeError as exc:
            raise ConfigError(f"--foxglove: cannot serve on {host}:{port} ({exc})") from None
        self.host = host
        self.port = int(self._server.port)
        self._stop = threading.Event()
        self._follower: threading.Thread | None = None
        self._channels: dict[str, Any] = {}
        schemas = {name: foxglove.Schema(name=name, encoding="jsonschema",
                                         data=json.dumps(body).encode())
                   for name, body in FOXGLOVE_SCHEMAS.items()}
        for name, body in SCHEMAS.items():
            if name in ("residual", "decision"):
                schemas[name] = foxglove.Schema(name=str(body["title"]), encoding="jsonschema",
                                                data=json.dumps(body).encode())
        topics = {SCENE_TOPIC: "foxglove.SceneUpdate", LOG_TOPIC: "foxglove.Log"}
        for i in self.feed.tracker.config.ids:
            topics[location_topic(i)] = "foxglove.LocationFix"
            topics[f"/uav/{i}/residual"] = "residual"
            topics[f"/uav/{i}/decision"] = "decision"
        for topic, schema in topics.items():
            self._channels[topic] = foxglove.Channel(
                topic, schema=schemas[schema], message_encoding="json", context=self._context)

    @property
    def url(self) -> str:
        """The address to open in Foxglove."""
        return f"ws://{self.host}:{self.port}"

    def feed_frame(self, data: bytes, t_ns: int) -> int:
        """Take one mesh datagram (MAVLink 2 frames) seen at ``t_ns`` (wall clock for a
        live run, log time for a replay); the number of messages it published."""
        with self._lock:
            out = self.feed.feed(data, t_ns)
            for topic, log_ns, body in out:
                channel = self._channels.get(topic)
                if channel is not None:
                    channel.log(body, log_time=log_ns)
            self.published += len(out)
        return len(out)

    def follow(self, mesh: Any, poll_s: float = 0.02) -> None:
        """Feed every datagram a mesh endpoint receives (``recv(timeout_s) -> [bytes]``:
        a :class:`bridge.transport.base.Transport`), time-stamped with the wall clock, on a
        thread of its own until :meth:`close`. For an endpoint nothing else reads (with
        ``--gcs`` too, let the relay call :meth:`feed_frame` instead)."""

        def run() -> None:
            while not self._stop.is_set():
                for message in mesh.recv(poll_s):
                    self.feed_frame(message, time.time_ns())

        self._follower = threading.Thread(target=run, name="foxglove-feed", daemon=True)
        self._follower.start()

    def close(self) -> None:
        """Stop following, stop the server (clients are disconnected). Idempotent."""
        self._stop.set()
        if self._follower is not None:
            self._follower.join(timeout=1.0)
        server, self._server = self._server, None
        if server is not None:
            for channel in self._channels.values():
                with contextlib.suppress(Exception):
                    channel.close()
            server.stop()

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PacedFeed:
    """``(topic, data, log_time_ns)`` callback of a replay (``bridge.replay``'s
    ``on_frame``): feeds the frames of ``/uav/*/tx`` to ``live`` at ``rate`` times real
    time (each frame once: the ``rx`` copies are skipped)."""

    def __init__(self, live: FoxgloveLive, rate: float,
                 then: Callable[[str, bytes, int], None] | None = None) -> None:
        if not rate > 0:  # NaN too
            raise ConfigError(f"--rate must be > 0, got {rate}")
        self.live = live
        self.rate = rate
        self.then = then
        self.fed = 0
        self._t0: tuple[float, int] | None = None

    def __call__(self, topic: str, data: bytes, log_time_ns: int) -> None:
        if topic.endswith("/tx"):
            now = time.monotonic()
            if self._t0 is None:
                self._t0 = (now, log_time_ns)
            due = self._t0[0] + (log_time_ns - self._t0[1]) / 1e9 / self.rate
            if due > now:
                time.sleep(due - now)
            self.live.feed_frame(data, log_time_ns)
            self.fed += 1
        if self.then is not None:
            self.then(topic, data, log_time_ns)
