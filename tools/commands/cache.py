"""``mavguard cache``: the design cache (agents/design_cache.py): where, what, clear it."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "cache", help="show or clear the cache of solved monitor designs",
        description="Large swarms keep their solved monitor designs on disk, so that a "
                    "second run of the same swarm starts in a second instead of solving "
                    "them again (README: Design cache). Directory: $MAVGUARD_DESIGN_CACHE "
                    "(off: no cache), else $XDG_CACHE_HOME/mavguard/designs, else "
                    "~/.cache/mavguard/designs.")
    p.add_argument("--clear", action="store_true", help="remove every stored design")
    return p


def run(args: argparse.Namespace) -> int:
    import time

    from agents import design_cache

    root = design_cache.cache_dir()
    if root is None:
        print(f"design cache: off (${design_cache.ENV})")
        return 0
    if args.clear:
        print(f"design cache: {root}: removed {design_cache.clear()} design(s)")
        return 0
    found = design_cache.entries()
    total = sum(size for _, size, _ in found)
    print(f"design cache: {root}: {len(found)} design(s), {total / 2**20:.1f} MiB "
          f"(limit {design_cache.MAX_BYTES / 2**30:.0f} GiB)")
    for path, size, used in found:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(used))
        print(f"  {path.name}  {size / 2**20:8.1f} MiB  last used {when}")
    return 0
