"""Battery runs as tasks on a Dask distributed cluster (``mavguard sweep --cluster``).

:func:`dask_client` opens a client of an existing scheduler (``tcp://HOST:8786``) or of
a local cluster it starts (``local:N``: N worker processes on 127.0.0.1, one thread
each, no dashboard); :func:`run_on_cluster` submits the runs (:func:`tools.sweep_run.run_or_error`,
in the design order :func:`tools.sweep.run_battery` gives) and collects the results as
they come, calling the same progress function as the local workers.

Every worker must run the same mavguard code as this machine: before the runs are
submitted each worker reports :func:`code_fingerprint` (a hash of the four packages'
sources) and a mismatch is refused. A worker lost mid-battery (killed, crashed, its
machine gone) loses only the runs it held: the scheduler gives them to another worker
(up to its ``distributed.scheduler.allowed-failures`` times, 3 by default), and a task
that raises is retried :data:`TASK_RETRIES` times. A run that fails even so is recorded
as an error (as with ``--jobs``), not lost with the battery.

Dask is imported only here and only when asked for (:func:`require_distributed`).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.errors import ConfigError
from tools.battery import RunSpec
from tools.sweep_run import error_result, run_or_error

CLUSTER_HINT = "pip install 'mavguard[cluster]'"
"""How to get the Dask dependencies of ``--cluster``."""
TASK_RETRIES = 2
"""Retries of a run task that raised (a lost worker is handled by the scheduler)."""
SCHEDULER_TIMEOUT_S = 10.0
"""How long connecting to a scheduler may take."""
WORKERS_TIMEOUT_S = 60.0
"""How long to wait for the first worker of a cluster."""


@dataclass(frozen=True)
class ClusterSpec:
    """Where the runs go: ``address`` of an existing scheduler, or ``local_workers``
    processes of a local cluster started for the sweep (``address`` None)."""

    address: str | None
    local_workers: int = 0

    def describe(self) -> str:
        return (f"a local Dask cluster of {self.local_workers} worker processes"
                if self.address is None else f"the Dask cluster at {self.address}")


def parse_cluster(text: str) -> ClusterSpec:
    """``local:N`` or a scheduler address (``tcp://HOST:PORT``, ``tls://...``)."""
    if text.startswith("local:"):
        count = text.removeprefix("local:")
        if not count.isdigit() or int(count) < 1:
            raise ConfigError(f"--cluster local:N needs N >= 1 worker processes, got {text!r}")
        return ClusterSpec(None, int(count))
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or not scheme or not host or not colon or not port.isdigit():
        raise ConfigError(f"--cluster must be local:N or a scheduler address like "
                          f"tcp://HOST:8786, got {text!r}")
    return ClusterSpec(text)


def require_distributed() -> None:
    """ConfigError with the install command when Dask distributed is not installed."""
    try:
        import distributed  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"--cluster needs Dask distributed: {CLUSTER_HINT} "
                          f"({exc})") from exc


@functools.cache
def code_fingerprint() -> str:
    """A hash of the sources of agents, attacks, bridge and tools (the code that runs)."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for package in ("agents", "attacks", "bridge", "tools"):
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@contextmanager
def dask_client(spec: ClusterSpec) -> Iterator[Any]:
    """A ``distributed.Client`` of ``spec`` whose workers run this code; a local cluster
    listens on 127.0.0.1 only, one thread per worker process, no dashboard."""
    require_distributed()
    from distributed import Client, LocalCluster

    if spec.address is None:
        with LocalCluster(n_workers=spec.local_workers, threads_per_worker=1,
                          processes=True, host="127.0.0.1", dashboard_address=None) as local, \
                Client(local) as client:
            _check_workers(client, spec)
            yield client
        return
    try:
        client = Client(spec.address, timeout=SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--cluster {spec.address}: cannot reach the Dask scheduler "
                          f"({type(exc).__name__}: {exc})") from exc
    with client:
        _check_workers(client, spec)
        yield client


def _check_workers(client: Any, spec: ClusterSpec) -> None:
    try:
        client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
    except TimeoutError as exc:
        raise ConfigError(f"{spec.describe()} has no worker after "
                          f"{WORKERS_TIMEOUT_S:g} s") from exc
    try:
        found = client.run(code_fingerprint)
    except Exception as exc:  # noqa: BLE001 - whatever a worker raised, say which
        raise ConfigError(f"a worker of {spec.describe()} cannot run mavguard "
                          f"({type(exc).__name__}: {exc}); install it on every "
                          f"worker") from exc
    mine = code_fingerprint()
    other = sorted(addr for addr, fp in found.items() if fp != mine)
    if other:
        raise ConfigError(f"workers {', '.join(other)} of {spec.describe()} run other "
                          f"mavguard code than this machine; install the same on every "
                          f"worker")


def run_on_cluster(client: Any, runs: Sequence[RunSpec],
                   progress: Callable[[int, int], None] | None = None,
                   late: float = 0.0) -> list[dict[str, Any]]:
    """``runs`` as tasks on the cluster of ``client`` (submitted in this order); their
    results by index. A run whose task failed for good is recorded as an error."""
    from distributed import as_completed

    futures = client.map(run_or_error, runs, late=late, retries=TASK_RETRIES, pure=False)
    run_of = {f.key: r for f, r in zip(futures, runs, strict=True)}
    results: list[dict[str, Any]] = []
    for future in as_completed(futures):
        try:
            results.append(future.result())
        except Exception as exc:  # noqa: BLE001 - KilledWorker and friends: lose one run only
            results.append(error_result(run_of[future.key], exc))
        if progress:
            progress(len(results), len(runs))
    return sorted(results, key=lambda r: r["index"])
