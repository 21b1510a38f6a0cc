"""Experiment specs: loading and the shipped profiles, validation with messages that name
the file and key, grids per benchmark, estimator parameters, and their expansion into cells."""

import pandas as pd
import pytest
from _runner_helpers import GOOD, _write

from roacompare.pipeline import calibration, runner
from roacompare.pipeline import cells as pipeline_cells
from roacompare.pipeline import specs as pipeline_specs
from roacompare.pipeline.cells import expand
from roacompare.pipeline.errors import SpecError
from roacompare.pipeline.specs import load_spec
from roacompare.tables import main


@pytest.mark.parametrize("name", pipeline_specs.available_experiments())
@pytest.mark.parametrize("profile", pipeline_specs.PROFILES)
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
    assert pipeline_specs.resolve_estimators([s], ["quadratic", "sampling", "quadratic"])["mini"] == [
        "quadratic",
        "sampling",
    ]
    cells = expand(s, ["quadratic", "quadratic"], 0)
    assert len(cells) == 2 and len({c["cell_id"] for c in cells}) == 2
    r = runner.Runner(tmp_path / "r", profile="quick", seed=0)
    assert r.run(cells + cells, progress=False) == (2, 0)
    assert pd.read_csv(tmp_path / "r" / "runs.csv")["cell_id"].is_unique
    with pytest.raises(SpecError, match="two different cells have the id"):
        pipeline_cells.unique_cells([cells[0], {**cells[0], "max_iter": 99}])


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

    monkeypatch.setattr(registry, "_ESTIMATORS", registry._ESTIMATORS.copy())
    registry.register_estimator(NeedsGhost)
    s = load_spec(
        _write(
            tmp_path,
            GOOD + 'estimators = ["quadratic", "needs_ghost_runner"]\n'
            "[profiles.quick.estimator_overrides.needs_ghost_runner]\nruns = 1\n",
        )
    )
    assert pipeline_specs.resolve_estimators([s])["mini"] == ["quadratic"]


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


def test_a_certifier_modes_table_must_cover_every_scorer_before_anything_runs(tmp_path, capsys):
    text = (
        GOOD.replace('name = "mini"', 'name = "cmp"').replace('kind = "synthesis"', 'kind = "comparison"')
        + 'sample_gains = 1\nestimators = ["quadratic", "sampling"]\ncertifier_modes = { quadratic = ["grid"] }\n'
    )
    spec = _write(tmp_path, text)
    with pytest.raises(SpecError, match="key 'certifier_modes': no value for 'sampling' and no 'default'") as info:
        calibration.plan([spec], "quick")
    assert "spec.toml" in str(info.value)
    # the estimators the command line chooses decide: quadratic alone is covered
    specs, ests = calibration.plan([spec], "quick", estimators=["quadratic"])
    assert ests["cmp"] == ["quadratic"]
    out = tmp_path / "o"
    assert main(["--experiment", spec, "--quiet", "--no-plots", "--out", str(out)]) == 2
    assert "no value for 'sampling'" in capsys.readouterr().err and not out.exists()


def test_a_grid_value_for_every_benchmark_keeps_the_point_count_on_other_dimensions(monkeypatch):
    # the quick profile's 251 report points per axis, given for every benchmark, asked
    # 251^4 = 4e9 states of a 4-state system run with --system
    import roacompare as rc
    from roacompare import registry
    from roacompare.pipeline.schema import grid_points

    monkeypatch.setattr(registry, "_SYSTEMS", registry._SYSTEMS.copy())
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
    specs, ests = calibration.plan(["table1"], "quick", estimators=["quadratic"], systems=["lin4"])
    cells = pipeline_cells.expand(specs["table1"], ests["table1"], 0)
    assert {(c["points_per_dim"], c["report_points_per_dim"]) for c in cells} == {(11, 15)}


def test_misspelt_hyperparameters_are_refused_when_the_run_is_planned(tmp_path, capsys):
    # each cell failed at run time with the estimator's message; now nothing runs
    spec = _write(tmp_path, GOOD + "estimator_params = { quadratic = { certifer = 'grid' } }\n")
    with pytest.raises(SpecError, match="key 'estimator_params.quadratic'.*certifer") as info:
        calibration.plan([spec], "quick", estimators=["quadratic"])
    assert "spec.toml" in str(info.value)
    bad = _write(tmp_path, GOOD + "estimator_params = { quadratic = { certifier = 'nope' } }\n", "bad.toml")
    out = tmp_path / "o"
    assert main(["--experiment", bad, "--quiet", "--no-plots", "--out", str(out), "--estimator", "quadratic"]) == 2
    assert "'nope'" in capsys.readouterr().err and not out.exists()
    # an estimator the command line leaves out is not checked
    specs, ests = calibration.plan([spec], "quick", estimators=["sampling"])
    assert ests["mini"] == ["sampling"]
