"""Chance constraints: how likely a belief violates the state constraints A x <= b, and the penalty tree planners pay.

For one half-space a'x <= b and a Gaussian N(m, P) the violation probability is exact:

    P(a'x > b) = Phi((a'm - b) / sqrt(a'Pa)),

and for a mixture it is the weighted sum over the components. Both are computed in log space with
``torch.special.log_ndtr``, so they stay accurate (and differentiable) far into the tails: at 8 standard
deviations inside, 6.2e-16, where 1 - Phi would round to 0. A belief with zero variance along a (the
Oracle's) violates with probability 1 outside the half-space and 0 on or inside it.

Several half-spaces: ``bound = "union"`` gives Boole's bound min(1, sum_j P_j), an upper bound on P(some
half-space violated); ``"max"`` gives max_j P_j, a lower bound. The two agree when one half-space dominates,
as the two walls of the tunnel do everywhere but at its centre.

The planners add, at every tree node, a penalty on the node's predicted belief (the state one step after
the node, before its measurement), g = P(violation) - epsilon:

- ``"penalty"``: rho/2 max(0, g)^2;
- ``"augmented-lagrangian"``: (max(0, lambda + rho g)^2 - lambda^2) / (2 rho), with one multiplier lambda per
  node, updated lambda <- max(0, lambda + rho g) between solves (Powell-Hestenes-Rockafellar);
- ``"log-penalty"``: rho/2 max(0, log(1 - epsilon) - log P(safe))^2, on the log of the probability of *keeping*
  the constraints (``safe_log_probability``). Near the threshold it is the quadratic penalty (g / (1 - epsilon)
  to first order); where a violation is deep, P(violation) -> 1 and the quadratic penalty's pull on the state
  fades with the Gaussian density, but -log P(safe) grows like z^2 / 2 in the margin z, so its gradient keeps
  growing like z;
- ``"prune"`` (DiscreteCLF): a fixed cost ``PRUNE_COST`` wherever g > 0.

The tree adds the penalty to the node's stage cost, so the planner's objective weighs each node's penalty
with the node's path probability: that is the path-weighted sense of "P(violation) <= epsilon at every
node". A node that cannot be reached (path weight 0) constrains nothing.

``prediction = "open-loop"`` evaluates the penalty on another belief: the one predicted along the node's path
(its inputs) with no measurement update since the root. The node's own predicted belief has narrowed on the
measurements the tree anticipates, and with one branch per node (``Expected()``) the spread that the real
measurements will give its mean is lost, so a constraint on it is optimistic; the open-loop belief keeps the
whole marginal spread of the state under the path's inputs, and is conservative (feedback would narrow it).
Its weights stay the root's, so with it ``floor_at`` makes no difference.

``prediction = "hypothesis"`` evaluates it on the belief predicted along the path with every mixture component
updated, at each depth that updates, on its own expected measurement h(m_i) instead of the branch's: the belief
that component's own filter would hold if it were the truth and measured as it expects. On a mixture the tree
updates every component with the branch's measurement, and ``Expected()``'s is the weighted mean of the
components' expected measurements, so a light component is moved toward where the heavy one would be measured,
depth after depth, and its P(violation | component) is the heavy component's course, not its own. (On the tunnel,
with a hypothesis of weight 0.45 heading for its wall, the tree predicted it at P(violation) 0.0000 and its own
course at 0.81.) It keeps the covariance narrowing of the anticipated measurements, unlike the open loop, and the
root's weights, so with it too ``floor_at`` makes no difference. On a Gaussian with ``Expected()`` it is the tree's
own belief, to rounding.

On a mixture the constraint is on the mixture's probability, the weighted sum over its components, unless
``hypothesis_floor`` is set: then every component whose weight exceeds the floor must keep its own
P(violation | component i) <= epsilon (the robust, per-hypothesis view), and the penalties of the components add.
A light hypothesis that heads for a wall is then held back although its weight dilutes it in the sum.
``floor_at`` says which weight meets the floor: ``"node"``, the component's weight at each node, after the
measurements the tree anticipates (a branch whose measurements speak against a hypothesis releases it there);
``"root"``, its weight now as well: a hypothesis heavier than the floor at the root is held at every node of the
horizon, in every branch, and one heavier than the floor at a node is held there as under "node" (so "root" holds
everything "node" holds). That is the robust, multi-stage view: the plan may not count on measurements it has not
received to release a hypothesis, and so cannot build up a heading toward the wall of a hypothesis that is still
plausible; it commits once the filter's real weight falls below the floor. With "root" the penalty's beliefs must
hold the R roots in their first dimension ([R, ...], as the tree's nodes do). The
held components' penalties add, so a mode that the filter splits into two components counts twice in the
"penalty" and "log-penalty" methods (the augmented Lagrangian's solution does not depend on it), and a component
whose weight crosses the floor adds or drops its own penalty there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .._ops import matmul
from .gaussian import Gaussian
from .mixture import GaussianMixture
from ..models.system import StateConstraints

BOUNDS = ("union", "max")
PENALTY_METHODS = ("penalty", "augmented-lagrangian", "log-penalty", "prune")
NEGATIVE_VARIANCE = 1e-12
"""a'Pa below -this x |a|^2 max |P_ij| comes from a covariance that is not positive semi-definite (beyond rounding)."""
PRUNE_COST = 1e6
"""The cost of a violating node for DiscreteCLF's ``"prune"``: above any plan that keeps the constraints."""


