"""``neural``: the Lyapunov neural network of Richards, Berkenkamp & Krause (CoRL 2018).

A reimplementation in torch of the ROA estimator of "The Lyapunov Neural Network:
Adaptive Stability Certification for Safe Learning of Dynamical Systems", whose reference
code (safe_learning's ``lyapunov_function_learning`` example, TensorFlow 1) is no longer
installable. The network is trained on the true (numpy) closed loop, and the reported set
is always the shared certifier's level set of the trained V: training only proposes V.

This module knows the estimator contract and the public roacompare API, nothing of
synthesis or experiments.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch

from roacompare import EstimationError, RoaEstimator, Status, certify, cost_matrix, rk4_step
from roacompare.certify import MODES, ROUNDING

__all__ = ["NeuralEstimator"]

#: Cached networks that also keep their V on the last grid (0.5 MB each at 251^2 points).
_VALUES_KEPT = 64
_ACTIVATIONS = {"tanh": torch.tanh, "leaky_relu": torch.nn.functional.leaky_relu}
_DTYPES = {"float64": torch.float64, "float32": torch.float32}


class NeuralEstimator(RoaEstimator):
    """Lyapunov neural network V(x) = phi(x)^T phi(x), grown towards the ROA.

    **Network** (as the reference): phi has ``len(layers)`` layers without biases; layer
    l maps d_in to d_out >= d_in with weight ``W = [G1^T G1 + eps I ; G2]`` (G1 of shape
    ``ceil((d_in + 1) / 2) x d_in``, G2 of shape ``(d_out - d_in) x d_in`` only when the
    layer widens), so W has full column rank, phi has a trivial nullspace and V is
    positive definite. Xavier-uniform initialization. phi acts on the domain-scaled state
    ``x / system.scale``: the identity on ``pendulum_a`` (the reference's normalized
    coordinates), the same normalization for the benchmarks in physical units.

    **Pre-training**: V is fitted (mean squared error, plain SGD) to the quadratic
    ``z^T P_z z / max|P_z|``, P_z the LQR-cost matrix P(K) in scaled coordinates
    normalized as the reference normalizes its LQR P, on states drawn uniformly from the
    initial safe set, the ball ``|x / scale| <= initial_radius``.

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
    :func:`roacompare.certify` on the whole grid and its set joins the ROA estimate.

    The classifier level c: the paper's algorithm places the decision boundary at the
    current level c_k, but the reference code feeds the constant 1.0 (``safe_level``),
    and the paper's figures were produced with that code: ``classifier_level=1.0`` is
    the faithful default, ``classifier_level="current"`` uses c_k.

    **Certificate**: the estimate is ``{x : V(x) < c}`` with c the shared certifier's
    level of the trained V on the true closed loop (``certifier`` mode; in the
    ``"lipschitz"`` mode with the autograd gradients of V at the grid points).
    ``contains(x)`` evaluates the network at arbitrary states.

    **Speed**: ``estimate_batch`` trains the networks of all gains at once (stacked
    weights, batched matmul). Every trained network is cached by gain: an exact hit
    returns the cached estimate, and with ``warm_start`` a gain within ``warm_radius``
    (relative Frobenius distance) of a cached one starts from that network, skips
    pre-training and runs ``warm_iters`` outer iterations, which is what makes the
    estimator usable inside a particle swarm (each particle restarts from its previous
    iterate). Within one batch, gains without a cached neighbour are split greedily (in
    batch order) into leaders, each farther than ``warm_radius`` from every earlier
    leader, trained cold together, and followers, then warm-started from the nearest
    leader: a batch gives exactly what estimating the leaders and then the followers one
    at a time gives. Estimates then depend on what this instance estimated before; use
    ``warm_start=False`` (or :meth:`clear_cache`) for history-free estimates.
    On a grid symmetric about the origin (every built-in benchmark) V, which is even
    for the odd tanh, is evaluated on half the grid during growth and mirrored, and so
    is V(Phi_K(x)) when the closed loop is odd (checked bit for bit); successors are
    evaluated in increasing V only up to the first point that fails to decrease (the
    grid level cannot depend on the others). Mirrored values differ from direct ones by
    rounding only, so the reported certificate re-evaluates directly the points whose
    decisions lie within 1e-9 of a threshold and the boundary: it is the certificate of
    the reported V, evaluated point by point.

    **Deviations from the reference**, each for comparability or grid independence:
    the reported set is the shared certifier's (sublevel set contained in the domain;
    the reference's uncontained set is ``certifier="clipped"``); pre-training states
    are drawn from the continuous ball rather than the grid points inside it (the
    network then does not depend on the grid, so cached networks transfer between
    grids; on 251 points per axis the two are indistinguishable); the input is scaled by
    ``system.scale`` (the identity on pendulum_a); ``keep="best"`` reports the best
    certified iterate instead of the last; the one-step successors Phi_K(x) come from the
    numpy closed loop (the reference built them in its TensorFlow graph).

    Parameters
    ----------
    layers : tuple of int
        Widths of phi's layers, non-decreasing and at least the state dimension.
    activation : {"tanh", "leaky_relu"}
    eps : float
        The ``eps I`` of each layer's weight, and the ``eps`` of the decrease loss.
    dtype : {"float64", "float32"}
    initial_radius : float
        Radius of the initial safe set in domain-scaled coordinates.
    pretrain_steps, pretrain_lr, pretrain_batch : int, float, int
        Pre-training SGD (0 steps skips it).
    outer_iters, inner_steps : int
        ROA growth iterations, and SGD steps per iteration.
    lr, batch_size : float, int
        SGD of the growth phase; batches drawn with replacement.
    level_multiplier : float
        alpha > 1: the gap states lie between c_k and alpha c_k.
    horizon : int
        Steps of tau the gap states are simulated. The reference's 100 steps (1 s) suit
        the pendulum; on slower closed loops (aircraft_pitch) the gap states do not
        converge that fast and the set hardly grows: use about 1000 there.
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
    certifier : {"grid", "lipschitz", "clipped"}
        Mode of :func:`roacompare.certify`, used in every outer iteration.
    keep : {"best", "last"}
        Report the iterate with the largest certified set (every iterate is certified by
        the same certifier, so this is as sound) or the last one (the reference).
    warm_start : bool
        Start from the network of the nearest cached gain within ``warm_radius``.
    warm_radius : float
        Largest ``|K - K'|_F / |K'|_F`` for a warm start.
    warm_iters : int
        Outer iterations after a warm start.
    cache_size : int
        Trained networks (and estimates) kept per instance, least recently used dropped.
    seed : int
        Seeds the initialization and every random draw; same seed, same network and same
        estimate on CPU.
    device : {"cpu", "cuda", "cuda:N", "auto"}
        Where the network is trained and evaluated ("auto": cuda when available). The
        dynamics and the certifier stay in numpy.
    threads : int or None
        torch CPU threads during an estimate (restored afterwards); None keeps torch's
        setting. 1 by default: results then do not depend on the machine's core count,
        and parallel runners do not oversubscribe.
    eval_chunk : int
        Grid points per network evaluation call.
    """

    name = "neural"
    certified = True
    required_modules = ("torch",)
    supports_batch = True
    supports_device = True
    stochastic = True

    def __init__(self, *, layers: Sequence[int] = (64, 64, 64), activation: str = "tanh",
                 eps: float = 1e-8, dtype: str = "float64", initial_radius: float = 0.1,
                 pretrain_steps: int = 300, pretrain_lr: float = 0.1, pretrain_batch: int = 1000,
                 outer_iters: int = 20, inner_steps: int = 10, lr: float = 5e-3,
                 batch_size: int = 1000, level_multiplier: float = 1.3, horizon: int = 100,
                 decrease_weight: float = 1000.0, classifier_level: float | str = 1.0,
                 boundary_outside: bool = False, certifier: str = "grid", keep: str = "best",
                 warm_start: bool = True,
                 warm_radius: float = 0.25, warm_iters: int = 3, cache_size: int = 256,
                 seed: int = 0, device: str = "cpu", threads: int | None = 1,
                 eval_chunk: int = 32768):
        try:
            dims = [int(w) for w in layers]
        except (TypeError, ValueError):
            raise ValueError(f"layers must be a sequence of positive integers, got {layers!r}") from None
        if not dims or any(w != v or w < 1 for w, v in zip(dims, layers)) or isinstance(layers, str):
            raise ValueError(f"layers must be a non-empty sequence of positive integers, got {layers!r}")
        if any(b < a for a, b in zip(dims, dims[1:])):
            raise ValueError(f"layers must be non-decreasing (each layer keeps or widens its input, so "
                             f"phi has a trivial nullspace), got {layers!r}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; use one of {sorted(_ACTIVATIONS)}")
        if dtype not in _DTYPES:
            raise ValueError(f"unknown dtype {dtype!r}; use one of {sorted(_DTYPES)}")
        _positive("eps", eps)
        _positive("initial_radius", initial_radius)
        _count("pretrain_steps", pretrain_steps, minimum=0)
        _positive("pretrain_lr", pretrain_lr)
        _count("pretrain_batch", pretrain_batch)
        _count("outer_iters", outer_iters, minimum=0)
        _count("inner_steps", inner_steps, minimum=0)
        _positive("lr", lr)
        _count("batch_size", batch_size)
        _positive("level_multiplier", level_multiplier)
        if not level_multiplier > 1.0:
            raise ValueError(f"level_multiplier must be > 1 (the gap c_k < V <= alpha c_k is empty "
                             f"otherwise), got {level_multiplier!r}")
        _count("horizon", horizon)
        _positive("decrease_weight", decrease_weight, allow_zero=True)
        if not (classifier_level == "current" or _is_real(classifier_level) and classifier_level > 0):
            raise ValueError(f"classifier_level must be a positive number or 'current', got {classifier_level!r}")
        if not isinstance(boundary_outside, (bool, np.bool_)):
            raise ValueError(f"boundary_outside must be a bool, got {boundary_outside!r}")
        if certifier not in MODES:
            raise ValueError(f"unknown certifier mode {certifier!r}; use one of {MODES}")
        if keep not in ("best", "last"):
            raise ValueError(f"keep must be 'best' or 'last', got {keep!r}")
        if not isinstance(warm_start, (bool, np.bool_)):
            raise ValueError(f"warm_start must be a bool, got {warm_start!r}")
        _positive("warm_radius", warm_radius, allow_zero=True)
        _count("warm_iters", warm_iters, minimum=0)
        _count("cache_size", cache_size, minimum=0)
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        _check_device_name(device)
        if threads is not None:
            _count("threads", threads)
        _count("eval_chunk", eval_chunk)
        self.layers = layers
        self.activation = activation
        self.eps = eps
        self.dtype = dtype
        self.initial_radius = initial_radius
        self.pretrain_steps = pretrain_steps
        self.pretrain_lr = pretrain_lr
        self.pretrain_batch = pretrain_batch
        self.outer_iters = outer_iters
        self.inner_steps = inner_steps
        self.lr = lr
        self.batch_size = batch_size
        self.level_multiplier = level_multiplier
        self.horizon = horizon
        self.decrease_weight = decrease_weight
        self.classifier_level = classifier_level
        self.boundary_outside = boundary_outside
        self.certifier = certifier
        self.keep = keep
        self.warm_start = warm_start
        self.warm_radius = warm_radius
        self.warm_iters = warm_iters
        self.cache_size = cache_size
        self.seed = seed
        self.device = device
        self.threads = threads
        self.eval_chunk = eval_chunk
        self._estimates: OrderedDict = OrderedDict()   # (system, grid, K, params) -> RoaEstimate
        self._networks: OrderedDict = OrderedDict()    # (system, params) -> OrderedDict(K bytes -> (K, weights))

    # -- caches -------------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget every cached estimate and network (the next estimates start cold)."""
        self._estimates.clear()
        self._networks.clear()

    def __getstate__(self):
        # Ship the hyperparameters only: cached estimates hold closures, and a worker
        # process starts with its own cache.
        state = dict(self.__dict__)
        state["_estimates"] = OrderedDict()
        state["_networks"] = OrderedDict()
        return state

    def _fingerprint(self) -> str:
        return json.dumps(self.get_params(), sort_keys=True, default=str)

    def _nearest_network(self, skey, K, grid_shape):
        """(weights, distance, V on the grid or None) of the nearest cached network within
        ``warm_radius``, or None."""
        if not self.warm_start:
            return None
        best, best_d = None, math.inf
        for K2, weights, values in self._networks.get(skey, {}).values():
            d = _relative_distance(K, K2)
            if d < best_d:
                V = values[1] if values is not None and values[0] == grid_shape else None
                best, best_d = (weights, d, V), d
        if best is None or best_d > self.warm_radius:
            return None
        return best

    def _remember(self, skey, ekey, K, weights, estimate, values=None):
        """Cache a trained network (and its V on the grid, for the most recent
        ``_VALUES_KEPT`` networks: a warm start from it then skips one evaluation)."""
        if self.cache_size == 0:
            return
        nets = self._networks.setdefault(skey, OrderedDict())
        nets[K.tobytes()] = (K.copy(), weights, values)
        nets.move_to_end(K.tobytes())
        while len(nets) > self.cache_size:
            nets.popitem(last=False)
        for key in list(nets)[:-_VALUES_KEPT]:
            if nets[key][2] is not None:
                nets[key] = nets[key][:2] + (None,)
        self._estimates[ekey] = estimate
        self._estimates.move_to_end(ekey)
        while len(self._estimates) > self.cache_size:
            self._estimates.popitem(last=False)

    # -- estimator contract ---------------------------------------------------------
    def _estimate(self, system, loop, grid):
        return self._estimate_batch(system, [loop], grid)[0]

    def _estimate_batch(self, system, loops, grid):
        fp = self._fingerprint()
        skey = (_system_key(system), fp)
        out: list = [None] * len(loops)
        cold, warm = [], []
        for i, loop in enumerate(loops):
            ekey = (skey, grid.shape, loop.K.tobytes())
            hit = self._estimates.get(ekey)
            if hit is not None:
                self._estimates.move_to_end(ekey)
                out[i] = dataclasses.replace(hit, wall_time=0.0,
                                             diagnostics={**hit.diagnostics, "cached": True})
                continue
            near = self._nearest_network(skey, loop.K, grid.shape)
            if near is None:
                cold.append(i)
            else:
                warm.append((i, near))
        cold, followers = self._leaders(loops, cold)
        device = _resolve_device(self.device)
        old_threads = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(int(self.threads))
        try:
            # Cold and warm gains are trained as separate batches (stacking does not
            # change a network's training), so a batch gives what estimating its gains one
            # after another gives, leaders first.
            if cold:
                res = _Trainer(self, system, [loops[i] for i in cold], grid, device).run(None)
                for i, r in zip(cold, res):
                    out[i] = self._finish(system, loops[i], grid, skey, r)
            if followers:
                late = []
                for i in followers:
                    near = self._nearest_network(skey, loops[i].K, grid.shape)
                    if near is None:  # its leader failed or left the cache
                        late.append(i)
                    else:
                        warm.append((i, near))
                if late:
                    res = _Trainer(self, system, [loops[i] for i in late], grid, device).run(None)
                    for i, r in zip(late, res):
                        out[i] = self._finish(system, loops[i], grid, skey, r)
            if warm:
                starts = [w for _, (w, _, _) in warm]
                known = [v for _, (_, _, v) in warm]
                res = _Trainer(self, system, [loops[i] for i, _ in warm], grid, device).run(starts, known)
                for (i, (_, dist, _)), r in zip(warm, res):
                    r["diagnostics"]["warm_distance"] = float(dist)
                    out[i] = self._finish(system, loops[i], grid, skey, r)
        finally:
            if self.threads is not None:
                torch.set_num_threads(old_threads)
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
            if any(_relative_distance(loops[i].K, loops[j].K) <= self.warm_radius for j in leaders):
                followers.append(i)
            else:
                leaders.append(i)
        return leaders, followers

    def _finish(self, system, loop, grid, skey, r):
        if r["failed"]:
            return self.make_estimate(system, loop.K, grid, inside=np.zeros(grid.n_points, bool),
                                      status=Status.FAILED, message=r["failed"],
                                      diagnostics=r["diagnostics"])
        lyap = _lyapunov_function(r["kernels"], system.scale, self.activation, self.dtype,
                                  self.eval_chunk)
        est = self.make_estimate(system, loop.K, grid, inside=r["inside"], level=r["level"],
                                 lyapunov=lyap, diagnostics=r["diagnostics"])
        values = None if r["values"] is None else (grid.shape, r["values"])
        self._remember(skey, (skey, grid.shape, loop.K.tobytes()), loop.K, r["weights"], est, values)
        return est


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------

