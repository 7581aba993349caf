"""``mavguard merge DIR``: a run's swarm capture from its agents' onboard logs.

``mavguard run`` merges the onboard logs itself (while the agents fly). This command is
for a run whose launcher could not: killed outright (it leaves ``capture.mcap.part``, cut
where it died, next to the agents' logs), or a directory of logs copied from elsewhere.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "merge",
        help="merge a run's onboard logs (uav-N.mcap) into one capture",
        description=(
            "Merge the onboard logs DIR/uav-N.mcap of a run into one time-ordered capture "
            "(DIR/capture.mcap unless --out), as mavguard run does at the end of a run. A "
            "log cut short (a killed agent) is used up to its cut, with a warning. The "
            "metadata (scenario, versions, how the agents ran) comes from the logs."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="run directory holding the uav-N.mcap logs")
    p.add_argument("--out", metavar="CAPTURE", help="capture to write (default DIR/capture.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite an existing capture")
    return p


def _agent_ids(run_dir: Path) -> tuple[int, ...]:
    """The agents of the run in ``run_dir`` by its ``scenario.toml`` (none when it has no
    readable one: then the logs found are all there is to go by)."""
    from agents.errors import ConfigError
    from tools.scenario import load_scenario

    if not (run_dir / "scenario.toml").is_file():
        return ()
    try:
        return tuple(load_scenario(run_dir / "scenario.toml").swarm.ids)
    except (ConfigError, OSError):
        return ()


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from bridge.recorder import CaptureError, CaptureTruncatedWarning, merge, onboard_logs

    run_dir = Path(args.dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir} is not a directory")
    logs = onboard_logs(run_dir)
    if not logs:
        raise ConfigError(f"no onboard logs (uav-N.mcap) in {run_dir}")
    # the run's agents (its scenario.toml): a log that is not there is warned about
    expected = [run_dir / f"uav-{i}.mcap" for i in _agent_ids(run_dir)]
    logs = expected + [p for p in logs if p not in expected]
    out = Path(args.out) if args.out else run_dir / "capture.mcap"
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (--force overwrites it)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CaptureTruncatedWarning)
        try:
            result = merge(logs, out)
        except CaptureError as exc:
            raise ConfigError(str(exc)) from None
    for w in caught:
        print(f"mavguard: warning: {w.message}", file=sys.stderr)
    print(f"merged {result.inputs} onboard logs: {result.messages} messages on "
          f"{result.channels} channels, {result.start_ns / 1e9:.3f} .. {result.end_ns / 1e9:.3f}"
          f" s -> {out}")
    return 0
