"""The launcher's Zenoh hub takes the next free port when the one it found free is taken
before its router binds it (tools.mesh.open_hub): a real router, a real held socket."""

from __future__ import annotations

import socket

import pytest

from agents.errors import TransportError
from tools import mesh


def _held_port() -> socket.socket:
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", 0))
    held.listen()
    return held


def test_a_hub_port_taken_meanwhile_costs_one_more_try(monkeypatch: pytest.MonkeyPatch) -> None:
    with _held_port() as held:
        taken = held.getsockname()[1]
        picks = iter([taken])  # "free" a moment ago; another process holds it now
        real = mesh.free_tcp_port
        monkeypatch.setattr(mesh, "free_tcp_port", lambda host: next(picks, None) or real(host))
        hub, endpoint = mesh.open_hub()
        try:
            assert endpoint.startswith("tcp/127.0.0.1:") and endpoint != f"tcp/127.0.0.1:{taken}"
        finally:
            hub.close()


def test_a_hub_gives_up_after_its_tries(monkeypatch: pytest.MonkeyPatch) -> None:
    with _held_port() as held:
        taken = held.getsockname()[1]
        tried = []
        monkeypatch.setattr(mesh, "free_tcp_port", lambda host: tried.append(taken) or taken)
        with pytest.raises(TransportError, match="in use"):
            mesh.open_hub()
        assert len(tried) == mesh.HUB_TRIES
