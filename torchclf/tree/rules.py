"""Representative measurements: L points standing in for the measurement density.

Given a predicted belief and its predicted measurement density N(y_hat, S), a
rule returns points [..., L, p] and weights [L] (summing to 1). The belief
tree branches on them (paper, Sec. III-A). ``aggregate`` combines the values
of the L branches: the weighted mean (the expectation) by default, the
worst case (max), the paper's "worst measurement realization", or between
the two the conditional value at risk "cvar-ALPHA": the mean of the costliest
branches that carry probability ALPHA.

On a ``GaussianMixture`` prior with K components the predicted measurement
density is a mixture too (one N(y_hat_i, S_i) per component, batch [..., K]),
and the weights may differ per node ([..., L]):

- ``Expected()`` is the mixture's expected measurement sum_i w_i h(m_i) (L = 1);
- ``Hypotheses()`` is each component's own h(m_i), weighted by w_i (L = K): "what
  would I see if hypothesis i were true?" (Platt et al. 2012);
- ``SigmaPoints`` and ``GaussHermite`` apply per component (L = K x points),
  each point weighted by w_i times its rule weight.

K = 1 gives the Gaussian rules exactly.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass
from functools import lru_cache
import numpy as np
import torch
from torch import Tensor

from .._ops import matmul
from ..beliefs.gaussian import Gaussian, robust_cholesky
from ..beliefs.mixture import GaussianMixture
from ..filters.ukf import UKF, MeasurementPrediction

Aggregation = str
AGGREGATIONS = ("mean", "worst", "cvar-ALPHA")
"""The aggregations over branches; ALPHA in (0, 1], e.g. "cvar-0.2"."""


def cvar_level(aggregation: str) -> float | None:
    """ALPHA of a "cvar-ALPHA" aggregation; None for "mean" and "worst". ValueError for anything else."""
    if aggregation in ("mean", "worst"):
        return None
    match = re.fullmatch(r"cvar-(\d+(?:\.\d*)?(?:[eE]-?\d+)?)", aggregation) if isinstance(aggregation, str) else None
    alpha = float(match.group(1)) if match else math.nan
    if not 0 < alpha <= 1:
        raise ValueError(f"aggregation: expected \"mean\", \"worst\" or \"cvar-ALPHA\" with 0 < ALPHA <= 1 (e.g. "
                         f"\"cvar-0.2\"), got {aggregation!r}")
    return alpha


def check_aggregation(aggregation: str, where: str = "aggregation") -> str:
    """``aggregation`` if valid (``cvar_level``); ValueError naming ``where`` otherwise."""
    try:
        cvar_level(aggregation)
    except ValueError as error:
        raise ValueError(f"{where}: {str(error).removeprefix('aggregation: ')}") from None
    return aggregation


def check_aggregation_over(aggregation: str, rule: "MeasurementRule", where: str) -> None:
    """Refuse (ValueError naming ``where``) an aggregation other than "mean" over a rule that gives one branch per
    node at every depth (``Expected()``, ``NoMeasurement()``, or ``FirstDepths`` of them): there it is the mean,
    whatever it is called."""
    rules = [rule.rule, rule.then] if isinstance(rule, FirstDepths) else [rule]
    if aggregation != "mean" and all(isinstance(r, (Expected, NoMeasurement)) for r in rules):
        raise ValueError(f"{where}: {aggregation!r} over the branches of {type(rule).__name__}(), one branch per node, "
                         "is the mean; use a measurement rule with several branches (e.g. \"hypotheses-2\") or "
                         "\"mean\"")


class MeasurementRule:
    """Interface: maps a predicted measurement density to representative points."""

    updates: bool = True
    """False for a rule that anticipates no measurement at all (OLF)."""

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        """L, the number of points for a p-dimensional measurement and a prior of ``components`` components."""
        raise NotImplementedError

    def at_depth(self, depth: int) -> "MeasurementRule":
        """The rule the tree applies at ``depth`` (0 at the root): this rule, except for ``FirstDepths``."""
        return self

    def depth_branches(self, measurement_dim: int, components: int, horizon: int) -> tuple[int, ...]:
        """L at each depth 0..N-1 of a tree of ``horizon`` N."""
        return tuple(self.at_depth(d).branches(measurement_dim, components) for d in range(horizon))

    def points(self, ukf: UKF, prior: Gaussian | GaussianMixture, prediction: MeasurementPrediction, k: int
               ) -> tuple[Tensor, Tensor]:
        """prior: predicted belief [...] -> points [..., L, p] and weights [L] (or [..., L] for a mixture prior)."""
        raise NotImplementedError


@lru_cache(maxsize=None)
def _unit_rule(kind: str, parameter: float, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Standard-normal points [L, p] and weights [L] (cached per rule and dimension)."""
    if kind == "sigma":
        kappa = parameter
        spread = np.sqrt(p + kappa)
        eye = np.eye(p)
        nodes = np.concatenate([np.zeros((1, p)), spread * eye, -spread * eye])
        weights = np.array([kappa / (p + kappa)] + [0.5 / (p + kappa)] * (2 * p))
        return nodes, weights
    one_dim, one_weights = np.polynomial.hermite_e.hermegauss(int(parameter))
    one_weights = one_weights / one_weights.sum()  # probabilists' weights sum to sqrt(2 pi)
    nodes = np.array(list(itertools.product(one_dim, repeat=p)))
    weights = np.array([np.prod(w) for w in itertools.product(one_weights, repeat=p)])
    return nodes, weights


