"""The paper's own numbers (``experiments/paper_values.csv``: Tables 1-2, Figs. 2-3; long
form with units; the paper's estimator is ``neural``), looked up by table and row.
"""

from __future__ import annotations

import functools
from importlib import resources

import numpy as np
import pandas as pd

__all__ = ["paper_values"]


@functools.lru_cache(maxsize=1)
def _paper_table() -> pd.DataFrame:

    with (resources.files("roacompare.experiments") / "paper_values.csv").open() as fh:
        return pd.read_csv(fh)


def paper_values() -> pd.DataFrame:
    """The paper's own numbers (``experiments/paper_values.csv``: Tables 1-2, Figs. 2-3;
    long form with units; the paper's estimator is ``neural``)."""
    return _paper_table().copy()


def paper_row(table: str, **match) -> dict[str, float]:
    """The paper's values of one table row as ``{quantity[_policy]: value}``."""
    d = _paper_table()
    d = d[d["table"] == table]
    for k, v in match.items():
        d = d[np.isclose(d[k].astype(float), float(v))] if k in ("particles", "parameter_value") else d[d[k] == v]
    out = {}
    for _, r in d.iterrows():
        key = (
            r["quantity"]
            if not isinstance(r["policy"], str) or table in ("table1", "fig2", "fig3")
            else f"{r['quantity']}_{r['policy']}"
        )
        out[key] = float(r["value"])
    return out
