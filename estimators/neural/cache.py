"""The ``neural`` estimator's one cache: trained networks by gain.

A :class:`NetworkCache` holds, per system (and hyperparameters) and gain, the trained
network's free parameters, its estimate on each grid it was reported on and, for the most
recent networks, its V on the last grid. It answers exact hits (the cached estimate) and
nearest-neighbour look-ups (the warm start of a nearby gain), least recently used dropped.
It stores whatever it is given and must not import torch.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

__all__ = ["NetworkCache", "WarmStart", "relative_distance"]

#: Cached networks that also keep their V on the last grid (0.5 MB each at 251^2 points).
VALUES_KEPT = 64
#: Pre-trained networks kept per process (see :attr:`NetworkCache.pretrained`).
PRETRAINED = 16


def relative_distance(K, K_ref):
    """``|K - K_ref|_F / |K_ref|_F``: how far a gain is from a cached (or leading) one;
    ``K_ref`` (m, p) gives a float, a stack (M, m, p) an array (M,), by one formula."""
    K_ref = np.asarray(K_ref, float)
    d = np.linalg.norm(K - K_ref, axis=(-2, -1)) / np.maximum(np.linalg.norm(K_ref, axis=(-2, -1)), 1e-12)
    return float(d) if d.ndim == 0 else d


@dataclass(frozen=True)
class WarmStart:
    """The nearest cached network of a gain.

    Attributes
    ----------
    weights : list of array
        Its free parameters.
    distance : float
        :func:`relative_distance` of the gain to the cached one.
    values : array (N,) or None
        Its V on the grid asked about, when kept, as its training evaluated it (in the
        training dtype).
    exact_values : array (N,) or None
        The same network's float64 V there (its certificate's), when kept.
    """

    weights: list
    distance: float
    values: np.ndarray | None
    exact_values: np.ndarray | None = None


@dataclass
class _Entry:
    K: np.ndarray
    weights: list
    estimates: dict = field(default_factory=dict)  # grid shape -> RoaEstimate
    values: tuple | None = None  # (grid shape, V on that grid, float64 V there)


class NetworkCache:
    """Trained networks keyed by (system key, gain), at most ``size`` of them.

    Parameters
    ----------
    size : int
        Networks kept; 0 keeps none.
    """

    def __init__(self, size: int):
        self.size = int(size)
        self._entries: OrderedDict = OrderedDict()  # (system key, K bytes) -> _Entry
        self._pretrained = _PRETRAINED

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def pretrained(self):
        """The trainer's store of gain-independent pre-trained networks, or None when
        the cache keeps nothing. One store for the process (at most ``PRETRAINED``
        entries, oldest dropped): the pre-training is a function of its key (the initial
        safe set's points, the network and its hyperparameters, the seed), so every
        instance with those gets the same network, and a fresh instance's first cold
        estimate need not pre-train again (:meth:`clear` forgets them)."""
        return self._pretrained if self.size > 0 else None

    def clear(self) -> None:
        self._entries.clear()
        self._pretrained.clear()

    def estimate(self, skey, grid_shape, K):
        """The cached estimate of gain K on a grid of this shape, or None."""
        key = (skey, K.tobytes())
        entry = self._entries.get(key)
        if entry is None or grid_shape not in entry.estimates:
            return None
        self._entries.move_to_end(key)
        return entry.estimates[grid_shape]

    def nearest(self, skey, K, grid_shape, radius) -> WarmStart | None:
        """The network of the nearest cached gain within relative distance ``radius``."""
        entries = [e for (sk, _), e in self._entries.items() if sk == skey]
        if not entries:
            return None
        d = relative_distance(K, np.stack([e.K for e in entries]))
        i = int(np.argmin(d))  # the first of equally near ones, in cache order
        best, best_d = entries[i], float(d[i])
        if best_d > radius:
            return None
        values, exact = best.values[1:] if best.values is not None and best.values[0] == grid_shape else (None, None)
        return WarmStart(weights=best.weights, distance=best_d, values=values, exact_values=exact)

    def add(self, skey, K, weights, grid_shape, estimate, values=None, exact_values=None) -> None:
        """Cache gain K's network trained on a grid of this shape, its estimate there and
        its V on that grid, in the training dtype and in float64 (kept for the
        ``VALUES_KEPT`` most recent networks: a warm start from it then skips an
        evaluation or two). The estimates of the gain on other grids stay."""
        if self.size == 0:
            return
        key = (skey, K.tobytes())
        old = self._entries.pop(key, None)
        entry = _Entry(K=K.copy(), weights=weights, estimates=old.estimates if old else {})
        entry.estimates[grid_shape] = estimate
        entry.values = None if values is None else (grid_shape, values, exact_values)
        self._entries[key] = entry
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        for key in list(self._entries)[:-VALUES_KEPT]:
            self._entries[key].values = None


class BoundedDict(OrderedDict):
    """A dict that keeps its ``limit`` most recently stored entries."""

    def __init__(self, limit: int = 16):
        super().__init__()
        self.limit = int(limit)

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        while len(self) > self.limit:
            self.popitem(last=False)


_PRETRAINED = BoundedDict(PRETRAINED)
