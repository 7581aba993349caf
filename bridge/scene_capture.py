"""The Foxglove scene written into a capture: :class:`SceneWriter`, :func:`add_scene_channels`.

A :class:`SceneWriter` feeds a capture's own records, as they are written, to a
:class:`bridge.scene.SceneTracker` (``/uav/{id}/truth`` positions, or ``/uav/{id}/state``
where an agent has no truth; ``decision`` and ``alarm`` events; ``/swarm/graph``
removals; ``/attack/truth``; STATUSTEXT frames of ``/uav/{id}/tx``) and writes the
scene, log and location channels (:mod:`bridge.scene` topics, JSON with the well-known
schema names) interleaved in log-time order. Two writers use it: the merge
(:class:`bridge.merge.CopyMerge`, during a run's live merge: the scene is written once,
with the capture) and :func:`add_scene_channels`, a post-pass that writes a finished
capture again with the scene (a capture merged without it, an old one). Both give the
same messages. Every original message is copied unchanged, with the same topics,
channel ids, metadata and times; replay, report and capture-info read the result as
before (they skip topics they do not know). Opening the capture in Foxglove then shows
the 3D swarm, the map and the alert log without a server.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.mcap_format import MSG_RECORD, RECORD_HEAD
from bridge.scene import FOXGLOVE_SCHEMAS, LOG_TOPIC, SCENE_TOPIC, SceneConfig, SceneTracker

if TYPE_CHECKING:
    from mcap.records import Channel, Schema

    from bridge.recorder import Recorder

__all__ = ["SceneAdded", "SceneWriter", "add_scene_channels", "scene_schema_of"]

MSGID_STATUSTEXT = 253
_STATUSTEXT_ID = MSGID_STATUSTEXT.to_bytes(3, "little")
"""The msgid bytes of a STATUSTEXT frame's header."""

Emitted = list[tuple[str, int, Any]]
"""The tracker's messages: ``(topic, log_time_ns, body)`` (a body a dict, or its compact JSON
bytes)."""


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
        self._latest: dict[int, tuple[bytes, int, int]] = {}
        """Agent -> its latest position body (``buf[start:end]``), decoded only when a
        scene is due (:meth:`tick`): a body a later one replaces is never read."""

    def kind(self, topic: str) -> tuple[str, int]:
        """(family, agent) of a topic the scene reads, ("", 0) for the others."""
        kind = self._kinds.get(topic)
        if kind is None:
            kind = self._kinds[topic] = self._kind_of(topic)
        return kind

    @staticmethod
    def _kind_of(topic: str) -> tuple[str, int]:
        if topic == "/swarm/graph":
            return ("graph", 0)
        if topic == "/attack/truth":
            return ("attack", 0)
        parts = topic.split("/")
        if len(parts) == 4 and parts[1] == "uav" and parts[2].isdigit():
            if parts[3] in ("truth", "state", "decision", "tx"):
                return (parts[3], int(parts[2]))
        return ("", 0)

    def feed(self, topic: str, data: bytes, t_ns: int) -> Emitted:
        """The messages one message of the capture gives."""
        kind = self.kind(topic)
        return self.feed_body(kind, data, 0, len(data), t_ns) if kind[0] else []

    def feed_body(self, kind: tuple[str, int], buf: bytes, start: int, end: int,
                  t_ns: int) -> Emitted:
        """The messages one message gives, its data ``buf[start:end]`` (the record's
        bytes are sliced only when the scene reads them), on a topic of ``kind``
        (:meth:`kind`, not ``("", 0)``)."""
        family, agent = kind
        tr = self.tracker
        if family == "tx":
            if buf.find(_STATUSTEXT_ID, start, end) < 0:  # (a cheap look before parsing)
                return []
            out: Emitted = []
            for sysid, severity, text in _statustexts(buf[start:end]):
                out += tr.on_statustext(t_ns, sysid, severity, text)
            return out
        if family == "truth" or family == "state":
            if family == "truth":
                self._truth.add(agent)
            elif agent in self._truth:
                return []
            self._latest[agent] = (buf, start, end)
            return []
        body = json.loads(buf[start:end])
        if family == "decision":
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


    def tick(self, t_ns: int) -> Emitted:
        """The tracker's periodic messages at ``t_ns`` (:meth:`SceneTracker.tick`), the
        latest positions decoded first when they are due."""
        tr = self.tracker
        if self._latest and tr.due(t_ns):
            for agent, (buf, start, end) in self._latest.items():
                body = json.loads(buf[start:end])
                tr.on_position(agent, (body["x"], body["y"], body.get("z", 0.0)))
            self._latest.clear()
        return tr.tick(t_ns, encoded=True)