def halfspace_log_probabilities(mean: Tensor, cov: Tensor, A: Tensor, b: Tensor) -> Tensor:
    """log P(a_j'x > b_j) for x ~ N(mean [..., n], cov [..., n, n]) and each row of A [c, n], b [c] -> [..., c]."""
    A, b = A.to(dtype=mean.dtype, device=mean.device), b.to(dtype=mean.dtype, device=mean.device)
    margin = matmul(mean, A.mT) - b                                    # a'm - b [..., c]
    variance = (matmul(A, cov) * A).sum(-1)                          # a'Pa [..., c]
    # a clearly negative a'Pa (beyond rounding, relative to |a|^2 max |P_ij|) is not a covariance: NaN, not 0 or 1
    scale = (A * A).sum(-1) * cov.abs().amax((-2, -1)).unsqueeze(-1)
    invalid = variance < -NEGATIVE_VARIANCE * scale
    # below sqrt(tiny) the standardized margin and its gradient would overflow: treat it as no variance at all
    degenerate = variance <= math.sqrt(torch.finfo(variance.dtype).tiny)
    std = torch.where(degenerate, torch.ones_like(variance), variance).sqrt()  # a safe divisor: no NaN gradient
    log_p = torch.special.log_ndtr(margin / std)
    outside = torch.where(margin > 0, torch.zeros_like(margin), torch.full_like(margin, -math.inf))
    return torch.where(invalid, torch.full_like(margin, math.nan), torch.where(degenerate, outside, log_p))


def violation_log_probability(belief: Gaussian | GaussianMixture, A: Tensor, b: Tensor, bound: str = "union") -> Tensor:
    """log P(the belief [...] violates A x <= b) -> [...], under ``bound`` for several half-spaces."""
    if bound not in BOUNDS:
        raise ValueError(f"violation bound: expected one of {BOUNDS}, got {bound!r}")
    if isinstance(belief, GaussianMixture):
        per_component = halfspace_log_probabilities(belief.means, belief.covs, A, b)  # [..., K, c]
        log_w, invalid = _mixture_log_weights(belief)
        per_halfspace = torch.logsumexp(log_w.unsqueeze(-1) + per_component, dim=-2)  # [..., c]
        per_halfspace = torch.where(invalid, torch.full_like(per_halfspace, math.nan), per_halfspace)
    else:
        per_halfspace = halfspace_log_probabilities(belief.mean, belief.cov, A, b)
    return _combined(per_halfspace, bound)


