"""The design cache (agents/design_cache.py): designs kept on disk load to the last bit."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents import design_cache
from agents import filters as filt
from agents.config import EnvironmentConfig
from agents.formation import swarm_graph
from agents.monitor import _filter_key, design_bank
from tools.launcher import run_inprocess
from tools.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """An empty cache that stores every design (and an empty memo, before and after)."""
    root = tmp_path / "designs"
    monkeypatch.setenv(design_cache.ENV, str(root))
    monkeypatch.setattr(design_cache, "MIN_SOLVE_S", 0.0)
    design_bank.cache_clear()
    yield root
    design_bank.cache_clear()


def _key(name: str = "hexagon", **monitor: object) -> filt.FilterKey:
    sc = load_scenario(name)
    vehicle = sc.vehicle
    if monitor.pop("wind", False):  # a common-mode state in the filters
        wind = EnvironmentConfig(wind_accel=(0.3, 0.1, 0.0))
        vehicle = dataclasses.replace(vehicle, environment=wind)
    mon = dataclasses.replace(sc.monitor, **monitor) if monitor else sc.monitor
    key, _ = _filter_key(1, swarm_graph(sc.swarm), sc.swarm, vehicle, mon, sc.rate_hz,
                         filt.MAX_TABLE_BYTES)
    return key


def _solve(key: filt.FilterKey) -> filt.FilterDesign:
    return filt.solve(filt.prepare(key, {j: j for j in key[1].nodes}))


def _same(a: filt.FilterDesign, b: filt.FilterDesign) -> None:
    for f in dataclasses.fields(filt.FilterDesign):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert np.array_equal(x, y, equal_nan=True), f.name
            assert not y.flags.writeable, f.name
        else:
            assert x == y or (x != x and y != y), f.name


@pytest.mark.parametrize("variant", [{}, {"wind": True, "sequential": False}])
def test_a_stored_design_loads_bit_for_bit(cache: Path, variant: dict[str, object]) -> None:
    key = _key(**dict(variant))
    solved = _solve(key)
    assert design_cache.load(key) is None
    design_cache.store(key, solved, 1.0)
    loaded = design_cache.load(key)
    assert loaded is not None and loaded is not solved
    _same(solved, loaded)
    if variant:
        assert loaded.extra_states == 1 and loaded.seq_threshold == np.inf
    # the steady-state tables are the tables' last entries, as the solver makes them
    assert np.shares_memory(loaded.gain_ss, loaded.gain_table)
    assert [p.suffix for p in cache.iterdir()] == [".npz"]


def test_another_key_or_cache_off_does_not_load(cache: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    key = _key()
    design_cache.store(key, _solve(key), 1.0)
    assert design_cache.load(_key(false_alarm_probability=1e-8)) is None
    monkeypatch.setenv(design_cache.ENV, "off")
    assert design_cache.load(key) is None
    design_cache.store(_key(false_alarm_probability=1e-8), _solve(key), 1.0)
    assert len(list(cache.iterdir())) == 1


def test_a_quick_design_is_not_stored(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(design_cache, "MIN_SOLVE_S", 0.25)
    key = _key()
    design_cache.store(key, _solve(key), 0.1)
    assert not cache.exists() or not list(cache.iterdir())


@pytest.mark.parametrize("damage", ["truncate", "flip", "other key"])
def test_a_damaged_file_is_removed_and_solved_again(cache: Path, damage: str) -> None:
    key = _key()
    solved = _solve(key)
    design_cache.store(key, solved, 1.0)
    path = cache / f"{design_cache.digest(key)}.npz"
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":  # inside the gain table: the zip's CRC-32 catches it
        data[len(data) // 2] ^= 0x40
    else:  # a file under this key's name holding another key's design
        other = _key(false_alarm_probability=1e-8)
        design_cache.store(other, _solve(other), 1.0)
        data = bytearray((cache / f"{design_cache.digest(other)}.npz").read_bytes())
    path.write_bytes(bytes(data))
    assert design_cache.load(key) is None
    assert not path.exists()
    again = design_cache.solved(key, lambda: _solve(key))
    _same(solved, again)
    _same(solved, design_cache.load(key))  # stored anew


def test_an_unwritable_cache_is_logged_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          caplog: pytest.LogCaptureFixture) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(design_cache.ENV, str(blocker / "designs"))
    monkeypatch.setattr(design_cache, "MIN_SOLVE_S", 0.0)
    monkeypatch.setattr(design_cache, "_warned", set())
    key = _key()
    with caplog.at_level(logging.WARNING, logger="agents.design_cache"):
        first = design_cache.solved(key, lambda: _solve(key))
        design_cache.solved(key, lambda: _solve(key))
    _same(_solve(key), first)
    assert len([r for r in caplog.records if "cannot write" in r.getMessage()]) == 1


def test_the_least_recently_used_go_first(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    keys = [_key(false_alarm_probability=p) for p in (1e-9, 1e-8, 1e-7)]
    design = _solve(keys[0])
    design_cache.store(keys[0], design, 1.0)
    size = next(cache.iterdir()).stat().st_size
    monkeypatch.setattr(design_cache, "MAX_BYTES", 2 * size + size // 2)
    design_cache.store(keys[1], design, 1.0)
    time.sleep(0.01)
    assert design_cache.load(keys[0]) is not None  # used: now the newer of the two
    design_cache.store(keys[2], design, 1.0)
    names = {p.name for p in cache.iterdir()}
    assert names == {f"{design_cache.digest(k)}.npz" for k in (keys[0], keys[2])}


def test_a_process_waits_for_the_one_solving(cache: Path) -> None:
    """While one solves a key (holding its lock), another asking for it loads it after."""
    key = _key()
    design = _solve(key)
    solving = threading.Event()
    calls: list[str] = []

    def slow() -> filt.FilterDesign:
        calls.append("first")
        solving.set()
        time.sleep(0.3)
        return design

    def second() -> filt.FilterDesign:
        calls.append("second")
        return design

    got: list[filt.FilterDesign] = []
    t = threading.Thread(target=lambda: got.append(design_cache.solved(key, slow)))
    t.start()
    assert solving.wait(10)
    other = design_cache.solved(key, second)
    t.join(10)
    assert calls == ["first"]
    _same(design, other)
    assert [p.suffix for p in cache.iterdir()] == [".npz"]  # the lock file is gone


def test_another_process_loads_what_this_one_stored(cache: Path) -> None:
    """The key's digest is the same in a fresh interpreter (with another hash seed)."""
    key = _key()
    design = design_bank(1, *_args())
    assert design_cache.load(key) is not None
    code = ("import json, hashlib; from agents import design_cache, filters as filt; "
            "from agents.formation import swarm_graph; from agents.monitor import _filter_key; "
            "from tools.scenario import load_scenario; sc = load_scenario('hexagon'); "
            "key, _ = _filter_key(1, swarm_graph(sc.swarm), sc.swarm, sc.vehicle, sc.monitor, "
            "sc.rate_hz, filt.MAX_TABLE_BYTES); d = design_cache.load(key); "
            "print(json.dumps(None if d is None else hashlib.sha256(d.gain_table.tobytes())"
            ".hexdigest()))")
    env = {"PATH": "/usr/bin:/bin", design_cache.ENV: str(cache), "PYTHONHASHSEED": "7",
           "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60, check=True)
    import hashlib

    assert json.loads(out.stdout) == hashlib.sha256(
        design.filters.gain_table.tobytes()).hexdigest()


def _args() -> tuple[object, ...]:
    sc = load_scenario("hexagon")
    return swarm_graph(sc.swarm), sc.swarm, sc.vehicle, sc.monitor, sc.rate_hz


def test_a_run_is_the_same_from_the_cache(cache: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A node attack in lockstep, designs solved (and stored), then loaded: the same flight."""
    sc = load_scenario("node-attack")
    cold = run_inprocess(sc)
    assert any(p.suffix == ".npz" for p in cache.iterdir())
    design_bank.cache_clear()
    stored = design_cache.load
    loads: list[object] = []

    def counted(key: filt.FilterKey) -> filt.FilterDesign | None:
        got = stored(key)
        loads.append(got)
        return got

    monkeypatch.setattr(design_cache, "load", counted)
    warm = run_inprocess(sc)
    assert loads and all(d is not None for d in loads)
    flown = ("frames", "frames_from", "decisions", "alarms", "accusations", "removals",
             "missing", "removed", "ready_tick", "truth", "final_truth", "final_believed")

    def flight(summaries: dict[int, dict[str, object]]) -> str:
        return json.dumps({a: {k: s[k] for k in flown} for a, s in summaries.items()},
                          sort_keys=True, default=repr)

    assert flight(cold) == flight(warm)
    assert any(s["decisions"] for s in warm.values())


def test_a_design_for_one_flight_is_not_kept(cache: Path) -> None:
    """``keep=False`` (a vehicle model the airframe estimated): solved, memoised, not stored."""
    graph, swarm, vehicle, monitor, rate = _args()
    estimated = dataclasses.replace(vehicle, alpha=-0.01)
    design = design_bank(1, graph, swarm, estimated, monitor, rate, keep=False)
    assert design_bank(1, graph, swarm, estimated, monitor, rate) is design  # the memo
    assert not cache.exists() or not list(cache.iterdir())
    design_bank(1, graph, swarm, vehicle, monitor, rate)
    assert len(list(cache.iterdir())) == 1


def test_the_cache_command_lists_and_clears(cache: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    key = _key()
    design_cache.store(key, _solve(key), 1.0)
    assert main(["cache"]) == 0
    out = capsys.readouterr().out
    assert f"{cache}: 1 design(s)" in out and f"{design_cache.digest(key)}.npz" in out
    assert main(["cache", "--clear"]) == 0
    assert "removed 1 design(s)" in capsys.readouterr().out
    assert design_cache.entries() == [] and design_cache.load(key) is None
    monkeypatch.setenv(design_cache.ENV, "off")
    assert main(["cache"]) == 0
    assert "off" in capsys.readouterr().out


def test_a_stopped_holder_of_the_lock_is_not_waited_for(
        cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A process holding a key's lock for longer than LOCK_WAIT_S (stopped, say): another
    asking for the key solves it itself instead of waiting on."""
    monkeypatch.setattr(design_cache, "LOCK_WAIT_S", 0.2)
    key = _key()
    design = _solve(key)
    held, release = threading.Event(), threading.Event()

    def holder() -> None:
        with design_cache._locked(cache, design_cache.digest(key)):
            held.set()
            release.wait(10)

    t = threading.Thread(target=holder)
    t.start()
    try:
        assert held.wait(10)
        calls: list[int] = []
        started = time.monotonic()
        got = design_cache.solved(key, lambda: calls.append(1) or design)  # type: ignore[func-returns-value]
        assert calls == [1] and 0.2 <= time.monotonic() - started < 5
        _same(design, got)
    finally:
        release.set()
        t.join(10)
