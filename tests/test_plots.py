import pathlib
import shutil

import pytest

pytest.importorskip("matplotlib", reason="figures need the plots extra")

from roacompare.pipeline.plots import main as plots_main  # noqa: E402
from roacompare.tables import main as tables_main  # noqa: E402


def _png_ok(p: pathlib.Path):
    data = p.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_figures_written_and_non_empty(tmp_path):
    out = tmp_path / "res"
    assert tables_main(["--profile", "smoke", "--quiet", "--out", str(out)]) == 0  # figures by default
    names = {p.name for p in out.glob("*.png")}
    for expected in [
        "fig1_quadratic.png",
        "fig2_mass_quadratic.png",
        "fig3_grid_quadratic.png",
        "fig3_grid_sampling.png",
        "roa_pendulum_a.png",
        "pareto_quadratic.png",
    ]:
        assert expected in names, (expected, sorted(names))
    for p in out.glob("*.png"):
        assert _png_ok(p), p
    # the standalone command writes the same files
    other = tmp_path / "again"
    shutil.copytree(out, other)
    for p in other.glob("*.png"):
        p.unlink()
    assert plots_main([str(other)]) == 0
    assert {p.name for p in other.glob("*.png")} == names
    # fig1 is named per estimator like fig2 and fig3 (and per system beside pendulum_a)
    import pandas as pd

    from roacompare.pipeline import plots

    traj = pd.read_csv(out / "fig1_trajectories.csv")
    traj = traj[traj["estimator"] == "quadratic"]
    more = pd.concat([traj, traj.assign(estimator="sampling"), traj.assign(benchmark="van_der_pol")])
    more.to_csv(other / "fig1_trajectories.csv", index=False)
    written = {p.name for p in plots._fig1(other)}
    assert written == {"fig1_quadratic.png", "fig1_sampling.png", "fig1_van_der_pol_quadratic.png"}
    assert "fig1.png" not in names


def test_roa_pictures_in_worker_processes_match_in_process(tmp_path):
    # --jobs N computes the pictures' estimates in N worker processes: the same sets
    import numpy as np

    import roacompare as rc
    from roacompare.pipeline import plots

    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    tasks = [("pendulum_a", K, 21, ["quadratic", "sampling"]), ("pendulum_a", 1.2 * K, 21, ["quadratic"])]
    serial = [plots._roa_task(*t) for t in tasks]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        pooled = list(pool.map(plots._roa_task, *zip(*tasks)))
    for (r1, s1), (r2, s2) in zip(serial, pooled):
        assert np.array_equal(r1.inside, r2.inside) and len(s1) == len(s2)
        for (n1, i1, f1), (n2, i2, f2) in zip(s1, s2):
            assert n1 == n2 and np.array_equal(i1, i2) and f1 == f2
    out = tmp_path / "res"
    assert (
        tables_main(["--profile", "smoke", "--quiet", "--no-plots", "--experiment", "table1", "--out", str(out)]) == 0
    )
    assert plots_main([str(out), "--jobs", "2", "--points", "21"]) == 0
    assert _png_ok(out / "roa_pendulum_a.png")


def test_missing_directory():
    assert plots_main(["/nonexistent/results/dir"]) == 2


def test_plot_functions_draw_into_given_axes_and_leave_the_backend_alone(tmp_path):
    import subprocess
    import sys

    code = (
        "import matplotlib; before = matplotlib.get_backend(); "
        "import roacompare as rc, roacompare.pipeline.plots as P, pandas as pd; "
        "from matplotlib.figure import Figure; "
        "fig = Figure(); ax = fig.subplots(); "
        "s = rc.get_system('van_der_pol'); "
        "out = P.plot_roa(s, rc.lqr_gain(s), rc.StateGrid(s, 21), ['quadratic'], ax=ax); "
        "assert out is fig and len(ax.collections) >= 1; "
        "d = pd.DataFrame(dict(parameter='mass', value=[0.1, 0.2], count=[10.0, 8.0], count_std=[1.0, 2.0], "
        "n_runs=[3, 3], count_lqr=[9, 7], n_points=[441, 441])); "
        "f2 = P.plot_sweep(d, 'quadratic'); assert len(f2.axes[0].containers[0].lines[2]) == 1; "
        "assert matplotlib.get_backend() == before, (before, matplotlib.get_backend()); print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]
