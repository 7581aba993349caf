"""Closed-form chi-square quantiles and the numpy matrix exponential against scipy.

Both replace scipy on an agent's start-up path (agents/chi2.py, agents/model.py);
scipy stays a dependency of the design tools and of these reference checks.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg
from scipy.special import chdtrc, chdtri

from agents.chi2 import inverse_survival, survival
from agents.model import expm


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 8, 12, 16, 17, 24, 60, 99, 200])
@pytest.mark.parametrize("p", [0.5, 1e-3, 1e-6, 1e-9, 1e-12])
def test_inverse_survival_matches_scipy(dof: int, p: float) -> None:
    assert inverse_survival(dof, p) == pytest.approx(float(chdtri(dof, p)), rel=1e-12)


@pytest.mark.parametrize("dof", [1, 2, 3, 8, 25])
def test_survival_matches_scipy_over_the_range(dof: int) -> None:
    for x in (1e-3, 0.5, 3.0, 20.0, 80.0, 300.0):
        assert survival(x, dof) == pytest.approx(float(chdtrc(dof, x)), rel=1e-10, abs=1e-300)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError):
        inverse_survival(0, 0.1)
    with pytest.raises(ValueError):
        inverse_survival(4, 1.0)
    with pytest.raises(ValueError):
        inverse_survival(4, 0.0)


def test_expm_matches_scipy() -> None:
    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 6):
        for scale in (1e-3, 0.02, 0.7, 3.0, 25.0):
            m = rng.normal(size=(n, n)) * scale
            ref = scipy.linalg.expm(m)
            assert np.allclose(expm(m), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_agent_runtime_does_not_import_scipy() -> None:
    code = ("import sys, bridge.runtime, agents.supervisor, tools.commands.agent; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "[]"
