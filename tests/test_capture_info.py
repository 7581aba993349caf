"""`mavguard capture-info` on a complete and on a truncated capture (real MCAP files)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common

from bridge.provenance import capture_metadata
from bridge.recorder import Recorder, state_json, uav_topic
from tools.cli import main


def _capture(path: Path, ticks: int) -> None:
    mav = common.MAVLink(None, 3, 1)
    with Recorder(path, metadata=capture_metadata("info-test", "name = 'info-test'\n")) as rec:
        for k in range(ticks):
            t_ns = k * 20_000_000
            frame = mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav)
            rec.frame(uav_topic(3, "tx"), frame, t_ns, t_ns)
            rec.json(uav_topic(3, "state"), state_json(3, k, t_ns, [k, 0, 0, 0]), t_ns)


def test_capture_info_lists_channels_counts_and_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.mcap"
    _capture(path, 250)
    assert main(["capture-info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status    complete" in out and "messages  500 on 2 channels" in out
    assert "0.000 s .. 4.980 s" in out
    lines = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("/")}
    assert lines["/uav/3/tx"][1:3] == ["mavlink2", "250"]
    assert lines["/uav/3/state"][1:3] == ["json", "250"]
    assert "metadata scenario: name=info-test" in out
    assert main(["capture-info", str(path), "--metadata"]) == 0
    out = capsys.readouterr().out
    # a text value (the scenario's TOML): its lines below its key, indented
    assert "[scenario]\n  name = info-test\n  toml =\n    name = 'info-test'\n" in out


def test_capture_info_on_truncated_and_bad_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.mcap"
    _capture(path, 4000)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert main(["capture-info", str(cut)]) == 0
    captured = capsys.readouterr()
    assert "TRUNCATED" in captured.out and "incomplete" in captured.err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    assert main(["capture-info", str(junk)]) == 2
    assert "not a readable MCAP capture" in capsys.readouterr().err
