"""What a capture says about where it came from: the scenario, the software, the run.

:func:`capture_metadata` builds the standard MCAP metadata records of an onboard log
or a capture (``scenario``, ``versions``, ``run``); :func:`software_versions` the
installed versions of mavguard and the libraries a capture depends on.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

__all__ = ["capture_metadata", "software_versions"]


def software_versions() -> dict[str, str]:
    """Installed versions of mavguard and the libraries a capture depends on."""
    return dict(_versions())


_VERSIONED = ("mavguard", "pymavlink", "eclipse-zenoh", "mcap", "numpy", "scipy")


@functools.cache
def _versions() -> dict[str, str]:
    import platform

    out: dict[str, str] = {"python": platform.python_version()}
    found = _dist_info_versions(_VERSIONED)
    missing = [d for d in _VERSIONED if d not in found]
    if missing:  # not installed as a wheel-style .dist-info (egg, zip, ...): ask importlib
        from importlib import metadata as _importlib_metadata  # ~25 ms for all six

        for dist in missing:
            try:
                found[dist] = _importlib_metadata.version(dist)
            except _importlib_metadata.PackageNotFoundError:
                found[dist] = "unknown"
    out.update((d, found[d]) for d in _VERSIONED)
    return out


def _dist_info_versions(names: Sequence[str]) -> dict[str, str]:
    """Versions from the ``NAME-VERSION.dist-info`` directory names on ``sys.path`` (the
    first entry that has a distribution wins, as for importlib), ~1 ms instead of the
    ~25 ms of ``importlib.metadata.version`` reading and parsing each METADATA file."""
    import os
    import re
    import sys

    def norm(name: str) -> str:
        return re.sub(r"[-_.]+", "_", name).lower()

    wanted = {norm(n): n for n in names}
    found: dict[str, str] = {}
    for entry in sys.path:
        try:
            listing = os.listdir(entry or ".")
        except OSError:
            continue
        for fn in listing:
            if fn.endswith(".dist-info"):
                name, _, version = fn[: -len(".dist-info")].partition("-")
                dist = wanted.get(norm(name))
                if dist is not None and dist not in found and version:
                    found[dist] = version
        if len(found) == len(wanted):
            break
    return found


def capture_metadata(
    scenario_name: str, scenario_toml: str, run: Mapping[str, str] | None = None
) -> dict[str, dict[str, str]]:
    """Standard metadata records: ``scenario`` (name, toml), ``versions``, and ``run``
    when given (left out otherwise, so that :func:`bridge.merge.merge` keeps its inputs' ``run``
    record, which says how the agents ran: clock, ``monitor_lag``, which replay needs)."""
    out = {
        "scenario": {"name": scenario_name, "toml": scenario_toml},
        "versions": software_versions(),
    }
    if run is not None:
        out["run"] = {str(k): str(v) for k, v in run.items()}
    return out
