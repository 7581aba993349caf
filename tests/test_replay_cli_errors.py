"""`mavguard replay`'s user mistakes and odd captures: one line on stderr, the right exit
status, never a traceback; a capture of a run cut short is not reported as all fine."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from capture_runs import swarm_run

from tools.cli import main

SMALL = """\
name = "replay-errors"
description = "a short attack-free UDP run: the capture the replay error tests misuse"
duration_s = 1.0
rate_hz = 50
seed = 5
clock = "lockstep"
transport = "udp"

[swarm]
agents = 6
graph = "cycle"
formation = "hexagon"
"""
TICKS = 50
"""round(duration_s * rate_hz) of SMALL"""


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "replay-errors", SMALL) / "capture.mcap"


@pytest.fixture
def receiver() -> Iterator[tuple[socket.socket, int]]:
    """A UDP socket bound to a free loopback port, and the port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.0)
    try:
        yield sock, sock.getsockname()[1]
    finally:
        sock.close()


def _drain(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recv(65536)
        except BlockingIOError:
            return n
        n += 1


def _replay(capture: Path, out: Path, *extra: str) -> int:
    return main(["replay", str(capture), "--out", str(out), "--progress", "off", *extra])


def _one_error(err: str, status_line: str = "mavguard: error: ") -> str:
    """The single error line of ``err`` (no traceback)."""
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith(status_line)]
    assert len(lines) == 1, err
    return lines[0]


def _scenario_file(tmp_path: Path, old: str, new: str) -> Path:
    assert old in SMALL
    path = tmp_path / "other.toml"
    path.write_text(SMALL.replace(old, new))
    return path


# ----------------------------------------------------------------------- 1: publish URI


@pytest.mark.parametrize("port", ["99999", "0"])
def test_publish_port_out_of_range_is_a_config_error(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], port: str
) -> None:
    uri = f"udp:127.0.0.1:{port}"
    assert _replay(capture, tmp_path, "--rate", "50", "--publish", uri) == 2
    line = _one_error(capsys.readouterr().err)
    assert "..65535" in line and port in line  # attacks.endpoints.resolve_udp, shared
    assert not (tmp_path / "report.json").exists()


