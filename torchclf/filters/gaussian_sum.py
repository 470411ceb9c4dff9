"""The Gaussian-sum UKF: a bank of UKFs, one per hypothesis, with weights, splitting and reduction.

A belief is a ``GaussianMixture`` with K components. ``predict`` moves every
component with the UKF. ``update`` first splits each component over which the
measurement function is markedly nonlinear (``UKF.measurement_nonlinearity``,
the share of the innovation covariance that the statistical linearization
misses; Huber et al. 2008 and Faubel et al. 2009 split on similar
nonlinearity measures), then updates every component with the UKF and
reweights it by its measurement likelihood N(y; y_hat_i, S_i) in the log
domain, and finally reduces the mixture back to K components (prune,
Runnalls merge, truncate; ``mixture.reduce``). Everything is batched over
runs, tree nodes and components.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from typing import ClassVar

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian, cholesky_ex, solve_lower
from ..beliefs.mixture import MAX_SPLIT_CHILDREN, MIN_SPLIT_VARIANCE, THREE_WAY, GaussianMixture, SplitLibrary, reduce, split
from ..models.system import System
from .ukf import UKF, MeasurementPrediction, UnscentedSettings


@dataclasses.dataclass(frozen=True)
class GaussianSumSettings:
    """Settings of the Gaussian-sum UKF (filter type "gaussian-sum").

    The splitting defaults (threshold 1e-4, the posterior check, seven Gauss-Hermite children) are the filter that
    stays within 0.05 of a 100,000-particle filter's P(x > 0) at 99% of the tunnel's closed-loop steps, where
    the earlier defaults (0.01, "prior", "three-way") managed 90%: chosen on replays of seeds 0-2 and held on
    seeds 3-5 (docs/results/chance.md, "A mixture filter that holds in closed loop").
    """

    type: ClassVar[str] = "gaussian-sum"
    mixture: ClassVar[bool] = True
    """The planner sees a GaussianMixture."""

    max_components: int = 6
    """K, the components kept after every update."""
    split_threshold: float | None = 1e-4
    """Split a component when the nonlinearity measure exceeds this (None: never split)."""
    prune: float = 1e-4
    """Drop components lighter than this times the heaviest."""
    split_along: str = "principal"
    """"measurement": the state direction most correlated with the measurement; "principal": the largest axis."""
    split_check: str = "posterior"
    """Where the nonlinearity is measured: "prior", over each predicted component's sigma points; "posterior",
    also over the same covariance moved to the component's tentative UKF posterior mean, so that a kink the
    measurement points to (beyond the prior's sigma points) splits the component before the update."""
    split_library: str = "hermite-7-0.1"
    """The children of a split (``beliefs.mixture.SplitLibrary``): "three-way", weights 1/4, 1/2, 1/4 at
    -1.2, 0, +1.2 standard deviations; "hermite-J-V", J children (odd, 3..99) at the Gauss-Hermite nodes
    with relative variance V in [1e-6, 1), V written as Python writes the float ("hermite-7-0.1",
    "hermite-7-1e-05"; one spelling per library)."""
    planning_components: int | None = None
    """What a planner sees: the mixture reduced (Runnalls) to this many components; None: all max_components."""

    def __post_init__(self) -> None:
        if not isinstance(self.max_components, int) or isinstance(self.max_components, bool) or self.max_components < 1:
            raise ValueError(f"GaussianSumSettings.max_components: must be an integer >= 1, got {self.max_components!r}")
        if self.split_threshold is not None and not (isinstance(self.split_threshold, (int, float))
                                                     and not isinstance(self.split_threshold, bool)
                                                     and math.isfinite(self.split_threshold) and self.split_threshold > 0):
            raise ValueError(f"GaussianSumSettings.split_threshold: must be a number > 0 or None, got {self.split_threshold!r}")
        if self.split_along not in ("measurement", "principal"):
            raise ValueError(f"GaussianSumSettings.split_along: 'measurement' or 'principal', got {self.split_along!r}")
        if self.planning_components is not None and not (
                isinstance(self.planning_components, int) and not isinstance(self.planning_components, bool)
                and 1 <= self.planning_components <= self.max_components):
            raise ValueError(f"GaussianSumSettings.planning_components: must be an integer in 1..max_components "
                             f"({self.max_components}) or None, got {self.planning_components!r}")
        if self.split_check not in ("prior", "posterior"):
            raise ValueError(f"GaussianSumSettings.split_check: 'prior' or 'posterior', got {self.split_check!r}")
        if not isinstance(self.split_library, str):
            raise ValueError(f"GaussianSumSettings.split_library: must be a string such as 'three-way' or "
                             f"'hermite-7-0.1', got {self.split_library!r} ({type(self.split_library).__name__})")
        self.library  # noqa: B018  (parses split_library, raising a ValueError that names it)
        if self.split_threshold is None:
            defaults = {field.name: field.default for field in dataclasses.fields(self)}
            unused = [f"{name} = {getattr(self, name)!r}" for name in ("split_along", "split_check", "split_library")
                      if getattr(self, name) != defaults[name]]
            if unused:
                raise ValueError(f"GaussianSumSettings: {', '.join(unused)} with split_threshold = None, which never "
                                 "splits: set a threshold or leave them out")
        if not (isinstance(self.prune, (int, float)) and 0 <= self.prune < 1):
            raise ValueError(f"GaussianSumSettings.prune: must be in [0, 1), got {self.prune!r}")

    @property
    def library(self) -> SplitLibrary:
        """The ``SplitLibrary`` that ``split_library`` names."""
        return _library(self.split_library)

    @property
    def planner_components(self) -> int:
        """K of the mixtures a planner is handed."""
        return self.planning_components or self.max_components

    def build(self, system: System, unscented: UnscentedSettings) -> GaussianSumUKF:
        """The filter for ``system``, its components' UKFs with the ``unscented`` transform."""
        return GaussianSumUKF(system, unscented, self)


@functools.lru_cache(maxsize=32)
def _library(name) -> SplitLibrary:
    """The library a ``split_library`` name spells: "three-way", or "hermite-J-V" in its one spelling
    (J an odd integer, V in [MIN_SPLIT_VARIANCE, 1) as Python writes the float: "hermite-7-0.1", not "hermite-7-0.10")."""
    if name == "three-way":
        return THREE_WAY
    match = re.fullmatch(r"hermite-([0-9]+)-([0-9.e-]+)", name)
    try:
        if match is None:
            raise ValueError
        children, variance = int(match[1]), float(match[2])
        library = SplitLibrary.hermite(children, variance)
    except ValueError:
        raise ValueError(f"GaussianSumSettings.split_library: 'three-way' or 'hermite-J-V' with J odd in "
                         f"3..{MAX_SPLIT_CHILDREN} and V in [{MIN_SPLIT_VARIANCE:g}, 1) (e.g. 'hermite-7-0.1'), "
                         f"got {name!r}") from None
    if name != f"hermite-{children}-{variance!r}":
        raise ValueError(f"GaussianSumSettings.split_library: write {name!r} as 'hermite-{children}-{variance!r}' "
                         "(one spelling per library, so that equal filters record equal settings)")
    return library


def log_likelihood(y: Tensor, mean: Tensor, cov: Tensor) -> Tensor:
    """log N(y; mean, cov) [...] for y, mean [..., p] and cov [..., p, p]."""
    factor, _ = cholesky_ex(cov)
    residual = solve_lower(factor, y - mean)
    log_det = 2.0 * factor.diagonal(dim1=-2, dim2=-1).clamp_min(torch.finfo(cov.dtype).tiny).log().sum(-1)
    return -0.5 * ((residual**2).sum(-1) + log_det + y.shape[-1] * math.log(2 * math.pi))


class GaussianSumUKF:
    """A Gaussian-sum filter of UKFs for a ``System``.

    Args:
        system: the model.
        settings: the unscented transform of every component's UKF.
        gaussian_sum: component count, splitting and pruning.
    """

    def __init__(self, system: System, settings: UnscentedSettings | None = None,
                 gaussian_sum: GaussianSumSettings | None = None):
        self.ukf = UKF(system, settings)
        self.system = system
        self.gaussian_sum = gaussian_sum or GaussianSumSettings()

    def initial(self, belief: Gaussian) -> GaussianMixture:
        """A Gaussian belief [...] as a mixture with this filter's K slots."""
        return GaussianMixture.from_gaussian(belief, self.gaussian_sum.max_components)

    def reset(self, seed: int = 0) -> None:
        """Nothing to forget (the estimator interface of ``simulate``)."""

    def estimate(self, belief: GaussianMixture) -> Gaussian:
        """The moment-matched Gaussian [...] (what the records keep)."""
        return belief.moments()

    def planning_belief(self, belief: GaussianMixture) -> GaussianMixture:
        """What a planner sees: the mixture, reduced to ``planning_components`` if that is set (moments kept)."""
        keep = self.gaussian_sum.planning_components
        if keep is None or keep >= belief.components:
            return belief
        return reduce(belief, keep, prune=0.0)

    @classmethod
    def bank(cls, ukf: UKF) -> "GaussianSumUKF":
        """The bank of ``ukf``s that the belief tree runs on mixture nodes: predict, predict_measurement,
        correct_branches and the expected costs, with no splitting and no reduction (K stays fixed
        along the tree, and every operation is differentiable)."""
        bank = cls.__new__(cls)
        bank.ukf, bank.system = ukf, ukf.system
        bank.gaussian_sum = GaussianSumSettings(split_threshold=None)
        return bank

    def predict(self, belief: GaussianMixture, u: Tensor, k: int) -> GaussianMixture:
        """Time update of every component. belief [...], u [..., m] (broadcasts) -> [...]."""
        components = self.ukf.predict(belief.component_beliefs(), u.unsqueeze(-2), k)
        log_weights = belief.log_weights.expand(components.mean.shape[:-1])
        return GaussianMixture(log_weights, components.mean, components.cov,
                               belief.valid & _used_valid(belief, components.valid))

    def predict_measurement(self, belief: GaussianMixture, k: int) -> MeasurementPrediction:
        """Every component's predicted measurement: batch [..., K] (mean [..., K, p], S [..., K, p, p])."""
        return self.ukf.predict_measurement(belief.component_beliefs(), k)

    def correct_branches(self, belief: GaussianMixture, prediction: MeasurementPrediction, ys: Tensor) -> GaussianMixture:
        """One mixture update per representative measurement, without splitting: every component is
        updated with every y_j and reweighted by N(y_j; y_hat_i, S_i). ys [..., L, p] -> mixtures [..., L]."""
        per_branch = MeasurementPrediction(prediction.mean.unsqueeze(-3), prediction.cov.unsqueeze(-4),
                                           prediction.cross.unsqueeze(-4), prediction.valid.unsqueeze(-2))
        ys = ys.unsqueeze(-2)                                                   # [..., L, 1, p]
        posterior = self.ukf.correct(belief.component_beliefs().unsqueeze(-2), per_branch, ys)  # [..., L, K]
        log_weights = belief.log_weights.unsqueeze(-2) + log_likelihood(ys, per_branch.mean, per_branch.cov)
        log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
        valid = (belief.valid.unsqueeze(-1) & (posterior.valid | ~torch.isfinite(log_weights)).all(-1)
                 & torch.isfinite(log_weights).any(-1))
        return GaussianMixture(log_weights, posterior.mean, posterior.cov, valid)

    def correct_expected(self, belief: GaussianMixture, k: int) -> GaussianMixture:
        """Every component updated at the measurement it expects of itself, h(m_i) (``UKF.correct_expected``), as
        its own filter would be if it were the truth; the weights stay. [...] -> [...]."""
        components = self.ukf.correct_expected(belief.component_beliefs(), k)  # [..., K]
        return GaussianMixture(belief.log_weights, components.mean, components.cov,
                               belief.valid & _used_valid(belief, components.valid))

    def expected_stage_cost(self, belief: GaussianMixture, u: Tensor, k: int) -> Tensor:
        """E{g_k(x, u)} [...] under the mixture: the weighted sum of the components' expected costs
        (each exact for a quadratic cost, else by sigma points). u [..., m] broadcasts."""
        costs = self.ukf.expected_stage_cost(belief.component_beliefs(), u.unsqueeze(-2), k)  # [..., K]
        return (costs * belief.weights).sum(-1)

    def expected_terminal_cost(self, belief: GaussianMixture) -> Tensor:
        """E{g_N(x)} [...] under the mixture."""
        return (self.ukf.expected_terminal_cost(belief.component_beliefs()) * belief.weights).sum(-1)

    def update(self, belief: GaussianMixture, y: Tensor, k: int) -> GaussianMixture:
        """Split where h is nonlinear, update and reweight every component, reduce to K. y [..., p] -> [...]."""
        s = self.gaussian_sum
        if s.split_threshold is not None:
            components = belief.component_beliefs()
            prediction, nonlinearity = self.ukf.measurement_nonlinearity(components, k)
            if s.split_check == "posterior":
                tentative = self.ukf.correct(components, prediction, y.unsqueeze(-2)).mean
                _, at_posterior = self.ukf.measurement_nonlinearity(Gaussian(tentative, components.cov), k)
                nonlinearity = torch.maximum(nonlinearity, at_posterior)
            selected = (nonlinearity > s.split_threshold) & torch.isfinite(belief.log_weights)
            # "measurement": along the state direction most correlated with y, the cross covariance (first column)
            directions = prediction.cross[..., 0] if s.split_along == "measurement" else None
            belief = split(belief, selected, directions, s.library)
        components = belief.component_beliefs()
        prediction = self.ukf.predict_measurement(components, k)
        posterior = self.ukf.correct(components, prediction, y.unsqueeze(-2))
        log_weights = belief.log_weights + log_likelihood(y.unsqueeze(-2), prediction.mean, prediction.cov)
        log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
        valid = belief.valid & _used_valid(belief, posterior.valid) & torch.isfinite(log_weights).any(-1)
        updated = GaussianMixture(log_weights, posterior.mean, posterior.cov, valid)
        return reduce(updated, s.max_components, s.prune)


def _used_valid(belief: GaussianMixture, valid: Tensor) -> Tensor:
    """[...] every used component [..., K] is valid (unused slots do not count)."""
    return (valid | ~torch.isfinite(belief.log_weights)).all(-1)
