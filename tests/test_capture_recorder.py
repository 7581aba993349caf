"""Recorder, tolerant reader and merge on real MCAP files with real MAVLink 2 frames."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common

from bridge.mcap_format import CaptureError, CaptureTruncatedWarning
from bridge.mcap_reader import CaptureContents, read_capture
from bridge.merge import merge
from bridge.provenance import capture_metadata
from bridge.recorder import (
    ATTACK_TOPIC,
    GRAPH_TOPIC,
    MAVLINK_ENCODING,
    Recorder,
    attack_json,
    event_json,
    graph_json,
    residual_bytes,
    residual_json,
    state_bytes,
    state_from_json,
    state_json,
    topic_agent,
    topic_channel_id,
    topic_family,
    uav_topic,
)
from bridge.schemas import SCHEMAS

PERIOD_NS = 20_000_000


def _write_onboard_log(path: Path, agent: int, ticks: int) -> None:
    mav = common.MAVLink(None, agent, 1)
    meta = capture_metadata("unit", "name = 'unit'\n", {"run_id": "r1"})
    meta["agent"] = {"id": str(agent)}
    with Recorder(path, metadata=meta) as rec:
        for k in range(ticks):
            t_ns = k * PERIOD_NS
            state = [agent + 0.1 * k, 0.5, -1.0 * agent, 0.25]
            frame = mav.local_position_ned_encode(
                k * 20, state[0], state[2], 0.0, state[1], state[3], 0.0
            ).pack(mav)
            rec.frame(uav_topic(agent, "tx"), frame, t_ns, 1_700_000_000_000_000_000 + t_ns)
            rec.json(uav_topic(agent, "state"), state_json(agent, k, t_ns, state), t_ns)
            rec.json(uav_topic(agent, "truth"), state_json(agent, k, t_ns, state), t_ns)
            res = SimpleNamespace(suspect=agent % 3 + 1, statistic=0.1 * k, threshold=3.0)
            rec.json(uav_topic(agent, "residual"), residual_json(agent, k, t_ns, res), t_ns)
            if k == ticks // 2:
                rec.json(
                    uav_topic(agent, "decision"),
                    event_json(agent, k, t_ns, "decision", suspect=2, **{"class": "node"}),
                    t_ns,
                )
                rec.json(GRAPH_TOPIC, graph_json(agent, k, t_ns, 2, [(1, 3), (3, 4)]), t_ns)
                rec.json(
                    ATTACK_TOPIC,
                    attack_json(
                        {
                            "event": "on",
                            "t_ns": t_ns,
                            "t_s": t_ns / 1e9,
                            "kind": "node",
                            "target": 2,
                            "stage": "node",
                            "params": {"magnitude": 1.0},
                        }
                    ),
                    t_ns,
                )


def test_recorder_writes_a_finished_capture_with_schemas_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write_onboard_log(path, 1, 50)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 50 * 4 + 3
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {
            "/uav/1/tx",
            "/uav/1/state",
            "/uav/1/truth",
            "/uav/1/residual",
            "/uav/1/decision",
            GRAPH_TOPIC,
            ATTACK_TOPIC,
        }
        tx = topics["/uav/1/tx"]
        assert tx.message_encoding == MAVLINK_ENCODING and tx.schema_id == 0
        assert tx.metadata == {"dialect": "mavguard", "protocol": "2.0"}
        for ch in topics.values():
            if ch.topic != "/uav/1/tx":
                assert ch.message_encoding == "json"
                assert summary.schemas[ch.schema_id].encoding == "jsonschema"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["scenario"]["toml"] == "name = 'unit'\n"
        assert meta["agent"] == {"id": "1"} and "pymavlink" in meta["versions"]
        parser = common.MAVLink(None, 9, 1)
        for schema, channel, message in reader.iter_messages():
            if channel.topic.endswith("/tx"):
                msgs = parser.parse_buffer(message.data)
                assert msgs is not None and msgs[0].get_srcSystem() == 1
            else:
                assert schema is not None
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))


def test_state_round_trip_is_exact_for_float32_values() -> None:
    import numpy as np

    x = np.float32([0.1, -2.3, 1e-7, 3.14159]).astype(float)
    body = json.loads(json.dumps(state_json(2, 7, 7 * PERIOD_NS, x)))
    assert state_from_json(body) == list(x)
    jsonschema.validate(body, SCHEMAS["state"])
    assert state_from_json(state_json(2, 0, 0, [1, 2, 3, 4, 5, 6])) == [1, 2, 3, 4, 5, 6]


def test_preformatted_state_and_residual_bodies_equal_the_generic_json(tmp_path: Path) -> None:
    """Recorder.state / residuals / frames write the very bytes of json() / frame()."""
    import numpy as np

    rng = np.random.default_rng(5)
    encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    for n in (4, 6):
        for scale in (1e-9, 1.0, 1e7, 1e300):
            x = rng.normal(size=n) * scale
            states = [x, list(x), [int(v) for v in x]]
            if scale < 1e30:
                states.append(x.astype(np.float32))
            for state in states:
                want = encode(state_json(3, 12, 12 * PERIOD_NS + 7, state)).encode()
                assert state_bytes(3, 12, 12 * PERIOD_NS + 7, state) == want
        res = SimpleNamespace(suspect=np.int64(4), statistic=np.float64(x[0]), threshold=2.5)
        assert (
            residual_bytes(1, 9, 9 * PERIOD_NS, res)
            == encode(residual_json(1, 9, 9 * PERIOD_NS, res)).encode()
        )
    zero = SimpleNamespace(suspect=2, statistic=0.5, threshold=0.0)  # ratio 0 when thr <= 0
    assert json.loads(residual_bytes(1, 0, 0, zero))["ratio"] == 0.0
    with pytest.raises(ValueError):
        state_bytes(1, 0, 0, [0.0, float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError):
        residual_bytes(1, 0, 0, SimpleNamespace(suspect=2, statistic=1e308, threshold=1e-308))
    with pytest.raises(CaptureError):
        state_bytes(1, 0, 0, [0.0, 1.0, 2.0])

    mav = common.MAVLink(None, 4, 1)
    frames = [mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav) for _ in range(5)]
    residuals = [
        SimpleNamespace(suspect=2, statistic=0.25, threshold=3.0),
        SimpleNamespace(suspect=3, statistic=float("nan"), threshold=3.0),  # not tested: skipped
        SimpleNamespace(suspect=5, statistic=1.5, threshold=float("inf")),  # skipped
    ]
    fast, slow = tmp_path / "fast.mcap", tmp_path / "slow.mcap"
    # tiny chunks: frames() must also split a batch across chunks
    with Recorder(fast, metadata={}, chunk_size=300) as rec:
        for k in range(40):
            t_ns = k * PERIOD_NS
            rec.frames(uav_topic(4, "rx"), frames, t_ns, t_ns + 1)
            rec.state(uav_topic(4, "state"), 4, k, t_ns, np.arange(4.0) / 3, t_ns, t_ns + 1)
            rec.residuals(uav_topic(4, "residual"), 4, k, t_ns, residuals, t_ns)
    with Recorder(slow, metadata={}, chunk_size=300) as rec:
        for k in range(40):
            t_ns = k * PERIOD_NS
            for f in frames:
                rec.frame(uav_topic(4, "rx"), f, t_ns, t_ns + 1)
            rec.json(
                uav_topic(4, "state"), state_json(4, k, t_ns, np.arange(4.0) / 3), t_ns, t_ns + 1
            )
            rec.json(uav_topic(4, "residual"), residual_json(4, k, t_ns, residuals[0]), t_ns)
        assert rec.messages == 40 * 7
    assert fast.read_bytes() == slow.read_bytes()
    with fast.open("rb") as f:
        got = [(c.topic, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert len(got) == 40 * 7 and [s for t, s, _ in got if t.endswith("/rx")] == list(range(200))


def test_topics_are_checked_and_close_is_idempotent(tmp_path: Path) -> None:
    assert topic_family("/uav/12/rx") == "rx" and topic_agent("/uav/12/rx") == 12
    assert topic_family(GRAPH_TOPIC) == "graph" and topic_agent(GRAPH_TOPIC) is None
    rec = Recorder(tmp_path / "b.mcap", metadata={})
    with pytest.raises(CaptureError):
        rec.json("/uav/1/bogus", {}, 0)
    with pytest.raises(CaptureError):
        rec.json("/uav/1/tx", {}, 0)
    with pytest.raises(CaptureError):
        rec.frame("/uav/1/state", b"\xfd", 0, 0)
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(CaptureError):
        rec.frame("/uav/1/tx", b"\xfd", 0, 0)
    with pytest.raises(CaptureError):
        Recorder(tmp_path / "missing-dir" / "c.mcap", metadata={})


def test_truncated_capture_reads_up_to_the_cut(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write_onboard_log(path, 1, 3000)
    data = path.read_bytes()
    full = CaptureContents(path)
    all_msgs = list(read_capture(path, full))
    assert full.complete and not full.error
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    info = CaptureContents(cut)
    msgs = list(read_capture(cut, info))
    assert not info.complete and info.error
    assert 0.3 * len(all_msgs) < len(msgs) < len(all_msgs)
    assert info.metadata["scenario"]["name"] == "unit"
    assert [m.data for m in msgs] == [m.data for m in all_msgs[: len(msgs)]]
    with pytest.raises(CaptureError):
        list(read_capture(tmp_path / "nope.mcap"))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(CaptureError):
        list(read_capture(junk))


def test_merge_orders_by_log_time_and_tolerates_a_truncated_input(tmp_path: Path) -> None:
    paths = [tmp_path / f"uav{i}.mcap" for i in (1, 2, 3)]
    for i, p in enumerate(paths, start=1):
        _write_onboard_log(p, i, 400 * i)
    data = paths[2].read_bytes()
    paths[2].write_bytes(data[: len(data) // 2])
    out = tmp_path / "capture.mcap"
    with pytest.warns(CaptureTruncatedWarning):
        result = merge(paths, out, metadata={"run": {"merged": "yes"}})
    assert result.truncated == (paths[2],) and result.out_of_order == 0
    assert result.inputs == 3
    info = CaptureContents(out)
    msgs = list(read_capture(out, info))
    assert info.complete and len(msgs) == result.messages
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times)
    assert {m.topic for m in msgs} >= {"/uav/1/tx", "/uav/2/tx", "/uav/3/tx", GRAPH_TOPIC}
    assert info.metadata["run"] == {"merged": "yes"}
    assert info.metadata["scenario"]["name"] == "unit" and "agent" not in info.metadata
    # per topic, the merge keeps every message of a complete input, in order
    one = [m.data for m in read_capture(paths[0]) if m.topic == "/uav/1/state"]
    assert [m.data for m in msgs if m.topic == "/uav/1/state"] == one
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.warns(CaptureTruncatedWarning, match="missing"):
            merge([paths[0], tmp_path / "absent.mcap"], tmp_path / "m2.mcap")


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_writer_output_is_valid_mcap_for_the_reference_reader(
    tmp_path: Path, compression: str
) -> None:
    from mcap.reader import NonSeekingReader, SeekingReader

    path = tmp_path / f"{compression}.mcap"
    mav = common.MAVLink(None, 4, 1)
    with Recorder(
        path, metadata={"run": {"id": "x"}}, compression=compression, chunk_size=4096
    ) as rec:
        for k in range(600):
            t_ns = k * PERIOD_NS
            frame = mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav)
            rec.frame(uav_topic(4, "rx"), frame, t_ns, t_ns + 7)
            if k % 3 == 0:
                rec.json(uav_topic(4, "state"), state_json(4, k, t_ns, [k, 1, 2, 3]), t_ns)
    with path.open("rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 800
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 3
        assert summary.statistics.message_start_time == 0
        assert summary.statistics.message_end_time == 599 * PERIOD_NS
        assert all(
            ci.compression == ("" if compression == "none" else compression)
            for ci in summary.chunk_indexes
        )
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
        msgs = list(reader.iter_messages(log_time_order=True))
        assert len(msgs) == 800
        assert [m.log_time for _, _, m in msgs] == sorted(m.log_time for _, _, m in msgs)
        rx = [m for _, c, m in msgs if c.topic == "/uav/4/rx"]
        assert [m.sequence for m in rx] == list(range(600))
        assert rx[5].publish_time == 5 * PERIOD_NS + 7
        part = list(
            reader.iter_messages(starting_at=100 * PERIOD_NS, ending_before=200 * PERIOD_NS)
        )
        assert len(part) == 100 + 33  # every rx + states at k % 3 == 0 in [100, 200)
        assert [m.name for m in reader.iter_metadata()] == ["run"]
    with path.open("rb") as f:
        plain = list(NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))
    assert [m.data for _, _, m in plain] == [m.data for _, _, m in msgs]


def test_merge_copy_path_equals_a_stable_sort_and_foreign_files_still_merge(
    tmp_path: Path,
) -> None:
    from mcap.reader import SeekingReader
    from mcap.writer import Writer

    paths = [tmp_path / f"uav{i}.mcap" for i in (1, 2, 3)]
    for i, p in enumerate(paths, start=1):
        _write_onboard_log(p, i, 300)
    # a foreign onboard log (mcap's own writer, its own channel ids) forces the slow path
    foreign = tmp_path / "uav4.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("scenario", {"name": "unit", "toml": ""})
        cid = w.register_channel("/uav/4/tx", MAVLINK_ENCODING, 0, {"dialect": "mavguard"})
        for k in range(0, 300, 3):
            w.add_message(cid, log_time=k * PERIOD_NS, data=b"\xfd" + bytes(k % 7), publish_time=0)
        w.finish()

    def expected(inputs: list[Path]) -> list[tuple[str, int, bytes]]:
        rows = []
        for idx, p in enumerate(inputs):
            rows += [
                (m.log_time_ns, idx, n, m.topic, m.data) for n, m in enumerate(read_capture(p))
            ]
        return [(t, log, d) for log, _i, _n, t, d in sorted(rows)]

    for inputs in (paths, [*paths, foreign]):
        out = tmp_path / f"merged{len(inputs)}.mcap"
        result = merge(inputs, out)
        got = [(m.topic, m.log_time_ns, m.data) for m in read_capture(out)]
        assert got == expected(inputs) and result.messages == len(got)
        with out.open("rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            assert summary.statistics.message_count == len(got)
            assert sum(1 for _ in reader.iter_messages()) == len(got)
            topics = {c.topic for c in summary.channels.values()}
            ids_fixed = all(c.id == topic_channel_id(c.topic) for c in summary.channels.values())
        assert GRAPH_TOPIC in topics and ("/uav/4/tx" in topics) == (len(inputs) == 4)
        assert ids_fixed, "fixed topic ids survive both merge paths"


def test_a_killed_recorder_leaves_a_readable_file_missing_under_half_a_second(
    tmp_path: Path,
) -> None:
    """What is on disk while recording (as after kill -9) reads back up to the last
    0.5 s: every tick flushes finished chunks, and chunks close after 0.5 s of log time."""
    path = tmp_path / "live.mcap"
    mav = common.MAVLink(None, 2, 1)
    rec = Recorder(path, metadata={"scenario": {"name": "kill", "toml": ""}})
    frame = mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav)
    for k in range(151):  # 3 s at 50 Hz; the tick-150 message starts a new tick
        t_ns = k * PERIOD_NS
        for _ in range(3):
            rec.frame(uav_topic(2, "rx"), frame, t_ns, t_ns)
        rec.json(uav_topic(2, "state"), state_json(2, k, t_ns, [k, 0, 0, 0]), t_ns)
    on_disk = path.read_bytes()  # the process "dies" here: no close()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(on_disk)
    info = CaptureContents(cut)
    msgs = list(read_capture(cut, info))
    assert not info.complete and info.metadata["scenario"]["name"] == "kill"
    last_s = max(m.log_time_ns for m in msgs) / 1e9
    assert last_s >= 3.0 - 0.5 - 0.02, f"lost {3.0 - last_s:.2f} s"
    rec.close()
    done = CaptureContents(path)
    assert len(list(read_capture(path, done))) == 151 * 4 and done.complete


_KILLED_WRITER = """
import sys, time
from pymavlink.dialects.v20 import common
from bridge.recorder import Recorder, state_json, uav_topic
mav = common.MAVLink(None, 2, 1)
frame = mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav)
rec = Recorder(sys.argv[1], metadata={"scenario": {"name": "kill", "toml": ""}})
for k in range(151):  # 3 s at 50 Hz
    t_ns = k * 20_000_000
    rec.frames(uav_topic(2, "rx"), [frame] * 3, t_ns, t_ns)
    rec.state(uav_topic(2, "state"), 2, k, t_ns, [k, 0.0, 0.0, 0.0], t_ns)
