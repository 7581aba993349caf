"""``mavguard report DIR``: the paper's figures (PNG) and a Markdown summary of a run."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "report",
        help="draw the paper's figures and a summary for a run directory",
        description=(
            "Read DIR/report.json and DIR/capture.mcap (written by `mavguard run`; for the "
            "directory of a `mavguard replay`, the capture it replayed) and write "
            "DIR/formation_xy.png, DIR/x_error.png, DIR/residuals_uavN.png and DIR/summary.md: "
            "the figures from the capture, decisions and counters from report.json."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="a run's or a replay's directory (report.json)")
    p.add_argument(
        "--observer",
        type=int,
        default=1,
        metavar="N",
        help="agent whose residual bank is plotted (default 1)",
    )
    p.add_argument("--out", metavar="OUTDIR", default=None, help="write the files here instead")
    return p


def run(args: argparse.Namespace) -> int:
    from tools.report import make_report

    files = make_report(args.dir, observer=args.observer, out_dir=args.out)
    for path in (files.formation_xy, files.x_error, files.residuals, files.summary):
        print(path)
    return 0
