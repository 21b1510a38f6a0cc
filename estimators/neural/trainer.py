# Over the ~600-line guide: one concept, the batched training program of G networks
# (pre-training, growth iterations, rankings by the certifier); its steps share the
# batch's tensors and would only pass them around if split.
"""Batched training of the Lyapunov networks of several gains (torch).

:class:`Trainer` pre-trains and grows the networks of G closed loops of one system on one
grid at once and certifies every iterate with :func:`roacompare.certify_lyapunov`; it
returns one :class:`TrainedNetwork` per gain. This module knows the network and the
certifier front end, nothing of the estimator's cache or of estimates.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np
import torch

from roacompare.plugin import (
    Certificate,
    EstimationError,
    certify_lyapunov,
    certify_values,
    cost_matrix,
    odd_successors,
    rk4_step,
)

from .config import NeuralConfig
from .network import EVEN, Parametrization, row_parallel

__all__ = ["Trainer", "TrainedNetwork", "Iterate", "grid_rows"]


@dataclass(frozen=True)
class Iterate:
    """One certified growth iterate of one gain's network (the one kept is reported).

    Attributes
    ----------
    iteration : int
        Outer iteration (0: the initial network).
    count : int
        Grid points inside its certified set.
    certificate : Certificate
        The certifier front end's certificate, with V on the grid.
    weights, kernels : list of array
        Free parameters and layer weights W (float64) of the network; ``kernels`` is None
        for a float32 iterate until it is certified in float64.
    """

    iteration: int
    count: int
    certificate: Certificate
    weights: list
    kernels: list


@dataclass(frozen=True)
class TrainedNetwork:
    """The outcome of training one gain's network.

    Attributes
    ----------
    failed : str
        Why training failed ("" when it did not).
    inside : bool array (N,)
        The kept iterate's certified grid points.
    level : float
        Its certified level.
    weights, kernels : list of array
        Its free parameters (a warm start's input) and layer weights W.
    diagnostics : dict
        Scalars for the estimate (history of levels and counts as JSON strings).
    values : array (N,)
        Its V on the grid as the training evaluated it (reused by a warm start from it on
        the same grid).
    exact_values : array (N,)
        Its float64 V on the grid, the certificate's (``values`` when it trained in
        float64; reused by a warm start from it whose kept iterate is its first).
    """

    failed: str
    inside: np.ndarray
    level: float
    weights: list
    kernels: list
    diagnostics: dict
    values: np.ndarray
    exact_values: np.ndarray


class Trainer:
    """Trains the networks of G closed loops of one system on one grid at once.

    Parameters are stacked along a leading gain axis; every gain's loss is a mean over its
    own batch and the objective is their sum, so one SGD step on the stack is G
    independent SGD steps. Random draws are shared by the gains (the same uniform numbers
    index each gain's own training set), so a gain trains exactly as it would alone.
    Certification is per gain, through :func:`roacompare.certify_lyapunov` with the
    grid's successors (one RK4 step, computed once) and V declared even for an odd
    activation. In float64 every iterate's certificate is final; in float32 the
    iterates' certificates (float32 V) drive the growth and rank the iterates, and the
    kept one is certified again in float64 (one float64 grid evaluation per gain).
    """

    def __init__(self, config: NeuralConfig, system, loops, grid, device, pretrained: dict | None = None):
        self.cfg = config
        # pre-trained networks of the gain-independent reference target, by initial safe
        # set (the caller's store, reused across Trainers of one estimator instance)
        self.pretrained = pretrained
        self.system = system
        self.grid = grid
        self.G = len(loops)
        self.Ks = np.stack([lp.K for lp in loops])
        self.n = system.n_states
        self.net = Parametrization(config, self.n, system.scale, device)
        # The certificate is always float64: a float32 network is trained and ranked with
        # float32 evaluations (the training's own proxy of the certified level), and only
        # the kept iterate is certified again in float64 (``_certify_exact``).
        self.exact = (
            self.net
            if config.dtype == "float64"
            else Parametrization(config, self.n, system.scale, device, dtype="float64")
        )
        if self.net.dims[1] < self.n:
            raise EstimationError(
                f"the first layer ({self.net.dims[1]}) is narrower than the state "
                f"dimension {self.n}: phi would have a nullspace"
            )
        self.inv_scale = 1.0 / np.asarray(system.scale, float)
        self.X = np.asarray(grid.points, float)
        self.Xn = self._successors()  # (G, N, n)
        self._tensors = None  # X and Xn as tensors, at the first growth step
        self.rng = np.random.default_rng(config.seed)
        self.init_set = np.linalg.norm(self.X * self.inv_scale, axis=1) <= config.initial_radius
        self.end = np.full((self.G,) + self.X.shape, np.nan)  # gap rollouts
        self.have_end = np.zeros((self.G, len(self.X)), bool)
        self.failed = [""] * self.G
        # the gains still training, in stack order (a warm start's ``warm_patience`` drops
        # the others): per-gain state here is indexed by gain, stacked tensors by position
        self.live = np.arange(self.G)
        self.even = config.activation in EVEN
        # whether each closed loop is odd on the grid, tested once (certify_lyapunov's ``odd``)
        self.odd = [bool(self.even and grid.symmetric and odd_successors(xn)) for xn in self.Xn]
        # the gap states' horizon: the configuration's, else the system's hint
        self.horizon = int(config.horizon if config.horizon is not None else system.hint("neural_horizon"))
        # every iterate is certified in this mode; "verified" proves only the reported
        # network (the estimator does that), its iterates are ranked in grid mode
        self.mode = "grid" if config.certifier == "verified" else config.certifier

    def _successors(self):
        """Every grid point's successor under every gain, the points shared between the
        estimate's threads (:func:`row_parallel`: a state's step does not depend on the
        others in the call)."""
        Xn = np.empty((self.G,) + self.X.shape)

        def rows(a, b):
            Xn[:, a:b] = rk4_step(self.system, self.X[None, a:b], self.Ks[:, None])

        row_parallel(rows, len(self.X))
        return Xn

    # -- certification ---------------------------------------------------------------
    def _certify(self, Ws, known=None, net=None) -> list[Certificate]:
        """The certificate (with V on the grid) of every live gain's network.

        ``known[j]``: the V on the grid of the j-th live gain, already computed (a warm
        start's cached network), or None. ``net``: the parametrization whose dtype
        evaluates V (the training's by default). A gain whose V is not finite on the grid
        has failed: it gets the certificate of V = 0 (nothing inside) from then on.
        """
        mode = self.mode
        net = self.net if net is None else net
        certs = []
        for j, g in enumerate(self.live):
            cert = None
            if not self.failed[g]:
                V = net.function(Ws, j)
                try:
                    cert = certify_lyapunov(
                        V,
                        None,
                        self.grid,
                        mode=mode,
                        successors=self.Xn[g],
                        gradient=V.gradient if mode == "lipschitz" else None,
                        values=None if known is None else known[j],
                        even=self.even,
                        odd=self.odd[g],
                    )
                except EstimationError:  # a mode this network cannot serve: the estimate fails
                    raise
                except ValueError:  # the front end refuses a V that is NaN on the grid
                    pass
                if cert is None or not np.isfinite(cert.values).all():
                    self.failed[g] = "the network's V is not finite on the grid (training diverged)"
            certs.append(cert if cert is not None else self._nothing())
        return certs

    def _nothing(self) -> Certificate:
        N = len(self.X)
        V, Vn = np.zeros(N), np.full(N, np.inf)
        cert = certify_values(V, Vn, self.grid, mode=self.mode, gradients=np.zeros((N, self.n)))
        return dataclasses.replace(cert, values=V, next_values=Vn)

    def _rollouts(self, gaps):
        """End states of ``horizon`` closed-loop steps from the grid points ``gaps[j]`` of
        every live gain, simulated once (cached) and all gains in one RK4 loop with a gain per
        state (a state's trajectory does not depend on which others share the loop, so
        the states are also split between the estimate's threads: :func:`row_parallel`)."""
        todo = [(g, idx[~self.have_end[g, idx]]) for g, idx in zip(self.live, gaps)]
        todo = [(g, t) for g, t in todo if len(t)]
        if todo:
            x = np.concatenate([self.X[t] for _, t in todo])
            K = np.concatenate([np.broadcast_to(self.Ks[g], (len(t),) + self.Ks[g].shape) for g, t in todo])

            def rows(a, b):
                with np.errstate(all="ignore"):
                    xs = x[a:b]
                    for _ in range(self.horizon):
                        xs = rk4_step(self.system, xs, K[a:b])
                    x[a:b] = xs

            row_parallel(rows, len(x))
            start = 0
            for g, t in todo:
                self.end[g, t] = x[start : start + len(t)]
                self.have_end[g, t] = True
                start += len(t)
        return [self.end[g, idx] for g, idx in zip(self.live, gaps)]

    # -- phases -------------------------------------------------------------------------
    def _pretrain(self, params):
        """``pretrain_steps`` SGD steps fitting V to the pre-training target (see the
        estimator's ``pretrain_target``); returns the last loss per gain (NaN when the
        reference target has no grid point to fit)."""
        cfg = self.cfg
        if cfg.pretrain_target == "reference":
            return self._pretrain_reference(params)
        n = self.n
        S = np.diag(1.0 / self.inv_scale)
        targets = []
        for K in self.Ks:
            Pz = S @ cost_matrix(self.system, K) @ S
            targets.append(Pz / np.abs(Pz).max())
        Pz = self.net.tensor(np.stack(targets))  # (G, n, n)
        scale = self.net.tensor(1.0 / self.inv_scale)
        loss = None
        for _ in range(int(cfg.pretrain_steps)):
            # Uniform in the ball |z| <= r (z scaled coordinates), shared by the gains.
            d = self.rng.standard_normal((int(cfg.pretrain_batch), n))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            z = d * (cfg.initial_radius * self.rng.random((len(d), 1)) ** (1.0 / n))
            zt = self.net.tensor(z)
            target = torch.einsum("bi,gij,bj->gb", zt, Pz, zt)
            for p in params:
                p.requires_grad_(True)
            V = self.net.forward(self.net.kernels(params), zt * scale)
            per_gain = ((V - target) ** 2).mean(dim=1)
            _sgd_step(params, per_gain, cfg.pretrain_lr)
            loss = per_gain.detach()
        return loss

    def _pretrain_reference(self, params):
        """The reference code's pre-training: V fitted by mean absolute error to
        ``0.1 |z|^2`` (z = x / scale, the network's input) on batches drawn with
        replacement from the grid points of the initial safe set ``|z| <= r``.

        The target does not depend on the gain and every gain starts from the same
        initial network, so one network is pre-trained and copied to every gain (the
        gains of a batch get exactly what one gain alone gets). With a ``pretrained``
        store the result (parameters, loss and the random generator's state after it)
        is kept by the initial safe set's points and reused: a later cold start on the
        same grid continues exactly as if it had pre-trained itself.
        """
        cfg = self.cfg
        pts = self.X[self.init_set]
        if not len(pts):
            return None
        key = (
            str(self.net.dtype),
            str(self.net.device),
            pts.shape,
            pts.tobytes(),
            self.inv_scale.tobytes(),
            cfg.layers,
            cfg.activation,
            cfg.eps,
            cfg.initial_radius,
            cfg.pretrain_steps,
            cfg.pretrain_lr,
            cfg.pretrain_batch,
            cfg.seed,
        )
        hit = None if self.pretrained is None else self.pretrained.get(key)
        if hit is None:
            one = [p[:1].clone() for p in params]
            Z = self.net.tensor(pts * self.inv_scale)
            X = self.net.tensor(pts)
            target = 0.1 * (Z * Z).sum(-1)
            loss = None
            B = int(cfg.pretrain_batch)
            for _ in range(int(cfg.pretrain_steps)):
                # the batch's distinct points, weighted by how often they were drawn
                ((u, cnt),) = _distinct(self.rng.integers(0, len(pts), B)[None])
                u, cnt = _pad(u, cnt, batch=B)
                it = torch.as_tensor(u, device=self.net.device)
                for p in one:
                    p.requires_grad_(True)
                V = self.net.forward(self.net.kernels(one), X[it][None])
                per_gain = (self.net.tensor(cnt[None]) * (V - target[it][None]).abs()).sum(dim=1) / B
                _sgd_step(one, per_gain, cfg.pretrain_lr)
                loss = per_gain.detach()
            hit = ([p.detach() for p in one], loss, self.rng.bit_generator.state)
            if self.pretrained is not None:
                self.pretrained[key] = hit
        else:
            self.rng.bit_generator.state = hit[2]
        one, loss, _ = hit
        with torch.no_grad():
            for p, q in zip(params, one):
                p.copy_(q.expand_as(p))
        return loss.expand(self.G)

    def _sgd(self, params, sets, labels, c_train):
        """``inner_steps`` steps of the growth objective; sets[j] (the j-th live gain's)
        indexes the grid.

        A step's B draws (with replacement) are evaluated at their distinct points, each
        weighted by how often it was drawn: the objective and gradient of the mean over
        the draws, at a fraction of the cost when a gain's training set is small (early
        growth iterations, coarse search grids). Every padded length is a function of one
        gain's own draws (:func:`_pad`) and gains are stacked by padded length, each
        group's layer weights computed from its own copy of the parameters, also when the
        group is every gain (through a slice of every gain's weights, or straight from
        them, the weights' gradient reaches the backward of ``A^T A`` in another memory
        layout, whose products round differently): a gain's arithmetic does not depend on
        which gains share the batch.
        """
        cfg = self.cfg
        B = int(cfg.batch_size)
        sizes = np.array([len(s) for s in sets])
        Xt, Xnt = self._grid_tensors()
        dev = self.net.device
        c_all = self.net.tensor(c_train)[:, None] if cfg.classifier_level == "current" else float(cfg.classifier_level)
        last = None
        for _ in range(int(cfg.inner_steps)):
            u = self.rng.random(B)
            pick = np.minimum((u[None, :] * sizes[:, None]).astype(np.int64), sizes[:, None] - 1)
            # each gain's distinct draws: positions in its set, whose points are distinct
            rows = []
            for g, (at, cnt) in enumerate(_distinct(pick)):
                y = labels[g][at]
                rows.append(_pad(sets[g][at], cnt, y, _balanced_weights(y, cnt), batch=B))
            lengths = np.array([len(r[0]) for r in rows])
            for p in params:
                p.requires_grad_(True)
            parts, order = [], []
            for L in np.unique(lengths):
                gains = np.flatnonzero(lengths == L)
                pts, cnt, y, w = (np.stack([rows[g][j] for g in gains]) for j in range(4))
                gt = torch.as_tensor(gains, device=dev)
                Ws = self.net.kernels([p[gt] for p in params])
                it = torch.as_tensor(pts, device=dev)
                c = c_all[gt] if isinstance(c_all, torch.Tensor) else c_all
                V = self.net.forward(Ws, Xt[it])
                yt = self.net.tensor(y)
                at = torch.as_tensor(self.live[gains], device=dev)  # the gains' own successors
                Vn = self._successor_values(params, gains, Ws, Xnt[at[:, None], it], V, yt, cnt)
                parts.append(
                    _growth_objective(
                        V, Vn, yt, self.net.tensor(w), c, cfg.decrease_weight, cfg.eps, self.net.tensor(cnt), B
                    )
                )
                order.append(gains)
            per_gain = torch.cat(parts)[torch.as_tensor(np.argsort(np.concatenate(order)), device=dev)]
            _sgd_step(params, per_gain, cfg.lr)
            last = per_gain.detach()
        return last

    def _grid_tensors(self):
        """The grid points and their successors as tensors (built once per trainer)."""
        if self._tensors is None:
            self._tensors = (self.net.tensor(self.X), self.net.tensor(self.Xn))
        return self._tensors

    def _successor_values(self, params, gains, Ws, xn, V, y, counts):
        """V at the successors ``xn`` (g, U, n) of a group's distinct points, differentiable
        only where the decrease term is active (labelled inside, V not decreasing; about
        one point in a hundred): elsewhere the term is zero with zero gradient, so V there
        is evaluated without the graph (the cheaper forward pass), and the active points again,
        with it, per gain padded to 16 ``ceil(d / 16)`` (d active) and stacked by that
        length, as the groups are (``Ws``: the group's layer weights)."""
        dev = self.net.device
        with torch.no_grad():
            Vn = self.net.forward([W.detach() for W in Ws], xn)
            act = ((y > 0) & (Vn - V >= 0)).cpu().numpy() & (counts > 0)
        U = xn.shape[1]
        where = [np.flatnonzero(a) for a in act]
        lengths = np.array([_padded_length(len(d), 16, U) if len(d) else 0 for d in where])
        if not lengths.any():
            return Vn
        Vn = torch.cat([Vn, Vn.new_zeros(len(gains), 1)], dim=1)  # column U: the pads' sink
        for L in np.unique(lengths[lengths > 0]):
            sub = np.flatnonzero(lengths == L)
            pos = np.full((len(sub), L), U)
            for j, k in enumerate(sub):
                pos[j, : len(where[k])] = where[k]
            take = np.minimum(pos, U - 1)  # the pads evaluate some state
            st = torch.as_tensor(sub, device=dev)
            Ws = self.net.kernels([p[torch.as_tensor(gains[sub], device=dev)] for p in params])
            rows = st[:, None].expand(-1, L)
            Vd = self.net.forward(Ws, xn[rows, torch.as_tensor(take, device=dev)])
            Vn = Vn.index_put((rows, torch.as_tensor(pos, device=dev)), Vd)
        return Vn[:, :U]

    def _grow(self, params, Ws, certs, roa):
        """One ROA-growth iteration's training data, then its SGD steps (``params`` in
        place, stacked as the live gains; ``roa`` by gain); returns the loss per live gain."""
        alpha = float(self.cfg.level_multiplier)
        sets, labels, c_train, bigs, gaps = [], [], np.empty(len(self.live)), [], []
        for j, (g, cert) in enumerate(zip(self.live, certs)):
            V = cert.values
            init_level = V[self.init_set].max() if self.init_set.any() else 0.0
            c = max(float(cert.level), float(init_level))
            c_train[j] = c
            bigs.append(V <= alpha * c)
            gaps.append(np.flatnonzero(bigs[j] & ~(V <= c) & ~roa[g]))
        ends = self._rollouts(gaps)
        for j, g in enumerate(self.live):
            c, big, gap, end = c_train[j], bigs[j], gaps[j], ends[j]
            if len(gap):
                ok = np.all(np.isfinite(end), axis=1)
                v_end = np.full(len(gap), np.inf)
                if ok.any():
                    v_end[ok] = self.net.function(Ws, j)(end[ok])
                roa[g, gap] = v_end <= c
            target = np.flatnonzero(big | roa[g])
            sets.append(target)
            lab = roa[g, target]
            if self.cfg.boundary_outside:
                lab = lab & ~self.grid.boundary[target]
            labels.append(lab)
        return self._sgd(params, sets, labels, c_train)

    def run(self, starts=None, known=None, known_exact=None) -> list[TrainedNetwork]:
        """Train and certify; one :class:`TrainedNetwork` per gain.

        ``starts``: None for a cold start (initialization and pre-training), else one
        cached weight list per gain (warm start, no pre-training); ``known``: the cached
        networks' V on this grid in the training dtype, ``known_exact`` in float64 (or
        None per gain; each must be that of the start's network exactly).

        A warm start with ``warm_patience`` p stops a gain's growth after p consecutive
        iterates that certify no more grid points than its best so far; the gain leaves
        the stack (what the others compute does not depend on it), so a batch still
        gives what its gains give one at a time.
        """
        cfg = self.cfg
        G = self.G
        diag = [
            {"device": str(self.net.device), "warm_started": starts is not None, "horizon": self.horizon}
            for _ in range(G)
        ]
        if starts is None:
            params = self.net.initial(G, cfg.seed)
            ploss = self._pretrain(params) if cfg.pretrain_steps > 0 else None
            for g in range(G):
                if cfg.pretrain_target == "reference":
                    diag[g]["pretrain_points"] = int(self.init_set.sum())
                diag[g]["pretrain_loss"] = float(ploss[g]) if ploss is not None else float("nan")
            iters = int(cfg.outer_iters)
        else:
            params = self.net.stack(starts)
            iters = int(cfg.warm_iters)
        patience = cfg.warm_patience if starts is not None else None
        history = [[] for _ in range(G)]
        best: list[Iterate | None] = [None] * G
        stale = np.zeros(G, np.int64)  # iterates since the gain's largest count
        top = np.full(G, -1, np.int64)  # its largest count so far
        final_loss = np.full(G, np.nan)

        exact = self.exact is self.net

        def certify_and_record(k, known=None):
            with torch.no_grad():
                Ws = self.net.kernels(params)
            certs = self._certify(Ws, known)
            for j, (g, cert) in enumerate(zip(self.live, certs)):
                count = int(cert.inside.sum())
                history[g].append((float(cert.level), count))
                better = count > top[g]
                top[g] = max(top[g], count)
                stale[g] = 0 if better else stale[g] + 1
                if cfg.keep == "last" or better:
                    best[g] = Iterate(
                        iteration=k,
                        count=count,
                        certificate=cert,
                        weights=[p[j].detach().cpu().numpy().copy() for p in params],
                        kernels=[W[j].detach().cpu().numpy().copy() for W in Ws] if exact else None,
                    )
            return Ws, certs

        Ws, certs = certify_and_record(0, known)
        roa = np.stack([c.inside for c in certs]) | self.init_set[None, :]
        for k in range(1, iters + 1):
            if all(self.failed[g] for g in self.live):
                break
            loss = self._grow(params, Ws, certs, roa)
            if loss is not None:  # None: no SGD step (inner_steps 0)
                final_loss[self.live] = loss.cpu().numpy()
            Ws, certs = certify_and_record(k)
            for g, cert in zip(self.live, certs):
                roa[g] |= cert.inside
            if patience is not None and (stale[self.live] >= patience).any():
                keep = np.flatnonzero(stale[self.live] < patience)
                if not len(keep):
                    break
                at = torch.as_tensor(keep, device=self.net.device)
                params = [p.detach()[at].clone() for p in params]
                Ws = [W[at] for W in Ws]
                certs = [certs[j] for j in keep]
                self.live = self.live[keep]
        self.live = np.arange(G)

        proxies = [b.certificate for b in best]
        if not exact:
            best = self._certify_exact(best, known_exact)
        out = []
        for g in range(G):
            b = best[g]
            cert = b.certificate
            d = diag[g]
            if not exact:
                d["proxy_count"] = int(proxies[g].inside.sum())
            d.update(
                {
                    "outer_iters_run": len(history[g]) - 1,
                    "kept_iter": b.iteration,
                    **cert.diagnostics(),
                    "lipschitz_v": float(cert.lipschitz_v),
                    "final_loss": float(final_loss[g]),
                    "roa_estimate_fraction": float(roa[g].mean()),
                    "levels": json.dumps([round(h[0], 10) for h in history[g]]),
                    "counts": json.dumps([h[1] for h in history[g]]),
                }
            )
            out.append(
                TrainedNetwork(
                    failed=self.failed[g],
                    inside=cert.inside,
                    level=float(cert.level),
                    weights=b.weights,
                    kernels=b.kernels,
                    diagnostics=d,
                    values=proxies[g].values,
                    exact_values=cert.values,
                )
            )
        return out

    def _certify_exact(self, best: list[Iterate], known_exact=None) -> list[Iterate]:
        """The kept iterates of a network trained in float32, certified in float64: the
        layer weights are recomputed in float64 from the (exactly converted) free
        parameters and V is evaluated in float64, so the certificate is that of the
        float64 network on the true closed loop, as for a network trained in float64.
        A kept first iterate of a warm start is the start's network: its float64 V on the
        grid, when known (``known_exact``), is not evaluated again (it is the kept iterate
        of most warm starts inside a synthesis)."""
        params = self.exact.stack([b.weights for b in best])
        with torch.no_grad():
            Ws = self.exact.kernels(params)
        known = [None if known_exact is None or b.iteration != 0 else known_exact[g] for g, b in enumerate(best)]
        certs = self._certify(Ws, known, net=self.exact)
        return [
            dataclasses.replace(
                b,
                certificate=cert,
                count=int(cert.inside.sum()),
                kernels=[W[g].detach().cpu().numpy().copy() for W in Ws],
            )
            for g, (b, cert) in enumerate(zip(best, certs))
        ]


def grid_rows(grid, config: NeuralConfig) -> int:
    """The states of V on the grid in a certificate: half the grid (mirrored) for an even
    V on a symmetric grid, else all of it."""
    N = grid.n_points
    return (N + 1) // 2 if config.activation in EVEN and grid.symmetric else N


def _sgd_step(params, per_gain, lr):
    """One plain SGD step on every gain's network at once: the per-gain losses are
    independent, so the gradient of their sum is each network's own gradient."""
    grads = torch.autograd.grad(per_gain.sum(), params)
    with torch.no_grad():
        for p, gr in zip(params, grads):
            p -= lr * gr


def _balanced_weights(y, counts=None):
    """The reference's class-balanced weights for boolean labels y (G, B): the batch size
    over the count of the point's own class, per gain (each class then weighs the same).
    With ``counts`` (same shape), entry u stands for ``counts[u]`` draws of one point."""
    counts = np.ones(y.shape, np.int64) if counts is None else counts
    B = counts.sum(axis=-1, keepdims=True)
    n_pos = np.where(y, counts, 0).sum(axis=-1, keepdims=True)
    return np.where(y, B / np.maximum(n_pos, 1), B / np.maximum(B - n_pos, 1))


def _distinct(draws):
    """Every row's distinct values (sorted) and how often each was drawn, all rows of
    ``draws`` (R, B) sorted at once: one ``(values, counts)`` per row."""
    srt = np.sort(draws, axis=1)
    new = np.ones(srt.shape, bool)
    np.not_equal(srt[:, 1:], srt[:, :-1], out=new[:, 1:])
    out = []
    for row, first in zip(srt, new):
        starts = np.flatnonzero(first)
        out.append((row[starts], np.diff(starts, append=srt.shape[1])))
    return out


def _padded_length(m, step, cap):
    """``min(cap, step ceil(m / step))``: the length m entries are padded to."""
    return min(int(cap), -(-m // step) * step)


def _pad(*columns, batch):
    """A batch's distinct points, as columns (the first: the points, the second: their
    draws), padded by repeating the first entry with 0 draws to ``min(batch, 64
    ceil(m / 64))`` entries (m distinct points): the padded length, and with it every
    reduction over the entries, is a function of these columns alone."""
    m = len(columns[0])
    pad = _padded_length(m, 64, batch) - m
    out = [np.concatenate([col, np.repeat(col[:1], pad)]) for col in columns]
    out[1][m:] = 0
    return tuple(out)


def _growth_objective(V, Vn, y, w, c, decrease_weight, eps, counts, batch):
    """Per-gain objective (G,) of the ROA-growth phase on a batch of ``batch`` draws,
    given at its distinct points (G, U), point u drawn ``counts[u]`` times.

    ``mean(w max(-s (c - V), 0) + lambda y max(Vn - V, 0) / (V + eps))`` over the draws,
    with s = +1 for states labelled inside (y = 1) and -1 outside: inside states above the
    level c and outside states below it are pushed across, and inside states whose V does
    not decrease along the closed loop are penalized relative to their V (not
    differentiated, as in the reference).
    """
    hinge = torch.clamp(-(2 * y - 1) * (c - V), min=0.0)
    decrease = y * torch.clamp(Vn - V, min=0.0) / (V.detach() + eps)
    return (counts * (w * hinge + decrease_weight * decrease)).sum(dim=-1) / batch
