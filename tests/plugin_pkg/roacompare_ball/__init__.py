"""A third-party estimator: the largest certified ball in domain-scaled coordinates."""

import numpy as np

import roacompare as rc


class BallEstimator(rc.RoaEstimator):
    """V(x) = |x / scale|^2, sized by the shared certifier.

    Parameters
    ----------
    certifier : str
        Mode of roacompare.certify.
    """

    name = "ball"
    certified = True
    supports_batch = False

    def __init__(self, *, certifier="grid"):
        self.certifier = certifier

    def _estimate(self, system, loop, grid):
        scale = system.scale

        def V(x):
            return np.sum((np.asarray(x) / scale) ** 2, axis=-1)

        X = grid.points
        cert = rc.certify(V(X), V(loop.step(X)), grid, mode=self.certifier)
        return self.make_estimate(system, loop.K, grid, inside=cert.inside, level=cert.level, lyapunov=V)
