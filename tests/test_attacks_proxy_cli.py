"""``mavguard proxy`` as a real OS process between two plain UDP sockets of the test."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from attacks.proxy import main as proxy_main

ROOT = Path(__file__).resolve().parents[1]


def lpn_frame(sysid: int, x: float) -> bytes:
    mav = mavlink.MAVLink(None, sysid, 1)
    return mavlink.MAVLink_local_position_ned_message(20, x, 2.0, 0.0, 0.0, 0.0, 0.0).pack(mav)


def decode_x(frame: bytes) -> float:
    msgs = mavlink.MAVLink(None, 255, 1).parse_buffer(frame)
    assert msgs and msgs[0].get_type() == "LOCAL_POSITION_NED", msgs
    return float(msgs[0].x)


def start_proxy(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "tools.cli", "proxy", *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def server() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5)
    yield sock
    sock.close()


@pytest.mark.slow
def test_proxy_process_biases_x_and_stops_on_sigterm(server: socket.socket) -> None:
    port = server.getsockname()[1]
    proc = start_proxy("--listen", "udp:127.0.0.1:0", "--forward", f"udp:127.0.0.1:{port}",
                       "--attack", "bias:axis=x,magnitude=0.5", "--duration", "20")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(5)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("proxy: udp:127.0.0.1:"), first
        listen_port = int(first.split()[1].rsplit(":", 1)[1])
        client.sendto(lpn_frame(2, 1.0), ("127.0.0.1", listen_port))
        data, proxy_addr = server.recvfrom(65535)
        assert decode_x(data) == 1.5
        server.sendto(lpn_frame(3, 4.0), proxy_addr)  # the reply flows back to the client
        back, _ = client.recvfrom(65535)
        assert decode_x(back) == 4.5
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    line = next(t for t in out.splitlines() if t.startswith("proxy: counters "))
    counters = json.loads(line[len("proxy: counters "):])
    assert counters["up_in"] == 1 and counters["up_out"] == 1
    assert counters["down_in"] == 1 and counters["down_out"] == 1
    assert counters["stages"]["up:bias@any"]["altered"] == 1


@pytest.mark.slow
def test_proxy_process_ramps_a_bias(server: socket.socket) -> None:
    # offset = magnitude + rate * (t - start_s), t the proxy's own clock: it only grows
    port = server.getsockname()[1]
    proc = start_proxy("--listen", "udp:127.0.0.1:0", "--forward", f"udp:127.0.0.1:{port}",
                       "--attack", "bias:axis=x,magnitude=0.5,rate=100", "--duration", "20")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(5)
    try:
        assert proc.stdout is not None
        listen_port = int(proc.stdout.readline().split()[1].rsplit(":", 1)[1])
        xs = []
        for _ in range(3):
            client.sendto(lpn_frame(2, 1.0), ("127.0.0.1", listen_port))
            xs.append(decode_x(server.recvfrom(65535)[0]))
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert xs[0] >= 1.5 and xs[0] < xs[1] < xs[2]


@pytest.mark.slow
def test_proxy_process_stops_after_duration(server: socket.socket) -> None:
    port = server.getsockname()[1]
    proc = start_proxy("--listen", "udp:127.0.0.1:0", "--forward", f"udp:127.0.0.1:{port}",
                       "--attack", "drop:probability=1", "--target", "2", "--duration", "0.3",
                       "--quiet")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert out.startswith("proxy: counters ") and len(out.splitlines()) == 1


@pytest.mark.slow
@pytest.mark.parametrize(
    ("attack", "needle"),
    [("laser:x=1", "unknown kind 'laser'"), ("bias:axis=x", "'magnitude' is missing"),
     ("bias:magnitude=1,start_s=30", "'start_s' = 30 is outside the run"),
     ("drop:probability=2", "'probability'"), ("bias:magnitude=1,colour=red", "'colour'")],
)
def test_bad_specs_exit_2_with_one_line(attack: str, needle: str) -> None:
    proc = start_proxy("--listen", "udp:127.0.0.1:0", "--forward", "udp:127.0.0.1:9",
                       "--attack", attack, "--duration", "10")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 2
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err
    assert out == ""


@pytest.mark.parametrize(
    "argv",
    [["--attack", "spoof:magnitude=1"],  # spoof needs --target
     ["--attack", "bias:magnitude=1", "--target", "300"],
     ["--attack", "bias:magnitude=1", "--duration", "0"],
     ["--attack", "bias:magnitude=1,on_s=0.2"],  # on_s without off_s
     ["--attack", "drop:on_s=0.2,off_s=0"],
     ["--attack", "node:magnitude=1,rate=0.1"]],  # rate is a bias key
)
def test_bad_options_in_process(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code = proxy_main(["--listen", "udp:127.0.0.1:0", "--forward", "udp:127.0.0.1:9", *argv])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err


def test_bad_uri_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    code = proxy_main(["--listen", "tcp:127.0.0.1:1", "--forward", "udp:127.0.0.1:9",
                       "--attack", "bias:magnitude=1"])
    assert code == 2 and "--listen" in capsys.readouterr().err


def test_bad_zenoh_endpoint_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    code = proxy_main(["--listen", "zenoh:mg/in", "--forward", "zenoh:mg/out",
                       "--zenoh-listen", "127.0.0.1:7447", "--attack", "bias:magnitude=1"])
    err = capsys.readouterr().err
    assert code == 2 and "endpoint" in err and len(err.strip().splitlines()) == 1


def test_port_in_use_is_one_line_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main as cli_main

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        code = cli_main(["proxy", "--listen", f"udp:127.0.0.1:{port}", "--forward",
                         "udp:127.0.0.1:9", "--attack", "bias:magnitude=1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and "cannot bind" in err and len(err.strip().splitlines()) == 1
