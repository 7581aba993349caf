"""Re-run fresh monitors on a capture: same inputs as the live agents, same decisions.

For every agent id of the scenario a fresh :class:`agents.supervisor.Supervisor`
and a fresh :class:`bridge.link.Link` (with the scenario's signing key) are
built. The capture is read sequentially in file (= log-time) order; per agent
and tick the recorded ``/uav/{id}/rx`` frames go through ``Link.receive`` and
the same :class:`bridge.protocol.InputAssembler` as live, and the agent's own
believed state comes from ``/uav/{id}/state`` (recorded at the tick's log
time, the value the live supervisor used). A tick is stepped once the log
time moves past it. A truncated capture replays up to its cut (the last,
possibly partial tick is dropped when its state message is missing).

Speed (the same results either way, ``tests/test_replay_chunks.py``): a chunk
located through its message indexes is taken whole (``bridge.replay_job``): the rx
frames an agent does not check are told apart with numpy and never reach Python,
the chunk's states are parsed together; the frames go in as a live agent takes them
(:meth:`bridge.replay_agent.AgentReplayer.take`: a state or monitor report read from its
payload after the link's checks, a report decoded once for every agent that receives it;
anything else through ``Link.receive_views``, field views instead of full pymavlink
messages, the same checks and counters).

Nothing here opens a socket or reads a clock: ``on_frame`` (republishing) and
``progress`` are callbacks supplied by the caller (``tools/commands/replay.py``).
"""

from __future__ import annotations

import gc
import os
import pickle
import signal
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

from bridge.mcap_format import CaptureError
from bridge.mcap_reader import CaptureContents, read_capture
from bridge.replay_agent import ReplayResult, ReplayScenario
from bridge.replay_job import replay_job

__all__ = ["read_metadata", "read_scenario_toml", "replay_capture"]


