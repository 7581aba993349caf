"""Solved filter designs kept on disk between runs: a large swarm starts without solving them.

A bank's filters (:class:`agents.filters.FilterDesign`) are a pure function of their frame
problem (:data:`agents.filters.FilterKey`) and of the code that designs them. At N = 100
the design of one frame problem takes seconds (the Riccati sequence of 200-state filters,
~4 s on a 2-core VM), every host of a run pays it again, and so does every run of the same
swarm. :mod:`agents.monitor` asks this module for a design before it solves one and hands
it every design that took at least :data:`MIN_SOLVE_S` to solve; a design that cost less
is not worth a file.

One file per design, ``<digest>.npz`` (numpy's own format, no pickle): its arrays and a
JSON header with the scalars and the key's text. The digest covers :data:`FORMAT`, the
source of every :mod:`agents` module (any change to the code that designs invalidates every
file), the numpy version, the machine and Python version, and the key's ``repr`` (its
dataclasses and floats print exactly). A loaded design is the solved one to the last bit:
the arrays are stored as they are, the steady-state tables are views of the tables'
last entries as :func:`agents.filters._finish` makes them.

Where: ``$MAVGUARD_DESIGN_CACHE`` (a directory; ``off`` turns the cache off), else
``$XDG_CACHE_HOME/mavguard/designs``, else ``~/.cache/mavguard/designs``. Files are written
under a temporary name and renamed (a reader never sees half a file); a host that finds no
file takes the key's lock (``fcntl.flock`` on ``<digest>.lock``) and looks again before it
solves, so the hosts of one run design a problem once and the others load it (the lock file goes
when its holder is done; a holder that keeps it over :data:`LOCK_WAIT_S`, a stopped
process, is not waited for). A file that
does not load (truncated, a zip CRC error, a key that does not match) is removed and the
design solved again; a directory that cannot be written is logged once and left alone.
The directory holds at most :data:`MAX_BYTES`: after a write, the least recently used
files go first (a load touches its file).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from agents.filters import FilterDesign, FilterKey

log = logging.getLogger(__name__)

ENV = "MAVGUARD_DESIGN_CACHE"
"""The cache's directory, or ``off``."""
FORMAT = 1
"""The file layout's version (part of every digest)."""
MIN_SOLVE_S = 0.25
"""Designs that took less to solve are not stored (a hexagon's takes ~0.03 s)."""
MAX_BYTES = 4 * 2**30
"""The directory's size limit (a 100-agent ``circulant:1,2`` design is ~56 MB)."""

LOCK_WAIT_S = 60.0
"""The longest a process waits for another that solves the same design (a holder that
takes longer is taken as stopped, and this one solves it too)."""
LOCK_POLL_S = 0.01

_KEY_FIELDS = ("observer", "graph", "axes", "noise")
"""The fields of a design that are its key's (not stored: taken from the key)."""
_SS = {"gain_ss": "gain_table", "sinv_ss": "sinv_table", "whiten_ss": "whiten_table"}
"""Steady-state tables: the last entry of their table (a view), or an empty array."""

_PART = ".part-"
"""The prefix of a file being written."""

_warned: set[str] = set()


def cache_dir() -> Path | None:
    """The cache's directory (None: off)."""
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "no") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mavguard" / "designs"


