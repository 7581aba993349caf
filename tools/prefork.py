"""Host processes forked from the launcher: the imports paid once per run, not once per host.

A ``mavguard run`` host started as ``python -m tools.cli agent ...`` spends ~0.2-0.3 s of
its ~0.3 s to ``ready`` importing numpy, pymavlink and mavguard, and every host of a run
imports the same modules again. The launcher has already imported nearly all of them (the
scenario, the report), so :func:`spare` forks it instead, before it starts any thread or
opens any transport (the launcher imports what the hosts still need first, 25 ms); the
fork then waits on a socket for its command line. :meth:`Spare.start` sends it (arguments,
environment, working directory, and the log and the sockets the host inherits, as file
descriptors over the socket); the fork puts them in place and runs ``mavguard agent`` with
them, as the ``python -m tools.cli`` process would, then exits with its status. It is a
real OS process, a child of the launcher as a ``subprocess.Popen`` one is, in the
launcher's process group (a Ctrl-C in the terminal reaches it too); :class:`Forked` is the
part of ``Popen`` the launcher uses.

Only a process with one OS thread forks (:func:`can_fork`): a fork copies no other thread,
so the copy of a lock that another thread held (zenoh's runtime, a Foxglove server, a BLAS
pool) would stay held in the child. ``mavguard run`` keeps the launcher single-threaded up
to the forks (one BLAS thread, as its hosts have, ``tools.commands.run``), which come
before its Foxglove server, ground-station relay and rendezvous start; anything else (a
launcher in another program, ``MAVGUARD_FORK=0``, a later start of a restarted agent)
starts its hosts as before, with ``subprocess.Popen``. What a host computes does not
depend on how it was started: the same code runs on the same inputs (a forked host also
inherits the launcher's design memo, whose designs are exact).
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, MutableMapping, Sequence
from typing import IO

FORK_ENV = "MAVGUARD_FORK"
"""``0`` starts every host with ``subprocess.Popen`` (a fresh interpreter), as before."""
HOST_MODULES = ("tools.commands.agent", "bridge.host", "bridge.transport.udp",
                "bridge.transport.zenoh_host", "bridge.recorder", "agents.supervisor",
                "numpy.random", "secrets")
"""What a host imports that a launcher has not (imported before the forks: shared pages;
a fork imported ``numpy.random``, ``secrets`` and ``setproctitle`` itself, 14-16 ms,
before this list had them)."""
_started: float | None = None
"""``time.perf_counter()`` when this process, a fork, got its command line."""
_HIGH_FD = 1000
"""The fork moves its own descriptors above this, clear of the numbers it is handed."""
_MAX_MESSAGE = 1 << 20
_WAIT_POLL_S = 0.002


BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""One BLAS thread per host (N agents on a few cores must not each spin a thread pool:
under load an eigenvalue call took 0.34 s instead of 3 ms), and in a launcher that forks
them (no pool thread before the forks)."""


def one_blas_thread(env: MutableMapping[str, str]) -> None:
    """:data:`BLAS_THREAD_VARS` at 1 in ``env`` where not set (before numpy loads)."""
    for var in BLAS_THREAD_VARS:
        env.setdefault(var, "1")


