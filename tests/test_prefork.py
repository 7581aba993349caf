"""Hosts forked from the launcher (tools.prefork): spares, their start, their exit.

Each case runs in a fresh interpreter with one BLAS thread, as ``mavguard run`` is (this
test process has other threads, and a process with more than one does not fork).
The flights of forked hosts are in ``tests/test_swarm_processes.py`` (the same results
as fresh interpreters, their command lines, Ctrl-C).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _python(code: str, **env: str) -> dict:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1", **env})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_spare_runs_a_command_and_an_unused_one_is_reaped() -> None:
    got = _python("""
        import json, os, signal, tempfile
        from tools import prefork
        assert prefork.can_fork(), prefork.os_threads()
        used, unused, killed = prefork.spares(3)
        unused.discard()
        try:
            os.waitpid(unused.pid, os.WNOHANG)
            reaped = False
        except ChildProcessError:
            reaped = True
        err = tempfile.TemporaryFile()
        ok = used.start(["--version"], env=dict(os.environ), cwd=os.getcwd(), stderr=err)
        version = ok.stdout.read().decode().strip()
        bad = killed.start(["no-such-command"], env=dict(os.environ), cwd=os.getcwd(),
                           stderr=err)
        code = bad.wait(timeout=20)
        err.seek(0)
        print(json.dumps({"reaped": reaped, "version": version, "rc": ok.wait(timeout=20),
                          "parent": os.getpid(), "pids": [ok.pid, bad.pid],
                          "bad_rc": code, "stderr": err.read().decode()}))
    """)
    assert got["reaped"]
    assert got["version"].startswith("mavguard ") and got["rc"] == 0
    assert got["parent"] not in got["pids"] and len(set(got["pids"])) == 2
    assert got["bad_rc"] == 2 and "no-such-command" in got["stderr"]  # argparse's error


def test_a_fork_opens_zenoh_and_a_kill_shows_as_its_signal() -> None:
    """A Zenoh router in a fork (zenoh's runtime starts there, none ran in the launcher),
    killed by PID: its status is the signal, negative, as ``Popen`` gives it."""
    got = _python("""
        import json, os, select, tempfile
        from tools import prefork
        from tools.mesh import free_tcp_port
        port = free_tcp_port()
        (spare,) = prefork.spares(1)
        router = spare.start(["router", "--listen", f"tcp/127.0.0.1:{port}", "--duration",
                              "30"], env=dict(os.environ), cwd=os.getcwd(),
                             stderr=tempfile.TemporaryFile())
        ready, _, _ = select.select([router.stdout], [], [], 20)
        line = router.stdout.readline().decode() if ready else ""
        running = router.poll()
        router.kill()
        print(json.dumps({"line": line, "running": running, "rc": router.wait(timeout=20),
                          "port": port}))
    """)
    assert f"tcp/127.0.0.1:{got['port']}" in got["line"]
    assert got["running"] is None and got["rc"] == -9


def test_no_fork_when_turned_off_or_with_a_second_thread() -> None:
    got = _python("""
        import json, os, threading, time
        from tools import prefork
        first = prefork.can_fork()
        os.environ[prefork.FORK_ENV] = "0"
        off = prefork.can_fork(), prefork.spares(2)
        del os.environ[prefork.FORK_ENV]
        stop = threading.Event()
        t = threading.Thread(target=stop.wait)
        t.start()
        threaded = prefork.can_fork(), prefork.spares(2)
        stop.set()
        t.join()
        end = time.monotonic() + 2  # the OS thread ends an instant after join() returns
        while not prefork.can_fork() and time.monotonic() < end:
            time.sleep(0.001)
        print(json.dumps({"first": first, "off": [off[0], len(off[1])],
                          "threaded": [threaded[0], len(threaded[1])],
                          "after": prefork.can_fork()}))
    """)
    assert got == {"first": True, "off": [False, 0], "threaded": [False, 0], "after": True}


def test_the_spares_of_a_run_that_fails_before_its_hosts_start_are_reaped(
        tmp_path: Path) -> None:
    """A launch forks its spares before it writes the output directory: when that fails (a
    config error) they are gone before ``launch`` returns, neither running nor zombies."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    got = _python(f"""
        import json, os
        from pathlib import Path
        from agents.errors import ConfigError
        from tools.launcher import launch
        from tools.scenario import load_scenario
        try:
            launch(load_scenario("hexagon"), {str(blocker / "out")!r}, quiet=True, fork=True)
            error = None
        except ConfigError as exc:
            error = str(exc)
        kids = []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    stat = (entry / "stat").read_text()
                except OSError:
                    continue
                if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid():
                    kids.append(int(entry.name))
        print(json.dumps({{"error": error, "children": kids}}))
    """)
    assert got["error"] and "cannot write the output directory" in got["error"]
    assert got["children"] == []