@functools.cache
def _code() -> str:
    """Digest of every :mod:`agents` module's source, once per process."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def digest(key: FilterKey) -> str:
    """The file name (without suffix) of ``key``'s design."""
    h = hashlib.sha256()
    for part in (str(FORMAT), _code(), np.__version__, platform.machine(),
                 f"{sys.version_info[0]}.{sys.version_info[1]}", repr(key)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _warn_once(what: str, exc: BaseException) -> None:
    if what not in _warned:
        _warned.add(what)
        log.warning("design cache: %s (%s); designing without it", what, exc)


def load(key: FilterKey) -> FilterDesign | None:
    """``key``'s stored design, or None (not stored, cache off or unreadable)."""
    root = cache_dir()
    if root is None:
        return None
    return _load(root / f"{digest(key)}.npz", key)


def _load(path: Path, key: FilterKey) -> FilterDesign | None:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            head = json.loads(str(z["_head"]))
            if head.get("key") != repr(key):
                raise ValueError("the file holds another key")
            arrays = {name: z[name] for name in z.files if name != "_head"}
    except FileNotFoundError:
        return None
    except Exception as exc:  # noqa: BLE001 - any damage: drop the file, solve again
        log.warning("design cache: %s does not load (%s): removed", path.name, exc)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    with contextlib.suppress(OSError):
        os.utime(path)  # recently used
    return _design(key, head, arrays)


def _design(key: FilterKey, head: dict[str, Any], arrays: dict[str, np.ndarray]) -> FilterDesign:
    values: dict[str, Any] = dict(zip(_KEY_FIELDS, key[:4], strict=True))
    for f in fields(FilterDesign):
        name = f.name
        if name in values:
            continue
        if name in _SS:
            table = arrays[_SS[name]]
            values[name] = table[-1] if table.shape[0] else arrays[name]
        elif name in arrays:
            values[name] = arrays[name]
        else:
            values[name] = _scalar(head["scalars"][name])
    values["suspects"] = tuple(values["suspects"])
    values["measured"] = tuple(tuple(m) for m in values["measured"])
    return FilterDesign(**values)


def _scalar(value: Any) -> Any:
    """A JSON scalar back (infinities are written as strings)."""
    return float(value) if isinstance(value, str) else value


def _json_scalar(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # 'inf', '-inf', 'nan': float() reads them back
    if isinstance(value, tuple):
        return [_json_scalar(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def store(key: FilterKey, design: FilterDesign, solve_s: float) -> None:
    """Keep ``design`` (solved from ``key`` in ``solve_s``) when it was worth it."""
    root = cache_dir()
    if root is None or solve_s < MIN_SOLVE_S:
        return
    path = root / f"{digest(key)}.npz"
    arrays: dict[str, Any] = {}
    scalars: dict[str, Any] = {}
    for f in fields(FilterDesign):
        name = f.name
        if name in _KEY_FIELDS:
            continue
        value = getattr(design, name)
        if name in _SS and getattr(design, _SS[name]).shape[0]:
            continue  # a view of its table's last entry
        if isinstance(value, np.ndarray):
            arrays[name] = value
        else:
            scalars[name] = _json_scalar(value)
    arrays["_head"] = np.array(json.dumps({"key": repr(key), "scalars": scalars,
                                           "solve_s": round(solve_s, 3)}))
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=root, prefix=_PART, suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as out:
                np.savez(out, **arrays)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    except OSError as exc:
        _warn_once(f"cannot write {root}", exc)
        return
    log.info("design cache: stored %s (solved in %.2f s)", path.name, solve_s)
    _evict(root, keep=path)


def _evict(root: Path, keep: Path) -> None:
    """Remove the least recently used designs while the directory holds over MAX_BYTES, and
    the parts a process that died while writing left (an hour old)."""
    now = time.time()
    with contextlib.suppress(OSError):
        for p in root.glob(f"{_PART}*"):
            with contextlib.suppress(OSError):
                if now - p.stat().st_mtime > 3600:
                    p.unlink()
    designs = _designs(root)
    total = sum(size for _, size, _ in designs)
    for p, size, _ in sorted(designs, key=lambda e: e[2]):
        if total <= MAX_BYTES:
            break
        if p != keep:
            with contextlib.suppress(OSError):
                p.unlink()
                total -= size


def _designs(root: Path) -> list[tuple[Path, int, float]]:
    """The stored designs of ``root``: (path, bytes, last use as a Unix time)."""
    out = []
    with contextlib.suppress(OSError):
        for p in root.glob("*.npz"):
            if not p.name.startswith(_PART):
                with contextlib.suppress(OSError):
                    st = p.stat()
                    out.append((p, st.st_size, st.st_mtime))
    return out


def entries() -> list[tuple[Path, int, float]]:
    """The stored designs: (path, bytes, last use as a Unix time), most recent first."""
    root = cache_dir()
    if root is None:
        return []
    return sorted(_designs(root), key=lambda e: -e[2])


def clear() -> int:
    """Remove every stored design (and any part being written); returns how many designs."""
    root = cache_dir()
    if root is None or not root.is_dir():
        return 0
    gone = 0
    for p in list(root.iterdir()):
        if p.suffix == ".npz":
            with contextlib.suppress(OSError):
                p.unlink()
                gone += not p.name.startswith(_PART)
    return gone

@contextlib.contextmanager
def _locked(root: Path, name: str) -> Iterator[None]:
    """``flock`` on ``root/name.lock`` (no lock where it cannot be taken)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    try:
        root.mkdir(parents=True, exist_ok=True)
        handle = open(root / f"{name}.lock", "a+b")  # noqa: SIM115 - held across the yield
    except OSError as exc:
        _warn_once(f"cannot write {root}", exc)
        yield
        return
    with handle:
        waited = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > waited:  # its holder is stopped: solve without it
                    log.warning("design cache: %s.lock held for over %.0f s; solving anyway",
                                name, LOCK_WAIT_S)
                    yield
                    return
                time.sleep(LOCK_POLL_S)
        try:
            yield
        finally:
            # (a process still waiting on it then holds an unlinked file's lock, and may
            # solve the key once more: harmless, and no lock file outlives its use)
            with contextlib.suppress(OSError):
                os.unlink(root / f"{name}.lock")
            fcntl.flock(handle, fcntl.LOCK_UN)


def solved(key: FilterKey, solve: Callable[[], FilterDesign]) -> FilterDesign:
    """``key``'s design from the cache, else ``solve()`` (kept when it was worth it).

    While one process solves a key, another that asks for it waits and then loads it."""
    root = cache_dir()
    if root is None:
        return solve()
    name = digest(key)
    got = _load(root / f"{name}.npz", key)
    if got is not None:
        return got
    with _locked(root, name):
        got = _load(root / f"{name}.npz", key)  # another process may have solved it meanwhile
        if got is not None:
            return got
        started = time.perf_counter()
        design = solve()
        store(key, design, time.perf_counter() - started)
    return design
