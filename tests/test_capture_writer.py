"""The MCAP writer's bulk paths: copied groups indexed per chunk, background compression."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from mcap.reader import SeekingReader

from bridge.mcap_format import MSG_RECORD
from bridge.mcap_writer import McapWriter

PERIOD_NS = 20_000_000


def _record(cid: int, seq: int, log_ns: int, data: bytes) -> bytes:
    return MSG_RECORD.pack(0x05, 22 + len(data), cid, seq, log_ns, log_ns + 1) + data


def _write(path: Path, *, background: bool, compression: str) -> None:
    with path.open("wb", buffering=0) as f:
        w = McapWriter(
            f, compression=compression, chunk_size=2000, library="test", background=background
        )
        w.add_metadata("run", {"id": "x"})
        for cid in (20, 21, 22):
            w.register_channel(f"/uav/1/t{cid}", "mavlink2", 0, {}, channel_id=cid)
        seqs = {20: 0, 21: 0}
        for k in range(300):
            t_ns = k * PERIOD_NS
            # a copied group of two channels, then (mixed into the same chunk) one message
            entries, blob = [], b""
            for cid in (20, 21, 20):
                entries += (cid, len(blob))
                blob += _record(cid, seqs[cid], t_ns, bytes([k % 251]) * (cid - 15))
                seqs[cid] += 1
            w.add_group(t_ns, blob, entries)
            if k % 3 == 0:
                w.add_message(22, t_ns, t_ns + 1, b"m%d" % k)
        w.finish()
        w.close_pool()


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_groups_and_messages_in_one_chunk_index_and_read_back(
    tmp_path: Path, compression: str
) -> None:
    fg, bg = tmp_path / "fg.mcap", tmp_path / "bg.mcap"
    _write(fg, background=False, compression=compression)
    _write(bg, background=True, compression=compression)
    assert fg.read_bytes() == bg.read_bytes()  # the worker changes when, not what
    reader = SeekingReader(io.BytesIO(fg.read_bytes()), validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 300 * 3 + 100
    assert summary.statistics.channel_message_counts == {20: 600, 21: 300, 22: 100}
    assert len(summary.chunk_indexes) > 5
    assert summary.statistics.message_end_time == 299 * PERIOD_NS
    msgs = list(reader.iter_messages(log_time_order=True))  # through the message indexes
    assert [m.log_time for _, _, m in msgs] == sorted(m.log_time for _, _, m in msgs)
    assert [m.sequence for _, c, m in msgs if c.id == 20] == list(range(600))
    assert [m.data for _, c, m in msgs if c.id == 22] == [b"m%d" % k for k in range(0, 300, 3)]
    part = list(reader.iter_messages(starting_at=100 * PERIOD_NS, ending_before=110 * PERIOD_NS))
    assert len(part) == 10 * 3 + 3  # ticks 100..109: three each, the singles at 102, 105, 108


def test_merge_of_a_log_cut_between_a_chunk_and_its_indexes_keeps_that_chunk(
    tmp_path: Path,
) -> None:
    """The merge locates messages with the message indexes after each chunk; a log cut
    just after a chunk (its indexes lost) is merged through the record walk instead."""
    import struct
    import warnings

    from bridge.mcap_format import CaptureTruncatedWarning
    from bridge.mcap_reader import read_capture
    from bridge.merge import merge
    from bridge.recorder import Recorder, uav_topic

    path = tmp_path / "uav-1.mcap"
    with Recorder(path, metadata={"scenario": {"name": "cut", "toml": ""}}) as rec:
        for k in range(200):
            t_ns = k * PERIOD_NS
            rec.frames(uav_topic(1, "tx"), [b"\xfd" + bytes([k % 200]) * 20] * 3, t_ns, t_ns)
            rec.state(uav_topic(1, "state"), 1, k, t_ns, [k * 0.5, 0.0, 1.0, 0.25], t_ns)
    data = path.read_bytes()
    off, chunk_ends = 8, []
    while off + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, off)
        off += 9 + length
        if opcode == 0x06:
            chunk_ends.append(off)
    assert len(chunk_ends) >= 3
    cut = tmp_path / "cut" / "uav-1.mcap"
    cut.parent.mkdir()
    cut.write_bytes(data[: chunk_ends[2]])  # three whole chunks, no index after the third
    kept = list(read_capture(cut))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CaptureTruncatedWarning)
        whole = merge([path], tmp_path / "whole.mcap")
        part = merge([cut], tmp_path / "part.mcap")
    assert whole.messages == 200 * 4 and part.truncated == (cut,)
    got = [(m.topic, m.log_time_ns, m.data) for m in read_capture(tmp_path / "part.mcap")]
    assert got == [(m.topic, m.log_time_ns, m.data) for m in kept] and len(got) == part.messages
    everything = [(m.topic, m.log_time_ns, m.data) for m in read_capture(tmp_path / "whole.mcap")]
    assert everything[: len(got)] == got