def os_threads() -> int:
    """The number of OS threads of this process (Linux: /proc; elsewhere unknown: 0)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 0


def forked() -> bool:
    """This process is a host forked from its launcher (else started as a fresh one)."""
    return _started is not None


def started_at() -> float | None:
    """``time.perf_counter()`` when this fork got its command line (None: not a fork)."""
    return _started


def can_fork() -> bool:
    """This process may fork hosts: one OS thread, fork available, not turned off."""
    if os.environ.get(FORK_ENV, "1").strip() in ("0", "no", "off"):
        return False
    return hasattr(os, "fork") and os_threads() == 1


class Forked:
    """A started fork, with the part of :class:`subprocess.Popen` the launcher uses."""

    def __init__(self, pid: int, args: Sequence[str], stdin: IO[bytes],
                 stdout: IO[bytes]) -> None:
        self.pid = pid
        self.args = list(args)
        self.stdin: IO[bytes] | None = stdin
        self.stdout: IO[bytes] | None = stdout
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """Its exit status (negative: the signal that killed it), None while it runs."""
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: gone, status unknown
                self.returncode = 255
            else:
                if pid == self.pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(_WAIT_POLL_S)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)


class Spare:
    """A fork of the launcher waiting for its command line (:meth:`start`)."""

    def __init__(self, pid: int, channel: socket.socket, stdin_w: int, stdout_r: int) -> None:
        self.pid = pid
        self._channel: socket.socket | None = channel
        self._stdin_w = stdin_w
        self._stdout_r = stdout_r

    def start(self, args: Sequence[str], *, env: Mapping[str, str], cwd: str,
              stderr: IO[bytes], pass_fds: Sequence[int] = ()) -> Forked:
        """Run ``mavguard`` with ``args`` (``tools.cli`` arguments) in the fork: its stdin and
        stdout pipes to this process, its stderr ``stderr``, and ``pass_fds`` under the same
        numbers as here."""
        assert self._channel is not None, "a spare starts once"
        head = json.dumps({"args": list(args), "env": dict(env), "cwd": cwd,
                           "fds": list(pass_fds)}).encode()
        fds = [stderr.fileno(), *pass_fds]
        try:
            socket.send_fds(self._channel, [head], fds)
        finally:
            self._channel.close()
            self._channel = None
        return Forked(self.pid, args, os.fdopen(self._stdin_w, "wb"),
                      os.fdopen(self._stdout_r, "rb", buffering=0))

    def discard(self) -> None:
        """Not needed: the fork sees its socket close and exits (reaped here)."""
        if self._channel is None:
            return
        self._channel.close()
        self._channel = None
        for fd in (self._stdin_w, self._stdout_r):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(ChildProcessError):
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                pid, _ = os.waitpid(self.pid, os.WNOHANG)
                if pid == self.pid:
                    return
                time.sleep(_WAIT_POLL_S)
            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)


def import_host_modules() -> None:
    """Import what a host needs before forking (the forks share those pages)."""
    import importlib

    for name in HOST_MODULES:
        importlib.import_module(name)
    with contextlib.suppress(ImportError):  # (_retitle does without it)
        import setproctitle  # noqa: F401


def spare() -> Spare:
    """Fork this process into a :class:`Spare` (call :func:`can_fork` first)."""
    for stream in (sys.stdout, sys.stderr):  # what is buffered here is not the fork's
        with contextlib.suppress(Exception):
            stream.flush()
    parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    stdin_r, stdin_w = os.pipe()  # (not inheritable: a later Popen child gets none of them)
    stdout_r, stdout_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover (the fork: covered by tests through its exit status)
        code = 1
        try:
            parent.close()
            code = _child(child, stdin_r, stdout_w)
        except SystemExit as exc:  # as the interpreter would exit with it
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if exc.code is not None and not isinstance(exc.code, int):
                print(exc.code, file=sys.stderr)
        except BaseException:  # noqa: BLE001 (a fork never returns into the launcher)
            with contextlib.suppress(Exception):
                import traceback

                traceback.print_exc()
        finally:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
                sys.stderr.flush()
            os._exit(code)
    child.close()
    os.close(stdin_r)
    os.close(stdout_w)
    return Spare(pid, parent, stdin_w, stdout_r)


def _child(channel: socket.socket, stdin_r: int, stdout_w: int) -> int:
    """The fork: wait for the command line, take the descriptors, run ``mavguard``."""
    # the launcher's handlers are not a host's (the agent command sets its own)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGCHLD, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_DFL)
    gc.freeze()  # the launcher's objects: never collected here (no finaliser closes an fd)
    keep = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, _HIGH_FD)
            for fd in (channel.fileno(), stdin_r, stdout_w)]
    chan_fd, in_fd, out_fd = keep
    channel.detach()
    os.close(stdin_r)
    os.close(stdout_w)
    os.closerange(3, _HIGH_FD)  # the launcher's files and pipes are not this host's
    chan = socket.socket(fileno=chan_fd)
    try:
        msg, fds, _, _ = socket.recv_fds(chan, _MAX_MESSAGE, 64)
    except (OSError, KeyboardInterrupt):
        return 0
    if not msg:  # the launcher did not need this spare
        return 0
    while True:  # the rest of the command line, up to the launcher's close
        more = chan.recv(_MAX_MESSAGE)
        if not more:
            break
        msg += more
    chan.close()
    global _started
    _started = time.perf_counter()
    head = json.loads(msg)
    _retitle([sys.executable, "-m", "tools.cli", *head["args"]])
    # clear of the numbers wanted below (the received ones are the lowest free: 3, 4, ...)
    high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, _HIGH_FD) for fd in fds]
    for fd in fds:
        os.close(fd)
    stderr_fd, passed = high[0], high[1:]
    os.dup2(in_fd, 0)
    os.dup2(out_fd, 1)
    os.dup2(stderr_fd, 2)
    for fd in (in_fd, out_fd, stderr_fd):
        os.close(fd)
    for want, got in zip(head["fds"], passed, strict=True):
        os.dup2(got, want)  # inheritable, as pass_fds makes them
        os.close(got)
    sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False))
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True)
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), write_through=True,
                                  errors="backslashreplace")
    os.environ.clear()
    os.environ.update(head["env"])
    os.chdir(head["cwd"])
    import logging

    root = logging.getLogger()
    for handler in list(root.handlers):  # the launcher's, on its streams
        root.removeHandler(handler)
    from tools.cli import main

    sys.argv = ["mavguard", *head["args"]]
    return main(head["args"])


def _retitle(argv: Sequence[str]) -> None:
    """Show the host's command line in ``ps`` and ``/proc/PID/cmdline`` (one string: the
    arguments joined by spaces), as a started one has, not the launcher's it was forked
    with (``setproctitle``; without it only the 15-character name changes)."""
    try:
        import setproctitle
    except ImportError:
        with contextlib.suppress(OSError):
            with open("/proc/self/comm", "w") as comm:
                comm.write("mavguard-agent")
        return
    setproctitle.setproctitle(" ".join(argv))


def spares(count: int) -> list[Spare]:
    """``count`` spares, or none when this process may not fork (:func:`can_fork`)."""
    if count <= 0 or not can_fork():
        return []
    import_host_modules()
    if not can_fork():  # an import started a thread: start hosts the usual way
        return []
    return [spare() for _ in range(count)]


def start(spare_: Spare | None, cmd: Sequence[str], *, env: Mapping[str, str], cwd: str,
          stderr: IO[bytes], pass_fds: Sequence[int]) -> subprocess.Popen[bytes] | Forked:
    """``cmd`` (``[python, -m, tools.cli, ...]``) in ``spare_`` when there is one, else
    with ``subprocess.Popen``: a handle with the ``Popen`` methods the launcher uses."""
    if spare_ is not None:
        assert list(cmd[1:3]) == ["-m", "tools.cli"], cmd
        return spare_.start(cmd[3:], env=env, cwd=cwd, stderr=stderr, pass_fds=pass_fds)
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=stderr, cwd=cwd, pass_fds=tuple(pass_fds), env=dict(env))
