"""The ``neural`` estimator class: hyperparameters, the cache and the estimator contract.

This module knows the estimator contract, the public roacompare API and its own package's
config and cache; it must not import torch at import time (the registry lists and
constructs estimators without it): the network and the trainer are imported when an
estimate is made.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence

import numpy as np

from roacompare.plugin import MODES, ModeHandoff, RoaEstimator, Status, certify_lyapunov

from .cache import NetworkCache, relative_distance
from .config import NeuralConfig

__all__ = ["NeuralEstimator"]


class NeuralEstimator(RoaEstimator):
    """Lyapunov neural network V(x) = phi(x)^T phi(x), grown towards the ROA.

    The estimate is ``{x : V(x) < c}``, c the shared certifier's level
    (:func:`roacompare.certify_lyapunov`) of the trained V on the true closed loop:
    training only proposes V. ``contains(x)`` evaluates the network at any state.

    Parameters
    ----------
    layers : tuple of int
        Widths of phi's layers (no biases), non-decreasing, the first at least the state
        dimension.
    activation : {"tanh", "leaky_relu"}
        Activation of every layer; tanh, odd, makes V even.
    eps : float
        The ``eps I`` of each layer's weight, and the ``eps`` of the decrease loss.
    dtype : {"float64", "float32"}
        Training dtype of a cold start; the kept iterate is certified in float64 either
        way (``proxy_count``: the float32 count that ranked it). "float32" is faster on
        the CPU but another training trajectory; "float64" is the reference's.
    initial_radius : float
        Radius of the initial safe set in the scaled coordinates ``z = x / system.scale``.
    pretrain_target : {"reference", "lqr"}
        What pre-training fits (see Notes): the reference code's ``0.1 |z|^2``, or the
        gain's normalized LQR-cost quadratic.
    pretrain_steps, pretrain_lr, pretrain_batch : int, float, int
        Pre-training SGD: steps (0 skips it), learning rate, batch size.
    outer_iters, inner_steps : int
        ROA-growth iterations, and SGD steps per iteration.
    lr, batch_size : float, int
        SGD of the growth phase; batches drawn with replacement.
    level_multiplier : float
        alpha > 1: the gap states lie between c_k and alpha c_k.
    horizon : int or None
        Steps the gap states are simulated; None: the system's ``neural_horizon`` hint
        (:data:`roacompare.systems.HINTS`: 100, the reference's, unless a system says otherwise).
    decrease_weight : float
        The Lagrange multiplier lambda of the decrease loss.
    classifier_level : float or "current"
        Level c of the hinge classifier: a constant (the reference code's 1.0, which made
        the paper's figures) or the current level c_k (the paper's algorithm).
    boundary_outside : bool
        Label the grid points on the domain boundary "outside" in the classifier: the
        certifier never lets them in, and without the label training stalls once the set
        reaches the boundary. False is the reference.
    certifier : {"grid", "lipschitz", "clipped", "verified"}
        Mode of :func:`roacompare.certify_lyapunov` for every iterate; "verified" (tanh
        only) ranks them in grid mode and proves the kept network (see Notes).
    keep : {"best", "last"}
        Report the iterate with the largest certified set (as sound: each is certified)
        or the last one (the reference).
    warm_start : bool
        Start a gain from the network of the nearest cached gain within ``warm_radius``.
    warm_radius : float
        Largest relative distance ``|K - K'|_F / |K'|_F`` for a warm start.
    warm_iters : int
        Outer iterations after a warm start (at most).
    warm_patience : int or None
        Stop a warm start after this many consecutive iterates that certify no more grid
        points than its best so far (None: run all ``warm_iters``). The default 1: inside
        a synthesis almost every warm start keeps its start's network.
    warm_dtype : {"float32", "float64"}
        Training dtype after a warm start (see ``dtype``): "float32" makes warm starts, a
        swarm's in-loop cost, faster. Cold estimates depend on neither this nor
        ``warm_patience``.
    cache_size : int
        Trained networks (and estimates) kept per instance, least recently used dropped;
        0 keeps none.
    seed : int
        Seeds the initialization and every random draw: same seed, same network and
        estimate on the CPU.
    device : {"cpu", "cuda", "cuda:N", "auto"}
        Where the network is trained and evaluated ("auto": cuda when available); the
        dynamics and the certifier stay in numpy.
    threads : int, "auto" or None
        CPU threads of an estimate (torch's and the row-parallel numpy work), restored
        afterwards; "auto": the process's share of the CPUs; None keeps torch's setting.
        Results do not depend on it, bit for bit.
    eval_chunk : int
        Grid points per network evaluation call (rounded down to a multiple of 64, at
        least 64, so that a state's V does not depend on the call that computes it).
    verify_budget : int
        ``certifier="verified"``: the most boxes the proof evaluates
        (:func:`roacompare.certify_lyapunov`'s ``budget``) before an unproved box lowers
        the level; on coarse grids (large cells, deep branch and bound) a smaller budget
        trades level for time.

    Notes
    -----
    The Lyapunov neural network of Richards, Berkenkamp & Krause, "The Lyapunov Neural
    Network: Adaptive Stability Certification for Safe Learning of Dynamical Systems",
    CoRL 2018, reimplemented in torch (see :mod:`roacompare.estimators.neural`).

    *Network.* Layer l maps d_in to d_out >= d_in by ``W = [G1^T G1 + eps I ; G2]``, so
    phi has a trivial nullspace and V is positive definite; Xavier-uniform initialization.

    *Pre-training.* "reference": mean absolute error to ``0.1 |z|^2`` on batches drawn
    from the grid points with ``|z| <= initial_radius``; "lqr": mean squared error to
    ``z^T P_z z / max|P_z|`` (P_z the LQR-cost matrix in z) on states drawn uniformly from
    that ball.

    *Growth.* ``outer_iters`` times: c_k is the certified level (at least the largest V on
    the initial safe set); the gap states ``c_k < V <= alpha c_k`` are simulated
    ``horizon`` steps and join the ROA estimate when they end with ``V <= c_k``; then
    ``inner_steps`` SGD steps on the grid points with ``V <= alpha c_k`` and the ROA
    estimate, labelled by membership, minimize the class-balanced hinge loss
    ``w max(-y (c - V), 0)`` plus ``lambda 1[inside] max(dV, 0) / (V + eps)`` (denominator
    not differentiated), dV = V(Phi_K(x)) - V(x). Every iterate is certified.

    *Certificate.* Every iterate's is that of V evaluated point by point (the certifier
    front end's shortcuts for an even V, on half a symmetric grid, are exact). In the
    "verified" mode the kept network's level carries a proof, for every state, that
    ``{V < c}`` lies in the domain and V decreases in it (interval enclosures of V and its
    derivatives over boxes, rounding accounted for); V is not convex, so the set is the
    origin's connected component of ``{V < c}``, and the diagnostics add the proof's
    (``verified``, ``grid_level``, ``grid_count``, ``cells_evaluated``, ``cells_split``,
    ``verify_time``, ``proved_component``, ``other_components``).

    *Deviations from the reference*, for comparability: the set is the shared certifier's
    (contained in the domain; ``certifier="clipped"`` is the reference's); the input is
    scaled by ``system.scale`` (the identity on pendulum_a); ``keep="best"``; successors
    come from the numpy closed loop; warm starts train in float32; certificates are
    float64.

    *Caches.* ``estimate_batch`` trains all gains at once. The instance caches trained
    networks by gain: an exact hit returns the cached estimate, and with ``warm_start`` a
    nearby gain starts from the cached network without pre-training (what makes the
    estimator usable inside a particle swarm); a batch gives what its gains give one
    after another. The process also keeps the gain-independent pre-trained networks and
    single cold trainings (shared by the grid and verified modes), which never change a
    result. Warm starts make estimates depend on what the instance estimated before:
    ``warm_start=False`` or :meth:`clear_cache` gives history-free estimates.
    """

    name = "neural"
    certified = True
    required_modules = ("torch",)
    supports_batch = True
    supports_device = True
    stochastic = True
    certifier_modes = MODES

    def __init__(
        self,
        *,
        layers: Sequence[int] = (64, 64, 64),
        activation: str = "tanh",
        eps: float = 1e-8,
        dtype: str = "float64",
        initial_radius: float = 0.1,
        pretrain_target: str = "reference",
        pretrain_steps: int = 300,
        pretrain_lr: float = 0.1,
        pretrain_batch: int = 1000,
        outer_iters: int = 20,
        inner_steps: int = 10,
        lr: float = 5e-3,
        batch_size: int = 1000,
        level_multiplier: float = 1.3,
        horizon: int | None = None,
        decrease_weight: float = 1000.0,
        classifier_level: float | str = 1.0,
        boundary_outside: bool = False,
        certifier: str = "grid",
        keep: str = "best",
        warm_start: bool = True,
        warm_radius: float = 0.25,
        warm_iters: int = 3,
        warm_patience: int | None = 1,
        warm_dtype: str = "float32",
        cache_size: int = 256,
        seed: int = 0,
        device: str = "cpu",
        threads: int | str | None = "auto",
        eval_chunk: int = 32768,
        verify_budget: int = 400_000,
    ):
        params = dict(locals())  # exactly the keyword arguments: nothing else is bound yet
        del params["self"]
        NeuralConfig(**params)  # validates (ValueError naming the hyperparameter)
        if certifier == "verified" and activation != "tanh":
            raise ValueError(
                f"certifier='verified' needs activation='tanh': the proof encloses the Hessian "
                f"of V over boxes, and {activation!r} has kinks (no Hessian); use "
                f"certifier='grid' or 'lipschitz' with it"
            )
        self._store_params(params)
        self._cache = NetworkCache(cache_size)

    # -- cache --------------------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget every cached estimate and network (the next estimates start cold), and
        the process-wide stores of cold trainings and pre-trained networks (which never
        change a result: they only save repeating a training, so a timing of cold
        estimates that should include them clears them first)."""
        self._cache.clear()
        _COLD.clear()

    def __getstate__(self):
        # Ship the hyperparameters only: cached estimates hold closures, and a worker
        # process starts with its own cache.
        return {**self.__dict__, "_cache": NetworkCache(self.cache_size)}

    def _nearest(self, skey, K, grid_shape):
        return self._cache.nearest(skey, K, grid_shape, self.warm_radius) if self.warm_start else None

    # -- estimator contract -------------------------------------------------------------
    def _estimate(self, system, loop, grid):
        return self._estimate_batch(system, [loop], grid)[0]

    def _estimate_batch(self, system, loops, grid):
        from .network import cpu_threads, each_on_a_thread, resolve_device, worker_threads
        from .trainer import Trainer, grid_rows

        config = NeuralConfig(**self.get_params())
        skey = (system.key(), json.dumps(self.get_params(), sort_keys=True, default=str))
        out: list = [None] * len(loops)
        cold, warm = [], []
        for i, loop in enumerate(loops):
            hit = self._cache.estimate(skey, grid.shape, loop.K)
            if hit is not None:
                out[i] = dataclasses.replace(hit, wall_time=0.0, diagnostics={**hit.diagnostics, "cached": True})
                continue
            near = self._nearest(skey, loop.K, grid.shape)
            if near is None:
                cold.append(i)
            else:
                warm.append((i, near))
        cold, followers = self._leaders(loops, cold)
        device = resolve_device(self.device)

        warm_config = dataclasses.replace(config, dtype=config.warm_dtype)

        def cold_key(idx):
            # The trainer ranks iterates in grid mode for "verified" too, so a single cold
            # training is handed between the two modes (rc.ModeHandoff; the comparison's
            # verified scorer after the grid-mode one on the same gain).
            if len(idx) != 1 or device.type != "cpu":
                return None
            return ModeHandoff.key(
                self, system, loops[idx[0]].K, grid, ignore=("certifier", "verify_budget", "cache_size")
            ) + (str(device),)

        def in_parts(idx, run):
            # The gains of a batch are independent (a batch trains each as alone): on
            # the CPU, where V on the grid would be split between the threads, each thread
            # trains a contiguous part of them alone, torch on one thread (no handoffs
            # between the threads inside a step, and one part's serial Python overlaps
            # the other's numerical work); one gain is trained on this thread, its V on
            # the grid split, torch on one thread too; ``run(positions)`` trains a part.
            if device.type != "cpu":
                return run(np.arange(len(idx)))
            k = min(worker_threads(), len(idx))
            parts = [np.arange(len(idx))[i * len(idx) // k : (i + 1) * len(idx) // k] for i in range(k)]
            return [r for part in each_on_a_thread(run, parts, grid_rows(grid, config)) for r in part]

        def train(idx, starts=None):
            if starts is None:
                key = cold_key(idx)
                res = _COLD.get(key, self.certifier) if key is not None else None
                if res is None:

                    def cold(at):
                        # (parts that find no pre-trained network in the store each
                        # compute the same one, at the same time)
                        return Trainer(
                            config, system, [loops[idx[j]] for j in at], grid, device, pretrained=self._cache.pretrained
                        ).run()

                    res = in_parts(idx, cold)
                    if key is not None:
                        _COLD.put(key, self.certifier, res)
            else:
                # A cached V on the grid is the warm start's first iterate only when the
                # network is the same: cached weights of the warm training dtype.
                same = [s.weights[0].dtype == np.dtype(warm_config.dtype) for s in starts]

                def warm(at):
                    return Trainer(warm_config, system, [loops[idx[j]] for j in at], grid, device).run(
                        [starts[j].weights for j in at],
                        [starts[j].values if same[j] else None for j in at],
                        [starts[j].exact_values if same[j] else None for j in at],
                    )

                res = in_parts(idx, warm)
            for j, (i, r) in enumerate(zip(idx, res)):
                extra = {} if starts is None else {"warm_distance": starts[j].distance}
                out[i] = self._finish(system, loops[i], grid, skey, config, r, extra)

        with cpu_threads(self.threads):
            # Cold and warm gains are trained as separate batches (stacking does not
            # change a network's training), so a batch gives what estimating its gains one
            # after another gives, leaders first.
            if cold:
                train(cold)
            late = []
            for i in followers:
                near = self._nearest(skey, loops[i].K, grid.shape)
                if near is None:  # its leader failed or left the cache
                    late.append(i)
                else:
                    warm.append((i, near))
            if late:
                train(late)
            if warm:
                train([i for i, _ in warm], [near for _, near in warm])
        return out

    def _leaders(self, loops, cold):
        """Split the gains without a cached neighbour into leaders (trained cold) and
        followers (warm-started from the leaders' networks once those are cached).

        Greedy in batch order: a gain is a leader when it is farther than
        ``warm_radius`` from every earlier leader. Without warm starts (or a cache) every
        gain is a leader.
        """
        if not (self.warm_start and self.cache_size > 0) or len(cold) < 2:
            return cold, []
        leaders, followers = [], []
        for i in cold:
            if any(relative_distance(loops[i].K, loops[j].K) <= self.warm_radius for j in leaders):
                followers.append(i)
            else:
                leaders.append(i)
        return leaders, followers

    def _finish(self, system, loop, grid, skey, config, r, extra):
        from .network import lyapunov_function

        diagnostics = {**r.diagnostics, **extra}
        if r.failed:
            return self.make_estimate(
                system,
                loop.K,
                grid,
                inside=np.zeros(grid.n_points, bool),
                status=Status.FAILED,
                message=r.failed,
                diagnostics=diagnostics,
            )
        V = lyapunov_function(r.kernels, config, system.scale)
        if self.certifier == "verified":
            est = self._verified(system, loop, grid, config, r, V, diagnostics)
        else:
            est = self.make_estimate(
                system, loop.K, grid, inside=r.inside, level=r.level, lyapunov=V, diagnostics=diagnostics
            )
        self._cache.add(skey, loop.K, r.weights, grid.shape, est, r.values, r.exact_values)
        return est

    def _verified(self, system, loop, grid, config, r, V, diagnostics):
        """The verified estimate of the kept network: its level proved for every state
        by :func:`roacompare.certify_lyapunov` (mode "verified", V's enclosures from
        :class:`~roacompare.estimators.neural.network.NetworkFunction`) on the true closed
        loop. V is not convex, so the proved set is the connected component of
        ``{V < c}`` holding the origin: ``cert.inside`` on the grid and ``cert.membership``
        for arbitrary states."""
        from .network import EVEN

        cert = certify_lyapunov(
            V,
            loop.step,
            grid,
            mode="verified",
            even=config.activation in EVEN,
            values=r.exact_values,
            budget=config.verify_budget,
        )
        below = int(np.count_nonzero(cert.values < cert.level))
        count = int(cert.inside.sum())
        diagnostics = {
            **diagnostics,
            **cert.diagnostics(),
            "grid_count": int(np.count_nonzero(r.inside)),
            "proved_component": count,
            "other_components": below - count,
        }
        return self.make_estimate(
            system,
            loop.K,
            grid,
            inside=cert.inside,
            level=float(cert.level),
            lyapunov=V,
            membership=getattr(cert, "membership", None),
            diagnostics=diagnostics,
        )


#: Single cold trainings of this process, handed between the grid and verified modes
#: (see ``cold_key`` in ``_estimate_batch``).
_COLD = ModeHandoff()
