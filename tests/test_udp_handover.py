"""A UDP socket bound by one owner and handed over to another (the launcher binds the
agents' sockets, the host processes inherit them): held ports cannot be taken, the
inherited socket is the agent's socket of the strangers' ``SO_REUSEPORT`` group, a second
owner (a restarted agent's fresh process) starts empty. Real sockets, a real child process."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.errors import ConfigError, TransportError
from bridge.transport.udp import UdpTransport, bound_socket
from tools.mesh import bind_udp_ports, open_mesh, parse_fds, udp_endpoint

ROOT = Path(__file__).resolve().parent.parent


def _recv_all(transport: UdpTransport, count: int, limit_s: float = 2.0) -> list[bytes]:
    got: list[bytes] = []
    end = time.monotonic() + limit_s
    while len(got) < count and time.monotonic() < end:
        got += transport.recv(0.05)
    return got


def test_the_ports_of_a_mesh_are_held_until_handed_over() -> None:
    mesh = open_mesh("udp", 3, "run", gcs=True, hosts=2)
    try:
        table = mesh.agent_endpoints[1].split(",")
        assert len(table) == 4 and len(mesh.host_endpoints.split(",")) == 2  # 3 + the relay
        ports = [int(a.rsplit(":", 1)[1]) for a in table + mesh.host_endpoints.split(",")]
        assert len(set(ports)) == 6
        for port in ports:  # nobody else can bind one of them now
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, \
                    pytest.raises(OSError) as exc:
                s.bind(("127.0.0.1", port))
            assert exc.value.errno == errno.EADDRINUSE
        args, fds = mesh.handover((2, 3), 1)
        assert args == ["--agent-fds", f"2={fds[0]},3={fds[1]}", "--host-fd", str(fds[2])]
        assert parse_fds(args[1], "--agent-fds") == {2: fds[0], 3: fds[1]}
        assert [mesh.agent_sockets[2].fileno(), mesh.agent_sockets[3].fileno(),
                mesh.host_sockets[1].fileno()] == list(fds)
        mesh.release((2, 3), 1)  # the launcher's copies closed: the ports are free again
        assert mesh.handover((2, 3), 1) == ([], ())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", ports[1]))
        # the relay's endpoint is the table's last socket, already in use
        assert mesh.gcs_endpoint.address == ("127.0.0.1", ports[3])
    finally:
        mesh.close()
    assert not mesh.agent_sockets and not mesh.host_sockets


def test_bad_handover_input_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="--agent-fds: bad entry '2:5'"):
        parse_fds("1=4,2:5", "--agent-fds")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp, \
            pytest.raises(TransportError, match="not an IPv4 UDP socket"):
        UdpTransport.inherit(tcp.fileno())
    unbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with pytest.raises(TransportError, match="not bound"):
        UdpTransport.inherit(os.dup(unbound.fileno()))
    unbound.close()
    (sock,) = bind_udp_ports(1)
    with sock, pytest.raises(ConfigError, match="not 127.0.0.1:1"):
        udp_endpoint(("127.0.0.1", 1), os.dup(sock.fileno()), [])


def test_an_inherited_socket_steers_strangers_and_a_second_owner_starts_empty() -> None:
    held = bound_socket()
    address = held.getsockname()
    with UdpTransport() as peer, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        peer.set_peers([address])
        first = udp_endpoint(address, os.dup(held.fileno()), [peer.address])
        first.limit_strangers([peer.address], per_window=0, window_s=60.0)
        peer.send(b"to the first")
        stranger.sendto(b"junk", address)
        assert _recv_all(first, 1) == [b"to the first"]
        assert first.strangers_dropped == 0  # (queued on the strangers' socket until close)
        first.close()  # its process died; the launcher still holds the socket
        assert first.strangers_dropped == 1
        peer.send(b"while nobody flies it")
        time.sleep(0.05)
        second = udp_endpoint(address, os.dup(held.fileno()), [peer.address])
        held.close()
        assert second.discard_queued() == 1
        second.limit_strangers([peer.address], per_window=0, window_s=60.0)
        stranger.sendto(b"junk again", address)
        peer.send(b"to the second")
        assert _recv_all(second, 1) == [b"to the second"]
        assert second.recv(0.05) == [] and second.frames_received == 1
        assert second.kernel_drops == 0
        second.close()
        assert second.strangers_dropped == 1


CHILD = """
import json, sys, time
from bridge.transport.udp import UdpTransport
fd, peer_port = int(sys.argv[1]), int(sys.argv[2])
t = UdpTransport.inherit(fd, peers=[("127.0.0.1", peer_port)])
t.limit_strangers([("127.0.0.1", peer_port)], per_window=0, window_s=60.0)
print(json.dumps(t.address), flush=True)
got = []
end = time.monotonic() + 5.0
while b"last" not in got and time.monotonic() < end:
    got += t.recv(0.05)
t.send(b"bye")
t.close()
print(json.dumps({"got": [g.decode() for g in got], "strangers_dropped": t.strangers_dropped}))
"""


@pytest.mark.slow
def test_a_child_process_flies_the_socket_its_parent_bound() -> None:
    """As the launcher and a host: bound here, inherited by a child (``pass_fds``), the
    parent's copy closed; the child's strangers' group sorts a stranger's datagram out."""
    (sock,) = bind_udp_ports(1)
    address = sock.getsockname()
    with UdpTransport() as peer, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(sock.fileno()),
                                  str(peer.address[1])], cwd=ROOT, pass_fds=(sock.fileno(),),
                                 stdout=subprocess.PIPE, text=True)
        try:
            sock.close()  # the child's is the only one now
            assert child.stdout is not None
            assert tuple(json.loads(child.stdout.readline())) == address
            peer.set_peers([address])
            stranger.sendto(b"junk", address)
            peer.send(b"first")
            peer.send(b"last")
            assert _recv_all(peer, 1, limit_s=10.0) == [b"bye"]
            out, _ = child.communicate(timeout=10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    assert child.returncode == 0
    assert json.loads(out) == {"got": ["first", "last"], "strangers_dropped": 1}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # the child's exit freed it
        s.bind(address)
