"""Beliefs: what the controller knows. Gaussians and Gaussian mixtures over the state (batched), and the
probability that a belief violates the state constraints (chance constraints)."""

from .gaussian import Gaussian, robust_cholesky
from .mixture import GaussianMixture

__all__ = ["Gaussian", "GaussianMixture", "robust_cholesky"]
