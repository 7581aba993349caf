"""The Foxglove scene written into a capture: :func:`add_scene_channels`.

A post-pass over a finished ``capture.mcap``: it reads every message, feeds the
capture's own records to a :class:`bridge.scene.SceneTracker` (``/uav/{id}/truth``
positions, or ``/uav/{id}/state`` where an agent has no truth; ``decision`` and
``alarm`` events; ``/swarm/graph`` removals; ``/attack/truth``; STATUSTEXT frames of
``/uav/{id}/tx``) and writes the capture again with the scene, log and location
channels (:mod:`bridge.scene` topics, JSON with the well-known schema names)
interleaved in log-time order. Every original message is copied unchanged, with the
same topics, channel ids, metadata and times; replay, report and capture-info read the
result as before (they skip topics they do not know). Opening the capture in Foxglove
then shows the 3D swarm, the map and the alert log without a server.
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.scene import FOXGLOVE_SCHEMAS, LOG_TOPIC, SCENE_TOPIC, SceneConfig, SceneTracker

__all__ = ["SceneAdded", "add_scene_channels", "scene_schema_of"]

MSGID_STATUSTEXT = 253
_STATUSTEXT_ID = MSGID_STATUSTEXT.to_bytes(3, "little")
"""The msgid bytes of a STATUSTEXT frame's header."""


@dataclass(frozen=True)
class SceneAdded:
    """What :func:`add_scene_channels` wrote: messages copied and added per topic kind."""

    path: Path
    copied: int
    scenes: int
    logs: int
    locations: int


def scene_schema_of(topic: str) -> str:
    """The well-known schema name of a scene topic."""
    if topic == SCENE_TOPIC:
        return "foxglove.SceneUpdate"
    if topic == LOG_TOPIC:
        return "foxglove.Log"
    return "foxglove.LocationFix"


def _statustexts(data: bytes) -> list[tuple[int, int, str]]:
    """``(sysid, severity, text)`` of the STATUSTEXT frames in ``data`` (raw frames)."""
    from bridge import codec

    out = []
    for item in codec.parse_frames(data):
        if item.status == 0 and item.msgid == MSGID_STATUSTEXT:
            try:
                msg = codec.decode_frame(item.raw)
            except Exception:  # noqa: BLE001 - a broken frame is not an alert
                continue
            out.append((item.sysid, int(msg.severity), codec.statustext_from_messages([msg])))
    return out


class _CaptureFeed:
    """A capture's records -> the tracker's messages."""

    def __init__(self, config: SceneConfig) -> None:
        self.tracker = SceneTracker(config)
        self._truth: set[int] = set()
        self._kinds: dict[str, tuple[str, int]] = {}

    def _kind(self, topic: str) -> tuple[str, int]:
        """(family, agent) of a topic the scene reads, ("", 0) for the others."""
        if topic == "/swarm/graph":
            return ("graph", 0)
        if topic == "/attack/truth":
            return ("attack", 0)
        parts = topic.split("/")
        if len(parts) == 4 and parts[1] == "uav" and parts[2].isdigit():
            if parts[3] in ("truth", "state", "decision", "tx"):
                return (parts[3], int(parts[2]))
        return ("", 0)

    def feed(self, topic: str, data: bytes, t_ns: int) -> list[tuple[str, int, dict[str, Any]]]:
        kind = self._kinds.get(topic)
        if kind is None:
            kind = self._kinds[topic] = self._kind(topic)
        family, agent = kind
        if not family:
            return []
        tr = self.tracker
        if family == "tx":
            if _STATUSTEXT_ID not in data:  # (a cheap look before parsing the frames)
                return []
            out: list[tuple[str, int, dict[str, Any]]] = []
            for sysid, severity, text in _statustexts(data):
                out += tr.on_statustext(t_ns, sysid, severity, text)
            return out
        if family == "state" and agent in self._truth:
            return []
        body = json.loads(data)
        if family == "truth" or family == "state":
            if family == "truth":
                self._truth.add(agent)
            tr.on_position(agent, (body["x"], body["y"], body.get("z", 0.0)))
        elif family == "decision":
            event = body.get("event")
            if event == "decision":
                return tr.on_decision(t_ns, agent, int(body["suspect"]),
                                      str(body.get("class", "unknown")))
            if event == "alarm":
                return tr.on_alarm(t_ns, agent, str(body.get("kind", "")))
        elif family == "graph":
            return tr.on_removed(t_ns, int(body["observer"]), int(body["removed_node"]))
        elif family == "attack":
            return tr.on_attack(t_ns, str(body.get("kind", "?")), int(body.get("target", 0)),
                                bool(body.get("active", 1)))
        return []


def add_scene_channels(capture: str | Path, config: SceneConfig) -> SceneAdded:
    """Write the scene, log and location channels into ``capture`` (in place: the new
    file is written next to it and renamed over it).

    Raises
    ------
    CaptureError
        When ``capture`` is not a readable capture, or a truncated one (rewritten, it
        would no longer say where it was cut): it is then left as it was.
    """
    from mcap.records import Schema

    from bridge.mcap_format import CaptureError
    from bridge.mcap_reader import CaptureContents, read_capture
    from bridge.recorder import Recorder

    capture = Path(capture)
    part = capture.with_name(capture.name + ".scene")
    info = CaptureContents(capture)
    messages = read_capture(capture, info)
    first = next(messages, None)  # reads the metadata records ahead of the first message
    feed = _CaptureFeed(config)
    schemas = {name: Schema(id=0, name=name, encoding="jsonschema",
                             data=json.dumps(body).encode())
               for name, body in FOXGLOVE_SCHEMAS.items()}
    counts = {SCENE_TOPIC: 0, LOG_TOPIC: 0, "location": 0}
    copied = 0
    try:
        with Recorder(part, metadata=info.metadata, compression="zstd",
                      chunk_size=1 << 20) as rec:
            def write(out: list[tuple[str, int, dict[str, Any]]]) -> None:
                for topic, t_ns, body in out:
                    rec.add_raw(topic, "json", schemas[scene_schema_of(topic)], {},
                                json.dumps(body, separators=(",", ":")).encode(), t_ns, t_ns)
                    counts[topic if topic in counts else "location"] += 1

            last = -1
            for msg in itertools.chain([first] if first is not None else [], messages):
                t_ns = msg.log_time_ns
                if t_ns != last and last >= 0:
                    write(feed.tracker.tick(last))
                last = t_ns
                ch = msg.channel
                rec.add_raw(msg.topic, ch.message_encoding, msg.schema, ch.metadata, msg.data,
                            t_ns, msg.publish_time_ns)
                copied += 1
                write(feed.feed(msg.topic, msg.data, t_ns))
            if last >= 0:
                write(feed.tracker.tick(last))
        if not info.complete:
            raise CaptureError(f"{capture} is truncated ({info.error}): no scene added")
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, capture)
    return SceneAdded(capture, copied, counts[SCENE_TOPIC], counts[LOG_TOPIC],
                      counts["location"])
