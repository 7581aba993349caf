"""A real swarm run's capture, opened with the mcap reader (SPEC §4 capture topics).

The run is the in-process lockstep swarm (``tools.launcher.run_inprocess``: the same
AgentLoop code as the agent processes, over the memory transport) with every agent's
Recorder, then ``bridge.merge.merge`` exactly as ``mavguard run`` does. The scenario
is signed, has an outbound bias attack (``/attack/truth``) and removes the isolated node
(``/swarm/graph``), so every topic of SPEC §4 appears.
"""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
from capture_runs import SIGNED_REMOVAL as SCENARIO
from capture_runs import swarm_run
from mcap.reader import make_reader

from bridge.codec import new_mavlink
from bridge.recorder import MAVLINK_ENCODING, topic_family
from bridge.schemas import SCHEMAS


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SCENARIO)


def test_capture_has_summary_and_every_spec_topic(run_dir: Path) -> None:
    with (run_dir / "capture.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes, "indexed chunks"
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        topics = {c.topic for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    for i in range(1, 7):
        for family in ("tx", "rx", "state", "truth", "residual", "decision", "summary"):
            assert f"/uav/{i}/{family}" in topics
    assert {"/swarm/graph", "/attack/truth"} <= topics
    by_topic = {c.topic: counts[c.id] for c in summary.channels.values()}
    assert all(by_topic[f"/uav/{i}/state"] == 200 for i in range(1, 7))  # 4 s at 50 Hz
    assert "all-topics" in meta["scenario"]["toml"]
    assert set(meta["versions"]) >= {"mavguard", "pymavlink", "eclipse-zenoh", "mcap", "numpy"}


def test_capture_is_time_ordered_raw_frames_decode_and_json_validates(run_dir: Path) -> None:
    parser = new_mavlink(250)
    seen_sysids: set[int] = set()
    seen_types: set[str] = set()
    last = -1
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with (run_dir / "capture.mcap").open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert message.log_time >= last, "merged capture is in log-time order"
            last = message.log_time
            family = topic_family(channel.topic)
            if family in ("tx", "rx"):
                assert channel.message_encoding == MAVLINK_ENCODING and schema is None
                assert channel.metadata == {"dialect": "mavguard", "protocol": "2.0"}
                msgs = parser.parse_buffer(message.data)
                assert msgs is not None and len(msgs) == 1, channel.topic
                seen_sysids.add(msgs[0].get_srcSystem())
                seen_types.add(msgs[0].get_type())
                if family == "tx":
                    assert msgs[0].get_srcSystem() == int(channel.topic.split("/")[2])
                    assert message.data[2] & 0x01, "signed scenario: every frame signed"
            else:
                assert channel.message_encoding == "json" and schema is not None
                assert schema.encoding == "jsonschema"
                if schema.id not in validators:
                    body = json.loads(schema.data)
                    assert body == SCHEMAS[family]
                    validators[schema.id] = jsonschema.Draft202012Validator(body)
                validators[schema.id].validate(json.loads(message.data))
    assert seen_sysids == {1, 2, 3, 4, 5, 6}
    assert {"LOCAL_POSITION_NED", "MAVGUARD_TICK", "MAVGUARD_MONITOR", "HEARTBEAT"} <= seen_types
    assert {"MAVGUARD_ACCUSATION", "MAVGUARD_GRAPH"} <= seen_types


def test_capture_records_the_attack_and_the_removal(run_dir: Path) -> None:
    with (run_dir / "capture.mcap").open("rb") as f:
        reader = make_reader(f)
        attack = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/attack/truth"])]
    with (run_dir / "capture.mcap").open("rb") as f:
        graph = [
            json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/swarm/graph"])
        ]
    assert attack and attack[0]["kind"] == "bias" and attack[0]["target"] == 2
    assert attack[0]["active"] == 1 and attack[0]["t_s"] == pytest.approx(1.5)
    report = json.loads((run_dir / "report.json").read_text())
    assert [r["node"] for r in report["removed"]] == [2]
    assert {g["observer"] for g in graph} == {1, 2, 3, 4, 5, 6}
    assert all(g["removed_node"] == 2 for g in graph)
    assert all(2 not in edge for g in graph for edge in g["edges"])
