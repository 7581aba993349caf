"""`mavguard replay` on real captures: same decisions as the run, truncation, republishing."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run

from bridge.codec import new_mavlink
from tools.cli import main


@pytest.fixture(scope="module")
def node_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "node-attack")


@pytest.fixture(scope="module")
def signed_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SIGNED_REMOVAL)


def _key(items: list[dict], *fields: str) -> list[tuple]:
    return [tuple(d[f] for f in fields) for d in items]


def _rewrite(src: Path, dst: Path, edit: Callable[[dict], dict]) -> None:
    """Copy every message of capture ``src`` into ``dst`` with ``edit(metadata)``."""
    from bridge.mcap_reader import CaptureContents, read_capture
    from bridge.recorder import Recorder

    info = CaptureContents(dst)
    msgs = list(read_capture(src, info))
    with Recorder(dst, metadata=edit(dict(info.metadata))) as rec:
        for m in msgs:
            rec.add_raw(m.topic, m.channel.message_encoding, m.schema, m.channel.metadata,
                        m.data, m.log_time_ns, m.publish_time_ns)


def _replay(capture: Path, out: Path, *extra: str) -> dict:
    assert main(["replay", str(capture), "--out", str(out), "--progress", "off", *extra]) == 0
    return json.loads((out / "report.json").read_text())


def test_replay_of_lockstep_capture_reproduces_the_run(node_run: Path, tmp_path: Path) -> None:
    live = json.loads((node_run / "report.json").read_text())
    rep = _replay(node_run / "capture.mcap", tmp_path)
    assert live["decisions"], "the node attack is isolated in the run"
    assert _key(rep["decisions"], "observer", "suspect", "tick", "t_s", "class") == _key(
        live["decisions"], "observer", "suspect", "tick", "t_s", "class"
    )
    assert _key(rep["alarms"], "observer", "kind", "tick") == _key(
        live["alarms"], "observer", "kind", "tick"
    )
    assert rep["monitor_ready_s"] == live["monitor_ready_s"]
    assert rep["formation_error_m"] == live["formation_error_m"]
    for k in ("received", "rejected", "malformed"):
        assert rep["frames"][k] == live["frames"][k]
    assert set(rep) >= {
        "scenario",
        "agents",
        "attacks",
        "decisions",
        "alarms",
        "removed",
        "monitor_ready_s",
        "formation_error_m",
        "frames",
    }
    assert rep["replay"]["complete"] is True and rep["replay"]["ticks"] == 500


def test_replay_of_signed_capture_with_removal(signed_run: Path, tmp_path: Path) -> None:
    live = json.loads((signed_run / "report.json").read_text())
    rep = _replay(signed_run / "capture.mcap", tmp_path)
    assert [r["node"] for r in live["removed"]] == [2]
    assert rep["removed"] == live["removed"]
    assert _key(rep["decisions"], "observer", "suspect", "tick") == _key(
        live["decisions"], "observer", "suspect", "tick"
    )
    for agent in map(str, range(1, 7)):
        for k in ("received", "checked", "unchecked", "accepted", "rejected"):
            assert rep["frames"]["per_agent"][agent][k] == live["frames"]["per_agent"][agent][k]
    assert rep["frames"]["rejected"] == 0


def test_replay_with_the_wrong_key_rejects_every_frame(signed_run: Path, tmp_path: Path) -> None:
    """The replay Link really verifies signatures: a capture whose scenario names another key
    rejects every frame and isolates nobody."""
    capture = tmp_path / "rekeyed.mcap"

    def other_key(meta: dict) -> dict:
        sc = meta["scenario"]
        return dict(meta, scenario=dict(sc, toml=sc["toml"].replace("capture test", "other")))

    _rewrite(signed_run / "capture.mcap", capture, other_key)
    rep = _replay(capture, tmp_path / "out")
    assert rep["decisions"] == [] and rep["removed"] == []
    checked = rep["frames"]["detail"]["checked"]
    assert rep["frames"]["rejected"] == checked > 0
    assert rep["frames"]["detail"]["bad_signature"] == checked
    assert rep["frames"]["detail"]["accepted"] == 0


def test_truncated_capture_replays_to_the_cut(
    node_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live = json.loads((node_run / "report.json").read_text())
    data = (node_run / "capture.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rep = _replay(cut, tmp_path / "out")
    err = capsys.readouterr().err
    assert "incomplete" in err and "warning" in err
    ticks = rep["replay"]["ticks"]
    assert rep["replay"]["complete"] is False and 0.4 * 500 < ticks < 500
    before = [d for d in live["decisions"] if d["tick"] < ticks]
    assert before and _key(rep["decisions"], "observer", "suspect", "tick") == _key(
        before, "observer", "suspect", "tick"
    )
    assert _key(rep["alarms"], "observer", "tick") == _key(
        [a for a in live["alarms"] if a["tick"] < ticks], "observer", "tick"
    )
    assert rep["problems"] and rep["complete"] is False


def test_replay_of_a_non_capture_is_a_clean_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap")
    assert main(["replay", str(junk), "--out", str(tmp_path)]) == 2
    assert "not a readable MCAP capture" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.mcap"), "--out", str(tmp_path)]) == 2


def _udp_receiver() -> tuple[socket.socket, int]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock, sock.getsockname()[1]


def _drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


def test_rate_republishes_frames_over_udp_paced(signed_run: Path, tmp_path: Path) -> None:
    sock, port = _udp_receiver()
    with sock:
        started = time.monotonic()
        rep = _replay(
            signed_run / "capture.mcap",
            tmp_path,
            "--rate",
            "20",
            "--publish",
            f"udp:127.0.0.1:{port}",
            "--topics",
            "/uav/2/tx,/uav/5/tx",
        )
        elapsed = time.monotonic() - started
        frames = _drain(sock)
    assert elapsed >= 4.0 / 20 * 0.9, "paced at 20x real time: a 4 s capture takes >= 0.2 s"
    assert len(frames) == rep["replay"]["republished"] > 0
    parser = new_mavlink(250)
    sysids = set()
    for f in frames:
        msgs = parser.parse_buffer(f)
        assert msgs is not None and len(msgs) == 1
        sysids.add(msgs[0].get_srcSystem())
    assert sysids == {2, 5}
    assert rep["removed"] == json.loads((signed_run / "report.json").read_text())["removed"]


def test_parallel_replay_equals_serial_replay(node_run: Path) -> None:
    from bridge.replay import replay_capture
    from tools.scenario import load_scenario

    scenario = load_scenario("node-attack")
    serial = replay_capture(node_run / "capture.mcap", scenario, jobs=1)
    parallel = replay_capture(node_run / "capture.mcap", scenario, jobs=3)
    assert parallel.summaries == serial.summaries
    assert parallel.decisions == serial.decisions and parallel.ticks == serial.ticks == 500


def test_replay_steps_a_ticks_banks_together_to_the_same_results(
        node_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A job steps the banks of its agents' steps of a tick as one (agents.bank_batch), and
    gives what stepping them one by one gives."""
    from agents import bank_batch
    from bridge.replay import replay_capture
    from tools.scenario import load_scenario

    scenario = load_scenario("node-attack")
    real = bank_batch._step_group
    sizes: list[int] = []

    def counting(banks: list[Any], values: list[Any]) -> Any:
        got = real(banks, values)
        sizes.append(0 if got is None else len(banks))
        return got

    monkeypatch.setattr(bank_batch, "_step_group", counting)
    stacked = replay_capture(node_run / "capture.mcap", scenario, jobs=1)
    # the hexagon's six banks share one design: most ticks step them all as one
    assert sum(sizes) >= 6 * 400, sum(sizes)
    monkeypatch.setattr(bank_batch, "_step_group", lambda banks, values: None)
    alone = replay_capture(node_run / "capture.mcap", scenario, jobs=1)
    assert stacked.summaries == alone.summaries
    assert stacked.decisions == alone.decisions and stacked.ticks == alone.ticks == 500


