"""Batched, differentiable unscented Kalman filter (scaled sigma points, one ``UnscentedSettings``).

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

from .._ops import matmul
from ..beliefs.gaussian import Gaussian, cholesky_ex, robust_cholesky, symmetrize
from ..models.system import System


@dataclass(frozen=True)
class UnscentedSettings:
    """The unscented transform: Van der Merwe's scaled sigma points, lambda = alpha^2 (n + kappa) - n.

    2n+1 points: the mean and mean +- sqrt(n + lambda) times the columns of the
    lower Cholesky factor. Named presets (see ``PRESETS``):

    - ``merwe()`` alpha 0.5, beta 2, kappa 3 - n: the library default (filterpy's usual choice);
      the points sit at +-sqrt(0.75) sigma for n = 2.
    - ``isas()`` alpha 1, beta 0, kappa 0.5: the Nonlinear Estimation Toolbox of the paper's
      group (ISAS, KIT; ``GaussianSamplingUKF``, sample scaling 0.5): points at +-sqrt(n + 0.5)
      sigma, all 2n+1 weights 1/(2n+1). The paper reproduction uses it.
    - ``julier()`` alpha 1, beta 0, kappa 3 - n (n + kappa = 3, Julier & Uhlmann 1997).
    """

    alpha: float = 0.5
    """Spread of the points around the mean."""
    beta: float = 2.0
    """Prior knowledge of the distribution (2 is optimal for Gaussians); adds to the centre's covariance weight."""
    kappa: float | None = None
    """Secondary scaling; None means 3 - n."""

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "kappa"):
            value = getattr(self, name)
            if value is None and name == "kappa":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"UnscentedSettings.{name}: must be a finite number, got {value!r}")
        if not self.alpha > 0:
            raise ValueError(f"UnscentedSettings.alpha: must be > 0, got {self.alpha}")

    @classmethod
    def merwe(cls) -> "UnscentedSettings":
        return cls(0.5, 2.0, None)

    @classmethod
    def isas(cls) -> "UnscentedSettings":
        return cls(1.0, 0.0, 0.5)

    @classmethod
    def julier(cls) -> "UnscentedSettings":
        return cls(1.0, 0.0, None)

    @classmethod
    def preset(cls, name: str) -> "UnscentedSettings":
        """``"merwe"``, ``"isas"`` or ``"julier"``."""
        if name not in PRESETS:
            raise ValueError(f"unknown unscented preset {name!r} (known: {', '.join(PRESETS)})")
        return getattr(cls, name)()

    def parameters(self, n: int) -> tuple[list[float], list[float], float]:
        """Mean weights [2n+1], covariance weights [2n+1] and the spread sqrt(n + lambda)."""
        kappa = 3.0 - n if self.kappa is None else self.kappa
        lam = self.alpha**2 * (n + kappa) - n
        if n + lam <= 0:
            raise ValueError(f"UnscentedSettings: n + lambda = {n + lam} must be > 0 (alpha={self.alpha}, kappa={kappa})")
        c = 0.5 / (n + lam)
        wm = [lam / (n + lam)] + [c] * (2 * n)
        wc = [lam / (n + lam) + (1.0 - self.alpha**2 + self.beta)] + [c] * (2 * n)
        return wm, wc, math.sqrt(n + lam)

    def describe(self) -> str:
        """A short label, e.g. ``alpha 1, beta 0, kappa 0.5``."""
        kappa = "3-n" if self.kappa is None else f"{self.kappa:g}"
        return f"alpha {self.alpha:g}, beta {self.beta:g}, kappa {kappa}"


PRESETS = ("isas", "julier", "merwe")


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


_REPLICATORS: dict[tuple, Tensor] = {}


def replicator(count: int, d: int, like: Tensor) -> Tensor:
    """[d, count*d]: ``x @ replicator`` repeats x [..., d] count times along the last dim (cached in a plain dict,
    which compiled code reads as a constant)."""
    key = (count, d, like.dtype, like.device)
    if key not in _REPLICATORS:
        _REPLICATORS[key] = torch.kron(torch.ones(1, count, dtype=like.dtype, device=like.device),
                                       torch.eye(d, dtype=like.dtype, device=like.device))
    return _REPLICATORS[key]


def noise_is_positive_definite(noise: Tensor, batch: torch.Size) -> Tensor:
    """[batch] bool: the noise covariance [..., d, d] (from a user's noise model) is finite and positive definite."""
    finite = torch.isfinite(noise).flatten(-2).all(-1)
    _, positive = cholesky_ex(torch.where(finite[..., None, None], noise, torch.zeros_like(noise)))
    return (finite & positive).expand(batch)