_RULE_TENSORS: dict[tuple, tuple[Tensor, Tensor]] = {}


def _unit_rule_tensors(kind: str, parameter: float, p: int, dtype: torch.dtype, device: torch.device):
    """``_unit_rule`` as tensors, cached in a plain dict: compiled code reads a cached entry as a constant (it
    cannot trace numpy), so ``CompiledDepthStep`` fills the cache with one eager call before it compiles."""
    key = (kind, parameter, p, dtype, device)
    if key not in _RULE_TENSORS:
        nodes, weights = _unit_rule(kind, parameter, p)
        _RULE_TENSORS[key] = (torch.as_tensor(nodes, dtype=dtype, device=device),
                              torch.as_tensor(weights, dtype=dtype, device=device))
    return _RULE_TENSORS[key]


def _scaled_points(kind: str, parameter: float, prior, prediction: MeasurementPrediction) -> tuple[Tensor, Tensor]:
    """y_hat + sqrt(S) z for the standard-normal points z of a rule: [..., L, p] and [L]; for a mixture
    prior, per component, flattened to [..., K*L, p] with weights w_i * rule weight [..., K*L]."""
    mean = prediction.mean
    nodes, weights = _unit_rule_tensors(kind, parameter, mean.shape[-1], mean.dtype, mean.device)
    factor, _ = robust_cholesky(prediction.cov)
    points = mean.unsqueeze(-2) + matmul(nodes, factor.mT)
    if isinstance(prior, GaussianMixture):
        return points.flatten(-3, -2), (prior.weights.unsqueeze(-1) * weights).flatten(-2)
    return points, weights


def _expected_measurement(ukf: UKF, prior, k: int) -> Tensor:
    """h at the mean [..., p]; for a mixture, sum_i w_i h(m_i)."""
    if isinstance(prior, GaussianMixture):
        return (prior.weights.unsqueeze(-1) * ukf.system.measure(prior.means, k)).sum(-2)
    return ukf.system.measure(prior.mean, k)


@dataclass(frozen=True)
class Expected(MeasurementRule):
    """L = 1: the paper's expected measurement y_hat = h(E{x}) at the predicted mean
    (for a mixture, sum_i w_i h(m_i))."""

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        return 1

    def points(self, ukf, prior, prediction, k):
        y = _expected_measurement(ukf, prior, k).unsqueeze(-2)
        return y, torch.ones(1, dtype=y.dtype, device=y.device)


@dataclass(frozen=True)
class Hypotheses(MeasurementRule):
    """L = K: one branch per mixture component, at that component's own expected measurement h(m_i),
    with the component's weight w_i as the branch weight (Platt et al. 2012, "Non-Gaussian belief space
    planning"). The planner asks what it would see if hypothesis i were true. On a Gaussian it is
    ``Expected()``."""

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        return components

    def points(self, ukf, prior, prediction, k):
        if isinstance(prior, GaussianMixture):
            return ukf.system.measure(prior.means, k), prior.weights
        return Expected().points(ukf, prior, prediction, k)


