"""The capture merged while the agents fly (bridge.live_merge): real writer processes,
real MCAP files, a real SIGKILL; the result is the end-of-run merge's, byte for byte."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest
from mcap.writer import Writer

from bridge.live_merge import LiveMerge, lower_thread_priority
from bridge.mcap_format import CaptureTruncatedWarning
from bridge.mcap_reader import CaptureContents, GrowingFile, read_capture
from bridge.merge import merge
from bridge.recorder import MAVLINK_ENCODING

ROOT = Path(__file__).resolve().parent.parent
METADATA = {"scenario": {"name": "live", "toml": ""}}

# An agent-like writer: ticks of frames, a state and residual-like JSON, paced in wall
# time so that the live merge meets the log while it grows; "hang" keeps the process
# alive (unclosed log) until it is killed.
_WRITER = """
import sys, time
from types import SimpleNamespace
from pymavlink.dialects.v20 import common
from bridge.recorder import Recorder, uav_topic
path, agent, ticks = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
pause, hang = float(sys.argv[4]), sys.argv[5] == "hang"
mav = common.MAVLink(None, agent, 1)
meta = {"scenario": {"name": "live", "toml": ""}, "agent": {"id": str(agent)}}
rec = Recorder(path, metadata=meta)
print("open", flush=True)
for k in range(ticks):
    t_ns = k * 20_000_000
    frame = mav.local_position_ned_encode(k, 0.1 * k, agent, 0, 0, 0, 0).pack(mav)
    rec.frames(uav_topic(agent, "tx"), [frame], t_ns, t_ns + 7)
    rec.frames(uav_topic(agent, "rx"), [frame[:-2] + bytes([k % 251, agent]), frame], t_ns, t_ns)
    rec.state(uav_topic(agent, "state"), agent, k, t_ns, [0.5 * k, 1.0, -0.25 * k, 0.0], t_ns)
    rs = [SimpleNamespace(suspect=agent % 3 + 1, statistic=0.01 * k, threshold=2.5)]
    rec.residuals(uav_topic(agent, "residual"), agent, k, t_ns, rs, t_ns)
    if pause:
        time.sleep(pause)
print("written", flush=True)
if hang:
    time.sleep(60)  # killed here, never closed
