"""A batched bootstrap particle filter: the reference posterior for the Gaussian filters.

Particles ``[..., P, n]`` with log-weights ``[..., P]``, propagated through f
with process noise, reweighted by the measurement likelihood, and resampled
systematically where the effective sample size falls below a threshold.
Seeded: the same seed gives the same particles. ``to_mixture(K)`` fits a
``GaussianMixture`` by weighted k-means plus moments, so every planner can
run on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from .._validate import available_memory
from ..beliefs.gaussian import Gaussian, robust_cholesky
from .gaussian_sum import log_likelihood
from ..beliefs.mixture import GaussianMixture
from ..models.system import System


@dataclass(frozen=True, eq=False)
class ParticleBelief:
    """A batch [...] of weighted particle sets."""

    particles: Tensor
    """[..., P, n]"""
    log_weights: Tensor
    """[..., P], normalized (logsumexp 0)."""

    @property
    def weights(self) -> Tensor:
        return self.log_weights.exp()

    def moments(self) -> Gaussian:
        """The weighted mean [..., n] and covariance [..., n, n] as a Gaussian."""
        w = self.weights.unsqueeze(-1)
        mean = (w * self.particles).sum(-2)
        offset = self.particles - mean.unsqueeze(-2)
        return Gaussian(mean, (w * offset).mT @ offset)

    def probability(self, event) -> Tensor:
        """P(event) [...] for a predicate on particles [..., P, n] -> bool [..., P]."""
        return (self.weights * event(self.particles).to(self.weights.dtype)).sum(-1)

    def where(self, mask: Tensor, other: "ParticleBelief") -> "ParticleBelief":
        """This particle set where ``mask`` [...] is True, ``other`` elsewhere."""
        return ParticleBelief(torch.where(mask[..., None, None], self.particles, other.particles),
                              torch.where(mask[..., None], self.log_weights, other.log_weights))

    def effective_size(self) -> Tensor:
        """[...] 1 / sum w^2."""
        return 1.0 / (self.weights**2).sum(-1)


PARTICLE_COPIES = 6
"""Copies of the particle cloud alive at once in one filter step (an upper estimate)."""


@dataclass(frozen=True)
class ParticleSettings:
    """Settings of the bootstrap particle filter (filter type "particle")."""

    type: ClassVar[str] = "particle"
    mixture: ClassVar[bool] = True
    """The planner sees a GaussianMixture fitted to the particles."""

    particles: int = 2000
    """Particles per run."""
    planning_components: int = 4
    """The Gaussians fitted to the particles for the planner."""
    seed: int = 0
    """Seed of the filter's own random numbers."""

    def __post_init__(self) -> None:
        for name, minimum in (("particles", 2), ("planning_components", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ValueError(f"ParticleSettings.{name}: must be an integer >= {minimum}, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            raise ValueError(f"ParticleSettings.seed: must be an integer in [0, 2**63), got {self.seed!r}")

    @property
    def planner_components(self) -> int:
        """K of the mixtures a planner is handed."""
        return self.planning_components

    def build(self, system: System, unscented=None) -> ParticleFilter:
        """The filter for ``system`` (no unscented transform: ``unscented`` is accepted and not read)."""
        return ParticleFilter(system, self.particles, seed=self.seed, planning_components=self.planning_components)


class ParticleFilter:
    """Bootstrap particle filter for a ``System``.

    Args:
        system: the model; its noise enters as additive Gaussian draws.
        particles: P per belief.
        resample_threshold: resample where the effective sample size < threshold * P.
        seed: seed of the filter's own random numbers (independent of the simulator's).
    """

    def __init__(self, system: System, particles: int = 2000, resample_threshold: float = 0.5, seed: int = 0,
                 planning_components: int = 4):
        if not isinstance(particles, int) or particles < 2:
            raise ValueError(f"ParticleFilter.particles: must be an integer >= 2, got {particles!r}")
        if not 0 < resample_threshold <= 1:
            raise ValueError(f"ParticleFilter.resample_threshold: must be in (0, 1], got {resample_threshold!r}")
        if not isinstance(planning_components, int) or isinstance(planning_components, bool) or planning_components < 1:
            raise ValueError(f"ParticleFilter.planning_components: must be an integer >= 1, got {planning_components!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63:
            raise ValueError(f"ParticleFilter.seed: must be an integer in [0, 2**63), got {seed!r}")
        self.system, self.count, self.threshold = system, particles, resample_threshold
        self.planning_components, self.seed = planning_components, seed
        self.generator = torch.Generator(device=system.device).manual_seed(seed)

    def check_size(self, runs: int) -> int:
        """Refuse (ValueError, with the numbers) particle clouds of ``runs`` runs that do not fit in 80% of the
        memory available now; returns the estimate in bytes. About ``PARTICLE_COPIES`` copies of the
        [runs, P, n] particles (propagation, noise, resampling) and of the [runs, P] weights are alive at once."""
        system = self.system
        itemsize = torch.empty((), dtype=system.dtype).element_size()
        estimate = PARTICLE_COPIES * runs * self.count * (system.state_dim + system.measurement_dim + 1) * itemsize
        available = available_memory(system.device)
        if available is not None and estimate > 0.8 * available:
            raise ValueError(f"particle filter too large: {runs} runs x {self.count:,} particles need about "
                             f"{estimate / 2**30:.1f} GiB, more than the {0.8 * available / 2**30:.1f} GiB available; "
                             "use fewer particles or runs")
        return estimate

    # the estimator interface of ``simulate``: initial, predict, update, estimate, planning_belief
    def reset(self, seed: int = 0) -> None:
        """Restart the random numbers for a simulation of ``seed``: each simulation is reproducible on its
        own, and simulations of different seeds get different filter noise."""
        self.generator.manual_seed((self.seed * 1_000_003 + seed) % 2**63)

    def estimate(self, belief: ParticleBelief) -> Gaussian:
        """The particles' mean and covariance [...] (what the records keep)."""
        return belief.moments()

    def planning_belief(self, belief: ParticleBelief) -> GaussianMixture:
        """What a planner sees: the particles fitted by ``planning_components`` Gaussians."""
        return self.to_mixture(belief, self.planning_components)

    def _normal(self, *shape: int) -> Tensor:
        return torch.randn(*shape, generator=self.generator, dtype=self.system.dtype, device=self.system.device)

    def initial(self, belief: Gaussian) -> ParticleBelief:
        """P draws from the Gaussian [...], equally weighted."""
        factor, _ = robust_cholesky(belief.cov)
        z = self._normal(*belief.batch_shape, self.count, belief.dim)
        particles = belief.mean.unsqueeze(-2) + z @ factor.mT
        log_weights = torch.full(particles.shape[:-1], -math.log(self.count), dtype=particles.dtype, device=particles.device)
        return ParticleBelief(particles, log_weights)

    def predict(self, belief: ParticleBelief, u: Tensor, k: int) -> ParticleBelief:
        """x' = f(x, u) + w for every particle. u [..., m] broadcasts over the particles."""
        moved = self.system.dynamics(belief.particles, u.unsqueeze(-2), k)
        factor, _ = robust_cholesky(self.system.process_cov(moved, k))
        noise = (factor @ self._normal(*moved.shape).unsqueeze(-1)).squeeze(-1)
        return ParticleBelief(moved + noise, belief.log_weights)

    def update(self, belief: ParticleBelief, y: Tensor, k: int) -> ParticleBelief:
        """Reweight by N(y; h(x), R) and resample where the effective sample size is low. y [..., p]."""
        measured = self.system.measure(belief.particles, k)
        R = self.system.measurement_cov(belief.particles, k)
        log_weights = belief.log_weights + log_likelihood(y.unsqueeze(-2), measured, R.expand(*measured.shape, measured.shape[-1]))
        log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
        updated = ParticleBelief(belief.particles, log_weights)
        low = updated.effective_size() < self.threshold * self.count
        if bool(low.any()):
            resampled = self._systematic(updated)
            keep = low[..., None]
            updated = ParticleBelief(torch.where(keep[..., None], resampled.particles, updated.particles),
                                     torch.where(keep, resampled.log_weights, updated.log_weights))
        return updated

    def _systematic(self, belief: ParticleBelief) -> ParticleBelief:
        """Systematic resampling of every set: one uniform offset per set, P evenly spaced positions."""
        P = self.count
        cumulative = belief.weights.cumsum(-1)
        cumulative = cumulative / cumulative[..., -1:]
        offset = torch.rand(*cumulative.shape[:-1], 1, generator=self.generator, dtype=cumulative.dtype,
                            device=cumulative.device)
        positions = (torch.arange(P, dtype=cumulative.dtype, device=cumulative.device) + offset) / P
        index = torch.searchsorted(cumulative, positions.contiguous()).clamp_max(P - 1)
        particles = belief.particles.gather(-2, index[..., None].expand(*index.shape, belief.particles.shape[-1]))
        return ParticleBelief(particles, torch.full_like(belief.log_weights, -math.log(P)))

    def to_mixture(self, belief: ParticleBelief, components: int, iterations: int = 10) -> GaussianMixture:
        """A K-component GaussianMixture [...] by weighted k-means (started at weighted quantiles of the
        first principal axis), then the weighted moments of each cluster."""
        if not isinstance(iterations, int) or iterations < 1 or not isinstance(components, int) or components < 1:
            raise ValueError(f"ParticleFilter.to_mixture: components and iterations must be integers >= 1, "
                             f"got {components!r}, {iterations!r}")
        x, w = belief.particles, belief.weights
        moments = belief.moments()
        _, vectors = torch.linalg.eigh(moments.cov)
        axis = vectors[..., -1]                                                   # [..., n]
        projection = ((x - moments.mean.unsqueeze(-2)) * axis.unsqueeze(-2)).sum(-1)  # [..., P]
        order = projection.argsort(-1)
        cumulative = w.gather(-1, order).cumsum(-1)
        targets = (torch.arange(components, dtype=x.dtype, device=x.device) + 0.5) / components
        starts = order.gather(-1, torch.searchsorted(cumulative, targets.expand(*cumulative.shape[:-1], components)
                                                      .contiguous()).clamp_max(x.shape[-2] - 1))
        centres = x.gather(-2, starts[..., None].expand(*starts.shape, x.shape[-1]))   # [..., K, n]
        for _ in range(iterations):
            labels = ((x.unsqueeze(-2) - centres.unsqueeze(-3)) ** 2).sum(-1).argmin(-1)  # [..., P]
            member = torch.nn.functional.one_hot(labels, components).to(x.dtype) * w.unsqueeze(-1)  # [..., P, K]
            mass = member.sum(-2)                                                  # [..., K]
            centres = torch.where(mass.unsqueeze(-1) > 0, (member.mT @ x) / mass.clamp_min(
                torch.finfo(x.dtype).tiny).unsqueeze(-1), centres)
        tiny = torch.finfo(x.dtype).tiny
        share = member / mass.clamp_min(tiny).unsqueeze(-2)                        # within-cluster weights
        offset = x.unsqueeze(-3) - centres.unsqueeze(-2)                          # [..., K, P, n]
        covs = (share.mT.unsqueeze(-1) * offset).mT @ offset                      # [..., K, n, n]
        eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
        covs = covs + 1e-9 * eye  # a cluster of one particle still gets a usable covariance
        covs = torch.where((mass > 0)[..., None, None], covs, eye.expand_as(covs))  # an empty cluster is unused
        log_weights = torch.where(mass > 0, mass.clamp_min(tiny).log(), torch.full_like(mass, -math.inf))
        return GaussianMixture(log_weights, centres, covs)
