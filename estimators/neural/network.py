"""The Lyapunov network's parametrization and evaluation (torch).

:class:`Parametrization` maps free parameters, stacked along a leading gain axis, to layer
weights ``W = [G1^T G1 + eps I ; G2]`` and evaluates V on batches; :class:`NetworkFunction`
is the numpy V(x) (and grad V) of one network, used by the certifier during training and
as the estimate's ``lyapunov``. This module knows neither the training nor the certifier.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .config import ACTIVATIONS, DTYPES, NeuralConfig

__all__ = ["Parametrization", "NetworkFunction", "lyapunov_function", "resolve_device", "EVEN"]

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
            raise RuntimeError(f"estimator 'neural' was asked for device={device!r}, but torch "
                               f"{torch.__version__} sees no CUDA device; use device='cpu' or 'auto'")
        idx = int(device[5:]) if ":" in device else 0
        if idx >= torch.cuda.device_count():
            raise RuntimeError(f"device={device!r} requested but only {torch.cuda.device_count()} "
                               f"CUDA device(s) are visible")
    return torch.device(device)


def _phi_sq(z, Ws, act):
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

    def kernels(self, params) -> list[torch.Tensor]:
        """Layer weights W (G, d_out, d_in) from the free parameters: ``G1^T G1 + eps I``
        has full rank, so phi has a trivial nullspace and V is positive definite."""
        Ws, j = [], 0
        for d_in, d_out in zip(self.dims[:-1], self.dims[1:]):
            A = params[j]
            j += 1
            W = A.transpose(-1, -2) @ A + self.eps * torch.eye(d_in, dtype=self.dtype, device=self.device)
            if d_out > d_in:
                W = torch.cat([W, params[j]], dim=-2)
                j += 1
            Ws.append(W)
        return Ws

    def forward(self, Ws, x) -> torch.Tensor:
        """V at states x (G, B, n) (or (B, n), shared), returns (G, B)."""
        return _phi_sq(x * self.inv_scale, Ws, self.act)

    def function(self, Ws, g: int) -> "NetworkFunction":
        """The numpy V of gain g's network (sharing its weights, not copying them)."""
        return NetworkFunction([W[g].detach() for W in Ws], self.inv_scale, self.act, self.chunk)


class NetworkFunction:
    """numpy ``V(x)`` (..., n) -> (...) of one network, evaluated in chunks of ``chunk``
    states on the weights' device and dtype; :meth:`gradient` by autograd."""

    def __init__(self, weights, inv_scale, act, chunk):
        self.weights = weights
        self.inv_scale = inv_scale
        self.act = act
        self.chunk = chunk

    def _evaluate(self, x, grad):
        x = np.asarray(x, float)
        shape = x.shape
        x2 = x.reshape(-1, shape[-1])
        out = np.empty(x2.shape if grad else len(x2))
        for s in range(0, len(x2), self.chunk):
            xt = torch.tensor(x2[s:s + self.chunk], dtype=self.inv_scale.dtype, device=self.inv_scale.device)
            if grad:
                xt.requires_grad_(True)
                with torch.enable_grad():
                    (v,) = torch.autograd.grad(_phi_sq(xt * self.inv_scale, self.weights, self.act).sum(), xt)
            else:
                with torch.no_grad():
                    v = _phi_sq(xt * self.inv_scale, self.weights, self.act)
            out[s:s + self.chunk] = v.cpu().numpy()
        return out.reshape(shape if grad else shape[:-1])

    def __call__(self, x) -> np.ndarray:
        return self._evaluate(x, grad=False)

    def gradient(self, x) -> np.ndarray:
        """grad V at states (..., n), same shape."""
        return self._evaluate(x, grad=True)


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
