"""What results depend on and where they were computed: the code version, fingerprints of
the systems and plug-in estimators a run used, the machine, and the reproducibility
report ``report.csv`` (section, key, value).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import platform
import re
import subprocess
import sys
from importlib import metadata, resources
from pathlib import Path

import numpy as np
import pandas as pd

from .._version import __version__
from ..registry import estimator_class, get_system

__all__ = ["code_version", "input_fingerprints", "code_provenance", "machine_description", "write_report"]


_CODE_VERSION: str | None = None


def code_version() -> str:
    """Package version plus a hash of the framework's and built-in estimators' sources."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        h = hashlib.sha256()
        seen = set()
        for pkg in ("roacompare", "roacompare.estimators"):
            try:
                root = Path(str(resources.files(pkg)))
            except ModuleNotFoundError:
                continue
            for p in sorted(root.rglob("*.py")):
                if p.resolve() in seen:
                    continue
                seen.add(p.resolve())
                h.update(p.relative_to(root).as_posix().encode())
                h.update(p.read_bytes())
        _CODE_VERSION = f"{__version__}+{h.hexdigest()[:12]}"
    return _CODE_VERSION


def _system_fingerprint(system) -> str:
    """A hash of what a system's results depend on: its :meth:`~ControlSystem.key` but the
    dynamics function's identity (name, parameters, limits, weights, step), its gain
    range, hints and grid resolution, and its dynamics evaluated at fixed probe states
    and inputs in its domain (a changed constant inside ``f`` changes them)."""
    h = hashlib.sha256()
    key = system.key()
    h.update(repr(key[:1] + key[2:]).encode())
    for a in system.gain_range:
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    # a plug-in's own hint may be any object: its repr without the memory address of the
    # default object repr (which differs between processes and would refuse every resume)
    hints = sorted((k, re.sub(r" at 0x[0-9a-fA-F]+", "", repr(v))) for k, v in system.hints.items())
    h.update(json.dumps([hints, system.points_per_dim, bool(system.polynomial)]).encode())
    lo, hi = (np.asarray(a, float) for a in system.domain)
    rng = np.random.default_rng(20261220)
    X = lo + (hi - lo) * rng.random((64, len(lo)))
    U = np.ravel(system.u_max) * (2.0 * rng.random((64, system.n_inputs)) - 1.0)
    try:
        with np.errstate(all="ignore"):
            # in float32: another machine's libm may differ in the last bits of f's float64
            # values, and moving a results directory there must not look like a change
            h.update(np.ascontiguousarray(system.f(X, U), dtype=np.float32).tobytes())
    except Exception as exc:  # the run will name it; the fingerprint only needs to be stable
        h.update(type(exc).__name__.encode())
    return h.hexdigest()[:16]


def _estimator_fingerprint(name: str) -> str | None:
    """A hash of a plug-in estimator's module source (None for roacompare's own
    estimators, which :func:`code_version` covers, and for classes without a source file)."""
    cls = estimator_class(name)
    module = sys.modules.get(cls.__module__)
    if cls.__module__.split(".")[0] == "roacompare" or module is None:
        return None
    try:
        src = Path(inspect.getsourcefile(module) or "").read_bytes()
    except (TypeError, OSError):
        try:
            src = inspect.getsource(cls).encode()
        except (TypeError, OSError):
            return None
    return hashlib.sha256(src).hexdigest()[:16]


def input_fingerprints(specs: dict[str, dict], estimators: dict[str, list[str]]) -> dict[str, str]:
    """What the results of a run depend on besides the specs, the seed and roacompare's own
    code (:func:`code_version`): ``"system:<name>"`` for every system the specs run on
    (:func:`_system_fingerprint`) and ``"estimator:<name>"`` for every plug-in estimator
    they use (its module's source). :meth:`Runner.check_inputs` refuses to mix results of
    a system or plug-in that changed since they were written."""
    out = {}
    for name in dict.fromkeys(b for spec in specs.values() for b in spec["benchmarks"]):
        out[f"system:{name}"] = _system_fingerprint(get_system(name))
    for name in dict.fromkeys(e for ests in estimators.values() for e in ests):
        fp = _estimator_fingerprint(name)
        if fp is not None:
            out[f"estimator:{name}"] = fp
    return out


