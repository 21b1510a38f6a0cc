"""The ``trajectories`` kind: closed-loop simulations of the gains another experiment
synthesized (the paper's Fig. 1); no cells of its own.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from ...closedloop import ClosedLoop
from ...lqr import lqr_gain
from ...registry import get_system
from ..errors import SpecError
from ..pivots import usable
from ..schema import COMMON_SCHEMA, POS_INT, STR, STRS, is_num, list_of
from .base import ExperimentKind, gain_json

__all__ = ["TrajectoriesKind"]


class TrajectoriesKind(ExperimentKind):
    """Closed-loop trajectories of K_LQR and the K_O / K_max that ``gains_from`` (a
    synthesis experiment) found, from the given initial states (the paper's Fig. 1). No
    cells of its own: the pivot simulates. A system whose state dimension differs from
    the initial states' is skipped with a note."""

    name = "trajectories"
    schema = {
        **COMMON_SCHEMA,
        "gains_from": STR,
        "initial_states": list_of(
            lambda x: isinstance(x, list) and x and all(is_num(y) for y in x), "lists of numbers"
        ),
        "labels": STRS,
        "steps": POS_INT,
        "every": POS_INT,
    }
    required = ("name", "kind", "gains_from", "benchmarks", "initial_states", "labels", "steps")

    def check(self, spec, where):
        if len(spec["labels"]) != len(spec["initial_states"]):
            raise SpecError(f"{where}: 'labels' must have one entry per initial state")
        if len({len(x) for x in spec["initial_states"]}) != 1:
            raise SpecError(f"{where}: 'initial_states' must all have the same dimension")

    def dependencies(self, spec):
        return [spec["gains_from"]]

    def expand(self, spec, estimators, seed, rows=()):
        return []

    def run(self, cell):
        raise TypeError("a trajectories experiment has no cells")

    def pivot(self, spec, rows, context):
        src = context["specs"].get(spec["gains_from"])
        if src is None:
            return {}
        runs = context["runs"]
        dep = runs[(runs["experiment"] == spec["gains_from"]) & (runs["spec_hash"] == src["spec_hash"])]
        x0 = np.array(spec["initial_states"], float)
        every = spec.get("every", 1)
        out = []
        for b in spec["benchmarks"]:
            system = get_system(b)
            if system.n_states != x0.shape[1]:
                context["notes"].append(
                    f"{spec['name']}: skipped {b}: its {system.n_states} states do not match "
                    f"the {x0.shape[1]}-dimensional initial states of the spec"
                )
                continue
            for est, d in dep[dep["benchmark"] == b].groupby("estimator"):
                gains = {"K_LQR": lqr_gain(system)}
                for obj in ("K_O", "K_max"):
                    o = usable(d[d["objective"] == obj]).sort_values(["particles", "run"])
                    if len(o):
                        gains[obj] = np.array(json.loads(o["K"].iloc[0]))
                for ctrl, K in gains.items():
                    cl = ClosedLoop(system, K)
                    traj = cl.simulate(x0, spec["steps"])
                    for r in range(0, spec["steps"] + 1, every):
                        u = cl.control(traj[r])
                        for i, label in enumerate(spec["labels"]):
                            row = dict(
                                benchmark=b,
                                estimator=est,
                                controller=ctrl,
                                K=gain_json(K, 6),
                                initial=label,
                                step=r,
                                t=r * system.tau,
                            )
                            row.update({f"x{j}": traj[r, i, j] for j in range(system.n_states)})
                            if system.n_inputs == 1:
                                row["u"] = u[i, 0]
                            else:  # one column per input (u0, u1, ...), as the states
                                row.update({f"u{j}": u[i, j] for j in range(system.n_inputs)})
                            out.append(row)
        if not out:  # every benchmark skipped or without runs: the spec's columns, without rows
            return {
                f"{self.output(spec)}.csv": pd.DataFrame(
                    columns=[
                        "benchmark",
                        "estimator",
                        "controller",
                        "K",
                        "initial",
                        "step",
                        "t",
                        *(f"x{j}" for j in range(x0.shape[1])),
                        "u",
                    ]
                )
            }
        return {f"{self.output(spec)}.csv": pd.DataFrame(out)}
