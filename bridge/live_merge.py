"""The swarm capture merged while the agents fly: :class:`LiveMerge`.

:func:`bridge.merge.merge` at the end of a run reads every onboard log and writes
``capture.mcap`` while the user waits (~0.07 s for the 6-agent, 10 s scenarios, 5 % of
a lockstep run's wall time over UDP). :class:`LiveMerge` does that merge while the swarm
flies, on the CPU the agents leave idle (over Zenoh enough for all of it; UDP agents keep
two cores nearly busy, and 0.03-0.05 s of it is left for the end), with a thread at the
lowest CPU priority (``SCHED_IDLE``, else nice 19) that follows the logs as the agents
append finished chunks (:class:`bridge.mcap_reader.GrowingFile`) and copies them into the
capture in log-time order. Once the agents are gone,
:meth:`LiveMerge.finish` stops that thread between two tick groups and copies the rest
(the chunks the agents wrote last) in the caller's thread, at the caller's priority.

The capture is the very bytes :func:`~bridge.merge.merge` writes from the finished
logs. With the Foxglove scene (``scene``), the live thread also hands the groups it
copies to a :class:`bridge.scene_capture.SceneWriter`, which decodes the few topics the
scene reads and writes the scene, log and location channels between them: the capture
is then written once, with the messages :func:`~bridge.scene_capture.add_scene_channels`
would give the merge afterwards, and nothing reads it again at the end. Nothing
recorded is lost when the live copy goes wrong (an error, a log not written by
:class:`~bridge.recorder.Recorder`, a thread that does not stop): ``finish`` then merges
the logs afresh, as at the end of a run, and adds the scene to that merge with
:func:`~bridge.scene_capture.add_scene_channels`.

This module imports nothing heavy at import time: the launcher holds one from the
start of a run, and the recorder's imports happen on the low-priority thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, cast

__all__ = ["LiveMerge", "lower_thread_priority"]

POLL_S = 0.02
"""How long the live thread waits for an agent to append more before it looks again."""
STOP_TIMEOUT_S = 30.0
"""How long :meth:`LiveMerge.finish` waits for the live thread to stop before it gives
up on it and merges afresh (it stops within one tick group; the bound is for a machine
so loaded that an idle-priority thread is starved)."""


def lower_thread_priority() -> str:
    """Put the calling thread at the lowest CPU priority it can get; say which.

    ``SCHED_IDLE`` (Linux: runs only on a core nothing else wants, and a waking task
    always preempts it), else nice 19 (a per-thread value on Linux only: elsewhere it
    would slow the whole launcher), else unchanged.
    """
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "idle"
    if sys.platform.startswith("linux"):
        with contextlib.suppress(AttributeError, OSError):
            os.setpriority(os.PRIO_PROCESS, 0, 19)  # 0: the calling thread on Linux
            return "nice 19"
    return "unchanged"


class LiveMerge:
    """:func:`bridge.merge.merge` of onboard logs that are still being written.

    Parameters
    ----------
    inputs : the onboard logs, in merge order (each written in non-decreasing log time by
        one :class:`~bridge.recorder.Recorder`); they must exist (the agents create them
        before they say ready). A missing or empty one is skipped with a warning, as by
        ``merge``.
    out : the capture to write. The live copy goes to ``out`` + ``.part``, renamed to
        ``out`` by :meth:`finish`.
    metadata : the capture's metadata records, or a function that returns them (called
        on the live thread).
    scene : a :class:`bridge.scene.SceneConfig`: the capture also gets the Foxglove
        scene, log and location channels, written by the live copy as it goes (a
        :class:`bridge.scene_capture.SceneWriter`), or, when the logs are merged afresh,
        by :func:`bridge.scene_capture.add_scene_channels` afterwards (a failure there is
        kept in ``scene_error`` and leaves the merged capture as it was). None
        (default): the capture is the merge alone.

    Construct once the writers have opened their logs; call :meth:`finish` once every
    writer is gone (exited or killed), from the thread that constructed it. The live
    thread never waits for more than :data:`POLL_S` without looking at ``finish``'s
    signal, and it stops between two tick groups.
    """

    def __init__(
        self,
        inputs: Sequence[str | Path],
        out: str | Path,
        *,
        metadata: Mapping[str, Mapping[str, str]]
        | Callable[[], Mapping[str, Mapping[str, str]]]
        | None = None,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        poll_s: float = POLL_S,
        scene: Any = None,
    ) -> None:
        self.inputs = [Path(p) for p in inputs]
        self.out = Path(out)
        self.part = self.out.with_name(self.out.name + ".part")
        self._metadata = metadata
        self._compression = compression
        self._chunk_size = chunk_size
        self._poll_s = poll_s
        self._ended = threading.Event()  # the writers are gone: a short read is a cut
        self._stop = threading.Event()  # finish() takes over
        self._copier: Any = None
        self._scene_writer: Any = None
        self._missing: list[Path] = []
        self._error: BaseException | None = None
        self.copied_all = False
        """The live thread copied every log to its end (footer or cut) by itself."""
        self.priority = ""
        """What :func:`lower_thread_priority` got for the live thread."""
        self.how = ""
        """After :meth:`finish`: ``"live"``, or why the logs were merged at the end."""
        self.scene = scene
        self.scene_added: Any = None
        """After :meth:`finish` with ``scene``: the :class:`bridge.scene_capture.SceneAdded`."""
        self.scene_error = ""
        """After :meth:`finish` with ``scene``: why the scene channels are missing, if so."""
        self._thread = threading.Thread(target=self._run, name="live-merge", daemon=True)
        self._thread.start()

    def _metadata_records(self) -> Mapping[str, Mapping[str, str]]:
        md = self._metadata
        return (md() if callable(md) else md) or {}

    def _run(self) -> None:
        try:
            # imports and metadata at the caller's priority (~30 ms of CPU, once); the
            # following and copying at the lowest
            from bridge.mcap_reader import GrowingFile
            from bridge.merge import CopyMerge, present_inputs

            if self.scene is not None:
                from bridge.scene_capture import SceneWriter

                self._scene_writer = SceneWriter(self.scene)
            metadata = self._metadata_records()
            self.priority = lower_thread_priority()
            ended, poll_s = self._ended, self._poll_s
            paths, self._missing = present_inputs(self.inputs)
            self._copier = CopyMerge(
                paths, self.part, metadata,
                self._compression, self._chunk_size,
                opener=lambda p: cast(IO[bytes], GrowingFile(p, ended, poll_s)),
                background=False,  # compression on this thread, at its priority
                scene=self._scene_writer,  # the scene too
            )
            self.copied_all = self._copier.copy(self._stop.is_set)
        except BaseException as exc:  # noqa: BLE001 - finish() merges afresh
            self._error = exc
            if self._copier is not None:
                self._copier.abandon()

    def signal_ended(self) -> None:
        """Tell the live thread the writers are gone (``finish`` does it too)."""
        self._ended.set()

    def finish(self, timeout_s: float = STOP_TIMEOUT_S) -> Any:
        """Stop the live copy, copy the rest, close the capture; the
        :class:`~bridge.merge.MergeResult` (``out`` is the capture; its ``messages``
        count the merged messages, without the scene channels).

        Warns (:class:`~bridge.mcap_format.CaptureTruncatedWarning`) about missing and
        truncated logs, as ``merge`` does. Call once every writer is gone.
        """
        result = self._finish(timeout_s)
        if self.scene is not None and self.how == "live":  # written with the capture
            self.scene_added = self._scene_writer.added(result.out)
        elif self.scene is not None:
            from bridge.scene_capture import add_scene_channels

            try:
                self.scene_added = add_scene_channels(result.out, self.scene)
            except Exception as exc:  # noqa: BLE001 - the merged capture stays as it is
                self.scene_error = f"scene channels not added: {exc!r}"
        return result

    def _finish(self, timeout_s: float) -> Any:
        from bridge.merge import merge, present_inputs, warn_inputs

        self._ended.set()
        self._stop.set()
        self._thread.join(timeout_s)
        copier = self._copier
        if self._thread.is_alive():
            return self._afresh(merge, f"the live copy did not stop within {timeout_s:g} s")
        if self._error is not None or copier is None:
            return self._afresh(merge, f"the live copy failed: {self._error!r}")
        late = present_inputs(self._missing)[0]  # (an empty log that stayed empty is not)
        if late:  # written after the live copy started: its messages must not be lost
            copier.abandon()
            return self._afresh(merge, f"{late[0].name} appeared after the start")
        try:
            if not self.copied_all:
                copier.rec.compress_in_background()  # its worker at the caller's priority
                copier.copy()
            result = copier.finish()
        except Exception as exc:  # noqa: BLE001 - the logs are all there: merge them afresh
            copier.abandon()
            return self._afresh(merge, f"the rest of the copy failed: {exc!r}")
        os.replace(self.part, self.out)
        warn_inputs(self._missing, copier.infos)
        self.how = "live"
        return dataclasses.replace(result, out=self.out)

    def _afresh(self, merge: Callable[..., Any], why: str) -> Any:
        """The end-of-run merge, from the logs (the live copy is dropped)."""
        self.how = f"merged at the end ({why})"
        if not self._thread.is_alive():
            with contextlib.suppress(OSError):
                self.part.unlink()
        return merge(self.inputs, self.out, metadata=self._metadata_records(),
                     compression=self._compression, chunk_size=self._chunk_size)