def code_provenance() -> dict[str, str]:
    """The installed version of roacompare (package metadata) and, when it runs from a
    git checkout of roacompare itself, that checkout's commit: never the commit of some
    other repository that happens to contain site-packages."""
    out = {"version": "", "git_commit": "", "source": "installed"}
    try:
        out["version"] = metadata.version("roacompare")
    except metadata.PackageNotFoundError:
        out["version"] = __version__
    root = Path(__file__).resolve().parents[2]  # the checkout: roacompare/pipeline/provenance.py
    project = root / "pyproject.toml"
    try:
        if project.is_file() and 'name = "roacompare"' in project.read_text():
            top = subprocess.run(
                ["git", "-C", str(root), "rev-parse", "--show-toplevel"], capture_output=True, text=True, timeout=5
            )
            if top.returncode == 0 and Path(top.stdout.strip()).resolve() == root:
                r = subprocess.run(
                    ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
                )
                dirty = subprocess.run(
                    ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                    capture_output=True,
                    text=True,
                    timeout=5,
                )
                out["git_commit"] = r.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
                out["source"] = f"checkout {root}"
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _cpuinfo() -> tuple[str, set[str]]:
    """The CPU's model name and feature flags (Linux's /proc/cpuinfo, :func:`_parse_cpuinfo`;
    elsewhere the platform's processor name and no flags)."""
    try:
        model, flags = _parse_cpuinfo(Path("/proc/cpuinfo").read_text())
    except OSError:
        model, flags = "", set()
    return model or platform.processor() or platform.machine(), flags


def _parse_cpuinfo(text: str) -> tuple[str, set[str]]:
    """The first processor's model name, with its x86 family and model numbers where
    /proc/cpuinfo gives them ("AMD EPYC (family 25, model 1)": a virtual machine's
    generic name is the same for CPU generations whose speed and rounding differ), and
    its feature flags."""
    info = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep:
            continue
        if key == "processor" and info:
            break  # the first processor's block only
        info.setdefault(key, value.strip())
    model = info.get("model name", "")
    family, number = info.get("cpu family", ""), info.get("model", "")
    if model and family.isdigit() and number.isdigit():
        model = f"{model} (family {family}, model {number})"
    return model, set(info.get("flags", "").split())


def _widest(flags) -> str:
    """The widest x86 vector extension among the CPU's ``flags`` ("avx512f", "avx2",
    "sse4_2"), or "" where unknown: numpy's and BLAS's kernels, and with them a result's
    last bits and most timings, depend on it."""
    return next((f for f in ("avx512f", "avx2", "sse4_2") if f in flags), "")


def machine_description() -> str:
    """One line naming the machine a figure was measured on: CPU model, CPU count and
    vector extension (e.g. "AMD EPYC (family 25, model 1), 2 CPUs, avx2")."""
    model, flags = _cpuinfo()
    simd = _widest(flags)
    return f"{model}, {os.cpu_count()} CPUs" + (f", {simd}" if simd else "")


def write_report(out: Path, specs, estimators, command: str, started, ended, computed, skipped) -> Path:
    """Write ``out/report.csv`` (section, key, value); returns its path."""
    out = Path(out)
    rows = []

    def add(section, key, value):
        rows.append(dict(section=section, key=key, value=value))

    for pkg in (
        "roacompare",
        "numpy",
        "scipy",
        "pandas",
        "cvxpy",
        "clarabel",
        "scs",
        "torch",
        "matplotlib",
        "distributed",
        "control",
        "tqdm",
    ):
        try:
            add("version", pkg, metadata.version(pkg))
        except metadata.PackageNotFoundError:
            pass
    add("version", "code_version", code_version())
    add("version", "python", sys.version.split()[0])
    add("machine", "platform", platform.platform())
    model, flags = _cpuinfo()
    add("machine", "cpu", model)
    add("machine", "cpu_count", os.cpu_count())
    add("machine", "simd", _widest(flags))
    prov = code_provenance()
    add("run", "git_commit", prov["git_commit"])
    add("run", "code_source", prov["source"])
    add("run", "command", command)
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
