"""The runner: stages of cells through an executor into ``runs.csv``, with resume.

:meth:`Runner.run_experiments` runs stages: it asks every kind for cells given the rows on
disk and runs the new ones until no kind has new cells (a comparison's evaluation cells
exist once its syntheses are on disk). A manifest (``manifest.json``) records the code
version, seed, profile, spec hashes and input fingerprints; a rerun with the same
settings skips the cells already on disk, and a changed spec, seed, profile, code version,
system or plug-in is refused with a message, never mixed in.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from .cells import expand, unique_cells
from .errors import RunnerError
from .executors import EXECUTORS
from .kinds import KINDS
from .progress import Progress
from .provenance import code_version, input_fingerprints
from .runsfile import RunsFile

__all__ = ["Runner"]


#: Files a results directory of roacompare always has (also removed by ``--fresh`` for a
#: manifest written before the manifest listed its files).
OWN_FILES = ("runs.csv", "manifest.json", "report.csv", "report.md")


class Runner:
    """Runs cells into ``<out>/runs.csv`` with resume.

    Parameters
    ----------
    out : path
        Output directory: new, empty, or a results directory of roacompare (one with
        its ``manifest.json``). A directory that holds files but no manifest is refused,
        so a run never mixes its files with, or deletes, files it did not write.
    profile : str
    seed : int
    fresh : bool
        Delete the previous results in ``out`` first: exactly the files the manifest
        lists as written by roacompare; anything else stays.
    """

    def __init__(self, out, *, profile: str, seed: int, fresh: bool = False):
        self.out = Path(out)
        self.profile, self.seed = profile, seed
        #: Every cell id of the experiments run, in the order their kinds expand them
        #: (stage by stage): the order of the tables' rows, whatever order the executor
        #: finished the cells in (runs.csv keeps that one).
        self.cell_order: list[str] = []
        self.manifest_path = self.out / "manifest.json"
        self.runs_path = self.out / "runs.csv"
        if self.out.exists() and not self.out.is_dir():
            raise RunnerError(f"--out {self.out} is a file, not a directory")
        if self.out.is_dir() and not self.manifest_path.exists():
            foreign = sorted(p.name for p in self.out.iterdir())
            if foreign:
                raise RunnerError(
                    f"--out {self.out} holds files but no roacompare manifest (manifest.json), e.g. "
                    f"{', '.join(foreign[:3])}: it is not a results directory of roacompare, and its files are "
                    f"not ours to mix with or delete; choose a new or empty directory for --out"
                )
        self.out.mkdir(parents=True, exist_ok=True)
        if fresh and self.manifest_path.exists():
            self._remove_own_files()
        self.manifest = self._check_manifest()
        self.runs = RunsFile(self.runs_path)
        self.record_outputs([self.runs_path])

    def _remove_own_files(self) -> None:
        try:
            listed = json.loads(self.manifest_path.read_text()).get("files", [])
        except (OSError, ValueError):
            listed = []
        for name in dict.fromkeys(list(listed) + list(OWN_FILES)):
            path = self.out / name
            if path.parent == self.out and path.is_file():
                path.unlink()

    def _check_manifest(self) -> dict:
        mine = {
            "code_version": code_version(),
            "seed": self.seed,
            "profile": self.profile,
            "experiments": {},
            "files": ["manifest.json"],
        }
        if not self.manifest_path.exists():
            if self.runs_path.exists():
                raise RunnerError(f"{self.runs_path} exists without a manifest; use another --out")
            return mine
        old = json.loads(self.manifest_path.read_text())
        for key in ("code_version", "seed", "profile"):
            if old.get(key) != mine[key]:
                raise RunnerError(
                    f"{self.out} holds results of another {key.replace('_', ' ')} "
                    f"({old.get(key)!r}, now {mine[key]!r}); use --fresh or another --out"
                )
        mine["experiments"] = dict(old.get("experiments", {}))
        mine["inputs"] = dict(old.get("inputs", {}))
        mine["specs"] = dict(old.get("specs", {}))
        mine["files"] = list(dict.fromkeys(old.get("files", []) + mine["files"]))
        return mine

    def _write_manifest(self) -> None:
        tmp = self.manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.manifest, indent=2, sort_keys=True))
        os.replace(tmp, self.manifest_path)

    def record_outputs(self, paths: Iterable) -> None:
        """List files written into ``out`` in the manifest (``--fresh`` removes only these)."""
        names = [Path(p).name for p in paths if Path(p).parent.resolve() == self.out.resolve()]
        new = [n for n in names if n not in self.manifest["files"]]
        if new or not self.manifest_path.exists():
            self.manifest["files"] += new
            self._write_manifest()

    def check_inputs(self, fingerprints: dict[str, str]) -> None:
        """Refuse results of a system or plug-in estimator that changed since they were
        written (:func:`input_fingerprints`: a user's own system with another constant in
        its dynamics read the old rows back as done); record the new ones."""
        old = self.manifest.setdefault("inputs", {})
        changed = [k for k, v in fingerprints.items() if k in old and old[k] != v]
        if changed:
            what = ", ".join(f"{k.split(':', 1)[0]} {k.split(':', 1)[1]!r}" for k in changed)
            raise RunnerError(
                f"{self.out} holds results computed with another definition of {what} (its "
                f"dynamics, limits, parameters, hints or source changed since); use --fresh or "
                f"another --out"
            )
        if any(old.get(k) != v for k, v in fingerprints.items()):
            old.update(fingerprints)
            self._write_manifest()

    def register(self, spec: dict) -> None:
        """Record a spec's hash, refusing a different spec of the same name."""
        old = self.manifest["experiments"].get(spec["name"])
        if old is not None and old != spec["spec_hash"]:
            raise RunnerError(
                f"{self.out} holds results of experiment {spec['name']!r} from a different spec "
                f"(hash {old}, now {spec['spec_hash']}); use --fresh or another --out"
            )
        self.manifest["experiments"][spec["name"]] = spec["spec_hash"]
        # the resolved spec too: a later command's report describes this experiment from it
        self.manifest.setdefault("specs", {})[spec["name"]] = json.loads(json.dumps(spec))
        self._write_manifest()

    def earlier_specs(self, specs: dict[str, dict]) -> dict[str, dict]:
        """The experiments an earlier command ran into ``out`` that ``specs`` (this
        command's) does not hold: name -> resolved spec, as the manifest recorded it (a
        manifest of other code is refused before this, so every experiment has one)."""
        recorded = self.manifest.get("specs", {})
        return {
            name: recorded[name]
            for name, h in self.manifest["experiments"].items()
            if name not in specs and recorded.get(name, {}).get("spec_hash") == h
        }

    def done(self) -> dict[str, dict]:
        return {r["cell_id"]: r for r in self.runs.rows()}

    def done_rows(self) -> list[dict]:
        return self.runs.rows()

    def run_experiments(
        self,
        specs: dict[str, dict],
        estimators: dict[str, list[str]],
        *,
        executor: str = "inprocess",
        jobs: int = 1,
        scheduler: str | None = None,
        progress: bool = True,
    ) -> tuple[int, int]:
        """Register the specs and run their cells in stages until no kind has new cells.

        Returns (computed, skipped) over all stages.
        """
        self.check_inputs(input_fingerprints(specs, estimators))
        for spec in specs.values():
            self.register(spec)
        seen: set[str] = set()
        computed = skipped = 0
        stage = 0
        while True:
            rows = self.done_rows()
            cells = [
                c
                for spec in specs.values()
                for c in expand(spec, estimators[spec["name"]], self.seed, rows)
                if c["cell_id"] not in seen
            ]
            if not cells:
                return computed, skipped
            stage += 1
            seen.update(c["cell_id"] for c in cells)
            self.cell_order += list(dict.fromkeys(c["cell_id"] for c in cells))  # none seen before
            c, s = self.run(
                cells, executor=executor, jobs=jobs, scheduler=scheduler, progress=progress, stage=f"stage {stage}"
            )
            computed, skipped = computed + c, skipped + s

    def run(
        self,
        cells: list[dict],
        *,
        executor: str = "inprocess",
        jobs: int = 1,
        scheduler: str | None = None,
        progress: bool = True,
        stage: str = "cells",
    ) -> tuple[int, int]:
        """Run the cells not on disk yet. Returns (computed, skipped)."""
        if executor not in EXECUTORS:
            raise RunnerError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
        done = self.done()
        cells = unique_cells(cells)  # a cell id is written once
        todo = [c for c in cells if c["cell_id"] not in done]
        skipped = len(cells) - len(todo)
        if not todo:
            return 0, skipped
        todo = [{**c, "code_version": code_version()} for c in todo]
        costs = {c["cell_id"]: KINDS[c["unit"]].cost(c) for c in todo}
        bar = Progress(todo, costs, stage=stage, enabled=progress)
        n = 0
        try:
            for rows in EXECUTORS[executor](todo, jobs, scheduler):
                self.runs.append(rows)
                n += 1
                bar.update(rows[0]["cell_id"])
        finally:
            bar.close()
        return n, skipped
