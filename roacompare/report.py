"""Outputs of a run: each spec's tables (pivoted by its kind) and the reproducibility
report ``report.csv`` (versions, machine, command, spec hashes, every cell's seed)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pandas as pd

from .kinds import KINDS
from .runner import code_version

__all__ = ["write_tables", "write_report"]


def write_tables(out: Path, specs: dict[str, dict], notes: list[str] | None = None) -> list[Path]:
    """Pivot ``out/runs.csv`` into each spec's tables (its kind decides which); returns
    the paths written. Messages of the pivots (a skipped system) are appended to ``notes``."""
    out = Path(out)
    runs = pd.read_csv(out / "runs.csv")
    context = {"runs": runs, "specs": specs, "notes": [] if notes is None else notes}
    written = []
    for name, spec in specs.items():
        rows = runs[(runs["experiment"] == name) & (runs["spec_hash"] == spec["spec_hash"])]
        for fname, df in KINDS[spec["kind"]].pivot(spec, rows, context).items():
            path = out / fname
            df.to_csv(path, index=False)
            written.append(path)
    return written


def _git_commit():
    try:
        root = Path(__file__).resolve().parents[1]
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def _cpu():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def write_report(out: Path, specs, estimators, args, started, ended, computed, skipped) -> Path:
    """Write ``out/report.csv`` (section, key, value); returns its path."""
    out = Path(out)
    rows = []

    def add(section, key, value):
        rows.append(dict(section=section, key=key, value=value))

    for pkg in ("roacompare", "numpy", "scipy", "pandas", "cvxpy", "clarabel", "scs", "torch", "matplotlib",
                "distributed"):
        try:
            add("version", pkg, metadata.version(pkg))
        except metadata.PackageNotFoundError:
            pass
    add("version", "code_version", code_version())
    add("version", "python", sys.version.split()[0])
    add("machine", "platform", platform.platform())
    add("machine", "cpu", _cpu())
    add("machine", "cpu_count", os.cpu_count())
    add("run", "git_commit", _git_commit())
    add("run", "command", " ".join(["python -m roacompare.tables"] + list(args)))
    add("run", "start", started)
    add("run", "end", ended)
    add("run", "cells_computed", computed)
    add("run", "cells_from_disk", skipped)
    for name, spec in specs.items():
        add("spec", name, f"{spec['spec_hash']} ({spec['source']})")
        add("estimators", name, " ".join(estimators.get(name, [])))
    runs = pd.read_csv(out / "runs.csv")
    add("run", "profile", runs["profile"].iloc[0] if len(runs) else "")
    for _, r in runs.iterrows():
        add("cell", r["cell_id"], f"seed={r['seed']} status={r['status']} wall_time_s={r['wall_time_s']:.3f}")
    path = out / "report.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path
