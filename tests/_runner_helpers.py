"""Helpers shared by the runner's test files (specs, executors, resume, CLI) and
tests/test_kinds.py: a small synthesis spec and writing it to a file."""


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