def _mixture_log_weights(belief: GaussianMixture) -> tuple[Tensor, Tensor]:
    """The normalized log weights [..., K] (non-finite ones as -inf) and [..., 1] bool: a NaN weight (or no finite
    weight at all), which makes the whole belief invalid: NaN, never a confident 0."""
    log_w = belief.log_weights - torch.logsumexp(belief.log_weights, -1, keepdim=True)
    invalid = torch.isnan(log_w).any(-1, keepdim=True)
    return torch.where(torch.isfinite(log_w), log_w, torch.full_like(log_w, -math.inf)), invalid


def _combined(per_halfspace: Tensor, bound: str) -> Tensor:
    """log P over several half-spaces [..., c] -> [...]: Boole's bound ("union") or the largest ("max")."""
    if bound == "max":
        return per_halfspace.amax(-1)
    return torch.logsumexp(per_halfspace, -1).clamp_max(0.0)


def safe_log_probability(belief: Gaussian | GaussianMixture, A: Tensor, b: Tensor) -> Tensor:
    """log P(the belief [...] keeps A x <= b) [...], finite and accurate deep into a violation: per component the
    product of the half-spaces' probabilities of holding, sum_j log Phi(-z_j) (exact for one half-space, and for
    half-spaces that no component nears at once, as the tunnel's two walls), then the log of the weighted sum over
    a mixture's components. Outside a half-space a zero-variance belief gives -inf (the penalty puts the log of
    the smallest normal number there). On a mixture P(safe) cannot fall below the weight of the components that
    keep the constraints, so for a light hypothesis deep in violation the pull fades as the quadratic penalty's
    does: ``hypothesis_floor`` constrains each component on its own."""
    mean, cov = (belief.means, belief.covs) if isinstance(belief, GaussianMixture) else (belief.mean, belief.cov)
    flipped = halfspace_log_probabilities(mean, cov, -A, -b)  # log P(a'x < b): of holding, by symmetry
    kept = flipped.sum(-1)  # [..., (K)]
    if not isinstance(belief, GaussianMixture):
        return kept
    log_w, invalid = _mixture_log_weights(belief)
    kept = torch.logsumexp(log_w + kept, -1)
    return torch.where(invalid.squeeze(-1), torch.full_like(kept, math.nan), kept)


def violation_probability(belief: Gaussian | GaussianMixture, A: Tensor, b: Tensor, bound: str = "union") -> Tensor:
    """P(the belief [...] violates A x <= b) [...]: exact per half-space, combined by ``bound`` (module docstring)."""
    return violation_log_probability(belief, A, b, bound).exp()


CHANCE_FIELDS = ("epsilon", "method", "weight", "bound", "iterations", "hypothesis_floor", "floor_at", "prediction")
FLOOR_AT = ("node", "root")
PREDICTIONS = ("tree", "open-loop", "hypothesis")
"""The beliefs a tree planner can evaluate its chance constraint on (``ChanceConstraint.prediction``; the tree
kernel's ``expand_tree(penalty_prediction=)``)."""


