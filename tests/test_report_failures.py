"""A table whose runs all failed: the run still writes its summary and report.md (the
estimator shown as having no successful rows, with its first failure message), and a
rerun reads the failed rows back without crashing."""

from importlib import resources

import numpy as np
import pandas as pd
import pytest

from roacompare import EstimationError, registry
from roacompare.estimators.quadratic import QuadraticEstimator
from roacompare.pipeline.api import load_results
from roacompare.pipeline.calibration import plan
from roacompare.pipeline.claims import claims_table
from roacompare.pipeline.kinds import KINDS
from roacompare.pipeline.report import failed_tables, format_summary, summary_tables, trust_table
from roacompare.tables import main

BOGUS = "broken_quadratic breaks at run time"


class _Broken(QuadraticEstimator):
    """Constructs (the plan accepts it) and fails every estimate."""

    name = "broken_quadratic"

    def _estimate(self, system, loop, grid):
        raise EstimationError(BOGUS)


@pytest.fixture
def broken(monkeypatch):
    monkeypatch.setattr(registry, "_ESTIMATORS", registry._ESTIMATORS.copy())
    registry.register_estimator(_Broken)


def _bogus_table1(tmp_path, estimators='["broken_quadratic"]'):
    """table1.toml with an estimator whose every run fails at run time (a misspelt
    hyperparameter is refused before anything runs, so it cannot serve here)."""
    text = resources.files("roacompare.experiments").joinpath("table1.toml").read_text()
    text = text.replace('name = "table1"', 'name = "table1_bogus"', 1)
    text = text.replace('estimators = ["quadratic", "sampling"]', f"estimators = {estimators}")
    path = tmp_path / "table1_bogus.toml"
    path.write_text(text)
    return str(path)


def test_sweep_of_a_parameter_the_system_lacks(tmp_path, capsys):
    out = tmp_path / "o"
    argv = [
        "--experiment",
        "fig2",
        "--estimator",
        "quadratic",
        "--profile",
        "smoke",
        "--system",
        "vehicle_steering",
        "--quiet",
        "--no-plots",
        "--out",
        str(out),
    ]
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "no successful rows" in text and "2 failed (see the message column)" in text
    md = (out / "report.md").read_text()
    assert "no successful rows" in md and "system 'vehicle_steering' has no parameter 'mass'" in md
    before = (out / "runs.csv").read_bytes()
    assert main(argv) == 1  # the failed rows are read back: no crash, nothing recomputed
    assert "0 cells computed, 2 read back" in capsys.readouterr().out
    assert (out / "runs.csv").read_bytes() == before
    res = load_results(out)
    assert res["fig2_mass_quadratic"].empty and len(res["runs"]) == 2
    # a table without rows keeps its columns: pandas reads it without options
    assert "count_true" in pd.read_csv(out / "fig2_mass_quadratic.csv").columns


def test_every_run_of_an_estimator_fails(tmp_path, capsys, broken):
    pytest.importorskip("matplotlib")
    out = tmp_path / "o"
    assert main(["--experiment", _bogus_table1(tmp_path), "--profile", "smoke", "--quiet", "--out", str(out)]) == 1
    assert "no successful rows" in capsys.readouterr().out
    md = (out / "report.md").read_text()
    assert "no successful rows" in md and BOGUS in md
    empty = pd.read_csv(out / "table1_bogus_broken_quadratic.csv")
    assert empty.empty and {"policy", "pct_roa", "pct_true_roa"} <= set(empty.columns)


def test_one_estimator_fails_the_other_is_summarized(tmp_path, capsys, broken):
    out = tmp_path / "o"
    spec = _bogus_table1(tmp_path, '["broken_quadratic", "sampling"]')
    assert main(["--experiment", spec, "--profile", "smoke", "--quiet", "--no-plots", "--out", str(out)]) == 1
    text, err = capsys.readouterr()
    table, failed = text.split("no successful rows")
    assert "sampling" in table and "K_O dJ/dR/dR_true %" in table
    assert "quadratic" in failed and "sampling" not in failed
    # the exit status names the lost table; everything else was written
    assert "every run failed for table1_bogus (broken_quadratic)" in err and "sampling" not in err
    assert not load_results(out)["table1_bogus_sampling"].empty


class _BrokenOnVehicle(QuadraticEstimator):
    """Fails on one benchmark only."""

    name = "vehicle_shy_quadratic"

    def _estimate(self, system, loop, grid):
        if system.name == "vehicle_steering":
            raise EstimationError("no vehicles")
        return super()._estimate(system, loop, grid)


def test_failed_runs_beside_successful_ones_exit_0(tmp_path, capsys, broken):
    registry.register_estimator(_BrokenOnVehicle)
    out = tmp_path / "o"
    spec = _bogus_table1(tmp_path, '["vehicle_shy_quadratic"]')
    args = [
        "--experiment",
        spec,
        "--profile",
        "smoke",
        "--quiet",
        "--no-plots",
        "--out",
        str(out),
        "--system",
        "pendulum_a",
        "--system",
        "vehicle_steering",
    ]
    assert main(args) == 0
    text, err = capsys.readouterr()
    assert "failed (see the message column)" in text and "every run failed" not in err
    runs = load_results(out)["runs"]
    assert set(runs.loc[runs["status"] == "failed", "benchmark"]) == {"vehicle_steering"}
    assert (runs.loc[runs["benchmark"] == "pendulum_a", "status"] == "ok").all()


