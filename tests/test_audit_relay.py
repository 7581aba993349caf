"""The ``--gcs`` relay does not re-sign (ArduPilot/MAVProxy #1683): what a ground station
sends reaches the mesh byte for byte, an unsigned frame stays unsigned."""

from __future__ import annotations

import socket

from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.signing import sign_frame
from bridge.transport.udp import UdpTransport
from tools.mesh import GcsRelay

KEY = bytes(range(32))


def test_the_gcs_relay_forwards_ground_station_frames_unchanged_and_unsigned() -> None:
    request = dialect.MAVLink_param_request_read_message(1, 0, b"", 0).pack(
        codec.new_mavlink(255, 190))
    unsigned = bytes(request)
    signed = sign_frame(unsigned, KEY, 7, 10**12)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ground, \
            UdpTransport() as agent, UdpTransport(peers=[]) as mesh_side:
        ground.bind(("127.0.0.1", 0))
        ground.settimeout(2.0)
        mesh_side.set_peers([agent.address])
        relay = GcsRelay(mesh_side, ground.getsockname())
        try:
            got = []
            for frame in (unsigned, signed):
                ground.sendto(frame, relay.sock.getsockname())
                got += agent.recv(2.0)
        finally:
            relay.close()
    assert got == [unsigned, signed]
    assert not got[0][2] & codec.IFLAG_SIGNED