PRECISION_LIMIT = 1e-2
"""Largest relative rounding error of the unscented moments that a belief may have."""
NEGLIGIBLE_ROUNDING = 1e-13
"""Below this eps x amplification the precision check is skipped (float64 with the usual transforms)."""


def keeps_precision(mean: Tensor, factor: Tensor, amplification: float) -> Tensor:
    """[...] bool: the unscented moments of the belief (mean [..., n], Cholesky factor [..., n, n]) are
    not swamped by rounding.

    The sigma points are mean + deviation, so each carries an error of about |mean| eps; the
    weighted sums amplify it by ``amplification`` = sum |w_m| / sqrt(n + lambda) relative to sigma
    (0.6 for ISAS, 5 for Merwe 0.5, about 1e9 for alpha = 1e-3). Far from the origin, or with a
    tiny alpha, a float32 belief loses its covariance (at |x| = 1e7 a 0.3 variance comes back as 8.6):
    such a belief is marked invalid.
    """
    error = mean.abs().amax(-1) * (torch.finfo(mean.dtype).eps * amplification)
    spread = factor.diagonal(dim1=-2, dim2=-1).amin(-1)
    return error <= PRECISION_LIMIT * spread


def kalman_gain(cross: Tensor, innovation_cov: Tensor) -> Tensor:
    """K = C S^-1 for C [..., n, p] and symmetric S [..., p, p] (a division when p = 1)."""
    if innovation_cov.shape[-1] == 1:
        return cross / innovation_cov
    return torch.linalg.solve(innovation_cov, cross.mT).mT


class _UnscentedMaps:
    """Constant matrices that turn the unscented transform into large matrix products.

    Eager torch is slow on elementwise ops and reductions over tiny trailing
    dimensions (a [..., 5, 2] broadcast runs ~10x slower per element than a
    same-shape op). So sigma points, weighted means and weighted deviations are
    written as ``[batch, k] @ [k, l]`` products with the batch folded into rows:
    one BLAS call each, forward and backward.
    """

    def __init__(self, settings: UnscentedSettings, n: int, dtype: torch.dtype, device: torch.device):
        wm, wc, spread = settings.parameters(n)
        S = 2 * n + 1
        self.count = S
        # sigma s, coordinate i: mean_i + sign_s * spread * L[i, column_s]
        self.replicate_mean = torch.zeros(n, S * n, dtype=dtype, device=device)
        self.offsets = torch.zeros(n * n, S * n, dtype=dtype, device=device)
        for s in range(S):
            for i in range(n):
                self.replicate_mean[i, s * n + i] = 1.0
                if s > 0:
                    column, sign = (s - 1, 1.0) if s <= n else (s - n - 1, -1.0)
                    self.offsets[i * n + column, s * n + i] = sign * spread
        self._wm, self._wc = wm, wc
        self.amplification = sum(abs(w) for w in wm) / spread  # rounding of mean + deviation, relative to sigma
        self._per_dim: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
        self.dtype, self.device = dtype, device

    def output_maps(self, d: int) -> tuple[Tensor, Tensor, Tensor]:
        """For outputs [..., S, d] flattened to [..., S*d]: weighted mean [S*d, d],
        replicate [d, S*d] and covariance weighting diag(Wc (x) 1_d) [S*d, S*d]."""
        if d not in self._per_dim:
            eye = torch.eye(d, dtype=self.dtype, device=self.device)
            wm = torch.tensor(self._wm, dtype=self.dtype, device=self.device)
            wc = torch.tensor(self._wc, dtype=self.dtype, device=self.device)
            self._per_dim[d] = (torch.kron(wm[:, None], eye), torch.kron(torch.ones(1, self.count, dtype=self.dtype,
                                device=self.device), eye), torch.diag(wc.repeat_interleave(d)))
        return self._per_dim[d]


