"""Linked Zenoh routers on loopback (bridge.transport.zenoh_config, ``mavguard router``):
a sample crosses two linked routers; mutual TLS with the deployment's CA links, with
another CA does not; a wrong password is refused.

Real zenoh sessions on 127.0.0.1 (multicast scouting off), certificates made for the
test by the ``openssl`` command (the ``cryptography`` package is not a dependency).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from agents.errors import TransportError
from bridge.transport.zenoh_config import (
    Tls,
    UserPassword,
    client_config,
    open_configured,
    router_config,
)
from tools.mesh import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
DEADLINE_S = 10.0
REFUSED_WAIT_S = 1.0
"""How long a refused link is given to (not) come up; the accepted ones in the same
tests link in well under a second."""
KEY = "mavguard/test/router"


# ------------------------------------------------------------------ certificates


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def _make_ca(dirpath: Path, name: str) -> tuple[Path, Path]:
    cert, key = dirpath / f"{name}.pem", dirpath / f"{name}.key"
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return cert, key


def _make_node(dirpath: Path, name: str, ca: tuple[Path, Path]) -> tuple[Path, Path]:
    """A node certificate for 127.0.0.1 (server and client use), signed by ``ca``."""
    cert, key, csr = (dirpath / f"{name}.pem", dirpath / f"{name}.key",
                      dirpath / f"{name}.csr")
    ext = dirpath / f"{name}.ext"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]),
             "-CAcreateserial", "-out", str(cert), "-days", "2", "-extfile", str(ext))
    return cert, key


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Tls]:
    """``good-a``, ``good-b``: nodes of the deployment (its CA); ``other``: a node of
    another CA trusting that CA; ``forged``: a certificate of the other CA presented by a
    node that trusts the deployment's CA."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make test certificates")
    d = tmp_path_factory.mktemp("pki")
    ca, other_ca = _make_ca(d, "ca"), _make_ca(d, "other-ca")
    out = {name: Tls(*_make_node(d, name, ca), ca[0]) for name in ("good-a", "good-b")}
    other = _make_node(d, "other", other_ca)
    out["other"] = Tls(*other, other_ca[0])
    out["forged"] = Tls(*other, ca[0])
    return out


@pytest.fixture
def users(tmp_path: Path) -> Path:
    path = tmp_path / "users.txt"
    path.write_text("router-a:pw-a\nrouter-b:pw-b\nuav:pw-uav\n")
    return path


# ------------------------------------------------------------------ helpers


def _ep(proto: str) -> str:
    return f"{proto}/127.0.0.1:{free_tcp_port()}"


