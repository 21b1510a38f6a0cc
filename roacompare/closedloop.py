"""The discrete closed loop Phi_K: one RK4 step of xdot = f(x, sat(-K x)), input held.

Also the validation of gains and states shared by the whole package, so every entry
point rejects a malformed gain with the same message.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .systems import ControlSystem

__all__ = ["ClosedLoop", "as_gain", "as_gains", "as_states", "rk4_step", "rk4_held", "STABILITY_MARGIN"]

#: ``A_cl`` counts as Schur stable when its spectral radius is below ``1 - STABILITY_MARGIN``.
#: Closer to the unit circle the LQR cost (the stage cost times about 1 / (1 - rho^2)) is
#: beyond a float64 Lyapunov solve (at rho = 1 - 1e-16 on pendulum_a it returned a negative
#: definite P, J = -2.5e17, which a synthesis would have taken for the best gain), and the
#: origin's basin is too slow to estimate: such a gain is unstable for every estimate.
STABILITY_MARGIN = 1e-9


def as_gain(system: ControlSystem, K) -> np.ndarray:
    """Validate one gain for ``system`` and return it as a float array ``(m, n)``.

    A gain of shape ``(n,)`` is accepted for single-input systems.

    Raises
    ------
    ValueError
        Wrong shape, or NaN / inf entries.
    """
    m, n = system.n_inputs, system.n_states
    try:
        arr = np.array(K, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"gain for {system.name!r} is not numeric: {K!r}") from exc
    if arr.shape == (n,) and m == 1:
        arr = arr.reshape(1, n)
    if arr.shape != (m, n):
        raise ValueError(f"gain for {system.name!r} must have shape ({m}, {n}), got {np.shape(K)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"gain for {system.name!r} has non-finite entries: {arr.tolist()}")
    return arr


def as_gains(system: ControlSystem, Ks) -> np.ndarray:
    """Validate a batch of gains; returns ``(G, m, n)``. Accepts ``(G, n)`` when m = 1."""
    m, n = system.n_inputs, system.n_states
    try:
        arr = np.array(Ks, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"gains for {system.name!r} are not numeric") from exc
    if arr.ndim == 2 and m == 1 and arr.shape[1] == n:
        arr = arr[:, None, :]
    if arr.ndim != 3 or arr.shape[1:] != (m, n):
        raise ValueError(f"gains for {system.name!r} must have shape (G, {m}, {n}), got {np.shape(Ks)}")
    bad = ~np.all(np.isfinite(arr), axis=(1, 2))
    if bad.any():
        raise ValueError(f"gains for {system.name!r} have non-finite entries at indices {np.flatnonzero(bad).tolist()}")
    return arr


def as_states(system: ControlSystem, x) -> np.ndarray:
    """Validate states; returns float ``(N, n)`` (a single ``(n,)`` state becomes ``(1, n)``)."""
    arr = np.array(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != system.n_states:
        raise ValueError(f"states for {system.name!r} must have shape (N, {system.n_states}), got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"states for {system.name!r} contain NaN or inf")
    return arr


def _control(system: ControlSystem, K: np.ndarray, x: np.ndarray) -> np.ndarray:
    if K.ndim == 2:
        u = x @ (-K.T)
    else:  # K (..., m, n) broadcast against x (..., n)
        u = -np.einsum("...ij,...j->...i", K, x)
    return np.clip(u, -system.u_max, system.u_max)


def rk4_held(f, x, u, h: float, substeps: int = 1):
    """``substeps`` RK4 steps of ``xdot = f(x, u)`` covering a total time ``h``, ``u`` held.

    The one integrator of roacompare: the closed loop, the sampling reference, the
    soundness audit (``substeps > 1``) and the polynomial models of the SOS estimator
    (``x`` a numpy object array of Taylor polynomials) all call it.

    A model that defines ``f.hold(u)`` (see :class:`~roacompare.systems.ControlSystem`)
    is called through it: ``g = f.hold(u)`` once, then ``g(x)`` at every stage, so terms
    of the held input alone are computed once per call instead of at each of RK4's four
    stages (the same values: ``g(x)`` must equal ``f(x, u)``).
    """
    dt = h / substeps
    hold = getattr(f, "hold", None)
    g = hold(u) if hold is not None else (lambda z: f(z, u))
    for _ in range(substeps):
        k1 = g(x)
        k2 = g(x + (0.5 * dt) * k1)
        k3 = g(x + (0.5 * dt) * k2)
        k4 = g(x + dt * k3)
        x = x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return x


def rk4_step(
    system: ControlSystem, x: np.ndarray, K: np.ndarray, dt: float | None = None, substeps: int = 1
) -> np.ndarray:
    """One step of length ``dt`` (default ``system.tau``) of the closed loop, input held.

    Parameters
    ----------
    x : array (..., n)
    K : array (m, n), or (..., m, n) broadcasting against x's leading dimensions
        (one gain per row: how a batch of gains is stepped in one call).
    substeps : int
        RK4 sub-steps within the step (the input is still computed once, at the start).

    Returns
    -------
    x_next : array (..., n)
    """
    h = system.tau if dt is None else dt
    return rk4_held(system.f, x, _control(system, K, x), h, substeps)


class ClosedLoop:
    """The discrete closed loop ``x[r+1] = Phi_K(x[r])`` of ``system`` under gain ``K``.

    Parameters
    ----------
    system : ControlSystem
    K : array_like (m, n)
        Feedback gain; ``u = clip(-K x, -u_max, u_max)``.
    substeps : int, optional
        Integrate each step of length tau with this many RK4 sub-steps (input still held
        over tau). 1 is the model; larger values serve the soundness audit.
    """

    def __init__(self, system: ControlSystem, K, *, substeps: int = 1):
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.system = system
        self.K = as_gain(system, K)
        self.K.setflags(write=False)
        self.substeps = int(substeps)

    # The map itself -------------------------------------------------------------
    def step(self, x: np.ndarray) -> np.ndarray:
        """``Phi_K(x)`` for states ``x`` of shape ``(N, n)`` (or any ``(..., n)``)."""
        return rk4_step(self.system, x, self.K, substeps=self.substeps)

    __call__ = step

    @property
    def equilibrium(self) -> str:
        """How the verified mode knows the origin is an equilibrium: the system's
        ``equilibrium`` (``"exact"`` or ``"declared"``), read by
        :func:`roacompare.certify_lyapunov` from a ``step`` bound to this loop."""
        return self.system.equilibrium

    def control(self, x: np.ndarray) -> np.ndarray:
        """Saturated input ``clip(-K x)`` of shape ``(..., m)``."""
        return _control(self.system, self.K, x)

    def simulate(self, x0, steps: int) -> np.ndarray:
        """Trajectories from ``x0`` (N, n) or (n,): returns ``(steps + 1, N, n)``."""
        if int(steps) != steps or steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
        x = as_states(self.system, x0)
        out = np.empty((int(steps) + 1,) + x.shape)
        out[0] = x
        for r in range(int(steps)):
            x = self.step(x)
            out[r + 1] = x
        return out

    # Linear analysis ------------------------------------------------------------
    @property
    def A_cl(self) -> np.ndarray:
        """``A_tau - B_tau K``: the discrete closed loop of the linearization."""
        Ad, Bd = self.system.discretization
        return Ad - Bd @ self.K

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A_cl))))

    @property
    def is_stable(self) -> bool:
        """Schur stability of ``A_cl`` (the origin is locally exponentially stable), with
        the margin :data:`STABILITY_MARGIN`."""
        return self.spectral_radius < 1.0 - STABILITY_MARGIN

    def __repr__(self) -> str:
        return f"ClosedLoop({self.system.name!r}, K={self.K.tolist()})"
