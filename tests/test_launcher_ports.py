"""The launcher's UDP ports cannot be taken between their choice and the hosts' start.

Another process that binds one of a run's ports in that window (parallel runs, a test
binding port 0) once made that run's host fail with "Address already in use". Here a
squatter binds the second agent's port and the second host's barrier port right after
the launcher opened the mesh, before any host is started: the launcher holds the bound
sockets and hands them to the hosts (``pass_fds``), so the squatter is refused and the run
completes.
"""

from __future__ import annotations

import errno
import socket
from pathlib import Path
from typing import Any

import pytest

from tools import launcher as launcher_module
from tools.mesh import hostport
from tools.scenario import load_scenario, overrides

TRIANGLE = """\
name = "tri-ports"
duration_s = 0.4
rate_hz = 50
seed = 3
clock = "lockstep"
transport = "udp"

[swarm]
agents = 3
graph = "cycle"
formation = "circle"
radius_m = 2.0
initial = "formation"
"""


@pytest.mark.slow
def test_a_port_taken_before_the_hosts_start_does_not_fail_the_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scenario_file = tmp_path / "tri.toml"
    scenario_file.write_text(TRIANGLE)
    scenario = overrides(load_scenario(scenario_file))
    real_open_mesh = launcher_module.open_mesh
    squatters: list[socket.socket] = []
    refused: list[tuple[str, int]] = []

    def squat(address: tuple[str, int]) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(address)
        except OSError as exc:
            assert exc.errno == errno.EADDRINUSE
            refused.append(address)
            s.close()
        else:
            squatters.append(s)

    def open_mesh_then_squat(*args: Any, **kwargs: Any) -> Any:
        mesh = real_open_mesh(*args, **kwargs)
        agents = [hostport(a) for a in mesh.agent_endpoints[1].split(",") if a]
        hosts = [hostport(a) for a in mesh.host_endpoints.split(",") if a]
        squat(agents[1])  # agent 2's port
        squat(hosts[1])  # the second host's barrier port
        return mesh

    monkeypatch.setattr(launcher_module, "open_mesh", open_mesh_then_squat)
    try:
        result = launcher_module.launch(scenario, tmp_path / "run", quiet=True, record=False,
                                        agents_per_process=1)
    finally:
        for s in squatters:
            s.close()
    assert result.status == 0, result.problems
    assert len(refused) == 2 and not squatters  # both ports were held: nobody else got them
    assert result.report["complete"] is True
    assert sorted(result.report["frames"]["per_agent"]) == ["1", "2", "3"]