def read_metadata(capture: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a capture (``scenario``, ``run``, ...), by name.

    They come first in a capture: only the file's head is read.

    Raises
    ------
    CaptureError
        When the file cannot be opened or is not an MCAP file at all.
    """
    info = CaptureContents(Path(capture))
    reader = read_capture(capture, info)
    for _ in reader:  # metadata records come first: one message is enough
        break
    reader.close()
    return info.metadata


def read_scenario_toml(capture: str | Path) -> tuple[str, str]:
    """``(name, toml_text)`` of the scenario stored in a capture's metadata.

    Raises
    ------
    CaptureError
        When the file is not a readable capture, or has no ``scenario`` metadata
        record with a ``toml`` key.
    """
    scenario = read_metadata(capture).get("scenario", {})
    if not scenario.get("toml", "").strip():
        raise CaptureError(f"{capture} has no scenario metadata (not a mavguard capture?)")
    return scenario.get("name", "?"), scenario["toml"]



def replay_capture(
    capture: str | Path,
    scenario: ReplayScenario,
    *,
    on_frame: Callable[[str, bytes, int], None] | None = None,
    progress: Callable[[int], None] | None = None,
    jobs: int = 1,
    monitor_lag: int | None = None,
) -> ReplayResult:
    """Replay ``capture`` through fresh monitors built from ``scenario``.

    Parameters
    ----------
    on_frame : called ``(topic, data, log_time_ns)`` for every raw frame (tx and rx)
        in log-time order, before it is consumed (republishing, pacing).
    progress : called with the log time (ns) whenever it advances.
    jobs : agents are independent in replay; with ``jobs > 1`` (and no ``on_frame``)
        they are split over that many forked worker processes, each reading the
        capture and replaying its share. Same result as ``jobs = 1``.
    monitor_lag : ticks the live monitors ran behind their control
        (``bridge.runtime.AgentLoop.monitor_lag``); None: the capture's ``run``
        metadata record says (``monitor_lag``; 0 when absent, as in lockstep).

    Raises
    ------
    CaptureError
        When the file is not a readable capture. A truncated capture is not an
        error: ``ReplayResult.complete`` is False and ``error`` says why.
    """
    ids = tuple(scenario.swarm.ids)
    jobs = max(1, min(jobs, len(ids)))
    # The objects that exist now (modules, the caller's data: ~45k after the imports of
    # `mavguard replay`) are kept out of the collector while replaying: a full collection
    # traversing them cost ~16 ms per replay, and in a forked worker each one would also
    # copy the pages it touches. Not done if the caller freezes objects itself.
    freeze = gc.get_freeze_count() == 0
    if freeze:
        gc.freeze()
    try:
        if jobs > 1 and on_frame is None and hasattr(os, "fork"):
            groups = [ids[k::jobs] for k in range(jobs)]
            workers = [_Worker(Path(capture), scenario, g, monitor_lag) for g in groups[1:]]
            try:
                parts = [
                    replay_job(Path(capture), scenario, groups[0], None, progress, monitor_lag)
                ]
                initial = _initial_states(scenario)  # while the workers finish theirs
                parts += [w.result() for w in workers]
            finally:
                for w in workers:
                    w.close()
        else:
            parts = [replay_job(Path(capture), scenario, ids, on_frame, progress, monitor_lag)]
            initial = _initial_states(scenario)
    finally:
        if freeze:
            gc.unfreeze()
    summaries = {i: dict(part.summaries[i]) for part in parts for i in part.summaries}
    for i, summary in summaries.items():
        truth = summary["truth"]
        truth.insert(0, [float(v) for v in initial[i - 1]])
        summary["final_truth"] = truth[-1]
    first = parts[0]
    return ReplayResult(
        scenario=scenario.name,
        rate_hz=scenario.rate_hz,
        summaries={i: summaries[i] for i in ids},
        ticks=max(p.ticks for p in parts),
        complete=first.complete,
        error=first.error,
        messages=first.messages,
    )


def _initial_states(scenario: ReplayScenario) -> Any:
    """The initial states that head the truth series: computed in the parent, after any
    fork (the workers need neither them nor the import of numpy.random)."""
    from agents.model import initial_states

    return initial_states(scenario.swarm, scenario.seed)



class _Worker:
    """One forked process replaying a group of agents; its result comes back pickled
    through a pipe (a bare fork: a multiprocessing pool costs ~10 ms more to start)."""

    def __init__(
        self,
        capture: Path,
        scenario: ReplayScenario,
        ids: Sequence[int],
        monitor_lag: int | None,
    ) -> None:
        read_fd, write_fd = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child: replay, send the result (or the error), never return
            status = 1
            try:
                os.close(read_fd)
                try:
                    out: tuple[bool, Any] = (
                        True,
                        replay_job(capture, scenario, ids, None, None, monitor_lag),
                    )
                except Exception as exc:  # re-raised in the parent
                    out = (False, exc)
                with os.fdopen(write_fd, "wb") as pipe:
                    pipe.write(pickle.dumps(out))
                status = 0
            finally:
                os._exit(status)
        os.close(write_fd)
        self._pipe: IO[bytes] | None = os.fdopen(read_fd, "rb")

    def result(self) -> ReplayResult:
        """Wait for the worker; its ReplayResult, or its exception raised here."""
        assert self._pipe is not None
        data = self._pipe.read()  # until the child closes its end
        self._pipe.close()
        self._pipe = None
        os.waitpid(self.pid, 0)
        if not data:
            raise CaptureError("a replay worker process died without a result")
        ok, value = pickle.loads(data)
        if not ok:
            raise value
        result: ReplayResult = value
        return result

    def close(self) -> None:
        """Stop and reap a worker whose result was not taken (the parent failed)."""
        if self._pipe is None:
            return
        self._pipe.close()
        self._pipe = None
        os.kill(self.pid, signal.SIGKILL)
        os.waitpid(self.pid, 0)

