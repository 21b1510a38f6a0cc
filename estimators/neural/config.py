"""The validated, frozen hyperparameters of the ``neural`` estimator.

:class:`NeuralConfig` checks every hyperparameter once, with the messages the estimator
raises, and is what the trainer reads. This module must not import torch: the estimator
validates its keyword arguments with it when it is constructed, and the registry lists and
constructs estimators on machines without torch.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from roacompare.plugin import check_count

__all__ = ["NeuralConfig", "ACTIVATIONS", "DTYPES", "PRETRAIN_TARGETS"]

#: Activation and dtype names (network.py maps them to torch).
ACTIVATIONS = ("tanh", "leaky_relu")
DTYPES = ("float64", "float32")
#: Pre-training targets (see the estimator's ``pretrain_target``).
PRETRAIN_TARGETS = ("reference", "lqr")


@dataclass(frozen=True)
class NeuralConfig:
    """Hyperparameters of :class:`~roacompare.estimators.neural.NeuralEstimator` (documented
    there, with their defaults: its signature is the one source of both), validated;
    ``layers`` normalized to a tuple of int.

    Raises
    ------
    ValueError
        A hyperparameter out of its range, naming it.
    """

    layers: tuple[int, ...]
    activation: str
    eps: float
    dtype: str
    initial_radius: float
    pretrain_target: str
    pretrain_steps: int
    pretrain_lr: float
    pretrain_batch: int
    outer_iters: int
    inner_steps: int
    lr: float
    batch_size: int
    level_multiplier: float
    horizon: int | None
    decrease_weight: float
    classifier_level: float | str
    boundary_outside: bool
    certifier: str
    keep: str
    warm_start: bool
    warm_radius: float
    warm_iters: int
    warm_patience: int | None
    warm_dtype: str
    cache_size: int
    seed: int
    device: str
    threads: int | str | None
    eval_chunk: int
    verify_budget: int

    def __post_init__(self):
        object.__setattr__(self, "layers", _layers(self.layers))
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; use one of {sorted(ACTIVATIONS)}")
        for name in ("dtype", "warm_dtype"):
            if getattr(self, name) not in DTYPES:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; use one of {sorted(DTYPES)}")
        _positive("eps", self.eps)
        _positive("initial_radius", self.initial_radius)
        if self.pretrain_target not in PRETRAIN_TARGETS:
            raise ValueError(f"unknown pretrain_target {self.pretrain_target!r}; use one of {list(PRETRAIN_TARGETS)}")
        check_count("pretrain_steps", self.pretrain_steps, minimum=0)
        _positive("pretrain_lr", self.pretrain_lr)
        check_count("pretrain_batch", self.pretrain_batch)
        check_count("outer_iters", self.outer_iters, minimum=0)
        check_count("inner_steps", self.inner_steps, minimum=0)
        _positive("lr", self.lr)
        check_count("batch_size", self.batch_size)
        _positive("level_multiplier", self.level_multiplier)
        if not self.level_multiplier > 1.0:
            raise ValueError(
                f"level_multiplier must be > 1 (the gap c_k < V <= alpha c_k is empty "
                f"otherwise), got {self.level_multiplier!r}"
            )
        if self.horizon is not None:
            check_count("horizon", self.horizon)
        _positive("decrease_weight", self.decrease_weight, allow_zero=True)
        c = self.classifier_level
        if not (c == "current" or _is_real(c) and c > 0):
            raise ValueError(f"classifier_level must be a positive number or 'current', got {c!r}")
        _flag("boundary_outside", self.boundary_outside)
        if self.keep not in ("best", "last"):
            raise ValueError(f"keep must be 'best' or 'last', got {self.keep!r}")
        _flag("warm_start", self.warm_start)
        _positive("warm_radius", self.warm_radius, allow_zero=True)
        check_count("warm_iters", self.warm_iters, minimum=0)
        if self.warm_patience is not None:
            check_count("warm_patience", self.warm_patience)
        check_count("cache_size", self.cache_size, minimum=0)
        check_count("seed", self.seed, 0)
        _check_device_name(self.device)
        if self.threads is not None and self.threads != "auto":
            if isinstance(self.threads, str):
                raise ValueError(f"threads must be a positive integer, 'auto' or None, got {self.threads!r}")
            check_count("threads", self.threads)
        check_count("eval_chunk", self.eval_chunk)
        check_count("verify_budget", self.verify_budget)


def _layers(layers) -> tuple[int, ...]:
    try:
        dims = [int(w) for w in layers]
    except (TypeError, ValueError):
        raise ValueError(f"layers must be a sequence of positive integers, got {layers!r}") from None
    if not dims or any(w != v or w < 1 for w, v in zip(dims, layers)) or isinstance(layers, str):
        raise ValueError(f"layers must be a non-empty sequence of positive integers, got {layers!r}")
    if any(b < a for a, b in zip(dims, dims[1:])):
        raise ValueError(
            f"layers must be non-decreasing (each layer keeps or widens its input, so "
            f"phi has a trivial nullspace), got {layers!r}"
        )
    return tuple(dims)


def _is_real(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _positive(name, v, allow_zero=False):
    if not _is_real(v) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be a {what} finite number, got {v!r}")


def _flag(name, v):
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {v!r}")


def _check_device_name(device):
    if isinstance(device, str) and (
        device in ("cpu", "cuda", "auto") or device.startswith("cuda:") and device[5:].isdigit()
    ):
        return
    raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}")
