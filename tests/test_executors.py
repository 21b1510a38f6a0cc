"""The runner's executors: in-process, process pool and Dask give the same rows; workers'
share of the CPUs (BLAS and torch threads); workers stop when the run is interrupted or the
runner is killed."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from _runner_helpers import GOOD, _strip_timing, _write

from roacompare.pipeline import calibration, executors, provenance, runsfile
from roacompare.pipeline import cells as pipeline_cells
from roacompare.pipeline.cells import expand
from roacompare.pipeline.specs import load_spec
from roacompare.tables import main


def test_process_pool_gives_same_rows(tmp_path):
    args = ["--experiment", "table1", "--profile", "smoke", "--quiet", "--estimator", "quadratic"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b"), "--jobs", "2"]) == 0
    ra = pd.read_csv(tmp_path / "a" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    rb = pd.read_csv(tmp_path / "b" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(_strip_timing(ra), _strip_timing(rb))


def test_dask_gives_same_rows(tmp_path):
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    args = ["--experiment", "table1", "--profile", "smoke", "--quiet", "--estimator", "quadratic"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b"), "--executor", "dask", "--jobs", "2"]) == 0
    ra = pd.read_csv(tmp_path / "a" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    rb = pd.read_csv(tmp_path / "b" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(_strip_timing(ra), _strip_timing(rb))


def test_dask_scheduler_that_does_not_answer(tmp_path, capsys):
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    args = [
        "--experiment",
        "table1",
        "--profile",
        "smoke",
        "--quiet",
        "--estimator",
        "quadratic",
        "--out",
        str(tmp_path / "d"),
        "--executor",
        "dask",
        "--scheduler",
        "tcp://127.0.0.1:9",
    ]
    assert main(args) == 2
    assert "does not answer" in capsys.readouterr().err


def test_estimator_failure_rows_recorded(tmp_path, monkeypatch):
    cell = expand(load_spec(_write(tmp_path, GOOD)), ["quadratic"], 0)[0]
    cell["estimator_params"] = {"certifier": "exact"}  # the estimator refuses it
    [row] = pipeline_cells.run_cell(cell)
    assert row["status"] == "failed" and "certifier" in row["message"]
    assert set(row) == set(runsfile.ROW_FIELDS)


def test_calibration_probes_under_a_workers_share_of_the_cpus(monkeypatch):
    # --plan's probes run with the BLAS threads a worker gets (estimators that size
    # themselves to the process, as neural's threads="auto", follow), and the share is
    # part of the cached key
    from threadpoolctl import threadpool_info

    from roacompare.pipeline import calibration

    seen = []
    real = calibration.get_estimator

    def recording(name, **params):
        est = real(name, **params)
        estimate = est.estimate

        def spy(*args, **kw):
            seen.append(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
            return estimate(*args, **kw)

        est.estimate = spy
        return est

    monkeypatch.setattr(calibration, "get_estimator", recording)
    monkeypatch.setattr(calibration, "_save_cache", lambda cache: None)
    cache = {}
    calibration.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert seen == [[1], [1]] and len(cache) == 1
    calibration.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert len(seen) == 2  # cached
    calibration.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache)
    assert len(seen) == 4 and len(cache) == 2  # the process's share: another key
    # another CPU behind the same home directory probes again (its own key)

    monkeypatch.setattr(provenance, "_cpuinfo", lambda: ("Other CPU (family 23, model 49)", {"avx2"}))
    calibration.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert len(seen) == 6 and len(cache) == 3


def test_worker_processes_share_the_cpus():
    # each worker process's BLAS gets cpu_count // jobs threads (two workers with a thread
    # per CPU each ran the neural proofs at half speed on 2 cores)
    code = (
        "import numpy; from threadpoolctl import threadpool_info; "
        "from roacompare.pipeline.executors import _worker_threads; "
        "_worker_threads(1); print(sorted({i['num_threads'] for i in threadpool_info()}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[1]"


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one CPU: torch's default is one thread anyway")
@pytest.mark.parametrize("torch_first", [False, True])
def test_worker_processes_give_torch_their_share(torch_first):
    # torch's intra-op pool defaults to a thread per core; with two workers so on 2 cores a
    # neural estimate's soundness audit took 7 s instead of 1 (torch's tanh in its V).
    # Whether torch starts after the initializer (a cell imports it) or before (a forked
    # parent had), the worker's torch gets the worker's share; variables the user set stay.
    pytest.importorskip("torch")
    first = "import torch; " if torch_first else ""
    code = (
        first
        + "import os; from roacompare.pipeline.executors import _worker_threads; _worker_threads(1); import torch; "
        "print(torch.get_num_threads(), os.environ['OMP_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])"
    )
    env = {k: v for k, v in os.environ.items() if k not in executors.THREAD_ENV}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split() == ["1", "1", "1"]
    env["OMP_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split()[1:] == ["2", "1"]


def _cell_that_marks(cell):
    # stands in for run_cell in a worker: records that it started, sleeps, records that it finished
    from pathlib import Path

    Path(cell["dir"], f"started_{cell['i']}").write_text(str(os.getpid()))
    time.sleep(cell["sleep"])
    Path(cell["dir"], f"finished_{cell['i']}").write_text("")
    return [cell["i"]]


def test_process_pool_stops_running_cells_when_the_run_is_interrupted(tmp_path, monkeypatch):
    # An interrupt (here: the runner closing the executor's generator, what a
    # KeyboardInterrupt raised into it does too) terminates the workers: the running cell
    # never finishes and the queued ones never start, instead of the run waiting for them.
    monkeypatch.setattr(executors, "run_cell", _cell_that_marks)
    cells = [{"dir": str(tmp_path), "i": 0, "sleep": 0.0}] + [
        {"dir": str(tmp_path), "i": i, "sleep": 30.0} for i in range(1, 6)
    ]
    gen = executors.EXECUTORS["processes"](cells, 2, None)
    assert next(gen) == [0]
    deadline = time.monotonic() + 30
    while not (tmp_path / "started_1").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert (tmp_path / "started_1").exists(), "the slow cell never started"
    pid = int((tmp_path / "started_1").read_text())
    gen.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # the worker is gone (and reaped)
    time.sleep(1.0)
    assert not list(tmp_path.glob("finished_[1-5]"))  # no slow cell ran to its end
    assert len(list(tmp_path.glob("started_*"))) <= 3  # the fast one and at most one per worker


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or shutil.which("pgrep") is None, reason="reads /proc and uses pgrep"
)
def test_workers_exit_when_the_runner_is_killed(tmp_path):
    # SIGKILL leaves no handler to stop the pool: the workers used to stay, idle, for good
    out = tmp_path / "k"
    cmd = [
        sys.executable,
        "-m",
        "roacompare.tables",
        "--experiment",
        "table2",
        "--profile",
        "quick",
        "--quiet",
        "--no-plots",
        "--jobs",
        "2",
        "--out",
        str(out),
        "--estimator",
        "quadratic",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    alive = _kill_once_the_workers_started(proc, start=60, poll=0.2)
    assert not alive, f"workers {alive} outlived the runner"


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or shutil.which("pgrep") is None, reason="reads /proc and uses pgrep"
)
def test_a_worker_that_starts_after_the_runner_was_killed_exits(tmp_path):
    # a worker read its parent's pid itself, in its initializer: one that got there after a
    # SIGKILL (a loaded CI machine) read its adopter's pid and stayed for good
    script = tmp_path / "slow_pool.py"
    script.write_text(
        "import time\n"
        "from roacompare.pipeline import executors\n"
        "executors._worker_threads = lambda threads: time.sleep(3)   # a slow start, inherited by fork\n"
        "pool = executors.process_pool(2)\n"
        "futures = [pool.submit(time.sleep, 60) for _ in range(2)]\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, str(script)])
    alive = _kill_once_the_workers_started(proc, start=30, poll=0.05)  # before their initializers ran
    assert not alive, f"workers {alive} outlived the runner"


def _kill_once_the_workers_started(proc, start, poll, grace=20):
    """SIGKILL ``proc`` as soon as two children of it run (polled every ``poll`` s, for up
    to ``start`` s), then wait up to ``grace`` s for them to exit; returns the survivors."""
    kids = []
    deadline = time.monotonic() + start
    while len(kids) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(poll)
        kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert len(kids) >= 2, "the pool's workers did not start"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + grace
    alive = [int(k) for k in kids]
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [k for k in alive if _alive(k)]
    return alive


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_tables_list_rows_in_the_cells_order_whatever_order_they_finished_in(tmp_path):
    # a pool appends cells to runs.csv as they finish: the tables follow the cells' order
    from roacompare.pipeline.outputs import pivot_tables

    out = tmp_path / "cmp"
    assert (
        main(
            [
                "--experiment",
                "comparison",
                "--profile",
                "smoke",
                "--quiet",
                "--no-plots",
                "--out",
                str(out),
                "--estimator",
                "quadratic",
            ]
        )
        == 0
    )
    written = {n: pd.read_csv(out / n) for n in ("comparison_tightness.csv", "audit.csv")}
    runs = pd.read_csv(out / "runs.csv")
    order = list(dict.fromkeys(runs["cell_id"]))  # one process: finished in order
    assert runs.loc[runs["kind"] == "evaluation", "cell_id"].nunique() >= 2
    # the cells finished in reverse order, each cell's rows together (as a pool writes them)
    blocks = [runs[runs["cell_id"] == c] for c in reversed(order)]
    pd.concat(blocks).to_csv(out / "runs.csv", index=False)
    specs, _ = calibration.plan(["comparison"], "smoke", estimators=["quadratic"])
    shuffled = pivot_tables(out, specs)
    assert not shuffled["comparison_tightness.csv"].equals(written["comparison_tightness.csv"])
    ordered = pivot_tables(out, specs, order=order)
    for name, df in written.items():
        pd.testing.assert_frame_equal(ordered[name].reset_index(drop=True), df, check_dtype=False)
    # and a run on a pool writes the tables of a run in one process (timings apart)
    pool = tmp_path / "pool"
    assert (
        main(
            [
                "--experiment",
                "comparison",
                "--profile",
                "smoke",
                "--quiet",
                "--no-plots",
                "--out",
                str(pool),
                "--estimator",
                "quadratic",
                "--jobs",
                "2",
            ]
        )
        == 0
    )
    for name, df in written.items():
        other = pd.read_csv(pool / name)
        keep = [c for c in df.columns if not c.endswith("_s")]
        pd.testing.assert_frame_equal(other[keep], df[keep])
