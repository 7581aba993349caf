"""The ``[[fault]]`` table (:mod:`bridge.faults`): what ``mavguard check`` refuses (one
line, exit 2) and the lockstep barrier plan of a ``restart``. No process is started."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.faults import rejoin_barriers, sending_gaps
from tools.cli import main
from tools.scenario import load_scenario

BASE = """\
name = "faults-table"
duration_s = 4.0
rate_hz = 50

[swarm]
agents = 6
"""


def _check(tmp_path: Path, fault: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    path = tmp_path / "case.toml"
    path.write_text(BASE + "\n[[fault]]\n" + fault)
    status = main(["check", str(path)])
    return status, capsys.readouterr().err


@pytest.mark.parametrize(("fault", "says"), [
    ('kind = "restart"\nagent = 7\nat_s = 1.0\nduration_s = 0.5\n',
     "key 'agent' must be an agent id of 1..6, got 7"),
    ('kind = "restart"\nagent = 2\nat_s = 4.5\nduration_s = 0.5\n',
     "key 'at_s' must be a time inside the run"),
    ('kind = "restart"\nagent = 2\nat_s = 1.0\n', "a restart needs 'duration_s'"),
    ('kind = "hang"\nagent = 2\nat_s = 1.0\n', "a hang needs 'duration_s'"),
    ('kind = "restart"\nagent = 2\nat_s = 3.0\nduration_s = 1.0\n',
     "a restart must rejoin before the run ends"),
    ('kind = "silence"\nagent = 2\nat_s = 1.0\nduration_s = 0.001\n',
     "key 'duration_s' must be at least one tick (0.02 s)"),
    ('kind = "reboot"\nagent = 2\nat_s = 1.0\n',
     "key 'kind' must be one of crash, hang, silence, restart"),
])
def test_check_refuses_a_bad_fault_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], fault: str, says: str) -> None:
    status, err = _check(tmp_path, fault, capsys)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "case.toml: [[fault]] #1" in lines[0] and says in lines[0], lines[0]


def test_a_restart_is_a_lockstep_barrier_point(tmp_path: Path) -> None:
    """Nobody waits for the restarted agent from its crash tick up to the tick before its
    rejoin tick; there everyone waits for it (its fresh process may take seconds)."""
    path = tmp_path / "ok.toml"
    path.write_text(BASE + '\n[[fault]]\nkind = "restart"\nagent = 4\nat_s = 1.0\n'
                    'duration_s = 0.5\n\n[[fault]]\nkind = "crash"\nagent = 2\nat_s = 3.0\n')
    scenario = load_scenario(str(path))
    restart, crash = scenario.faults
    assert (restart.at_tick(50), restart.end_tick(50)) == (50, 75)
    assert restart.as_dict() == {"kind": "restart", "agent": 4, "at_s": 1.0, "duration_s": 0.5}
    assert sending_gaps(scenario.faults, 50, scenario.ticks) == {4: [(50, 74)], 2: [(150, 200)]}
    assert rejoin_barriers(scenario.faults, 50) == {74: {4}}
    # the scenario's own text (what the agents read) keeps the table
    assert load_scenario(str(path)).faults == scenario.faults
    path.write_text(scenario.toml())
    assert load_scenario(str(path)).faults == scenario.faults
