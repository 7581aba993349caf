"""Fixtures shared by several test modules (suite time: run once per session)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest


def pytest_configure(config: pytest.Config) -> None:
    """The suite's agents keep their designs (agents/design_cache.py) in a directory of its
    own, shared by the xdist workers and removed at the end, never in the user's cache
    (unless ``MAVGUARD_DESIGN_CACHE`` is set)."""
    if "MAVGUARD_DESIGN_CACHE" in os.environ:
        return
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"{os.getpid()}-{time.time_ns()}"
    path = Path(tempfile.gettempdir()) / f"mavguard-test-designs-{run}"
    os.environ["MAVGUARD_DESIGN_CACHE"] = str(path)
    if not hasattr(config, "workerinput"):  # the controller (or -n0) cleans up
        config.add_cleanup(lambda: shutil.rmtree(path, ignore_errors=True))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The suite runs on every core (pyproject: pytest-xdist, ``--dist loadgroup``): the
    ``slow`` tests that spawn processes or fly on the wall clock form one group, run one
    after another on one worker, so that their realtime flights never share the machine
    with each other's and their module fixtures run once; every other module is a group of
    its own (its fixtures once), spread over the workers, and so are the long runs in this
    process (``slow`` and ``inprocess``: lockstep, no wall clock). ``-n0`` runs everything
    in this process."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        apart = item.get_closest_marker("slow") and not item.get_closest_marker("inprocess")
        group = "processes" if apart else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))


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
