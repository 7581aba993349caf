"""``mavguard capture-info CAPTURE``: channels, message counts, time range, metadata."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "capture-info",
        help="quick look at an MCAP capture",
        description=(
            "Print the channels of a capture with their message counts and encodings, the "
            "log-time range and the metadata summary. Reads sequentially, so a truncated "
            "capture is shown up to its cut (with a warning)."
        ),
    )
    p.add_argument("capture", metavar="CAPTURE", help="capture.mcap (or an onboard log)")
    p.add_argument("--metadata", action="store_true", help="print full metadata values too")
    return p


def run(args: argparse.Namespace) -> int:
    from agents.errors import ConfigError
    from bridge.mcap_format import CaptureError
    from bridge.mcap_reader import CaptureContents, read_capture

    info = CaptureContents(args.capture)
    counts: dict[str, int] = {}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    try:
        for msg in read_capture(args.capture, info):
            counts[msg.topic] = counts.get(msg.topic, 0) + 1
            first.setdefault(msg.topic, msg.log_time_ns)
            last[msg.topic] = msg.log_time_ns
    except CaptureError as exc:
        raise ConfigError(str(exc)) from None
    if not info.complete:
        print(f"mavguard: warning: capture is incomplete ({info.error})", file=sys.stderr)
    encodings = {c.topic: c.message_encoding for c in info.channels.values()}
    total = sum(counts.values())
    start = min(first.values(), default=0)
    end = max(last.values(), default=0)
    print(f"capture   {args.capture}")
    print(f"status    {'complete' if info.complete else 'TRUNCATED: ' + info.error}")
    print(f"messages  {total} on {len(encodings)} channels")
    print(f"time      {start / 1e9:.3f} s .. {end / 1e9:.3f} s (log time = scenario time)")
    print()
    width = max((len(t) for t in encodings), default=5)
    print(f"{'topic':<{width}}  {'encoding':<9} {'messages':>9}  {'from (s)':>9} {'to (s)':>9}")
    for topic in sorted(encodings, key=_topic_key):
        n = counts.get(topic, 0)
        span = f"{first[topic] / 1e9:9.3f} {last[topic] / 1e9:9.3f}" if n else f"{'-':>9} {'-':>9}"
        print(f"{topic:<{width}}  {encodings[topic]:<9} {n:>9}  {span}")
    print()
    for name, data in sorted(info.metadata.items()):
        if args.metadata:
            print(f"[{name}]")
            for key, value in data.items():
                if "\n" in value:  # a text (the scenario's TOML): its lines indented below
                    print(f"  {key} =")
                    print("\n".join(f"    {line}" for line in value.rstrip("\n").split("\n")))
                else:
                    print(f"  {key} = {value}")
        else:
            shown = ", ".join(f"{k}={v}" for k, v in data.items() if "\n" not in v and len(v) < 60)
            hidden = [k for k, v in data.items() if "\n" in v or len(v) >= 60]
            extra = f" (+{', '.join(hidden)}: use --metadata)" if hidden else ""
            print(f"metadata {name}: {shown}{extra}")
    return 0


def _topic_key(topic: str) -> tuple[int, int, str]:
    parts = topic.split("/")
    if len(parts) == 4 and parts[1] == "uav" and parts[2].isdigit():
        return (0, int(parts[2]), parts[3])
    return (1, 0, topic)
