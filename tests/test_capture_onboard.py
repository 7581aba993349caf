"""The onboard recorder's chunk building: records and indexes built at once per chunk."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader
from pymavlink.dialects.v20 import common

from bridge.recorder import (
    CaptureContents,
    CaptureError,
    Recorder,
    _message_records,
    read_capture,
    state_json,
    uav_topic,
)

PERIOD_NS = 20_000_000
_HEAD = struct.Struct("<BQHIQQ")


def test_message_records_equal_records_packed_one_by_one() -> None:
    """Heads, data, sequences and the per-channel index of _message_records are what a
    message-by-message struct.pack writer gives, for runs mixed over channels."""
    rng = random.Random(3)
    bodies: list[bytes] = []
    runs: list[int] = []
    want = b""
    want_index: dict[int, list[int]] = {}
    seqs: dict[int, int] = {}
    base = 57
    at = base
    for k in range(300):
        cid = rng.choice([17, 18, 2, 4095, 700])
        count = rng.choice([1, 1, 2, 5, 15])
        log_ns = k * PERIOD_NS + rng.randrange(3)
        pub_ns = 1_700_000_000_000_000_000 + rng.randrange(1 << 40)
        seq0 = seqs.get(cid, (1 << 32) - 3 if cid == 700 else 0)  # 700: sequence wraps
        runs += (cid, seq0, log_ns, pub_ns, count)
        for i in range(count):
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
            bodies.append(data)
            want += _HEAD.pack(5, 22 + len(data), cid, (seq0 + i) % (1 << 32), log_ns, pub_ns)
            want += data
            want_index.setdefault(cid, []).extend((log_ns, at))
            at += 31 + len(data)
        seqs[cid] = seq0 + count
    built = _message_records(bodies, [len(b) for b in bodies], runs, base)
    assert built.records == want
    assert built.channels == sorted(want_index)
    entries = built.index.tobytes()
    for cid, a, b in zip(built.channels, built.cuts, built.cuts[1:], strict=False):
        flat = want_index[cid]
        assert entries[16 * a : 16 * b] == struct.pack(f"<{len(flat)}Q", *flat)
    logs = [runs[i + 2] for i in range(0, len(runs), 5)]
    assert (built.start_ns, built.end_ns) == (min(logs), max(logs))
    with pytest.raises(CaptureError):
        _message_records([b"x"], [1], [17, 0, -1, 0, 1], 0)


def _record(path: Path, *, background: bool, foreign_every: int = 0) -> None:
    mav = common.MAVLink(None, 3, 1)
    frames = [mav.heartbeat_encode(2, 0, 0, 0, k % 5).pack(mav) for k in range(4)]
    with Recorder(
        path, metadata={"run": {"id": "x"}}, chunk_size=2048, background_compression=background
    ) as rec:
        for k in range(400):
            t_ns = k * PERIOD_NS
            rec.frames(uav_topic(3, "rx"), frames[: 1 + k % 4], t_ns, t_ns + 5)
            tx = bytearray(frames[k % 4])  # a bytes-like frame is copied when recorded
            rec.frame(uav_topic(3, "tx"), tx, t_ns, t_ns + 6)  # type: ignore[arg-type]
            tx[0] = 0
            rec.state(uav_topic(3, "state"), 3, k, t_ns, [0.5 * k, 1.0, -2.0, 0.25], t_ns)
            if foreign_every and k % foreign_every == 0:
                rec.add_raw("/uav/3/report", "json", None, {}, b'{"k":%d}' % k, t_ns, t_ns)
            if k == 200:
                rec.json(uav_topic(3, "decision"), {"observer": 3, "tick": k, "t_s": 4.0,
                                                    "event": "ready"}, t_ns)  # fmt: skip


@pytest.mark.parametrize("foreign_every", [0, 7])
def test_direct_and_writer_chunk_paths_hold_the_same_messages(
    tmp_path: Path, foreign_every: int
) -> None:
    """Chunks emitted directly (an onboard log) and through the writer's own chunk (with
    background compression) hold the same messages in the same order, read back by the
    mcap library's seeking and non-seeking readers with CRCs checked."""
    direct, writer = tmp_path / "direct.mcap", tmp_path / "writer.mcap"
    _record(direct, background=False, foreign_every=foreign_every)
    _record(writer, background=True, foreign_every=foreign_every)
    got = {}
    for path in (direct, writer):
        with path.open("rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            assert len(summary.chunk_indexes) > 10
            # the chunk closes after the record (message, channel or schema) that fills it
            assert all(ci.uncompressed_size <= 2048 + 400 for ci in summary.chunk_indexes)
            by_time = [(c.topic, m.log_time, m.sequence) for _, c, m in reader.iter_messages()]
        with path.open("rb") as f:
            plain = NonSeekingReader(f, validate_crcs=True)
            rows = [
                (c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in plain.iter_messages(log_time_order=False)
            ]
        assert sorted(by_time, key=lambda r: r[1]) == [(t, lt, s) for t, lt, _p, s, _d in rows]
        assert summary.statistics.message_count == len(rows)
        got[path] = rows
    assert got[direct] == got[writer]
    rows = got[direct]
    extra = 400 // foreign_every + 1 if foreign_every else 0
    assert len(rows) == sum(1 + k % 4 for k in range(400)) + 2 * 400 + 1 + extra
    tx = [r for r in rows if r[0] == "/uav/3/tx"]
    assert [r[3] for r in tx] == list(range(400)) and tx[7][2] == 7 * PERIOD_NS + 6
    mav = common.MAVLink(None, 3, 1)
    frames = [mav.heartbeat_encode(2, 0, 0, 0, k % 5).pack(mav) for k in range(4)]
    assert [r[4] for r in tx] == [frames[k % 4] for k in range(400)]  # copied, not aliased


def test_a_bad_time_raises_at_the_call_and_the_log_stays_usable(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with Recorder(path, metadata={}) as rec:
        rec.frame(uav_topic(1, "tx"), b"\xfd\x01", 0, 0)
        with pytest.raises(CaptureError):
            rec.frame(uav_topic(1, "tx"), b"\xfd\x02", 0, -1)
        with pytest.raises(CaptureError):
            rec.frames(uav_topic(1, "rx"), [b"\xfd\x03"], PERIOD_NS, 1 << 64)
        with pytest.raises(CaptureError):
            rec.frame(uav_topic(1, "tx"), b"\xfd\x04", -PERIOD_NS, 0)
        rec.frames(uav_topic(1, "rx"), [b"\xfd\x05", b"\xfd\x06"], 2 * PERIOD_NS, 9)
    info = CaptureContents(path)
    assert [(m.topic, m.data) for m in read_capture(path, info)] == [
        ("/uav/1/tx", b"\xfd\x01"),
        ("/uav/1/rx", b"\xfd\x05"),
        ("/uav/1/rx", b"\xfd\x06"),
    ]
    assert info.complete


def test_ctrl_c_inside_the_recording_still_finishes_the_file(tmp_path: Path) -> None:
    """KeyboardInterrupt in the recording loop: the with block closes the recorder, so the
    summary and index are written and the open chunk is kept."""
    path = tmp_path / "int.mcap"
    with pytest.raises(KeyboardInterrupt), Recorder(path, metadata={}) as rec:
        for k in range(100):
            t_ns = k * PERIOD_NS
            rec.json(uav_topic(2, "state"), state_json(2, k, t_ns, [k, 0, 0, 0]), t_ns)
            if k == 60:
                raise KeyboardInterrupt
    with path.open("rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 61


def test_definitions_count_towards_the_chunk_size(tmp_path: Path) -> None:
    """A channel and schema met by add_raw fill the open chunk like messages do."""
    from mcap.records import Schema

    path = tmp_path / "defs.mcap"
    schema = Schema(id=0, name="big", encoding="jsonschema", data=b" " * 400)
    with Recorder(path, metadata={}, chunk_size=300) as rec:
        rec.add_raw("/uav/1/report", "json", schema, {}, b"{}", 0, 0)
        for _ in range(6):
            rec.frame(uav_topic(1, "tx"), b"\xfd" * 20, 0, 0)
    with path.open("rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    assert summary is not None
    # the first chunk (schema, channel and one message) is already over 300 bytes
    first = summary.chunk_indexes[0]
    assert first.message_end_time == 0 and first.uncompressed_size < 400 + 300
    assert sum(len(ci.message_index_offsets) for ci in summary.chunk_indexes[:1]) == 1