class _Trainer:
    """Trains the networks of G closed loops of one system on one grid at once.

    Parameters are stacked along a leading gain axis; every gain's loss is a mean over its
    own batch and the objective is their sum, so one SGD step on the stack is G
    independent SGD steps. Random draws are shared by the gains (the same uniform numbers
    index each gain's own training set), so a gain trains exactly as it would alone.
    """

    def __init__(self, est: NeuralEstimator, system, loops, grid, device):
        self.e = est
        self.system = system
        self.grid = grid
        self.G = len(loops)
        self.Ks = np.stack([lp.K for lp in loops])
        self.device = device
        self.tdtype = _DTYPES[est.dtype]
        self.act = _ACTIVATIONS[est.activation]
        self.n = system.n_states
        self.dims = [self.n] + [int(w) for w in est.layers]
        if self.dims[1] < self.n:
            raise EstimationError(f"the first layer ({self.dims[1]}) is narrower than the state "
                                  f"dimension {self.n}: phi would have a nullspace")
        self.inv_scale = 1.0 / np.asarray(system.scale, float)
        self.X = np.asarray(grid.points, float)
        self.Xn = rk4_step(system, self.X[None], self.Ks[:, None])          # (G, N, n)
        self.rng = np.random.default_rng(est.seed)
        z = np.linalg.norm(self.X * self.inv_scale, axis=1)
        self.init_set = z <= est.initial_radius
        self.end = np.full((self.G,) + self.X.shape, np.nan)               # gap rollouts
        self.have_end = np.zeros((self.G, len(self.X)), bool)
        self.failed = [""] * self.G
        self.fold, self.odd = self._symmetry()

    def _symmetry(self):
        """Mirror map of the grid and which closed loops are odd.

        With an odd activation and no biases phi is odd, so V(-x) = V(x). When the grid
        is symmetric about the origin (C order: point N-1-i is exactly -x_i, as
        :class:`roacompare.StateGrid` makes it for a symmetric box) V is evaluated on one
        half during growth and mirrored (``fold[i]`` = min(i, N-1-i)); when moreover the
        closed loop is odd (Phi_K(-x) = -Phi_K(x), checked bit for bit on the grid's own
        successors) so is V(Phi_K(x)). Returns (fold or None, bool per gain).
        """
        N = len(self.X)
        if self.e.activation != "tanh" or not np.array_equal(self.X[::-1], -self.X):
            return None, np.zeros(self.G, bool)
        i = np.arange(N)
        fold = np.minimum(i, N - 1 - i)
        odd = np.array([np.array_equal(xn[::-1], -xn, equal_nan=True) for xn in self.Xn])
        return fold, odd

    # -- parameters -------------------------------------------------------------
    def _tensor(self, a):
        return torch.as_tensor(np.array(a, dtype=float), dtype=self.tdtype, device=self.device)

    def _init_params(self):
        """Xavier-uniform initial weights, the same for every gain (one seeded draw)."""
        gen = torch.Generator().manual_seed(int(self.e.seed))
        params = []
        for d_in, d_out in zip(self.dims[:-1], self.dims[1:]):
            h = (d_in + 2) // 2  # ceil((d_in + 1) / 2)
            shapes = [(h, d_in)] + ([(d_out - d_in, d_in)] if d_out > d_in else [])
            for shp in shapes:
                bound = math.sqrt(6.0 / (shp[0] + shp[1]))
                w = (torch.rand(shp, generator=gen, dtype=torch.float64) * 2 - 1) * bound
                params.append(w.to(self.tdtype).to(self.device).expand(self.G, *shp).clone())
        return params

    def _params_from(self, starts):
        return [self._tensor(np.stack([w[j] for w in starts])) for j in range(len(starts[0]))]

    def _kernels(self, params):
        """Layer weights W (G, d_out, d_in) from the free parameters."""
        Ws, j = [], 0
        for d_in, d_out in zip(self.dims[:-1], self.dims[1:]):
            A = params[j]
            j += 1
            W = A.transpose(-1, -2) @ A + self.e.eps * torch.eye(d_in, dtype=self.tdtype, device=self.device)
            if d_out > d_in:
                W = torch.cat([W, params[j]], dim=-2)
                j += 1
            Ws.append(W)
        return Ws

    def _forward(self, Ws, x):
        """V at states x (G, B, n) (or (B, n), shared), returns (G, B)."""
        z = x * self._tensor(self.inv_scale)
        for W in Ws:
            z = self.act(z @ W.transpose(-1, -2))
        return (z * z).sum(-1)

    # -- evaluation on many states (one gain at a time, large chunks) -----------------
    def _values(self, Ws, g, x, grad=False):
        """V (and grad V) of gain g's network at numpy states x (M, n)."""
        Wg = [W[g].detach() for W in Ws]
        M = len(x)
        V = np.empty(M)
        G_ = np.empty((M, self.n)) if grad else None
        chunk = int(self.e.eval_chunk)
        inv = self._tensor(self.inv_scale)
        for s in range(0, M, chunk):
            xt = self._tensor(x[s:s + chunk])
            if grad:
                xt.requires_grad_(True)
                with torch.enable_grad():
                    v = _phi_sq(xt * inv, Wg, self.act)
                    (gx,) = torch.autograd.grad(v.sum(), xt)
                G_[s:s + chunk] = gx.detach().cpu().numpy()
            else:
                with torch.no_grad():
                    v = _phi_sq(xt * inv, Wg, self.act)
            V[s:s + chunk] = v.detach().cpu().numpy()
        return (V, G_) if grad else V

    def _certify(self, Ws, known=None):
        """Values on the grid, successors' values and the shared certifier's
        certificate, for every gain.

        On a symmetric grid V is evaluated on one half and mirrored (see
        :meth:`_symmetry`): that is V mathematically, but the network's value at -x can
        differ from its value at x in the last bits; :meth:`_exact` repairs the reported
        certificate. ``known[g]``: gain g's V on the grid, already computed (a warm
        start's cached network), or None.
        """
        mode = self.e.certifier
        N = len(self.X)
        V = np.empty((self.G, N))
        Vn = np.full((self.G, N), np.inf)
        grads = np.empty((self.G, N, self.n)) if mode == "lipschitz" else None
        bnd = self.grid.boundary
        half = None if self.fold is None else (N + 1) // 2  # points 0..half-1
        for g in range(self.G):
            if mode == "lipschitz":
                V[g], grads[g] = self._values(Ws, g, self.X, grad=True)
                Vn[g] = self._values(Ws, g, self.Xn[g])
                continue
            if known is not None and known[g] is not None:
                V[g] = known[g]
            elif half is None:
                V[g] = self._values(Ws, g, self.X)
            else:
                V[g] = self._values(Ws, g, self.X[:half])[self.fold]
            # Only states below the boundary minimum can be certified (containment); the
            # others fail at their own V >= that minimum, which never lowers the level.
            cand = np.flatnonzero(V[g] < V[g, bnd].min()) if mode == "grid" else np.arange(N)
            mirrored = half is not None and self.odd[g]
            if mirrored:
                cand = cand[cand < half]
            self._successors(Ws, g, V[g], Vn[g], cand)
            if mirrored:
                Vn[g] = Vn[g][self.fold]
        bad = ~np.isfinite(V).all(axis=1)
        for g in np.flatnonzero(bad):
            self.failed[g] = self.failed[g] or "the network's V is not finite on the grid (training diverged)"
        V[bad] = 0.0
        Vn[bad] = np.inf
        kw = {}
        if mode == "lipschitz":
            grads[bad] = 0.0
            kw["gradients"] = grads
        with np.errstate(invalid="ignore", over="ignore"):
            cert = certify(V, Vn, self.grid, mode=mode, **kw)
        return V, Vn, cert

    def _exact(self, Ws, V, Vn, level, rtol=1e-9):
        """The certificate of the networks Ws as plain evaluation on every grid point
        would give it, from mirrored values V, Vn (G, N) (changed in place).

        Mirrored and direct values differ only by rounding (relative 1e-15, far below
        ``rtol``), so only the decisions within ``rtol`` of a threshold can differ: the
        points within rtol of the level (inside or not; their successors decide the
        level) and of a zero decrease, and the boundary (the containment level). Those
        are re-evaluated directly, then the shared certifier runs on the result.
        """
        bnd = self.grid.boundary
        for g in range(self.G):
            lev = float(level[g])
            with np.errstate(invalid="ignore"):
                at_level = np.abs(V[g] - lev) <= rtol * abs(lev)
                at_zero = np.isfinite(Vn[g]) & (np.abs(Vn[g] - V[g]) <= rtol * np.abs(V[g]))
            idx = np.flatnonzero(bnd | at_level | at_zero)
            V[g, idx] = self._values(Ws, g, self.X[idx])
            step = idx[np.isfinite(Vn[g, idx]) | at_level[idx]]
            Vn[g, step] = self._values(Ws, g, self.Xn[g][step])
        with np.errstate(invalid="ignore", over="ignore"):
            return certify(V, Vn, self.grid, mode=self.e.certifier)

    def _successors(self, Ws, g, V, Vn, cand):
        """Fill ``Vn[cand]`` = V(Phi_K(x)) lazily, in increasing V: the grid and clipped
        levels are the smallest V of a point that fails to decrease, so once a chunk
        holds a failing point, the later (larger-V) points cannot change the level nor
        be inside; they keep Vn = inf (counted as failing above that level)."""
        order = cand[np.argsort(V[cand], kind="stable")]
        start, size = 0, 4096
        while start < len(order):
            idx = order[start:start + size]
            Vn[idx] = self._values(Ws, g, self.Xn[g][idx])
            with np.errstate(invalid="ignore"):
                if np.any((V[idx] > 0) & ~(Vn[idx] - V[idx] < -ROUNDING * V[idx])):
                    return
            start += size
            size *= 2

    def _rollouts(self, gaps):
        """End states of ``horizon`` closed-loop steps from the grid points ``gaps[g]`` of
        every gain, simulated once (cached) and all gains in one RK4 loop with a gain per
        state (a state's trajectory does not depend on which others share the loop)."""
        todo = [(g, idx[~self.have_end[g, idx]]) for g, idx in enumerate(gaps)]
        todo = [(g, t) for g, t in todo if len(t)]
        if todo:
            x = np.concatenate([self.X[t] for _, t in todo])
            K = np.concatenate([np.broadcast_to(self.Ks[g], (len(t),) + self.Ks[g].shape) for g, t in todo])
            with np.errstate(all="ignore"):
                for _ in range(int(self.e.horizon)):
                    x = rk4_step(self.system, x, K)
            start = 0
            for g, t in todo:
                self.end[g, t] = x[start:start + len(t)]
                self.have_end[g, t] = True
                start += len(t)
        return [self.end[g, idx] for g, idx in enumerate(gaps)]

    # -- phases -------------------------------------------------------------------------
    def _pretrain(self, params):
        e = self.e
        n = self.n
        S = np.diag(1.0 / self.inv_scale)
        targets = []
        for K in self.Ks:
            Pz = S @ cost_matrix(self.system, K) @ S
            targets.append(Pz / np.abs(Pz).max())
        Pz = self._tensor(np.stack(targets))                                      # (G, n, n)
        scale = self._tensor(1.0 / self.inv_scale)
        loss = None
        for _ in range(int(e.pretrain_steps)):
            # Uniform in the ball |z| <= r (z scaled coordinates), shared by the gains.
            d = self.rng.standard_normal((int(e.pretrain_batch), n))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            z = d * (e.initial_radius * self.rng.random((len(d), 1)) ** (1.0 / n))
            zt = self._tensor(z)
            target = torch.einsum("bi,gij,bj->gb", zt, Pz, zt)
            for p in params:
                p.requires_grad_(True)
            V = self._forward(self._kernels(params), zt * scale)
            per_gain = ((V - target) ** 2).mean(dim=1)
            _sgd_step(params, per_gain, e.pretrain_lr)
            loss = per_gain.detach()
        return loss

    def _sgd(self, params, sets, labels, c_train):
        """``inner_steps`` steps of the growth objective; sets[g] indexes the grid."""
        e = self.e
        B = int(e.batch_size)
        sizes = np.array([len(s) for s in sets])
        Xt = self._tensor(self.X)
        Xnt = self._tensor(self.Xn)
        gi = torch.arange(self.G, device=self.device)[:, None]
        if e.classifier_level == "current":
            c = self._tensor(c_train)[:, None]
        else:
            c = float(e.classifier_level)
        last = None
        for _ in range(int(e.inner_steps)):
            u = self.rng.random(B)
            pick = np.minimum((u[None, :] * sizes[:, None]).astype(np.int64), sizes[:, None] - 1)
            idx = np.stack([sets[g][pick[g]] for g in range(self.G)])           # (G, B)
            y = np.stack([labels[g][pick[g]] for g in range(self.G)])           # (G, B) bool
            it = torch.as_tensor(idx, device=self.device)
            x, xn = Xt[it], Xnt[gi, it]
            for p in params:
                p.requires_grad_(True)
            Ws = self._kernels(params)
            per_gain = _growth_objective(self._forward(Ws, x), self._forward(Ws, xn),
                                         self._tensor(y), self._tensor(_balanced_weights(y)), c,
                                         e.decrease_weight, e.eps)
            _sgd_step(params, per_gain, e.lr)
            last = per_gain.detach()
        return last

    def run(self, starts, known=None):
        """Train and certify; returns one result dict per gain.

        ``starts``: None for a cold start (initialization and pre-training), else one
        cached weight list per gain (warm start, no pre-training); ``known``: the cached
        networks' V on this grid (or None per gain).
        """
        e = self.e
        G = self.G
        diag = [{"device": str(self.device), "warm_started": starts is not None} for _ in range(G)]
        if starts is None:
            params = self._init_params()
            ploss = self._pretrain(params) if e.pretrain_steps > 0 else None
            for g in range(G):
                diag[g]["pretrain_loss"] = float(ploss[g]) if ploss is not None else float("nan")
            iters = int(e.outer_iters)
        else:
            params = self._params_from(starts)
            iters = int(e.warm_iters)
        with torch.no_grad():
            Ws = self._kernels(params)
        V, Vn, cert = self._certify(Ws, known)
        roa = cert.inside | self.init_set[None, :]
        history = [[] for _ in range(G)]
        best = [None] * G

        mirrored = self.fold is not None and e.certifier != "lipschitz"

        def record(k, V, Vn, cert, params, Ws):
            for g in range(G):
                count = int(cert.inside[g].sum())
                history[g].append((float(cert.level[g]), count))
                if e.keep == "last" or best[g] is None or count > best[g]["count"]:
                    best[g] = {"iter": k, "count": count, "level": float(cert.level[g]),
                               "values": (V[g].copy(), Vn[g].copy()) if mirrored else None,
                               "inside": cert.inside[g].copy(),
                               "limited_by": str(cert.limited_by[g]),
                               "margin": float(cert.margin[g]),
                               "lipschitz_v": float(cert.lipschitz_v[g]),
                               "weights": [p[g].detach().cpu().numpy().copy() for p in params],
                               "kernels": [W[g].detach().cpu().to(torch.float64).numpy().copy()
                                           for W in Ws]}

        record(0, V, Vn, cert, params, Ws)
        alpha = float(e.level_multiplier)
        loss = None
        for k in range(1, iters + 1):
            if all(self.failed):
                break
            sets, labels, c_train, bigs, gaps = [], [], np.empty(G), [], []
            for g in range(G):
                init_level = V[g, self.init_set].max() if self.init_set.any() else 0.0
                c = max(float(cert.level[g]), float(init_level))
                c_train[g] = c
                small = V[g] <= c
                bigs.append(V[g] <= alpha * c)
                gaps.append(np.flatnonzero(bigs[g] & ~small & ~roa[g]))
            ends = self._rollouts(gaps)
            for g in range(G):
                c, big, gap, end = c_train[g], bigs[g], gaps[g], ends[g]
                if len(gap):
                    ok = np.all(np.isfinite(end), axis=1)
                    v_end = np.full(len(gap), np.inf)
                    if ok.any():
                        v_end[ok] = self._values(Ws, g, end[ok])
                    roa[g, gap] = v_end <= c
                target = np.flatnonzero(big | roa[g])
                sets.append(target)
                lab = roa[g, target]
                if e.boundary_outside:
                    lab = lab & ~self.grid.boundary[target]
                labels.append(lab)
            loss = self._sgd(params, sets, labels, c_train)
            with torch.no_grad():
                Ws = self._kernels(params)
            V, Vn, cert = self._certify(Ws)
            roa |= cert.inside
            record(k, V, Vn, cert, params, Ws)

        if mirrored:
            # the kept iterates' certificates as direct evaluation gives them
            kept = [self._tensor(np.stack([best[g]["kernels"][j] for g in range(G)]))
                    for j in range(len(best[0]["kernels"]))]
            cert = self._exact(kept, np.stack([b["values"][0] for b in best]),
                               np.stack([b["values"][1] for b in best]), [b["level"] for b in best])
            for g in range(G):
                best[g].update(count=int(cert.inside[g].sum()), level=float(cert.level[g]),
                               inside=cert.inside[g].copy(), limited_by=str(cert.limited_by[g]),
                               margin=float(cert.margin[g]))
        out = []
        for g in range(G):
            b = best[g]
            d = diag[g]
            d.update({"outer_iters_run": len(history[g]) - 1, "kept_iter": b["iter"],
                      "limited_by": b["limited_by"], "margin": b["margin"],
                      "lipschitz_v": b["lipschitz_v"],
                      "final_loss": float(loss[g]) if loss is not None else float("nan"),
                      "roa_estimate_fraction": float(roa[g].mean()),
                      "levels": json.dumps([round(h[0], 10) for h in history[g]]),
                      "counts": json.dumps([h[1] for h in history[g]])})
            out.append({"failed": self.failed[g], "inside": b["inside"], "level": b["level"],
                        "weights": b["weights"], "kernels": b["kernels"], "diagnostics": d,
                        "values": None if b["values"] is None else b["values"][0]})
        return out


