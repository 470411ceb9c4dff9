"""Batched, differentiable unscented Kalman filter (Merwe scaled sigma points).

Every function works on any leading batch shape and broadcasts the belief
against the input or measurement, so the same code filters one estimate, a
Monte Carlo batch of runs or a whole level of a belief tree. The arithmetic
follows filterpy's ``UnscentedKalmanFilter`` step by step: predict
propagates sigma points through f and adds Q; update draws fresh sigma points
from the prior, maps them through h, adds R and applies the Kalman gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from .gaussian import Gaussian, robust_cholesky, symmetrize
from .system import System


@dataclass(frozen=True)
class MerweSigmaPoints:
    """Van der Merwe's scaled sigma points: 2n+1 points, lambda = alpha^2 (n + kappa) - n."""

    alpha: float = 0.5
    """Spread of the points around the mean."""
    beta: float = 2.0
    """Prior knowledge of the distribution (2 is optimal for Gaussians)."""
    kappa: float | None = None
    """Secondary scaling; None means 3 - n."""

    def __post_init__(self) -> None:
        if not self.alpha > 0:
            raise ValueError(f"MerweSigmaPoints.alpha: must be > 0, got {self.alpha}")

    def parameters(self, n: int) -> tuple[list[float], list[float], float]:
        """Mean weights [2n+1], covariance weights [2n+1] and the spread sqrt(n + lambda)."""
        kappa = 3.0 - n if self.kappa is None else self.kappa
        lam = self.alpha**2 * (n + kappa) - n
        if n + lam <= 0:
            raise ValueError(f"MerweSigmaPoints: n + lambda = {n + lam} must be > 0 (alpha={self.alpha}, kappa={kappa})")
        c = 0.5 / (n + lam)
        wm = [lam / (n + lam)] + [c] * (2 * n)
        wc = [lam / (n + lam) + (1.0 - self.alpha**2 + self.beta)] + [c] * (2 * n)
        return wm, wc, math.sqrt(n + lam)


class MeasurementPrediction(NamedTuple):
    """The predicted measurement density of a prior belief [...]."""

    mean: Tensor
    """[..., p] unscented mean of h(x)."""
    cov: Tensor
    """S [..., p, p], including R."""
    cross: Tensor
    """Cross covariance of state and measurement [..., n, p]."""
    valid: Tensor
    """[...] bool: the prior's Cholesky factorisation succeeded."""


def kalman_gain(cross: Tensor, innovation_cov: Tensor) -> Tensor:
    """K = C S^-1 for C [..., n, p] and symmetric S [..., p, p] (a division when p = 1)."""
    if innovation_cov.shape[-1] == 1:
        return cross / innovation_cov
    return torch.linalg.solve(innovation_cov, cross.mT).mT


class UKF:
    """Unscented Kalman filter for a ``System``.

    Args:
        system: the model (f, h, Q, R).
        alpha, beta, kappa: Merwe parameters; ``kappa=None`` means 3 - n.
    """

    def __init__(self, system: System, alpha: float = 0.5, beta: float = 2.0, kappa: float | None = None):
        self.system = system
        self.sigma_points = MerweSigmaPoints(alpha, beta, kappa)
        self._weight_list = self.sigma_points.parameters(system.state_dim)
        self._weights: dict = {}

    def weights(self, like: Tensor) -> tuple[Tensor, Tensor, float]:
        """(Wm [2n+1], Wc [2n+1], spread) on ``like``'s dtype and device (cached)."""
        key = (like.dtype, like.device)
        if key not in self._weights:
            wm, wc, spread = self._weight_list
            self._weights[key] = (torch.tensor(wm, dtype=like.dtype, device=like.device),
                                  torch.tensor(wc, dtype=like.dtype, device=like.device), spread)
        return self._weights[key]

    def points(self, belief: Gaussian) -> tuple[Tensor, Tensor]:
        """Sigma points [..., 2n+1, n] (mean, mean + columns, mean - columns) and ok mask [...]."""
        factor, ok = robust_cholesky(belief.cov)
        spread = self.weights(belief.mean)[2]
        offsets = spread * factor.mT  # row i = i-th column of the factor
        mean = belief.mean.unsqueeze(-2)
        return torch.cat([mean, mean + offsets, mean - offsets], dim=-2), ok

    def _moments(self, samples: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Weighted mean [..., d], deviations [..., 2n+1, d] and Wc of transformed points."""
        wm, wc, _ = self.weights(samples)
        mean = wm @ samples
        return mean, samples - mean.unsqueeze(-2), wc

    def predict(self, belief: Gaussian, u: Tensor, k: int) -> Gaussian:
        """Time update. belief: [...], u: [..., m] (broadcasts) -> predicted belief."""
        sigmas, ok = self.points(belief)
        propagated = self.system.dynamics(sigmas, u.unsqueeze(-2), k)
        mean, deviation, wc = self._moments(propagated)
        cov = deviation.mT @ (wc.unsqueeze(-1) * deviation)
        cov = cov + self.system.process_cov(mean, k)
        return Gaussian(mean, cov, belief.valid & ok)

    def predict_measurement(self, belief: Gaussian, k: int) -> MeasurementPrediction:
        """Predicted measurement mean [..., p], covariance S [..., p, p] and cross covariance [..., n, p]."""
        sigmas, ok = self.points(belief)
        measured = self.system.measure(sigmas, k)
        mean, deviation, wc = self._moments(measured)
        weighted = wc.unsqueeze(-1) * deviation
        cov = deviation.mT @ weighted + self.system.measurement_cov(belief.mean, k)
        cross = (sigmas - belief.mean.unsqueeze(-2)).mT @ weighted
        return MeasurementPrediction(mean, cov, cross, belief.valid & ok)

    def correct(self, belief: Gaussian, prediction: MeasurementPrediction, y: Tensor) -> Gaussian:
        """Measurement update with a given prediction. y: [..., p], broadcasting against the belief."""
        gain = kalman_gain(prediction.cross, prediction.cov)
        innovation = y - prediction.mean
        if innovation.shape[-1] == 1:  # scalar measurement: the products are broadcasts
            mean = belief.mean + gain[..., 0] * innovation
            reduction = gain * prediction.cross.mT
        else:
            mean = belief.mean + (gain * innovation.unsqueeze(-2)).sum(-1)
            reduction = (gain.unsqueeze(-2) * prediction.cross.unsqueeze(-3)).sum(-1)
        cov = symmetrize(belief.cov - reduction)  # K S K^T = C S^-1 C^T = K C^T
        return Gaussian(mean, cov, prediction.valid)

    def update(self, belief: Gaussian, y: Tensor, k: int) -> Gaussian:
        """Measurement update. belief: [...] prior, y: [..., p] -> posterior."""
        return self.correct(belief, self.predict_measurement(belief, k), y)

    def expected_stage_cost(self, belief: Gaussian, u: Tensor, k: int) -> Tensor:
        """E{g_k(x, u)} [...] under the belief: closed form if the cost has one, else sigma points."""
        cost = self.system.cost
        exact = cost.expected_stage(belief.mean, belief.cov, u, k)
        if exact is not None:
            return exact
        sigmas, _ = self.points(belief)
        return cost.stage(sigmas, u.unsqueeze(-2), k) @ self.weights(sigmas)[0]

    def expected_terminal_cost(self, belief: Gaussian) -> Tensor:
        """E{g_N(x)} [...] under the belief."""
        cost = self.system.cost
        exact = cost.expected_terminal(belief.mean, belief.cov)
        if exact is not None:
            return exact
        sigmas, _ = self.points(belief)
        return cost.terminal(sigmas) @ self.weights(sigmas)[0]