def _shifted(entries: Sequence[int], base: int) -> list[int]:
    """``[channel id, offset, ...]`` with the offsets made relative to ``base``."""
    out = list(entries)
    out[1::2] = [off - base for off in out[1::2]]
    return out


class SceneWriter:
    """The scene, log and location channels of a capture, written into it by ``rec``
    (a :class:`bridge.recorder.Recorder`) between its own messages.

    Give it every message the capture gets, in the order they are written: one by one
    (:meth:`add_message`), or as the merge copies them (:meth:`define` for each channel
    and schema record, :meth:`add_group` for each run of message records with one log
    time); then :meth:`close`, before the recorder is closed. A scene message goes right
    after the message that caused it (a log), or, for the periodic scene and locations
    (:meth:`bridge.scene.SceneTracker.tick`), after the last message of its log time.

    Raises what the tracker's inputs raise (a JSON body without its fields): the capture
    is then not worth finishing with a partial scene.
    """

    def __init__(self, config: SceneConfig) -> None:
        from mcap.records import Schema

        self._feed = _CaptureFeed(config)
        self._schemas = {name: Schema(id=0, name=name, encoding="jsonschema",
                                      data=json.dumps(body).encode())
                         for name, body in FOXGLOVE_SCHEMAS.items()}
        self._reads: dict[int, tuple[str, int]] = {}
        """Channel id -> (family, agent) of the copied channels the scene reads."""
        self._topics: set[str] = set()
        self._last = -1
        self.copied = 0
        """The capture's own messages seen."""
        self.counts = {SCENE_TOPIC: 0, LOG_TOPIC: 0, "location": 0}
        """Scene messages written: scenes, logs and locations."""

    @property
    def channels(self) -> int:
        """Scene channels written so far."""
        return len(self._topics)

    def _write(self, rec: Recorder, out: Emitted) -> None:
        counts = self.counts
        for topic, t_ns, body in out:
            data = (body if isinstance(body, bytes)  # (the periodic ones come encoded)
                    else json.dumps(body, separators=(",", ":")).encode())
            rec.add_raw(topic, "json", self._schemas[scene_schema_of(topic)], {}, data,
                        t_ns, t_ns)
            counts[topic if topic in counts else "location"] += 1
            self._topics.add(topic)

    def _at(self, rec: Recorder, log_ns: int) -> None:
        """A message at ``log_ns`` comes next: the periodic messages of the log time before
        it, if that was another."""
        if log_ns != self._last:
            if self._last >= 0:
                self._write(rec, self._feed.tick(self._last))
            self._last = log_ns

    def add_message(self, rec: Recorder, topic: str, encoding: str, schema: Schema | None,
                    ch_metadata: Mapping[str, str], data: bytes, log_time_ns: int,
                    publish_time_ns: int) -> None:
        """:meth:`bridge.recorder.Recorder.add_raw` of one message, and the scene messages
        it gives."""
        self._at(rec, log_time_ns)
        rec.add_raw(topic, encoding, schema, ch_metadata, data, log_time_ns, publish_time_ns)
        self.copied += 1
        self._write(rec, self._feed.feed(topic, data, log_time_ns))

    def define(self, record: Channel | Schema) -> None:
        """A channel or schema record the merge copies (the scene learns which channel
        ids it reads)."""
        topic = getattr(record, "topic", None)
        if topic is not None:
            kind = self._feed.kind(topic)
            if kind[0]:
                self._reads[record.id] = kind

    def add_group(self, rec: Recorder, log_ns: int, blob: bytes, entries: Sequence[int]) -> None:
        """:meth:`bridge.recorder.Recorder.add_group` of message records copied verbatim
        (``entries``: ``[channel id, offset in blob, ...]``), split after each message
        that gives a scene message, and those messages.

        Only the records of channels the scene reads are looked at; the others are
        copied as they are, with no step of their own.
        """
        self._at(rec, log_ns)
        reads, feed = self._reads, self._feed
        body_at, head = MSG_RECORD.size, RECORD_HEAD
        n = len(entries)
        done = 0  # entries[:done], blob[:base] are written
        base = 0
        # the records the scene reads, found in one pass; a sent frame's record (tx) only
        # when the group holds the STATUSTEXT msgid bytes somewhere (a cheap look first)
        texts = blob.find(_STATUSTEXT_ID) >= 0
        for i in [2 * k for k, cid in enumerate(entries[0::2]) if cid in reads]:
            kind = reads[entries[i]]
            if not texts and kind[0] == "tx":
                continue
            off = entries[i + 1]
            end = off + head.size + head.unpack_from(blob, off)[1]
            out = feed.feed_body(kind, blob, off + body_at, end, log_ns)
            if out:
                rec.add_group(log_ns, blob[base:end], _shifted(entries[done : i + 2], base))
                self._write(rec, out)
                done, base = i + 2, end
        self.copied += n >> 1
        if done == 0:
            rec.add_group(log_ns, blob, entries)
        elif done < n:
            rec.add_group(log_ns, blob[base:], _shifted(entries[done:], base))

    def close(self, rec: Recorder) -> None:
        """The periodic messages of the last log time (call once, after the last message)."""
        if self._last >= 0:
            self._write(rec, self._feed.tick(self._last))
            self._last = -2

    def added(self, path: Path) -> SceneAdded:
        """What was written into the capture at ``path``."""
        counts = self.counts
        return SceneAdded(path, self.copied, counts[SCENE_TOPIC], counts[LOG_TOPIC],
                          counts["location"])