@dataclass(frozen=True)
class ChanceConstraint:
    """A chance constraint, P(the predicted state violates the system's ``state_constraints``) <= ``epsilon``, and
    how a planner enforces it. ApproxCLF, DiscreteCLF and LQG take one as ``chance``; each reads the fields its
    method uses (``fields_read``)."""

    epsilon: float
    """The allowed violation probability, in (0, 1)."""
    method: str | None = None
    """ApproxCLF: "augmented-lagrangian" (default), "penalty" or "log-penalty"; DiscreteCLF: "prune" (default),
    "penalty" or "log-penalty"; LQG: "back-off" (its only one). None: the planner's default."""
    weight: float = 1e3
    """rho of the "penalty", "log-penalty" and "augmented-lagrangian" methods, in cost units per squared
    probability (per squared log-probability for "log-penalty")."""
    bound: str = "union"
    """Several half-spaces in a tree planner: "union" (Boole's bound, conservative) or "max"."""
    iterations: int = 3
    """"augmented-lagrangian": multiplier updates, each followed by a solve at gamma = 1."""
    hypothesis_floor: float | None = None
    """On a mixture: None constrains the mixture's P(violation), the weighted sum over the components; a number in
    [0, 1) constrains P(violation | component) of every component whose weight exceeds it."""
    floor_at: str = "node"
    """With ``hypothesis_floor``: "node" holds a component at a tree node where its weight there exceeds the floor;
    "root" also at every node of the horizon where its weight at the root does (module docstring)."""
    prediction: str = "tree"
    """Tree planners: the belief each node's constraint is evaluated on: "tree", the node's predicted belief after
    the measurements the tree anticipates on its path; "open-loop", the belief predicted along the node's path with
    no measurement update since the root; "hypothesis", the belief predicted along the path with each component
    updated on its own expected measurement, as if it were the truth (module docstring)."""

    def __post_init__(self) -> None:
        if isinstance(self.epsilon, bool) or not isinstance(self.epsilon, (int, float)) or not 0 < self.epsilon < 1:
            raise ValueError(f"ChanceConstraint.epsilon: must be in (0, 1), got {self.epsilon!r}")
        if self.method is not None and self.method not in (*PENALTY_METHODS, "back-off"):
            raise ValueError(f"ChanceConstraint.method: expected one of {(*PENALTY_METHODS, 'back-off')} or None, "
                             f"got {self.method!r}")
        if isinstance(self.weight, bool) or not isinstance(self.weight, (int, float)) or not self.weight > 0:
            raise ValueError(f"ChanceConstraint.weight: must be > 0, got {self.weight!r}")
        if self.bound not in BOUNDS:
            raise ValueError(f"ChanceConstraint.bound: expected one of {BOUNDS}, got {self.bound!r}")
        if not isinstance(self.iterations, int) or isinstance(self.iterations, bool) or self.iterations < 0:
            raise ValueError(f"ChanceConstraint.iterations: must be an integer >= 0, got {self.iterations!r}")
        check_floor(self.hypothesis_floor, "ChanceConstraint.hypothesis_floor")
        check_floor_at(self.floor_at, self.hypothesis_floor, "ChanceConstraint.floor_at")
        check_prediction(self.prediction, "ChanceConstraint.prediction")

    def resolved(self, owner: str, methods: tuple[str, ...]) -> ChanceConstraint:
        """This constraint with ``method`` set (None: ``methods[0]``), refused if ``owner`` does not offer it."""
        method = self.method or methods[0]
        if method not in methods:
            raise ValueError(f"{owner}.chance.method: expected one of {methods}, got {method!r}")
        chosen = self if method == self.method else replace(self, method=method)
        defaults = ChanceConstraint(self.epsilon)
        for name in CHANCE_FIELDS:
            if name not in chosen.fields_read() and getattr(chosen, name) != getattr(defaults, name):
                raise ValueError(f"{owner}.chance.{name}: method {method!r} does not read it (it reads "
                                 f"{', '.join(chosen.fields_read())}); leave it out")
        return chosen

    def fields_read(self) -> tuple[str, ...]:
        """The fields the (resolved) method reads (all before it is resolved), and so records; ``floor_at`` only
        with a ``hypothesis_floor``, the only case where it does anything."""
        if self.method is None:
            return CHANCE_FIELDS
        fields = {"back-off": ("epsilon", "method"),
                  "prune": ("epsilon", "method", "bound", "prediction", "hypothesis_floor"),
                  "penalty": ("epsilon", "method", "weight", "bound", "prediction", "hypothesis_floor"),
                  "log-penalty": ("epsilon", "method", "weight", "prediction", "hypothesis_floor"),
                  "augmented-lagrangian": ("epsilon", "method", "weight", "bound", "iterations", "prediction",
                                           "hypothesis_floor")}[self.method]
        return (*fields, "floor_at") if "hypothesis_floor" in fields and self.hypothesis_floor is not None else fields

    def penalty(self, constraints: StateConstraints) -> ChancePenalty:
        """The tree planners' penalty for the system's ``constraints`` (the method resolved)."""
        return ChancePenalty(constraints, self.epsilon, self.weight, self.method, self.bound,
                             hypothesis_floor=self.hypothesis_floor, floor_at=self.floor_at, prediction=self.prediction)


