"""Experiment kinds as units: a spec's tables come from its kind and keys, never its name;
--system runs the experiments on other registered systems."""

import pandas as pd
import pytest
from _runner_helpers import GOOD, _write

from roacompare.pipeline import cells as pipeline_cells
from roacompare.pipeline import executors
from roacompare.pipeline.errors import SpecError
from roacompare.pipeline.kinds import KINDS, ExperimentKind
from roacompare.pipeline.specs import load_spec
from roacompare.tables import main

# GOOD: a small synthesis spec named "mini"
SYNTH = GOOD.replace('name = "mini"', 'name = "{name}"').replace('["K_O"]', '["K_O", "K_max"]')


def _run(tmp_path, *args):
    return main(["--quiet", "--estimator", "quadratic", "--out", str(tmp_path / "out"), *args])


def test_every_kind_is_a_unit():
    assert set(KINDS) == {"synthesis", "grid_sweep", "trajectories", "comparison"}
    for name, kind in KINDS.items():
        assert isinstance(kind, ExperimentKind) and kind.name == name
        assert set(kind.required) <= set(kind.schema) and kind.per_estimator <= set(kind.schema)


def test_user_spec_gets_its_kinds_table_whatever_its_name(tmp_path):
    spec = _write(tmp_path, SYNTH.format(name="mytable") + 'table = "policies"\n')
    assert _run(tmp_path, "--experiment", spec) == 0
    assert (
        main(
            [
                "--quiet",
                "--estimator",
                "quadratic",
                "--out",
                str(tmp_path / "ref"),
                "--experiment",
                "table1",
                "--profile",
                "smoke",
            ]
        )
        == 0
    )
    mine = pd.read_csv(tmp_path / "out" / "mytable_quadratic.csv")
    shipped = pd.read_csv(tmp_path / "ref" / "table1_quadratic.csv")
    assert list(mine["policy"]) == ["K_max", "K_O"]
    assert (
        list(mine.columns)
        == [
            "policy",
            "n_runs",
            "n_failed",
            "pct_cost",
            "pct_cost_std",
            "pct_roa",
            "pct_roa_std",
            "J_mean",
            "J_lqr",
            "count_mean",
            "count_lqr",
            "n_points",
            "time_median_s",
            "pct_true_roa",
            "pct_true_roa_std",
            "pct_roa_search",
            "paper_pct_cost",
            "paper_pct_roa",
            "particles",
            "search_points_per_dim",
            "iterations_min",
            "iterations_median",
            "iterations_max",
            "evaluations_median",
            "stop_reasons",
            "searched",
        ]
        == list(shipped.columns)
    )


def test_table_and_output_keys(tmp_path):
    # default layout: benchmark x particles (table2's); `output` renames the files
    spec = _write(tmp_path, SYNTH.format(name="table1") + 'output = "other"\n')
    assert _run(tmp_path, "--experiment", spec) == 0
    t = pd.read_csv(tmp_path / "out" / "other_quadratic.csv")
    assert "gain_range" in t.columns and not (tmp_path / "out" / "table1_quadratic.csv").exists()
    assert load_spec(spec)["spec_hash"]
    for bad, word in [
        ('table = "sweep"\n', "'sweep' goes with a 'sweep' key"),
        ('table = "wide"\n', "key 'table'"),
        ('sweep = { parameter = "mass", values = [0.1] }\ntable = "policies"\n', "key 'table'"),
    ]:
        with pytest.raises(SpecError, match=word):
            load_spec(_write(tmp_path, SYNTH.format(name="x") + bad, "bad.toml"))


def test_system_option(tmp_path, capsys):
    out = tmp_path / "sys"
    args = ["--quiet", "--estimator", "quadratic", "--profile", "smoke", "--out", str(out)]
    assert main(args + ["--experiment", "fig1", "--system", "van_der_pol", "--system", "aircraft_pitch"]) == 0
    err = capsys.readouterr().err
    assert "skipped aircraft_pitch" in err
    runs = pd.read_csv(out / "runs.csv")
    assert set(runs["benchmark"]) == {"van_der_pol", "aircraft_pitch"}  # table1 ran on both
    fig1 = pd.read_csv(out / "fig1_trajectories.csv")
    assert set(fig1["benchmark"]) == {"van_der_pol"} and {"x0", "x1", "u"} <= set(fig1.columns)
    t1 = pd.read_csv(out / "table1_quadratic.csv")
    assert len(t1) == 2
    # every benchmark skipped: a table without rows, with the columns of the spec's states
    assert main(args + ["--experiment", "fig1", "--system", "aircraft_pitch", "--fresh"]) == 0
    fig1 = pd.read_csv(out / "fig1_trajectories.csv")
    assert fig1.empty and {"benchmark", "controller", "x0", "x1", "u"} <= set(fig1.columns)
    assert main(args + ["--experiment", "table1", "--system", "nowhere"]) == 2
    err = capsys.readouterr().err
    assert "unknown benchmark" in err and "pendulum_a" in err


def test_comparison_stages(tmp_path):
    spec = load_spec("comparison", "smoke")
    kind = KINDS["comparison"]
    stage1 = pipeline_cells.expand(spec, ["quadratic"], 0)
    assert stage1 and all(c["kind"] == "synthesis" for c in stage1)
    rows = [executors.run_cell(c)[0] for c in stage1]
    cells = kind.expand(spec, ["quadratic"], 0, rows)
    ev = [c for c in cells if c["kind"] == "evaluation"]
    assert len(cells) == len(stage1) + len(ev) and ev
    # scorers: one per certifier mode the estimator class declares, no extra reference scorer
    assert {name for name, _ in ev[0]["evaluators"]} == {"quadratic"}
    assert all("certifier" in p for _, p in ev[0]["evaluators"])
    out = executors.run_cell(ev[0])
    assert len(out) == len(ev[0]["evaluators"])
    for row in out:
        assert row["status"] == "ok" and row["count_sampling"] > 0 and 0 <= row["tightness"] <= 1
        assert row["kind"] == "evaluation" and row["gain_id"] == "K_LQR"
