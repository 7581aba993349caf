"""`mavguard report` on the node-attack run: three real PNG figures with content + summary.md."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from capture_runs import swarm_run

from tools.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def node_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "node-attack")


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    assert path.read_bytes()[:8] == PNG_MAGIC
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=np.int16)


def _assert_plotted(path: Path) -> None:
    px = _pixels(path)
    assert px.shape[0] > 300 and px.shape[1] > 400
    non_white = np.any(px < 245, axis=2)
    assert 0.02 < non_white.mean() < 0.6, f"{path.name}: blank or uniform"
    # coloured line pixels (not grey/black text and frame): strong channel spread
    colourful = (px.max(axis=2) - px.min(axis=2)) > 80
    assert colourful.sum() > 1500, f"{path.name}: no plotted curves"
    colours = {tuple(c) for c in px[colourful][::7]}
    assert len(colours) >= 6, f"{path.name}: fewer than six series colours"


def test_report_writes_three_figures_with_content_and_a_summary(
    node_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(node_run), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.split()
    names = ("formation_xy.png", "x_error.png", "residuals_uav1.png")
    for name in names:
        assert str(tmp_path / name) in printed
        _assert_plotted(tmp_path / name)
    summary = (tmp_path / "summary.md").read_text()
    live = json.loads((node_run / "report.json").read_text())
    first = min(live["decisions"], key=lambda d: d["t_s"])
    assert f"UAV-{first['observer']} | UAV-2 | {first['t_s']:.3f}" in summary
    assert f"{first['t_s'] - 0.5:.3f}" in summary, "latency against the attack start"
    assert "node on UAV-2, 0.5–4.0 s" in summary
    assert f"received: {live['frames']['received']}" in summary


def test_residual_figure_of_another_observer_and_errors(
    node_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(node_run), "--out", str(tmp_path), "--observer", "3"]) == 0
    _assert_plotted(tmp_path / "residuals_uav3.png")
    assert main(["report", str(node_run), "--out", str(tmp_path), "--observer", "9"]) == 2
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "not found" in capsys.readouterr().err


def test_x_position_error_is_relative_to_the_formation_mean() -> None:
    from tools.report import x_position_error

    t = np.arange(5) * 0.02
    truth = {
        1: np.column_stack([t, np.full(5, 3.0), np.zeros(5), np.zeros(5), np.zeros(5)]),
        2: np.column_stack([t, np.full(5, 1.0), np.zeros(5), np.zeros(5), np.zeros(5)]),
        3: np.column_stack([t, np.arange(5.0), np.zeros(5), np.zeros(5), np.zeros(5)]),
    }
    offsets = {1: np.array([1.0, 0.0]), 2: np.array([-1.0, 0.0]), 3: np.array([0.0, 0.0])}
    tt, err = x_position_error(truth, offsets, {3: 0.05})
    np.testing.assert_allclose(tt, t)
    np.testing.assert_allclose(err[1][3:], 0.0)  # after removal of 3: both at x - h = 2
    np.testing.assert_allclose(err[1][:3], 2.0 - (4.0 + np.arange(3.0)) / 3)
    assert np.isnan(err[3][3:]).all() and not np.isnan(err[3][:3]).any()


def test_summary_frames_per_agent_with_the_kinds_of_rejection_seen() -> None:
    from tools.report import summary_markdown

    clean = {"sent": 10, "received": 20, "checked": 8, "unchecked": 12, "accepted": 8,
             "rejected": 0, "malformed": 0, "bad_crc": 0, "bad_signature": 0}  # fmt: skip
    forged = dict(clean, checked=11, accepted=8, rejected=3, bad_signature=3)
    frames = {"sent": 20, "received": 40, "rejected": 3, "malformed": 0,
              "detail": {"checked": 19, "unchecked": 24, "accepted": 16, "bad_crc": 0,
                         "bad_signature": 3},
              "per_agent": {"10": clean, "2": forged}}  # fmt: skip
    text = summary_markdown({"scenario": "s", "agents": [2, 10], "frames": frames})
    section = text.split("## Frames")[1].split("## Figures")[0].strip().splitlines()
    assert section[0] == "- sent: 20, received: 40, rejected: 3, malformed: 0"
    assert section[1] == "- not accepted: bad_signature 3"
    header = ("| agent | sent | received | checked | unchecked | accepted | rejected "
              "| malformed | bad_signature |")  # fmt: skip
    assert section[3] == header  # bad_crc is 0 everywhere: no column
    assert section[5] == "| UAV-2 | 10 | 20 | 11 | 12 | 8 | 3 | 0 | 3 |"
    assert section[6] == "| UAV-10 | 10 | 20 | 8 | 12 | 8 | 0 | 0 | 0 |"
    assert "not recorded" in summary_markdown({"scenario": "s", "agents": []})


def test_report_refuses_what_is_not_a_run_in_one_line(
    node_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(node_run), "--out", str(tmp_path), "--observer", "-1"]) == 2
    err = capsys.readouterr().err
    assert "not an agent of this run (agents 1, 2, 3, 4, 5, 6)" in err
    assert not list(tmp_path.iterdir()), "nothing drawn before the observer is checked"
    assert main(["report", str(node_run / "capture.mcap")]) == 2
    assert "is a file: give the directory" in capsys.readouterr().err
    (tmp_path / "report.json").write_text("[]")
    assert main(["report", str(tmp_path)]) == 2
    assert "not a mavguard report" in capsys.readouterr().err


def test_a_run_cut_short_before_the_monitors_were_ready_still_gets_its_report(
    node_run: Path, tmp_path: Path
) -> None:
    from bridge.mcap_reader import read_capture
    from bridge.recorder import Recorder, topic_family

    with Recorder(tmp_path / "capture.mcap", metadata={}, compression="zstd") as rec:
        for msg in read_capture(node_run / "capture.mcap"):
            if msg.log_time_ns < 100_000_000 and topic_family(msg.topic) == "truth":
                rec.add_raw(msg.topic, msg.channel.message_encoding, msg.schema,
                            msg.channel.metadata, msg.data, msg.log_time_ns,
                            msg.publish_time_ns)  # fmt: skip
    live = json.loads((node_run / "report.json").read_text())
    cut = dict(live, complete=False, decisions=[], alarms=[], monitor_ready_s=None,
               problems=["agent 2 exited with status 2 (log: logs/uav-2.log)"])  # fmt: skip
    (tmp_path / "report.json").write_text(json.dumps(cut))
    assert main(["report", str(tmp_path)]) == 0
    assert _pixels(tmp_path / "residuals_uav1.png").min() < 100, "the note is drawn"
    summary = (tmp_path / "summary.md").read_text()
    assert "- **incomplete**: agent 2 exited with status 2" in summary