def check_floor(floor, where: str) -> None:
    """A hypothesis floor is None or a number in [0, 1); ValueError naming ``where`` otherwise."""
    if floor is not None and (isinstance(floor, bool) or not isinstance(floor, (int, float)) or not 0 <= floor < 1):
        raise ValueError(f"{where}: must be None or in [0, 1), got {floor!r}")


def check_floor_at(floor_at, floor, where: str) -> None:
    """``floor_at`` is one of ``FLOOR_AT``, and "root" needs a hypothesis floor; ValueError naming ``where``."""
    if not isinstance(floor_at, str) or floor_at not in FLOOR_AT:
        raise ValueError(f"{where}: expected one of {FLOOR_AT}, got {floor_at!r}")
    if floor_at != "node" and floor is None:
        raise ValueError(f"{where}: {floor_at!r} says where the hypothesis floor applies, but there is none "
                         "(hypothesis_floor = None); set hypothesis_floor or leave floor_at out")


def check_prediction(prediction, where: str) -> None:
    """``prediction`` is one of ``PREDICTIONS``; ValueError naming ``where`` otherwise."""
    if not isinstance(prediction, str) or prediction not in PREDICTIONS:
        raise ValueError(f"{where}: expected one of {PREDICTIONS}, got {prediction!r}")


def component_violation_log_probabilities(belief: GaussianMixture, A: Tensor, b: Tensor, bound: str = "union"
                                          ) -> Tensor:
    """log P(violation | component i) [..., K] of a mixture [...], each combined over the half-spaces by ``bound``."""
    return _combined(halfspace_log_probabilities(belief.means, belief.covs, A, b), bound)  # [..., K, c] -> [..., K]


