"""``agents.check.design_summary`` and ``mavguard check`` (exit 0 / 1 / 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.check import design_summary
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from tools.cli import main

PATH_EDGES = ((1, 2), (2, 3), (3, 4), (4, 5), (5, 6))


def test_summary_of_the_paper_hexagon() -> None:
    s = design_summary(SwarmConfig(), VehicleConfig(), MonitorConfig(), 50)
    assert s["feasible"] and s["reasons"] == [] and s["warnings"] == []
    assert s["graph"]["two_connected"]
    assert s["stability"]["margin"] > 0
    assert s["monitor"]["ready_s"] < 1.0
    pairs = [
        (o["observer"], x["suspect"]) for o in s["monitor"]["observers"] for x in o["suspects"]
    ]
    assert len(pairs) == 12
    for o in s["monitor"]["observers"]:
        for x in o["suspects"]:
            assert x["uio"] and x["dof"] == 8 and x["threshold"] == pytest.approx(58.3, abs=0.1)


def test_summary_flags_a_path_graph() -> None:
    s = design_summary(
        SwarmConfig(edges=PATH_EDGES, graph_name="edges"), VehicleConfig(), MonitorConfig(), 50
    )
    assert s["feasible"]  # connected: a warning, not infeasible
    assert not s["graph"]["two_connected"]
    assert any("2-vertex-connected" in w for w in s["warnings"])


def test_summary_refuses_destabilising_gains() -> None:
    s = design_summary(SwarmConfig(), VehicleConfig(k_pos=2.0, k_vel=1.0), MonitorConfig(), 50)
    assert not s["feasible"]
    assert s["stability"]["failing_eigenvalue"] == pytest.approx(0.5)
    assert s["stability"]["margin"] < 0
    assert "eigenvalue 0.5" in s["reasons"][0]


def _write(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def test_cli_builtin_feasible(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "hexagon"]) == 0
    out = capsys.readouterr().out
    assert "feasible" in out and "2-connected=yes" in out


def test_cli_path_graph_not_two_connected(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _write(
        tmp_path, "path", 'name = "path"\n[swarm]\nedges = [[1,2],[2,3],[3,4],[4,5],[5,6]]\n'
    )
    assert main(["check", f, "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["graph"]["two_connected"] is False and data["graph"]["connected"] is True


def test_cli_bad_gains_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path, "bad", 'name = "bad"\n[vehicle]\nk_pos = 2.0\nk_vel = 1.0\n')
    assert main(["check", f]) == 1
    out = capsys.readouterr().out
    assert "INFEASIBLE" in out and "eigenvalue 0.5 of D^-1 L" in out


def test_cli_misspelled_key_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _write(tmp_path, "typo", 'name = "typo"\n[swarm]\nagnets = 6\n')
    assert main(["check", f]) == 2
    err = capsys.readouterr().err
    assert "agnets" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_removable_attackers_counts_removals_that_keep_two_connectivity() -> None:
    import numpy as np

    from agents.check import removable_attackers
    from agents.config import VehicleConfig
    from agents.graph import circulant, cycle

    v = VehicleConfig()
    assert removable_attackers(cycle(6), v, 50.0, np.zeros((6, 2))) == (0, True)
    # vertex connectivity 4: any 2 removed leave it 2-connected, some 3 do not
    assert removable_attackers(circulant(8, (1, 2)), v, 50.0, np.zeros((8, 2))) == (2, True)
