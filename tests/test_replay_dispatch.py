"""bridge.mcap_dispatch.dispatch_selected (replay's reader) against the plain sequential reader,
on a real capture and on copies cut at several points."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run

from bridge.mcap_dispatch import dispatch_selected, read_selected
from bridge.mcap_reader import CaptureContents, read_capture

WANTED = frozenset({"/uav/1/rx", "/uav/1/state", "/uav/3/rx", "/uav/3/truth"})


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SIGNED_REMOVAL) / "capture.mcap"


def _dispatched(path: Path) -> tuple[list[tuple[str, int, bytes]], CaptureContents]:
    info = CaptureContents(path)
    got: list[tuple[str, int, bytes]] = []

    def select(channel):  # one handler per wanted channel
        if channel.topic not in WANTED:
            return None
        topic = channel.topic
        return lambda log_ns, data: got.append((topic, log_ns, data))

    dispatch_selected(path, info, select)
    return got, info


@pytest.mark.parametrize("cut", [None, 0.6, 0.25, 0.97])
def test_dispatch_gives_what_the_sequential_reader_gives(
    capture: Path, tmp_path: Path, cut
) -> None:
    path = capture
    if cut is not None:
        data = capture.read_bytes()
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[: int(len(data) * cut)])
    plain_info = CaptureContents(path)
    plain = list(read_capture(path, plain_info))
    want = [(m.topic, m.log_time_ns, m.data) for m in plain if m.topic in WANTED]
    got, info = _dispatched(path)
    assert want and got == want
    assert info.messages == len(plain) and info.complete == plain_info.complete
    assert info.complete == (cut is None) and bool(info.error) == (cut is not None)
    per_topic = Counter(m.topic for m in plain)
    assert {info.channels[c].topic: n for c, n in info.counts.items()} == per_topic
    # read_selected is the same walk
    sel_info = CaptureContents(path)
    topics = {cid: ch.topic for cid, ch in plain_info.channels.items()}
    sel = [
        (topics[cid], log_ns, data)
        for cid, log_ns, data in read_selected(path, sel_info, lambda ch: ch.topic in WANTED)
    ]
    assert sel == want and sel_info.counts == info.counts


def _chunks_with_indexes(path: Path) -> list[tuple[bytes, list[bytes] | None]]:
    """(uncompressed chunk, its message index bodies) for every chunk of ``path``."""
    from bridge.mcap_reader import chunk_data, tolerant_records

    found: list[tuple[bytes, list[bytes] | None]] = []

    def grab(record, _info, _wanted, indexes):
        found.append((chunk_data(record), indexes))
        return iter(())

    for _ in tolerant_records(path, CaptureContents(path), None, indexed=grab):
        pass
    return found


def test_the_message_indexes_locate_the_chunks_and_odd_ones_are_refused(capture: Path) -> None:
    """Replay's fast path: a chunk is located through its message indexes (every chunk of
    a capture, definitions between the messages included); indexes that do not describe
    the chunk exactly give None and the caller walks the records."""
    import struct

    from bridge.mcap_reader import index_plan

    chunks = _chunks_with_indexes(capture)
    plans = [(buf, idx, index_plan(buf, idx)) for buf, idx in chunks if idx]
    assert plans and all(p is not None for _, _, p in plans)
    assert any(p[5] for _, _, p in plans)  # a chunk with channel definitions in it
    for buf, _, (per_channel, cids, logs, starts, stops, definitions) in plans:
        assert sum(n for n, _ in per_channel.values()) == len(cids)
        # messages and definitions tile the chunk exactly
        spans = sorted([(int(a) - 31, int(b)) for a, b in zip(starts, stops, strict=True)]
                       + [(off, end) for off, _, _, end in definitions])
        assert spans[0][0] == 0 and spans[-1][1] == len(buf)
        assert all(a[1] == b[0] for a, b in zip(spans[:-1], spans[1:], strict=True))
        assert (logs[1:] >= logs[:-1]).all()
    buf, idx, _ = plans[len(plans) // 2]
    assert index_plan(buf, idx[1:]) is None  # a channel left out: its messages in the gaps
    cid, size = struct.unpack_from("<HI", idx[0])
    log, off = struct.unpack_from("<QQ", idx[0], 6)
    shifted = idx[0][:6] + struct.pack("<QQ", log, off + 1) + idx[0][22:]
    assert index_plan(buf, [shifted, *idx[1:]]) is None


@pytest.mark.parametrize("where", ["select", "handler", "on_chunk"])
@pytest.mark.parametrize("error", [OSError(28, "No space left on device"),
                                   ValueError("a bug of the caller")])
def test_an_error_of_the_callers_callback_is_raised_as_itself_not_a_corrupt_capture(
    capture: Path, where: str, error: Exception
) -> None:
    """A publisher's socket error (OSError) or a config error (ValueError) raised by a
    callback used to end the walk as 'corrupt after N messages' and the replay exited 0."""
    info = CaptureContents(capture)
    calls = Counter[str]()

    def fail(what: str) -> None:
        calls[what] += 1
        if what == where and calls[what] == 3:
            raise error

    def select(channel):
        fail("select")
        return (lambda log_ns, data: fail("handler")) if channel.topic in WANTED else None

    def on_chunk(*_):
        fail("on_chunk")

    with pytest.raises(type(error)) as raised:
        dispatch_selected(capture, info, select, on_chunk if where == "on_chunk" else None)
    assert raised.value is error
    assert info.error == "" and calls[where] == 3