def test_rate_republishes_frames_over_zenoh(signed_run: Path, tmp_path: Path) -> None:
    import threading

    from bridge.transport.zenoh import open_session, zenoh_config
    from tools.mesh import free_tcp_port

    port = free_tcp_port()
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        with lock:
            got.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))  # type: ignore[attr-defined]

    session = open_session(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        sub = session.declare_subscriber("mavguard/replaytest/**", on_sample)
        rep = _replay(
            signed_run / "capture.mcap",
            tmp_path,
            "--rate",
            "40",
            "--publish",
            f"zenoh:mavguard/replaytest@tcp/127.0.0.1:{port}",
            "--topics",
            "/uav/3/tx",
        )
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with lock:
                if len(got) >= rep["replay"]["republished"]:
                    break
            time.sleep(0.02)
        sub.undeclare()
    finally:
        session.close()
    sent = rep["replay"]["republished"]
    assert sent > 500 and len(got) == sent
    assert {k for k, _ in got} == {"mavguard/replaytest/uav/3/tx"}
    parser = new_mavlink(250)
    assert all(parser.parse_buffer(data)[0].get_srcSystem() == 3 for _, data in got[:50])


def test_capture_without_scenario_needs_scenario_option(
    signed_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capture = tmp_path / "bare.mcap"
    _rewrite(signed_run / "capture.mcap", capture,
             lambda meta: dict(meta, scenario={"name": "all-topics", "toml": ""}))
    assert main(["replay", str(capture), "--out", str(tmp_path / "a")]) == 2
    assert "--scenario" in capsys.readouterr().err
    toml = tmp_path / "all-topics.toml"
    toml.write_text(SIGNED_REMOVAL)
    rep = _replay(capture, tmp_path / "b", "--scenario", str(toml))
    live = json.loads((signed_run / "report.json").read_text())
    assert _key(rep["decisions"], "observer", "suspect", "tick") == _key(
        live["decisions"], "observer", "suspect", "tick"
    )


def test_state_bodies_parse_exactly_as_json_does() -> None:
    """Replay's fast parse of the recorder's state/truth bodies equals json.loads; any
    other layout falls back to json.loads."""
    import numpy as np

    from bridge.recorder import state_bytes, state_from_json
    from bridge.replay_agent import state_of

    rng = np.random.default_rng(11)
    for n in (4, 6):
        for scale in (1e-12, 1.0, 3e5, 1e200):
            for k in range(20):
                values = rng.normal(size=n) * scale
                if k == 0:
                    values[:] = 0.0
                elif k == 1:
                    values = np.round(values)  # integral floats: "2.0", "-0.0"
                data = state_bytes(4, 7 + k, 140_000_000, values)
                body = json.loads(data)
                assert state_of(data) == (body["tick"], state_from_json(body))
                assert state_of(data)[1] == list(values)
    foreign = b'{"tick": 3, "agent": 1, "t_s": 0.06, "x": 1, "vx": 2.5, "y": -1e-3, "vy": 0}'
    assert state_of(foreign) == (3, [1.0, 2.5, -0.001, 0.0])


def test_truth_bodies_parsed_together_equal_one_by_one() -> None:
    """The end-of-replay parse of all truth bodies at once equals :func:`state_of` on each;
    a body in another layout (or holding a newline) sends the whole list one by one."""
    import numpy as np

    from bridge.recorder import state_bytes
    from bridge.replay_agent import state_of, states_of

    rng = np.random.default_rng(5)
    for n in (4, 6):
        bodies = [state_bytes(2, k, 20_000_000 * k, rng.normal(size=n) * 10.0 ** (k % 9 - 4))
                  for k in range(40)]
        bodies[3] = state_bytes(2, 3, 60_000_000, np.zeros(n))
        want = [state_of(b)[1] for b in bodies]
        assert states_of(bodies) == want
        foreign = b'{"tick": 3, "agent": 2, "t_s": 0.06, "x": 1, "vx": 2.5, "y": -1e-3, "vy": 0}'
        spaced = bodies[5].replace(b",", b",\n", 1)  # valid JSON across two lines
        for odd in (foreign, spaced):
            mixed = [*bodies[:7], odd, *bodies[7:]]
            assert states_of(mixed) == [state_of(b)[1] for b in mixed]
    assert states_of([]) == []


def test_replay_designs_are_prefetched_and_failures_left_to_the_supervisors(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``design_all`` fills the design memo the Supervisors read (the same objects); a failing
    prefetch raises nothing (the Supervisor then fails as it always did)."""
    from agents import monitor, riccati
    from agents.filters import MAX_TABLE_BYTES
    from agents.formation import swarm_graph
    from agents.supervisor import Supervisor
    from bridge.replay_agent import design_all
    from tools.scenario import load_scenario

    scenario = load_scenario("node-attack")
    args = (swarm_graph(scenario.swarm), scenario.swarm, scenario.vehicle, scenario.monitor,
            scenario.rate_hz, MAX_TABLE_BYTES)
    monitor.design_bank.cache_clear()
    try:
        design_all(scenario, (2, 5))
        d2, d5 = monitor.design_bank.get((2, *args)), monitor.design_bank.get((5, *args))
        assert d2 is not None and d5 is not None
        assert monitor.design_bank.get((1, *args)) is None
        sup = Supervisor(2, scenario.swarm, scenario.vehicle, scenario.monitor,
                         scenario.rate_hz)
        assert sup.bank is not None and sup.bank.design is d2
        monitor.design_bank.cache_clear()

        def broken(*a: Any, **k: Any) -> Any:
            raise np.linalg.LinAlgError("Singular matrix")

        monkeypatch.setattr(monitor, "design_banks", broken)
        design_all(scenario, (1, 2))  # no exception
        monkeypatch.setattr(riccati, "batch", broken)
        with pytest.raises(np.linalg.LinAlgError):
            Supervisor(1, scenario.swarm, scenario.vehicle, scenario.monitor, scenario.rate_hz)
    finally:
        monitor.design_bank.cache_clear()