print("written", flush=True)
time.sleep(60)  # killed here, never closed
"""


@pytest.mark.slow
def test_a_recorder_process_killed_with_sigkill_loses_at_most_half_a_second(
    tmp_path: Path,
) -> None:
    """A real kill -9 of a recording process: the file reads back up to 0.5 s before the
    end (finished chunks are written to the OS at once; only the open chunk is lost)."""
    import os
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.mcap"
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "written"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
    info = CaptureContents(path)
    msgs = list(read_capture(path, info))
    assert not info.complete and info.metadata["scenario"]["name"] == "kill"
    last_s = max(m.log_time_ns for m in msgs) / 1e9
    assert last_s >= 3.0 - 0.5 - 0.02, f"lost {3.0 - last_s:.2f} s"
    ticks = sorted({m.log_time_ns for m in msgs})
    assert ticks == [k * PERIOD_NS for k in range(len(ticks))]  # no hole before the cut
    assert len(msgs) == 4 * len(ticks)  # whole ticks: chunks close only between ticks


def test_software_versions_equal_importlib_metadata() -> None:
    """The versions read from the .dist-info names are what importlib.metadata says."""
    from importlib import metadata

    from bridge.provenance import software_versions

    versions = software_versions()
    for dist in ("mavguard", "pymavlink", "eclipse-zenoh", "mcap", "numpy", "scipy"):
        assert versions[dist] == metadata.version(dist)


@pytest.mark.parametrize("encoder", ["orjson", "template"])
def test_recorded_state_and_residual_bodies_hold_the_generic_json_content(
    tmp_path: Path, encoder: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whichever encoder the recorder uses, a body decodes to exactly the floats of
    state_json / residual_json (the template encoder also gives the very bytes)."""
    import numpy as np

    import bridge.recorder as recorder

    if encoder == "orjson":
        pytest.importorskip("orjson")
    else:
        monkeypatch.setattr(recorder, "_fast_dumps", None)
    rng = np.random.default_rng(11)
    path = tmp_path / f"{encoder}.mcap"
    want_state, want_res = [], []
    encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    with Recorder(path, metadata={}) as rec:
        k = 0
        for n in (4, 6):
            for scale in (1e-300, 1e-9, 1e-5, 1.0, 1e7, 1e17, 1e300):
                for _ in range(5):
                    x = rng.normal(size=n) * scale
                    t_ns = k * PERIOD_NS + 7
                    rec.state(uav_topic(3, "state"), np.int64(3), k, t_ns, x, t_ns)
                    want_state.append(encode(state_json(3, k, t_ns, x)))
                    res = SimpleNamespace(
                        suspect=np.int64(2), statistic=abs(x[0]), threshold=scale * 2.5
                    )
                    rec.residuals(uav_topic(3, "residual"), 3, k, t_ns, [res], t_ns)
                    want_res.append(encode(residual_json(3, k, t_ns, res)))
                    k += 1
    got = {"state": [], "residual": []}
    for m in read_capture(path):
        got[topic_family(m.topic)].append(m.data)
    for family, want in (("state", want_state), ("residual", want_res)):
        assert len(got[family]) == len(want)
        for data, ref in zip(got[family], want, strict=True):
            body = json.loads(data)
            assert body == json.loads(ref)
            assert [type(v) for v in body.values()] == [type(v) for v in json.loads(ref).values()]
            jsonschema.validate(body, SCHEMAS[family])
            if encoder == "template":
                assert data == ref.encode()