@dataclass(frozen=True)
class FirstDepths(MeasurementRule):
    """``rule`` at the first ``depths`` depths of the tree, ``then`` below: e.g. ``Hypotheses()`` where the
    hypotheses are decided and ``Expected()`` after, so that a long horizon stays affordable (K**depths x the
    nodes of the L = 1 tail, not K**N). ``depths`` = N gives ``rule``'s tree, 0 gives ``then``'s."""

    rule: MeasurementRule = Hypotheses()
    depths: int = 1
    then: MeasurementRule = Expected()

    def __post_init__(self) -> None:
        if not isinstance(self.depths, int) or isinstance(self.depths, bool) or self.depths < 0:
            raise ValueError(f"FirstDepths.depths: must be an integer >= 0, got {self.depths!r}")
        for name in ("rule", "then"):
            if not isinstance(getattr(self, name), MeasurementRule) or isinstance(getattr(self, name), FirstDepths):
                raise ValueError(f"FirstDepths.{name}: expected a (plain) MeasurementRule, got {getattr(self, name)!r}")

    def at_depth(self, depth: int) -> MeasurementRule:
        return self.rule if depth < self.depths else self.then

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        """L at the root (the first depth); ``depth_branches`` gives every depth's."""
        return self.at_depth(0).branches(measurement_dim, components)

    def points(self, ukf, prior, prediction, k):
        raise RuntimeError("FirstDepths has no points of its own: the tree asks at_depth(d) for each depth's rule")


@dataclass(frozen=True)
class SigmaPoints(MeasurementRule):
    """L = 2p + 1 symmetric sigma points of N(y_hat, S).

    Points y_hat and y_hat +- sqrt(p + kappa) * columns of chol(S), weights
    kappa / (p + kappa) and 1 / (2 (p + kappa)). ``kappa=None`` means
    max(3 - p, 0), which for p = 1 is the 3-point Gauss-Hermite rule.
    """

    kappa: float | None = None

    def __post_init__(self) -> None:
        if self.kappa is not None and not self.kappa >= 0:
            raise ValueError(f"SigmaPoints.kappa: must be >= 0 so that all weights are probabilities, got {self.kappa}")

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        return (2 * measurement_dim + 1) * components

    def points(self, ukf, prior, prediction, k):
        p = prediction.mean.shape[-1]
        kappa = max(3.0 - p, 0.0) if self.kappa is None else float(self.kappa)
        return _scaled_points("sigma", kappa, prior, prediction)


@dataclass(frozen=True)
class GaussHermite(MeasurementRule):
    """Tensor-product Gauss-Hermite rule of N(y_hat, S): L = points**p."""

    points_per_dim: int = 3
    """Nodes per measurement dimension."""

    def __post_init__(self) -> None:
        if not isinstance(self.points_per_dim, int) or self.points_per_dim < 1:
            raise ValueError(f"GaussHermite.points_per_dim: must be an integer >= 1, got {self.points_per_dim!r}")

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        return self.points_per_dim**measurement_dim * components

    def points(self, ukf, prior, prediction, k):
        return _scaled_points("hermite", self.points_per_dim, prior, prediction)


@dataclass(frozen=True)
class NoMeasurement(MeasurementRule):
    """L = 1 and no update at all: the planner anticipates no measurement (OLF)."""

    updates = False

    def branches(self, measurement_dim: int, components: int = 1) -> int:
        return 1

    def points(self, ukf, prior, prediction, k):
        raise RuntimeError("NoMeasurement has no measurement points; the tree skips the update")


def aggregate(values: Tensor, weights: Tensor, aggregation: Aggregation = "mean") -> Tensor:
    """Combine branch values [..., L] with weights [L] (or per node [..., L]) -> [...]: weighted mean, worst case
    (max; a branch of weight 0, an unused hypothesis, does not count), or "cvar-ALPHA" (``cvar``)."""
    if aggregation == "mean":
        return matmul(values, weights) if weights.ndim == 1 else (values * weights).sum(-1)
    if aggregation == "worst":
        if weights.ndim == 1:
            return values.amax(-1)
        return torch.where(weights > 0, values, torch.full_like(values, -torch.inf)).amax(-1)
    return cvar(values, weights, cvar_level(aggregation))


def cvar(values: Tensor, weights: Tensor, alpha: float) -> Tensor:
    """The conditional value at risk of branch values [..., L] (costs: the upper tail) with weights [L] or
    [..., L] summing to 1: the mean of the costliest branches that together carry probability ``alpha``, the
    last one taken in part. ``alpha = 1`` is the weighted mean; ``alpha -> 0`` the worst branch of positive
    weight. Differentiable in the values (as the mean and the max are, between ties)."""
    weights = weights.expand_as(values)
    ordered, order = values.sort(-1, descending=True)
    mass = weights.gather(-1, order)
    before = mass.cumsum(-1) - mass  # probability of the costlier branches
    taken = (alpha - before).clamp_min(0.0).minimum(mass)
    return (ordered * taken).sum(-1) / taken.sum(-1)