def _sgd_step(params, per_gain, lr):
    """One plain SGD step on every gain's network at once: the per-gain losses are
    independent, so the gradient of their sum is each network's own gradient."""
    grads = torch.autograd.grad(per_gain.sum(), params)
    with torch.no_grad():
        for p, gr in zip(params, grads):
            p -= lr * gr


def _balanced_weights(y):
    """The reference's class-balanced weights for boolean labels y (G, B): the batch size
    over the count of the point's own class, per gain (each class then weighs the same)."""
    B = y.shape[-1]
    n_pos = y.sum(axis=-1, keepdims=True)
    return np.where(y, B / np.maximum(n_pos, 1), B / np.maximum(B - n_pos, 1))


def _growth_objective(V, Vn, y, w, c, decrease_weight, eps):
    """Per-gain objective (G,) of the ROA-growth phase on a batch (G, B).

    ``mean(w max(-s (c - V), 0) + lambda y max(Vn - V, 0) / (V + eps))`` with s = +1 for
    states labelled inside (y = 1) and -1 outside: inside states above the level c and
    outside states below it are pushed across, and inside states whose V does not
    decrease along the closed loop are penalized relative to their V (not differentiated,
    as in the reference).
    """
    hinge = torch.clamp(-(2 * y - 1) * (c - V), min=0.0)
    decrease = y * torch.clamp(Vn - V, min=0.0) / (V.detach() + eps)
    return (w * hinge + decrease_weight * decrease).mean(dim=-1)


