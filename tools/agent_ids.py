"""The agent-id list syntax of ``--only`` and ``--ids``: ``1-3,7`` is agents 1, 2, 3, 7."""

from __future__ import annotations

from collections.abc import Sequence

from agents.errors import ConfigError

__all__ = ["format_ids", "parse_ids"]


def parse_ids(text: str) -> list[int]:
    """``1-3,7`` -> ``[1, 2, 3, 7]`` (sorted, each once); ConfigError on anything else."""
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if dash else (int(part), int(part))
        except ValueError:
            raise ConfigError(f"bad agent ids {text!r} (want e.g. 1-3,7)") from None
        if first < 1 or last < first:
            raise ConfigError(f"bad agent ids {text!r} (want e.g. 1-3,7)")
        ids.update(range(first, last + 1))
    return sorted(ids)


def format_ids(ids: Sequence[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``1-3,7``."""
    parts = []
    ids = sorted(ids)
    start = prev = ids[0]
    for i in [*ids[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ",".join(parts)