def test_the_merge_locates_every_chunk_of_an_onboard_log_through_its_indexes(
    tmp_path: Path,
) -> None:
    """The merge's fast path (tick groups cut from the records ``index_plan`` locates) takes
    every complete chunk a Recorder writes, definitions inside included, and cuts the same
    groups as the record walk; the walk would give the same capture, only slower."""
    from bridge.mcap_reader import chunk_data, tolerant_records
    from bridge.merge import _chunk_groups, _groups_from_indexes

    path = tmp_path / "uav2.mcap"
    _write_onboard_log(path, 2, 600)
    chunks: list[tuple[bytes, list[bytes] | None]] = []

    def grab(record, _info, _wanted, indexes):  # type: ignore[no-untyped-def]
        chunks.append((chunk_data(record), indexes))
        return iter(())

    for _ in tolerant_records(path, CaptureContents(path), None, indexed=grab):
        pass
    assert len(chunks) > 3 and all(idx for _, idx in chunks)
    fast_info, walk_info = CaptureContents(path), CaptureContents(path)
    for buf, idx in chunks:
        fast = _groups_from_indexes(buf, fast_info, idx)
        assert fast is not None, "a chunk fell back to the record walk"
        walked = list(_chunk_groups(b"", walk_info, None, buf))
        assert [(g[0], g[2], g[3]) for g in fast] == [(g[0], g[2], g[3]) for g in walked]
        assert [[type(d).__name__ for d in g[1]] for g in fast] == \
            [[type(d).__name__ for d in g[1]] for g in walked]