def add_scene_channels(capture: str | Path, config: SceneConfig) -> SceneAdded:
    """Write the scene, log and location channels into ``capture`` (in place: the new
    file is written next to it and renamed over it).

    The post-pass for a capture merged without them: a run's live merge writes them
    with the capture (:class:`bridge.live_merge.LiveMerge`), the same messages.

    Raises
    ------
    CaptureError
        When ``capture`` is not a readable capture, or a truncated one (rewritten, it
        would no longer say where it was cut): it is then left as it was.
    """
    from bridge.mcap_format import CaptureError
    from bridge.mcap_reader import CaptureContents, read_capture
    from bridge.recorder import Recorder

    capture = Path(capture)
    part = capture.with_name(capture.name + ".scene")
    info = CaptureContents(capture)
    messages = read_capture(capture, info)
    first = next(messages, None)  # reads the metadata records ahead of the first message
    scene = SceneWriter(config)
    try:
        with Recorder(part, metadata=info.metadata, compression="zstd",
                      chunk_size=1 << 20) as rec:
            for msg in itertools.chain([first] if first is not None else [], messages):
                ch = msg.channel
                scene.add_message(rec, msg.topic, ch.message_encoding, msg.schema,
                                  ch.metadata, msg.data, msg.log_time_ns, msg.publish_time_ns)
            scene.close(rec)
        if not info.complete:
            raise CaptureError(f"{capture} is truncated ({info.error}): no scene added")
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, capture)
    return scene.added(capture)
