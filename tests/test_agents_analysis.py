"""The design cross-checked with python-control (agents.analysis, `mavguard check`)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from agents.analysis import cross_checks, detectability
from agents.config import MonitorConfig, SwarmConfig, VehicleConfig
from tools.cli import main


def test_the_paper_hexagon_passes_every_cross_check() -> None:
    checks = cross_checks(SwarmConfig(), VehicleConfig(), MonitorConfig(), 50)
    assert checks["discretisation"]["ad_error"] < 1e-12
    assert checks["discretisation"]["bd_error"] < 1e-12
    st = checks["stability"]
    assert st["margin_error"] < 1e-9 and st["radius_error"] < 1e-9 and st["margin"] > 0
    filters = checks["filters"]
    assert filters and checks["warnings"] == []
    for f in filters:
        assert f["uio_exists"] and f["detectable"] and f["agrees"]
        assert f["rank"] <= f["states"] and f["unobservable_radius"] < 1
        # the sequence stops at COV_TOL per tick: above the steady state, and near it
        assert f["dare"] and f["design_above_dare"] and 0 < f["dare_rel_error"] < 0.05


def test_detectability_tells_the_unstable_unobservable_mode() -> None:
    a = np.diag([1.1, 0.5])
    assert detectability(a, np.array([[1.0, 1.0]]))["observable"]
    hidden_stable = detectability(a, np.array([[1.0, 0.0]]))
    assert not hidden_stable["observable"] and hidden_stable["detectable"]
    assert hidden_stable["unobservable_radius"] == pytest.approx(0.5)
    hidden_unstable = detectability(a, np.array([[0.0, 1.0]]))
    assert hidden_unstable["rank"] == 1 and not hidden_unstable["detectable"]
    assert hidden_unstable["unobservable_radius"] == pytest.approx(1.1)


def test_an_unstable_design_is_not_cross_checked_further() -> None:
    checks = cross_checks(SwarmConfig(), VehicleConfig(k_pos=2.0, k_vel=1.0), MonitorConfig(),
                          50)
    assert checks["stability"] is None and checks["filters"] == []


def test_check_prints_the_cross_checks(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "hexagon"]) == 0
    out = capsys.readouterr().out
    assert "python-control" in out and "control.dare" in out and "all agree" in out


def test_an_agent_imports_neither_python_control_nor_jsonschema() -> None:
    code = ("import sys, bridge.runtime, agents.supervisor, tools.commands.agent, tools.cli; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('control', 'jsonschema')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "[]"
