"""Output directories: made (with parents) and found writable before any work is done."""

from __future__ import annotations

import tempfile
from pathlib import Path

from agents.errors import ConfigError


def writable_dir(path: str | Path) -> Path:
    """``path`` as a directory this process can write into, created if need be.

    Checked by creating (and removing) a file in it, so a run, a replay or a sweep fails
    at once with one line instead of after its work, with a traceback.

    Raises
    ------
    ConfigError
        When ``path`` is a file, or cannot be created or written (permissions, a
        read-only file system).
    """
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise unwritable(out, exc) from None
    return out


def unwritable(out: Path, exc: OSError) -> ConfigError:
    """The one-line error for an output directory that could not be written."""
    return ConfigError(f"cannot write the output directory {out}: {exc.strerror or exc}")