def _phi_sq(z, Ws, act):
    for W in Ws:
        z = act(z @ W.T)
    return (z * z).sum(-1)


def _lyapunov_function(kernels, scale, activation, dtype, chunk):
    """numpy V(x) (..., n) -> (...) of one trained network (its layer weights W, d_out x
    d_in), evaluated on the CPU in the training dtype."""
    act = _ACTIVATIONS[activation]
    tdtype = _DTYPES[dtype]
    frozen = [np.array(k, dtype=float) for k in kernels]
    for k in frozen:
        k.setflags(write=False)
    ws = [torch.tensor(k, dtype=tdtype) for k in frozen]  # a copy: frozen arrays are read-only
    inv = torch.as_tensor(1.0 / np.asarray(scale, float), dtype=tdtype)

    def V(x):
        x = np.asarray(x, float)
        shape = x.shape[:-1]
        x2 = x.reshape(-1, x.shape[-1])
        out = np.empty(len(x2))
        with torch.no_grad():
            for s in range(0, len(x2), chunk):
                out[s:s + chunk] = _phi_sq(torch.tensor(x2[s:s + chunk], dtype=tdtype) * inv, ws,
                                          act).numpy()
        return out.reshape(shape)

    V.kernels = frozen
    return V


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def _is_real(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _positive(name, v, allow_zero=False):
    if not _is_real(v) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be a {what} finite number, got {v!r}")


def _count(name, v, minimum=1):
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")


def _check_device_name(device):
    if not isinstance(device, str):
        raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}")
    if device in ("cpu", "cuda", "auto"):
        return
    if device.startswith("cuda:") and device[5:].isdigit():
        return
    raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}")


def _resolve_device(device):
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"estimator 'neural' was asked for device={device!r}, but torch "
                               f"{torch.__version__} sees no CUDA device; use device='cpu' or 'auto'")
        idx = int(device[5:]) if ":" in device else 0
        if idx >= torch.cuda.device_count():
            raise RuntimeError(f"device={device!r} requested but only {torch.cuda.device_count()} "
                               f"CUDA device(s) are visible")
    return torch.device(device)


def _relative_distance(K, K_ref):
    """``|K - K_ref|_F / |K_ref|_F``: how far a gain is from a cached (or leading) one."""
    return np.linalg.norm(K - K_ref) / max(np.linalg.norm(K_ref), 1e-12)


def _system_key(system):
    lo, hi = system.domain
    return (system.name, tuple(sorted((k, float(v)) for k, v in system.params.items())),
            tuple(lo.tolist()), tuple(hi.tolist()), tuple(np.ravel(system.u_max).tolist()),
            float(system.tau))