def _runs(name, spec, message="ValueError: it broke"):
    return pd.DataFrame(
        [dict(experiment=name, spec_hash=spec["spec_hash"], estimator="quadratic", status="failed", message=message)]
    )


@pytest.mark.parametrize("name", ["table1", "table2", "fig2", "fig3"])
def test_every_section_without_rows(name):
    specs, _ = plan([name], "smoke", estimators=["quadratic"])
    spec = specs[name]
    stem = KINDS[spec["kind"]].output(spec)
    if name == "fig3":  # Fig. 3's table keeps failed runs, with their status
        empty = pd.DataFrame(
            dict(
                benchmark="pendulum_a",
                points_per_dim=[11, 21],
                n_points=np.nan,
                count=np.nan,
                fraction=np.nan,
                status="failed",
                estimate_time_s=np.nan,
                paper_count=np.nan,
                paper_estimate_time_s=np.nan,
            )
        )
    elif name == "table2":  # Table 2's has its columns
        empty = pd.DataFrame(columns=["benchmark", "particles", "pct_cost_K_O", "paper_pct_roa_K_O"])
    else:
        empty = pd.DataFrame()
    tables = {f"{stem}_quadratic.csv": empty}
    # without runs.csv (the CLI's terminal summary) the entry points to its message column
    summary = summary_tables(tables, specs)
    assert [t for t, _ in summary] == [f"{name}: {spec['description']}: no successful rows"]
    assert "quadratic" in format_summary(summary) and "message column of runs.csv" in format_summary(summary)
    summary = summary_tables(tables, specs, _runs(name, spec))
    assert summary[0][1].to_dict("records") == [{"estimator": "quadratic", "first failure": "ValueError: it broke"}]
    assert "it broke" in format_summary(summary)
    assert claims_table(tables, specs).empty


def test_comparison_without_rows():
    specs, _ = plan(["comparison"], "smoke", estimators=["quadratic"])
    spec = specs["comparison"]
    nan = np.nan
    rank = pd.DataFrame(
        dict(
            benchmark="pendulum_a",
            estimator_mode=["quadratic[grid]", "quadratic[verified]"],
            kendall_tau=nan,
            p_value=nan,
            n_gains=0,
            n_pairs=0,
            wrong_fraction=nan,
            tied_fraction=nan,
            n_gains_undecided=0,
            tightness_median=nan,
            tightness_max=nan,
            coverage_median=nan,
            max_outside=nan,
            n_certified=0,
            estimate_time_median_s=nan,
        )
    )
    tables = {"comparison_ranking.csv": rank}
    summary = summary_tables(tables, specs)
    assert [t for t, _ in summary] == [f"comparison: {spec['description']}: no successful rows"]
    assert list(summary[0][1]["estimator"]) == ["quadratic[grid]", "quadratic[verified]"]
    summary = summary_tables(tables, specs, _runs("comparison", spec))
    assert set(summary[0][1]["first failure"]) == {"ValueError: it broke"}
    assert failed_tables(summary) == ["comparison (quadratic[grid], quadratic[verified])"]  # the CLI exits 1
    # every run ok, no gain decided by the reference: no rows, but nothing failed (exit 0)
    ok = _runs("comparison", spec).assign(status="ok", message="")
    summary = summary_tables(tables, specs, ok)
    assert summary[0][0].endswith("no successful rows") and failed_tables(summary) == []
    trust_table(tables)
    claims_table(tables, specs)
    # one mode scored a gain: its column stays, the other is listed as without rows
    rank.loc[0, ["n_gains", "coverage_median", "kendall_tau"]] = [3, 0.5, 0.25]
    summary = summary_tables(tables, specs)
    assert summary[0][1].to_dict("records") == [{"benchmark": "pendulum_a", "quadratic[grid]": "0.50/0.25"}]
    assert summary[1][0].endswith("no successful rows") and list(summary[1][1]["estimator"]) == ["quadratic[verified]"]


def test_format_summary_of_an_empty_table():
    assert format_summary([]) == ""
    assert format_summary([("t", pd.DataFrame())]) == "t\n(no rows)"


def test_tables_of_a_spec_whose_name_extends_another_are_its_own():
    from roacompare.pipeline.outputs import per_estimator_tables as _per_estimator

    specs = {
        "table1": {"kind": "synthesis", "name": "table1"},
        "table1_clipped": {"kind": "synthesis", "name": "table1_clipped"},
        "table1_traj": {"kind": "trajectories", "name": "table1_traj"},
    }
    tables = {
        f"{n}.csv": pd.DataFrame()
        for n in ("table1_quadratic", "table1_clipped_quadratic", "table1_traj", "table1_sampling")
    }
    assert sorted(_per_estimator(tables, "table1", specs)) == ["quadratic", "sampling"]
    assert sorted(_per_estimator(tables, "table1_clipped", specs)) == ["quadratic"]
