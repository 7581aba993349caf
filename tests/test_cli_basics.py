"""The mavguard CLI: subcommand table, one-line errors with exit 2, help, scenarios."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tools import cli

ROOT = Path(__file__).resolve().parent.parent


def test_only_present_modules_are_commands() -> None:
    names = [c for c, _ in cli.available_commands()]
    assert "run" in names and "scenarios" in names and "agent" in names
    for command, module in cli.COMMANDS:
        present = (ROOT / (module.replace(".", "/") + ".py")).exists()
        assert (command in names) == present


def test_scenarios_lists_the_builtins(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("hexagon", "node-attack", "comm-bias", "comm-noise", "removal"):
        assert name in out


def test_misspelled_key_exits_2_naming_it(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "scenario.toml"
    bad.write_text('name = "x"\n[swarm]\nagnets = 6\n')
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "mavguard: error: scenario.toml: [swarm] unknown key 'agnets'"
    assert not (tmp_path / "out").exists()


def test_unknown_builtin_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["run", "hexagn"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'hexagn'" in err and "Traceback" not in err


def test_bad_value_exits_2_from_a_real_process(tmp_path: Path) -> None:
    bad = tmp_path / "s.toml"
    bad.write_text("rate_hz = 0\n")
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "run", str(bad)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "mavguard: error: s.toml: rate_hz must be an integer >= 1, got 0"


def test_help_lists_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "run" in out and "scenarios" in out


def test_no_command_prints_usage(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "usage: mavguard" in capsys.readouterr().err


def test_unstable_gains_are_refused_before_any_process_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "unstable.toml"
    bad.write_text("[vehicle]\nk_pos = 2.0\n")
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mavguard: error: unstable.toml: gains k_pos=2.0")
    assert err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_output_into_a_closed_pipe_is_not_an_error() -> None:
    # `mavguard scenarios | head -1`: the reader goes away after one line
    with subprocess.Popen([sys.executable, "-m", "tools.cli", "scenarios"], cwd=ROOT,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()  # before the command writes anything
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err


def test_launcher_writes_the_project_bytecode_when_imports_will_not(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    from tools import launcher

    cached = Path(importlib.util.cache_from_source(str(ROOT / "tools" / "acceptance.py")))
    cached.unlink(missing_ok=True)
    monkeypatch.setattr(sys, "dont_write_bytecode", False)
    assert launcher.precompile_project() is False and not cached.exists()
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    assert launcher.precompile_project() is True
    assert cached.exists()


def test_version_is_looked_up_only_when_asked(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("mavguard ")
    # an ordinary command does not pay for importlib.metadata at start-up
    out = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "tools.cli", "scenarios"],
        capture_output=True, text=True, timeout=60, check=True)
    assert "importlib.metadata" not in out.stderr


def test_a_broken_pipe_is_success_only_when_it_is_standard_outputs_reader_that_left() -> None:
    probe = (
        "import os, sys\n"
        "import tools.cli as cli, tools.commands.scenarios as cmd\n"
        "def lost(args):\n"
        "    raise BrokenPipeError(32, 'Broken pipe (a worker)')\n"
        "def chatty(args):\n"
        "    for _ in range(100000):\n"
        "        print('x' * 80)\n"
        "if sys.argv[1] == 'stdout':\n"
        "    r, w = os.pipe(); os.close(r); os.dup2(w, 1)  # the reader left\n"
        "cmd.run = chatty if sys.argv[1] == 'stdout' else lost\n"
        "code = cli.main(['scenarios'])\n"
        "sys.stderr.write(f'status {code}\\n')\n"
        "os._exit(code)\n"
    )
    for case, status in (("stdout", 0), ("other", 1)):
        done = subprocess.run([sys.executable, "-c", probe, case], capture_output=True,
                              text=True, timeout=60, cwd=ROOT)  # fmt: skip
        assert done.returncode == status, (case, done.stderr)
        assert f"status {status}" in done.stderr
    assert "mavguard: error: [Errno 32] Broken pipe (a worker)" in done.stderr


@pytest.mark.parametrize(("args", "says"), [
    (["--listen", "tcp/127.0.0.1:99999"], "the port must be 0..65535"),
    (["--listen", "tcp/127.0.0.1"], "the port must be 0..65535"),
    (["--listen", "tcp/127.0.0.1:0", "--duration", "0"], "--duration must be > 0 s"),
    (["--listen", "tcp/127.0.0.1:0", "--duration", "-5"], "--duration must be > 0 s"),
])
def test_router_arguments_are_checked_before_a_router_opens(
    args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["router", *args]) == 2
    out = capsys.readouterr()
    assert says in out.err and "listening" not in out.out
