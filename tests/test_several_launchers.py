"""One swarm, several launchers (issue 19): ``mavguard run --only IDS --connect EP``.

Two launchers, each with its own run directory, whose agents talk only through one Zenoh
router: lockstep results identical to a single launcher's; the parts merge into one
capture that replays to the run's decisions. A launcher with another scenario text, or
one whose TLS CA is not the router's, is refused in one line (exit 2) and leaves no agent.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.transport.zenoh import open_router
from tools.mesh import free_tcp_port

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _launcher(tmp: Path, scenario: str, only: str, ep: str, out: str,
              *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", scenario, "--only", only, "--connect", ep,
         "--out", str(tmp / out), "--quiet", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _agents(out: Path, ids: range) -> dict[int, dict]:
    return {i: json.loads((out / f"uav-{i}.json").read_text()) for i in ids}


def _agent_processes(run_dir: Path) -> list[int]:
    """PIDs of agent processes whose command line names ``run_dir``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").split()
        except OSError:
            continue
        if b"agent" in cmd and str(run_dir).encode() in cmd:
            found.append(int(entry.name))
    return found


def test_two_launchers_on_two_linked_routers_fly_the_single_launchers_swarm(
        tmp_path: Path) -> None:
    """One router per machine, the routers linked, one launcher on each (the README's
    walkthrough); ``removal``: an isolation, the quorum and a graph change across them.
    (One router for both launchers, and node-attack, were tried the same way.)"""
    from bridge.transport.zenoh_config import open_configured, router_config

    # removal flown to 2 s after the removal (4.08 s), not 6 s: the same isolation, quorum
    # and graph change across the launchers
    text = (ROOT / "tools" / "scenarios" / "removal.toml").read_text()
    assert "duration_s = 10.0" in text
    removal = tmp_path / "removal.toml"
    removal.write_text(text.replace("duration_s = 10.0", "duration_s = 6.0"))
    ep_a, ep_b = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(2))
    router_a = open_router([ep_a])
    router_b = open_configured(router_config([ep_b], [ep_a]))
    single = tmp_path / "single"
    procs: list[subprocess.Popen[str]] = []
    try:
        # the single launcher's run beside the two launchers: a host that waits over the
        # 250 ms after which it re-sends its barrier markers changes runtime counters only
        # (marker_resends, markers_repeated), never the frame counters compared below
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "run", str(removal), "--out", str(single),
             "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True))
        procs.append(_launcher(tmp_path, str(removal), "1-3", ep_a, "a", "--wait", "60"))
        procs.append(_launcher(tmp_path, str(removal), "4-6", ep_b, "b", "--wait", "60"))
        for proc in procs:
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err[-2000:]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        router_b.close()
        router_a.close()
    parts = {**_agents(tmp_path / "a", range(1, 4)), **_agents(tmp_path / "b", range(4, 7))}
    whole = _agents(single, range(1, 7))
    for i in range(1, 7):
        for key in ("truth", "decisions", "alarms", "removals", "frames", "missing"):
            assert parts[i][key] == whole[i][key], (i, key)
    rep_a = json.loads((tmp_path / "a" / "report.json").read_text())
    assert rep_a["launcher"]["launchers"] == ["1-3", "4-6"] and rep_a["launcher"]["leader"]
    assert rep_a["runtime"]["barrier_timeouts"] == 0
    # the parts make one capture, which replays to the whole run's decisions
    merged = tmp_path / "all.mcap"
    done = subprocess.run([sys.executable, "-m", "tools.cli", "merge", str(tmp_path / "a"),
                           str(tmp_path / "b"), "--out", str(merged)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(merged), "--out",
                           str(tmp_path / "replay")], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    replayed = json.loads((tmp_path / "replay" / "report.json").read_text())
    live = json.loads((single / "report.json").read_text())

    def key(r: dict) -> list:
        return sorted((d["observer"], d["suspect"], d["tick"]) for d in r["decisions"])

    assert key(replayed) == key(live) and len(key(live)) >= 1
    assert [r["node"] for r in rep_a["removed"]] == [2]  # removed across the two parts


def test_a_launcher_with_another_scenario_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "hexagon.toml"  # the same name, another text
    other.write_text((ROOT / "tools" / "scenarios" / "hexagon.toml").read_text()
                     .replace("duration_s = 10.0", "duration_s = 9.0"))
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_router([ep])
    try:
        a = _launcher(tmp_path, "hexagon", "1-3", ep, "a", "--wait", "8")
        b = _launcher(tmp_path, str(other), "4-6", ep, "b", "--wait", "8")
        outs = [proc.communicate(timeout=60) for proc in (a, b)]
    finally:
        router.close()
    for proc, (_, err) in zip((a, b), outs, strict=True):
        assert proc.returncode == 2, err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and "runs another scenario" in lines[0], err
    assert not _agent_processes(tmp_path / "a") and not _agent_processes(tmp_path / "b")


def test_a_launcher_with_the_wrong_ca_cannot_join(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make test certificates")
    from bridge.transport.zenoh_config import Tls, open_configured, router_config

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)

    def ca(name: str) -> tuple[Path, Path]:
        cert, key = tmp_path / f"{name}.pem", tmp_path / f"{name}.key"
        openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
                "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj",
                f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
                "-addext", "keyUsage=critical,keyCertSign,cRLSign")
        return cert, key

    def node(name: str, signer: tuple[Path, Path]) -> tuple[Path, Path]:
        cert, key, csr, ext = (tmp_path / f"{name}{s}" for s in (".pem", ".key", ".csr",
                                                                 ".ext"))
        ext.write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                       "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
        openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        openssl("x509", "-req", "-in", str(csr), "-CA", str(signer[0]), "-CAkey",
                str(signer[1]), "-CAcreateserial", "-out", str(cert), "-days", "2",
                "-extfile", str(ext))
        return cert, key

    good_ca, bad_ca = ca("ca"), ca("other-ca")
    router_cert = node("router", good_ca)
    stranger = node("stranger", bad_ca)
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    router = open_configured(router_config([ep], tls=Tls(*router_cert, good_ca[0])))
    try:
        done = subprocess.run(
            [sys.executable, "-m", "tools.cli", "run", "hexagon", "--only", "1-6", "--connect", ep,
             "--out", str(tmp_path / "out"), "--quiet", "--wait", "5",
             "--tls-cert", str(stranger[0]), "--tls-key", str(stranger[1]),
             "--tls-ca", str(bad_ca[0])],
            cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        router.close()
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "cannot join the mesh" in lines[0], done.stderr
