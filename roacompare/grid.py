"""Regular state grids over a system's domain box; ROA sizes are counts of grid points."""

from __future__ import annotations

import numbers
from functools import cached_property

import numpy as np

from .systems import ControlSystem

__all__ = ["StateGrid", "GridSet"]


class StateGrid:
    """N points per axis over the domain box, both ends included.

    Parameters
    ----------
    system : ControlSystem
    points_per_dim : int or sequence of int, optional
        Points per axis (at least 2); default ``system.default_points_per_dim``.

    Attributes
    ----------
    axes : tuple of arrays
        The coordinates along each axis.
    shape : tuple of int
        Points per axis.
    spacing : array (n,)
        ``(hi - lo) / (N - 1)`` per axis.
    points : array (N^n, n)
        All grid points, C order over ``shape`` (last axis fastest).
    boundary : bool array (N^n,)
        Points on a face of the box.
    symmetric : bool
        Point ``N-1-i`` is exactly ``-x_i``.
    """

    def __init__(self, system: ControlSystem, points_per_dim=None):
        n = system.n_states
        if points_per_dim is None:
            points_per_dim = system.default_points_per_dim
        if isinstance(points_per_dim, numbers.Integral) and not isinstance(points_per_dim, bool):
            shape = (int(points_per_dim),) * n
        else:
            try:
                shape = tuple(points_per_dim)
            except TypeError:
                raise ValueError(f"points_per_dim must be an integer or {n} integers, got {points_per_dim!r}") from None
            if len(shape) != n or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in shape):
                raise ValueError(f"points_per_dim must be an integer or {n} integers, got {points_per_dim!r}")
            shape = tuple(int(s) for s in shape)
        if min(shape) < 2:
            raise ValueError(f"a grid needs at least 2 points per axis, got {shape}")
        lo, hi = system.domain
        self.system_name = system.name
        self.lo, self.hi = lo, hi
        self.shape = shape
        self.axes = tuple(_axis(lo[i], hi[i], shape[i]) for i in range(n))
        self.spacing = (hi - lo) / (np.array(shape) - 1)

    @property
    def n_points(self) -> int:
        return int(np.prod(self.shape))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @cached_property
    def points(self) -> np.ndarray:
        mesh = np.meshgrid(*self.axes, indexing="ij")
        pts = np.stack([m.ravel() for m in mesh], axis=-1)
        pts.setflags(write=False)
        return pts

    @cached_property
    def symmetric(self) -> bool:
        """Point ``N-1-i`` is exactly ``-x_i`` (the box is symmetric about the origin)."""
        return bool(np.array_equal(self.points[::-1], -self.points))

    @cached_property
    def boundary(self) -> np.ndarray:
        idx = np.indices(self.shape).reshape(self.ndim, -1)
        last = np.array(self.shape)[:, None] - 1
        mask = np.any((idx == 0) | (idx == last), axis=0)
        mask.setflags(write=False)
        return mask

    @property
    def cell_radius(self) -> float:
        """Largest distance from any state in the box to its nearest grid point."""
        return float(0.5 * np.linalg.norm(self.spacing))

    @cached_property
    def origin_index(self) -> int | None:
        """Index of the grid point at the origin, or None if the origin is not on the grid."""
        hits = np.flatnonzero(np.all(np.abs(self.points) < 1e-12 * (1 + np.abs(self.hi)), axis=1))
        return int(hits[0]) if hits.size else None

    def reshape(self, values: np.ndarray) -> np.ndarray:
        """``(..., N^n)`` values as ``(..., *shape)``."""
        return np.reshape(values, values.shape[:-1] + self.shape)

    def __repr__(self) -> str:
        return f"StateGrid({self.system_name!r}, shape={self.shape})"


def _axis(lo, hi, n):
    """``linspace(lo, hi, n)``, made exactly antisymmetric when ``lo == -hi``.

    linspace's points are not exact mirror images in floating point (``a[n-1-k]`` and
    ``-a[k]`` can differ in the last bit); averaging with the reversed negated axis
    (a sign-symmetric rounding) makes point ``N-1-i`` of the grid exactly ``-x_i``, so
    estimators may rely on the symmetry of odd closed loops bit for bit.
    """
    a = np.linspace(lo, hi, n)
    if lo == -hi:
        a = 0.5 * (a - a[::-1])
    return a


class GridSet:
    """Counting for a set given by its ``inside`` mask over a grid's points (an estimate,
    a reference ROA)."""

    inside: np.ndarray

    @property
    def count(self) -> int:
        """Number of grid points inside."""
        return int(np.count_nonzero(self.inside))

    @property
    def n_points(self) -> int:
        return int(self.inside.size)

    @property
    def fraction(self) -> float:
        """``count / n_points``."""
        return self.count / self.n_points if self.n_points else 0.0
