import pathlib
import shutil

import pytest

pytest.importorskip("matplotlib", reason="figures need the plots extra")

from roacompare.plots import main as plots_main  # noqa: E402
from roacompare.tables import main as tables_main  # noqa: E402


def _png_ok(p: pathlib.Path):
    data = p.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_figures_written_and_non_empty(tmp_path):
    out = tmp_path / "res"
    assert tables_main(["--profile", "smoke", "--quiet", "--out", str(out), "--plots"]) == 0
    names = {p.name for p in out.glob("*.png")}
    for expected in ["fig1.png", "fig2_mass_quadratic.png", "fig3_grid_quadratic.png", "fig3_grid_sampling.png",
                     "roa_pendulum_a.png", "pareto_quadratic.png"]:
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


def test_missing_directory():
    assert plots_main(["/nonexistent/results/dir"]) == 2
