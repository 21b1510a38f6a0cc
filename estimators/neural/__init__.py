"""``neural``: the Lyapunov neural network of Richards, Berkenkamp & Krause (CoRL 2018).

A reimplementation in torch of the ROA estimator of "The Lyapunov Neural Network:
Adaptive Stability Certification for Safe Learning of Dynamical Systems", whose reference
code (safe_learning's ``lyapunov_function_learning`` example, TensorFlow 1) is no longer
installable. The network is trained on the true (numpy) closed loop, and the reported set
is always the shared certifier's level set of the trained V: training only proposes V.

Modules: ``estimator`` (:class:`NeuralEstimator`, the entry point), ``config`` (the
validated hyperparameters), ``cache`` (trained networks by gain), ``network`` (the
parametrization and V, torch) and ``trainer`` (the batched training, torch). Importing
the package or the estimator does not import torch: the registry lists estimators on
machines without it, and ``required_modules`` decides availability.
"""

from .estimator import NeuralEstimator

__all__ = ["NeuralEstimator"]
