"""The progress display of a run: a bar with an ETA weighted by the cells' planned cost on
a terminal, a plain line at most every 30 s in a pipe.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

__all__ = ["Progress"]


class Progress:
    """Progress of a stage: cells done/total and an ETA from the cells' planned costs
    (:meth:`roacompare.kinds.ExperimentKind.cost`) scaled by the time measured so far.

    On a terminal a tqdm bar on stderr; elsewhere (a pipe, CI, nohup) one plain line at
    most every ``every`` seconds (and at the end). Disabled: silent.
    """

    def __init__(
        self, cells, costs: dict[str, float], *, stage: str, enabled: bool = True, every: float = 30.0, stream=None
    ):
        self.stream = sys.stderr if stream is None else stream
        self.total = len(cells)
        self.costs = costs
        self.total_cost = float(sum(costs.values())) or 1.0
        self.done_cost = 0.0
        self.n = 0
        self.stage = stage
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.every = every
        self.enabled = enabled
        self.bar = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            self.bar = tqdm(
                total=self.total,
                desc=stage,
                unit="cell",
                file=self.stream,
                dynamic_ncols=True,
                bar_format="{desc}: {n_fmt}/{total_fmt} cells |{bar}| {elapsed} elapsed{postfix}",
            )

    def eta(self) -> float:
        """Seconds left: the remaining planned cost at the measured time per unit of cost."""
        if self.done_cost <= 0:
            return float("nan")
        return (time.perf_counter() - self.t0) / self.done_cost * (self.total_cost - self.done_cost)

    def update(self, cell_id: str) -> None:
        self.n += 1
        self.done_cost += self.costs.get(cell_id, 1.0)
        if not self.enabled:
            return
        eta = self.eta()
        if self.bar is not None:
            self.bar.set_postfix_str(f"~{eta:.0f}s left, last {cell_id[:40]}", refresh=False)
            self.bar.update(1)
            return
        now = time.perf_counter()
        if now - self.last >= self.every or self.n == self.total:
            self.last = now
            self.stream.write(
                f"[{self.stage}] {self.n}/{self.total} cells, {now - self.t0:.0f}s elapsed, ~{eta:.0f}s left\n"
            )
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
