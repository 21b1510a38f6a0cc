"""The experiment kind contract: each kind is one unit that declares its spec schema,
expands a resolved spec into cells, runs one cell and pivots its rows into tables.

The runner is generic: it validates a spec against its kind's ``schema``/``required``/
``per_estimator`` keys, asks the kind for cells given the rows already on disk (a staged
kind returns its later stages once the earlier rows exist), runs them through
:func:`roacompare.pipeline.cells.run_cell` (which calls :meth:`ExperimentKind.run` in
whatever process executes the cell) and hands each spec's rows to
:meth:`ExperimentKind.pivot`. Which table a spec gets comes from the spec (its kind and
its ``table``/``output`` keys), never from its name.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable

import numpy as np
import pandas as pd

from ...estimator import Status
from ...registry import get_estimator
from ..errors import SpecError
from ..schema import COMMON_SCHEMA

__all__ = ["ExperimentKind", "cell_seed"]


def check_params(spec: dict, est: str, params: dict) -> None:
    """The estimator accepts the hyperparameters (it validates them when constructed)."""
    try:
        get_estimator(est, **params)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{spec.get('source', spec['name'])}: key 'estimator_params.{est}': {exc}") from None


def cell_seed(global_seed: int, cell_id: str) -> int:
    """The seed of a cell: a hash of the run seed and the cell id (executor-independent)."""
    return int(hashlib.sha256(f"{global_seed}:{cell_id}".encode()).hexdigest()[:8], 16)


def gain_json(K, digits=12) -> str:
    return json.dumps(np.round(np.asarray(K, float), digits).tolist())


def failed_fields(exc: Exception) -> dict:
    return dict(status=Status.FAILED, message=f"{type(exc).__name__}: {exc}")


def estimate_fields(e) -> dict:
    """The row fields of one RoaEstimate."""
    return dict(
        status=e.status,
        count=e.count,
        fraction=e.fraction,
        certified=e.certified,
        level="" if e.level is None else e.level,
        message=e.message,
    )


class ExperimentKind:
    """One kind of experiment: schema, cells, execution of a cell, pivot of its rows.

    Subclasses set ``name``, ``schema`` (key -> checker returning ``None`` or what was
    expected), ``required`` and ``per_estimator`` (keys that
    ``[profiles.<p>.estimator_overrides.<estimator>]`` may override), and implement
    :meth:`expand`, :meth:`run` and :meth:`pivot`.

    A cell is a plain (picklable) dict with at least ``cell_id``, ``unit`` (the name of
    the kind that runs it), ``kind`` (the row kind written to runs.csv), ``experiment``,
    ``benchmark``, ``seed``, ``points_per_dim``, ``profile`` and ``spec_hash``; the runner
    adds these identity columns to every row :meth:`run` returns.
    """

    name: str = ""
    schema: dict[str, Callable] = COMMON_SCHEMA
    required: tuple[str, ...] = ("name", "kind", "benchmarks")
    per_estimator: frozenset[str] = frozenset()

    def check(self, spec: dict, where: str) -> None:
        """Checks across keys of a resolved spec; raises :class:`SpecError`."""

    def check_estimators(self, spec: dict, estimators: list[str]) -> None:
        """Checks of a resolved spec against the estimators it will run (known once the
        command line has chosen them, before any cell runs); raises :class:`SpecError`.
        Here: every estimator accepts its ``estimator_params`` (a misspelt hyperparameter
        failed each cell at run time)."""
        for est, _, params in self._per_estimator_specs(spec, estimators):
            check_params(spec, est, params)

    def dependencies(self, spec: dict) -> list[str]:
        """Experiments whose rows this one's pivot reads."""
        return []

    def output(self, spec: dict) -> str:
        return spec.get("output", spec["name"])

    def cost(self, cell: dict) -> float:
        """Planned cost of a cell in arbitrary units (only ratios matter): the runner's
        progress ETA weights cells by it."""
        return 1.0

    def planned_estimates(self, cell: dict) -> list[tuple]:
        """The estimates a cell will make, for ``--plan``: tuples ``(estimator, params,
        system, overrides, points_per_dim, count, warm)`` (estimator ``None`` is the
        reference ROA; ``warm``: inside a PSO, where estimates of nearby gains follow)."""
        return []

    def expand(self, spec: dict, estimators: list[str], seed: int, rows: Iterable[dict] = ()) -> list[dict]:
        """The cells of a resolved spec, given the rows already on disk."""
        raise NotImplementedError

    def run(self, cell: dict) -> list[dict]:
        """Compute one cell: its rows (an estimator failure is a ``failed`` row)."""
        raise NotImplementedError

    def pivot(self, spec: dict, rows: pd.DataFrame, context: dict) -> dict[str, pd.DataFrame]:
        """This spec's rows (of runs.csv) -> {file name: table}. ``context``: ``runs`` (all
        rows), ``specs`` (name -> resolved spec), ``notes`` (a list to append messages to)."""
        raise NotImplementedError

    # -- helpers for subclasses
    def _cell(self, spec: dict, cell_id: str, seed: int, **fields) -> dict:
        fields.setdefault("kind", self.name)
        return dict(
            cell_id=cell_id,
            unit=self.name,
            experiment=spec["name"],
            seed=cell_seed(seed, cell_id),
            profile=spec["profile"],
            spec_hash=spec["spec_hash"],
            **fields,
        )

    @staticmethod
    def _per_estimator_specs(spec: dict, estimators: list[str]):
        """(estimator, spec with its overrides, its hyperparameters) per estimator."""
        for est in estimators:
            params = spec.get("estimator_params", {}).get(est, {})
            yield est, {**spec, **spec["estimator_overrides"].get(est, {})}, params

    @staticmethod
    def _per_estimator_tables(rows: pd.DataFrame, stem: str, table: Callable) -> dict[str, pd.DataFrame]:
        return {f"{stem}_{est}.csv": table(d) for est, d in rows.groupby("estimator")}