rec.close()
"""


def _writer(path: Path, agent: int, ticks: int, pause: float, hang: bool = False,
            ) -> subprocess.Popen[str]:  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path), str(agent), str(ticks), str(pause),
         "hang" if hang else "close"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "open"
    return proc


def _stop(procs: list[subprocess.Popen[str]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=10)
        if p.stdout is not None:
            p.stdout.close()


def _finished_logs(tmp_path: Path, ticks: int, agents: tuple[int, ...] = (1, 2)) -> list[Path]:
    """Onboard logs written to their end (closed) by one writer process per agent."""
    logs = [tmp_path / f"uav-{i}.mcap" for i in agents]
    procs = [_writer(p, i, ticks, 0.0) for i, p in zip(agents, logs, strict=True)]
    try:
        for p in procs:
            assert p.wait(timeout=30) == 0
    finally:
        _stop(procs)
    return logs


def test_a_growing_file_waits_for_what_the_writer_appends_and_reads_a_cut_as_cut(
    tmp_path: Path,
) -> None:
    path = tmp_path / "growing.bin"
    path.write_bytes(b"head")
    ended = threading.Event()
    got: list[bytes] = []

    def read() -> None:
        with GrowingFile(path, ended, poll_s=0.005) as f:
            got.append(f.read(4))
            got.append(f.read(10))  # waits for the two appends below
            got.append(f.read(100))  # the writer ends after 3 more bytes: a short read
            got.append(f.read(1))

    reader = threading.Thread(target=read)
    reader.start()
    with path.open("ab", buffering=0) as w:
        time.sleep(0.05)
        w.write(b"01234")
        time.sleep(0.05)
        assert len(got) < 2, "a read returned before the writer had appended enough"
        w.write(b"56789")
        w.write(b"abc")
    time.sleep(0.05)
    assert reader.is_alive(), "a short read did not wait for the writer"
    ended.set()
    reader.join(5)
    assert not reader.is_alive()
    assert got == [b"head", b"0123456789", b"abc", b""]


def test_the_live_merge_of_logs_being_written_is_the_merge_afterwards_byte_for_byte(
    tmp_path: Path,
) -> None:
    """Three writer processes log 4 s of ticks (8 chunks each) over ~0.6 s of wall time
    while the live merge follows them; one is killed with SIGKILL halfway through its
    sleep, so its log is cut. The capture equals ``merge`` of the logs as they were left,
    and the cut log is warned about by both."""
    logs = [tmp_path / f"uav-{i}.mcap" for i in (1, 2, 3)]
    procs = [_writer(logs[0], 1, 200, 0.003), _writer(logs[1], 2, 200, 0.003),
             _writer(logs[2], 3, 120, 0.003, hang=True)]  # fmt: skip
    try:
        live = LiveMerge(logs, tmp_path / "capture.mcap", metadata=lambda: METADATA)
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "written"
        os.kill(procs[2].pid, signal.SIGKILL)
        for p in procs[:2]:
            assert p.wait(timeout=30) == 0
    finally:
        _stop(procs)
    with pytest.warns(CaptureTruncatedWarning, match="uav-3"):
        result = live.finish()
    assert live.how == "live", live.how
    assert result.out == tmp_path / "capture.mcap" and not live.part.exists()
    assert result.truncated == (logs[2],) and result.inputs == 3 and result.out_of_order == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CaptureTruncatedWarning)
        again = merge(logs, tmp_path / "again.mcap", metadata=METADATA)
    assert (tmp_path / "capture.mcap").read_bytes() == (tmp_path / "again.mcap").read_bytes()
    assert again.messages == result.messages
    info = CaptureContents(result.out)
    msgs = list(read_capture(result.out, info))
    assert info.complete and len(msgs) == result.messages
    last = {a: max(m.log_time_ns for m in msgs if m.topic == f"/uav/{a}/state") for a in (1, 2, 3)}
    assert last[1] == last[2] == 199 * 20_000_000
    # the killed writer never closed its log: its open chunk (at most 0.5 s) is lost
    assert 119 * 20_000_000 - 500_000_000 <= last[3] < 119 * 20_000_000
    assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)


def test_the_live_thread_copies_finished_logs_whole_on_its_own(tmp_path: Path) -> None:
    """Logs that are complete before the live merge starts are copied to their footers by
    the live thread alone (``finish`` has nothing left to copy)."""
    logs = _finished_logs(tmp_path, 60)
    live = LiveMerge(logs, tmp_path / "capture.mcap", metadata=METADATA)
    deadline = time.monotonic() + 20
    while not live.copied_all and time.monotonic() < deadline:
        time.sleep(0.01)
    assert live.copied_all, "the live thread did not finish the finished logs in 20 s"
    result = live.finish()
    assert live.how == "live" and result.messages == 2 * 60 * 5 and not result.truncated


def test_a_log_the_live_copy_cannot_take_is_merged_at_the_end(tmp_path: Path) -> None:
    """A log not written by Recorder (mcap's own writer, its own channel ids) stops the
    live copy; finish() then merges every log afresh, as ``merge`` does."""
    (ours,) = _finished_logs(tmp_path, 30, (1,))
    foreign = tmp_path / "uav-2.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/uav/2/tx", MAVLINK_ENCODING, 0, {"dialect": "mavguard"})
        for k in range(30):
            w.add_message(cid, log_time=k * 20_000_000, data=b"\xfd" + bytes(k % 5),
                          publish_time=0)  # fmt: skip
        w.finish()
    live = LiveMerge([ours, foreign], tmp_path / "capture.mcap", metadata=METADATA)
    result = live.finish()
    assert live.how.startswith("merged at the end (the live copy failed"), live.how
    again = merge([ours, foreign], tmp_path / "again.mcap", metadata=METADATA)
    assert result.messages == again.messages == 30 * 5 + 30
    assert (tmp_path / "capture.mcap").read_bytes() == (tmp_path / "again.mcap").read_bytes()
    assert not live.part.exists()


def test_a_missing_log_is_warned_about_and_skipped(tmp_path: Path) -> None:
    (ours,) = _finished_logs(tmp_path, 30, (1,))
    live = LiveMerge([ours, tmp_path / "uav-2.mcap"], tmp_path / "capture.mcap",
                     metadata=METADATA)  # fmt: skip
    with pytest.warns(CaptureTruncatedWarning, match="uav-2.mcap is missing"):
        result = live.finish()
    assert live.how == "live" and result.inputs == 1 and result.messages == 30 * 5

    # a log left empty (its agent killed before the header) is skipped, not taken for late
    (tmp_path / "uav-4.mcap").write_bytes(b"")
    live = LiveMerge([ours, tmp_path / "uav-4.mcap"], tmp_path / "capture1.mcap",
                     metadata=METADATA)  # fmt: skip
    with pytest.warns(CaptureTruncatedWarning, match="uav-4.mcap is empty"):
        result = live.finish()
    assert live.how == "live" and result.inputs == 1

    # a log that turns up after the live copy started is not left out
    late = tmp_path / "uav-3.mcap"
    live = LiveMerge([ours, late], tmp_path / "capture2.mcap", metadata=METADATA)
    deadline = time.monotonic() + 20
    while not live.copied_all and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _finished_logs(tmp_path, 20, (3,)) == [late]
    result = live.finish()
    assert live.how == "merged at the end (uav-3.mcap appeared after the start)", live.how
    assert result.inputs == 2 and result.messages == 30 * 5 + 20 * 5


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policies")
def test_the_live_thread_asks_for_the_lowest_priority_and_leaves_the_caller_alone() -> None:
    seen: list[tuple[str, int]] = []

    def probe() -> None:
        how = lower_thread_priority()
        seen.append((how, os.sched_getscheduler(0)))

    before = os.sched_getscheduler(0)
    t = threading.Thread(target=probe)
    t.start()
    t.join(5)
    how, policy = seen[0]
    assert how in ("idle", "nice 19")
    assert how != "idle" or policy == os.SCHED_IDLE
    assert os.sched_getscheduler(0) == before, "the caller's policy changed"


def test_mavguard_merge_rebuilds_the_capture_from_a_runs_onboard_logs(tmp_path: Path) -> None:
    """What a user does when the launcher was killed: ``mavguard merge DIR``."""
    logs = _finished_logs(tmp_path, 40)

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "tools.cli", "merge", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)  # fmt: skip

    done = cli(str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "merged 2 onboard logs: 400 messages" in done.stdout
    again = merge(logs, tmp_path / "again.mcap")
    assert (tmp_path / "capture.mcap").read_bytes() == (tmp_path / "again.mcap").read_bytes()
    assert again.messages == 400
    refused = cli(str(tmp_path))
    assert refused.returncode == 2 and "exists (--force overwrites it)" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    assert cli(str(tmp_path), "--force").returncode == 0
    (tmp_path / "empty").mkdir()
    empty = cli(str(tmp_path / "empty"))
    assert empty.returncode == 2 and "no onboard logs" in empty.stderr


def test_mavguard_merge_skips_an_empty_log_and_names_the_runs_missing_ones(
    tmp_path: Path,
) -> None:
    """An agent killed before its log's header leaves an empty file; an agent whose log was
    lost leaves none: the merge takes the others and says so (the scenario names the
    agents)."""
    from tools.scenario import dump_toml, load_scenario, scenario_table

    _finished_logs(tmp_path, 30, (1, 2))
    (tmp_path / "uav-3.mcap").write_bytes(b"")
    table = scenario_table(load_scenario("hexagon"))
    table["swarm"].update(agents=4, formation="circle")
    (tmp_path / "scenario.toml").write_text(dump_toml(table))
    done = subprocess.run([sys.executable, "-m", "tools.cli", "merge", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "merged 2 onboard logs: 300 messages" in done.stdout
    assert "uav-3.mcap is empty or not an MCAP file: skipped" in done.stderr
    assert "uav-4.mcap is missing" in done.stderr
    with pytest.warns(CaptureTruncatedWarning, match="uav-3.mcap is empty"):
        result = merge([tmp_path / f"uav-{i}.mcap" for i in (1, 2, 3)], tmp_path / "c.mcap")
    assert result.inputs == 2
