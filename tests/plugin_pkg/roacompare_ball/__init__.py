"""A third-party plug-in package: an estimator (the largest certified ball in
domain-scaled coordinates) and a system (a damped pendulum with a parameter)."""

import numpy as np

import roacompare as rc
from roacompare.certify import MODES


class BallEstimator(rc.RoaEstimator):
    """V(x) = |x / scale|^2, sized by the shared certifier front end.

    Parameters
    ----------
    certifier : str
        Mode of roacompare.certify_lyapunov.
    """

    name = "ball"
    certified = True
    supports_batch = False
    certifier_modes = MODES

    def __init__(self, *, certifier="grid"):
        self.certifier = certifier

    def _estimate(self, system, loop, grid):
        scale = system.scale

        def V(x):
            return np.sum((np.asarray(x) / scale) ** 2, axis=-1)

        cert = rc.certify_lyapunov(V, loop.step, grid, mode=self.certifier)
        return self.make_estimate(system, loop.K, grid, inside=cert.inside, level=cert.level, lyapunov=V)


def _pendulum(x, u, p):
    return np.stack([x[..., 1], p["g"] * np.sin(x[..., 0]) - 0.5 * x[..., 1] + u[..., 0]], axis=-1)


def damped_pendulum(**params):
    """A plug-in system: ``theta'' = g sin(theta) - 0.5 theta' + u`` (registered as
    ``damped_pendulum`` through the ``roacompare.systems`` entry-point group)."""
    system = rc.ControlSystem(
        "damped_pendulum",
        _pendulum,
        ([-2.0, -4.0], [2.0, 4.0]),
        [6.0],
        params={"g": rc.Param(5.0, "1/s^2", "gravity over length", positive=True)},
        hints={"horizon": 400},
    )
    return system.with_params(**params) if params else system
