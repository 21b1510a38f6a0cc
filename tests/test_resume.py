"""Results directories: runs.csv and the manifest, resuming (after SIGKILL, Ctrl-C or a torn
line), --fresh, and refusing to read back rows whose inputs changed (spec, seed, scorers,
fingerprints of user systems and plug-ins)."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from _runner_helpers import GOOD, _strip_timing, _write

from roacompare.pipeline import errors, provenance
from roacompare.tables import main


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
    from roacompare.pipeline.pivots import policies_table

    direct = policies_table(back["runs"][back["runs"]["estimator"] == "quadratic"])
    assert np.allclose(direct["pct_roa"], t1["pct_roa"])
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        rc.load_results(tmp_path)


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


def test_a_changed_user_system_or_plugin_is_not_read_back(tmp_path, monkeypatch):
    # resuming read the old rows back as done after a constant inside the user's own
    # dynamics changed (the README promises results are never mixed)
    import roacompare as rc
    from roacompare import registry

    monkeypatch.setattr(registry, "_SYSTEMS", registry._SYSTEMS.copy())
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
    with pytest.raises(errors.RunnerError, match="another definition of system 'fp_pendulum'"):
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
    monkeypatch.setattr(registry, "_ESTIMATORS", registry._ESTIMATORS.copy())
    import fp_plugin_mod

    registry.register_estimator(fp_plugin_mod.FpEstimator)
    specs = {"x": {"benchmarks": ["pendulum_a"]}}
    fp = provenance.input_fingerprints(specs, {"x": ["quadratic", "fp_est"]})
    assert set(fp) == {"system:pendulum_a", "estimator:fp_est"}  # built-ins: code_version's
    mod.write_text(mod.read_text() + "# changed\n")
    assert provenance.input_fingerprints(specs, {"x": ["fp_est"]})["estimator:fp_est"] != fp["estimator:fp_est"]
    assert provenance.input_fingerprints(specs, {"x": ["fp_est"]})["system:pendulum_a"] == fp["system:pendulum_a"]
    # a plug-in's hint that is a plain object: the same definition, the same fingerprint
    # (its default repr holds the object's address, which differs between processes)

    class Cfg:
        pass

    built = [rc.ControlSystem("fp_hinted", f, ([-2, -4], [2, 4]), [3.0], hints={"fp_est.cfg": Cfg()}) for _ in range(2)]
    assert " at 0x" in repr(built[0].hints["fp_est.cfg"])
    assert provenance._system_fingerprint(built[0]) == provenance._system_fingerprint(built[1])