def test_publish_unresolvable_host_is_a_config_error_not_a_corrupt_capture(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    uri = "udp:bad host:14550"  # refused by the resolver itself: no DNS query leaves
    assert _replay(capture, tmp_path, "--rate", "50", "--publish", uri) == 2
    err = capsys.readouterr().err
    line = _one_error(err)
    assert "cannot resolve host 'bad host'" in line
    assert "corrupt" not in err and "incomplete" not in err
    assert not (tmp_path / "report.json").exists()


# ----------------------------------------------------------------- 2: a failing send


def test_a_send_that_fails_stops_the_replay_as_a_transport_error(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the loopback network's broadcast address resolves, but a socket without
    # SO_BROADCAST may not send to it: every sendto raises PermissionError, a real
    # OSError from the kernel (and nothing leaves loopback)
    uri = "udp:127.255.255.255:9"
    assert _replay(capture, tmp_path, "--rate", "1000", "--publish", uri) == 1
    err = capsys.readouterr().err
    line = _one_error(err)
    assert f"republishing to {uri} failed after 0 frames" in line
    assert "PermissionError" in line
    assert "corrupt" not in err and "incomplete" not in err
    assert not (tmp_path / "report.json").exists()


# ------------------------------------------------------- 3: a scenario that does not fit


@pytest.mark.parametrize(
    ("old", "new", "key", "given", "recorded"),
    [
        ('agents = 6\ngraph = "cycle"\nformation = "hexagon"',
         'agents = 30\ngraph = "cycle"\nformation = "circle"', "swarm.agents", "30", "6"),
        ("rate_hz = 50", "rate_hz = 1000000", "rate_hz", "1000000", "50"),
        ('formation = "hexagon"', 'formation = "hexagon"\naxes = 3', "swarm.axes", "3", "2"),
    ],
)
def test_scenario_with_other_agents_rate_or_axes_is_refused(
    capture: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    old: str,
    new: str,
    key: str,
    given: str,
    recorded: str,
) -> None:
    other = _scenario_file(tmp_path, old, new)
    assert _replay(capture, tmp_path / "out", "--scenario", str(other)) == 2
    line = _one_error(capsys.readouterr().err)
    assert f"{key} = {given}," in line and f"{key} = {recorded}" in line
    assert str(other) in line
    assert not (tmp_path / "out" / "report.json").exists()


def test_scenario_with_other_graph_warns_for_a_udp_capture(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = _scenario_file(tmp_path, 'graph = "cycle"', 'graph = "complete"')
    assert _replay(capture, tmp_path / "out", "--scenario", str(other)) == 0
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ln.startswith("mavguard: warning: ")]
    assert len(line) == 1, err
    assert "with 9 edge(s) the capture's (cycle) lacks, e.g. 1-3" in line[0]
    assert "recorded over UDP" in line[0]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["agents"] == [1, 2, 3, 4, 5, 6]


@pytest.mark.parametrize(("old", "new"), [
    # a path drops edge 1-6 of the cycle: every frame it needs was recorded
    ('graph = "cycle"', "edges = [[1,2],[2,3],[3,4],[4,5],[5,6]]"),
    ("seed = 5", "seed = 5"),  # the capture's own scenario, given again
])
def test_a_scenario_the_capture_has_every_frame_for_replays_without_warning(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str
) -> None:
    other = _scenario_file(tmp_path, old, new)
    assert _replay(capture, tmp_path / "out", "--scenario", str(other)) == 0
    assert capsys.readouterr().err == ""


# --------------------------------------------------- 4: --publish without --rate, --topics


@pytest.mark.parametrize("option", ["--publish", "--topics"])
def test_publish_or_topics_without_rate_is_refused(
    capture: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    receiver: tuple[socket.socket, int],
    option: str,
) -> None:
    sock, port = receiver
    value = f"udp:127.0.0.1:{port}" if option == "--publish" else "/uav/*/rx"
    assert _replay(capture, tmp_path, option, value) == 2
    line = _one_error(capsys.readouterr().err)
    assert f"{option} needs --rate" in line
    assert _drain(sock) == 0


@pytest.mark.parametrize(
    ("topics", "json_note"), [("/nothing/*", False), ("/uav/1/state", True)]
)
def test_topics_matching_no_raw_topic_warn_that_nothing_is_republished(
    capture: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    receiver: tuple[socket.socket, int],
    topics: str,
    json_note: bool,
) -> None:
    sock, port = receiver
    uri = f"udp:127.0.0.1:{port}"
    assert _replay(capture, tmp_path, "--rate", "1000", "--publish", uri, "--topics", topics) == 0
    err = capsys.readouterr().err
    assert f"mavguard: warning: no topic of the capture matches --topics {topics}" in err
    assert "nothing is republished" in err
    assert ("JSON topics" in err) is json_note
    assert _drain(sock) == 0
    assert json.loads((tmp_path / "report.json").read_text())["replay"]["republished"] == 0


def test_matching_topics_republish_without_warning(
    capture: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    receiver: tuple[socket.socket, int],
) -> None:
    sock, port = receiver
    uri = f"udp:127.0.0.1:{port}"
    assert _replay(capture, tmp_path, "--rate", "1000", "--publish", uri, "--topics",
                   "/uav/2/tx") == 0
    assert capsys.readouterr().err == ""
    sent = json.loads((tmp_path / "report.json").read_text())["replay"]["republished"]
    assert sent > 0 and _drain(sock) == sent


# ------------------------------------------------------------------------- 5: --jobs


@pytest.mark.parametrize("jobs", ["0", "-2"])
def test_jobs_below_one_is_refused(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], jobs: str
) -> None:
    assert _replay(capture, tmp_path, "--jobs", jobs) == 2
    line = _one_error(capsys.readouterr().err)
    assert "--jobs must be at least 1" in line and jobs in line


# ------------------------------------------------------------- 6: a run cut short


def test_capture_of_a_run_cut_short_is_not_reported_complete(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bridge.mcap_reader import CaptureContents, read_capture
    from bridge.recorder import Recorder

    kept = 10
    period_ns = 10**9 // 50
    short = tmp_path / "short.mcap"
    info = CaptureContents(short)
    msgs = [m for m in read_capture(capture, info) if m.log_time_ns < kept * period_ns]
    with Recorder(short, metadata=dict(info.metadata)) as rec:  # a whole file, fewer ticks
        for m in msgs:
            rec.add_raw(m.topic, m.channel.message_encoding, m.schema, m.channel.metadata,
                        m.data, m.log_time_ns, m.publish_time_ns)
    assert _replay(short, tmp_path / "out") == 0
    err = capsys.readouterr().err
    text = f"the capture holds {kept} of {TICKS} planned ticks (the run was cut short)"
    assert f"mavguard: warning: {short}: {text}" in err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["complete"] is False
    assert text in report["problems"]
    assert report["replay"]["complete"] is True  # the file itself is whole
    assert report["replay"]["ticks"] == kept and report["replay"]["planned_ticks"] == TICKS


def test_capture_of_a_whole_run_is_complete(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _replay(capture, tmp_path) == 0
    assert capsys.readouterr().err == ""
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["complete"] is True and report["problems"] == []
    assert report["replay"]["ticks"] == TICKS


# --------------------------------------------------------- 7: missing file, directory


def test_missing_capture_says_not_found(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.mcap"
    assert _replay(missing, tmp_path / "out") == 2
    line = _one_error(capsys.readouterr().err)
    assert line == f"mavguard: error: capture not found: {missing}"


def test_directory_as_capture_says_it_is_a_directory(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _replay(tmp_path, tmp_path / "out") == 2
    line = _one_error(capsys.readouterr().err)
    assert f"capture {tmp_path} is a directory" in line and "--scenario" not in line
    assert _replay(capture.parent, tmp_path / "out") == 2  # a run's directory: the hint
    line = _one_error(capsys.readouterr().err)
    assert f"did you mean {capture}?" in line


# ----------------------------------------------------------------- 8: progress bar


def test_progress_bar_reaches_100_percent(
    capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(capture), "--out", str(tmp_path), "--progress", "on",
                 "--jobs", "1"]) == 0
    err = capsys.readouterr().err
    bars = [b for b in err.split("\r") if b.startswith("replay [")]
    assert bars, err
    assert bars[-1].startswith(f"replay [{'#' * 25}] 100%")
    assert err.endswith("\n")
