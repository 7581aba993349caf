"""The launcher's output directory and end-of-run warnings, without starting a swarm."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.cli import main
from tools.launcher import prepare_out_dir
from tools.run_report import run_warnings
from tools.scenario import load_scenario, overrides


def test_an_output_directory_that_cannot_be_written_is_one_line_and_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    taken = tmp_path / "afile"
    taken.write_text("not a directory")
    assert main(["run", "hexagon", "--out", str(taken), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write the output directory" in err
    assert "Traceback" not in err


def test_an_unresolvable_ground_station_is_refused_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    # a name the resolver refuses itself (a space): no DNS query leaves the machine
    assert main(["run", "hexagon", "--out", str(out), "--gcs", "udp:bad host:14550"]) == 2
    assert "cannot resolve host" in capsys.readouterr().err
    assert not out.exists()


def test_a_new_run_removes_what_an_earlier_one_left(tmp_path: Path) -> None:
    scenario = load_scenario("hexagon")
    old = ["uav-1.json", "uav-1.mcap", "summary.md", "formation_xy.png", "x_error.png",
           "residuals_uav3.png", "capture.mcap.part", "capture.mcap"]  # fmt: skip
    for name in [*old, "notes.txt"]:
        (tmp_path / name).write_bytes(b"old")
    assert prepare_out_dir(tmp_path, scenario, record=True) == tmp_path / "scenario.toml"
    left = {p.name for p in tmp_path.iterdir()}
    # capture.mcap is replaced by the new run's; the user's own file is kept
    assert left == {"capture.mcap", "notes.txt", "scenario.toml", "logs"}
    prepare_out_dir(tmp_path, scenario, record=False)  # --no-capture: no capture of an old run
    assert not (tmp_path / "capture.mcap").exists()
    assert load_scenario(tmp_path / "scenario.toml").toml() == scenario.toml()


def test_lockstep_barrier_timeouts_are_a_problem_of_the_run() -> None:
    lockstep = overrides(load_scenario("hexagon"), clock="lockstep")
    clean = {"runtime": {"barrier_timeouts": 0, "missing_inputs": 0}}
    assert run_warnings(lockstep, clean) == []
    hit = {"runtime": {"barrier_timeouts": 176, "missing_inputs": 3191}}
    (warning,) = run_warnings(lockstep, hit)
    assert warning.startswith("176 lockstep barrier timeouts") and "3191 missing" in warning
    assert run_warnings(overrides(lockstep, clock="realtime"), hit) == []


def test_replay_report_and_sweep_refuse_an_output_directory_before_their_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.outdir import writable_dir

    taken = tmp_path / "afile"
    taken.write_text("in the way")
    for argv in (["replay", str(tmp_path / "any.mcap"), "--out", str(taken / "sub")],
                 ["sweep", "--battery", "quick", "--out", str(taken)]):  # fmt: skip
        (tmp_path / "any.mcap").write_bytes(b"")
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "cannot write the output directory" in err, err
    assert writable_dir(tmp_path / "new" / "deep") == tmp_path / "new" / "deep"
    assert list((tmp_path / "new" / "deep").iterdir()) == []  # its probe file is gone
