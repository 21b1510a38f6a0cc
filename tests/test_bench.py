"""Benchmark CSVs say where, from which code and when they were measured."""

import csv
import os

import pytest

import roacompare.bench as bench
from roacompare.pipeline import provenance


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_rows_carry_machine_code_and_time(tmp_path):
    path = bench.write_csv(tmp_path / "b.csv", ["case", "value"], [{"case": "a", "value": 1.5}])
    header, row = _read(path)
    assert header == ["case", "value", "machine", "code", "measured_at"]
    rec = dict(zip(header, row))
    assert rec["case"] == "a" and rec["value"] == "1.5"
    assert f"{os.cpu_count()} CPUs" in rec["machine"]
    code = provenance.code_provenance()
    assert rec["code"] == (code["git_commit"] or code["version"]) != ""
    assert rec["measured_at"].endswith("+00:00")  # UTC, ISO 8601


def test_append_adds_rows_under_one_header(tmp_path):
    path = tmp_path / "b.csv"
    bench.write_csv(path, ["case"], [{"case": "a"}])
    bench.write_csv(path, ["case"], [{"case": "b"}], append=True)
    rows = _read(path)
    assert [r[0] for r in rows] == ["case", "a", "b"]


def test_append_to_other_columns_is_refused_and_leaves_the_file(tmp_path):
    path = tmp_path / "b.csv"
    path.write_text("case,median_s\nold,1.0\n")  # a CSV from before the provenance columns
    before = path.read_text()
    with pytest.raises(ValueError, match=r"b\.csv has the columns \['case', 'median_s'\]"):
        bench.write_csv(path, ["case", "median_s"], [{"case": "new", "median_s": 2.0}], append=True)
    assert path.read_text() == before
    assert bench.check_appendable(tmp_path / "missing.csv", ["case"]) is False


def test_cli_refuses_a_foreign_append_before_measuring(tmp_path, monkeypatch, capsys):
    ran = []
    monkeypatch.setattr(bench, "_CASES", {"probe": lambda repeats: ran.append(repeats) or []})
    (tmp_path / "bench.csv").write_text("case\nold\n")
    with pytest.raises(SystemExit) as exc:
        bench.main(["--out", str(tmp_path), "--append"])
    assert exc.value.code == 2 and ran == []
    assert "bench.csv has the columns ['case']" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, level",
    [
        ({"sse4_2", "avx2", "avx512f"}, "avx512f"),
        ({"sse4_2", "avx2", "fma"}, "avx2"),
        ({"sse4_2"}, "sse4_2"),
        (set(), ""),
    ],
)
def test_machine_names_the_widest_vector_extension(monkeypatch, flags, level):
    monkeypatch.setattr(provenance, "_cpuinfo", lambda: ("Some CPU", flags))
    assert provenance._widest(flags) == level  # report.csv's machine, simd
    assert provenance.machine_description() == f"Some CPU, {os.cpu_count()} CPUs" + (f", {level}" if level else "")


def test_machine_names_the_cpu_family_and_model_of_a_generic_cpu_name():
    # two virtual EPYCs of different generations are both "AMD EPYC": family and model
    # tell them apart; only the first processor's block is read
    text = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
        "model name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx2\n\n"
        "processor\t: 1\ncpu family\t: 23\nmodel\t\t: 49\nmodel name\t: Other\nflags\t\t: fpu\n"
    )
    model, flags = provenance._parse_cpuinfo(text)
    assert model == "AMD EPYC (family 25, model 1)" and flags == {"fpu", "sse4_2", "avx2"}
    assert provenance._parse_cpuinfo("model name\t: Apple M2\nFeatures\t: fp asimd\n") == ("Apple M2", set())
