"""The launcher-host line protocol (:mod:`tools.child_protocol`): what a host says is what
the launcher reads, and nothing else is taken for a line of it."""

from __future__ import annotations

import subprocess
import sys

from tools import child_protocol as cp


def test_what_a_host_says_is_what_the_launcher_reads() -> None:
    code = ("from tools import child_protocol as cp; import threading; "
            "cp.say_ready(); e = cp.wait_go(threading.Event(), 10.0); "
            "cp.say_tick(50); cp.say_done(e % 1000)")
    proc = subprocess.run([sys.executable, "-c", code], input=cp.go_line(123_456_789_012),
                          capture_output=True, timeout=30)
    lines = [cp.parse(line) for line in proc.stdout.splitlines()]
    assert lines == [cp.Line(cp.READY, None), cp.Line(cp.TICK, 50), cp.Line(cp.DONE, 12)]


def test_stray_output_is_no_line_and_a_bad_go_no_epoch() -> None:
    for junk in (b"", b"  ", b"tick", b"tick x", b"ready now", b"done 1 2", b"Traceback"):
        assert cp.parse(junk) is None, junk
    assert cp.parse(b"done") == cp.Line(cp.DONE, None)
    code = ("from tools import child_protocol as cp; import threading; "
            "print(cp.wait_go(threading.Event(), 10.0))")
    for bad in (b"go\n", b"go soon\n", b"stop 5\n", b""):
        out = subprocess.run([sys.executable, "-c", code], input=bad, capture_output=True,
                             timeout=30).stdout
        assert out.strip() == b"None", bad
