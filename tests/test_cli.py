"""The ``python -m roacompare.tables`` command line end to end (smoke profile): its output
files, exit codes for bad input and flags, --plan, and the progress line."""

import json

import numpy as np
import pandas as pd
import pytest

from roacompare.pipeline.cells import expand
from roacompare.tables import main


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


def test_bad_cli_input(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["--experiment", "nope", "--out", out]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert main(["--experiment", "table1", "--estimator", "nope", "--out", out]) == 2
    assert "unknown estimator" in capsys.readouterr().err
    assert main(["--experiment", "table1", "--profile", "fast", "--out", out]) == 2
    assert "unknown profile" in capsys.readouterr().err


def test_progress_in_a_pipe_is_one_line_at_most_every_interval():
    import io

    from roacompare.pipeline.progress import Progress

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
    from roacompare.pipeline.calibration import plan, project

    specs, ests = plan(["table2"], "smoke")
    t = project(specs, ests, workers=2)
    n_cells = len(expand(specs["table2"], ests["table2"], 0))
    assert t["cells"].iloc[-1] == n_cells and t["wall_s"].iloc[-1] == pytest.approx(t["cpu_s"].iloc[-1] / 2)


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


def test_multi_input_gains_keep_their_shape_in_every_table(tmp_path, monkeypatch):
    # fig1 wrote K flattened (K_0_2 was K[1, 0]) and only input 0; the Pareto table mixed
    # flat (visited) and nested (weights) gains, so it had no K_i_j columns at all
    import roacompare as rc
    from roacompare import registry

    monkeypatch.setattr(registry, "_SYSTEMS", registry._SYSTEMS.copy())

    def f(x, u):
        return np.stack([x[..., 1] + u[..., 0], np.sin(x[..., 0]) - x[..., 1] + u[..., 1]], axis=-1)

    rc.register_system("twoin", lambda **p: rc.ControlSystem("twoin", f, ([-1.0, -1.0], [1.0, 1.0]), [1.0, 1.0]))
    res = rc.run_experiment(
        ["fig1", "comparison"], profile="smoke", estimators=["quadratic"], systems=["twoin"], out=tmp_path / "o"
    )
    tr = res["fig1_trajectories"]
    assert {"u0", "u1", "K_1_0", "K_1_1"} <= set(tr.columns) and "K_0_2" not in tr.columns
    lqr = tr[tr["controller"] == "K_LQR"].iloc[0]
    K = rc.lqr_gain(rc.get_system("twoin"))
    assert np.allclose(json.loads(lqr["K"]), np.round(K, 6)) and lqr["K_1_0"] == pytest.approx(K[1, 0], abs=1e-6)
    first = tr[(tr["controller"] == "K_LQR") & (tr["step"] == 0)].iloc[0]
    u = rc.ClosedLoop(rc.get_system("twoin"), K).control(np.array([[first["x0"], first["x1"]]]))[0]
    assert [first["u0"], first["u1"]] == pytest.approx(u.tolist())
    front = res["pareto_quadratic"]
    assert len(front) and {"K_0_0", "K_1_1"} <= set(front.columns)
    assert all(np.shape(json.loads(k)) == (2, 2) for k in front["K"])
