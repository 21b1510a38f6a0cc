# Over the ~600-line guide (about 950 lines): the network's parametrization, its evaluation
# and its rigorous enclosures (centre-radius, built on roacompare.interval's primitives)
# read the same layer layout; the thread helpers at the top serve both.
"""The Lyapunov network's parametrization and evaluation (torch).

:class:`Parametrization` maps free parameters, stacked along a leading gain axis, to layer
weights ``W = [G1^T G1 + eps I ; G2]`` and evaluates V on batches; :class:`NetworkFunction`
is the numpy V(x) (and grad V) of one network, used by the certifier during training and
as the estimate's ``lyapunov``; :func:`cpu_threads` sets an estimate's CPU threads, which
:func:`row_parallel` shares rows between. This module knows neither the training nor the
certifier.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import threading

import numpy as np
import torch

from roacompare.plugin import (
    ETA,
    STEP,
    Interval,
    VerificationUnavailable,
    bisect_widest,
    cr_delta,
    cr_from_bounds,
    cr_matmul,
    cr_mul,
    cr_to_bounds,
    cr_widen,
    step_down,
    step_up,
)

from .config import ACTIVATIONS, DTYPES, NeuralConfig

__all__ = [
    "Parametrization",
    "NetworkFunction",
    "lyapunov_function",
    "resolve_device",
    "EVEN",
    "cpu_threads",
    "auto_threads",
    "row_parallel",
    "each_on_a_thread",
    "worker_threads",
]

_ACTIVATIONS = {"tanh": torch.tanh, "leaky_relu": torch.nn.functional.leaky_relu}
_DTYPES = {"float64": torch.float64, "float32": torch.float32}
assert set(_ACTIVATIONS) == set(ACTIVATIONS) and set(_DTYPES) == set(DTYPES)
#: Activations for which V is even: an odd activation and no biases make phi odd, so
#: V(-x) = |phi(-x)|^2 = V(x).
EVEN = frozenset({"tanh"})


def resolve_device(device: str) -> torch.device:
    """The torch device of a validated ``device`` hyperparameter ("auto": cuda when
    available); RuntimeError when CUDA is asked for and missing."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(
                f"estimator 'neural' was asked for device={device!r}, but torch "
                f"{torch.__version__} sees no CUDA device; use device='cpu' or 'auto'"
            )
        idx = int(device[5:]) if ":" in device else 0
        if idx >= torch.cuda.device_count():
            raise RuntimeError(
                f"device={device!r} requested but only {torch.cuda.device_count()} CUDA device(s) are visible"
            )
    return torch.device(device)


# -- an estimate's CPU threads --------------------------------------------------------
#: Worker threads of :func:`row_parallel` (set by :func:`cpu_threads` during an estimate).
_ROW_WORKERS = 1
_ROW_POOL = None  # (threads, ThreadPoolExecutor), made at the first split call
_ON_ONE = threading.local()  # .on: this thread runs one item of each_on_a_thread
#: The fewest rows a part of :func:`row_parallel` gets: far above the sizes where BLAS
#: switches to small-matrix kernels, so a row's arithmetic is that of the whole call.
ROW_PART_MIN = 4096
#: Parts of :func:`row_parallel` and evaluation chunks start at multiples of this many
#: rows: a single-threaded BLAS product may compute a row by another kernel depending on
#: where the row sits in the call (OpenBLAS's Haswell kernels give an odd call's last row
#: its own, which rounds differently), and with every call starting at a multiple of 64
#: rows, a row sits at the same place, modulo 64, in whichever call computes it.
ROW_ALIGN = 64
_BLAS = None
_BLAS_ONE = False  # numpy's BLAS held at one thread (cpu_threads)


def _blas_pools():
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController().select(user_api="blas")
    return _BLAS


def auto_threads() -> int:
    """The process's share of the CPUs: numpy's BLAS threads now (every CPU in a plain
    process, ``cpu_count // jobs`` in a runner's worker, which limits them)."""
    counts = [int(info["num_threads"]) for info in _blas_pools().info()]
    if not counts:
        counts = [len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1]
    return max(1, max(counts))


@contextlib.contextmanager
def cpu_threads(threads):
    """An estimate's CPU threads, restored afterwards.

    torch's intra-op threads (one while work is shared between the row threads, see
    :func:`each_on_a_thread`) and the row-parallel numpy work (:func:`row_parallel`: V on
    the grid, the gap rollouts) get T threads: ``threads``, or with "auto" the process's
    share of the CPUs (:func:`auto_threads`); None leaves torch as it is and runs the
    numpy work on the calling thread. numpy's BLAS gets one thread meanwhile: OpenBLAS's
    threads spin-wait after every call and take the cores from torch's, and a threaded
    BLAS product splits its rows where it likes (see :data:`ROW_ALIGN`).
    Results do not depend on T: torch's matrix products split their outputs, not their
    sums, between threads, and every row of a row-parallel call is computed as the whole
    call computes it (``tests/test_neural_training.py`` checks both bit for bit).
    """
    global _ROW_WORKERS
    if threads is None:
        yield
        return
    T = auto_threads() if threads == "auto" else int(threads)
    old, old_rows = torch.get_num_threads(), _ROW_WORKERS
    torch.set_num_threads(T)
    _ROW_WORKERS = T
    try:
        with one_blas_thread():
            yield
    finally:
        torch.set_num_threads(old)
        _ROW_WORKERS = old_rows


@contextlib.contextmanager
def one_blas_thread():
    """numpy's BLAS on one thread (restored afterwards) unless it is already: V on states
    by numpy is computed so, whoever calls it, so that it does not depend on the threads
    (nor a user's V(x) differ from the certificate's V at the same state)."""
    global _BLAS_ONE
    if _BLAS_ONE:
        yield
        return
    with _blas_pools().limit(limits=1):
        _BLAS_ONE = True
        try:
            yield
        finally:
            _BLAS_ONE = False


