"""``mavguard audit`` against real endpoints: the naive pymavlink reference (poisoning
found) and a live signed agent behind ``mavguard run --gcs`` (immune to every case)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tools.cli import main
from tools.launcher import launch
from tools.scenario import load_scenario, scenario_from_dict, scenario_table

ROOT = Path(__file__).resolve().parent.parent
KEY_HEX = bytes(range(32)).hex()
CASE_NAMES = ("unsigned request", "timestamp poisoning", "replay", "cross-link replay",
              "idle signer", "identity flood", "CRC-valid garbage", "zero-truncated payload",
              "unknown incompat flag", "bad lengths")


def _audit(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict[str, Any]]:
    status = main(["audit", *argv, "--json"])
    report = json.loads(capsys.readouterr().out)
    return status, report


def _results(report: dict[str, Any]) -> dict[str, str]:
    return {c["case"]: c["result"] for c in report["cases"]}


@pytest.mark.parametrize("argv, says", [
    (["--target", "tcp:127.0.0.1:5760"], "--target must be udp:HOST:PORT"),
    (["--target", "udp:127.0.0.1:0"], "port must be 1..65535"),
    (["--target", "udp:127.0.0.1:9", "--sysid", "0"], "--sysid must be 1..254"),
    (["--target", "udp:127.0.0.1:9", "--flood", "0"], "--flood must be"),
    (["--target", "udp:127.0.0.1:9", "--timeout", "0"], "--timeout must be > 0"),
])
def test_bad_arguments_are_one_line_and_exit_2(argv: list[str], says: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audit", *argv]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1


@pytest.mark.slow
def test_a_live_signed_agent_behind_the_gcs_relay_is_immune_to_every_case(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        naive_audit: subprocess.Popen[str]) -> None:
    del naive_audit  # auditing the naive reference beside this one (the fixture)
    table = scenario_table(load_scenario("hexagon"))
    # unset optional vehicle keys (None) are absent in a scenario file
    table["vehicle"] = {k: v for k, v in table["vehicle"].items() if v is not None}
    table["swarm"].update(agents=2, graph="complete", formation="line")
    table["monitor"]["enabled"] = False
    table.update(clock="realtime", transport="udp", rate_hz=20, duration_s=12.0)
    table["signing"] = {"enabled": True, "key": KEY_HEX}
    scenario = scenario_from_dict(table)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    result: dict[str, Any] = {}
    runner = threading.Thread(target=lambda: result.update(run=launch(
        scenario, tmp_path / "out", gcs=f"udp:127.0.0.1:{port}", quiet=True, record=False)))
    runner.start()
    try:
        status, report = _audit(capsys, "--target", f"udpin:127.0.0.1:{port}", "--sysid", "1",
                                "--signing-key", KEY_HEX, "--probe", "command",
                                "--timeout", "1.0", "--idle", "1", "--flood", "3000")
    finally:
        runner.join(timeout=60)
    assert not runner.is_alive() and result["run"].status == 0
    assert tuple(_results(report)) == CASE_NAMES
    assert set(_results(report).values()) == {"immune"}, report["cases"]
    assert status == 0 and report["immune"]
    gcs = json.loads((tmp_path / "out" / "uav-1.json").read_text())["gcs"]
    # the hostile requests reached the agent and were refused there, not lost on the way
    assert gcs["refused_unsigned"] >= 5 and gcs["writes"] == 0


@pytest.fixture(scope="module")
def naive_audit() -> Iterator[subprocess.Popen[str]]:
    """The naive pymavlink reference endpoint and ``mavguard audit --json`` against it, both
    as children, started by the first test that asks (the live agent's, so that the two
    audits, each mostly waiting for answers, run at the same time: suite time) and awaited
    by the test that checks it."""
    ref = subprocess.Popen([sys.executable, "-m", "tools.reference_endpoint", "--listen",
                            "udp:127.0.0.1:0", "--signing-key", KEY_HEX, "--duration", "60"],
                           cwd=ROOT, stdout=subprocess.PIPE, text=True)
    audit = None
    try:
        assert ref.stdout is not None
        line = ref.stdout.readline()
        assert line.startswith("listening on udp:127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1])
        audit = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "audit", "--target", f"udp:127.0.0.1:{port}",
             "--signing-key", KEY_HEX, "--timeout", "0.5", "--idle", "0.5", "--flood", "2000",
             "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        yield audit
    finally:
        if audit is not None and audit.poll() is None:
            audit.kill()
            audit.wait()
        ref.terminate()
        ref.wait(timeout=10)
        if ref.stdout is not None:
            ref.stdout.close()


@pytest.mark.slow
def test_the_naive_pymavlink_reference_is_found_poisonable(
        naive_audit: subprocess.Popen[str]) -> None:
    out, err = naive_audit.communicate(timeout=120)
    status, report = naive_audit.returncode, json.loads(out)
    results = _results(report)
    assert tuple(results) == CASE_NAMES, err
    assert status == 1 and not report["immune"]
    assert results["timestamp poisoning"] == "vulnerable"
    # what pymavlink does get right is reported so, not as a flaw
    assert results["unsigned request"] == "immune"
    assert results["replay"] == "immune"
    assert results["zero-truncated payload"] == "immune"


@pytest.mark.parametrize("flaw, case", [
    ({"per_peer": True}, "cross-link replay"),
    ({"accept_unsigned": True}, "unsigned request"),
])
def test_flaws_the_naive_endpoint_lacks_are_found_when_added(
        flaw: dict[str, bool], case: str, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.reference_endpoint import ReferenceEndpoint

    for flawed in (False, True):
        endpoint = ReferenceEndpoint(("127.0.0.1", 0), bytes(range(32)),
                                     **(flaw if flawed else {}))
        stop = threading.Event()
        server = threading.Thread(target=endpoint.serve, args=(stop.is_set,))
        server.start()
        try:
            status, report = _audit(capsys, "--target", f"udp:127.0.0.1:{endpoint.address[1]}",
                                    "--signing-key", KEY_HEX, "--timeout", "0.3",
                                    "--case", case)
        finally:
            stop.set()
            server.join(timeout=5)
            endpoint.close()
        assert _results(report) == {case: "vulnerable" if flawed else "immune"}, report
        assert status == (1 if flawed else 0)


def test_a_lost_answer_is_retransmitted_not_taken_for_a_harmed_stream(
        capsys: pytest.CaptureFixture[str]) -> None:
    """The naive endpoint leaving every third answerable request unanswered (a lossy link,
    a busy target): the cases pymavlink passes stay immune (no genuine request went
    unanswered for good), and the poisoned stream still refuses every retransmission."""
    from tools.reference_endpoint import ReferenceEndpoint

    endpoint = ReferenceEndpoint(("127.0.0.1", 0), bytes(range(32)), lose_every=3)
    stop = threading.Event()
    server = threading.Thread(target=endpoint.serve, args=(stop.is_set,))
    server.start()
    cases = ("unsigned request", "timestamp poisoning", "replay", "idle signer")
    try:
        status, report = _audit(capsys, "--target", f"udp:127.0.0.1:{endpoint.address[1]}",
                                "--signing-key", KEY_HEX, "--timeout", "0.2", "--idle", "0.2",
                                *(a for c in cases for a in ("--case", c)))
    finally:
        stop.set()
        server.join(timeout=5)
        endpoint.close()
    assert _results(report) == {"unsigned request": "immune", "timestamp poisoning": "vulnerable",
                                "replay": "immune", "idle signer": "immune"}, report
    assert endpoint.lost >= 3 and status == 1
    evidence = " ".join(c["evidence"] for c in report["cases"])
    assert "(2 tries)" in evidence and "no answer (3 tries)" in evidence, evidence


def test_a_silent_target_is_inconclusive_not_immune(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mute:  # bound, never answers
        mute.bind(("127.0.0.1", 0))
        status, report = _audit(capsys, "--target", f"udp:127.0.0.1:{mute.getsockname()[1]}",
                                "--signing-key", KEY_HEX, "--timeout", "0.2")
    assert status == 1 and not report["immune"]
    assert set(_results(report).values()) == {"inconclusive"}
    assert "genuine requests not all obeyed" in report["cases"][0]["evidence"]
