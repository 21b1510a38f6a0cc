"""Specs, the runner's resume and executors, and the tables CLI end to end (smoke profile)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from roacompare import runner
from roacompare.runner import SpecError, expand, load_spec
from roacompare.tables import main


def _strip_timing(df):
    return df[[c for c in df.columns if not c.endswith("_s")]]


def _write(tmp_path, text, name="spec.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD = """
name = "mini"
kind = "synthesis"
benchmarks = ["pendulum_a"]
objectives = ["K_O"]
particles = [4]
weights = [1.0, 1.0]
runs = 2
max_iter = 2
patience = 2
points_per_dim = 15
"""


@pytest.mark.parametrize("name", runner.available_experiments())
@pytest.mark.parametrize("profile", runner.PROFILES)
def test_shipped_specs_load(name, profile):
    spec = load_spec(name, profile)
    assert spec["name"] == name and len(spec["spec_hash"]) == 16


def test_spec_errors_name_file_and_key(tmp_path):
    with pytest.raises(SpecError, match="unknown experiment 'table9'"):
        load_spec("table9")
    with pytest.raises(SpecError, match="unknown profile"):
        load_spec("table1", "slow")
    cases = [
        (GOOD.replace("runs = 2", "runs = 'two'"), "key 'runs': expected an integer >= 1"),
        (GOOD.replace("particles = [4]", "particles = []"), "key 'particles': expected a non-empty list"),
        (GOOD + "colour = 3\n", "unknown key 'colour'"),
        (GOOD.replace('["pendulum_a"]', '["pendulum_z"]'), "unknown benchmark"),
        (GOOD.replace("max_iter = 2\n", ""), "missing key"),
        (GOOD + "[profiles.quick]\nrunz = 1\n", "unknown key 'profiles.quick.runz'"),
        (GOOD + "[profiles.fast]\n", "unknown profile"),
        (GOOD.replace('kind = "synthesis"', 'kind = "magic"'), "key 'kind'"),
        ("name = [", "not valid TOML"),
    ]
    for text, word in cases:
        path = _write(tmp_path, text)
        with pytest.raises(SpecError, match=word) as info:
            load_spec(path)
        assert "spec.toml" in str(info.value)


def test_expand_and_seeds_are_deterministic():
    spec = load_spec("table2", "smoke")
    a, b = expand(spec, ["quadratic"], seed=0), expand(spec, ["quadratic"], seed=0)
    assert a == b and len({c["cell_id"] for c in a}) == len(a)
    c = expand(spec, ["quadratic"], seed=1)
    assert [x["seed"] for x in a] != [x["seed"] for x in c]


def test_same_command_twice_gives_identical_rows(tmp_path):
    args = ["--experiment", "table1", "--profile", "smoke", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    ra = pd.read_csv(tmp_path / "a" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    rb = pd.read_csv(tmp_path / "b" / "runs.csv").sort_values("cell_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(_strip_timing(ra), _strip_timing(rb))
    ta = pd.read_csv(tmp_path / "a" / "table1_quadratic.csv")
    tb = pd.read_csv(tmp_path / "b" / "table1_quadratic.csv")
    pd.testing.assert_frame_equal(_strip_timing(ta), _strip_timing(tb))


def test_every_output_file(tmp_path):
    out = tmp_path / "all"
    assert main(["--profile", "smoke", "--quiet", "--out", str(out)]) == 0
    for name in [
        "runs.csv",
        "report.csv",
        "table1_quadratic.csv",
        "table1_sampling.csv",
        "table2_quadratic.csv",
        "fig1_trajectories.csv",
        "fig2_mass_quadratic.csv",
        "fig3_grid_quadratic.csv",
        "fig3_grid_sampling.csv",
        "comparison_tightness.csv",
        "comparison_ranking.csv",
        "comparison_cross.csv",
        "audit.csv",
        "pareto_quadratic.csv",
    ]:
        df = pd.read_csv(out / name)  # plain CSV, no options
        assert len(df) > 0, name
    t2 = pd.read_csv(out / "table2_quadratic.csv")
    assert {
        "benchmark",
        "gain_range",
        "particles",
        "pct_cost_K_O",
        "pct_cost_K_max",
        "pct_roa_K_O",
        "pct_roa_K_max",
        "time_min_s",
        "time_median_s",
        "time_max_s",
        "n_runs",
    } <= set(t2.columns)
    report = pd.read_csv(out / "report.csv")
    keys = set(report["key"])
    assert {"numpy", "cvxpy", "clarabel", "python", "cpu", "git_commit", "table2", "start", "end"} <= keys
    fig1 = pd.read_csv(out / "fig1_trajectories.csv")
    assert set(fig1["controller"]) == {"K_LQR", "K_O", "K_max"}
    assert set(fig1["initial"]) == {"pi/6", "5pi/12", "pi/2", "0.3333pi"}
    # rerun: everything read back, nothing recomputed
    before = (out / "runs.csv").read_bytes()
    assert main(["--profile", "smoke", "--quiet", "--out", str(out)]) == 0
    assert (out / "runs.csv").read_bytes() == before


def test_reports_describe_every_experiment_in_the_directory(tmp_path, capsys):
    # two commands into one --out: the second's report.md and report.csv describe both
    out = tmp_path / "o"
    args = ["--profile", "smoke", "--quiet", "--no-plots", "--out", str(out), "--estimator", "quadratic"]
    assert main(args + ["--experiment", "table1"]) == 0
    table1 = (out / "table1_quadratic.csv").read_bytes()
    capsys.readouterr()
    assert main(args + ["--experiment", "fig3"]) == 0
    assert "fig3 (this command), table1 (an earlier command)" in capsys.readouterr().err
    md = (out / "report.md").read_text()
    assert "### table1: " in md and "### fig3: " in md and "### table1_quadratic.csv" in md
    assert "(a) K_O's ROA close to K_max's" in md  # table1's claim, checked from its table
    report = pd.read_csv(out / "report.csv")
    assert set(report.loc[report["section"] == "spec", "key"]) == {"table1", "fig3"}
    assert (out / "table1_quadratic.csv").read_bytes() == table1  # read back, not written again
    # an experiment whose name extends table1's: its tables are its own, not table1's
    # tables of an estimator "clipped_quadratic"
    assert main(args + ["--experiment", "table1_clipped"]) == 0
    capsys.readouterr()
    md = (out / "report.md").read_text()
    summary = md.split("## Summary")[1].split("## The paper")[0]
    assert "### table1_clipped: " in summary and "clipped_quadratic" not in summary
    # the same spec with another estimator: report.csv names both, as the tables show both
    assert main(args[:-1] + ["sampling", "--experiment", "table1"]) == 0
    report = pd.read_csv(out / "report.csv")
    assert (
        report.loc[(report["section"] == "estimators") & (report["key"] == "table1"), "value"].item()
        == "sampling quadratic"
    )


def test_changed_spec_or_seed_is_refused(tmp_path, capsys):
    spec = _write(tmp_path, GOOD)
    out = str(tmp_path / "o")
    assert main(["--experiment", spec, "--quiet", "--out", out, "--estimator", "quadratic"]) == 0
    _write(tmp_path, GOOD.replace("points_per_dim = 15", "points_per_dim = 17"))
    assert main(["--experiment", spec, "--quiet", "--out", out, "--estimator", "quadratic"]) == 2
    assert "different spec" in capsys.readouterr().err
    assert main(["--experiment", spec, "--quiet", "--out", out, "--estimator", "quadratic", "--seed", "5"]) == 2
    assert "another seed" in capsys.readouterr().err
    assert main(["--experiment", spec, "--quiet", "--out", out, "--estimator", "quadratic", "--fresh"]) == 0


def test_bad_cli_input(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["--experiment", "nope", "--out", out]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert main(["--experiment", "table1", "--estimator", "nope", "--out", out]) == 2
    assert "unknown estimator" in capsys.readouterr().err
    assert main(["--experiment", "table1", "--profile", "fast", "--out", out]) == 2
    assert "unknown profile" in capsys.readouterr().err


def test_torn_last_line_is_dropped(tmp_path):
    out = tmp_path / "t"
    spec = _write(tmp_path, GOOD)
    args = ["--experiment", spec, "--quiet", "--out", str(out), "--estimator", "quadratic"]
    assert main(args) == 0
    full = pd.read_csv(out / "runs.csv")
    data = (out / "runs.csv").read_bytes()
    lines = data.split(b"\n")
    (out / "runs.csv").write_bytes(b"\n".join(lines[:-2]) + b"\n" + lines[-2][:30])  # a half row
    assert main(args) == 0
    again = pd.read_csv(out / "runs.csv")
    assert len(again) == len(full)
    pd.testing.assert_frame_equal(
        _strip_timing(full.sort_values("cell_id").reset_index(drop=True)),
        _strip_timing(again.sort_values("cell_id").reset_index(drop=True)),
    )


def _cli(out, *extra):
    # in-process cells: a SIGKILL then leaves no orphaned pool workers behind
    return [
        sys.executable,
        "-m",
        "roacompare.tables",
        "--experiment",
        "table2",
        "--profile",
        "smoke",
        "--quiet",
        "--no-plots",
        "--jobs",
        "1",
        "--out",
        str(out),
        *extra,
    ]


def _wait_rows(path, n, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.exists() and path.read_text().count("\n") >= n + 1:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    ref = tmp_path / "ref"
    subprocess.run(_cli(ref, "--estimator", "quadratic"), check=True, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli(out, "--estimator", "quadratic"), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert _wait_rows(out / "runs.csv", 1, proc), "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = pd.read_csv(out / "runs.csv")
    assert 1 <= len(kept)
    done = subprocess.run(_cli(out, "--estimator", "quadratic"), check=True, capture_output=True, text=True)
    total = len(pd.read_csv(ref / "runs.csv"))
    assert f"{total - len(kept)} cells computed, {len(kept)} read back" in done.stdout
    a = pd.read_csv(ref / "table2_quadratic.csv")
    b = pd.read_csv(out / "table2_quadratic.csv")
    pd.testing.assert_frame_equal(_strip_timing(a), _strip_timing(b))
    resumed = pd.read_csv(out / "runs.csv")
    pd.testing.assert_frame_equal(resumed.iloc[: len(kept)], kept)  # finished rows untouched


def test_ctrl_c_keeps_finished_rows(tmp_path):
    out = tmp_path / "int"
    # the quick profile's table2 runs for minutes: the interrupt always arrives mid-run
    cmd = [
        sys.executable,
        "-m",
        "roacompare.tables",
        "--experiment",
        "table2",
        "--profile",
        "quick",
        "--quiet",
        "--jobs",
        "1",
        "--out",
        str(out),
        "--estimator",
        "quadratic",
        "--estimator",
        "sampling",
    ]
    # A shell without job control starts background jobs with SIGINT ignored, and Python
    # then installs no KeyboardInterrupt handler: give the child a terminal's default.
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert _wait_rows(out / "runs.csv", 1, proc), "the run finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "finished rows kept" in err
    rows = pd.read_csv(out / "runs.csv")
    assert len(rows) >= 1 and rows["status"].notna().all()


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
    [row] = runner.run_cell(cell)
    assert row["status"] == "failed" and "certifier" in row["message"]
    assert set(row) == set(runner.ROW_FIELDS)


def test_foreign_files_are_never_touched(tmp_path, capsys):
    # a directory with someone else's files and no roacompare manifest is refused
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "chapter.csv").write_text("a,b\n1,2\n")
    args = ["--experiment", "fig3", "--profile", "smoke", "--quiet", "--no-plots", "--estimator", "quadratic"]
    assert main(args + ["--out", str(thesis)]) == 2
    assert "no roacompare manifest" in capsys.readouterr().err
    assert main(args + ["--out", str(thesis), "--fresh"]) == 2
    assert (thesis / "chapter.csv").read_text() == "a,b\n1,2\n" and len(list(thesis.iterdir())) == 1
    # a results directory: a planted foreign file survives reruns and --fresh
    out = tmp_path / "res"
    assert main(args + ["--out", str(out)]) == 0
    planted = out / "my_notes.csv"
    planted.write_text("keep me\n")
    (out / "figure.png").write_bytes(b"not ours")
    assert main(args + ["--out", str(out)]) == 0
    assert main(args + ["--out", str(out), "--fresh"]) == 0
    assert planted.read_text() == "keep me\n" and (out / "figure.png").read_bytes() == b"not ours"
    assert (out / "fig3_grid_quadratic.csv").exists()
    import json

    listed = set(json.loads((out / "manifest.json").read_text())["files"])
    assert {"runs.csv", "report.csv", "fig3_grid_quadratic.csv"} <= listed and "my_notes.csv" not in listed


def test_progress_in_a_pipe_is_one_line_at_most_every_interval():
    import io

    from roacompare.runner import Progress

    cells = [{"cell_id": f"c{i}"} for i in range(5)]
    buf = io.StringIO()  # not a terminal
    bar = Progress(cells, {c["cell_id"]: 1.0 for c in cells}, stage="stage 1", every=3600.0, stream=buf)
    for c in cells:
        bar.update(c["cell_id"])
    bar.close()
    lines = buf.getvalue().splitlines()
    assert lines == [lines[-1]] and lines[0].startswith("[stage 1] 5/5 cells")  # only the final line
    quiet = io.StringIO()
    bar = Progress(cells, {c["cell_id"]: 1.0 for c in cells}, stage="s", enabled=False, stream=quiet)
    bar.update("c0")
    assert quiet.getvalue() == ""


def test_results_from_python(tmp_path):
    import roacompare as rc

    out = tmp_path / "py"
    res = rc.run_experiment("table1", profile="smoke", estimators=["quadratic"], out=out)
    assert set(res) >= {"table1_quadratic", "runs"}
    t1 = res["table1_quadratic"]
    assert list(t1["policy"]) == ["K_max", "K_O"]
    runs = res["runs"]
    K = np.array([json.loads(k) for k in runs["K"]])  # the JSON column and the numeric ones agree
    assert np.allclose(runs[["K_0_0", "K_0_1"]].to_numpy(), K[:, 0, :])
    again = rc.run_experiment("table1", profile="smoke", estimators=["quadratic"], out=out)  # resumed: same
    pd.testing.assert_frame_equal(_strip_timing(again["table1_quadratic"]), _strip_timing(t1))
    back = rc.load_results(out)
    pd.testing.assert_frame_equal(_strip_timing(back["table1_quadratic"]), _strip_timing(t1), check_dtype=False)
    from roacompare.kinds import policies_table

    direct = policies_table(back["runs"][back["runs"]["estimator"] == "quadratic"])
    assert np.allclose(direct["pct_roa"], t1["pct_roa"])
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        rc.load_results(tmp_path)


def test_plan_runs_nothing_and_projects_from_a_cached_calibration(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    out = tmp_path / "never"
    args = ["--plan", "--experiment", "table2", "--profile", "smoke", "--quiet", "--out", str(out), "--workers", "4"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "projected wall time" in text and "4 worker(s)" in text
    assert not out.exists()  # nothing ran
    cache = tmp_path / "cache" / "roacompare" / "calibration.json"
    assert cache.exists()
    before = cache.read_text()
    assert main(args) == 0  # the second plan reads the calibration back
    assert cache.read_text() == before
    from roacompare.runner import plan, project

    specs, ests = plan(["table2"], "smoke")
    t = project(specs, ests, workers=2)
    n_cells = len(expand(specs["table2"], ests["table2"], 0))
    assert t["cells"].iloc[-1] == n_cells and t["wall_s"].iloc[-1] == pytest.approx(t["cpu_s"].iloc[-1] / 2)


def test_calibration_probes_under_a_workers_share_of_the_cpus(monkeypatch):
    # --plan's probes run with the BLAS threads a worker gets (estimators that size
    # themselves to the process, as neural's threads="auto", follow), and the share is
    # part of the cached key
    from threadpoolctl import threadpool_info

    from roacompare import runner

    seen = []
    real = runner.get_estimator

    def recording(name, **params):
        est = real(name, **params)
        estimate = est.estimate

        def spy(*args, **kw):
            seen.append(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
            return estimate(*args, **kw)

        est.estimate = spy
        return est

    monkeypatch.setattr(runner, "get_estimator", recording)
    monkeypatch.setattr(runner, "_save_cache", lambda cache: None)
    cache = {}
    runner.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert seen == [[1], [1]] and len(cache) == 1
    runner.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert len(seen) == 2  # cached
    runner.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache)
    assert len(seen) == 4 and len(cache) == 2  # the process's share: another key
    # another CPU behind the same home directory probes again (its own key)
    from roacompare import report

    monkeypatch.setattr(report, "_cpuinfo", lambda: ("Other CPU (family 23, model 49)", {"avx2"}))
    runner.calibrate("quadratic", {}, "pendulum_a", {}, 21, cache, threads=1)
    assert len(seen) == 6 and len(cache) == 3


def test_worker_processes_share_the_cpus():
    # each worker process's BLAS gets cpu_count // jobs threads (two workers with a thread
    # per CPU each ran the neural proofs at half speed on 2 cores)
    code = (
        "import numpy; from threadpoolctl import threadpool_info; from roacompare.runner import _worker_threads; "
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
        first + "import os; from roacompare.runner import _worker_threads; _worker_threads(1); import torch; "
        "print(torch.get_num_threads(), os.environ['OMP_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])"
    )
    env = {k: v for k, v in os.environ.items() if k not in runner.THREAD_ENV}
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
    monkeypatch.setattr(runner, "run_cell", _cell_that_marks)
    cells = [{"dir": str(tmp_path), "i": 0, "sleep": 0.0}] + [
        {"dir": str(tmp_path), "i": i, "sleep": 30.0} for i in range(1, 6)
    ]
    gen = runner.EXECUTORS["processes"](cells, 2, None)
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


GRID = """
name = "minigrid"
kind = "grid_sweep"
benchmarks = ["pendulum_a"]
points = [11, 13]
"""


def test_repeated_names_compute_each_cell_once(tmp_path):
    # --estimator/--system given twice count once: every cell id once in runs.csv, n_runs not doubled
    spec = _write(tmp_path, GOOD + 'table = "policies"\n')
    out = tmp_path / "dd"
    args = ["--experiment", spec, "--quiet", "--no-plots", "--out", str(out)]
    assert (
        main(
            args
            + [
                "--estimator",
                "quadratic",
                "--estimator",
                "quadratic",
                "--system",
                "pendulum_a",
                "--system",
                "pendulum_a",
            ]
        )
        == 0
    )
    runs = pd.read_csv(out / "runs.csv")
    assert runs["cell_id"].is_unique and len(runs) == 2
    assert list(pd.read_csv(out / "mini_quadratic.csv")["n_runs"]) == [2]
    # the same run named once: the same spec (hash), nothing recomputed
    before = (out / "runs.csv").read_bytes()
    assert main(args + ["--estimator", "quadratic", "--system", "pendulum_a"]) == 0
    assert (out / "runs.csv").read_bytes() == before
    # the Python API and the runner dedupe too
    s = load_spec(spec, systems=["pendulum_a", "pendulum_a"])
    assert s["benchmarks"] == ["pendulum_a"]
    assert runner.resolve_estimators([s], ["quadratic", "sampling", "quadratic"])["mini"] == ["quadratic", "sampling"]
    cells = expand(s, ["quadratic", "quadratic"], 0)
    assert len(cells) == 2 and len({c["cell_id"] for c in cells}) == 2
    r = runner.Runner(tmp_path / "r", profile="quick", seed=0)
    assert r.run(cells + cells, progress=False) == (2, 0)
    assert pd.read_csv(tmp_path / "r" / "runs.csv")["cell_id"].is_unique
    with pytest.raises(SpecError, match="two different cells have the id"):
        runner.unique_cells([cells[0], {**cells[0], "max_iter": 99}])


def test_duplicate_values_in_a_spec_list_are_refused(tmp_path):
    cases = [
        (GOOD.replace("particles = [4]", "particles = [4, 4]"), "key 'particles': values must be distinct"),
        (GOOD.replace('["K_O"]', '["K_O", "K_O"]'), "key 'objectives': values must be distinct"),
        (GOOD.replace('["pendulum_a"]', '["pendulum_a", "pendulum_a"]'), "key 'benchmarks': values must be"),
        (GOOD + 'estimators = ["quadratic", "quadratic"]\n', "key 'estimators': values must be distinct"),
        (GOOD + 'sweep = { parameter = "mass", values = [0.1, 0.1] }\n', "key 'sweep.values': values must be"),
        (GOOD + "[profiles.quick]\nparticles = [3, 3]\n", "key 'profiles.quick.particles': values must be"),
        (
            GOOD + "[profiles.quick.estimator_overrides.quadratic]\nparticles = [3, 3]\n",
            "key 'profiles.quick.estimator_overrides.quadratic.particles': values must be distinct",
        ),
        (GRID.replace("[11, 13]", "[11, 11]"), "key 'points': values must be distinct"),
        (
            GRID.replace("[11, 13]", "{ default = [11, 13], pendulum_a = [9, 9] }"),
            "key 'points.pendulum_a': values must be distinct",
        ),
    ]
    for text, word in cases:
        with pytest.raises(SpecError, match=word) as info:
            load_spec(_write(tmp_path, text))
        assert "spec.toml" in str(info.value)
    assert load_spec(_write(tmp_path, GRID))["points"] == [11, 13]


def test_unknown_estimator_names_in_a_spec_are_refused(tmp_path, capsys, monkeypatch):
    cases = [
        (GOOD + 'estimators = ["quadratic", "nope"]\n', "key 'estimators': unknown estimator 'nope'; available: "),
        (
            GOOD + "estimator_params = { nope = { certifier = 'grid' } }\n",
            "key 'estimator_params': unknown estimator 'nope'",
        ),
        (
            GOOD + "[profiles.quick]\nestimator_params = { nope = {} }\n",
            "key 'profiles.quick.estimator_params': unknown estimator 'nope'",
        ),
        (
            GOOD + "[profiles.quick.estimator_overrides.nope]\nruns = 1\n",
            "key 'profiles.quick.estimator_overrides.nope': unknown estimator 'nope'",
        ),
    ]
    for text, word in cases:
        with pytest.raises(SpecError, match=word) as info:
            load_spec(_write(tmp_path, text))
        assert "spec.toml" in str(info.value) and "quadratic" in str(info.value)
    out = tmp_path / "o"
    spec = _write(tmp_path, GOOD + 'estimators = ["nope"]\n')
    assert main(["--experiment", spec, "--quiet", "--no-plots", "--out", str(out)]) == 2
    assert "unknown estimator 'nope'" in capsys.readouterr().err and not out.exists()
    # registered but not installed: left out where installed ones are chosen, as before
    from roacompare import registry

    class NeedsGhost(registry.estimator_class("quadratic")):
        name = "needs_ghost_runner"
        required_modules = ("no_such_module_xyz",)

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_ORIGIN", dict(registry._ORIGIN))
    registry.register_estimator(NeedsGhost)
    s = load_spec(
        _write(
            tmp_path,
            GOOD + 'estimators = ["quadratic", "needs_ghost_runner"]\n'
            "[profiles.quick.estimator_overrides.needs_ghost_runner]\nruns = 1\n",
        )
    )
    assert runner.resolve_estimators([s])["mini"] == ["quadratic"]


def test_name_and_output_must_be_file_names(tmp_path, capsys):
    for key, value in [
        ("output", "../escaped"),
        ("output", "."),
        ("output", ".."),
        ("output", "a\\\\b"),
        ("name", "sub/x"),
        ("name", ".."),
    ]:
        text = GOOD.replace('name = "mini"\n', "") + f'{key} = "{value}"\n'
        if key == "output":
            text += 'name = "mini"\n'
        with pytest.raises(SpecError, match=f"key '{key}': expected a file name") as info:
            load_spec(_write(tmp_path, text))
        assert "spec.toml" in str(info.value)
    with pytest.raises(SpecError, match="key 'profiles.quick.output': expected a file name"):
        load_spec(_write(tmp_path, GOOD + '[profiles.quick]\noutput = "x/y"\n'))
    spec = _write(tmp_path, GOOD + 'output = "../escaped"\n')
    (tmp_path / "res").mkdir()
    assert (
        main(
            [
                "--experiment",
                spec,
                "--quiet",
                "--no-plots",
                "--estimator",
                "quadratic",
                "--out",
                str(tmp_path / "res" / "o"),
            ]
        )
        == 2
    )
    assert "expected a file name" in capsys.readouterr().err
    assert not list((tmp_path / "res").iterdir())  # nothing written, inside --out or beside it


def test_per_benchmark_tables_are_resolved_at_load_time(tmp_path, capsys):
    base = GOOD.replace("points_per_dim = 15\n", "")
    cases = [
        (base + "search_grid = { nope = 11 }\n", "key 'search_grid': unknown benchmark"),
        (
            base + "search_grid = { pendulum_b = 11 }\n",
            r"key 'search_grid': no value for benchmark\(s\) \['pendulum_a'\] and no 'default'",
        ),
        (GOOD + "report_grid = { pendulum_b = 11 }\n", "key 'report_grid': no value for benchmark"),
        (
            GOOD + "[profiles.quick]\npoints_per_dim = { pendulum_b = 11 }\n",
            "key 'profiles.quick.points_per_dim': no value for benchmark",
        ),
        (
            GOOD + "[profiles.quick.estimator_overrides.quadratic]\npoints_per_dim = { pendulum_b = 11 }\n",
            "key 'profiles.quick.estimator_overrides.quadratic.points_per_dim': no value for benchmark",
        ),
        (GRID.replace("[11, 13]", "{ pendulum_b = [11] }"), "key 'points': no value for benchmark"),
    ]
    for text, word in cases:
        with pytest.raises(SpecError, match=word) as info:
            load_spec(_write(tmp_path, text))
        assert "spec.toml" in str(info.value)
    # the benchmarks --system selects are the ones that need a value
    spec = _write(tmp_path, base + "search_grid = { pendulum_b = 11 }\n")
    assert load_spec(spec, systems=["pendulum_b"])["benchmarks"] == ["pendulum_b"]
    with pytest.raises(SpecError, match="no value for benchmark"):
        load_spec(spec, systems=["pendulum_a"])
    # refused before --fresh removes anything
    out = tmp_path / "res"
    good = _write(tmp_path, GOOD, "good.toml")
    args = ["--quiet", "--no-plots", "--estimator", "quadratic", "--out", str(out)]
    assert main(args + ["--experiment", good]) == 0
    before = (out / "runs.csv").read_bytes()
    assert main(args + ["--experiment", spec, "--fresh"]) == 2
    assert "no value for benchmark" in capsys.readouterr().err
    assert (out / "runs.csv").read_bytes() == before


def test_workers_and_jobs_variable_are_checked(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    base = ["--experiment", "table2", "--profile", "smoke", "--quiet", "--out", str(tmp_path / "never")]
    for workers in ("0", "-2"):
        with pytest.raises(SystemExit) as info:
            main(["--plan", "--workers", workers] + base)
        assert info.value.code == 2 and "--workers must be >= 1" in capsys.readouterr().err
    for value in ("abc", "0", "-3"):  # 0 and below were raised to 1 silently
        monkeypatch.setenv("ROACOMPARE_JOBS", value)
        with pytest.raises(SystemExit) as info:
            main(base)
        assert info.value.code == 2
        assert f"ROACOMPARE_JOBS must be an integer >= 1, got {value!r}" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_a_comparison_is_resumed_only_with_the_same_scorers(tmp_path, capsys):
    # its evaluation cells score each gain with every scorer at once, under an id that does
    # not name them: a second run with one more estimator read them back as done, never
    # scored the new one on those gains (different numbers from a fresh run), then crashed
    out = tmp_path / "cmp"
    base = ["--experiment", "comparison", "--profile", "smoke", "--quiet", "--no-plots", "--out", str(out)]
    assert main(base + ["--estimator", "quadratic"]) == 0
    before = (out / "runs.csv").read_bytes()
    capsys.readouterr()
    assert main(base + ["--estimator", "quadratic", "--estimator", "sampling"]) == 2
    err = capsys.readouterr().err
    assert "scored by ['quadratic']" in err and "['quadratic', 'sampling']" in err
    assert (out / "runs.csv").read_bytes() == before  # nothing computed, nothing lost
    assert main(base + ["--estimator", "quadratic"]) == 0  # the same set resumes


@pytest.mark.parametrize(
    "args, word",
    [
        (["--workers", "4"], "--workers is for --plan"),
        (["--executor", "inprocess", "--jobs", "2"], "inprocess runs one cell"),
    ],
)
def test_flags_that_would_be_ignored_are_refused(tmp_path, capsys, args, word):
    with pytest.raises(SystemExit) as exc:
        main(["--experiment", "table1", "--profile", "smoke", "--out", str(tmp_path / "x")] + args)
    assert exc.value.code == 2 and word in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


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
        "from roacompare import runner\n"
        "runner._worker_threads = lambda threads: time.sleep(3)   # a slow start, inherited by fork\n"
        "pool = runner.process_pool(2)\n"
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


def test_a_certifier_modes_table_must_cover_every_scorer_before_anything_runs(tmp_path, capsys):
    text = (
        GOOD.replace('name = "mini"', 'name = "cmp"').replace('kind = "synthesis"', 'kind = "comparison"')
        + 'sample_gains = 1\nestimators = ["quadratic", "sampling"]\ncertifier_modes = { quadratic = ["grid"] }\n'
    )
    spec = _write(tmp_path, text)
    with pytest.raises(SpecError, match="key 'certifier_modes': no value for 'sampling' and no 'default'") as info:
        runner.plan([spec], "quick")
    assert "spec.toml" in str(info.value)
    # the estimators the command line chooses decide: quadratic alone is covered
    specs, ests = runner.plan([spec], "quick", estimators=["quadratic"])
    assert ests["cmp"] == ["quadratic"]
    out = tmp_path / "o"
    assert main(["--experiment", spec, "--quiet", "--no-plots", "--out", str(out)]) == 2
    assert "no value for 'sampling'" in capsys.readouterr().err and not out.exists()


def test_tables_list_rows_in_the_cells_order_whatever_order_they_finished_in(tmp_path):
    # a pool appends cells to runs.csv as they finish: the tables follow the cells' order
    from roacompare.report import pivot_tables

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
    specs, _ = runner.plan(["comparison"], "smoke", estimators=["quadratic"])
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


def test_a_changed_user_system_or_plugin_is_not_read_back(tmp_path, monkeypatch):
    # resuming read the old rows back as done after a constant inside the user's own
    # dynamics changed (the README promises results are never mixed)
    import roacompare as rc
    from roacompare import registry, systems

    monkeypatch.setattr(systems, "_FACTORIES", dict(systems._FACTORIES))
    gravity = {"g": 4.0}

    def f(x, u):
        return np.stack([x[..., 1], gravity["g"] * np.sin(x[..., 0]) - x[..., 1] + u[..., 0]], axis=-1)

    rc.register_system("fp_pendulum", lambda **p: rc.ControlSystem("fp_pendulum", f, ([-2, -4], [2, 4]), [3.0]))
    out = tmp_path / "o"
    run = dict(profile="smoke", estimators=["quadratic"], systems=["fp_pendulum"], out=out)
    first = rc.run_experiment("table2", **run)["runs"]
    again = rc.run_experiment("table2", **run)["runs"]  # unchanged: resumed
    pd.testing.assert_frame_equal(first, again)
    gravity["g"] = 8.0
    with pytest.raises(runner.RunnerError, match="another definition of system 'fp_pendulum'"):
        rc.run_experiment("table2", **run)
    assert len(pd.read_csv(out / "runs.csv")) == len(first)  # nothing lost
    assert rc.run_experiment("table2", **{**run, "out": tmp_path / "p"})["runs"]["fitness"].notna().all()
    # a plug-in estimator's module source is part of what results depend on
    mod = tmp_path / "fp_plugin_mod.py"
    mod.write_text(
        "from roacompare.estimators.quadratic import QuadraticEstimator\n"
        "class FpEstimator(QuadraticEstimator):\n    name = 'fp_est'\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_ORIGIN", dict(registry._ORIGIN))
    import fp_plugin_mod

    registry.register_estimator(fp_plugin_mod.FpEstimator)
    specs = {"x": {"benchmarks": ["pendulum_a"]}}
    fp = runner.input_fingerprints(specs, {"x": ["quadratic", "fp_est"]})
    assert set(fp) == {"system:pendulum_a", "estimator:fp_est"}  # built-ins: code_version's
    mod.write_text(mod.read_text() + "# changed\n")
    assert runner.input_fingerprints(specs, {"x": ["fp_est"]})["estimator:fp_est"] != fp["estimator:fp_est"]
    assert runner.input_fingerprints(specs, {"x": ["fp_est"]})["system:pendulum_a"] == fp["system:pendulum_a"]
    # a plug-in's hint that is a plain object: the same definition, the same fingerprint
    # (its default repr holds the object's address, which differs between processes)

    class Cfg:
        pass

    built = [rc.ControlSystem("fp_hinted", f, ([-2, -4], [2, 4]), [3.0], hints={"fp_est.cfg": Cfg()}) for _ in range(2)]
    assert " at 0x" in repr(built[0].hints["fp_est.cfg"])
    assert runner._system_fingerprint(built[0]) == runner._system_fingerprint(built[1])


def test_a_grid_value_for_every_benchmark_keeps_the_point_count_on_other_dimensions(monkeypatch):
    # the quick profile's 251 report points per axis, given for every benchmark, asked
    # 251^4 = 4e9 states of a 4-state system run with --system
    import roacompare as rc
    from roacompare import systems
    from roacompare.kinds import grid_points

    monkeypatch.setattr(systems, "_FACTORIES", dict(systems._FACTORIES))
    for n in (1, 3, 4):
        rc.register_system(
            f"lin{n}",
            lambda n=n, **p: rc.ControlSystem(f"lin{n}", lambda x, u: -x + u[..., :1], ([-1.0] * n, [1.0] * n), [1.0]),
        )
    assert grid_points({"default": 251, "aircraft_pitch": 41}, "aircraft_pitch") == 41  # listed: as given
    assert grid_points({"default": 251}, "pendulum_a") == 251
    assert [grid_points(251, f"lin{n}") for n in (1, 3, 4)] == [63001, 39, 15]
    assert grid_points({"default": 101}, "lin4") == 11 and grid_points(40, "lin3") == 12  # odd stays odd
    assert grid_points([11, 21, 41], "lin4") == [3, 5, 7]
    specs, ests = runner.plan(["table1"], "quick", estimators=["quadratic"], systems=["lin4"])
    cells = runner.expand(specs["table1"], ests["table1"], 0)
    assert {(c["points_per_dim"], c["report_points_per_dim"]) for c in cells} == {(11, 15)}


def test_multi_input_gains_keep_their_shape_in_every_table(tmp_path, monkeypatch):
    # fig1 wrote K flattened (K_0_2 was K[1, 0]) and only input 0; the Pareto table mixed
    # flat (visited) and nested (weights) gains, so it had no K_i_j columns at all
    import roacompare as rc
    from roacompare import systems

    monkeypatch.setattr(systems, "_FACTORIES", dict(systems._FACTORIES))

    def f(x, u):
        return np.stack([x[..., 1] + u[..., 0], np.sin(x[..., 0]) - x[..., 1] + u[..., 1]], axis=-1)

    rc.register_system("twoin", lambda **p: rc.ControlSystem("twoin", f, ([-1.0, -1.0], [1.0, 1.0]), [1.0, 1.0]))
    res = rc.run_experiment(
        ["fig1", "comparison"], profile="smoke", estimators=["quadratic"], systems=["twoin"], out=tmp_path / "o"
    )
    tr = res["fig1_trajectories"]
    assert {"u0", "u1", "K_1_0", "K_1_1"} <= set(tr.columns) and "K_0_2" not in tr.columns
    lqr = tr[tr["controller"] == "K_LQR"].iloc[0]
    K = rc.lqr_gain(rc.benchmark("twoin"))
    assert np.allclose(json.loads(lqr["K"]), np.round(K, 6)) and lqr["K_1_0"] == pytest.approx(K[1, 0], abs=1e-6)
    first = tr[(tr["controller"] == "K_LQR") & (tr["step"] == 0)].iloc[0]
    u = rc.ClosedLoop(rc.benchmark("twoin"), K).control(np.array([[first["x0"], first["x1"]]]))[0]
    assert [first["u0"], first["u1"]] == pytest.approx(u.tolist())
    front = res["pareto_quadratic"]
    assert len(front) and {"K_0_0", "K_1_1"} <= set(front.columns)
    assert all(np.shape(json.loads(k)) == (2, 2) for k in front["K"])


def test_misspelt_hyperparameters_are_refused_when_the_run_is_planned(tmp_path, capsys):
    # each cell failed at run time with the estimator's message; now nothing runs
    spec = _write(tmp_path, GOOD + "estimator_params = { quadratic = { certifer = 'grid' } }\n")
    with pytest.raises(SpecError, match="key 'estimator_params.quadratic'.*certifer") as info:
        runner.plan([spec], "quick", estimators=["quadratic"])
    assert "spec.toml" in str(info.value)
    bad = _write(tmp_path, GOOD + "estimator_params = { quadratic = { certifier = 'nope' } }\n", "bad.toml")
    out = tmp_path / "o"
    assert main(["--experiment", bad, "--quiet", "--no-plots", "--out", str(out), "--estimator", "quadratic"]) == 2
    assert "'nope'" in capsys.readouterr().err and not out.exists()
    # an estimator the command line leaves out is not checked
    specs, ests = runner.plan([spec], "quick", estimators=["sampling"])
    assert ests["mini"] == ["sampling"]