@dataclass(frozen=True, eq=False)
class ChancePenalty:
    """The penalty a tree planner adds at each node for P(violation) > epsilon (module docstring).

    Called by ``expand_tree`` as ``penalty(beliefs, depth, k)`` with the beliefs [B, nodes, C] of ``depth`` (the
    state at time k): the nodes' predicted beliefs, or the beliefs that ``prediction`` names; returns
    [B, nodes, C].
    """

    constraints: StateConstraints
    epsilon: float
    """The allowed violation probability per node, in (0, 1)."""
    weight: float
    """rho: the penalty's weight, in cost units (per squared probability for the quadratic penalties)."""
    method: str = "penalty"
    bound: str = "union"
    multipliers: tuple[Tensor, ...] | None = None
    """The augmented Lagrangian's lambda per depth, each broadcasting against [B, nodes_d, C] (per hypothesis
    [B, nodes_d, C, K]); None: all 0."""
    hypothesis_floor: float | None = None
    """None: the mixture's probability; else every component heavier than this keeps its own (module docstring)."""
    floor_at: str = "node"
    """Which weights meet the floor: each node's ("node"), or the root's as well ("root"; ``held_at`` sets
    ``root_held``)."""
    prediction: str = "tree"
    """The beliefs the tree evaluates this penalty on (``expand_tree(penalty_prediction=)``): "tree", "open-loop" or
    "hypothesis"."""
    root_held: Tensor | None = None
    """floor_at = "root": [R, K] bool, the components of each root [R] heavier than the floor (held at every node of
    the root's tree); None before ``held_at``."""

    def __post_init__(self) -> None:
        if not 0 < self.epsilon < 1:
            raise ValueError(f"epsilon: must be in (0, 1), got {self.epsilon!r}")
        if not self.weight > 0:
            raise ValueError(f"weight: must be > 0, got {self.weight!r}")
        if self.method not in PENALTY_METHODS:
            raise ValueError(f"method: expected one of {PENALTY_METHODS}, got {self.method!r}")
        if self.bound not in BOUNDS:
            raise ValueError(f"bound: expected one of {BOUNDS}, got {self.bound!r}")
        check_floor(self.hypothesis_floor, "hypothesis_floor")
        check_floor_at(self.floor_at, self.hypothesis_floor, "floor_at")
        check_prediction(self.prediction, "prediction")

    def held_at(self, roots) -> ChancePenalty:
        """This penalty for trees from ``roots`` [R]: with floor_at = "root" and mixture roots, ``root_held`` set
        to their components heavier than the floor; else itself."""
        if self.floor_at != "root" or not self.per_hypothesis(roots):
            return self
        if roots.log_weights.ndim != 2:
            raise ValueError(f"held_at: expected roots with batch shape [R], got {tuple(roots.batch_shape)}")
        log_w, _ = _mixture_log_weights(roots)
        return replace(self, root_held=(log_w.exp() > self.hypothesis_floor).detach())

    def for_rows(self, rows: Tensor | None = None, copies: int = 1) -> ChancePenalty:
        """The penalty of the roots ``rows`` [r] (None: all), each repeated ``copies`` times: their multipliers and
        held components."""
        def take(t: Tensor) -> Tensor:
            return (t if rows is None else t[rows]).repeat_interleave(copies, 0)

        if (rows is None and copies == 1) or (self.multipliers is None and self.root_held is None):
            return self
        return replace(self, multipliers=None if self.multipliers is None else tuple(map(take, self.multipliers)),
                       root_held=None if self.root_held is None else take(self.root_held))

    def per_hypothesis(self, belief) -> bool:
        """Whether this penalty constrains ``belief``'s components one by one."""
        return self.hypothesis_floor is not None and isinstance(belief, GaussianMixture)

    def _held(self, g: Tensor, belief: GaussianMixture, free: float) -> Tensor:
        """The per-component ``g`` [..., K] where a component is held (heavier than the floor at the node or, with
        floor_at = "root", at its root: beliefs [R, ...] of the R roots), ``free`` where not, and NaN throughout
        for invalid weights (never a confident 0)."""
        log_w, invalid = _mixture_log_weights(belief)
        held = log_w.exp() > self.hypothesis_floor
        if self.floor_at == "root":
            if self.root_held is None:
                raise ValueError('ChancePenalty: floor_at = "root" needs the roots\' weights; call held_at(roots) first')
            if self.root_held.shape[0] != g.shape[0] or self.root_held.shape[-1] != g.shape[-1]:
                raise ValueError(f"ChancePenalty: root_held {tuple(self.root_held.shape)} does not match beliefs "
                                 f"{tuple(g.shape)} (roots x components)")
            held = held | self.root_held.reshape(g.shape[0], *[1] * (g.ndim - 2), g.shape[-1])  # [R, 1.., K]
        g = torch.where(held, g, torch.full_like(g, free))
        return torch.where(invalid, torch.full_like(g, math.nan), g)

    def probability(self, belief, k: int) -> Tensor:
        """P(violation) [...] of beliefs [...] at time k."""
        A, b = self.constraints.at(k)
        return violation_probability(belief, A, b, self.bound)

    def component_probabilities(self, belief, k: int) -> Tensor:
        """P(violation | component i) [..., K] of beliefs [...] at time k, combined over the half-spaces by ``bound``;
        a Gaussian is one component ([..., 1]). NaN for a component of weight 0 (an unused slot)."""
        A, b = self.constraints.at(k)
        if not isinstance(belief, GaussianMixture):
            return violation_probability(belief, A, b, self.bound).unsqueeze(-1)
        probability = component_violation_log_probabilities(belief, A, b, self.bound).exp()
        log_w, _ = _mixture_log_weights(belief)
        return torch.where(log_w == -math.inf, torch.full_like(probability, math.nan), probability)

    def planned_violation(self, tree, k: int) -> Tensor:
        """[B, K] the largest P(violation | component i) that a plan's tree (a ``BeliefTree`` from roots [B] at
        step k, with this penalty and one control per node) predicts over its horizon: over every depth and every
        node that can be reached (path weight > 0), on the beliefs the penalty was evaluated on (``tree.penalized``:
        the nodes' predicted beliefs, or the beliefs ``prediction`` names). Every component counts, held or not, so
        that a hypothesis released by the floor shows what the plan lets it risk; K = 1 for Gaussian roots. NaN
        where a component is unused at every reachable node."""
        largest = None
        for d, (belief, weights) in enumerate(zip(tree.penalized, tree.path_weights)):
            if belief.batch_shape[-1] != 1:
                raise ValueError(f"planned_violation: a tree of one control per node, got {belief.batch_shape[-1]} "
                                 "(an input set's alternatives are not a plan)")
            probability = self.component_probabilities(belief, k + d + 1)  # [B, nodes_d, 1, K]
            reach = (weights > 0).expand(probability.shape[:2])[..., None, None]
            probability = torch.where(reach & ~probability.isnan(), probability, torch.full_like(probability, -1.0))
            depth = probability.flatten(1, 2).amax(1)
            largest = depth if largest is None else torch.maximum(largest, depth)
        return torch.where(largest < 0, torch.full_like(largest, math.nan), largest)

    def excess(self, belief, k: int) -> Tensor:
        """g = P(violation) - epsilon [...]; per hypothesis [..., K], P(violation | component) - epsilon, and
        -epsilon for a component at or below the floor (it constrains nothing)."""
        if not self.per_hypothesis(belief):
            return self.probability(belief, k) - self.epsilon
        A, b = self.constraints.at(k)
        probability = component_violation_log_probabilities(belief, A, b, self.bound).exp()
        return self._held(probability - self.epsilon, belief, -self.epsilon)

    def _log_excess(self, belief, k: int) -> Tensor:
        """The log penalty's g = log(1 - epsilon) - log P(safe) [...] (per hypothesis [..., K], 0 below the floor)."""
        A, b = self.constraints.at(k)
        if self.per_hypothesis(belief):
            flipped = halfspace_log_probabilities(belief.means, belief.covs, -A, -b).sum(-1)  # [..., K]
        else:
            flipped = safe_log_probability(belief, A, b)
        # a certain violation (-inf: a zero-variance belief outside) costs the log of the smallest normal number;
        # a finite log P(safe), however deep, keeps its gradient (log_ndtr stays accurate far into the tail)
        certain = torch.full_like(flipped, math.log(torch.finfo(flipped.dtype).tiny))
        safe = torch.where(flipped == -math.inf, certain, flipped)
        g = math.log1p(-self.epsilon) - safe
        if not self.per_hypothesis(belief):
            return g
        return self._held(g, belief, 0.0)

    def __call__(self, predicted, depth: int, k: int) -> Tensor:
        if self.method == "log-penalty":
            value = 0.5 * self.weight * self._log_excess(predicted, k).clamp_min(0.0) ** 2
        else:
            g = self.excess(predicted, k)
            if self.method == "prune":
                value = torch.where(g > 0, torch.full_like(g, PRUNE_COST), torch.zeros_like(g))
            elif self.method == "penalty":
                value = 0.5 * self.weight * g.clamp_min(0.0) ** 2
            else:
                lam = torch.zeros_like(g) if self.multipliers is None else self.multipliers[depth]
                value = ((lam + self.weight * g).clamp_min(0.0) ** 2 - lam ** 2) / (2.0 * self.weight)
        if self.per_hypothesis(predicted):  # the components' penalties add (prune: once, if any violates)
            value = value.amax(-1) if self.method == "prune" else value.sum(-1)
        return value

    def updated_multipliers(self, excesses: list[Tensor]) -> tuple[Tensor, ...]:
        """lambda <- max(0, lambda + rho g) per depth, from the excesses g [B, nodes_d, C] at the current solution."""
        old = self.multipliers or tuple(torch.zeros_like(g) for g in excesses)
        return tuple((lam + self.weight * g).clamp_min(0.0).detach() for lam, g in zip(old, excesses))
