"""bridge.mcap_io.dispatch_selected (replay's reader) against the plain sequential reader,
on a real capture and on copies cut at several points."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run

from bridge.mcap_io import CaptureContents, dispatch_selected, read_capture, read_selected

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
