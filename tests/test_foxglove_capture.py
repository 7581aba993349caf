"""The Foxglove channels in capture.mcap (read back with the mcap reader) and
``mavguard replay --foxglove`` watched by a real WebSocket client."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import tomllib
import warnings
from pathlib import Path

import pytest
from capture_runs import SIGNED_REMOVAL, swarm_run
from mcap.reader import make_reader

from bridge.live_merge import LiveMerge
from bridge.mcap_reader import read_capture
from bridge.merge import merge, onboard_logs
from bridge.replay import read_metadata
from bridge.scene import LOG_TOPIC, SCENE_TOPIC, local_to_geodetic, location_topic
from bridge.scene_capture import add_scene_channels
from tools.foxglove_live import scene_config
from tools.scenario import scenario_from_dict

ROOT = Path(__file__).resolve().parent.parent
WELL_KNOWN = {SCENE_TOPIC: "foxglove.SceneUpdate", LOG_TOPIC: "foxglove.Log"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return swarm_run(tmp_path_factory.getbasetemp(), "all-topics", SIGNED_REMOVAL)


def _scenario(capture: Path):  # type: ignore[no-untyped-def]
    return scenario_from_dict(tomllib.loads(read_metadata(capture)["scenario"]["toml"]))


def _read(capture: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, dict]]], int]:
    """Schema name per topic, decoded scene messages per topic, messages in all."""
    names: dict[str, str] = {}
    bodies: dict[str, list[tuple[int, dict]]] = {}
    total = 0
    with capture.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            total += 1
            names[channel.topic] = schema.name if schema is not None else ""
            if schema is not None and schema.name.startswith("foxglove."):
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                bodies.setdefault(channel.topic, []).append((message.log_time,
                                                             json.loads(message.data)))
    return names, bodies, total


def test_capture_carries_the_well_known_channels(run_dir: Path, tmp_path: Path) -> None:
    capture = tmp_path / "capture.mcap"
    shutil.copy(run_dir / "capture.mcap", capture)
    before = [(m.topic, m.log_time_ns, m.data) for m in read_capture(capture)]
    scenario = _scenario(capture)
    added = add_scene_channels(capture, scene_config(scenario))
    names, bodies, total = _read(capture)
    for topic, name in WELL_KNOWN.items():
        assert names[topic] == name
    for i in scenario.swarm.ids:
        assert names[location_topic(i)] == "foxglove.LocationFix"
    # every original message is still there, unchanged and in the same order
    after = [(m.topic, m.log_time_ns, m.data) for m in read_capture(capture)
             if not m.topic.startswith(("/swarm/scene", "/swarm/log")) and
             not m.topic.endswith("/location")]
    assert after == before and added.copied == len(before)
    assert total == len(before) + added.scenes + added.logs + added.locations
    # 4 s at 10 Hz, and the story of the attack in the log
    assert 35 <= added.scenes <= 41
    texts = [b["message"] for _, b in bodies[LOG_TOPIC]]
    assert texts[0] == "attack bias on UAV-2 started"
    assert any(t.startswith("UAV-1 isolated UAV-2") for t in texts)
    assert any(t.startswith("UAV-2 removed from the formation") for t in texts)
    assert "UAV-1: attack isolated at UAV-2 (comm)" in texts  # the agent's STATUSTEXT
    # the last scene: UAV-2 grey (removed) with a red attack label; the others blue
    last = bodies[SCENE_TOPIC][-1][1]["entities"]
    uav = {e["id"]: e for e in last}
    assert uav["uav-2"]["spheres"][0]["color"]["a"] < 1.0
    assert any(t["text"] == "attack: bias" for t in uav["uav-2"]["texts"])
    assert uav["uav-1"]["spheres"][0]["color"]["b"] == 1.0
    assert len(uav["targets"]["spheres"]) == 5  # the removed vehicle has no target
    # a location fix is the truth position projected from the origin
    truth = {json.loads(m.data)["tick"]: json.loads(m.data) for m in read_capture(capture)
             if m.topic == "/uav/3/truth"}
    log_ns, fix = bodies[location_topic(3)][-1]
    body = truth[log_ns // scenario.period_ns]
    lat, lon, _ = local_to_geodetic((body["x"], body["y"], 0.0), scene_config(scenario).origin)
    assert abs(fix["latitude"] - lat) < 1e-9 and abs(fix["longitude"] - lon) < 1e-9
    # `mavguard report` still reads it (it skips the channels it does not plot)
    from tools.report import load_series

    assert sorted(load_series(capture).truth) == list(scenario.swarm.ids)


def test_a_truncated_capture_is_left_as_it_was(run_dir: Path, tmp_path: Path) -> None:
    from bridge.mcap_format import CaptureError

    capture = tmp_path / "capture.mcap"
    data = (run_dir / "capture.mcap").read_bytes()
    capture.write_bytes(data[: len(data) // 2])
    with pytest.raises(CaptureError, match="truncated"):
        add_scene_channels(capture, scene_config(_scenario(run_dir / "capture.mcap")))
    assert capture.read_bytes() == data[: len(data) // 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture.mcap"]


def _messages(capture: Path) -> list[tuple[str, int, int, bytes, str]]:
    """(topic, log time, publish time, data, schema name) of every message, in file order."""
    return [(m.topic, m.log_time_ns, m.publish_time_ns, m.data,
             m.schema.name if m.schema is not None else "") for m in read_capture(capture)]


def _post_pass(logs: list[Path], out: Path, scenario) -> list:  # type: ignore[no-untyped-def]
    """The messages of ``merge`` of ``logs`` with ``add_scene_channels`` applied."""
    merge(logs, out, metadata={})
    add_scene_channels(out, scene_config(scenario))
    return _messages(out)


class _Opens:
    """The files opened while on (an audit hook: one per test process, off otherwise)."""

    hooked = False
    seen: list[str] | None = None

    def __enter__(self) -> list[str]:
        if not _Opens.hooked:
            sys.addaudithook(_Opens._hook)
            _Opens.hooked = True
        _Opens.seen = []
        return _Opens.seen

    def __exit__(self, *exc: object) -> None:
        _Opens.seen = None

    @staticmethod
    def _hook(event: str, args: tuple) -> None:  # type: ignore[type-arg]
        seen = _Opens.seen
        if seen is not None and event == "open" and isinstance(args[0], str | os.PathLike):
            seen.append(Path(args[0]).name)


def test_live_merge_writes_the_scene_once_with_the_post_passs_messages(
    run_dir: Path, tmp_path: Path,
) -> None:
    """The live copy writes the scene as it merges: message for message (topic, times,
    data, schema) what the post-pass makes of the merge, in log-time order, and
    ``finish`` opens no capture file (the post-pass read it and wrote it again)."""
    logs = onboard_logs(run_dir)
    scenario = _scenario(run_dir / "capture.mcap")
    live = LiveMerge(logs, tmp_path / "capture.mcap", metadata={},
                     scene=scene_config(scenario))
    deadline = time.monotonic() + 20
    while not live.copied_all and time.monotonic() < deadline:
        time.sleep(0.01)
    assert live.copied_all, "the live thread did not copy the finished logs in 20 s"
    with warnings.catch_warnings(), _Opens() as opened:
        warnings.simplefilter("error")
        result = live.finish()
    assert live.how == "live" and live.scene_error == ""
    assert [name for name in opened if "capture" in name] == []
    got = _messages(result.out)
    assert got == _post_pass(logs, tmp_path / "post.mcap", scenario)
    added = live.scene_added
    assert added.logs >= 10 and added.scenes > 0 and added.copied == result.messages
    assert len(got) == result.messages + added.scenes + added.logs + added.locations
    assert [m[1] for m in got] == sorted(m[1] for m in got)
    names, _, _ = _read(result.out)
    assert names[SCENE_TOPIC] == "foxglove.SceneUpdate"
    assert result.channels == merge(logs, tmp_path / "alone.mcap").channels  # merged ones


def test_a_capture_merged_afresh_gets_the_scene_from_the_post_pass(
    run_dir: Path, tmp_path: Path,
) -> None:
    """A log that turns up after the live copy started: the logs are merged at the end,
    and the scene is added to that merge by the post-pass, the same messages."""
    logs = onboard_logs(run_dir)
    scenario = _scenario(run_dir / "capture.mcap")
    late = tmp_path / logs[-1].name
    inputs = [*logs[:-1], late]
    live = LiveMerge(inputs, tmp_path / "capture.mcap", metadata={},
                     scene=scene_config(scenario))
    deadline = time.monotonic() + 20
    while not live.copied_all and time.monotonic() < deadline:
        time.sleep(0.01)
    shutil.copy(logs[-1], late)
    result = live.finish()
    assert live.how == f"merged at the end ({late.name} appeared after the start)", live.how
    assert live.scene_error == "" and live.scene_added.logs >= 10
    assert _messages(result.out) == _post_pass(inputs, tmp_path / "post.mcap", scenario)


def test_a_body_the_scene_cannot_read_leaves_the_merge_without_the_scene(
    run_dir: Path, tmp_path: Path,
) -> None:
    """A truth body without its position: the copy fails, the logs are merged
    afresh, the post-pass fails the same way; ``scene_error`` says so and the capture
    is the merge alone."""
    from bridge.recorder import Recorder

    logs = onboard_logs(run_dir)
    odd = tmp_path / "uav-7.mcap"
    with Recorder(odd, metadata={"agent": {"id": "7"}}) as rec:
        rec.json("/uav/7/truth", {"agent": 7, "tick": 0, "t_s": 0.0}, 0)
    live = LiveMerge([*logs, odd], tmp_path / "capture.mcap", metadata={},
                     scene=scene_config(_scenario(run_dir / "capture.mcap")))
    result = live.finish()
    # (the live thread or finish, whichever came to it first, failed on it)
    assert live.how.startswith("merged at the end (the ") and "KeyError('x')" in live.how
    assert live.scene_added is None
    assert live.scene_error.startswith("scene channels not added: KeyError")
    merge([*logs, odd], tmp_path / "alone.mcap", metadata={})
    assert result.out.read_bytes() == (tmp_path / "alone.mcap").read_bytes()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_replay_serves_foxglove(run_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("websockets")
    from foxglove_client import advertised, collect, connect, subscribe

    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "replay", str(run_dir / "capture.mcap"),
         "--out", str(tmp_path / "replay"), "--foxglove", f"127.0.0.1:{port}", "--rate", "1"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with connect(f"ws://127.0.0.1:{port}", timeout_s=30.0) as ws:
            channels = advertised(ws, [SCENE_TOPIC, LOG_TOPIC])
            subs = subscribe(ws, channels, [SCENE_TOPIC, LOG_TOPIC])

            def done(got: dict) -> bool:
                return bool(got[SCENE_TOPIC]) and any(
                    "isolated UAV-2" in b["message"] for _, b in got[LOG_TOPIC])

            got = collect(ws, subs, done, 30.0)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert done(got), {t: len(v) for t, v in got.items()}
    assert f"serving Foxglove on ws://127.0.0.1:{port}" in err
    scene = got[SCENE_TOPIC][-1][1]
    assert [e["id"] for e in scene["entities"]][:6] == [f"uav-{i}" for i in range(1, 7)]
    report = json.loads((tmp_path / "replay" / "report.json").read_text())
    assert report["replay"]["foxglove_messages"] > 0
    assert [d["suspect"] for d in report["decisions"]] == [2, 2, 2, 2]


def test_replay_foxglove_bad_endpoint_is_exit_2(run_dir: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    for bad in ("127.0.0.1:99999", "host:"):
        code = main(["replay", str(run_dir / "capture.mcap"), "--out", str(tmp_path),
                     "--foxglove", bad])
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--foxglove must be HOST:PORT" in err[0]
    assert not (tmp_path / "report.json").exists()