class UKF:
    """Unscented Kalman filter for a ``System``.

    Args:
        system: the model (f, h, Q, R).
        settings: the unscented transform; None means ``UnscentedSettings()`` (Merwe 0.5, 2, 3 - n).
    """

    def __init__(self, system: System, settings: UnscentedSettings | None = None):
        if settings is not None and not isinstance(settings, UnscentedSettings):
            raise ValueError(f"UKF: settings must be an UnscentedSettings, got {type(settings).__name__}")
        self.system = system
        self.settings = settings or UnscentedSettings()
        self.settings.parameters(system.state_dim)  # validates n + lambda > 0 now
        self._maps: dict = {}

    # the estimator interface of ``simulate`` (shared with GaussianSumUKF and ParticleFilter)
    def initial(self, belief: Gaussian) -> Gaussian:
        """The filter's belief for a Gaussian prior: the Gaussian itself."""
        return belief

    def reset(self, seed: int = 0) -> None:
        """Nothing to forget (a particle filter restarts its random numbers for ``seed`` here)."""

    def estimate(self, belief: Gaussian) -> Gaussian:
        """The Gaussian the records keep: the belief itself."""
        return belief

    def planning_belief(self, belief: Gaussian) -> Gaussian:
        """What a planner sees: the belief itself."""
        return belief

    def with_system(self, system: System) -> "UKF":
        """The same filter on another model with the same dimensions (shares the constant maps)."""
        clone = UKF.__new__(UKF)
        clone.system, clone.settings, clone._maps = system, self.settings, self._maps
        return clone

    def maps(self, like: Tensor) -> _UnscentedMaps:
        """The constant matrices on ``like``'s dtype and device (cached)."""
        key = (like.dtype, like.device)
        if key not in self._maps:
            self._maps[key] = _UnscentedMaps(self.settings, self.system.state_dim, like.dtype, like.device)
        return self._maps[key]

    def points(self, belief: Gaussian) -> tuple[Tensor, Tensor, Tensor]:
        """Sigma points [..., 2n+1, n] (mean, mean + columns, mean - columns of the scaled
        Cholesky factor), their deviations from the mean [..., 2n+1, n] and the ok mask [...]."""
        factor, ok = robust_cholesky(belief.cov)
        maps = self.maps(belief.mean)
        if torch.finfo(belief.dtype).eps * maps.amplification > NEGLIGIBLE_ROUNDING:
            ok = ok & keeps_precision(belief.mean, factor, maps.amplification)
        n = belief.dim
        deviation = matmul(factor.flatten(-2), maps.offsets)
        sigmas = matmul(belief.mean, maps.replicate_mean) + deviation
        shape = (*sigmas.shape[:-1], maps.count, n)
        return sigmas.view(shape), deviation.view(shape), ok

    def _moments(self, samples: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Transformed points [..., S, d] -> weighted mean [..., d], deviations and
        Wc-weighted deviations, both [..., S, d]."""
        maps = self.maps(samples)
        S, d = samples.shape[-2:]
        mean_map, replicate, weighting = maps.output_maps(d)
        flat = samples.reshape(*samples.shape[:-2], S * d)
        mean = matmul(flat, mean_map)
        deviation = flat - matmul(mean, replicate)
        weighted = matmul(deviation, weighting)
        shape = (*flat.shape[:-1], S, d)
        return mean, deviation.view(shape), weighted.view(shape)

    def predict(self, belief: Gaussian, u: Tensor, k: int) -> Gaussian:
        """Time update. belief: [...], u: [..., m] (broadcasts) -> predicted belief."""
        sigmas, _, ok = self.points(belief)
        propagated = self.system.dynamics(sigmas, u.unsqueeze(-2), k)
        mean, deviation, weighted = self._moments(propagated)
        noise = self.system.process_cov(mean, k)
        cov = matmul(deviation.mT, weighted) + noise
        valid = belief.valid & ok
        if callable(self.system.process_noise):  # a noise model is checked at every call, not only at construction
            valid = valid & noise_is_positive_definite(noise, valid.shape)
        return Gaussian(mean, cov, valid)

    def predict_measurement(self, belief: Gaussian, k: int) -> MeasurementPrediction:
        """Predicted measurement mean [..., p], covariance S [..., p, p] and cross covariance [..., n, p]."""
        sigmas, state_deviation, ok = self.points(belief)
        measured = self.system.measure(sigmas, k)
        mean, deviation, weighted = self._moments(measured)
        noise = self.system.measurement_cov(belief.mean, k)
        cov = matmul(deviation.mT, weighted) + noise
        cross = matmul(state_deviation.mT, weighted)
        valid = belief.valid & ok
        if callable(self.system.measurement_noise):
            valid = valid & noise_is_positive_definite(noise, valid.shape) & cholesky_ex(cov)[1]
        return MeasurementPrediction(mean, cov, cross, valid)

    def measurement_nonlinearity(self, belief: Gaussian, k: int) -> tuple[MeasurementPrediction, Tensor]:
        """The predicted measurement and how nonlinear h is over the belief's sigma points [...].

        The statistical linear regression of h on the sigma points, h(x) ~ y_hat + H (x - m) with
        H = C' P^-1, leaves residuals e_s; the measure is tr(S^-1 sum_s wc_s e_s e_s'), the share of
        the innovation covariance that the linearization misses (0 for a linear h). It knows nothing
        of the system: a kink, a mirror symmetry or a saturation within the sigma points' reach
        (+-sqrt(n + lambda) standard deviations along the Cholesky columns) raises it; one further out,
        which no sigma point crosses, does not.
        """
        sigmas, state_deviation, _ = self.points(belief)
        measured = self.system.measure(sigmas, k)
        prediction = self.predict_measurement(belief, k)
        _, deviation, weighted = self._moments(measured)                            # h(x_s) - y_hat, Wc-weighted
        regression, info = torch.linalg.solve_ex(belief.cov, prediction.cross)      # H' [..., n, p]
        linear = state_deviation @ regression                                        # [..., S, p]
        residual = deviation - linear
        missed = residual.mT @ (weighted - linear * self._covariance_weights(belief.mean)[:, None])  # [..., p, p]
        share, info_s = torch.linalg.solve_ex(prediction.cov, missed)
        ratio = share.diagonal(dim1=-2, dim2=-1).sum(-1)
        singular = (info != 0) | (info_s != 0)  # a singular covariance: no verdict, so no split
        return prediction, torch.where(singular | ~torch.isfinite(ratio), torch.zeros_like(ratio), ratio)

    def _covariance_weights(self, like: Tensor) -> Tensor:
        """Wc [2n+1] on ``like``'s dtype and device."""
        return torch.tensor(self.maps(like)._wc, dtype=like.dtype, device=like.device)

    def _gain_and_posterior_cov(self, belief: Gaussian, prediction: MeasurementPrediction) -> tuple[Tensor, Tensor]:
        """Kalman gain K [..., n, p] and posterior covariance P - K S K' = P - K C' [..., n, n]."""
        gain = kalman_gain(prediction.cross, prediction.cov)
        return gain, symmetrize(belief.cov - matmul(gain, prediction.cross.mT))

    def correct(self, belief: Gaussian, prediction: MeasurementPrediction, y: Tensor) -> Gaussian:
        """Measurement update with a given prediction. y: [..., p], broadcasting against the belief."""
        gain, cov = self._gain_and_posterior_cov(belief, prediction)
        mean = belief.mean + matmul(gain, (y - prediction.mean).unsqueeze(-1)).squeeze(-1)
        return Gaussian(mean, cov, prediction.valid)

    def correct_expected(self, belief: Gaussian, k: int) -> Gaussian:
        """Each belief [...] updated at the measurement it expects of itself at time k, h(mean) (the paper's
        expected measurement): the covariance narrows as the filter's would, the mean moves only by h's curvature
        (h(mean) against the sigma points' mean) -> [...]."""
        return self.correct(belief, self.predict_measurement(belief, k), self.system.measure(belief.mean, k))

    def correct_branches(self, belief: Gaussian, prediction: MeasurementPrediction, ys: Tensor) -> Gaussian:
        """One update per representative measurement. ys: [..., L, p] -> posteriors [..., L].

        The L posteriors share the gain and the covariance. Replication across
        branches is a matrix product, so that the backward pass sums over the
        branches inside BLAS instead of in a slow small-dimension reduction.
        """
        gain, cov = self._gain_and_posterior_cov(belief, prediction)
        branches, p = ys.shape[-2:]
        n = belief.dim
        innovations = ys.flatten(-2) - matmul(prediction.mean, replicator(branches, p, ys))
        steps = matmul(innovations.view(*innovations.shape[:-1], branches, p), gain.mT)  # [..., L, n]
        means = matmul(belief.mean, replicator(branches, n, ys)) + steps.flatten(-2)
        covs = matmul(cov.flatten(-2), replicator(branches, n * n, ys))
        batch = means.shape[:-1]
        return Gaussian(means.view(*batch, branches, n), covs.view(*batch, branches, n, n),
                        prediction.valid.unsqueeze(-1))

    def update(self, belief: Gaussian, y: Tensor, k: int) -> Gaussian:
        """Measurement update. belief: [...] prior, y: [..., p] -> posterior."""
        return self.correct(belief, self.predict_measurement(belief, k), y)

    def expected_stage_cost(self, belief: Gaussian, u: Tensor, k: int) -> Tensor:
        """E{g_k(x, u)} [...] under the belief: closed form if the cost has one, else sigma points."""
        cost = self.system.cost
        exact = cost.expected_stage(belief.mean, belief.cov, u, k)
        if exact is not None:
            return exact
        sigmas, _, _ = self.points(belief)
        return matmul(cost.stage(sigmas, u.unsqueeze(-2), k), self._mean_weights(sigmas))

    def expected_terminal_cost(self, belief: Gaussian) -> Tensor:
        """E{g_N(x)} [...] under the belief."""
        cost = self.system.cost
        exact = cost.expected_terminal(belief.mean, belief.cov)
        if exact is not None:
            return exact
        sigmas, _, _ = self.points(belief)
        return matmul(cost.terminal(sigmas), self._mean_weights(sigmas))

    def _mean_weights(self, like: Tensor) -> Tensor:
        """Wm [2n+1]: the first column of the weighted-mean map for d = 1."""
        return self.maps(like).output_maps(1)[0][:, 0]