def _forget_pool():
    # a forked child (a runner's worker) has the pool object but none of its threads
    global _ROW_POOL
    _ROW_POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _pool(k):
    global _ROW_POOL
    if _ROW_POOL is None or _ROW_POOL[0] < k:
        from concurrent.futures import ThreadPoolExecutor

        _ROW_POOL = (k, ThreadPoolExecutor(max_workers=k, thread_name_prefix="roacompare-rows"))
    return _ROW_POOL[1]


def _serial() -> bool:
    return _ROW_WORKERS <= 1 or getattr(_ON_ONE, "on", False)


def row_parallel(fn, n_rows: int) -> None:
    """``fn(start, stop)`` over contiguous ranges covering ``range(n_rows)``, on the
    current worker threads (:func:`cpu_threads`) when every range gets at least
    :data:`ROW_PART_MIN` rows (about: a range starts at a multiple of :data:`ROW_ALIGN`),
    else once on the calling thread (always inside :func:`each_on_a_thread`, whose
    items already share the threads). ``fn`` must treat rows
    independently and write only its own rows (numpy releases the GIL in its array
    loops and BLAS calls); numpy's error state is per thread, so ``fn`` sets its own."""
    k = 1 if _serial() else max(1, min(_ROW_WORKERS, n_rows // ROW_PART_MIN))
    if k == 1:
        fn(0, n_rows)
        return
    pool = _pool(k)
    edges = [0] + [n_rows * i // k // ROW_ALIGN * ROW_ALIGN for i in range(1, k)] + [n_rows]
    parts = [pool.submit(fn, a, b) for a, b in zip(edges[:-1], edges[1:])]
    for part in parts:
        part.result()


def worker_threads() -> int:
    """The threads :func:`each_on_a_thread` would share items between now (1 outside an
    estimate's :func:`cpu_threads`, or inside an item)."""
    return 1 if _serial() else _ROW_WORKERS


def each_on_a_thread(fn, items, rows: int) -> list:
    """``[fn(item) for item in items]``, the items shared between the current worker
    threads (:func:`cpu_threads`), each call on one thread (its :func:`row_parallel`
    calls stay there, and torch gets one thread meanwhile, in each item too: its
    products do not depend on the threads either): for independent items whose work has
    serial parts that row splitting leaves on one core (the small steps of a training,
    a certificate's sorting and masking: the estimator trains a batch's gains in parts
    this way).

    ``rows``: the rows of an item's largest :func:`row_parallel` call. Items share the
    threads only where that call would have been split between them (below, the
    threads' handoffs and the GIL cost more than they save), else they run in order on
    the calling thread, as they do with one worker or inside another item. A single item
    where the call is split runs on the calling thread, its :func:`row_parallel` calls
    shared between the threads and torch on one thread: torch's own threads, which wait
    for work by spinning, and the row threads would take each other's cores. A call
    computes what it computes alone (rows do not depend on the threads, see
    :func:`cpu_threads`); the first exception, in item order, is raised once every call
    has ended. (Timings: benchmarks/README.md.)"""
    items = list(items)
    if _serial() or rows < 2 * ROW_PART_MIN:
        return [fn(item) for item in items]

    def one(item):
        _ON_ONE.on = True
        torch.set_num_threads(1)  # OpenMP's thread count is per calling thread: here too
        try:
            return fn(item)
        finally:
            _ON_ONE.on = False

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if len(items) < 2:
            return [fn(item) for item in items]
        pool = _pool(_ROW_WORKERS)
        futures = [pool.submit(one, item) for item in items]
        errors = [f.exception() for f in futures]
    finally:
        torch.set_num_threads(old)
    for e in errors:
        if e is not None:
            raise e
    return [f.result() for f in futures]


def _numpy_tanh_dispatch() -> dict:
    """numpy's tanh loop per dtype on this CPU ("float64": "X86_V4", ...), from numpy's
    own dispatch report (``numpy.lib.introspect``, numpy >= 2.0; empty before)."""
    try:
        from numpy.lib.introspect import opt_func_info

        info = opt_func_info(func_name="^tanh$").get("tanh", {})
    except Exception:  # numpy < 2.0, or a report in another form
        return {}
    return {name: str(info.get(sig, {}).get("current", "")) for name, sig in (("float64", "dd"), ("float32", "ff"))}


#: Whether tanh on the CPU is numpy's (else torch's), per dtype name: numpy's where its
#: loops are the faster (AVX-512, and any target not measured), torch's where numpy
#: dispatches to its slower AVX2 (X86_V3) loops (timings: benchmarks/README.md). The
#: choice follows numpy's dispatch target, not a timing, so it is fixed for a machine and
#: a numpy build: an estimate's last bits, which already depend on the CPU (BLAS kernels,
#: tanh loops), stay a function of its inputs there. Both give a value's tanh whatever its
#: position in the array or the threads (tests/test_neural_training.py).
NUMPY_TANH = {name: not target.startswith("X86_V3") for name, target in _numpy_tanh_dispatch().items()}

#: torch's tanh on numpy arrays in blocks of this many values: below torch's grain size
#: (32768), so a block runs on the calling thread (a row-parallel part's) alone.
_TORCH_TANH_BLOCK = 16384


_DTYPE_NAMES = {
    torch.float64: "float64",
    torch.float32: "float32",
    np.dtype(np.float64): "float64",
    np.dtype(np.float32): "float32",
}


def _numpy_tanh(dtype) -> bool:
    # a torch or numpy dtype; looked up per layer call, so by the dtype object, not its text
    return NUMPY_TANH.get(_DTYPE_NAMES.get(dtype), True)


class _CpuTanh(torch.autograd.Function):
    """tanh of a CPU tensor by numpy where numpy's is the faster (:data:`NUMPY_TANH`),
    differentiated by torch's own tanh backward; tanh is most of a training step's
    forward pass."""

    @staticmethod
    def forward(ctx, x):
        y = torch.from_numpy(np.tanh(x.detach().numpy()))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def _phi_sq(z, Ws, act):
    if act is torch.tanh and z.device.type == "cpu" and _numpy_tanh(z.dtype):
        act = _CpuTanh.apply
    for W in Ws:
        z = act(z @ W.transpose(-1, -2))
    return (z * z).sum(-1)


class Parametrization:
    """The networks of G gains at once: phi with layer widths ``dims`` (the state
    dimension first), weights stacked along a leading gain axis.

    Parameters
    ----------
    config : NeuralConfig
    n_states : int
    scale : array (n,)
        The domain scale; phi acts on ``x / scale``.
    device : torch.device
    dtype : {"float64", "float32"}, optional
        The dtype of the parameters and of every evaluation; the configuration's training
        dtype when omitted (certification uses "float64").
    """

    def __init__(self, config: NeuralConfig, n_states: int, scale, device, dtype: str | None = None):
        self.eps = float(config.eps)
        self.dims = (n_states,) + config.layers
        self.act = _ACTIVATIONS[config.activation]
        self.dtype = _DTYPES[config.dtype if dtype is None else dtype]
        self.device = device
        self.chunk = int(config.eval_chunk)
        self.inv_scale = self.tensor(1.0 / np.asarray(scale, float))
        self._eye = {}  # d -> eps I (d, d)

    def tensor(self, a) -> torch.Tensor:
        return torch.as_tensor(np.array(a, dtype=float), dtype=self.dtype, device=self.device)

    def initial(self, G: int, seed: int) -> list[torch.Tensor]:
        """Xavier-uniform free parameters, the same for every gain (one seeded draw)."""
        gen = torch.Generator().manual_seed(int(seed))
        params = []
        for d_in, d_out in zip(self.dims[:-1], self.dims[1:]):
            h = (d_in + 2) // 2  # ceil((d_in + 1) / 2)
            shapes = [(h, d_in)] + ([(d_out - d_in, d_in)] if d_out > d_in else [])
            for shp in shapes:
                bound = math.sqrt(6.0 / (shp[0] + shp[1]))
                w = (torch.rand(shp, generator=gen, dtype=torch.float64) * 2 - 1) * bound
                params.append(w.to(self.dtype).to(self.device).expand(G, *shp).clone())
        return params

    def stack(self, weights: list[list[np.ndarray]]) -> list[torch.Tensor]:
        """Free parameters from one cached weight list per gain (converted to this
        parametrization's dtype: float32 weights are exactly representable in float64)."""
        return [self.tensor(np.stack([w[j] for w in weights])) for j in range(len(weights[0]))]

    def _eps_eye(self, d):
        if d not in self._eye:
            self._eye[d] = self.eps * torch.eye(d, dtype=self.dtype, device=self.device)
        return self._eye[d]

    def kernels(self, params) -> list[torch.Tensor]:
        """Layer weights W (G, d_out, d_in) from the free parameters: ``G1^T G1 + eps I``
        has full rank, so phi has a trivial nullspace and V is positive definite."""
        Ws, j = [], 0
        for d_in, d_out in zip(self.dims[:-1], self.dims[1:]):
            A = params[j]
            j += 1
            W = A.transpose(-1, -2) @ A + self._eps_eye(d_in)
            if d_out > d_in:
                W = torch.cat([W, params[j]], dim=-2)
                j += 1
            Ws.append(W)
        return Ws

    def forward(self, Ws, x) -> torch.Tensor:
        """V at states x (G, B, n) (or (B, n), shared), returns (G, B)."""
        return _phi_sq(x * self.inv_scale, Ws, self.act)

    def function(self, Ws, g: int) -> NetworkFunction:
        """The numpy V of gain g's network (sharing its weights, not copying them)."""
        return NetworkFunction([W[g].detach() for W in Ws], self.inv_scale, self.act, self.chunk)


def _np_leaky_relu(z, out):
    # torch's leaky_relu, negative slope 0.01: z for z > 0, else 0.01 z
    return np.multiply(z, np.where(z > 0, 1.0, 0.01).astype(z.dtype), out=out)


def _np_tanh(z, out):
    # numpy's tanh, or torch's on the same memory (:data:`NUMPY_TANH`); z, out C-contiguous
    if _numpy_tanh(z.dtype):
        return np.tanh(z, out=out)
    if not (z.flags.c_contiguous and out.flags.c_contiguous):
        out[...] = torch.tanh(torch.from_numpy(np.ascontiguousarray(z))).numpy()
        return out
    src, dst = torch.from_numpy(z.reshape(-1)), torch.from_numpy(out.reshape(-1))
    for s in range(0, len(src), _TORCH_TANH_BLOCK):
        torch.tanh(src[s : s + _TORCH_TANH_BLOCK], out=dst[s : s + _TORCH_TANH_BLOCK])
    return out


_NP_ACTIVATIONS = {torch.tanh: _np_tanh, torch.nn.functional.leaky_relu: _np_leaky_relu}


class NetworkFunction:
    """numpy ``V(x)`` (..., n) -> (...) of one network, evaluated in chunks of ``chunk``
    states in the weights' dtype: on the CPU by numpy (tanh by numpy's or torch's,
    :data:`NUMPY_TANH`; V on the grid is the certifier's main cost), the
    rows shared between an estimate's threads (:func:`row_parallel`), on another device
    by torch there; :meth:`gradient` by autograd."""

    def __init__(self, weights, inv_scale, act, chunk):
        self.weights = weights
        self.inv_scale = inv_scale
        self.act = act
        self.chunk = max(ROW_ALIGN, int(chunk) // ROW_ALIGN * ROW_ALIGN)  # calls start aligned
        self._enclosure = None
        self._numpy = None

    def _numpy_weights(self):
        if self._numpy is None:
            self._numpy = ([w.detach().numpy().T for w in self.weights], self.inv_scale.detach().numpy())
        return self._numpy

    def _evaluate(self, x, grad):
        x = np.asarray(x, float)
        shape = x.shape
        x2 = x.reshape(-1, shape[-1])
        out = np.empty(x2.shape if grad else len(x2))
        if not grad and self.inv_scale.device.type == "cpu":
            WT, inv_scale = self._numpy_weights()
            act = _NP_ACTIVATIONS[self.act]

            def rows(a, b):
                # a diverged network's V is NaN or inf: its callers test V for that
                with np.errstate(invalid="ignore", over="ignore"):
                    for s in range(a, b, self.chunk):
                        e = min(b, s + self.chunk)
                        z = x2[s:e].astype(inv_scale.dtype) * inv_scale
                        for W in WT:
                            z = z @ W
                            act(z, z)
                        out[s:e] = np.einsum("ij,ij->i", z, z)

            with one_blas_thread():
                row_parallel(rows, len(x2))
            return out.reshape(shape[:-1])
        for s in range(0, len(x2), self.chunk):
            xt = torch.tensor(x2[s : s + self.chunk], dtype=self.inv_scale.dtype, device=self.inv_scale.device)
            if grad:
                xt.requires_grad_(True)
                with torch.enable_grad():
                    (v,) = torch.autograd.grad(_phi_sq(xt * self.inv_scale, self.weights, self.act).sum(), xt)
            else:
                with torch.no_grad():
                    v = _phi_sq(xt * self.inv_scale, self.weights, self.act)
            out[s : s + self.chunk] = v.cpu().numpy()
        return out.reshape(shape if grad else shape[:-1])

    def __call__(self, x) -> np.ndarray:
        return self._evaluate(x, grad=False)

    def gradient(self, x) -> np.ndarray:
        """grad V at states (..., n), same shape."""
        return self._evaluate(x, grad=True)

    # -- rigorous enclosures over boxes (the verified certifier's hooks) ----------------
    def _enclosures(self) -> _Enclosure:
        if self._enclosure is None:
            if self.act is not torch.tanh:
                raise VerificationUnavailable(
                    "certifier mode 'verified' needs the Hessian of V enclosed over boxes, which the "
                    "network provides for activation 'tanh' only (leaky_relu has kinks: no Hessian)"
                )
            self._enclosure = _Enclosure(
                [w.detach().cpu().numpy() for w in self.weights], self.inv_scale.detach().cpu().numpy()
            )
        return self._enclosure

    def enclose(self, lo, hi):
        """Rigorous ``(vlo, vhi)`` (M,) of V over the boxes ``[lo, hi]`` (M, n) (see
        :class:`_Enclosure`): every real V(x), x in a box, lies in its bounds."""
        return self._enclosures().enclose(lo, hi)

    def gradient_enclose(self, lo, hi):
        """Rigorous bounds (M, n) of grad V over the boxes; exactly 0 at the point 0."""
        return self._enclosures().gradient_enclose(lo, hi)

    def hessian_enclose(self, lo, hi):
        """Rigorous bounds (M, n, n) of the Hessian of V over the boxes."""
        return self._enclosures().hessian_enclose(lo, hi)


def lyapunov_function(kernels, config: NeuralConfig, scale) -> NetworkFunction:
    """The estimate's V of one trained network from its layer weights (numpy, d_out x
    d_in), evaluated on the CPU in float64 whatever the training dtype (the V the
    certificate is about); ``V.kernels`` are read-only copies of those weights."""
    p = Parametrization(config, len(np.atleast_1d(scale)), scale, torch.device("cpu"), dtype="float64")
    frozen = [np.array(k, dtype=float) for k in kernels]
    for k in frozen:
        k.setflags(write=False)
    V = NetworkFunction([p.tensor(k) for k in frozen], p.inv_scale, p.act, p.chunk)
    V.kernels = frozen
    return V


# ======================================================================================
# Rigorous enclosures over boxes: the hooks of the ``verified`` certifier
# ======================================================================================
#
# Centre-radius arithmetic (:mod:`roacompare.interval`'s form and rounding argument, which
# docs/certifier_arithmetic.md relates to the endpoint intervals): every quantity over a
# box is a pair (c, r). Each layer computes its centres in round-to-nearest and widens
# every output radius once (:func:`cr_matmul`, :func:`cr_widen`) with delta =
# ``cr_delta`` of the widest layer: an output is a sum over a layer's inputs, or of at
# most 15 Faa di Bruno terms, or of 8 Leibniz products summed over a layer's units, each
# term a product of at most five stored numbers, so within the 32 k + 504 terms that
# delta covers. tanh is :mod:`roacompare.interval`'s (numpy's, widened by ``REL``); its
# derivatives tanh^(j), polynomials in y = tanh (``_SIGMA``), are ranged from the
# enclosure of y exactly (ends and interior critical points) and widened by 2**-40
# absolute (their float evaluation errs by less than 200 u for |y| <= 1). Conversions
# between bounds and centre-radius step outward by ``STEP`` relative plus ``ETA``
# (:func:`cr_from_bounds`, :func:`cr_to_bounds`, :func:`step_down`, :func:`step_up`).

_ABS = 2.0**-40  # absolute widening of tanh^(j)(a) ranged from y = tanh(a)


def _set_partitions(elems):
    """Every partition of the list ``elems`` into non-empty blocks."""
    if not elems:
        yield []
        return
    first, rest = elems[0], elems[1:]
    for p in _set_partitions(rest):
        yield [[first]] + p
        for i in range(len(p)):
            yield p[:i] + [[first] + p[i]] + p[i + 1 :]


def _multi_indices(n, order):
    """The derivative rows: (), (i,), (i, j) i <= j, (i, j, k) i <= j <= k, ... by degree."""
    rows = [()]
    for deg in range(1, order + 1):
        rows += list(itertools.combinations_with_replacement(range(n), deg))
    return rows


def _real_roots(coefs):
    r = np.roots(coefs)
    return [float(x.real) for x in r if abs(x.imag) < 1e-9 and -1.0 <= x.real <= 1.0]


#: tanh^(j)(a), j = 1..4, as polynomials in y = tanh(a) (numpy order, highest power
#: first): tanh' = 1 - y^2 and d/da p(y) = p'(y) (1 - y^2).
_SIGMA = [np.array([-1.0, 0.0, 1.0])]
for _ in range(3):
    _SIGMA.append(np.polymul(np.polyder(_SIGMA[-1]), _SIGMA[0]))
#: their critical points in [-1, 1]
_SIGMA_CRIT = [_real_roots(np.polyder(c)) for c in _SIGMA]
MAX_ORDER = 4


def _sigma_range(j, ylo, yhi):
    """Enclosure [lo, hi] of tanh^(j)(a) over the a whose tanh lies in [ylo, yhi]: the
    polynomial's values at the ends and at its critical points inside (one near an end is
    taken in too: a larger range is still a range), widened by _ABS."""
    c = _SIGMA[j - 1]
    a, b = np.polyval(c, ylo), np.polyval(c, yhi)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    for y in _SIGMA_CRIT[j - 1]:
        near = (ylo <= y + 1e-9) & (yhi >= y - 1e-9)
        if near.any():
            v = float(np.polyval(c, y))
            lo = np.where(near, np.minimum(lo, v), lo)
            hi = np.where(near, np.maximum(hi, v), hi)
    return lo - _ABS, hi + _ABS


class _Enclosure:
    """Forward-mode centre-radius propagation of phi and its derivatives up to order 4
    (with respect to z = x * inv_scale) through the tanh layers, V = |phi|^2 assembled
    from them, and the enclosure hooks of the verified certifier built on those (see the
    comment above for the rounding). Boxes are processed in chunks so that memory stays
    bounded.

    Layout: the unit axis last, the derivative rows (:func:`_multi_indices`) before it, so
    that each layer is one matrix product per chunk: (M, q, d), q the number of rows up
    to the order. A layer ``h' = tanh(W h)`` maps the rows by Faa di Bruno's formula: with
    a = W h, y_t = sum over the set partitions pi of t's positions of
    ``tanh^(|pi|)(a) prod_{B in pi} a_B`` (y_i = s1 a_i, y_ij = s1 a_ij + s2 a_i a_j, ...),
    the tanh derivatives enclosed over a's interval; V = sum phi^2 by Leibniz's rule,
    V_t = 2 sum over the subsets S of t's positions holding the first of phi_S phi_(t-S).
    """

    #: Largest box width (in z) that :meth:`enclose` evaluates directly; wider boxes are
    #: cut into pieces and their lower bound refined by bisection (the containment bound
    #: of the certifier is V's minimum over whole faces of the domain).
    MAX_WIDTH = 1.0 / 16
    #: Pieces of the bisection of wide boxes (at most), and its rounds.
    MAX_PIECES = 1 << 15
    #: A box that would be cut into more pieces of MAX_WIDTH than this gets the trivial
    #: enclosure [0, d_out] (a face of a 5-state domain is 32^4 pieces: still cut).
    MAX_CUT = 1 << 22
    ROUNDS = 24
    #: Boxes narrower than this (relative) are enclosed by the natural extension alone.
    POINT = 2.0**-40

    def __init__(self, weights, inv_scale):
        self.Wt = [np.ascontiguousarray(np.array(w, dtype=np.float64).T) for w in weights]
        self.absWt = [np.abs(w) for w in self.Wt]
        self.s = np.array(inv_scale, dtype=np.float64).reshape(-1)
        self.n = n = self.Wt[0].shape[0]
        if self.s.shape != (n,) or not np.all(self.s > 0) or not np.all(np.isfinite(self.s)):
            raise ValueError("the enclosures need a positive, finite input scaling per state")
        dmax = max(max(w.shape) for w in self.Wt)
        self.delta = cr_delta(dmax)
        self.rows = rows = _multi_indices(n, MAX_ORDER)
        self.row = row = {t: k for k, t in enumerate(rows)}
        self.q = [sum(1 for t in rows if len(t) <= o) for o in range(MAX_ORDER + 1)]
        by = {g: [t for t in rows if len(t) == g] for g in range(1, MAX_ORDER + 1)}
        # Faa di Bruno: per degree g >= 2 and block count b >= 2, the factor rows of every
        # term, (R_g * count, b), grouped by target row (count terms each)
        self.faa = {}
        for g in range(2, MAX_ORDER + 1):
            parts = [p for p in _set_partitions(list(range(g))) if len(p) >= 2]
            for b in sorted({len(p) for p in parts}):
                pb = [p for p in parts if len(p) == b]
                F = [[row[tuple(sorted(t[x] for x in block))] for block in p] for t in by[g] for p in pb]
                self.faa[g, b] = (np.array(F), len(pb))
        # Leibniz: per degree g, the (A, B) row pairs of every row of V, (R_g, 2^(g-1))
        self.leibniz = {}
        for g in range(1, MAX_ORDER + 1):
            A, B = [], []
            for t in by[g]:
                a_, b_ = [], []
                for size in range(g):
                    for rest in itertools.combinations(range(1, g), size):
                        S = (0,) + rest
                        a_.append(row[tuple(t[x] for x in S)])
                        b_.append(row[tuple(t[x] for x in range(g) if x not in S)])
                A.append(a_)
                B.append(b_)
            self.leibniz[g] = (np.array(A), np.array(B))
        # d/dz_k of row t: row of sorted(t + (k,)), as derivative-array columns (row - 1)
        self.up = {
            g: np.array([[row[tuple(sorted(t + (k,)))] - 1 for k in range(n)] for t in by[g]])
            for g in range(1, MAX_ORDER)
        }
        self.budget = 1 << 18  # float64 elements per array of a chunk

    # -- inputs -------------------------------------------------------------------------
    def boxes(self, lo, hi):
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        lo, hi = np.broadcast_arrays(lo, hi)
        if lo.shape[-1:] != (self.n,):
            raise ValueError(f"boxes must have shape (M, {self.n}), got {lo.shape}")
        shape = lo.shape[:-1]
        lo, hi = lo.reshape(-1, self.n), hi.reshape(-1, self.n)
        if np.any(~(lo <= hi)):
            raise ValueError("every box needs lo <= hi (and no NaN)")
        return lo, hi, shape

    def z_cr(self, lo, hi):
        """The boxes in z = x * inv_scale (products rounded outward) as centre-radius, and
        as bounds; exact (radius 0) along a coordinate where the box is the point 0."""
        zlo, zhi = lo * self.s, hi * self.s
        exact = (zlo == zhi) & (zlo == 0)
        zlo = np.where(exact, zlo, step_down(zlo))
        zhi = np.where(exact, zhi, step_up(zhi))
        zc, zr = cr_from_bounds(zlo, zhi)
        return np.where(exact, 0.0, zc), np.where(exact, 0.0, zr), zlo, zhi

    # -- propagation --------------------------------------------------------------------
    def _layer(self, l, S_c, S_r, order):
        """One layer on the stacked rows: (M, q, d_in) -> (M, q, d_out)."""
        d = self.delta
        M, q, _ = S_c.shape
        Bc, Br = cr_matmul(S_c, S_r, self.Wt[l], d, self.absWt[l])
        y = np.tanh(Interval(*cr_to_bounds(Bc[:, 0], Br[:, 0])))
        ylo, yhi = y.lo, y.hi
        yc, yr = cr_from_bounds(ylo, yhi)
        if order == 0:
            return yc[:, None], yr[:, None]
        sig = [None] + [
            tuple(a[:, None] for a in cr_from_bounds(*_sigma_range(j, ylo, yhi))) for j in range(1, order + 1)
        ]
        n1 = 1 + self.n
        # the Faa di Bruno terms with two or more blocks, from the pre-activation rows
        # (before they are scaled in place below): centre, radius, sum of |terms|
        if order >= 2:
            Ec = np.zeros((M, q - n1, Bc.shape[2]))
            Er, Em = np.zeros_like(Ec), np.zeros_like(Ec)
            for g in range(2, order + 1):
                rows = slice(self.q[g - 1] - n1, self.q[g] - n1)
                R = rows.stop - rows.start
                for b in range(2, g + 1):
                    F, count = self.faa[g, b]
                    pc, pr = Bc[:, F[:, 0]], Br[:, F[:, 0]]
                    for f in range(1, b):
                        pc, pr = cr_mul(pc, pr, Bc[:, F[:, f]], Br[:, F[:, f]])
                    # tanh^(b) times the sum of the row's products (count of them): its
                    # rounding is within |tanh^(b)| times the sum of |products|
                    shape = (M, R, count, -1)
                    sc, sr = sig[b]
                    if count > 1:
                        pm = np.abs(pc).reshape(shape).sum(axis=2)
                        pc, pr = pc.reshape(shape).sum(axis=2), pr.reshape(shape).sum(axis=2)
                    else:
                        pc, pr = pc.reshape(M, R, -1), pr.reshape(M, R, -1)
                        pm = np.abs(pc)
                    tc, tr = cr_mul(sc, sr, pc, pr)
                    Ec[:, rows] += tc
                    Er[:, rows] += tr
                    pm *= np.abs(sc) + sr
                    Em[:, rows] += pm
        # every derivative row times s1, in place
        c1, r1 = sig[1]
        c1 = np.abs(c1)  # (c1 >= 0 already: tanh' >= 0 up to _ABS)
        Dc, Dr = cr_mul(c1, r1, Bc[:, 1:], Br[:, 1:], out=(Bc[:, 1:], Br[:, 1:]))
        m = np.abs(Dc)  # the sum of |terms| of each centre
        if order >= 2:
            m[:, n1 - 1 :] += Em
            Dc[:, n1 - 1 :] += Ec
            Dr[:, n1 - 1 :] += Er
        cr_widen(Dr, m, d, overwrite=True)
        Bc[:, 0], Br[:, 0] = yc, yr
        return Bc, Br

    def _phi(self, zc, zr, order):
        """phi and its derivative rows up to ``order`` over the z boxes (zc, zr)."""
        M, n = zc.shape
        S_c = np.zeros((M, self.q[order], n))
        S_r = np.zeros_like(S_c)
        S_c[:, 0], S_r[:, 0] = zc, zr
        if order >= 1:
            S_c[:, 1 : 1 + n] = np.eye(n)
        for l in range(len(self.Wt)):
            S_c, S_r = self._layer(l, S_c, S_r, order)
        return S_c, S_r

    def _chunks(self, M, order):
        dmax = max(w.shape[1] for w in self.Wt)
        size = max(32, self.budget // (self.q[order] * dmax))
        return [slice(s, min(s + size, M)) for s in range(0, M, size)]

    def _square_sum(self, pc, pr):
        a = np.maximum(np.abs(pc) - pr, 0.0)
        b = np.abs(pc) + pr
        lo = np.sum(a * a, axis=-1) * (1.0 - self.delta) - ETA
        hi = np.sum(b * b, axis=-1) * (1.0 + self.delta) + ETA
        return np.maximum(lo, 0.0), hi

    def derivatives(self, zc, zr, order):
        """Over the z boxes (M, n): V's bounds (natural extension) and V's derivative rows
        1 .. q-1 (:func:`_multi_indices`, degree <= ``order``) as centre-radius (M, q - 1)."""
        M = len(zc)
        vlo, vhi = np.empty(M), np.empty(M)
        q = self.q[order]
        dc, dr = np.empty((M, q - 1)), np.empty((M, q - 1))
        for sl in self._chunks(M, order):
            S_c, S_r = self._phi(zc[sl], zr[sl], order)
            m_ = len(S_c)
            vlo[sl], vhi[sl] = self._square_sum(S_c[:, 0], S_r[:, 0])
            for g in range(1, order + 1):
                A, B = self.leibniz[g]
                R = A.shape[0]
                pc, pr = cr_mul(S_c[:, A.ravel()], S_r[:, A.ravel()], S_c[:, B.ravel()], S_r[:, B.ravel()])
                m = np.abs(pc).reshape(m_, R, -1).sum(axis=-1)
                cols = slice(self.q[g - 1] - 1, self.q[g] - 1)
                dc[sl, cols] = 2.0 * pc.reshape(m_, R, -1).sum(axis=-1)
                dr[sl, cols] = 2.0 * cr_widen(pr.reshape(m_, R, -1).sum(axis=-1), m, self.delta)
        return vlo, vhi, dc, dr

    def _value(self, zc, zr):
        vlo, vhi = np.empty(len(zc)), np.empty(len(zc))
        for sl in self._chunks(len(zc), 0):
            S_c, S_r = self._phi(zc[sl], zr[sl], 0)
            vlo[sl], vhi[sl] = self._square_sum(S_c[:, 0], S_r[:, 0])
        return vlo, vhi

    def _point(self, zc, zr):
        return np.all(zr <= self.POINT * np.maximum(np.abs(zc), 1.0), axis=-1)

    def _centred(self, zc, zr, g, second=None):
        """Degree-``g`` derivative rows of V over the z boxes as centre-radius: the natural
        extension intersected with a Taylor form about the centre z_c with w = Z - z_c,
        first order ``D(z_c) + sum_k D_k(Z) w_k`` or, for the boxes in ``second``,
        second order ``D(z_c) + sum_k D_k(z_c) w_k + 1/2 sum_kl D_kl(Z) w_k w_l`` (its
        excess of third order in the width; about the origin, where the odd derivatives
        of the even V vanish, the first-order term is nearly 0 too)."""
        M, n = zc.shape
        cols = slice(self.q[g - 1] - 1, self.q[g] - 1)
        R = cols.stop - cols.start
        out_c, out_r = np.empty((M, R)), np.empty((M, R))
        point = self._point(zc, zr)
        if point.any():
            _, _, dc, dr = self.derivatives(zc[point], zr[point], g)
            out_c[point], out_r[point] = dc[:, cols], dr[:, cols]
        second = np.zeros(M, bool) if second is None else second & ~point
        for kind in (1, 2):
            sel = ~point & (second if kind == 2 else ~second)
            if not sel.any():
                continue
            bc, br = zc[sel], zr[sel]
            _, _, dc, dr = self.derivatives(bc, br, g + kind)  # over the box
            _, _, cc, cr = self.derivatives(bc, np.zeros_like(bc), g + kind - 1)  # at z_c
            mag = lambda c_, r_, idx: np.abs(c_[:, idx]) + r_[:, idx]  # noqa: E731
            up = self.up[g]  # (R, n)
            if kind == 1:
                spread = np.sum(mag(dc, dr, up) * br[:, None, :], axis=-1)
            else:
                spread = np.sum(mag(cc, cr, up) * br[:, None, :], axis=-1)
                up2 = self.up[g + 1][up - (self.q[g] - 1)]  # (R, n, n)
                quad = np.sum(mag(dc, dr, up2) * br[:, None, :, None] * br[:, None, None, :], axis=(-1, -2))
                spread += 0.5 * quad
            spread *= 1.0 + self.delta
            spread += ETA
            rad = cr[:, cols] + spread
            rad *= 1.0 + STEP  # the sum's rounding
            nc, nr = dc[:, cols], dr[:, cols]
            lo = np.maximum(step_down(cc[:, cols] - rad), step_down(nc - nr))
            hi = np.minimum(step_up(cc[:, cols] + rad), step_up(nc + nr))
            out_c[sel], out_r[sel] = cr_from_bounds(lo, hi)
        return out_c, out_r

    # -- the hooks ------------------------------------------------------------------------
    def _small(self, zc, zr):
        """(vlo, vhi, v_centre_hi) of V over boxes: the natural extension intersected with
        the mean-value form V(z_c) + grad V(Z) . (Z - z_c)."""
        M = len(zc)
        vlo, vhi, ctr_hi = np.empty(M), np.empty(M), np.empty(M)
        point = self._point(zc, zr)
        if point.any():
            vlo[point], vhi[point] = self._value(zc[point], zr[point])
            ctr_hi[point] = vhi[point]
        box = ~point
        if box.any():
            bc, br = zc[box], zr[box]
            nlo, nhi, gc, gr = self.derivatives(bc, br, 1)
            clo, chi = self._value(bc, np.zeros_like(bc))
            spread = np.sum((np.abs(gc) + gr) * br, axis=-1) * (1.0 + self.delta) + ETA
            vlo[box] = np.maximum(np.maximum(nlo, step_down(clo - spread)), 0.0)
            vhi[box] = np.minimum(nhi, step_up(chi + spread))
            ctr_hi[box] = chi
        return vlo, vhi, ctr_hi

    def enclose(self, lo, hi):
        lo, hi, shape = self.boxes(lo, hi)
        zc, zr, zlo, zhi = self.z_cr(lo, hi)
        vlo, vhi = np.empty(len(lo)), np.empty(len(lo))
        with np.errstate(over="ignore", invalid="ignore"):
            width = zhi - zlo
            wide = np.max(width, axis=-1) > self.MAX_WIDTH if len(lo) else np.zeros(0, bool)
            # boxes too wide to cut into MAX_CUT pieces (or reaching infinity): V =
            # |phi|^2 with |tanh| < 1 lies in [0, d_out] everywhere
            pieces = np.prod(np.ceil(np.minimum(width, 1e300) / self.MAX_WIDTH), axis=-1)
            huge = ~(np.isfinite(zlo) & np.isfinite(zhi) & np.isfinite(zc) & np.isfinite(zr)).all(axis=-1) | ~(
                pieces <= self.MAX_CUT
            )
        wide &= ~huge
        small = ~wide & ~huge
        if small.any():
            vlo[small], vhi[small], _ = self._small(zc[small], zr[small])
        if wide.any():
            vlo[wide], vhi[wide] = self._wide(zlo[wide], zhi[wide])
        vlo[huge], vhi[huge] = 0.0, float(self.Wt[-1].shape[1])
        origin = np.all((lo == 0) & (hi == 0), axis=-1)
        vlo[origin], vhi[origin] = 0.0, 0.0  # V(0) = |phi(0)|^2 = 0 exactly (phi odd)
        return vlo.reshape(shape), vhi.reshape(shape)

    def _wide(self, zlo, zhi):
        """Wide z boxes: cut into pieces of width <= MAX_WIDTH (the upper bound: the
        largest piece bound), then the lower bound refined by bisecting the pieces that
        could hold a value below the least centre value found (branch and bound)."""
        B, n = zlo.shape
        vlo, vhi = np.full(B, np.inf), np.full(B, -np.inf)
        owner, plo, phi = [], [], []
        for b in range(B):
            k = np.maximum(np.ceil((zhi[b] - zlo[b]) / self.MAX_WIDTH), 1).astype(int)
            edges = [
                np.concatenate(
                    [[zlo[b, i]], zlo[b, i] + (zhi[b, i] - zlo[b, i]) * np.arange(1, k[i]) / k[i], [zhi[b, i]]]
                )
                for i in range(n)
            ]
            idx = np.stack(np.meshgrid(*[np.arange(ki) for ki in k], indexing="ij"), -1).reshape(-1, n)
            plo.append(np.stack([edges[i][idx[:, i]] for i in range(n)], -1))
            phi.append(np.stack([edges[i][idx[:, i] + 1] for i in range(n)], -1))
            owner.append(np.full(len(idx), b))
        owner, plo, phi = np.concatenate(owner), np.concatenate(plo), np.concatenate(phi)
        lo_p, hi_p, ctr = self._small(*cr_from_bounds(plo, phi))
        np.maximum.at(vhi, owner, hi_p)
        best = np.full(B, np.inf)
        np.minimum.at(best, owner, ctr)
        for _ in range(self.ROUNDS):
            live = lo_p < (best - 1e-6 * np.abs(best))[owner]
            np.minimum.at(vlo, owner[~live], lo_p[~live])
            owner, plo, phi, lo_p = owner[live], plo[live], phi[live], lo_p[live]
            if not len(owner) or 2 * len(owner) > self.MAX_PIECES:
                break
            # bisect each live piece along its widest axis
            owner = np.concatenate([owner, owner])
            plo, phi = bisect_widest(plo, phi)
            lo_p, _, ctr = self._small(*cr_from_bounds(plo, phi))
            np.minimum.at(best, owner, ctr)
        np.minimum.at(vlo, owner, lo_p)
        return vlo, vhi

    def gradient_enclose(self, lo, hi):
        lo, hi, shape = self.boxes(lo, hi)
        zc, zr, _, _ = self.z_cr(lo, hi)
        gc, gr = self._centred(zc, zr, 1)
        # grad_x V = inv_scale * grad_z V
        c = gc * self.s
        glo, ghi = cr_to_bounds(c, cr_widen(gr * self.s, np.abs(c), self.delta))
        origin = np.all((lo == 0) & (hi == 0), axis=-1)
        glo[origin], ghi[origin] = 0.0, 0.0  # grad V(0) = 2 J(0)^T phi(0) = 0 exactly
        return glo.reshape(shape + (self.n,)), ghi.reshape(shape + (self.n,))

    def hessian_enclose(self, lo, hi):
        lo, hi, shape = self.boxes(lo, hi)
        zc, zr, _, _ = self.z_cr(lo, hi)
        # the second-order form where the box holds the origin (the certifier's proof
        # there rests on it), the first-order one elsewhere
        hc, hr = self._centred(zc, zr, 2, second=np.all((lo <= 0) & (hi >= 0), axis=-1))
        # Hess_x V = diag(s) Hess_z V diag(s): two rounded scalings
        pairs = self.rows[self.q[1] : self.q[2]]
        si = self.s[[i for i, _ in pairs]]
        sj = self.s[[j for _, j in pairs]]
        c = hc * si
        r = cr_widen(hr * si, np.abs(c), self.delta)
        c2 = c * sj
        plo, phi = cr_to_bounds(c2, cr_widen(r * sj, np.abs(c2), self.delta))
        n = self.n
        Hlo, Hhi = np.empty((len(lo), n, n)), np.empty((len(lo), n, n))
        for p, (i, j) in enumerate(pairs):
            Hlo[:, i, j] = Hlo[:, j, i] = plo[:, p]
            Hhi[:, i, j] = Hhi[:, j, i] = phi[:, p]
        return Hlo.reshape(shape + (n, n)), Hhi.reshape(shape + (n, n))
