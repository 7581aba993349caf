"""``mavguard sweep --cluster``: a battery's runs as tasks on a Dask distributed cluster.

Real local clusters (worker processes on 127.0.0.1, no dashboard): the quick battery
through ``--cluster local:2`` gives the table and runs of ``--jobs 2``; a worker killed
(by PID) mid-battery costs only the runs it held, which another worker runs again.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tools import sweep_cluster
from tools.battery import load_battery
from tools.cli import main
from tools.mesh import free_tcp_port
from tools.sweep import format_table
from tools.sweep_cluster import ClusterSpec, dask_client, parse_cluster, run_on_cluster

pytest.importorskip("distributed")  # the cluster extra is part of the test extra

ROOT = Path(__file__).resolve().parents[1]
TIMINGS = ("wall_s", "cpu_s")


def _without_timings(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in runs]


@pytest.mark.slow
def test_quick_battery_on_a_local_cluster_gives_the_table_of_jobs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], quick_sweep: dict[str, Any]
) -> None:
    from tools.battery import load_battery

    runs = len(load_battery("quick").runs)
    docs, tables, heads = {}, {}, {}
    out = tmp_path / "cluster"
    assert main(["sweep", "--battery", "quick", "--cluster", "local:2", "--out", str(out)]) == 0
    for name, printed, doc in (
            ("jobs", quick_sweep["printed"], quick_sweep["doc"]),  # --jobs 2, shared
            ("cluster", capsys.readouterr().out.splitlines(),
             json.loads((out / "sweep.json").read_text()))):
        assert printed[0].startswith(f"battery quick: {runs} runs in ")
        heads[name] = printed[0]
        tables[name] = printed[1:-1]  # without the wall time line and the "wrote" line
        docs[name] = doc
    assert heads["cluster"].endswith(" s on a local Dask cluster of 2 worker processes")
    assert tables["cluster"] == tables["jobs"] and len(tables["jobs"]) > 20
    assert format_table(docs["cluster"]["summary"]) == format_table(docs["jobs"]["summary"])
    assert _without_timings(docs["cluster"]["runs"]) == _without_timings(docs["jobs"]["runs"])
    assert docs["cluster"]["summary"]["error_count"] == 0 and len(docs["cluster"]["runs"]) == runs


@pytest.mark.slow
def test_a_worker_lost_mid_battery_costs_only_its_runs(quick_sweep: dict[str, Any]) -> None:
    """SIGKILL to a busy worker process after the first result: the scheduler's story
    shows exactly that worker's runs released by the worker clean-up and then computed
    by a surviving worker; every run ends with the result of an in-process run (the
    session's ``--jobs 2`` battery: :func:`tools.sweep_run.run_one` in a worker of a
    local process pool, the same runs)."""
    runs = sorted(load_battery("quick").runs, key=lambda r: (r.design_key, r.index))[:8]
    done = {r["index"]: r for r in quick_sweep["doc"]["runs"]}
    expected = _without_timings([done[r.index] for r in runs])
    killed: dict[str, Any] = {}
    with dask_client(ClusterSpec(None, 2)) as client:
        pids = client.run(os.getpid)

        def kill_a_busy_worker(done: int, total: int) -> None:
            if killed:
                return
            busy = {addr: keys for addr, keys in client.processing().items() if keys}
            if not busy:  # between a result and the next assignment: at the next result
                return
            addr = sorted(busy)[0]
            os.kill(pids[addr], signal.SIGKILL)
            killed.update(addr=addr, pid=pids[addr], keys=set(busy[addr]), done=done,
                          others={k for a, keys in busy.items() if a != addr for k in keys})

        results = run_on_cluster(client, runs, progress=kill_a_busy_worker)
        assert killed, "no worker was busy at any result"
        story = client.story(*killed["keys"], *killed["others"])
    assert killed["done"] < len(runs)
    with pytest.raises(ProcessLookupError):
        os.kill(killed["pid"], 0)
    assert not [r for r in results if "error" in r]
    assert json.loads(json.dumps(_without_timings(results))) == expected  # as sweep.json has it
    lost = {e[1] for e in story if e[0] == "scheduler" and e[2] == "processing"
            and e[3] == "released" and str(e[5]).startswith("handle-worker-cleanup")}
    assert lost and lost <= killed["keys"], (lost, killed)  # the other worker's: untouched
    redone = {e[1] for e in story if e[0] not in ("scheduler", killed["addr"])
              and e[2] == "executing" and e[3] == "memory"}
    assert lost <= redone


@pytest.mark.slow
def test_a_worker_with_other_mavguard_code_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A ``dask worker`` process whose mavguard is a copy with one changed line joins a
    scheduler: the sweep refuses to run on it (one line, exit 2)."""
    copy = tmp_path / "other"
    for package in ("agents", "attacks", "bridge", "tools"):
        shutil.copytree(ROOT / package, copy / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    with (copy / "tools" / "sweep.py").open("a") as f:
        f.write("# a worker with a local change\n")
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, host="127.0.0.1", dashboard_address=None) as cluster:
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", cluster.scheduler_address,
             "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
            cwd=copy, env={**os.environ, "PYTHONPATH": str(copy)},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            status = main(["sweep", "--battery", "quick", "--cluster",
                           cluster.scheduler_address, "--out", str(tmp_path / "out")])
        finally:
            worker.terminate()
            worker.wait(timeout=30)
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert "run other mavguard code than this machine" in err[0]


def test_cluster_without_the_extra_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    assert main(["sweep", "--battery", "quick", "--cluster", "local:2",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'mavguard[cluster]'" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("args", "says"), [
    (["--cluster", "local:0"], "needs N >= 1 worker processes"),
    (["--cluster", "local:two"], "needs N >= 1 worker processes"),
    (["--cluster", "scheduler"], "must be local:N or a scheduler address"),
    (["--cluster", "tcp://host"], "must be local:N or a scheduler address"),
    (["--cluster", "local:2", "--jobs", "2"], "--jobs and --cluster exclude each other"),
])
def test_bad_cluster_arguments_exit_2_in_one_line(
    args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sweep", "--battery", "quick", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err


def test_an_unreachable_scheduler_exits_2_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setattr(sweep_cluster, "SCHEDULER_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{free_tcp_port()}"  # nobody listens there
    assert main(["sweep", "--battery", "quick", "--cluster", address,
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--cluster {address}: cannot reach the Dask scheduler" in err[0]


def test_parse_cluster() -> None:
    assert parse_cluster("local:3") == ClusterSpec(None, 3)
    assert parse_cluster("tcp://10.0.0.5:8786") == ClusterSpec("tcp://10.0.0.5:8786")
    assert "2 worker processes" in ClusterSpec(None, 2).describe()
