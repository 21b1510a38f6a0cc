"""The experiment kinds by name: ``synthesis``, ``grid_sweep``, ``trajectories``, ``comparison``.

Each kind is one unit (:class:`~roacompare.pipeline.kinds.base.ExperimentKind`): its spec
schema, its cells, how one cell runs, and the pivot of its rows into tables.
"""

from __future__ import annotations

from .base import ExperimentKind, cell_seed
from .comparison import ComparisonKind
from .grid_sweep import GridSweepKind
from .synthesis import SynthesisKind
from .trajectories import TrajectoriesKind

__all__ = ["KINDS", "ExperimentKind", "SynthesisKind", "GridSweepKind", "TrajectoriesKind", "ComparisonKind",
           "cell_seed"]  # fmt: skip

#: The experiment kinds by name.
KINDS: dict[str, ExperimentKind] = {
    k.name: k for k in (SynthesisKind(), GridSweepKind(), TrajectoriesKind(), ComparisonKind())
}