def _wait_linked(router: zenoh.Session, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if list(router.info.routers_zid()):
            return True
        time.sleep(0.02)
    return False


def _exchanges(receiver: zenoh.Session, sender: zenoh.Session,
               timeout_s: float = DEADLINE_S) -> bool:
    """``sender`` puts until ``receiver`` gets a sample (routes take a moment to form)."""
    got = threading.Event()
    payloads: list[bytes] = []

    def on_sample(sample: Any) -> None:
        payloads.append(sample.payload.to_bytes())
        got.set()

    sub = receiver.declare_subscriber(KEY, on_sample)
    try:
        end = time.monotonic() + timeout_s
        while not got.is_set() and time.monotonic() < end:
            sender.put(KEY, b"across the routers")
            got.wait(0.05)
    finally:
        sub.undeclare()
    return got.is_set() and payloads[0] == b"across the routers"


@pytest.fixture
def sessions() -> Iterator[list[zenoh.Session]]:
    """Sessions to close at the end, last opened first."""
    opened: list[zenoh.Session] = []
    yield opened
    for s in reversed(opened):
        s.close()


# ------------------------------------------------------------------ tests


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_a_sample_crosses_two_linked_routers(mode: str,
                                             sessions: list[zenoh.Session]) -> None:
    ep_a, ep_b = _ep("tcp"), _ep("tcp")
    router_a = open_configured(router_config([ep_a]))
    sessions.append(router_a)
    sessions.append(open_configured(router_config([ep_b], [ep_a])))
    assert _wait_linked(router_a, DEADLINE_S)
    listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
    on_a = open_configured(client_config([ep_a], mode=mode, listen=listen))
    sessions.append(on_a)
    on_b = open_configured(client_config([ep_b], mode=mode, listen=listen))
    sessions.append(on_b)
    assert _exchanges(on_a, on_b) and _exchanges(on_b, on_a)


def test_mutual_tls_links_with_the_deployment_ca_only(
    pki: dict[str, Tls], sessions: list[zenoh.Session]
) -> None:
    ep_a, ep_b = _ep("tls"), _ep("tls")
    router_a = open_configured(router_config([ep_a], tls=pki["good-a"]))
    sessions.append(router_a)
    sessions.append(open_configured(router_config([ep_b], [ep_a], tls=pki["good-b"])))
    assert _wait_linked(router_a, DEADLINE_S)
    on_a = open_configured(client_config([ep_a], tls=pki["good-b"]))
    sessions.append(on_a)
    on_b = open_configured(client_config([ep_b], tls=pki["good-a"]))
    sessions.append(on_b)
    assert _exchanges(on_a, on_b)
    for name in ("other", "forged"):  # trusts another CA / its certificate is not ours
        with pytest.raises(TransportError, match="cannot open Zenoh session"):
            open_configured(client_config([ep_a], tls=pki[name],
                                          connect_timeout_s=REFUSED_WAIT_S))
    # a router of another CA does not link either
    ep_c = _ep("tls")
    router_c = open_configured(router_config([ep_c], [ep_a], tls=pki["other"]))
    sessions.append(router_c)
    assert not _wait_linked(router_c, REFUSED_WAIT_S)


def test_user_password_wrong_password_is_refused(
    users: Path, sessions: list[zenoh.Session]
) -> None:
    ep_a, ep_b = _ep("tcp"), _ep("tcp")
    router_a = open_configured(router_config(
        [ep_a], auth=UserPassword("router-a", "pw-a", users)))
    sessions.append(router_a)
    sessions.append(open_configured(router_config(
        [ep_b], [ep_a], auth=UserPassword("router-b", "pw-b", users))))
    assert _wait_linked(router_a, DEADLINE_S)
    on_a = open_configured(client_config([ep_a], auth=UserPassword("uav", "pw-uav")))
    sessions.append(on_a)
    on_b = open_configured(client_config([ep_b], auth=UserPassword("uav", "pw-uav")))
    sessions.append(on_b)
    assert _exchanges(on_a, on_b)
    for auth in (UserPassword("uav", "wrong"), UserPassword("nobody", "pw-uav"), None):
        with pytest.raises(TransportError, match="cannot open Zenoh session"):
            open_configured(client_config([ep_b], auth=auth))
    ep_c = _ep("tcp")
    router_c = open_configured(router_config(
        [ep_c], [ep_a], auth=UserPassword("router-b", "wrong", users)))
    sessions.append(router_c)
    assert not _wait_linked(router_c, REFUSED_WAIT_S)


def _start_router(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "tools.cli", "router", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _read_until(proc: subprocess.Popen[str], text: str, timeout_s: float) -> list[str]:
    """Lines of ``proc``'s stdout up to one containing ``text`` (a reader thread, bounded)."""
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if text in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    found.wait(timeout_s)
    return lines


@pytest.mark.slow
def test_router_command_links_two_routers_with_tls_and_passwords(
    pki: dict[str, Tls], users: Path, tmp_path: Path, sessions: list[zenoh.Session]
) -> None:
    """Two ``mavguard router`` processes, mutual TLS and user/password, linked; a client
    on each exchanges a sample; both stop on SIGTERM with status 0."""
    ep_a, ep_b = _ep("tls"), _ep("tls")
    pw_file = tmp_path / "pw-b.txt"
    pw_file.write_text("pw-b\n")

    def tls_args(t: Tls) -> list[str]:
        return ["--tls-cert", str(t.cert), "--tls-key", str(t.key), "--tls-ca", str(t.ca)]

    procs = [
        _start_router(["--listen", ep_a, *tls_args(pki["good-a"]), "--credentials",
                       str(users), "--user", "router-a", "--password", "pw-a"]),
        _start_router(["--listen", ep_b, "--connect", ep_a, *tls_args(pki["good-b"]),
                       "--credentials", str(users), "--user", "router-b",
                       "--password-file", str(pw_file)]),
    ]
    try:
        outs = [_read_until(p, "linked to 1 router(s)", 30.0) for p in procs]
        for out in outs:
            assert out and out[-1] == "linked to 1 router(s)", out
        assert f"listening on {ep_a} (TLS, user/password)" in outs[0][0]
        auth = UserPassword("uav", "pw-uav")
        on_a = open_configured(client_config([ep_a], tls=pki["good-a"], auth=auth))
        sessions.append(on_a)
        on_b = open_configured(client_config([ep_b], tls=pki["good-b"], auth=auth))
        sessions.append(on_b)
        assert _exchanges(on_b, on_a)
        with pytest.raises(TransportError):
            open_configured(client_config([ep_b], tls=pki["good-b"],
                                          auth=UserPassword("uav", "wrong")))
    finally:
        for p in procs:
            p.terminate()
        statuses = [p.wait(timeout=20) for p in procs]
        for p in procs:
            assert p.stdout is not None and p.stderr is not None
            p.stdout.close()
            p.stderr.close()
    assert statuses == [0, 0]
