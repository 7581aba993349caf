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
    p.add_argument("dirs", metavar="DIR", nargs="+",
                   help="run directory holding the uav-N.mcap logs; several: the parts of one "
                        "run written by several launchers (mavguard run --only)")
    p.add_argument("--out", metavar="CAPTURE",
                   help="capture to write (default DIR/capture.mcap; needed with several DIRs)")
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


def _run_id(log: Path) -> str | None:
    """The run id an onboard log's metadata names (None when it has none or is unreadable)."""
    from mcap.reader import NonSeekingReader

    try:
        with log.open("rb") as f:
            for record in NonSeekingReader(f).iter_metadata():
                if record.name == "run":
                    return record.metadata.get("run_id")
    except Exception:  # noqa: BLE001 - a log cut short: the merge warns about it
        return None
    return None


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from bridge.mcap_format import CaptureError, CaptureTruncatedWarning
    from bridge.merge import merge, onboard_logs

    dirs = [Path(d) for d in args.dirs]
    for run_dir in dirs:
        if not run_dir.is_dir():
            raise ConfigError(f"{run_dir} is not a directory")
    if len(dirs) > 1 and not args.out:
        raise ConfigError("merging several run directories needs --out CAPTURE")
    logs: list[Path] = []
    expected: list[Path] = []
    for run_dir in dirs:
        found = onboard_logs(run_dir)
        if not found:
            raise ConfigError(f"no onboard logs (uav-N.mcap) in {run_dir}")
        logs += found
        expected += [run_dir / f"uav-{i}.mcap" for i in _agent_ids(run_dir)]
    if len(dirs) > 1:
        # parts of one run: one run id, each agent once; the agents no part has are named
        runs = {p: _run_id(p) for p in logs}
        ids = {r for r in runs.values() if r is not None}
        if len(ids) > 1:
            raise ConfigError(f"the directories hold parts of different runs: "
                              f"{', '.join(sorted(ids))}")
        names = [p.name for p in logs]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ConfigError(f"{', '.join(twice)} found in more than one directory")
        have = set(names)
        missing = sorted({p.name for p in expected} - have)
        if missing:
            print(f"mavguard: warning: no part holds {', '.join(missing)}", file=sys.stderr)
        logs = sorted(logs, key=lambda p: int(p.stem.split("-")[1]))
    else:
        # the run's agents (its scenario.toml): a log that is not there is warned about
        logs = expected + [p for p in logs if p not in expected]
    out = Path(args.out) if args.out else dirs[0] / "capture.mcap"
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
