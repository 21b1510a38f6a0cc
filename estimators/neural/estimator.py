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

    **Network** (as the reference): phi has ``len(layers)`` layers without biases; layer
    l maps d_in to d_out >= d_in with weight ``W = [G1^T G1 + eps I ; G2]`` (G1 of shape
    ``ceil((d_in + 1) / 2) x d_in``, G2 of shape ``(d_out - d_in) x d_in`` only when the
    layer widens), so W has full column rank, phi has a trivial nullspace and V is
    positive definite. Xavier-uniform initialization. phi acts on the domain-scaled state
    ``x / system.scale``: the identity on ``pendulum_a`` (the reference's normalized
    coordinates), the same normalization for the benchmarks in physical units.

    **Pre-training** (``pretrain_target="reference"``, as the reference code): V is fitted
    by mean absolute error, plain SGD, to ``0.1 |z|^2`` in the network's input
    coordinates ``z = x / scale``, on batches drawn with replacement from the grid points
    of the initial safe set ``|z| <= initial_radius``. ``pretrain_target="lqr"`` (this
    project's earlier default) fits the quadratic ``z^T P_z z / max|P_z|`` instead, P_z
    the LQR-cost matrix P(K) in scaled coordinates normalized as the reference normalizes
    its LQR P, by mean squared error on states drawn uniformly from the continuous ball
    (the network then does not depend on the grid).

    **ROA growth**: ``outer_iters`` times: c_k is the current certified level (but at
    least the largest V over the grid points of the initial safe set, which the
    reference always counts as safe); the gap states ``c_k < V <= level_multiplier c_k``
    are simulated ``horizon`` steps on the closed loop and join the ROA estimate when
    they end with ``V <= c_k``; the training set is the grid points with
    ``V <= level_multiplier c_k`` plus the ROA estimate, labelled by membership; then
    ``inner_steps`` SGD steps on batches drawn with replacement minimize the
    class-balanced hinge loss ``w max(-y (c - V(x)), 0)`` plus
    ``decrease_weight * 1[inside] max(dV, 0) / (V + eps)`` (denominator not
    differentiated), dV = V(Phi_K(x)) - V(x); then the certified level is recomputed with
    :func:`roacompare.certify_lyapunov` on the whole grid and its set joins the ROA estimate.

    The classifier level c: the paper's algorithm places the decision boundary at the
    current level c_k, but the reference code feeds the constant 1.0 (``safe_level``),
    and the paper's figures were produced with that code: ``classifier_level=1.0`` is
    the faithful default, ``classifier_level="current"`` uses c_k.

    **Certificate**: the estimate is ``{x : V(x) < c}`` with c the shared certifier's
    level of the trained V on the true closed loop (``certifier`` mode; in the
    ``"lipschitz"`` mode with the autograd gradients of V at the grid points; in the
    ``"verified"`` mode a proof for every state, of the kept network only, and the set is
    the origin's connected component of ``{V < c}``). ``contains(x)`` evaluates the
    network at arbitrary states.

    **Speed**: ``estimate_batch`` trains the networks of all gains at once (stacked
    weights, batched matmul). The reference pre-training does not depend on the gain:
    the instance keeps its pre-trained network per grid (cleared with the cache), and a
    later cold start on that grid begins from it, exactly as if it had pre-trained itself
    (parameters and random stream are those it would have computed). Every trained network is
    cached by gain: an exact hit
    returns the cached estimate, and with ``warm_start`` a gain within ``warm_radius``
    (relative Frobenius distance) of a cached one starts from that network, skips
    pre-training and runs up to ``warm_iters`` outer iterations (stopping after
    ``warm_patience`` that do not enlarge its set), trained in ``warm_dtype``
    (float32 by default; the kept iterate certified in float64, with the cached network's
    float64 V on the grid when the kept iterate is the start's network, as in most warm
    starts of a synthesis), which is what makes the
    estimator usable inside a particle swarm (each particle restarts from its previous
    iterate). Within one batch, gains without a cached neighbour are split greedily (in
    batch order) into leaders, each farther than ``warm_radius`` from every earlier
    leader, trained cold together, and followers, then warm-started from the nearest
    leader: a batch gives exactly what estimating the leaders and then the followers one
    at a time gives. Estimates then depend on what this instance estimated before; use
    ``warm_start=False`` (or :meth:`clear_cache`) for history-free estimates.
    Every iterate is certified by :func:`roacompare.certify_lyapunov` with V declared
    even for the odd tanh: on a grid symmetric about the origin (every built-in
    benchmark) V is evaluated on half the grid and mirrored, and so is V(Phi_K(x)) when
    the closed loop is odd (checked bit for bit); successors are evaluated in increasing
    V only up to the first point that fails to decrease (the grid level cannot depend on
    the others), and the points whose decisions lie within 1e-9 of a threshold are
    re-evaluated directly: the certificate is that of V evaluated point by point.

    **Deviations from the reference**, each for comparability or grid independence:
    the reported set is the shared certifier's (sublevel set contained in the domain;
    the reference's uncontained set is ``certifier="clipped"``); the input is scaled by
    ``system.scale`` (the identity on pendulum_a); ``keep="best"`` reports the best
    certified iterate instead of the last; the one-step successors Phi_K(x) come from the
    numpy closed loop (the reference built them in its TensorFlow graph); warm starts
    train in float32 (``warm_dtype``; a cold estimate does not depend on it) and every
    certificate is float64.

    Parameters
    ----------
    layers : tuple of int
        Widths of phi's layers, non-decreasing and at least the state dimension.
    activation : {"tanh", "leaky_relu"}
    eps : float
        The ``eps I`` of each layer's weight, and the ``eps`` of the decrease loss.
    dtype : {"float64", "float32"}
        The training dtype of a cold start: pre-training, SGD and the per-iterate level
        that drives the growth and ranks the iterates. The certificate is float64 either
        way: with "float32" the kept iterate's layer weights are recomputed in float64
        from its free parameters and certified again in float64 (the reported level,
        set, ``V`` and ``limited_by`` are that network's; ``proxy_count`` in the
        diagnostics is the float32 count that ranked it), so only the training differs.
        "float32" is faster on CPU (a cold estimate of pendulum_a at 251 points 0.72x
        the float64 time on a 2-core AVX2 machine), but it is another training
        trajectory: at K_LQR its median fraction over five seeds is within the seeds'
        spread of float64's, higher on one benchmark and lower on three
        (``benchmarks/bench_neural.py --only-sizes --seeds 0,1,2,3,4``), so "float64",
        the reference, is the default.
    initial_radius : float
        Radius of the initial safe set in domain-scaled coordinates.
    pretrain_target : {"reference", "lqr"}
        What pre-training fits (see **Pre-training**): the reference code's ``0.1 |z|^2``
        on the grid points of the initial safe set, or the gain's LQR-cost quadratic.
    pretrain_steps, pretrain_lr, pretrain_batch : int, float, int
        Pre-training SGD (0 steps skips it).
    outer_iters, inner_steps : int
        ROA growth iterations, and SGD steps per iteration.
    lr, batch_size : float, int
        SGD of the growth phase; batches drawn with replacement.
    level_multiplier : float
        alpha > 1: the gap states lie between c_k and alpha c_k.
    horizon : int or None
        Steps of tau the gap states are simulated; None (the default) takes the system's
        ``neural_horizon`` hint (:data:`roacompare.systems.HINTS`: the reference's 100
        steps, 1 s, unless the system says otherwise; aircraft_pitch, whose closed loop
        is slow, says 1000).
    decrease_weight : float
        The Lagrange multiplier lambda of the decrease loss.
    classifier_level : float or "current"
        Level c of the hinge classifier: a constant (reference: 1.0) or c_k.
    boundary_outside : bool
        Label the grid points on the domain boundary "outside" in the classifier. The
        shared certifier's containment condition (c <= min V on the boundary) never
        lets them in, but the reference (whose safe set was not contained in the domain)
        is blind to it: once the set is limited by the boundary and every gap state
        converges, its loss is zero and training stalls. False is the reference.
    certifier : {"grid", "lipschitz", "clipped", "verified"}
        Mode of :func:`roacompare.certify_lyapunov`, used in every outer iteration.
        ``"verified"`` (activation "tanh" only) trains and ranks the iterates in grid
        mode and then proves the kept network alone: its reported level c carries a
        proof, valid for every state, that ``{V < c}`` lies in the domain and that V
        decreases along the true closed loop in it (rigorous interval enclosures of V,
        grad V and the Hessian of V over boxes from
        :class:`~roacompare.estimators.neural.network.NetworkFunction`: forward-mode
        centre-radius propagation through the tanh layers, rounding accounted for). V is
        not convex, so the reported set is the connected component of ``{V < c}`` holding
        the origin (``inside`` and ``contains`` are that component's). The diagnostics
        add ``verified``, ``grid_level`` (the grid mode's level of the same V),
        ``cells_evaluated``, ``cells_split``, ``verify_time`` (seconds of the proof),
        ``grid_count`` (the grid mode's count), ``proved_component`` and
        ``other_components`` (grid points below c outside the origin's component), and
        ``limited_by`` is the proof's. A proof takes seconds at 251 points per axis (a
        minute for the 3-state aircraft), once per estimate.
    keep : {"best", "last"}
        Report the iterate with the largest certified set (every iterate is certified by
        the same certifier, so this is as sound) or the last one (the reference).
    warm_start : bool
        Start from the network of the nearest cached gain within ``warm_radius``.
    warm_radius : float
        Largest ``|K - K'|_F / |K'|_F`` for a warm start.
    warm_iters : int
        Outer iterations after a warm start (at most).
    warm_patience : int or None
        A warm start stops growing after this many consecutive iterates that certify no
        more grid points than its best one so far (None: all ``warm_iters``). The default
        1 stops after the first iterate that does not enlarge the set: inside a synthesis
        almost every warm start keeps its start's network (98 % of the warm estimates of
        a 41-point K_O synthesis on pendulum_a keep iterate 0, and 14 of 2068 gained from
        a second or third iterate after a first that did not), so the iterates after a
        non-improving one are mostly spent. Cold starts (every fraction at a fixed gain)
        do not depend on it.
    warm_dtype : {"float32", "float64"}
        The training dtype after a warm start (see ``dtype``; certified in float64 either
        way). Warm starts are the in-loop cost of a particle swarm, and a cold estimate
        (every fraction at a fixed gain) does not depend on it: "float32" (the default)
        makes them about 2.5x faster; "float64" trains them as the cold start does.
    cache_size : int
        Trained networks (and estimates) kept per instance, least recently used dropped.
    seed : int
        Seeds the initialization and every random draw; same seed, same network and same
        estimate on CPU.
    device : {"cpu", "cuda", "cuda:N", "auto"}
        Where the network is trained and evaluated ("auto": cuda when available). The
        dynamics and the certifier stay in numpy.
    threads : int, "auto" or None
        CPU threads of an estimate (restored afterwards): torch's, and the threads that
        share V on the grid and the gap rollouts by rows (on grids large enough to split,
        a batch's gains instead, in contiguous parts, each trained on one thread, and a
        single gain's rows with torch on one thread); numpy's BLAS gets one thread
        meanwhile when there are several (``network.cpu_threads``). "auto" (the default):
        the process's share of the CPUs, read from numpy's BLAS threads (every CPU in a
        plain process, ``cpu_count // jobs`` in a runner's worker, so parallel runners do
        not oversubscribe); None keeps torch's setting and evaluates on one thread.
        Results do not depend on it (bit for bit: matrix products split their outputs
        between threads, not their sums, and rows are evaluated independently).
    eval_chunk : int
        Grid points per network evaluation call (rounded down to a multiple of 64, at
        least 64: calls start at multiples of 64 rows, so that a state's V does not depend
        on the call that computes it).
    verify_budget : int
        ``certifier="verified"``: the most boxes whose decrease bound the proof evaluates
        (:func:`roacompare.certify_lyapunov`'s ``budget``) before an unproved box lowers
        the level. A box of the network costs about a millisecond for 3 states; on coarse
        grids (large cells, deep branch and bound) a smaller budget trades level for time.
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
