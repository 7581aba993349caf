"""Fixtures shared by several test modules (suite time: run once per session)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="session")
def quick_sweep(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``mavguard sweep --battery quick --jobs 2``, once: its exit status, the lines it
    printed, its output directory and its ``sweep.json``."""
    from tools.cli import main

    out = tmp_path_factory.mktemp("quick-sweep")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = main(["sweep", "--battery", "quick", "--jobs", "2", "--out", str(out)])
    return {"status": status, "printed": printed.getvalue().splitlines(), "out": Path(out),
            "doc": json.loads((out / "sweep.json").read_text())}
